"""The grey-box fit: the rig's own nonlinear physics (:class:`firmware_sim.plant.Plant`) against the record.

The record is cut into windows; each is simulated from the state at its start (position and angle from a
cubic through the counts around it; the two speeds are unknowns of the fit: multiple shooting) under the
recorded commands, each acting from its own stamp, and compared with the encoder counts. Residuals are in
units of the quantisation noise (resolution / sqrt(12)) against the count's centre, the unbiased reading
of a floored count: a model as good as the encoders gives an RMS of about 1. scipy's ``least_squares``
(trust region, bounds, soft-L1 loss) fits, in stages:

1. the pendulum's frequency and decay from the free swing, read off its zero crossings and peaks;
2. the motor from the driver's current (:func:`motor_from_current`): R and Ke Kg / r, hence the force per
   volt, the cart's absolute scale (the motion alone does not fix it);
3. the pendulum: equivalent length (J + m l^2)/(m l), pivot damping and pivot Coulomb friction, and the
   swing's initial state, on the free decay (theta residuals), under the cart's first guess;
4. the cart: total moving mass, total viscous damping, Coulomb friction and the stiction above it, per
   force per volt, on the cart windows (x residuals); the scale too when there is no current;
5. the pendulum again, under the fitted cart.

What the data determine, and so what is fitted, are these combinations; the physical split comes from the
START parameters (see :func:`to_params`). One window in four, and the last 30 % of the decay, are held out
for validation. Confidence intervals: the Gauss-Newton covariance s^2 (J^T J)^-1 at the solution, widened
by the residuals' integrated autocorrelation (:func:`_inflation`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from firmware_sim.plant import Plant, quasi_static_current
from hil.ident.record import Record, RecordError
from hil.params import RigParams

CART = ("M_total", "force_per_volt", "b_total", "coulomb", "stiction_excess")
MOTOR = ("R", "emf_per_speed")  # from the driver's current: armature resistance, Ke Kg / r
# the cart's coordinates in the fit: the scale (force per volt) and the ratios the motion fixes by itself
CART_FIT = ("force_per_volt", "M_total/fpv", "b_total/fpv", "coulomb/fpv", "stiction_excess/fpv")
PEND = ("L_eq", "pivot_damping", "pivot_coulomb")
UNITS = {"M_total": "kg", "force_per_volt": "N/V", "b_total": "N s/m", "coulomb": "N", "stiction_excess": "N",
         "L_eq": "m", "pivot_damping": "N m s/rad", "pivot_coulomb": "N m", "R": "ohm",
         "emf_per_speed": "V s/m"}
WINDOW_S = 1.0
PRE_S = 0.02  # the first guess of a window's initial state: a cubic through the samples within 20 ms of it
DECAY_MIN_S = 3.0
HOLDOUT_EVERY = 4
DECAY_FIT_FRACTION = 0.7
Z95 = 1.96
MAX_ITERATIONS = 20
ROBUST_SCALE = 20.0  # quanta: residuals beyond it count linearly, not squared (soft-L1)
VERBOSE = 0
MODEL_STEP_S = 1e-3  # RK4 step of the model (the rig simulator takes 0.25 ms; stick/slip is decided per step)
MAX_FIT_WINDOWS = 10  # cart windows fitted, spread evenly over the record (the fit's cost is their simulation)
SPEED_WINDOW = 21  # samples of the Savitzky-Golay cubic that gives the cart's speed at a status instant
CURRENT_MIN_SAMPLES = 200  # status samples with the cart moving: fewer, and the scale is START's
CURRENT_MIN_SPEED = 0.02  # m/s: a status sample counts for the back-EMF when the cart moves at least this fast
MAX_LAG = 200  # residual autocorrelation summed up to this lag (samples) for the intervals' inflation


class FitInterruptedError(Exception):
    """The fit was asked to stop (SIGINT/SIGTERM) before it finished: no result."""


@dataclass
class Window:
    """One stretch to simulate: initial state (theta from upright [rad], rates, x [m]), the voltage in
    force at its start [V], events (dt [s] since the last, new voltage or None, sample index or -1), and
    the measured samples (x [m], theta [rad]) with whether each is fitted."""

    kind: str
    t0: float
    y0: tuple[float, float, float, float]
    v0: float
    events: list[tuple[float, float | None, int]]
    x: np.ndarray
    theta: np.ndarray
    t: np.ndarray
    fit_mask: np.ndarray
    holdout: bool = False
    at_rest: bool = False


@dataclass
class Fit:
    """The identified values (by name, SI), their standard errors, residual RMS per stage, notes."""

    values: dict[str, float]
    std: dict[str, float]
    residual_rms: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    decay: dict[str, Any] = field(default_factory=dict)
    evaluations: int = 0
    ratios: dict[str, float] = field(default_factory=dict)  # the cart's figures per force-per-volt
    ratios_std: dict[str, float] = field(default_factory=dict)
    motor: dict[str, float] = field(default_factory=dict)  # the current's regression (motor_from_current)
    inflation: dict[str, float] = field(default_factory=dict)  # the intervals' factor for correlated residuals


def calibrated(rec: Record, p: RigParams) -> tuple[np.ndarray, np.ndarray]:
    """(x [m], theta [rad], unwrapped) of every sample by the calibration of ``p`` (count centres)."""
    e = p.encoders
    x = e.cart_sign * (rec.cart_count + 0.5) * e.cart_m_per_count + e.cart_offset_m
    th = e.pend_sign * (rec.pend_count + 0.5) * e.pend_rad_per_count + e.pend_offset_rad
    return x, th


def rest_angle(rec: Record, theta: np.ndarray) -> float:
    """The measured angle [rad] of the pendulum hanging at rest: the mean before the first enabled command."""
    t_on = rec.t_cmd[rec.enable][0]
    before = theta[rec.t_sample < t_on]
    if before.size < 50:
        raise RecordError("the record does not start with the pendulum at rest and the motor disabled")
    return float(np.mean(before))


def decay_span(rec: Record) -> tuple[float, float] | None:
    """(start, end) [s] of the longest stretch of enabled 0 V commands, if at least DECAY_MIN_S long."""
    zero = rec.enable & (rec.voltage == 0.0)
    best, start = None, None
    for t, z in zip(rec.t_cmd, zero):
        if z and start is None:
            start = t
        elif not z and start is not None:
            if best is None or t - start > best[1] - best[0]:
                best = (start, t)
            start = None
    if start is not None and (best is None or rec.t_cmd[-1] - start > best[1] - best[0]):
        best = (start, float(rec.t_cmd[-1]))
    return best if best is not None and best[1] - best[0] >= DECAY_MIN_S else None


def _initial(t: np.ndarray, y: np.ndarray, t0: float) -> tuple[float, float]:
    """(value, rate) at t0: a cubic through the samples within PRE_S of it; a constant count is at rest."""
    m = np.abs(t - t0) <= PRE_S
    if m.sum() < 5 or np.ptp(y[m]) == 0:
        return float(y[np.argmin(np.abs(t - t0))]), 0.0
    c = np.polyfit(t[m] - t0, y[m], 3)
    return float(c[3]), float(c[2])


def windows(rec: Record, p: RigParams) -> list[Window]:
    """The record's windows: the cart's (WINDOW_S each, where the cart moves) and the free decay's."""
    x, th_meas = calibrated(rec, p)
    th = th_meas - rest_angle(rec, th_meas) + math.pi
    t = rec.t_sample
    applied = np.clip(rec.applied(), -p.driver.v_limit, p.driver.v_limit)
    span = decay_span(rec)
    t_first = float(rec.t_cmd[rec.enable][0])
    spans: list[tuple[str, float, float]] = []
    a = t_first
    while a + WINDOW_S <= t[-1]:
        b = a + WINDOW_S
        if span is not None and b > span[0] and a < span[1]:
            a = float(span[1])
            continue
        spans.append(("cart", a, b))
        a = b
    if span is not None:
        spans.append(("decay", float(span[0]), min(float(span[1]), float(t[-1]))))
    out: list[Window] = []
    k_cart = 0
    for kind, a, b in spans:
        idx = np.nonzero((t > a) & (t <= b))[0]
        if idx.size < 10 or (kind == "cart" and np.ptp(rec.cart_count[idx]) < 5):
            continue
        x0, v0 = _initial(t, x, a)
        th0, w0 = _initial(t, th, a)
        ci = np.nonzero((rec.t_cmd > a) & (rec.t_cmd <= b))[0]
        before = np.nonzero(rec.t_cmd <= a)[0]
        volt0 = float(applied[before[-1]]) if before.size else 0.0
        merged = sorted([(float(rec.t_cmd[i]), 0, float(applied[i])) for i in ci] +
                        [(float(t[j]), 1, float(n)) for n, j in enumerate(idx)])
        events: list[tuple[float, float | None, int]] = []
        last = a
        for te, kind_e, val in merged:
            events.append((te - last, val if kind_e == 0 else None, int(val) if kind_e == 1 else -1))
            last = te
        fit_mask = np.ones(idx.size, bool)
        holdout = False
        if kind == "decay":
            fit_mask = t[idx] <= a + DECAY_FIT_FRACTION * (b - a)
        else:
            holdout = k_cart % HOLDOUT_EVERY == HOLDOUT_EVERY - 1
            k_cart += 1
        out.append(Window(kind, a, (th0, w0, x0, v0), volt0, events, x[idx], th[idx], t[idx], fit_mask, holdout,
                          at_rest=v0 == 0.0 and w0 == 0.0))
    if not any(w.kind == "cart" for w in out):
        raise RecordError("no stretch where the cart moved: nothing to identify the cart from")
    return out


def to_params(start: RigParams, v: dict[str, float]) -> RigParams:
    """The parameter set with the identified combinations ``v`` put into START's physical terms.

    The drive keeps START's R, gear ratio, pulley radius, rotor inertia and Ke/Kt; Kt follows from the force
    per volt, b = b_total - back-EMF damping (if that would be negative: b = 0 and Ke takes all of b_total);
    M = M_total - m - reflected rotor mass; J = m l (L_eq - l) with START's m and l.
    """
    cp, d = start.cartpole, start.drive
    v = {k: float(val) for k, val in v.items()}  # plain floats: the plant's arithmetic is scalar Python
    out_cp, out_d = cp, d
    if "R" in v:  # the current fixed the resistance (and the back-EMF: Ke Kg / r = emf_per_speed)
        d = replace(d, R=v["R"], Ke=v["emf_per_speed"] * d.pulley_radius / d.gear_ratio,
                    Kt=v["emf_per_speed"] * d.pulley_radius / d.gear_ratio * d.Kt / d.Ke)
    if "force_per_volt" in v:
        kt = v["force_per_volt"] * d.R * d.pulley_radius / d.gear_ratio
        ke = kt * d.Ke / d.Kt
        out_d = replace(d, Kt=kt, Ke=ke)
        b = v["b_total"] - out_d.back_emf_damping
        if b < 0:
            out_d = replace(out_d, Ke=v["b_total"] * d.R * d.pulley_radius**2 / (d.gear_ratio**2 * kt))
            b = 0.0
        coulomb = max(0.0, v["coulomb"])
        stiction = coulomb + max(0.0, v["stiction_excess"])
        out_cp = replace(out_cp, M=v["M_total"] - cp.m - d.reflected_mass, b=b, coulomb=coulomb,
                         stiction=stiction if stiction > coulomb else 0.0)
    if "L_eq" in v:
        out_cp = replace(out_cp, J=cp.m * cp.l * (v["L_eq"] - cp.l), pivot_damping=max(0.0, v["pivot_damping"]),
                         pivot_coulomb=max(0.0, v["pivot_coulomb"]))
    return replace(start, cartpole=out_cp, drive=out_d)


def combinations(p: RigParams) -> dict[str, float]:
    """The identifiable combinations of a parameter set (the fit's coordinates), for a start or a truth."""
    cp, d = p.cartpole, p.drive
    return {"M_total": cp.M + d.reflected_mass + cp.m, "force_per_volt": d.force_per_volt,
            "b_total": cp.b + d.back_emf_damping, "coulomb": cp.coulomb,
            "stiction_excess": max(0.0, cp.breakaway - cp.coulomb),
            "L_eq": (cp.J + cp.m * cp.l**2) / (cp.m * cp.l), "pivot_damping": cp.pivot_damping,
            "pivot_coulomb": cp.pivot_coulomb, "R": d.R, "emf_per_speed": d.Ke * d.gear_ratio / d.pulley_radius}


def simulate(p: RigParams, w: Window, y0: tuple[float, float, float, float] | None = None) -> tuple[
        np.ndarray, np.ndarray]:
    """(x [m], theta [rad]) the model ``p`` gives at the window's samples, from its initial state."""
    th0, w0, x0, v0 = (float(v) for v in (y0 or w.y0))
    # the armature's L stays: the plant integrates the current exactly over any step (ETDRK4), and dropping it
    # (a 69 us lag of the force) put M_total 0.2 % and b_total 0.3 % higher in the recovery study
    stop = p.track.length / 2
    plant = Plant(p, theta0=th0, x0=max(-0.999 * stop, min(0.999 * stop, x0)), max_step=MODEL_STEP_S)
    s = plant.s
    s.theta_dot, s.x_dot = w0, v0
    volt = w.v0
    s.current = quasi_static_current(p.drive, volt, v0)
    xs = np.empty(w.x.size)
    ths = np.empty(w.x.size)
    for dt, new_v, j in w.events:
        plant.advance(dt, volt)
        if new_v is not None:
            volt = new_v
        else:
            xs[j], ths[j] = s.x, s.theta
    return xs, ths


def sigmas(p: RigParams) -> tuple[float, float]:
    """Quantisation noise [m], [rad] of the two encoders: resolution / sqrt(12)."""
    return p.encoders.cart_m_per_count / math.sqrt(12), p.encoders.pend_rad_per_count / math.sqrt(12)


def free_decay(w: Window) -> dict[str, Any]:
    """Frequency and decay of the free swing, read off the data: zero crossings and half-cycle peaks.

    Returns the damped angular frequency [rad/s], the peak amplitudes [rad], and which decay law fits
    them better: ``linear`` (dry pivot friction: a fixed loss per half cycle) or ``exponential`` (viscous).
    """
    phi = w.theta - math.pi
    t = w.t
    sgn = np.signbit(phi)
    cross = np.nonzero(sgn[1:] != sgn[:-1])[0]
    if cross.size < 4:
        raise RecordError("the free decay has fewer than two swings: no pendulum frequency to read")
    tc = t[cross] - phi[cross] * (t[cross + 1] - t[cross]) / (phi[cross + 1] - phi[cross])
    half = float(np.median(np.diff(tc)))
    peaks = np.array([np.max(np.abs(phi[cross[i]:cross[i + 1] + 1])) for i in range(cross.size - 1)])
    n = np.arange(peaks.size)
    lin = np.polyfit(n, peaks, 1)
    ex = np.polyfit(n, np.log(peaks), 1)
    r_lin = float(np.sqrt(np.mean((np.polyval(lin, n) - peaks) ** 2)))
    r_exp = float(np.sqrt(np.mean((np.exp(np.polyval(ex, n)) - peaks) ** 2)))
    loss = float(peaks[0] - peaks[-1])
    law = "none" if loss < 0.01 * peaks[0] else ("linear" if r_lin < r_exp else "exponential")
    amp = float(peaks[0])
    w_d = math.pi / half
    return {"omega_rad_s": w_d, "omega_small_swing_rad_s": w_d * (1 + amp**2 / 16), "first_peak_rad": amp,
            "last_peak_rad": float(peaks[-1]), "half_cycles": int(peaks.size), "law": law,
            "rms_linear_rad": r_lin, "rms_exponential_rad": r_exp}


def cart_ratios(rec: Record, start: RigParams) -> dict[str, float]:
    """The first guess of the cart's ratios by equation error: linear least squares of
    V = (M_total/fpv) x_dd + (b_total/fpv) x_dot + (coulomb/fpv) sign(x_dot) on the sliding samples, with
    smoothed derivatives (Savitzky-Golay, 41 ms) and the pendulum's reaction left out."""
    from scipy.signal import savgol_filter

    x, _ = calibrated(rec, start)
    t = rec.t_sample
    dt = float(np.median(np.diff(t)))
    v = savgol_filter(x, 41, 3, deriv=1, delta=dt)
    a = savgol_filter(x, 41, 3, deriv=2, delta=dt)
    idx = np.clip(np.searchsorted(rec.t_cmd, t, side="right") - 1, 0, None)
    volts = np.clip(rec.applied(), -start.driver.v_limit, start.driver.v_limit)[idx]
    use = (np.abs(v) > 0.02) & (t > rec.t_cmd[rec.enable][0])
    if use.sum() < 100:
        raise RecordError("the cart hardly moved (under 0.1 s above 2 cm/s): nothing to identify it from")
    A = np.column_stack([a[use], v[use], np.sign(v[use])])
    coef, *_ = np.linalg.lstsq(A, volts[use], rcond=None)
    return {"M_total/fpv": max(float(coef[0]), 1e-3), "b_total/fpv": max(float(coef[1]), 0.0),
            "coulomb/fpv": max(float(coef[2]), 0.0), "stiction_excess/fpv": 0.0}


def motor_from_current(rec: Record, start: RigParams) -> dict[str, float] | None:
    """The armature resistance R [ohm] and the back-EMF per cart speed k = Ke Kg / r [V s/m] from the driver's
    current: the armature obeys L di/dt = V - R i - k x_dot, and with L/R ~ 70 us against a 10 ms status
    period the current at each status instant is (V - k x_dot) / R. Linear least squares of i on the status
    frame's applied voltage and the cart's speed there (a cubic through the counts around it), twice: the
    second time without the samples beyond 4 robust sigma (speed estimates across a voltage step).

    The force per volt is then Kt Kg / (r R) = (Kt/Ke) k / R: the motor's torque and back-EMF constants are
    one constant in SI units (START's Kt/Ke is kept). This is the cart's absolute scale, which the motion
    alone does not fix (all forces and masses scaled together move the cart alike). None when the record
    has no current or the cart hardly moved while it was sampled.
    """
    from scipy.signal import savgol_filter

    if rec.status_voltage is None or rec.t_status.size == 0:
        return None
    x, _ = calibrated(rec, start)
    t = rec.t_sample
    dt = float(np.median(np.diff(t)))
    v = np.interp(rec.t_status, t, savgol_filter(x, SPEED_WINDOW, 3, deriv=1, delta=dt))
    acc = np.interp(rec.t_status, t, savgol_filter(x, SPEED_WINDOW, 3, deriv=2, delta=dt))
    inside = (rec.t_status > t[0] + 0.05) & (rec.t_status < t[-1] - 0.05) & ~rec.status_limited
    # a voltage change inside the speed's window puts a kink in x that the cubic smooths over: the speed
    # estimate there is biased (by 1-2 % of k in a record of steps); only steady stretches count
    app = rec.applied()
    t_change = rec.t_cmd[1:][np.diff(app) != 0]
    h = (SPEED_WINDOW // 2 + 3) * dt
    inside &= np.searchsorted(t_change, rec.t_status - h, "right") == np.searchsorted(t_change, rec.t_status + h)
    use = inside & (np.abs(v) > CURRENT_MIN_SPEED)
    if use.sum() < CURRENT_MIN_SAMPLES:
        return None
    use = inside
    A = np.column_stack([rec.status_voltage, -v])
    keep = use.copy()
    current = rec.current
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(A[keep], current[keep], rcond=None)
        # the inductance: with V held, L di/dt = -L (k/R) x_dd, so the current runs ahead of the quasi-static
        # (V - k x_dot)/R by (L/R)(k/R) x_dd; while the cart coasts x_dd ~ -(b/M) x_dot, which would pass for
        # back-EMF (+0.06 % of k): START's L/R takes it out
        current = rec.current - start.drive.L * coef[0] * coef[1] * acc
        r = current - A @ coef
        mad = float(np.median(np.abs(r[keep]))) * 1.4826
        keep = use & (np.abs(r) <= 4 * max(mad, 1e-3))
    res = r[keep]
    # neighbouring status samples share their speed estimate's errors: widen by the residuals' correlation
    cov = np.linalg.inv(A[keep].T @ A[keep]) * float(res @ res) / max(1, int(keep.sum()) - 2) * \
        _inflation(res, [res.size]) ** 2
    g, k_over_r = float(coef[0]), float(coef[1])
    sg, sk = math.sqrt(cov[0, 0]), math.sqrt(cov[1, 1])
    ratio = start.drive.Kt / start.drive.Ke
    fpv = ratio * k_over_r
    # k = (k/R) / (1/R); force per volt = ratio (k/R): its error is k/R's
    return {"R": 1.0 / g, "R_std": sg / g**2, "emf_per_speed": k_over_r / g,
            "emf_per_speed_std": abs(k_over_r / g) * math.hypot(sk / k_over_r, sg / g),
            "force_per_volt": fpv, "force_per_volt_std": ratio * sk, "samples": int(keep.sum()),
            "current_rms_a": float(np.sqrt(np.mean(res**2)))}


def _inflation(res: np.ndarray, segments: Sequence[int]) -> float:
    """How much correlated residuals widen the intervals: sqrt(1 + 2 sum rho_k), the residuals' integrated
    autocorrelation over each window (``segments``: residuals per window, in order), summed until rho first
    drops below 0 or MAX_LAG. White residuals give 1."""
    num = den = 0.0
    acc = np.zeros(MAX_LAG + 1)
    a = 0
    for n in segments:
        r = res[a:a + n] - np.mean(res[a:a + n]) if n else res[a:a]
        a += n
        if n < 3:
            continue
        den += float(r @ r)
        for k in range(1, min(MAX_LAG, n - 1) + 1):
            acc[k] += float(r[:-k] @ r[k:])
    if den <= 0:
        return 1.0
    tau = 1.0
    for k in range(1, MAX_LAG + 1):
        rho = acc[k] / den
        if rho <= 0:
            break
        tau += 2 * rho
    num = tau
    return math.sqrt(num)


def _grouped_jacobian(fun: Any, groups: list[np.ndarray], steps: np.ndarray, hi: np.ndarray,
                      owners: dict[int, np.ndarray]) -> Any:
    """A forward-difference Jacobian of ``fun`` that perturbs each group of unknowns in one evaluation
    (a window's own initial speeds move only its own residuals, so all windows' go together)."""
    cache: dict[bytes, np.ndarray] = {}

    def f(x: np.ndarray) -> np.ndarray:
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = fun(x)
        return cache[key]

    def jac(x: np.ndarray) -> np.ndarray:
        f0 = f(x)
        J = np.zeros((f0.size, x.size))
        for g in groups:
            h = steps[g] * np.maximum(1.0, np.abs(x[g]))
            h = np.where(x[g] + h > hi[g], -h, h)
            xp = x.copy()
            xp[g] += h
            df = fun(xp) - f0
            if g.size == 1:
                J[:, g[0]] = df / h[0]
            else:  # each column keeps only the rows it owns: those that moved, by the block structure
                for i, hi_ in zip(g, h):
                    J[:, i] = np.where(owners[int(i)], df / hi_, 0.0)
        return J

    return f, jac


def _solve(fun: Any, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, scale: np.ndarray, *,
           steps: np.ndarray, groups: list[np.ndarray] | None = None,
           owners: dict[int, np.ndarray] | None = None) -> Any:
    """Bounded, robust (soft-L1, 3 quanta) trust-region least squares with a grouped FD Jacobian."""
    x0 = np.clip(x0, lo + 1e-9 * scale, hi - 1e-9 * scale)
    groups = groups or [np.array([i]) for i in range(x0.size)]
    f, jac = _grouped_jacobian(fun, groups, steps, hi, owners or {})
    return least_squares(f, x0, jac=jac, bounds=(lo, hi), x_scale="jac", loss="soft_l1", f_scale=ROBUST_SCALE,
                         xtol=1e-6, ftol=1e-6, max_nfev=MAX_ITERATIONS, tr_solver="exact", verbose=VERBOSE)


def _std(res: Any, n_params: int) -> np.ndarray:
    """Standard errors of the first ``n_params`` unknowns (the others marginalised): s^2 (J^T J)^-1."""
    r = res.fun
    jac = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
    dof = max(1, r.size - jac.shape[1])
    s2 = float(r @ r) / dof
    jtj = jac.T @ jac
    try:
        cov = np.linalg.pinv(jtj) * s2
    except np.linalg.LinAlgError:  # pragma: no cover
        return np.full(n_params, math.inf)
    return np.sqrt(np.clip(np.diag(cov), 0.0, None))[:n_params]


def identify(rec: Record, start: RigParams, *, should_stop: Any = lambda: False) -> tuple[Fit, list[Window]]:
    """Fit the rig's combinations to ``rec``; START gives the calibration, the split and the first guess.
    ``should_stop()`` is asked before every model evaluation: True raises :class:`FitInterruptedError`."""
    ws = windows(rec, start)
    sx, sth = sigmas(start)
    g = start.cartpole.g
    cart_ws = [w for w in ws if w.kind == "cart" and not w.holdout]
    if len(cart_ws) > MAX_FIT_WINDOWS:
        pick = np.unique(np.linspace(0, len(cart_ws) - 1, MAX_FIT_WINDOWS).round().astype(int))
        cart_ws = [cart_ws[i] for i in pick]
    decay_ws = [w for w in ws if w.kind == "decay"]
    guess = combinations(start)
    fit = Fit(values=dict(guess), std={k: math.nan for k in guess})
    nfev = 0
    if decay_ws:
        fit.decay = free_decay(decay_ws[0])
        fit.values["L_eq"] = g / fit.decay["omega_small_swing_rad_s"] ** 2
    else:
        fit.notes.append("no free decay in the record: L_eq and the pivot friction are START's")

    def pendulum_stage() -> int:
        """The pendulum on the free decay (and the swing's initial state, 2 more unknowns); evaluations."""
        w = decay_ws[0]
        pn = list(PEND)
        l_min = start.cartpole.l * 1.0001

        def pend_res(vec: np.ndarray) -> np.ndarray:
            if should_stop():
                raise FitInterruptedError("stopped during the fit of the pendulum")
            p = to_params(start, {**fit.values, **dict(zip(pn, vec[:3]))})
            th0, w0, x0_, v0 = w.y0
            _, th = simulate(p, w, (th0 + vec[3], w0 + vec[4], x0_, v0))
            return ((th - w.theta) / sth)[w.fit_mask]

        x0 = np.array([max(fit.values["L_eq"], l_min * 1.01), fit.values["pivot_damping"],
                       fit.values["pivot_coulomb"], 0.0, 0.0])
        lo = np.array([l_min, 0.0, 0.0, -0.05, -0.5])
        hi = np.array([100.0, 1.0, 1.0, 0.05, 0.5])
        scale = np.array([0.01, 1e-4, 1e-4, 1e-3, 1e-2])
        res = _solve(pend_res, x0, lo, hi, scale, steps=np.full(5, 1e-4))
        fit.values.update(dict(zip(pn, res.x[:3])))
        infl = _inflation(res.fun, [res.fun.size])
        fit.inflation["decay"] = infl
        fit.std.update(dict(zip(pn, _std(res, 5)[:3] * infl)))
        fit.residual_rms["decay_theta_quanta"] = float(np.sqrt(np.mean(res.fun**2)))
        w.y0 = (w.y0[0] + res.x[3], w.y0[1] + res.x[4], w.y0[2], w.y0[3])
        return int(res.nfev + res.njev * 5)

    # stage 2: the cart's scale from the driver's current (else START's, and fitted), then the cart
    ratios = cart_ratios(rec, start)
    fit.ratios = dict(ratios)
    motor = motor_from_current(rec, start)
    if motor is not None:
        fit.motor = motor
        fit.values.update({"R": motor["R"], "emf_per_speed": motor["emf_per_speed"]})
        fit.std.update({"R": motor["R_std"], "emf_per_speed": motor["emf_per_speed_std"]})
    else:
        fit.notes.append("no driver current with the cart moving: the cart's absolute scale rests on the "
                         "pendulum's reaction with START's m l (weakly determined)")
    fpv_known = motor["force_per_volt"] if motor is not None else None
    n0 = 4 if fpv_known is not None else 5  # the cart's global unknowns: the ratios (and the scale)
    m_min = start.cartpole.m + start.drive.reflected_mass + 0.01

    def cart_values(vec: np.ndarray) -> dict[str, float]:
        fpv, r = (fpv_known, vec[:4]) if fpv_known is not None else (float(vec[0]), vec[1:5])
        return {"force_per_volt": fpv, "M_total": max(m_min, r[0] * fpv), "b_total": r[1] * fpv,
                "coulomb": r[2] * fpv, "stiction_excess": r[3] * fpv}

    nw = len(cart_ws)

    def cart_res(vec: np.ndarray) -> np.ndarray:
        if should_stop():
            raise FitInterruptedError("stopped during the fit of the cart")
        p = to_params(start, {**fit.values, **cart_values(vec)})
        out = []
        for k, w in enumerate(cart_ws):  # each window's cart and swing speed at its start are unknowns too
            th0, w0, x0_, v0 = w.y0
            # a window that starts at rest (a constant count) stays so: its speeds are known to be 0
            dv, dw = (0.0, 0.0) if w.at_rest else (vec[n0 + k], vec[n0 + nw + k])
            x, _ = simulate(p, w, (th0, w0 + dw, x0_, v0 + dv))
            out.append(((x - w.x) / sx)[w.fit_mask])
        return np.concatenate(out)

    first = slice(5 - n0, 5)  # the scale's entry drops out when the current fixes it
    x0 = np.concatenate([[guess["force_per_volt"], ratios["M_total/fpv"], ratios["b_total/fpv"],
                          ratios["coulomb/fpv"], max(ratios["stiction_excess/fpv"], 0.02)][first], np.zeros(2 * nw)])
    lo = np.concatenate([[1e-3, 1e-3, 0.0, 0.0, 0.0][first], np.full(nw, -0.3), np.full(nw, -2.0)])
    hi = np.concatenate([[1e3, 1e3, 1e3, 10.0, 10.0][first], np.full(nw, 0.3), np.full(nw, 2.0)])
    scale = np.concatenate([[0.5, 0.1, 1.0, 0.1, 0.1][first], np.full(nw, 0.005), np.full(nw, 0.05)])
    steps = np.concatenate([[1e-4, 1e-4, 1e-4, 1e-3, 5e-3][first], np.full(2 * nw, 1e-4)])
    owners: dict[int, np.ndarray] = {}
    r0 = 0
    sizes = [int(w.fit_mask.sum()) for w in cart_ws]
    total = sum(sizes)
    for k, n in enumerate(sizes):
        own = np.zeros(total, bool)
        own[r0:r0 + n] = True
        owners[n0 + k] = owners[n0 + nw + k] = own
        r0 += n
    groups = [np.array([i]) for i in range(n0)] + [np.arange(n0, n0 + nw), np.arange(n0 + nw, n0 + 2 * nw)]
    if decay_ws:  # the cart's windows swing the pendulum: the cart needs its length first (the decay's
        # frequency gives it only to 1-2 % at a swing of 1 rad, and that moved M_total by +0.4 %)
        fit.values.update(cart_values(x0))
        nfev += pendulum_stage()
    res = _solve(cart_res, x0, lo, hi, scale, steps=steps, groups=groups, owners=owners)
    nfev += res.nfev + res.njev * len(groups)
    fit.values.update(cart_values(res.x))
    for k, w in enumerate(cart_ws):
        w.y0 = (w.y0[0], w.y0[1] + res.x[n0 + nw + k], w.y0[2], w.y0[3] + res.x[n0 + k])
    infl = _inflation(res.fun, sizes)
    fit.inflation["cart"] = infl
    std = _std(res, n0) * infl
    if fpv_known is not None:
        fpv, fpv_std, r_vals, r_std = fpv_known, motor["force_per_volt_std"], res.x[:4], std[:4]
    else:
        fpv, fpv_std, r_vals, r_std = float(res.x[0]), float(std[0]), res.x[1:5], std[1:5]
    fit.ratios = {k: float(v) for k, v in zip(CART_FIT[1:], r_vals)}
    fit.ratios_std = {k: float(v) for k, v in zip(CART_FIT[1:], r_std)}
    rel = fpv_std / fpv  # the scale's relative error carries into every absolute figure
    for k, ratio, rs in zip(("M_total", "b_total", "coulomb", "stiction_excess"), r_vals, r_std):
        fit.std[k] = abs(fit.values[k]) * math.hypot(rel, rs / ratio) if ratio else float(rs * fpv)
    fit.std["force_per_volt"] = float(fpv_std)
    fit.residual_rms["cart_x_quanta"] = float(np.sqrt(np.mean(res.fun**2)))

    # stage 5: the pendulum again, under the fitted cart
    if decay_ws:
        nfev += pendulum_stage()
    fit.evaluations = nfev
    return fit, ws


def validate(p: RigParams, ws: Sequence[Window]) -> dict[str, Any]:
    """The model ``p`` on the held-out data: RMS and max error in x [m] and theta [rad], and the traces."""
    ex: list[np.ndarray] = []
    eth: list[np.ndarray] = []
    traces = []
    for w in ws:
        if w.kind == "cart" and not w.holdout:
            continue
        x, th = simulate(p, w)
        keep = np.ones(w.x.size, bool) if w.kind == "cart" else ~w.fit_mask
        ex.append((x - w.x)[keep])
        eth.append((th - w.theta)[keep])
        traces.append((w, x, th, keep))
    if not ex:
        return {"windows": 0}
    e_x, e_th = np.concatenate(ex), np.concatenate(eth)
    return {"windows": len(traces), "samples": int(e_x.size), "x_rms_m": float(np.sqrt(np.mean(e_x**2))),
            "x_max_m": float(np.max(np.abs(e_x))), "theta_rms_rad": float(np.sqrt(np.mean(e_th**2))),
            "theta_max_rad": float(np.max(np.abs(e_th))), "_traces": traces}

"""Controller design: LQR (continuous and discrete at the loop rate), Kalman gain, sanity checks.

All through python-control: ``lqr`` for the continuous gain, ``c2d`` (zero-order hold) + ``dlqr`` for
the gain the loop runs, ``dlqe`` for the steady-state Kalman filter. A design that is not
controllable, not observable, or whose closed loop is not stable raises :class:`DesignError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.control.catch import CatchRegion, region_from_report, region_report
from hil.control.disturbance import DisturbanceObserver, make_observer, observer_from_report, observer_report
from hil.control.model import STATE_NAMES, LinearModel, drive_equivalent, force_model, linear_model
from hil.errors import DesignError
from hil.params import RigParams


@dataclass(frozen=True)
class Design:
    """Everything the controller needs, and the figures ``hil design`` reports.

    K_c: continuous LQR gain (u = -K x); K_d: discrete gain at ``dt``; Ad, Bd: the zero-order-hold
    discretisation; G_d: how a force disturbance [N] enters per sample; Qn, Rn: Kalman process and
    measurement covariances; L_pred: Kalman predictor gain (python-control's ``dlqe``); K_f: the
    measurement-update gain the filter converges to; P: steady prior covariance.

    Friction compensation (docs/friction.md): ``friction`` is ``observer`` (``observer`` holds the filter
    augmented with a force on the cart, whose estimate the controller cancels), ``feedforward`` (the
    controller adds ``coulomb_v`` [V] in the direction of the estimated cart velocity once it exceeds
    ``ff_deadband`` [m/s]) or ``none``.
    """

    model: LinearModel
    dt: float
    Q: np.ndarray
    R: np.ndarray
    K_c: np.ndarray
    K_d: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray
    G_d: np.ndarray
    Qn: np.ndarray
    Rn: np.ndarray
    L_pred: np.ndarray
    K_f: np.ndarray
    P: np.ndarray
    poles_c: np.ndarray
    poles_d: np.ndarray
    estimator_poles: np.ndarray
    friction: str = "none"
    observer: DisturbanceObserver | None = None
    coulomb_v: float = 0.0
    ff_deadband: float = 0.0
    catch: CatchRegion | None = None  # where the controller arms (hil.app.catch_region); None: limits.catch_angle

    @property
    def state_names(self) -> tuple[str, ...]:
        """State names in order."""
        return STATE_NAMES


def controllable(A: np.ndarray, B: np.ndarray) -> bool:
    """True when the controllability matrix [B, AB, A^2B, ...] has full rank."""
    import control

    return bool(np.linalg.matrix_rank(control.ctrb(A, B)) == A.shape[0])


def observable(A: np.ndarray, C: np.ndarray) -> bool:
    """True when the observability matrix [C; CA; CA^2; ...] has full rank."""
    import control

    return bool(np.linalg.matrix_rank(control.obsv(A, C)) == A.shape[0])


def lqr_continuous(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Continuous LQR gain K minimising the integral of x'Qx + u'Ru (python-control ``lqr``)."""
    import control

    K, _S, _E = control.lqr(A, B, Q, R)
    return np.asarray(K)


def discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation at period ``dt`` [s] (python-control ``c2d``)."""
    import control

    n = A.shape[0]
    sysd = control.c2d(control.ss(A, B, np.eye(n), np.zeros((n, B.shape[1]))), dt, method="zoh")
    return np.asarray(sysd.A), np.asarray(sysd.B)


def lqr_discrete(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQR gain for x[k+1] = Ad x[k] + Bd u[k] (python-control ``dlqr``)."""
    import control

    K, _S, _E = control.dlqr(Ad, Bd, Q, R)
    return np.asarray(K)


def disturbance_input(p: RigParams, kind: str) -> np.ndarray:
    """Column through which a force on the cart [N] enters the model of input ``kind``."""
    if kind == "voltage":
        return force_model(drive_equivalent(p.cartpole, p.drive)).B
    if kind == "acceleration":
        # an acceleration-commanded cart rejects forces; the pendulum still feels a/(M+m)
        return linear_model(p, "acceleration").B / (p.cartpole.M + p.cartpole.m)
    return force_model(p.cartpole).B


def measurement_noise(p: RigParams) -> np.ndarray:
    """Measurement covariance of [theta, x] from encoder quantisation: (resolution^2 / 12) * scale^2."""
    s = p.estimator.meas_noise_scale
    return np.diag([
        (p.encoders.pend_rad_per_count * s) ** 2 / 12.0,
        (p.encoders.cart_m_per_count * s) ** 2 / 12.0,
    ])


def make_design(
    p: RigParams,
    *,
    kind: str | None = None,
    rate: float | None = None,
    q: tuple[float, ...] | None = None,
    r: float | None = None,
) -> Design:
    """Design the LQR and Kalman filter for rig ``p``; raise :class:`DesignError` if it must not run.

    Parameters
    ----------
    p : RigParams
        The rig.
    kind : str, optional
        Input kind: ``force`` [N], ``acceleration`` [m/s^2] or ``voltage`` [V]; default ``p.control.input``.
    rate : float, optional
        Loop rate [Hz]; default ``p.control.rate``.
    q : tuple of 4 floats, optional
        Diagonal of Q on [theta, theta_dot, x, x_dot]; default ``p.control.q``.
    r : float, optional
        R [1/unit(u)^2]; default ``p.control.r``.
    """
    import control

    kind = kind or p.control.input
    rate = rate or p.control.rate
    if not rate > 0:
        raise DesignError(f"loop rate must be > 0 Hz, got {rate}")
    dt = 1.0 / rate
    Q = np.diag(np.asarray(q if q is not None else p.control.q, dtype=float))
    R = np.atleast_2d(float(r if r is not None else p.control.r))
    if Q.shape != (4, 4) or np.any(np.diag(Q) < 0) or not R[0, 0] > 0:
        raise DesignError("Q must be a non-negative diagonal of 4 and R must be > 0")
    model = linear_model(p, kind)
    if not controllable(model.A, model.B):
        raise DesignError(f"the {kind}-input model is not controllable")
    if not observable(model.A, model.C):
        raise DesignError(f"the {kind}-input model is not observable from [theta, x]")
    try:
        K_c = lqr_continuous(model.A, model.B, Q, R)
    except Exception as err:  # python-control raises several kinds for a non-stabilisable weight
        raise DesignError(f"continuous LQR failed: {err}") from err
    Ad, Bd = discretise(model.A, model.B, dt)
    _, G_d = discretise(model.A, disturbance_input(p, kind), dt)
    try:
        K_d = lqr_discrete(Ad, Bd, Q, R)
    except Exception as err:
        raise DesignError(f"discrete LQR failed: {err}") from err
    poles_c = np.linalg.eigvals(model.A - model.B @ K_c)
    poles_d = np.linalg.eigvals(Ad - Bd @ K_d)
    if not np.all(poles_c.real < 0):
        raise DesignError(f"continuous closed loop is not stable: poles {poles_c}")
    if not np.all(np.abs(poles_d) < 1):
        raise DesignError(f"discrete closed loop is not stable: |poles| {np.abs(poles_d)}")
    Qn = np.atleast_2d(p.estimator.force_noise**2)
    Rn = measurement_noise(p)
    C = model.C
    L_pred, P, est_poles = control.dlqe(Ad, G_d, C, Qn, Rn)
    L_pred, P = np.asarray(L_pred), np.asarray(P)
    K_f = P @ C.T @ np.linalg.inv(C @ P @ C.T + Rn)
    est_poles = np.asarray(est_poles)
    if not np.all(np.abs(est_poles) < 1):
        raise DesignError(f"Kalman filter is not stable: |poles| {np.abs(est_poles)}")
    friction = p.control.friction if kind == "voltage" else "none"
    observer = None
    coulomb_v = ff_deadband = 0.0
    if friction == "observer":
        observer = make_observer(model.A, model.B, disturbance_input(p, kind), C, dt,
                                 force_noise=p.estimator.force_noise,
                                 drift_noise=p.estimator.disturbance_drift * float(np.sqrt(dt)),
                                 Rn=Rn)
    elif friction == "feedforward":
        coulomb_v, ff_deadband = feedforward_terms(p, P)
    return Design(
        model=model, dt=dt, Q=Q, R=R, K_c=K_c, K_d=K_d, Ad=Ad, Bd=Bd, G_d=G_d, Qn=G_d @ Qn @ G_d.T,
        Rn=Rn, L_pred=L_pred, K_f=K_f, P=P, poles_c=poles_c, poles_d=poles_d, estimator_poles=est_poles,
        friction=friction, observer=observer, coulomb_v=coulomb_v, ff_deadband=ff_deadband,
    )


FF_DEADBAND_SIGMAS = 3.0  # the feed-forward's deadband in standard deviations of the cart velocity estimate


def feedforward_terms(p: RigParams, P: np.ndarray) -> tuple[float, float]:
    """The friction feed-forward: the Coulomb force as a voltage [V], and its deadband [m/s].

    The voltage is ``cartpole.coulomb`` / force per volt (the design's own figure for the friction). The
    deadband is :data:`FF_DEADBAND_SIGMAS` standard deviations of the filter's cart velocity estimate (its
    steady prior covariance): below that, the sign of the estimate is quantisation noise and switching on
    it would chatter.
    """
    return p.cartpole.coulomb / p.drive.force_per_volt, FF_DEADBAND_SIGMAS * float(np.sqrt(P[3, 3]))


def _cplx(z: np.ndarray) -> list[list[float]]:
    return [[float(v.real), float(v.imag)] for v in np.sort_complex(np.asarray(z, dtype=complex))]


def design_report(d: Design) -> dict[str, object]:
    """The design as plain data (what ``hil design --json`` prints)."""
    return {
        "states": list(STATE_NAMES),
        "outputs": ["theta", "x"],
        "input": d.model.input,
        "input_unit": d.model.input_unit,
        "rate_hz": 1.0 / d.dt,
        "A": d.model.A.tolist(),
        "B": d.model.B.tolist(),
        "C": d.model.C.tolist(),
        "D": d.model.D.tolist(),
        "Q": np.diag(d.Q).tolist(),
        "R": float(d.R[0, 0]),
        "K_continuous": d.K_c.ravel().tolist(),
        "K_discrete": d.K_d.ravel().tolist(),
        "Ad": d.Ad.tolist(),
        "Bd": d.Bd.tolist(),
        "poles_continuous": _cplx(d.poles_c),
        "poles_discrete": _cplx(d.poles_d),
        "kalman_gain": d.K_f.tolist(),
        "kalman_predictor_gain": d.L_pred.tolist(),
        "kalman_poles": _cplx(d.estimator_poles),
        "kalman_covariance": d.P.tolist(),
        "process_noise": d.Qn.tolist(),
        "measurement_noise": d.Rn.tolist(),
        "disturbance_input": d.G_d.tolist(),
        "controllable": True,
        "observable": True,
        "friction": {"mode": d.friction, "coulomb_v": d.coulomb_v, "feedforward_deadband_m_s": d.ff_deadband,
                     "observer": observer_report(d.observer) if d.observer is not None else None},
        "catch_region": region_report(d.catch) if d.catch is not None else None,
    }


def design_from_report(rep: dict) -> Design:
    """Rebuild a :class:`Design` from :func:`design_report` output (``hil design --json``), checked.

    A frozen design runs exactly the gains that were reviewed, and needs no python-control at start-up.
    :class:`DesignError` when a field is missing, malformed, or the closed loop or filter is not stable.
    """
    try:
        arr = {k: np.asarray(rep[k], dtype=float) for k in (
            "A", "B", "C", "D", "Q", "K_continuous", "K_discrete", "Ad", "Bd", "kalman_gain",
            "kalman_predictor_gain", "kalman_covariance", "process_noise", "measurement_noise", "disturbance_input")}
        dt = 1.0 / float(rep["rate_hz"])
        R = np.atleast_2d(float(rep["R"]))
        kind = str(rep["input"])
    except (KeyError, TypeError, ValueError) as err:
        raise DesignError(f"not a design report: {err}") from None
    shapes = {"A": (4, 4), "B": (4, 1), "C": (2, 4), "Ad": (4, 4), "Bd": (4, 1), "kalman_gain": (4, 2),
              "kalman_covariance": (4, 4), "process_noise": (4, 4), "measurement_noise": (2, 2)}
    for key, shape in shapes.items():
        if arr[key].shape != shape or not np.all(np.isfinite(arr[key])):
            raise DesignError(f"design report: {key} must be a finite {shape[0]}x{shape[1]} matrix")
    if arr["K_discrete"].size != 4 or not np.all(np.isfinite(arr["K_discrete"])):
        raise DesignError("design report: K_discrete must be 4 finite numbers")
    K_d = arr["K_discrete"].reshape(1, 4)
    poles_d = np.linalg.eigvals(arr["Ad"] - arr["Bd"] @ K_d)
    if not np.all(np.abs(poles_d) < 1):
        raise DesignError(f"design report: the discrete closed loop is not stable (|poles| {np.abs(poles_d)})")
    est = np.linalg.eigvals((np.eye(4) - arr["kalman_gain"] @ arr["C"]) @ arr["Ad"])
    if not np.all(np.abs(est) < 1):
        raise DesignError("design report: the Kalman filter is not stable")
    model = LinearModel(A=arr["A"], B=arr["B"], C=arr["C"], D=arr["D"].reshape(2, 1), input=kind)
    K_c = arr["K_continuous"].reshape(1, 4)
    fr = rep.get("friction") or {"mode": "none"}
    try:
        mode = str(fr["mode"])
        coulomb_v, ff_deadband = float(fr.get("coulomb_v", 0.0)), float(fr.get("feedforward_deadband_m_s", 0.0))
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise DesignError(f"design report: friction: {err}") from None
    if mode not in ("observer", "feedforward", "none"):
        raise DesignError(f"design report: unknown friction mode {mode!r}")
    observer = observer_from_report(fr.get("observer") or {}) if mode == "observer" else None
    try:
        catch = region_from_report(rep["catch_region"]) if rep.get("catch_region") else None
    except ValueError as err:
        raise DesignError(f"design report: {err}") from None
    return Design(model=model, dt=dt, Q=np.diag(arr["Q"]), R=R, K_c=K_c, K_d=K_d, Ad=arr["Ad"], Bd=arr["Bd"],
                  G_d=arr["disturbance_input"].reshape(4, -1), Qn=arr["process_noise"], Rn=arr["measurement_noise"],
                  L_pred=arr["kalman_predictor_gain"], K_f=arr["kalman_gain"], P=arr["kalman_covariance"],
                  poles_c=np.linalg.eigvals(arr["A"] - arr["B"] @ K_c), poles_d=poles_d, estimator_poles=est,
                  friction=mode, observer=observer, coulomb_v=coulomb_v, ff_deadband=ff_deadband, catch=catch)

"""The rig's physics: the nonlinear cart-pole with friction, driven by a DC motor through gearbox and pinion.

This is the truth the controller cannot see. The equations are the seeds' Newton-Euler form with
cart friction (seed 001, unlinearised), plus dry friction at the cart and friction at the pivot:

    (M + m) x_dd + b x_dot + m l theta_dd cos(theta) - m l theta_dot^2 sin(theta) = F - F_c
    (J + m l^2) theta_dd - m g l sin(theta) = -m l x_dd cos(theta) - B_p theta_dot - T_c

with theta from upright (positive: top leans to +x). F_c = coulomb sign(x_dot) while the cart slides;
a resting cart stays at rest (x_dd = 0) while the force needed to hold it is at most the breakaway
force (stiction). T_c = pivot_coulomb sign(theta_dot) likewise, and a resting pivot sticks while the
torque needed to hold it is at most pivot_coulomb. Sticking is exact: the velocity is exactly 0 and
the position does not move, because the integrator locates every velocity zero crossing of a
sliding cart or pivot inside its step and decides there whether it sticks or reverses.

The motor puts F = Kg Kt i / r on the cart and its rotor adds Jm Kg^2 / r^2 to the cart's inertia;
the armature obeys L di/dt = V - R i - Ke Kg x_dot / r (with L = 0 the current follows at once). A
current-limited amplifier keeps |i| <= current_limit by lowering the voltage it applies. End stops at
+-track/2 stop the cart dead: an inelastic impact whose impulse also kicks the pendulum.

Integration: each substep (``max_step`` at most) is one step of the Cox-Matthews exponential RK4
(ETDRK4) on the state (theta, theta_dot, x, x_dot, i). For the mechanics it is the classical RK4; for
the current it is exact for the stiff electrical pole (L/R = 69 us against 0.25 ms substeps, where
classical RK4 on i would be unstable: h R / L = 3.6 > 2.785) and it takes the back-EMF at every stage.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from firmware_sim import accel
from hil.params import CartPole, Drive, RigParams

# state: (theta [rad], theta_dot [rad/s], x [m], x_dot [m/s])
State = tuple[float, float, float, float]
# state with the armature current: (theta, theta_dot, x, x_dot, i [A])
Full = tuple[float, float, float, float, float]

MAX_EVENTS = 8  # stick/slip mode changes handled inside one substep; more is a numerical pathology


class Coefficients(NamedTuple):
    """The constants of the equations of motion, computed once from the parameters.

    a11 = M + M_extra + m [kg]; ml = m l [kg m]; jp = J + m l^2 [kg m^2]; mgl = m g l [N m]; b [N s/m].
    """

    a11: float
    ml: float
    jp: float
    mgl: float
    b: float


class Friction(NamedTuple):
    """Dry and pivot friction: coulomb [N], breakaway [N] (>= coulomb), pivot_damping [N m s/rad],
    pivot_coulomb [N m] (also the pivot's breakaway torque)."""

    coulomb: float = 0.0
    breakaway: float = 0.0
    pivot_damping: float = 0.0
    pivot_coulomb: float = 0.0


NO_FRICTION = Friction()


def coefficients(cp: CartPole, extra_cart_mass: float = 0.0) -> Coefficients:
    """Coefficients of the cart-pole; ``extra_cart_mass`` [kg] moves with the cart only (reflected rotor)."""
    ml = cp.m * cp.l
    return Coefficients(a11=cp.M + extra_cart_mass + cp.m, ml=ml, jp=cp.J + ml * cp.l, mgl=ml * cp.g, b=cp.b)


def friction(cp: CartPole) -> Friction:
    """The friction figures of the cart-pole."""
    return Friction(cp.coulomb, cp.breakaway, cp.pivot_damping, cp.pivot_coulomb)


def _sign(v: float) -> int:
    return (v > 0) - (v < 0)


def accelerations(c: Coefficients, theta: float, theta_dot: float, x_dot: float, force: float) -> tuple[float, float]:
    """(theta_dd [rad/s^2], x_dd [m/s^2]) of the nonlinear cart-pole under cart force ``force`` [N], no dry friction.

    Solves [[M+m, ml cos], [ml cos, J+ml^2]] [x_dd, theta_dd] = [F - b x_dot + ml theta_dot^2 sin, m g l sin].
    """
    return mode_accelerations(c, NO_FRICTION, theta, theta_dot, x_dot, force, 1, 1)


def _loads(c: Coefficients, fr: Friction, theta: float, theta_dot: float, x_dot: float,
           force: float) -> tuple[float, float, float]:
    """(cos theta, r1, r2): the right-hand sides without the dry friction terms [N], [N m]."""
    s, co = math.sin(theta), math.cos(theta)
    r1 = force - c.b * x_dot + c.ml * theta_dot * theta_dot * s
    r2 = c.mgl * s - fr.pivot_damping * theta_dot
    return co, r1, r2


def mode_accelerations(c: Coefficients, fr: Friction, theta: float, theta_dot: float, x_dot: float, force: float,
                       cart: int, pivot: int) -> tuple[float, float]:
    """(theta_dd, x_dd) in a stick/slip mode: ``cart``/``pivot`` is 0 when held at rest, else the sliding direction.

    A held degree of freedom has zero acceleration (its constraint force does not enter the other's
    equation beyond that); a sliding one feels its dry friction against the direction of motion.
    """
    co, r1, r2 = _loads(c, fr, theta, theta_dot, x_dot, force)
    a12 = c.ml * co
    r1 -= fr.coulomb * cart
    r2 -= fr.pivot_coulomb * pivot
    if cart and pivot:
        det = c.a11 * c.jp - a12 * a12
        return (c.a11 * r2 - a12 * r1) / det, (c.jp * r1 - a12 * r2) / det
    if cart:
        return 0.0, r1 / c.a11
    if pivot:
        return r2 / c.jp, 0.0
    return 0.0, 0.0


Accel = Callable[[float, float, float, float, float, float, int, int], tuple[float, float]]


def compile_accelerations(c: Coefficients, fr: Friction, drive: Drive, i_limit: float) -> Accel:
    """``accel(theta, theta_dot, x_dot, current, voltage, disturbance, cart, pivot) -> (theta_dd, x_dd)``.

    The same arithmetic, in the same order, as :func:`mode_accelerations` under the drive's force
    (``Plant._force``), with every constant bound once: the integrator calls it four times a step.
    """
    a11, ml, jp, mgl, b = c
    coulomb, pd, pc = fr.coulomb, fr.pivot_damping, fr.pivot_coulomb
    kf, ke, R = motor_force(drive, 1.0), back_emf(drive, 1.0), drive.R
    quasi_static, limited = drive.L == 0, i_limit > 0
    sin, cos = math.sin, math.cos

    def accel(th: float, w: float, v: float, i: float, voltage: float, disturbance: float, cart: int,
              pivot: int) -> tuple[float, float]:
        if quasi_static:
            i = (voltage - ke * v) / R
            if limited:
                i = max(-i_limit, min(i_limit, i))
        s = sin(th)
        r1 = kf * i + disturbance - b * v + ml * w * w * s
        r2 = mgl * s - pd * w
        a12 = ml * cos(th)
        r1 -= coulomb * cart
        r2 -= pc * pivot
        if cart and pivot:
            det = a11 * jp - a12 * a12
            return (a11 * r2 - a12 * r1) / det, (jp * r1 - a12 * r2) / det
        if cart:
            return 0.0, r1 / a11
        if pivot:
            return r2 / jp, 0.0
        return 0.0, 0.0

    return accel


Step = Callable[[Full, float, float, float], Full]
# run(state, dt, voltage, disturbance) -> substeps left (see :func:`compile_free_steps`)
Run = Callable[["PlantState", float, float, float], int]


def compile_free_step(c: Coefficients, fr: Friction, drive: Drive, i_limit: float,
                      phis: Callable[[float], tuple[float, ...]]) -> Step:
    """``step(y, h, voltage, disturbance) -> y_new``: :meth:`Plant._step` for a plant without dry friction
    while both joints move (modes (+-1, +-1)), the accelerations written out in each stage.

    The same arithmetic in the same order as ``_step`` with :func:`compile_accelerations` (the dry
    terms are zero here); it spares the four calls a step, the largest cost left in the integrator.
    ``phis(h)`` gives the electrical pole's exponential and phi factors (``Plant._phis``). The current
    limit is applied by comparisons that give what :func:`clamp` gives (NaN becomes the limit, as there).
    The function is generated (:func:`free_step_source`) for this plant: the constants are literals and
    the branches on the inductance and the current limit are decided once, not in every stage.
    """
    return compile_free_steps(c, fr, drive, i_limit, phis, math.inf, 1.0)[0]


def compile_free_steps(c: Coefficients, fr: Friction, drive: Drive, i_limit: float,
                       phis: Callable[[float], tuple[float, ...]], x_stop: float, max_step: float,
                       cache: dict[float, tuple[float, ...]] | None = None) -> tuple[Step, Run]:
    """(``step`` of :func:`compile_free_step`, ``run``): ``run(s, dt, voltage, disturbance)`` is
    :meth:`Plant.advance`'s frictionless part on the :class:`PlantState` ``s``, the substeps of ``step``
    written out in one loop (one call a ``dt`` [s], not one a substep, the state in locals).

    It takes ``ceil(dt / max_step)`` equal substeps and stops after the first that leaves the travel
    (-``x_stop``, ``x_stop``) [m], writes the state, time and flags back and returns the substeps left:
    -1 when it took them all inside the travel, else how many the general substeps must still take after
    the end stop (0 and more). The same arithmetic in the same order as ``step`` taken substep by substep.
    ``cache`` is ``phis``'s own cache of factors by h (``Plant._phi_cache``), looked up before calling it.
    """
    cache = {} if cache is None else cache
    scope: dict[str, object] = {"sin": math.sin, "cos": math.cos, "ceil": math.ceil, "nan": math.nan, "inf": math.inf}
    src = free_step_source(c, fr, drive, i_limit, x_stop=x_stop, max_step=max_step)
    exec(compile(src, "<free step>", "exec"), scope)
    step, run = scope["make"](phis, cache)  # type: ignore[operator]
    if accel.kernels is not None:  # the same run compiled: the same operations in the same order
        run = accel.kernels.FreeRun(*kernel_constants(c, fr, drive, i_limit), float(x_stop), float(max_step), cache)
    return step, run


def kernel_constants(c: Coefficients, fr: Friction, drive: Drive, i_limit: float) -> tuple[float, ...]:
    """What the compiled plant kernels (``firmware_sim._accel``) take first, as floats: the coefficients, pivot
    damping, force per ampere, back-EMF per speed, R, L and the current limit."""
    return (*(float(v) for v in c), float(fr.pivot_damping), float(motor_force(drive, 1.0)),
            float(back_emf(drive, 1.0)), float(drive.R), float(drive.L), float(i_limit))


def free_step_source(c: Coefficients, fr: Friction, drive: Drive, i_limit: float, *, x_stop: float = math.inf,
                     max_step: float = 1.0) -> str:
    """Python source of ``make(phis, cache) -> (step, run)`` for :func:`compile_free_steps`: every constant a literal
    (``repr``, exact), only the branches this plant takes (inductance > 0 or quasi-static, a current limit or
    none)."""
    a11, ml, jp, mgl, b = (repr(float(v)) for v in c)
    pd = repr(float(fr.pivot_damping))
    kf, ke, R, L = (repr(float(v)) for v in (motor_force(drive, 1.0), back_emf(drive, 1.0), drive.R, drive.L))
    inductive, lim = drive.L > 0, float(i_limit)

    def clamp_lines(var: str) -> list[str]:
        if not lim > 0:
            return []
        return [f"        if not {var} <= {lim!r}:", f"            {var} = {lim!r}",
                f"        elif {var} < {-lim!r}:", f"            {var} = {-lim!r}"]

    def quasi(var: str, v: str) -> list[str]:
        return [f"        {var} = (voltage - {ke} * {v}) / {R}", *clamp_lines(var)]

    def stage(n: str, th: str, w: str, v: str, i: str) -> list[str]:
        return [f"        sn = sin({th})",
                f"        r1 = {kf} * {i} + disturbance - {b} * {v} + {ml} * {w} * {w} * sn",
                f"        r2 = {mgl} * sn - {pd} * {w}",
                f"        a12 = {ml} * cos({th})",
                f"        det = {a11} * {jp} - a12 * a12",
                f"        a{n}, b{n} = ({a11} * r2 - a12 * r1) / det, ({jp} * r1 - a12 * r2) / det"]

    # the factors of a step of h (run: the h of each call differs from the last one's, so the cache first),
    # then the step from (th, w, x, v, i) ending in k = h / 6 and v_new, i_new
    factors = ["        hh2 = 0.5 * h"]
    run_factors = list(factors)
    if inductive:
        factors += ["        if h != last_h:", "            last_h, last_phis = h, phis(h)",
                    "        e2, p1h, ez, c1, c23, c4 = last_phis", "        hh = hh2 * p1h"]
        run_factors += ["        got = cache.get(h)", "        if got is None:", "            got = phis(h)",
                        "        e2, p1h, ez, c1, c23, c4 = got", "        hh = hh2 * p1h"]
    body = [] if inductive else quasi("i", "v")
    body += stage("1", "th", "w", "v", "i")
    # stages 2-4: (stage, its fraction of h, the slopes of the stage before, the current's exponential step
    # from the stage before's back-EMF n_k)
    for n, frac, (w_k, a_k, b_k, v_k), current in (
            ("2", "hh2", ("w", "a1", "b1", "v"), "e2 * i + hh * n1"),
            ("3", "hh2", ("w2", "a2", "b2", "v2"), "e2 * i + hh * n2"),
            ("4", "h", ("w3", "a3", "b3", "v3"), "e2 * i2 + hh * (2.0 * n3 - n1)")):
        k = int(n) - 1
        body.append(f"        th{n}, w{n}, v{n} = th + {frac} * {w_k}, w + {frac} * {a_k}, v + {frac} * {b_k}")
        if inductive:
            body += [f"        n{k} = (voltage - {ke} * {v_k}) / {L}", f"        i{n} = {current}",
                     *clamp_lines(f"i{n}")]
        else:
            body += quasi(f"i{n}", f"v{n}")
        body += stage(n, f"th{n}", f"w{n}", f"v{n}", f"i{n}")
    body += ["        k = h / 6.0", "        v_new = v + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4)"]
    if inductive:
        body += [f"        n4 = (voltage - {ke} * v4) / {L}",
                 "        i_new = ez * i + h * (c1 * n1 + c23 * (n2 + n3) + c4 * n4)", *clamp_lines("i_new")]
    else:
        body += quasi("i_new", "v_new")
    new_state = ["(th + k * (w + 2.0 * w2 + 2.0 * w3 + w4), w + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4),",
                 "x + k * (v + 2.0 * v2 + 2.0 * v3 + v4), v_new, i_new)"]
    out = ["def make(phis, cache):", "    last_h, last_phis = nan, ()", "",
           "    def step(y, h, voltage, disturbance):", "        nonlocal last_h, last_phis",
           "        th, w, x, v, i = y", *factors, *body,
           f"        return {new_state[0]}", f"                {new_state[1]}", ""]
    wanted = "i" if inductive else f"(voltage - {ke} * v) / {R}"
    limited = f"abs({wanted}) >= {lim!r}" if lim > 0 else "False"
    out += ["    def run(s, dt, voltage, disturbance):", "        if dt <= 0:", "            return -1",
            f"        n = ceil(dt / {float(max_step)!r} - 1e-9)", "        if n < 1:", "            n = 1",
            "        h = dt / n", *run_factors,
            "        th, w, x, v, i, t = s.theta, s.theta_dot, s.x, s.x_dot, s.current, s.t",
            "        left = -1", "        while n:", "            n -= 1",
            *("    " + line for line in body),
            f"            th, w, x, v, i = {new_state[0]}", f"                {new_state[1]}",
            "            t += h", f"            if not {-float(x_stop)!r} < x < {float(x_stop)!r}:",
            "                left = n", "                break",
            "        s.theta, s.theta_dot, s.x, s.x_dot, s.current, s.t = th, w, x, v, i, t",
            "        s.stuck = s.pivot_stuck = False", f"        s.current_limited = {limited}",
            "        return left", "", "    return step, run"]
    return "\n".join(out) + "\n"


def holding_loads(c: Coefficients, fr: Friction, theta: float, theta_dot: float, x_dot: float, force: float,
                  cart: int, pivot: int) -> tuple[float, float]:
    """(F_hold [N], T_hold [N m]): what friction must supply to keep a held cart / pivot at rest.

    For a held cart with the pendulum free, F_hold = F - b x_dot + m l theta_dot^2 sin - m l cos theta_dd_pinned
    (x_dot = 0); for a held pivot, T_hold = m g l sin - B_p theta_dot - m l cos x_dd. Zero for a sliding one.
    """
    co, r1, r2 = _loads(c, fr, theta, theta_dot, x_dot, force)
    theta_dd, x_dd = mode_accelerations(c, fr, theta, theta_dot, x_dot, force, cart, pivot)
    a12 = c.ml * co
    return (0.0 if cart else r1 - a12 * theta_dd), (0.0 if pivot else r2 - a12 * x_dd)


def motor_force(drive: Drive, current: float) -> float:
    """Force on the cart [N] from armature current [A]: Kg Kt i / r."""
    return drive.gear_ratio * drive.Kt * current / drive.pulley_radius


def back_emf(drive: Drive, x_dot: float) -> float:
    """Back-EMF [V] at cart speed x_dot [m/s]: Ke * (motor speed Kg x_dot / r)."""
    return drive.Ke * drive.gear_ratio * x_dot / drive.pulley_radius


def quasi_static_current(drive: Drive, voltage: float, x_dot: float) -> float:
    """Armature current [A] with the inductance neglected: (V - back-EMF) / R."""
    return (voltage - back_emf(drive, x_dot)) / drive.R


def clamp(value: float, limit: float) -> float:
    """``value`` held within +-``limit``; ``limit`` 0 means no limit."""
    if limit > 0:
        return max(-limit, min(limit, value))
    return value


def phi(z: float) -> tuple[float, float, float]:
    """(phi1, phi2, phi3)(z) of exponential integrators: phi_k(z) = sum_j z^j / (j + k)!, without cancellation."""
    if abs(z) < 0.5:
        out = []
        for k, term in ((1, 1.0), (2, 0.5), (3, 1.0 / 6.0)):
            total = 0.0
            for j in range(16):  # 0.5^16 / 16! < 1e-17
                total += term
                term *= z / (j + k + 1)
            out.append(total)
        return out[0], out[1], out[2]
    p1 = math.expm1(z) / z
    p2 = (p1 - 1.0) / z
    return p1, p2, (p2 - 0.5) / z


@dataclass(slots=True)
class PlantState:
    """The plant's mutable state: mechanics, armature current [A], end-stop contact (-1, 0, +1), time [s].

    ``stuck``/``pivot_stuck``: the cart / pivot is held at rest by dry friction (or the cart by an end
    stop); ``current_limited``: the amplifier held the current at its limit in the last substep.
    """

    theta: float
    theta_dot: float
    x: float
    x_dot: float
    current: float = 0.0
    at_stop: int = 0
    t: float = 0.0
    impacts: int = 0
    stuck: bool = False
    pivot_stuck: bool = False
    current_limited: bool = False

    @property
    def mech(self) -> State:
        """(theta, theta_dot, x, x_dot)."""
        return (self.theta, self.theta_dot, self.x, self.x_dot)


class Plant:
    """The integrated rig physics. ``advance(dt, voltage, disturbance)`` moves time on by ``dt`` [s]."""

    def __init__(self, p: RigParams, *, theta0: float = 0.0, x0: float = 0.0, max_step: float = 2.5e-4) -> None:
        self.cp = p.cartpole
        self.drive = p.drive
        self.i_limit = p.driver.current_limit
        self.x_stop = p.track.length / 2.0
        if abs(x0) >= self.x_stop:
            raise ValueError(f"x0 = {x0} m is beyond the end stops (+-{self.x_stop} m)")
        self.max_step = max_step
        self.coef = coefficients(self.cp, self.drive.reflected_mass)
        self.fr = friction(self.cp)
        self.cart_dry = self.fr.breakaway > 0
        self.pivot_dry = self.fr.pivot_coulomb > 0
        self._dry = self.cart_dry or self.pivot_dry  # a joint can stick: substeps locate stick/slip events
        self.kf = motor_force(self.drive, 1.0)  # N per A
        self.ke = back_emf(self.drive, 1.0)  # V per (m/s)
        self.s = PlantState(theta=theta0, theta_dot=0.0, x=x0, x_dot=0.0)
        self._phi_cache: dict[float, tuple[float, ...]] = {}
        self._phi_h, self._phi_last = math.nan, ()  # the last h asked for and its factors
        self._accel = compile_accelerations(self.coef, self.fr, self.drive, self.i_limit)
        self._free_step, self._free_run = compile_free_steps(self.coef, self.fr, self.drive, self.i_limit, self._phis,
                                                             self.x_stop, max_step, self._phi_cache)
        self._step: Callable[[Full, float, float, float, tuple[int, int]], Full] = self._step_py
        if accel.kernels is not None:
            self._step = accel.kernels.Step(*kernel_constants(self.coef, self.fr, self.drive, self.i_limit),
                                            float(self.fr.coulomb), float(self.fr.pivot_coulomb), self._phi_cache)

    # -- stick/slip modes ---------------------------------------------------------------------------
    def _modes(self, y: Full, voltage: float, disturbance: float) -> tuple[int, int]:
        """(cart, pivot) modes at state y: 0 held at rest, else the direction of (impending) motion."""
        s = self.s
        th, w, _, v, i = y
        cart = 0 if (s.at_stop or self.cart_dry) and v == 0.0 else (-1 if v < 0 else 1)
        pivot = 0 if self.pivot_dry and w == 0.0 else (-1 if w < 0 else 1)
        if cart and pivot:
            return cart, pivot
        for _ in range(3):  # releasing one may load the other beyond its breakaway
            force = self._force(voltage, disturbance, v, i)
            f_hold, t_hold = holding_loads(self.coef, self.fr, th, w, v, force, cart, pivot)
            changed = False
            if not cart and abs(f_hold) > self.fr.breakaway and f_hold * s.at_stop <= 0:
                cart, changed = _sign(f_hold), True
            if not pivot and abs(t_hold) > self.fr.pivot_coulomb:
                pivot, changed = _sign(t_hold), True
            if not changed:
                break
        return cart, pivot

    # -- the drive ----------------------------------------------------------------------------------
    def _force(self, voltage: float, disturbance: float, x_dot: float, current: float) -> float:
        """Cart force [N]: the motor's (from the current state, or quasi-static when L = 0) plus the disturbance."""
        if self.drive.L == 0:
            current = clamp((voltage - self.ke * x_dot) / self.drive.R, self.i_limit)
        return self.kf * current + disturbance

    def _phis(self, h: float) -> tuple[float, ...]:
        """exp and phi functions of the electrical pole for a step h, cached (h repeats)."""
        if h == self._phi_h:  # the substep of the last call: the common case
            return self._phi_last
        got = self._phi_cache.get(h)
        if got is None:  # h differs in its last bits from call to call: this runs about every other advance
            z = -h * self.drive.R / self.drive.L
            hz = 0.5 * z
            if abs(hz) >= 0.5:  # phi's closed forms written out (the same operations): no series, no calls
                p1 = math.expm1(z) / z
                p2 = (p1 - 1.0) / z
                p3 = (p2 - 0.5) / z
                q1 = math.expm1(hz) / hz
            else:
                p1, p2, p3 = phi(z)
                q1 = phi(hz)[0]
            e2 = math.exp(hz)
            got = (e2, q1, e2 * e2, p1 - 3.0 * p2 + 4.0 * p3, 2.0 * p2 - 4.0 * p3, 4.0 * p3 - p2)
            if len(self._phi_cache) > 64:
                self._phi_cache.clear()
            self._phi_cache[h] = got
        self._phi_h, self._phi_last = h, got
        return got

    # -- one step in a fixed mode -------------------------------------------------------------------
    def _step_py(self, y: Full, h: float, voltage: float, disturbance: float, modes: tuple[int, int]) -> Full:
        """One ETDRK4 step of length h [s] in fixed stick/slip modes (classical RK4 for the mechanics).

        ``self._step`` is this, or its compiled twin ``_accel.Step`` (the same operations in the same order)."""
        mech, lim, L = self._accel, self.i_limit, self.drive.L
        cart, pivot = modes
        th, w, x, v, i = y
        a1, b1 = mech(th, w, v, i, voltage, disturbance, cart, pivot)
        hh2 = 0.5 * h
        th2, w2, v2 = th + hh2 * w, w + hh2 * a1, v + hh2 * b1
        if L > 0:
            ke = self.ke
            e2, p1h, ez, c1, c23, c4 = self._phis(h)
            hh = hh2 * p1h
            n1 = (voltage - ke * v) / L
            i2 = e2 * i + hh * n1
            if lim > 0:
                i2 = max(-lim, min(lim, i2))
        else:
            i2 = i
        a2, b2 = mech(th2, w2, v2, i2, voltage, disturbance, cart, pivot)
        th3, w3, v3 = th + hh2 * w2, w + hh2 * a2, v + hh2 * b2
        if L > 0:
            n2 = (voltage - ke * v2) / L
            i3 = e2 * i + hh * n2
            if lim > 0:
                i3 = max(-lim, min(lim, i3))
        else:
            i3 = i
        a3, b3 = mech(th3, w3, v3, i3, voltage, disturbance, cart, pivot)
        th4, w4, v4 = th + h * w3, w + h * a3, v + h * b3
        if L > 0:
            n3 = (voltage - ke * v3) / L
            i4 = e2 * i2 + hh * (2.0 * n3 - n1)
            if lim > 0:
                i4 = max(-lim, min(lim, i4))
        else:
            i4 = i
        a4, b4 = mech(th4, w4, v4, i4, voltage, disturbance, cart, pivot)
        k = h / 6.0
        v_new = v + k * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        if L > 0:
            n4 = (voltage - ke * v4) / L
            i_new = ez * i + h * (c1 * n1 + c23 * (n2 + n3) + c4 * n4)
        else:
            i_new = (voltage - self.ke * v_new) / self.drive.R
        if lim > 0:
            i_new = max(-lim, min(lim, i_new))
        return (th + k * (w + 2.0 * w2 + 2.0 * w3 + w4), w + k * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
                x + k * (v + 2.0 * v2 + 2.0 * v3 + v4), v_new, i_new)

    def _crossing(self, y: Full, h: float, voltage: float, disturbance: float, modes: tuple[int, int],
                  index: int, direction: int) -> float:
        """The time in (0, h] [s] at which velocity ``y[index]`` (moving in ``direction``) reaches zero.

        Illinois regula falsi on the step length (each trial re-integrates from y), bracketed by a time
        where the velocity still has its direction and one where it has reached or passed zero; returns
        the latter end, within 1e-12 h or 1e-13 (m/s, rad/s) of the crossing.
        """
        lo, g_lo, hi = 0.0, direction * y[index], h
        g_hi = direction * self._step(y, h, voltage, disturbance, modes)[index]
        if g_hi == 0:
            return h
        side = 0
        for _ in range(60):
            if g_lo > 0 and g_hi < 0:
                t = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
                if not lo < t < hi:
                    t = 0.5 * (lo + hi)
            else:  # g_lo == 0 (released from rest in this step) or g_hi == 0: halve
                t = 0.5 * (lo + hi)
            g = direction * self._step(y, t, voltage, disturbance, modes)[index]
            if g > 0:
                lo, g_lo = t, g
                if side == 1:
                    g_hi *= 0.5
                side = 1
            else:
                hi, g_hi = t, g
                if side == -1:
                    g_lo *= 0.5
                side = -1
            if hi - lo <= 1e-12 * h or -1e-13 < g <= 0:
                break
        return hi

    def _through_events(self, y: Full, h: float, voltage: float,
                        disturbance: float) -> tuple[Full, tuple[int, int]]:
        """(state after h [s], the last stick/slip modes): steps split at each velocity zero of a dry joint."""
        left = h
        modes = (1, 1)
        cart_dry, pivot_dry = self.cart_dry, self.pivot_dry
        for _ in range(MAX_EVENTS):
            modes = self._modes(y, voltage, disturbance)
            new = self._step(y, left, voltage, disturbance, modes)
            watch = [(idx, d) for idx, d, dry in ((3, modes[0], cart_dry), (1, modes[1], pivot_dry))
                     if dry and d and d * new[idx] <= 0]
            if not watch:
                return new, modes
            t_cross, idx = min((self._crossing(y, left, voltage, disturbance, modes, i, d), i) for i, d in watch)
            y = self._step(y, t_cross, voltage, disturbance, modes)
            y = (*y[:idx], 0.0, *y[idx + 1:])  # type: ignore[assignment]
            left -= t_cross
            if left <= 1e-15:
                return y, self._modes(y, voltage, disturbance)
        # too many mode changes in one substep (a numerical pathology): finish it in the last mode
        return self._step(y, left, voltage, disturbance, modes), modes

    # -- the substep --------------------------------------------------------------------------------
    def _substep(self, h: float, voltage: float, disturbance: float) -> None:
        """Integrate h [s]: steps in fixed stick/slip modes, split at every velocity zero crossing of a dry joint."""
        s = self.s
        y: Full = (s.theta, s.theta_dot, s.x, s.x_dot, s.current)
        if self._dry or s.at_stop:
            y, modes = self._through_events(y, h, voltage, disturbance)
            th, w, x, v, i = y
            s.stuck, s.pivot_stuck = modes[0] == 0 and v == 0.0, modes[1] == 0 and w == 0.0
        else:  # no joint can be held: no event to locate, both move
            th, w, x, v, i = self._free_step(y, h, voltage, disturbance)
            s.stuck = s.pivot_stuck = False
        wanted = i if self.drive.L > 0 else (voltage - self.ke * v) / self.drive.R
        s.current_limited = self.i_limit > 0 and abs(wanted) >= self.i_limit
        s.theta, s.theta_dot, s.x, s.x_dot, s.current = th, w, x, v, i
        s.t += h
        if s.at_stop or not -self.x_stop < x < self.x_stop:
            self._end_stops()

    def _end_stops(self) -> None:
        """An impact or resting contact at an end stop (called when at a stop or beyond one)."""
        s = self.s
        for side in (-1, 1):
            if s.x * side >= self.x_stop:
                if s.x_dot * side > 0:  # an impact: the cart stops dead, the pendulum keeps its momentum
                    s.theta_dot += self.coef.ml * math.cos(s.theta) * s.x_dot / self.coef.jp
                    s.impacts += 1
                s.x, s.x_dot, s.at_stop = side * self.x_stop, 0.0, side
                return
        if s.at_stop and abs(s.x) < self.x_stop:
            s.at_stop = 0

    def advance(self, dt: float, voltage: float, disturbance: float = 0.0) -> None:
        """Integrate ``dt`` [s] with the motor at ``voltage`` [V] and a cart force ``disturbance`` [N]."""
        s = self.s
        left = None
        if not (self._dry or s.at_stop):
            # no joint can be held: the substeps of :meth:`_substep` in one generated loop, the state written
            # back once (or where the cart reaches an end stop, from where the general substeps go on)
            left = self._free_run(s, dt, voltage, disturbance)
            if left < 0:
                return
            self._end_stops()
        elif dt <= 0:
            return
        n = max(1, math.ceil(dt / self.max_step - 1e-9))  # the free run's substeps too: the same h
        h = dt / n
        for _ in range(n if left is None else left):
            self._substep(h, voltage, disturbance)

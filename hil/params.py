"""The rig's parameter set: frozen dataclasses in SI units, built-in presets, TOML loading.

Angles in radians, lengths in metres, masses in kilograms, voltages in volts, times in seconds.
Every derived quantity (force per volt, back-EMF damping, reflected rotor mass) is a property
computed here, in one place, from the primary figures.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from hil.errors import ParamsError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


@dataclass(frozen=True)
class CartPole:
    """Mechanics of the cart and pendulum (the seeds' symbols).

    M: cart mass [kg]; m: pendulum mass [kg]; l: pivot to the pendulum's centre of mass [m];
    J: pendulum inertia about its centre of mass [kg m^2]; b: cart viscous friction [N s/m];
    g: gravity [m/s^2].

    Dry friction (0 = none, today's ideal cart): coulomb: the cart's kinetic (sliding) friction [N];
    stiction: the force that breaks a resting cart loose [N], >= coulomb (0 means equal to coulomb);
    pivot_damping: viscous friction at the pendulum's pivot [N m s/rad]; pivot_coulomb: dry friction
    torque at the pivot [N m], which also holds a resting pendulum up to that torque.
    """

    M: float
    m: float
    l: float  # noqa: E741 - the seeds' symbol
    J: float
    b: float = 0.0
    g: float = 9.81
    coulomb: float = 0.0
    stiction: float = 0.0
    pivot_damping: float = 0.0
    pivot_coulomb: float = 0.0

    @property
    def breakaway(self) -> float:
        """The force [N] that starts a resting cart moving: stiction, or coulomb when stiction is 0."""
        return self.stiction if self.stiction > 0 else self.coulomb

    @staticmethod
    def uniform_rod_inertia(m: float, l: float) -> float:  # noqa: E741
        """Inertia [kg m^2] about its centre of a uniform rod of mass m and half-length l: m(2l)^2/12."""
        return m * (2.0 * l) ** 2 / 12.0


@dataclass(frozen=True)
class Drive:
    """The DC torque motor, gearbox and pinion (rack and pinion, or a belt pulley of that radius) that push the cart.

    R: armature resistance [ohm]; L: armature inductance [H] (0 = ignore); Kt: torque constant
    [N m/A]; Ke: back-EMF constant [V s/rad]; gear_ratio: motor turns per pinion turn [-];
    pulley_radius: the pinion's (or pulley's) radius [m]; rotor_inertia [kg m^2].
    """

    R: float = 2.6
    L: float = 180e-6
    Kt: float = 0.00767
    Ke: float = 0.00767
    gear_ratio: float = 3.71
    pulley_radius: float = 6.35e-3
    rotor_inertia: float = 3.9e-7

    @property
    def force_per_volt(self) -> float:
        """Stall force per volt at the cart [N/V]: Kg Kt / (R r)."""
        return self.gear_ratio * self.Kt / (self.R * self.pulley_radius)

    @property
    def back_emf_damping(self) -> float:
        """Viscous damping the back-EMF adds at the cart [N s/m]: Kg^2 Kt Ke / (R r^2)."""
        return self.gear_ratio**2 * self.Kt * self.Ke / (self.R * self.pulley_radius**2)

    @property
    def reflected_mass(self) -> float:
        """Rotor inertia seen as extra cart mass [kg]: Jm Kg^2 / r^2."""
        return self.rotor_inertia * self.gear_ratio**2 / self.pulley_radius**2


@dataclass(frozen=True)
class Driver:
    """The motor driver node: v_limit [V] (symmetric clamp), watchdog [s] without a valid command.

    current_limit [A]: the amplifier's current limit; above it the power stage lowers its voltage so
    that |i| stays at the limit (0 = unlimited). update_period [s]: the power stage's PWM update; a
    received command acts from the next one (lock-step timing; 0 = at once; docs/rig.md).
    """

    v_limit: float = 10.0
    watchdog: float = 0.05
    counter_max_gap: int = 3
    current_limit: float = 0.0
    update_period: float = 50e-6


@dataclass(frozen=True)
class Encoders:
    """Encoder resolutions and the calibration from counts to SI.

    x = cart_sign * counts * cart_m_per_count + cart_offset_m
    theta = pend_sign * counts * pend_rad_per_count + pend_offset_rad
    theta is measured from upright, positive when the pendulum's top leans towards +x.
    """

    cart_m_per_count: float = 22.75e-6
    pend_rad_per_count: float = 2.0 * math.pi / 4096
    cart_sign: int = 1
    pend_sign: int = 1
    cart_offset_m: float = 0.0
    pend_offset_rad: float = 0.0
    rate: float = 1000.0


@dataclass(frozen=True)
class Track:
    """The track: total travel [m]; the hard end stops are at +-length/2 from the centre."""

    length: float = 0.814


@dataclass(frozen=True)
class Limits:
    """The controller's supervision limits.

    theta_max [rad] and x_max [m]: beyond them the controller safe-stops; catch_angle [rad]:
    balancing starts only within it; stale_time [s]: encoder data older than this is a fault.
    """

    theta_max: float = 0.6
    x_max: float = 0.30
    catch_angle: float = 0.3
    stale_time: float = 0.02
    hold_force: float = 1.5  # [N] the most a resting cart's dry friction is trusted to hold (stuck-encoder watch)
    # swing-up (docs/swing-up.md): the largest command [V] (at most driver.v_limit), the longest swing [s],
    # the cart's travel [m] (at most x_max), the energy overshoot [fraction of 2 m g l above upright]
    swing_voltage: float = 6.0
    swing_time: float = 15.0
    swing_x_max: float = 0.25
    swing_energy: float = 0.5


@dataclass(frozen=True)
class Control:
    """The LQR design: Q diagonal and R on [theta, theta_dot, x, x_dot], loop rate [Hz], input kind.

    compute_latency [s]: in lock-step timing, the controller's command leaves this long after it read
    the sample it answers (docs/rig.md).
    """

    q: tuple[float, float, float, float] = (250.0, 0.0, 10.0, 0.0)
    r: float = 0.1
    rate: float = 1000.0
    input: str = "voltage"
    compute_latency: float = 100e-6
    friction: str = "observer"  # friction compensation: observer, feedforward or none (docs/friction.md)


@dataclass(frozen=True)
class Bus:
    """The CAN bus as lock-step timing models it (docs/rig.md).

    bitrate [bit/s]; load [-]: the share of the bus time a foreign node's periodic frames take (0 = none,
    below 1); load_id: their 11-bit ID (the default 0x100 wins arbitration over every frame of ours).
    """

    bitrate: float = 1e6
    load: float = 0.0
    load_id: int = 0x100


@dataclass(frozen=True)
class Estimator:
    """Kalman filter noise figures.

    force_noise [N]: standard deviation of the unmodelled force on the cart per sample (process noise);
    meas_noise_scale [-]: measurement noise as a multiple of the quantisation noise (resolution/sqrt(12)).
    """

    force_noise: float = 0.5
    meas_noise_scale: float = 1.0
    disturbance_drift: float = 0.6  # [N/sqrt(s)]: the random walk of the observer's force on the cart


@dataclass(frozen=True)
class SwingUpTuning:
    """The swing-up law's tuning (docs/swing-up.md; used only with ``--swing-up``).

    a_max [m/s^2]: the largest cart acceleration asked for (0: from the drive, :func:`swing_a_max`);
    k [-]: energy gain on (E - E0) / (2 m g l); k_x [1/s^2], k_v [1/s]: cart centring; e0_margin [-]: the
    target energy above upright as a fraction of 2 m g l; attempts: catches tried before a safe stop;
    catch_rate [rad/s]: the rate bound of the hand-over when the design has no catch region; catch_x_share
    [-]: the catch's cart excursion, as the closed loop predicts it, must stay inside this share of limits.x_max;
    a_margin [-]: the share of the resting cart's acceleration at limits.swing_voltage a_max defaults to.
    """

    a_max: float = 0.0
    k: float = 20.0
    k_x: float = 6.0
    k_v: float = 3.0
    e0_margin: float = 0.065
    attempts: int = 3
    catch_rate: float = 3.0
    a_margin: float = 0.5
    catch_x_share: float = 0.9


@dataclass(frozen=True)
class RigParams:
    """The whole parameter set of one rig."""

    name: str
    cartpole: CartPole
    drive: Drive = field(default_factory=Drive)
    driver: Driver = field(default_factory=Driver)
    encoders: Encoders = field(default_factory=Encoders)
    track: Track = field(default_factory=Track)
    limits: Limits = field(default_factory=Limits)
    control: Control = field(default_factory=Control)
    estimator: Estimator = field(default_factory=Estimator)
    bus: Bus = field(default_factory=Bus)
    swingup: SwingUpTuning = field(default_factory=SwingUpTuning)


SECTIONS: dict[str, type] = {
    "cartpole": CartPole,
    "drive": Drive,
    "driver": Driver,
    "encoders": Encoders,
    "track": Track,
    "limits": Limits,
    "control": Control,
    "estimator": Estimator,
    "bus": Bus,
    "swingup": SwingUpTuning,
}
INPUT_KINDS = ("force", "acceleration", "voltage")
FRICTION_MODES = ("observer", "feedforward", "none")


def _seed_001() -> RigParams:
    """Seed 001: M=1.42, m=0.12, b=0.1, l=0.188, J=0.0014, g=9.8, on the default drive."""
    return RigParams(name="seed-001", cartpole=CartPole(M=1.42, m=0.12, l=0.188, J=0.0014, b=0.1, g=9.8))


def _seed_000() -> RigParams:
    """Seed 000: M=2, m=1, rod length 2l=1 m (uniform rod), g=10, no friction, on the default drive."""
    m, l = 1.0, 0.5  # noqa: E741
    cp = CartPole(M=2.0, m=m, l=l, J=CartPole.uniform_rod_inertia(m, l), b=0.0, g=10.0)
    # A 3 kg pendulum system needs more force than 10 V gives through this drive.
    return RigParams(name="seed-000", cartpole=cp, driver=Driver(v_limit=24.0))


def _default() -> RigParams:
    """A realistic lab rig: teaching-rig cart and pendulum on an IP02-style motor, gearbox and pinion.

    Cart friction is the IP02's equivalent viscous damping (4.3 N s/m, rack, pinion and bearings).
    The 10 V driver limit keeps the stall current (10 V / 2.6 ohm = 3.8 A) under a 4 A amplifier.
    """
    return RigParams(name="default", cartpole=CartPole(M=1.096, m=0.109, l=0.25, J=0.0034, b=4.3, g=9.81))


# Quanser's IP02 has no published dry friction figure for the cart; this is an estimate (docs/rig.md): a
# break-away command of about 0.25 V, the dead band small geared DC drives of this size show, times the
# drive's 1.72 N/V stall force; kinetic friction below it in the 1.3 ratio. Replace it with a fit.
IP02_STICTION_N = 0.45
IP02_COULOMB_N = 0.35


def _quanser_ip02() -> RigParams:
    """Quanser's IP02 linear cart with the long (24 inch) pendulum, from its published figures (docs/rig.md).

    Cart 0.57 kg (no extra weight), Beq 4.3 N s/m; pendulum 0.23 kg, centre of mass 0.3302 m from the
    pivot, J 7.88e-3 kg m^2 about it, pivot damping Bp 0.0024 N m s/rad; the drive's defaults are the IP02's
    motor, 3.71 gearbox and 6.35 mm pinion (rack and pinion); encoders 22.75 um/count and 4096 counts/rev;
    0.814 m track; a VoltPAQ amplifier's 4 A, the command clamped to 10 V and the cart to 0.3 m and the
    pendulum to 20 degrees as Quanser's labs do. Dry friction: the estimate :data:`IP02_COULOMB_N`.
    """
    cp = CartPole(M=0.57, m=0.23, l=0.3302, J=7.88e-3, b=4.3, g=9.81, coulomb=IP02_COULOMB_N,
                  stiction=IP02_STICTION_N, pivot_damping=0.0024)
    return RigParams(name="quanser-ip02", cartpole=cp, driver=Driver(v_limit=10.0, current_limit=4.0),
                     limits=Limits(theta_max=math.radians(20.0), x_max=0.30, catch_angle=0.3),
                     swingup=SwingUpTuning(e0_margin=0.08))  # its dry friction and pivot damping: docs/swing-up.md


PRESETS = {"default": _default, "seed-001": _seed_001, "seed-000": _seed_000, "quanser-ip02": _quanser_ip02}


def preset(name: str) -> RigParams:
    """The built-in preset ``name`` (one of :data:`PRESETS`)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ParamsError(f"unknown preset {name!r}; presets are {', '.join(PRESETS)}") from None


def _coerce(section: str, key: str, typ: Any, value: Any) -> Any:
    where = f"{section}.{key}"
    if typ in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{where}: expected a number, got {value!r}")
        try:
            v = float(value)
        except OverflowError:
            v = math.inf
        if not math.isfinite(v):
            raise ParamsError(f"{where}: must be finite, got {value!r}")
        if v != value:  # an integer beyond 2**53 that a float would round
            raise ParamsError(f"{where}: {value!r} has more digits than a float holds (integers up to 2**53 exactly)")
        return v
    if typ in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParamsError(f"{where}: expected an integer, got {value!r}")
        return value
    if typ in ("str", str):
        if not isinstance(value, str):
            raise ParamsError(f"{where}: expected a string, got {value!r}")
        return value
    if str(typ).startswith("tuple"):
        if not isinstance(value, (list, tuple)) or len(value) != 4:
            raise ParamsError(f"{where}: expected a list of 4 numbers, got {value!r}")
        return tuple(_coerce(section, f"{key}[{i}]", float, v) for i, v in enumerate(value))
    raise ParamsError(f"{where}: unsupported type {typ}")  # pragma: no cover


def _update_section(obj: Any, section: str, values: Mapping[str, Any]) -> Any:
    if not isinstance(values, Mapping):
        raise ParamsError(f"[{section}] must be a table, got {values!r}")
    known = {f.name: f for f in fields(obj)}
    changes = {}
    for key, value in values.items():
        if key not in known:
            raise ParamsError(f"unknown key {section}.{key}; known keys: {', '.join(known)}")
        changes[key] = _coerce(section, key, known[key].type, value)
    return replace(obj, **changes)


def validate(p: RigParams) -> RigParams:
    """Check physical sense; raise :class:`ParamsError` naming the first bad key."""
    positive = {
        "cartpole.M": p.cartpole.M, "cartpole.m": p.cartpole.m, "cartpole.l": p.cartpole.l,
        "cartpole.J": p.cartpole.J, "cartpole.g": p.cartpole.g, "drive.R": p.drive.R,
        "drive.Kt": p.drive.Kt, "drive.Ke": p.drive.Ke, "drive.gear_ratio": p.drive.gear_ratio,
        "drive.pulley_radius": p.drive.pulley_radius, "driver.v_limit": p.driver.v_limit,
        "driver.watchdog": p.driver.watchdog, "encoders.cart_m_per_count": p.encoders.cart_m_per_count,
        "encoders.pend_rad_per_count": p.encoders.pend_rad_per_count, "encoders.rate": p.encoders.rate,
        "track.length": p.track.length, "limits.theta_max": p.limits.theta_max,
        "limits.x_max": p.limits.x_max, "limits.catch_angle": p.limits.catch_angle,
        "limits.stale_time": p.limits.stale_time,
        "limits.hold_force": p.limits.hold_force, "control.r": p.control.r, "control.rate": p.control.rate,
        "estimator.force_noise": p.estimator.force_noise,
        "estimator.meas_noise_scale": p.estimator.meas_noise_scale,
        "estimator.disturbance_drift": p.estimator.disturbance_drift, "bus.bitrate": p.bus.bitrate,
    }
    for key, value in positive.items():
        if not value > 0:
            raise ParamsError(f"{key} must be > 0, got {value!r}")
    non_negative = {
        "cartpole.b": p.cartpole.b, "cartpole.coulomb": p.cartpole.coulomb, "cartpole.stiction": p.cartpole.stiction,
        "cartpole.pivot_damping": p.cartpole.pivot_damping, "cartpole.pivot_coulomb": p.cartpole.pivot_coulomb,
        "drive.L": p.drive.L, "drive.rotor_inertia": p.drive.rotor_inertia,
        "driver.current_limit": p.driver.current_limit, "driver.update_period": p.driver.update_period,
        "control.compute_latency": p.control.compute_latency,
    }
    for key, value in non_negative.items():
        if value < 0:
            raise ParamsError(f"{key} must be >= 0, got {value!r}")
    if 0 < p.cartpole.stiction < p.cartpole.coulomb:
        raise ParamsError(f"cartpole.stiction ({p.cartpole.stiction} N) must be >= cartpole.coulomb "
                          f"({p.cartpole.coulomb} N), or 0 to mean equal to it")
    for key, sign in (("encoders.cart_sign", p.encoders.cart_sign), ("encoders.pend_sign", p.encoders.pend_sign)):
        if sign not in (1, -1):
            raise ParamsError(f"{key} must be 1 or -1, got {sign!r}")
    if any(q < 0 for q in p.control.q):
        raise ParamsError(f"control.q must be >= 0 element-wise, got {p.control.q!r}")
    if p.control.input not in INPUT_KINDS:
        raise ParamsError(f"control.input must be one of {', '.join(INPUT_KINDS)}, got {p.control.input!r}")
    if p.control.friction not in FRICTION_MODES:
        raise ParamsError(f"control.friction must be one of {', '.join(FRICTION_MODES)}, got {p.control.friction!r}")
    if p.limits.x_max >= p.track.length / 2:
        raise ParamsError(f"limits.x_max ({p.limits.x_max} m) must be inside the end stops (+-{p.track.length / 2} m)")
    if p.limits.catch_angle > p.limits.theta_max:
        raise ParamsError("limits.catch_angle must not exceed limits.theta_max")
    _validate_swing(p)
    if not 0.0 <= p.bus.load < 1.0:
        raise ParamsError(f"bus.load must be in [0, 1) (a share of the bus time), got {p.bus.load!r}")
    if not 0 <= p.bus.load_id <= 0x7FF:
        raise ParamsError(f"bus.load_id must be an 11-bit ID 0..0x7FF, got {p.bus.load_id!r}")
    if p.driver.counter_max_gap < 1 or p.driver.counter_max_gap > 14:
        raise ParamsError("driver.counter_max_gap must be in 1..14 (4-bit rolling counter)")
    return p


def _validate_swing(p: RigParams) -> None:
    """The swing-up's limits and tuning (docs/swing-up.md)."""
    lim, su = p.limits, p.swingup
    positive = {"limits.swing_voltage": lim.swing_voltage, "limits.swing_time": lim.swing_time,
                "limits.swing_x_max": lim.swing_x_max, "limits.swing_energy": lim.swing_energy,
                "swingup.k": su.k, "swingup.catch_rate": su.catch_rate, "swingup.a_margin": su.a_margin}
    for key, value in positive.items():
        if not value > 0:
            raise ParamsError(f"{key} must be > 0, got {value!r}")
    for key, value in (("swingup.a_max", su.a_max), ("swingup.k_x", su.k_x), ("swingup.k_v", su.k_v),
                       ("swingup.e0_margin", su.e0_margin), ("swingup.catch_x_share", su.catch_x_share)):
        if value < 0:
            raise ParamsError(f"{key} must be >= 0, got {value!r}")
    if su.attempts < 1:
        raise ParamsError(f"swingup.attempts must be >= 1, got {su.attempts!r}")
    if su.a_margin > 1:
        raise ParamsError(f"swingup.a_margin must be in (0, 1], got {su.a_margin!r}")
    if su.e0_margin >= lim.swing_energy:
        raise ParamsError(f"swingup.e0_margin ({su.e0_margin}) must be below limits.swing_energy "
                          f"({lim.swing_energy}): the target would be a fault")


def swing_a_max(p: RigParams) -> float:
    """The swing-up's a_max [m/s^2]: ``swingup.a_max``, or when 0 the acceleration limits.swing_voltage gives
    the cart at rest (drive force less the breakaway, over cart, rotor and pendulum mass) times a_margin."""
    if p.swingup.a_max > 0:
        return p.swingup.a_max
    cp, d = p.cartpole, p.drive
    force = min(p.limits.swing_voltage, p.driver.v_limit) * d.force_per_volt - cp.breakaway
    return max(0.0, p.swingup.a_margin * force / (cp.M + d.reflected_mass + cp.m))


def from_mapping(data: Mapping[str, Any], *, source: str = "<mapping>") -> RigParams:
    """Build parameters from a parsed TOML mapping.

    Top-level keys: ``name``, ``base`` (a preset to start from; default ``default``) and one table per
    section of :data:`SECTIONS`. Unknown keys are errors.
    """
    data = dict(data)
    base_name = data.pop("base", "default")
    if not isinstance(base_name, str):
        raise ParamsError(f"{source}: base must be a preset name, got {base_name!r}")
    p = preset(base_name)
    name = data.pop("name", Path(source).stem if source != "<mapping>" else p.name)
    if not isinstance(name, str):
        raise ParamsError(f"{source}: name must be a string")
    changes: dict[str, Any] = {"name": name}
    for section, values in data.items():
        if section not in SECTIONS:
            raise ParamsError(f"{source}: unknown section [{section}]; sections: {', '.join(SECTIONS)}")
        changes[section] = _update_section(getattr(p, section), section, values)
    try:
        return validate(replace(p, **changes))
    except ParamsError as err:
        raise ParamsError(f"{source}: {err}") from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file's tables; :class:`ParamsError` naming the file when it cannot be read or parsed."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as err:
        raise ParamsError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError as err:
        raise ParamsError(f"{path}: cannot read: not UTF-8 text ({err})") from None
    except OSError as err:
        raise ParamsError(f"{path}: cannot read: {err}") from None


def load(spec: str | Path, overrides: Sequence[str] = ()) -> RigParams:
    """A preset by name, or a TOML file by path, with ``section.key=value`` ``overrides`` applied (see
    :func:`override`); clear :class:`ParamsError` on any problem. The one way a command loads parameters."""
    spec_s = str(spec)
    if spec_s in PRESETS:
        p = validate(preset(spec_s))
    else:
        path = Path(spec_s)
        try:
            exists = path.exists()
        except (OSError, ValueError):  # a name too long for the file system, a NUL byte
            exists = False
        if not exists:
            raise ParamsError(f"{spec_s!r} is neither a preset ({', '.join(PRESETS)}) nor an existing file")
        p = from_mapping(read_toml(path), source=str(path))
    return override(p, list(overrides)) if overrides else p


def override(p: RigParams, assignments: list[str]) -> RigParams:
    """Apply ``section.key=value`` overrides (TOML values, e.g. ``cartpole.b=0``, ``control.q=[1,0,1,0]``)."""
    for item in assignments:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ParamsError(f"override {item!r}: expected section.key=value")
        lhs, rhs = item.split("=", 1)
        section, key = lhs.strip().split(".", 1)
        try:
            value = tomllib.loads(f"v = {rhs.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = rhs.strip()  # a bare string such as control.input=force
        if section not in SECTIONS:
            raise ParamsError(f"override {item!r}: unknown section {section!r}")
        p = replace(p, **{section: _update_section(getattr(p, section), section, {key: value})})
    return validate(p)


# What the simulated rig reads of a parameter set (the rest is the controller's: limits, design, estimator).
RIG_SECTIONS = ("cartpole", "drive", "driver", "encoders", "track", "bus")
RIG_KEYS = ("control.compute_latency",)


def rig_override(p: RigParams, assignments: Sequence[str]) -> RigParams:
    """The simulated rig: ``p`` with ``section.key=value`` ``assignments`` applied (``--rig-set``, the
    robustness sweep's mismatch), named after it; ``p`` itself when there are none. An assignment to a
    parameter the rig never reads (the controller's limits, design, estimator) is an error."""
    if not assignments:
        return p
    for item in assignments:
        lhs = item.split("=", 1)[0].strip()
        if "." in lhs and "=" in item and lhs.split(".", 1)[0] not in RIG_SECTIONS and lhs not in RIG_KEYS \
                and lhs.split(".", 1)[0] in SECTIONS:
            raise ParamsError(f"rig override {item!r}: the simulated rig does not use {lhs} (the controller's; "
                              "use --set to change the design)")
    return replace(override(p, list(assignments)), name=f"{p.name} (rig: {', '.join(assignments)})")


def differences(design: RigParams, rig: RigParams) -> list[dict[str, Any]]:
    """Every ``section.key`` where ``rig`` differs from ``design``: ``key``, ``design`` and ``rig`` values."""
    out = []
    for section in SECTIONS:
        a, b = getattr(design, section), getattr(rig, section)
        if a == b:
            continue
        for f in fields(a):
            va, vb = getattr(a, f.name), getattr(b, f.name)
            if va != vb:
                out.append({"key": f"{section}.{f.name}", "design": va, "rig": vb})
    return out


def to_dict(p: RigParams) -> dict[str, Any]:
    """Plain-data form (JSON/TOML friendly)."""
    return dataclasses.asdict(p)

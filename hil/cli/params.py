"""``hil params PRESET|FILE``: the full parameter set as a TOML file to copy, edit and load back.

Every section and key, each value written so that TOML reads back the same number, its unit in a comment.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from typing import Any

from hil import params as params_mod
from hil.cli.args import EXIT_OK

# The unit of every parameter, in the comment beside it ("-": a plain number).
UNITS: dict[str, dict[str, str]] = {
    "cartpole": {
        "M": "kg, cart",
        "m": "kg, pendulum",
        "l": "m, pivot to the pendulum's centre of mass",
        "J": "kg m^2, pendulum about its centre of mass",
        "b": "N s/m, cart viscous friction",
        "g": "m/s^2",
        "coulomb": "N, cart sliding friction (0 = none)",
        "stiction": "N, breakaway force (0 = equal to coulomb)",
        "pivot_damping": "N m s/rad, pivot viscous friction",
        "pivot_coulomb": "N m, pivot dry friction",
    },
    "drive": {
        "R": "ohm, armature resistance",
        "L": "H, armature inductance (0 = ignore)",
        "Kt": "N m/A, torque constant",
        "Ke": "V s/rad, back-EMF constant",
        "gear_ratio": "-, motor turns per pulley turn",
        "pulley_radius": "m",
        "rotor_inertia": "kg m^2",
    },
    "driver": {
        "v_limit": "V, symmetric clamp",
        "watchdog": "s without a valid command",
        "counter_max_gap": "-, largest accepted step of the command's 4-bit counter",
        "current_limit": "A (0 = unlimited)",
        "update_period": "s, the power stage's PWM update (a command acts at the next one)",
    },
    "encoders": {
        "cart_m_per_count": "m/count",
        "pend_rad_per_count": "rad/count",
        "cart_sign": "+1 or -1",
        "pend_sign": "+1 or -1",
        "cart_offset_m": "m, added after scaling",
        "pend_offset_rad": "rad, added after scaling (upright = hanging rest + pi)",
        "rate": "Hz, encoder samples",
    },
    "track": {"length": "m, total travel; end stops at +-length/2"},
    "limits": {
        "theta_max": "rad, safe stop beyond",
        "x_max": "m, safe stop beyond (inside the end stops)",
        "catch_angle": "rad, balancing starts within",
        "stale_time": "s, older encoder data is a fault",
        "hold_force": "N, the most a resting cart's dry friction is trusted to hold (stuck-encoder watch)",
        "swing_voltage": "V, the most the swing-up drives the motor with",
        "swing_time": "s, swing-up time limit (then a safe stop)",
        "swing_x_max": "m, cart travel limit while swinging (a breach is a safe stop)",
        "swing_energy": "-, energy overshoot above upright, as a share of 2 m g l, that stops the swing-up",
    },
    "control": {
        "q": "-, LQR Q diagonal on [theta, theta_dot, x, x_dot]",
        "r": "-, LQR R",
        "rate": "Hz, control loop",
        "input": "force, acceleration or voltage (hil run needs voltage)",
        "compute_latency": "s, lock-step timing: the command leaves this long after its sample was read",
        "friction": "observer, feedforward or none: the friction compensation (docs/friction.md)",
    },
    "estimator": {
        "force_noise": "N, process noise std per sample",
        "meas_noise_scale": "-, measurement noise in multiples of the quantisation noise",
        "disturbance_drift": "N/sqrt(s), how fast the observer's force on the cart may wander",
    },
    "swingup": {
        "a_max": "m/s^2, the largest cart acceleration asked for (0 = from the drive and a_margin)",
        "k": "-, energy gain on (E - E0) / (2 m g l)",
        "k_x": "1/s^2, cart centring on position",
        "k_v": "1/s, cart centring on velocity",
        "e0_margin": "-, target energy above upright, as a share of 2 m g l",
        "attempts": "-, catches tried before a safe stop",
        "catch_rate": "rad/s, the hand-over's rate bound when the design has no catch region",
        "a_margin": "-, share of the resting cart's acceleration at limits.swing_voltage that a_max defaults to",
        "catch_x_share": "-, the catch's predicted cart excursion must stay inside this share of limits.x_max",
    },
    "bus": {
        "bitrate": "bit/s, lock-step frame timing",
        "load": "-, share of the bus a foreign node's frames take (0 = none)",
        "load_id": "-, their 11-bit ID (0x100 wins over every frame of ours)",
    },
}


def toml_value(v: Any) -> str:
    """A TOML literal that reads back as ``v`` exactly (floats by ``repr``, strings as basic strings)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML literal for {v!r}")  # pragma: no cover - every parameter type is above


def params_toml(p: params_mod.RigParams) -> str:
    """The whole parameter set ``p`` as a TOML file :func:`hil.params.load` reads back to ``p``."""
    lines = [
        f"# hil parameters {p.name}: every section and key (SI units); load with --params FILE",
        'base = "default"',
        f"name = {toml_value(p.name)}",
    ]
    for section, cls in params_mod.SECTIONS.items():
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        lines += ["", f"[{section}]  # {doc}"]
        obj = getattr(p, section)
        rows = [(f"{f.name} = {toml_value(getattr(obj, f.name))}", UNITS[section][f.name]) for f in fields(obj)]
        width = max(len(r[0]) for r in rows)
        lines += [f"{text:{width}s}  # {unit}" for text, unit in rows]
    return "\n".join(lines) + "\n"


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``params`` to ``hil``'s subparsers."""
    p = sub.add_parser("params", help="print a full parameter set as a TOML file (to copy and edit)")
    p.add_argument("params", metavar="PRESET|FILE", help=f"a preset ({', '.join(params_mod.PRESETS)}) or a TOML file")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override one parameter, e.g. cartpole.b=0 (repeatable)",
    )
    p.set_defaults(func=cmd_params)
    return p


def cmd_params(args: argparse.Namespace) -> int:
    """``hil params``."""
    print(params_toml(params_mod.load(args.params, args.overrides)), end="")
    return EXIT_OK

"""``hil design``, and the design options ``hil sim`` and ``hil run`` share (``--rate``, ``--q``, ``--r``,
``--design``)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from hil.cli.args import EXIT_OK, add_params_arguments, check_loop_rate, dumps_json, floats, params_from_args, positive
from hil.errors import HilError
from hil.params import INPUT_KINDS, RigParams, to_dict

# the parameter sections a design is made from (the model, the noise figures, Q, R, rate and input)
DESIGN_SECTIONS = ("cartpole", "drive", "encoders", "estimator", "control")


def design_params(p: RigParams) -> dict[str, dict[str, Any]]:
    """The parameters a design of ``p`` depends on, as plain data (stored in ``hil design --json``)."""
    d = to_dict(p)
    return json.loads(json.dumps({s: d[s] for s in DESIGN_SECTIONS}))  # tuples as lists, as read back


def check_frozen_design(args: argparse.Namespace, rep: dict[str, Any], p: RigParams) -> None:
    """:class:`HilError` when ``--design`` meets options it would ignore (``--q``, ``--r``) or was made for other
    parameters than ``--params``/``--set`` give (a ``--set control.*`` the design does not have is one)."""
    # a --set control.* that agrees with the design is harmless; one that differs is named by the check below
    ignored = [o for o, v in (("--q", args.q), ("--r", args.r)) if v is not None]
    if ignored:
        raise HilError(f"{', '.join(ignored)} would be ignored: --design {args.design} has its own gains; drop "
                       "the option, or make a new design with it (hil design ... --json > FILE.json)")
    stored = rep.get("design_params")
    if not isinstance(stored, dict):
        raise HilError(f"design {args.design} does not say which parameters it was made for: make it again "
                       "with hil design --params ... --json")
    now = design_params(p)
    diff = [f"{s}.{k}" for s in DESIGN_SECTIONS for k in now[s] if stored.get(s, {}).get(k) != now[s][k]]
    if diff:
        shown = ", ".join(f"{k} = {_value(stored, k)} there, {_value(now, k)} here" for k in diff[:3])
        more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
        raise HilError(f"design {args.design} was made for other parameters than --params {p.name}: {shown}{more}; "
                       f"make a new design with the same --params/--set (hil design ... --json > FILE.json)")


def _value(d: dict[str, Any], key: str) -> Any:
    section, name = key.split(".", 1)
    return d.get(section, {}).get(name)


def add_design_arguments(p: argparse.ArgumentParser, *, frozen: bool = False) -> None:
    """``--rate``, ``--q``, ``--r``; with ``frozen``, ``--design FILE.json`` too."""
    if frozen:
        p.add_argument("--design", metavar="FILE.json", default=None,
                       help="run this frozen design (hil design --json output) instead of designing at start-up")
    p.add_argument("--rate", type=positive, default=None, help="loop rate [Hz] (default: the params' control.rate)")
    p.add_argument("--q", type=floats(4), default=None, metavar="Q1,Q2,Q3,Q4",
                   help="diagonal of Q on [theta, theta_dot, x, x_dot] (default 250,0,10,0)")
    p.add_argument("--r", type=positive, default=None, help="R (default 0.1)")


def design_from_args(args: argparse.Namespace, p: RigParams, kind: str | None = None) -> Any:
    """The design the options ask for: a frozen one read from ``--design``, or one made from ``p``."""
    from hil.control.design import design_from_report, make_design

    if getattr(args, "design", None):
        try:
            with open(args.design, encoding="utf-8") as fh:
                rep = json.load(fh)
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
            raise HilError(f"cannot read design {args.design}: {err}") from None
        if not isinstance(rep, dict):
            raise HilError(f"cannot read design {args.design}: not a design report (a JSON object)")
        d = design_from_report(rep)
        if kind and d.model.input != kind:
            raise HilError(f"design {args.design} is for {d.model.input} input; this needs {kind}")
        if args.rate and abs(1.0 / d.dt - args.rate) > 1e-9:
            raise HilError(f"design {args.design} is for {1.0 / d.dt:g} Hz, not --rate {args.rate:g}")
        check_frozen_design(args, rep, p)
        return d
    if args.rate is not None:
        check_loop_rate(args.rate, "--rate")
    else:
        check_loop_rate(p.control.rate, "control.rate")
    return make_design(p, kind=kind or getattr(args, "input", None), rate=args.rate, q=args.q, r=args.r)


def register(sub: Any) -> argparse.ArgumentParser:
    """Add ``design`` to ``hil``'s subparsers."""
    d = sub.add_parser("design", help="print the linear model, LQR gains, poles and Kalman gain")
    add_params_arguments(d)
    d.add_argument("--input", choices=INPUT_KINDS, default=None, help="model input (default voltage)")
    add_design_arguments(d)
    d.add_argument("--json", action="store_true", help="machine-readable output")
    d.add_argument("-o", "--output", metavar="FILE.json", default=None,
                   help="also write the design, with its catch region, as JSON (for hil sim/run --design)")
    d.add_argument("--no-catch-region", action="store_true",
                   help="skip the catch region (its grid of nonlinear simulations takes seconds)")
    d.set_defaults(func=cmd_design)
    return d


def _fmt_matrix(m: Any, indent: str = "    ") -> str:
    return "\n".join(indent + "  ".join(f"{v:12.5g}" for v in row) for row in m)


def cmd_design(args: argparse.Namespace) -> int:
    """``hil design``."""
    from hil.control.design import design_report
    from hil.control.model import tf_coefficients, transfer_functions

    p = params_from_args(args)
    d = design_from_args(args, p)
    if not args.no_catch_region and d.model.input == "voltage" and d.catch is None:
        from hil.app.catch_region import with_catch_region

        d = with_catch_region(p, d)
    rep = design_report(d)
    tfs = {k: tf_coefficients(v) for k, v in transfer_functions(d.model).items()}
    rep["transfer_functions"] = tfs
    rep["params"] = p.name
    rep["design_params"] = design_params(p)
    if args.output:
        try:
            with open(args.output, "w", encoding="utf-8") as fh:
                fh.write(dumps_json(rep) + "\n")
        except OSError as err:
            raise HilError(f"cannot write {args.output}: {err}") from None
    if args.json:
        print(dumps_json(rep))
        return EXIT_OK
    print(f"design for {p.name}: {rep['input']} input [{rep['input_unit']}], {rep['rate_hz']:g} Hz")
    print(f"states: {', '.join(rep['states'])}; outputs: {', '.join(rep['outputs'])}")
    print("A =\n" + _fmt_matrix(d.model.A))
    print("B =\n" + _fmt_matrix(d.model.B))
    print("C =\n" + _fmt_matrix(d.model.C))
    print(f"Q = diag({', '.join(f'{v:g}' for v in rep['Q'])}), R = {rep['R']:g}")
    print("K (continuous lqr)  = [" + "  ".join(f"{v:.4f}" for v in rep["K_continuous"]) + "]")
    print("K (discrete dlqr)   = [" + "  ".join(f"{v:.4f}" for v in rep["K_discrete"]) + "]")
    print("closed-loop poles (continuous): " + ", ".join(f"{re:.3f}{im:+.3f}j" for re, im in rep["poles_continuous"]))
    print("closed-loop poles (discrete):   " + ", ".join(f"{re:.5f}{im:+.5f}j" for re, im in rep["poles_discrete"]))
    print("Kalman gain (measurement update, columns theta, x) =\n" + _fmt_matrix(d.K_f))
    if d.friction != "none":
        ff = f" ({d.coulomb_v:.3f} V beyond {d.ff_deadband * 1e3:.2f} mm/s)" if d.friction == "feedforward" else ""
        print(f"friction compensation: {d.friction}{ff}")
    if d.catch is not None:
        _print_catch_region(d.catch)
    for name, tf in tfs.items():
        num = ", ".join(f"{c:.5g}" for c in tf["num"])
        den = ", ".join(f"{c:.5g}" for c in tf["den"])
        print(f"{name}: num [{num}]  den [{den}]")
    return EXIT_OK


def _print_catch_region(c: Any) -> None:
    """The catch region as a table of recovered rates per angle, and what the catches needed."""
    print(f"catch region (recovered from rest-cart starts; the controller arms inside {c.margin:.0%} of it):")
    for th, lo, hi in zip(c.thetas, c.lo, c.hi):
        rates = f"theta_dot in [{lo:+.1f}, {hi:+.1f}] rad/s" if lo <= hi else "none"
        print(f"    theta {th:+.2f} rad: {rates}   (and the mirror image)")
    lim = f"{c.current_limit:g} A" if c.current_limit > 0 else "no current limit"
    print(f"catches need up to {c.peak_voltage:.1f} V and {c.peak_current:.2f} A (driver: {c.v_limit:g} V, {lim})")
    for why in c.within_driver:
        print(f"  beyond the driver: {why}")

"""The realism table (issue 9): how the balance fares with each of the real rig's effects, one at a time and
all together, and the targets check.

Every row is one lock-step run of the sweep kind ``realism`` (a :class:`hil.sweep.spec.RunSpec`; serial, a
local pool or Dask give the same rows): the catch from 0.2 rad and ``duration`` seconds of balance at 1 kHz.
Each effect is put into **design and rig** (``set_``, as ``--set``): the controller is told that the rig
has dry friction, a current limit, a bus, at the nominal value, and configures itself from that (its
stuck-encoder watch treats a cart at rest as possible only when the design has dry friction, the catch
region respects the current limit). It does not know the value exactly: the mismatch rows keep the design at
Coulomb 0.5 N and give the rig half or twice that (``rig_set``, as ``--rig-set``). A design told the rig is
frictionless, on a rig with 0.5 N, faults "encoder stuck" by design (the row says so): a cart that never
moves upright is then a frozen encoder. The ``quanser-ip02`` row is that preset for design and rig (its
published figures and its estimated dry friction), with the pivot's dry friction added.

"After settling" is the second half of the run: the pendulum settles within about 1-2 s, the cart comes
back from the catch's excursion within a few seconds more. The armature current is the plant's quasi-static
current at each cycle's end, ``(V - Ke Kg x_dot / r) / R`` under the applied voltage, held to the amplifier's
limit: the armature's L/R (69 us) has decayed to e^-10 and less by the next deadline, so this is the plant's
integrated current state there (``tests/test_realism.py`` checks it against the plant).

``python3 -m hil.suites.realism [--json] [--workers N] [--scheduler ADDR]`` prints the tables of docs/rig.md.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.sweep.execute import _design, run_kind, sim_options
from hil.sweep.spec import RunSpec

DURATION = 30.0  # s of each table row
TARGET_DURATION = 60.0  # s of each targets row (issue 9: "never faults in 60 s")
THETA0 = 0.2  # rad: the catch
SEED = 1
STICTION_RATIO = 1.3  # issue 9: stiction 1.3 x Coulomb
PIVOT = ("cartpole.pivot_damping=0.0024", "cartpole.pivot_coulomb=0.0005")  # Quanser's Bp; a dry pivot estimate


@dataclass(frozen=True)
class Row:
    """One row: a label, the group it belongs to, the preset, the rig-only and design+rig overrides, options."""

    label: str
    group: str
    rig_set: tuple[str, ...] = ()
    params: str = "default"
    set_: tuple[str, ...] = ()
    options: tuple[tuple[str, Any], ...] = ()
    duration: float = DURATION
    target_pp_m: float | None = None  # targets: the cart's largest peak-to-peak after settling [m]


def coulomb(f: float) -> tuple[str, ...]:
    """The cart's Coulomb friction ``f`` [N] with stiction 1.3 times it."""
    return (f"cartpole.coulomb={f!r}", f"cartpole.stiction={round(f * STICTION_RATIO, 6)!r}")


def target_rig(f: float) -> tuple[str, ...]:
    """The targets' rig: Coulomb ``f`` [N] (stiction 1.3 f), pivot friction, a 4 A amplifier, 1 Mbit/s."""
    return (*coulomb(f), *PIVOT, "driver.current_limit=4.0", "bus.bitrate=1000000.0")


ROWS: tuple[Row, ...] = (
    Row("ideal (no effect, --ideal-timing)", "reference", options=(("ideal_timing", True),)),
    *(Row(f"Coulomb {f:g} N, stiction {f * STICTION_RATIO:.2g} N", "cart dry friction", set_=coulomb(f))
      for f in (0.0, 0.1, 0.5, 1.0, 2.0)),
    Row("design 0.5 N, rig 0.25 N (stiction 1.3x)", "friction mismatch", coulomb(0.25), set_=coulomb(0.5)),
    Row("design 0.5 N, rig 1 N (stiction 1.3x)", "friction mismatch", coulomb(1.0), set_=coulomb(0.5)),
    Row("design 0.5 N, rig 2 N (stiction 1.3x)", "friction mismatch", coulomb(2.0), set_=coulomb(0.5)),
    Row("design frictionless, rig 0.5 N (stiction 0.65 N)", "friction mismatch", coulomb(0.5)),
    Row("pivot: Bp 0.0024 N m s/rad, dry 0.5 mN m", "pivot friction", set_=PIVOT),
    *(Row(f"current limit {a:g} A", "amplifier", set_=(f"driver.current_limit={a!r}",)) for a in (4.0, 3.0, 2.0)),
    Row("1 Mbit/s", "bus timing", set_=("bus.bitrate=1000000.0",)),
    Row("500 kbit/s", "bus timing", set_=("bus.bitrate=500000.0",)),
    Row("500 kbit/s, 50 % foreign load (saturated)", "bus timing", set_=("bus.bitrate=500000.0", "bus.load=0.5")),
    Row("500 kbit/s, 30 % foreign load", "bus timing", set_=("bus.bitrate=500000.0", "bus.load=0.3")),
    Row("all: quanser-ip02 (its 0.35 / 0.45 N, Bp, 4 A, 1 Mbit/s) + dry pivot 0.5 mN m", "all effects",
        params="quanser-ip02", set_=("cartpole.pivot_coulomb=0.0005",)),
    Row("all: default rig, Coulomb 0.5 N, pivot, 4 A, 500 kbit/s + 30 % load", "all effects",
        set_=(*target_rig(0.5)[:-1], "bus.bitrate=500000.0", "bus.load=0.3")),
    Row("all at 200 Hz: default rig, Coulomb 0.5 N, pivot, 4 A, 1 Mbit/s", "all effects", set_=target_rig(0.5),
        options=(("rate", 200.0),)),
)
TARGETS: tuple[Row, ...] = (
    Row("Coulomb 0.5 N, stiction 0.65 N, pivot, 4 A, 1 Mbit/s", "targets", set_=target_rig(0.5),
        duration=TARGET_DURATION, target_pp_m=0.010),
    Row("Coulomb 1 N, stiction 1.3 N, pivot, 4 A, 1 Mbit/s", "targets", set_=target_rig(1.0),
        duration=TARGET_DURATION, target_pp_m=0.020),
)

REALISM_COLUMNS = ("label", "group", "balanced", "caught", "outcome", "settle_time_s", "theta_rms_after_rad",
                   "max_abs_theta_after_rad", "cart_pp_after_m", "cart_mean_after_m", "fault_count", "first_fault",
                   "max_abs_voltage_v", "max_abs_current_a", "current_limit_a", "delay_p50_us", "delay_max_us",
                   "bus_busy_fraction", "rate_hz", "duration_s", "end_stop_impacts")


def specs_of(rows: Sequence[Row], *, seed: int = SEED, duration: float | None = None) -> list[RunSpec]:
    """The ``realism`` runs of ``rows``, in order (``duration`` [s] replaces each row's own when given)."""
    return [RunSpec(index=i, kind="realism", params=r.params, set_=r.set_, rig_set=r.rig_set, theta0=THETA0,
                    duration=r.duration if duration is None else duration, seed=seed,
                    options=(("group", r.group), ("label", r.label), *r.options))
            for i, r in enumerate(rows)]


def armature_current(p: Any, applied_v: np.ndarray, x_dot: np.ndarray) -> np.ndarray:
    """The armature current [A] the plant holds at each cycle's end: ``(V - Ke Kg x_dot / r) / R`` held to
    ``driver.current_limit`` (0: none); ``applied_v`` [V], ``x_dot`` [m/s]."""
    d = p.drive
    i = (applied_v - d.Ke * d.gear_ratio * x_dot / d.pulley_radius) / d.R
    lim = p.driver.current_limit
    return np.clip(i, -lim, lim) if lim > 0 else i


def after_settling(res: Any, p_rig: Any) -> dict[str, Any]:
    """The realism columns from a finished :class:`hil.app.sim.SimResult` on the rig ``p_rig``."""
    from hil.control.angles import wrap_angle

    tel = res.node.telemetry.array()
    t = tel["t"] - tel["t"][0]
    theta = np.array([wrap_angle(v) for v in tel["theta_true"]])
    late = t >= t[-1] / 2
    x = tel["x_true"][late]
    i = armature_current(p_rig, tel["applied_voltage"], tel["x_dot_true"])
    return {
        "theta_rms_after_rad": float(np.sqrt(np.mean(theta[late] ** 2))),
        "max_abs_theta_after_rad": float(np.max(np.abs(theta[late]))),
        "cart_pp_after_m": float(np.ptp(x)),
        "cart_mean_after_m": float(np.mean(x)),
        "max_abs_current_a": float(np.max(np.abs(i))),
    }


def realism_options(spec: RunSpec) -> tuple[str, str, dict[str, Any]]:
    """(label, group, the ``sim`` options) of a ``realism`` run, checked (ValueError when wrong)."""
    opts = dict(spec.options)
    label, group = opts.pop("label", ""), opts.pop("group", "")
    if not isinstance(label, str) or not isinstance(group, str):
        raise ValueError(f"options label and group: expected strings, got {label!r}, {group!r}")
    return label, group, sim_options(RunSpec(index=spec.index, options=tuple(opts.items())))


@run_kind("realism", REALISM_COLUMNS[2:], options=realism_options)
def run_realism_kind(spec: RunSpec) -> dict[str, Any]:
    """A lock-step run of the rig (``params`` + ``set_`` + ``rig_set``) under the design of ``params`` +
    ``set_``, catch from ``theta0``, and the realism columns (see the module)."""
    from hil import params as params_mod
    from hil.app.outcome import why_not_balanced
    from hil.app.sim import SimConfig, run_sim

    label, group, opts = realism_options(spec)
    design = _design(spec.params, spec.set_, opts.get("rate"), None, None)
    p = params_mod.load(spec.params, spec.set_)
    rp = params_mod.rig_override(p, spec.rig_set) if spec.rig_set else p
    cfg = SimConfig(duration=spec.duration, theta0=spec.theta0, rate=1.0 / design.dt, lockstep=True, seed=spec.seed,
                    rig_params=rp if spec.rig_set else None, ideal_timing=bool(opts.get("ideal_timing", False)))
    res = run_sim(p, design, cfg)
    s = res.summary
    caught = res.node.ctl.balance_start is not None
    delay = s["sensor_to_actuator_delay_us"]
    return {
        "label": label, "group": group, "balanced": bool(s["balanced"]), "caught": caught,
        "outcome": "balanced" if s["balanced"] else why_not_balanced(s, caught=caught),
        "settle_time_s": s["settle_time_s"], **after_settling(res, rp),
        "fault_count": len(s["faults"]), "first_fault": s["faults"][0]["reason"] if s["faults"] else "",
        "max_abs_voltage_v": s["max_abs_voltage_v"], "current_limit_a": rp.driver.current_limit,
        "delay_p50_us": delay.get("p50"), "delay_max_us": delay.get("max"),
        "bus_busy_fraction": s["timing_model"].get("bus_busy_fraction"), "rate_hz": 1.0 / design.dt,
        "duration_s": spec.duration, "end_stop_impacts": s["end_stop_impacts"],
    }


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} s"


def _cells(r: dict[str, Any]) -> list[str]:
    if r.get("error"):
        return [r.get("label", r["run"]), f"ERROR: {r['error']}"] + ["-"] * 7
    faults = "none" if r["fault_count"] == 0 else f"**{r['fault_count']}: {r['first_fault']}**"
    delay = "-" if r["delay_p50_us"] is None or r["delay_p50_us"] != r["delay_p50_us"] else (
        f"{r['delay_p50_us']:.0f} / {r['delay_max_us']:.0f} us")
    return [r["label"], "yes" if r["balanced"] else f"**no: {r['outcome']}**", _ms(r["settle_time_s"]),
            f"{math.degrees(r['theta_rms_after_rad']):.3f} deg", f"{r['cart_pp_after_m'] * 1e3:.1f} mm", faults,
            f"{r['max_abs_voltage_v']:.1f} V", f"{r['max_abs_current_a']:.2f} A", delay]


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The realism table as Markdown."""
    out = ["| effect (design and rig, unless it says) | balanced | settle time | theta rms after settling "
           "| cart p-p after settling | faults | max abs V | max abs i | sensor-to-actuator delay p50 / max |",
           "|---|---|---|---|---|---|---|---|---|"]
    out += ["| " + " | ".join(c.replace("|", "\\|") for c in _cells(r)) + " |" for r in rows]
    return "\n".join(out)


def target_checks(row: dict[str, Any], target_pp_m: float) -> dict[str, bool]:
    """Issue 9's targets on one run: caught, no fault, |theta| within 0.5 deg after settling, cart p-p."""
    if row.get("error"):
        return {"catches": False, "no fault": False, "theta within 0.5 deg": False, "cart p-p": False}
    return {"catches": bool(row["caught"]), "no fault": row["fault_count"] == 0,
            "theta within 0.5 deg": row["balanced"] and row["max_abs_theta_after_rad"] <= math.radians(0.5),
            "cart p-p": row["cart_pp_after_m"] <= target_pp_m}


def targets_markdown(rows: Sequence[dict[str, Any]], targets: Sequence[Row] = TARGETS) -> str:
    """The targets check as Markdown."""
    out = ["| design and rig (60 s) | catches from 0.2 rad | faults | max abs theta after settling | "
           "cart p-p after settling (target) | met |", "|---|---|---|---|---|---|"]
    for r, t in zip(rows, targets):
        assert t.target_pp_m is not None
        ok = target_checks(r, t.target_pp_m)
        if r.get("error"):
            out.append(f"| {t.label} | ERROR: {r['error']} | - | - | - | **no** |")
            continue
        out.append(f"| {t.label} | {'yes' if r['caught'] else '**no**'} | "
                   f"{'none' if r['fault_count'] == 0 else r['first_fault']} | "
                   f"{math.degrees(r['max_abs_theta_after_rad']):.3f} deg | {r['cart_pp_after_m'] * 1e3:.1f} mm "
                   f"(<= {t.target_pp_m * 1e3:g} mm) | {'yes' if all(ok.values()) else '**no**'} |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """``python3 -m hil.suites.realism [--json] [--workers N] [--scheduler ADDR] [--duration S]``.

    Exit 0 when every row balanced without a fault and the targets are met (or SIGINT/SIGTERM stopped it:
    the rows so far, marked partial), 1 otherwise, 2 on a usage error."""
    import time

    from hil.cli.args import EXIT_NOT_BALANCED, EXIT_OK, EXIT_USAGE, Parser, dumps_json, positive
    from hil.cli.batch import add_backend_arguments, run_batch
    from hil.cli.progress import add_progress_arguments
    from hil.cli.signals import stop_signals
    from hil.errors import HilError
    from hil.sweep.execute import check_runs

    ap = Parser(prog="python3 -m hil.suites.realism",
                description="The realism table: the balance with each of the rig's real effects (docs/rig.md).")
    ap.add_argument("--json", action="store_true", help="machine-readable rows")
    ap.add_argument("--duration", type=positive, default=None,
                    help=f"simulated seconds per run (default {DURATION:g}, the targets {TARGET_DURATION:g})")
    ap.add_argument("--seed", type=int, default=SEED, help="the runs' seed (default 1)")
    ap.add_argument("--no-targets", action="store_true", help="the table only, without the 60 s targets runs")
    add_backend_arguments(ap)
    add_progress_arguments(ap)
    args = ap.parse_args(argv)
    rows_def = ROWS + (() if args.no_targets else TARGETS)
    specs = specs_of(rows_def, seed=args.seed, duration=args.duration)
    wall0 = time.perf_counter()
    with stop_signals() as flag:
        try:
            check_runs(specs)
        except HilError as err:
            print(f"python3 -m hil.suites.realism: error: {err}", file=sys.stderr)
            return EXIT_USAGE
        batch = run_batch(flag, args, "realism", specs, [r.label for r in rows_def])
        done, stopped_by = batch.rows, batch.stopped_by
        flag.finish()
        rows = [{"label": r.label, **done[s.run_id]} for s, r in zip(specs, rows_def) if s.run_id in done]
        table = [r for r, d in zip(rows, rows_def) if d.target_pp_m is None]
        targets = [r for r, d in zip(rows, rows_def) if d.target_pp_m is not None]
        wall = time.perf_counter() - wall0
        if args.json:
            print(dumps_json({"rows": table, "targets": targets, "partial": stopped_by is not None,
                              "interrupted_by": stopped_by, "wall_seconds": wall,
                              "backend": batch.backend, "workers": batch.workers}))
        else:
            print(markdown(table))
            if targets:
                print()
                print(targets_markdown(targets, [d for d in rows_def if d.target_pp_m is not None]))
            print(f"\n{len(rows)} lock-step runs, catch from {THETA0:g} rad, seed {args.seed}, {wall:.0f} s on "
                  f"{batch.backend} ({batch.workers} workers)")
            if stopped_by:
                print(f"partial: stopped by {stopped_by} after {len(rows)} of {len(specs)} runs")
    if stopped_by:
        return EXIT_OK
    ok = all(not r.get("error") and r["balanced"] and r["fault_count"] == 0 for r in table)
    ok = ok and all(all(target_checks(r, d.target_pp_m).values())
                    for r, d in zip(targets, [d for d in rows_def if d.target_pp_m is not None]))
    return EXIT_OK if ok else EXIT_NOT_BALANCED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Issue 11's recovery study: identify simulated rigs whose parameters the identifier does not know, and
check that the design from what was identified catches and balances the true rig as the true design does.

One run of the sweep kind ``identify`` (``tools/sweeps/identify-recovery.toml``, ``hil sweep``):

1. START is ``params`` + ``set_`` (the nominal rig: all the identifier knows), the hidden rig is START +
   ``rig_set`` (the draw). Option ``measured`` names keys a lab measures directly (the pendulum weighed,
   its centre of mass found by balancing it on an edge): START takes the rig's value of those, nothing else.
2. ``hil identify --sim-params``'s path: the experiments in lock-step against the hidden rig, through the
   CAN frames only (:func:`hil.ident.session.run_lockstep`), then the fit (:func:`hil.ident.fit.identify`).
3. Each identified combination and each physical parameter of the written file against the truth:
   relative error [%], whether the 95 % interval holds the truth, whether the error is within the
   tolerance (:data:`TOLERANCE_PCT`; dry friction: 10 % or 0.05 N).
4. The LQR (voltage input, the controller's defaults) designed from the identified file and from the
   truth, each in a lock-step run of ``duration`` s on the true rig from ``theta0``: balanced, settle time,
   and their ratio (as good as true: both balanced, settle times within 10 %).
"""

from __future__ import annotations

import math
import time
from typing import Any

from hil.sweep.execute import run_kind
from hil.sweep.spec import RunSpec

OPTIONS = {"measured": str, "rate": float, "decay": float}  # measured: keys separated by commas; decay [s]
# the combinations the data determine (hil.ident.fit) and the file's physical keys, compared with the truth
COMBINATIONS = ("M_total", "force_per_volt", "b_total", "coulomb", "L_eq", "R", "emf_per_speed")
PHYSICAL = {"M": ("cartpole", "M"), "J": ("cartpole", "J"), "b": ("cartpole", "b"), "R": ("drive", "R"),
            "Kt": ("drive", "Kt")}
TOLERANCE_PCT = 5.0
FRICTION_TOLERANCE = (10.0, 0.05)  # % or N, whichever is larger
SETTLE_TOLERANCE = 0.10

COLUMNS = (
    "balanced", "settle_time_s", "outcome", "experiments_ended", "rig_s", "experiments_wall_s", "fit_wall_s",
    "scale_from",
    *(f"err_{k}_pct" for k in COMBINATIONS), *(f"in_ci_{k}" for k in COMBINATIONS),
    *(f"err_{k}_pct" for k in PHYSICAL if k not in COMBINATIONS), "coulomb_true_n", "coulomb_err_n",
    "within_tolerance", "worst_param", "worst_err_pct", "cart_x_quanta", "decay_theta_quanta",
    "validation_x_rms_m", "validation_theta_rms_rad",
    "balanced_identified", "settle_identified_s", "balanced_true", "settle_true_s", "settle_ratio",
    "as_good_as_true",
)


def options_of(spec: RunSpec) -> dict[str, Any]:
    """The ``identify`` kind's options, checked: ``measured`` (keys START takes from the rig), ``rate`` [Hz],
    ``decay`` [s] (the free decay, as ``hil identify --decay``; default ``hil.ident.experiments.DECAY_S``)."""
    opts = dict(spec.options)
    for k, v in opts.items():
        if k not in OPTIONS:
            raise ValueError(f"unknown option {k!r} of an identify run; known: {', '.join(OPTIONS)}")
        if not isinstance(v, OPTIONS[k]) or (OPTIONS[k] is float and isinstance(v, bool)):
            raise ValueError(f"option {k}: expected {OPTIONS[k].__name__}, got {v!r}")
    if "decay" in opts and not 3.0 <= opts["decay"] <= 60.0:  # hil identify --decay's range
        raise ValueError(f"option decay: expected 3..60 s, got {opts['decay']!r}")
    if "rate" in opts and not 10.0 <= opts["rate"] <= 10_000.0:
        raise ValueError(f"option rate: expected 10..10000 Hz, got {opts['rate']!r}")
    for key in measured_keys(opts):
        sec, _, name = key.partition(".")
        if not name or name not in _fields(sec):
            raise ValueError(f"option measured: {key!r} is not a parameter (SECTION.KEY, e.g. cartpole.m)")
    return opts


def measured_keys(opts: dict[str, Any]) -> list[str]:
    """The ``measured`` option's keys (comma-separated SECTION.KEY)."""
    return [k.strip() for k in opts.get("measured", "").split(",") if k.strip()]


def _fields(section: str) -> set[str]:
    """The keys of parameter section ``section`` (empty for no such section)."""
    import dataclasses

    from hil.params import SECTIONS

    sec = SECTIONS.get(section)
    return {f.name for f in dataclasses.fields(sec)} if sec is not None else set()


def start_and_truth(spec: RunSpec) -> tuple[Any, Any]:
    """(START, the hidden rig) of ``spec``: START takes the rig's value of each ``measured`` key."""
    from hil import params as params_mod

    start = params_mod.load(spec.params, spec.set_)
    truth = params_mod.rig_override(start, spec.rig_set)
    measured = measured_keys(options_of(spec))
    if measured:
        sets = []
        for key in measured:
            sec, name = key.split(".", 1)
            sets.append(f"{key}={getattr(getattr(truth, sec), name)!r}")
        start = params_mod.override(start, sets)
    return start, truth


def relative_pct(got: float, want: float) -> float | None:
    """(got - want) / want [%], None when the truth is 0."""
    return 100.0 * (got - want) / want if want else None


def balance(design_params: Any, rig: Any, spec: RunSpec, rate: float | None) -> dict[str, Any]:
    """A lock-step catch from ``spec.theta0`` and ``spec.duration`` s of balance on ``rig`` under the LQR of
    ``design_params``: balanced, settle time [s]."""
    from hil.app.sim import SimConfig, run_sim
    from hil.control.design import make_design

    design = make_design(design_params, kind="voltage", rate=rate)
    cfg = SimConfig(duration=spec.duration, theta0=spec.theta0, rate=1.0 / design.dt, lockstep=True, seed=spec.seed,
                    rig_params=rig)
    s = run_sim(design_params, design, cfg).summary
    return {"balanced": bool(s["balanced"]), "settle_time_s": s["settle_time_s"]}


@run_kind("identify", COLUMNS, options=options_of)
def run_identify_kind(spec: RunSpec) -> dict[str, Any]:
    """Identify the hidden rig of ``spec`` through its frames, compare with the truth, balance it (module)."""
    from hil.ident.experiments import DECAY_S, Safety, plan
    from hil.ident.fit import combinations, identify, to_params, validate
    from hil.ident.session import run_lockstep

    opts = options_of(spec)
    start, truth = start_and_truth(spec)
    safety = Safety.from_params(start)
    session = run_lockstep(truth, start, safety, segments=plan(start, safety, decay=opts.get("decay", DECAY_S)))
    exp = session.experiments
    row: dict[str, Any] = {"experiments_ended": exp.reason, "rig_s": session.rig_seconds,
                           "experiments_wall_s": session.wall_seconds}
    if exp.reason != "complete":
        return {**row, "balanced": False, "outcome": f"experiments stopped: {exp.reason}"}
    t0 = time.perf_counter()
    fit, windows = identify(session.record, start)
    row["fit_wall_s"] = time.perf_counter() - t0
    ident = to_params(start, fit.values)
    val = validate(ident, windows)
    row.update(scale_from="current" if fit.motor else "pendulum", cart_x_quanta=fit.residual_rms.get("cart_x_quanta"),
               decay_theta_quanta=fit.residual_rms.get("decay_theta_quanta"),
               validation_x_rms_m=val.get("x_rms_m"), validation_theta_rms_rad=val.get("theta_rms_rad"))
    true_c = combinations(truth)
    errs: dict[str, float] = {}
    for k in COMBINATIONS:
        if k == "coulomb":
            continue
        e = relative_pct(fit.values[k], true_c[k])
        row[f"err_{k}_pct"] = e
        ci = 1.96 * fit.std.get(k, math.nan)
        row[f"in_ci_{k}"] = bool(abs(fit.values[k] - true_c[k]) <= ci) if math.isfinite(ci) else None
        if e is not None:
            errs[k] = e
    for k, (sec, key) in PHYSICAL.items():
        e = relative_pct(getattr(getattr(ident, sec), key), getattr(getattr(truth, sec), key))
        if k not in COMBINATIONS:
            row[f"err_{k}_pct"] = e
        if e is not None:
            errs.setdefault(k, e)
    fc_true, fc = truth.cartpole.coulomb, fit.values["coulomb"]
    row.update(coulomb_true_n=fc_true, coulomb_err_n=fc - fc_true, err_coulomb_pct=relative_pct(fc, fc_true))
    ci = 1.96 * fit.std.get("coulomb", math.nan)
    row["in_ci_coulomb"] = bool(abs(fc - fc_true) <= ci) if math.isfinite(ci) else None
    friction_ok = abs(fc - fc_true) <= max(FRICTION_TOLERANCE[0] / 100 * fc_true, FRICTION_TOLERANCE[1])
    worst = max(errs, key=lambda k: abs(errs[k]))
    row.update(within_tolerance=friction_ok and all(abs(e) <= TOLERANCE_PCT for e in errs.values()),
               worst_param=worst, worst_err_pct=errs[worst])
    rate = opts.get("rate")
    got, ref = balance(ident, truth, spec, rate), balance(truth, None, spec, rate)
    ratio = (got["settle_time_s"] / ref["settle_time_s"] if got["settle_time_s"] is not None and
             ref["settle_time_s"] else None)
    row.update(balanced=got["balanced"], settle_time_s=got["settle_time_s"],
               outcome="balanced" if got["balanced"] else "the identified design did not balance",
               balanced_identified=got["balanced"], settle_identified_s=got["settle_time_s"],
               balanced_true=ref["balanced"], settle_true_s=ref["settle_time_s"], settle_ratio=ratio,
               as_good_as_true=bool(got["balanced"] and ref["balanced"] and ratio is not None and
                                    abs(ratio - 1) <= SETTLE_TOLERANCE))
    return row


RECOVERY_KEYS = (*COMBINATIONS, *(k for k in PHYSICAL if k not in COMBINATIONS))


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The recovery table: per parameter the share of draws within tolerance, the median and worst error
    (and its run), the share whose 95 % interval holds the truth; as good as true; the times."""
    import numpy as np

    done = [r for r in rows if not r.get("error") and r.get("experiments_ended") == "complete"]
    params: dict[str, Any] = {}
    for k in RECOVERY_KEYS:
        errs = [(r["run"], _num(r.get(f"err_{k}_pct"))) for r in done]
        errs = [(run, e) for run, e in errs if e is not None]
        if k == "coulomb":
            ok = [abs(r["coulomb_err_n"]) <= max(FRICTION_TOLERANCE[0] / 100 * r["coulomb_true_n"],
                                                 FRICTION_TOLERANCE[1]) for r in done]
            worst_n = max(done, key=lambda r: abs(r["coulomb_err_n"]), default=None)
        else:
            ok = [abs(e) <= TOLERANCE_PCT for _, e in errs]
            worst_n = None
        ci = [r.get(f"in_ci_{k}") for r in done if r.get(f"in_ci_{k}") is not None]
        worst = max(errs, key=lambda re: abs(re[1]), default=(None, None))
        params[k] = {"draws": len(ok), "within": int(sum(ok)), "share": sum(ok) / len(ok) if ok else None,
                     "median_abs_pct": float(np.median([abs(e) for _, e in errs])) if errs else None,
                     "worst_pct": worst[1], "worst_run": worst[0],
                     "in_ci_share": sum(ci) / len(ci) if ci else None}
        if worst_n is not None:
            params[k].update(worst_n=worst_n["coulomb_err_n"], worst_n_run=worst_n["run"])
    ratios = [_num(r.get("settle_ratio")) for r in done]
    ratios = [v for v in ratios if v is not None]

    def spread(col: str) -> dict[str, float | None]:
        v = [x for x in (_num(r.get(col)) for r in done) if x is not None]
        return {"median": float(np.median(v)) if v else None, "max": max(v) if v else None}

    worst_ratio = max(done, key=lambda r: abs((_num(r.get("settle_ratio")) or 1e9) - 1), default=None)
    return {
        "runs": len(rows), "identified": len(done),
        "all_within": sum(1 for r in done if r.get("within_tolerance") is True),
        "params": params,
        "as_good_as_true": sum(1 for r in done if r.get("as_good_as_true") is True),
        "balanced_identified": sum(1 for r in done if r.get("balanced_identified") is True),
        "balanced_true": sum(1 for r in done if r.get("balanced_true") is True),
        "settle_ratio_median": float(np.median(ratios)) if ratios else None,
        "settle_ratio_range": [min(ratios), max(ratios)] if ratios else None,
        "settle_ratio_worst_run": worst_ratio["run"] if worst_ratio else None,
        "rig_s": spread("rig_s"), "experiments_wall_s": spread("experiments_wall_s"),
        "fit_wall_s": spread("fit_wall_s"),
        "not_within": [{"run": r["run"], "worst_param": r.get("worst_param"), "worst_err_pct": r.get("worst_err_pct")}
                       for r in done if r.get("within_tolerance") is not True],
        "not_identified": [{"run": r["run"], "why": r.get("error") or r.get("experiments_ended")}
                           for r in rows if r not in done],
    }


def _f(v: Any, fmt: str = "{:+.2f}") -> str:
    return "-" if v is None else fmt.format(v)


def markdown(s: dict[str, Any]) -> str:
    """The recovery summary as Markdown."""
    n = s["identified"]
    out = [f"recovery: {n} of {s['runs']} rigs identified; all parameters within tolerance on {s['all_within']}",
           "", "| parameter | within tolerance | median abs error | worst error (run) | truth inside the 95 % CI |",
           "|---|---|---|---|---|"]
    for k, p in s["params"].items():
        tol = f"{FRICTION_TOLERANCE[0]:g} % or {FRICTION_TOLERANCE[1]:g} N" if k == "coulomb" else \
            f"{TOLERANCE_PCT:g} %"
        share = "-" if p["share"] is None else f"{p['within']}/{p['draws']} ({100 * p['share']:.0f} %, {tol})"
        worst = f"{_f(p['worst_pct'])} % ({p['worst_run']})"
        if "worst_n" in p:
            worst += f"; {p['worst_n']:+.4f} N ({p['worst_n_run']})"
        ci = "-" if p["in_ci_share"] is None else f"{100 * p['in_ci_share']:.0f} %"
        out.append(f"| {k} | {share} | {_f(p['median_abs_pct'], '{:.2f}')} % | {worst} | {ci} |")
    rr = s["settle_ratio_range"]
    span = "-" if rr is None else f"{rr[0]:.4f}..{rr[1]:.4f}"
    rig, fit_s, wall = s["rig_s"], s["fit_wall_s"], s["experiments_wall_s"]
    out += ["", f"as good as true (both designs balanced the true rig, settle times within "
                f"{100 * SETTLE_TOLERANCE:g} %): {s['as_good_as_true']}/{n}; identified design balanced "
                f"{s['balanced_identified']}/{n}, true design {s['balanced_true']}/{n}; settle ratio median "
                f"{_f(s['settle_ratio_median'], '{:.4f}')}, range {span} (furthest from 1: "
                f"{s['settle_ratio_worst_run']})",
            f"experiments: rig time median {_f(rig['median'], '{:.1f}')} s, max {_f(rig['max'], '{:.1f}')} s "
            f"(wall {_f(wall['median'], '{:.1f}')} s); fit wall time median {_f(fit_s['median'], '{:.1f}')} s, "
            f"max {_f(fit_s['max'], '{:.1f}')} s"]
    for w in s["not_within"]:
        out.append(f"- run {w['run']}: worst {w['worst_param']} {_f(w['worst_err_pct'])} %")
    for w in s["not_identified"]:
        out.append(f"- run {w['run']}: not identified: {w['why']}")
    return "\n".join(out)

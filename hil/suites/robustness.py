"""Robustness of the control itself: how much frame loss, delay and model mismatch the balance takes.

Every point is one lock-step run (:func:`hil.app.sim.run_sim`, 1 kHz, deterministic): the catch from
``theta0`` = 0.2 rad and ``duration`` seconds of balancing, with the design computed once for the
nominal parameters. A point *holds* when the run's summary says ``balanced`` (still balancing at the
end, |theta| inside the 0.5 deg settle band, no end-stop impact).

Axes (issue 5: "10 % random encoder frame loss, two cycles of extra delay, +-20 % mass and length
mismatch"):

- encoder frame loss: ``drop-encoder:rate=r`` on the rig, from t = 0 (catch included);
- extra encoder delay: ``delay-encoder:cycles=n`` (n encoder periods = n control cycles at 1 kHz);
- mismatch: the *rig* gets ``cartpole.m``, ``cartpole.M`` or ``cartpole.l`` scaled by a factor while
  the controller keeps the nominal design. ``J`` (about the centre of mass) follows the body it
  belongs to: a heavier pendulum of the same shape has J scaled with m, a longer one of the same
  proportions J scaled with l^2. Keeping J fixed would model a different body (the same inertia with its
  centre of mass moved).

The breaking point of an axis: walk a coarse grid outward from the required point to the first
failing value, then bisect between it and the last holding one down to the axis' resolution
(:func:`find_edge`). That finds the first transition the grid sees; a holding island beyond it is
not looked for. For the loss axis one seed gives nested drop sets (each encoder frame draws one
number, dropped when below the rate), so a higher rate loses a superset of the frames.

``python3 -m hil.suites.robustness [--json]`` prints the table of docs/faults.md.
"""

from __future__ import annotations

import itertools
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from firmware_sim.faults import parse_fault
from hil import params as params_mod
from hil.app.outcome import why_not_balanced
from hil.app.sim import SimConfig, run_sim
from hil.control.design import Design, make_design
from hil.errors import HilError
from hil.params import RigParams

DURATION = 5.0  # s per run: the catch settles within 3 s, then at least 2 s of balance
SEED = 1


@dataclass(frozen=True)
class Edge:
    """Where a predicate stops holding along a grid: the last holding and first failing values.

    ``first_failing`` is None when every value held; ``last_holding`` is None when the first did not.
    ``evaluations`` counts the predicate calls.
    """

    last_holding: float | None
    first_failing: float | None
    evaluations: int


def find_edge(holds: Callable[[float], bool], grid: Sequence[float], *, resolution: float,
              integer: bool = False) -> Edge:
    """The first transition from holding to failing along ``grid``, bisected to ``resolution``.

    Parameters
    ----------
    holds : the predicate; called once per distinct value (results are memoised).
    grid : values ordered from the holding end outward (ascending or descending).
    resolution : the bisection stops when last holding and first failing are this close [axis unit];
        its midpoints are multiples of ``resolution`` (rounded towards the holding side).
    integer : the values are integers (give ``resolution=1``).

    Returns
    -------
    Edge : last holding value, first failing value (None if none failed), predicate calls.
    """
    if not grid:
        raise ValueError("find_edge needs a non-empty grid")
    if not resolution > 0:
        raise ValueError(f"resolution must be > 0, got {resolution!r}")
    memo: dict[float, bool] = {}

    def ok(v: float) -> bool:
        if v not in memo:
            memo[v] = bool(holds(v))
        return memo[v]

    good: float | None = None
    bad: float | None = None
    for v in grid:
        if ok(v):
            good = v
        else:
            bad = v
            break
    if bad is None or good is None:
        return Edge(good, bad, len(memo))
    while abs(bad - good) > resolution + 1e-9:
        mid = _snap((good + bad) / 2, resolution, towards=good)
        if integer:
            mid = int(mid)
        if mid in (good, bad):
            break
        if ok(mid):
            good = mid
        else:
            bad = mid
    return Edge(good, bad, len(memo))


def _snap(v: float, step: float, *, towards: float) -> float:
    """``v`` on the nearest multiple of ``step`` in the direction of ``towards``."""
    k = v / step
    k = math.floor(k + 1e-9) if towards < v else math.ceil(k - 1e-9)
    return round(k * step, 12)


@dataclass(frozen=True)
class Axis:
    """One sweep direction: what is varied, the required point, the grid and the resolution.

    ``kind`` is ``loss`` (rate, 0..1), ``delay`` (encoder periods) or ``scale:<param>`` (a factor
    on ``cartpole.<param>`` of the rig). ``grid`` starts at the required point.
    """

    label: str
    kind: str
    required: float
    grid: tuple[float, ...]
    resolution: float
    unit: str
    integer: bool = False


UP = (1.2, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0, 50.0)  # factors on the nominal value
DOWN = (0.8, 0.6, 0.4, 0.2, 0.1, 0.05, 0.02)
AXES: tuple[Axis, ...] = (
    Axis("random encoder frame loss", "loss", 0.10, (0.10, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99), 0.01,
         "rate"),
    Axis("extra encoder delay", "delay", 2, (2, 4, 8, 16, 32, 64, 128, 256), 1, "cycles", integer=True),
    *(Axis(f"{what} {sign}", f"scale:{param}", 1.0 + d, grid, 0.02, "x nominal")
      for param, what in (("m", "pendulum mass m"), ("M", "cart mass M"), ("l", "pendulum length l"))
      for sign, d, grid in (("up", 0.2, UP), ("down", -0.2, DOWN))),
)


def scaled_rig(p: RigParams, param: str, factor: float) -> RigParams:
    """The rig with ``cartpole.<param>`` scaled by ``factor`` (and J with it: m -> J m, l -> J l^2)."""
    cp = p.cartpole
    values = {param: getattr(cp, param) * factor}
    if param == "m":
        values["J"] = cp.J * factor
    elif param == "l":
        values["J"] = cp.J * factor**2
    return params_mod.rig_override(p, [f"cartpole.{k}={v!r}" for k, v in values.items()])


@dataclass
class Sweep:
    """Runs the points of every axis against one nominal design; keeps each run's outcome."""

    p: RigParams
    design: Design
    duration: float = DURATION
    seed: int = SEED
    runs: list[dict[str, Any]] = field(default_factory=list)
    rig_set: tuple[str, ...] = ()  # --rig-set assignments every run's rig gets on top (params.rig_override)

    def run(self, p_rig: RigParams, faults: list, *, label: str, value: Any) -> dict[str, Any]:
        """One lock-step run of ``p_rig`` with ``faults`` under the nominal design; its outcome."""
        p_rig = params_mod.rig_override(p_rig, self.rig_set)
        cfg = SimConfig(duration=self.duration, theta0=0.2, seed=self.seed, faults=faults, rate=1.0 / self.design.dt,
                        rig_params=p_rig)
        res = run_sim(self.p, self.design, cfg)
        s, caught = res.summary, res.node.ctl.balance_start is not None
        failure = None if s["balanced"] else why_not_balanced(s, caught=caught)
        out = {"axis": label, "value": value, "balanced": s["balanced"], "final_mode": s["final_mode"],
               "reason": s["reason"], "end_stop_impacts": s["end_stop_impacts"],
               "final_theta_rad": s["final_theta_rad"], "max_abs_theta_rad": s["max_abs_theta_rad"],
               "max_abs_x_m": s["max_abs_x_m"], "failure": failure}
        self.runs.append(out)
        return out

    def run_point(self, axis: Axis, value: float) -> dict[str, Any]:
        """The run at ``value`` on ``axis``."""
        p_rig, faults = self.p, []
        if axis.kind == "loss":
            faults = [parse_fault(f"drop-encoder:rate={value!r}")]
        elif axis.kind == "delay":
            faults = [parse_fault(f"delay-encoder:cycles={int(value)}")]
        elif axis.kind.startswith("scale:"):
            p_rig = scaled_rig(self.p, axis.kind.split(":", 1)[1], value)
        else:
            raise ValueError(f"unknown axis kind {axis.kind!r}")
        return self.run(p_rig, faults, label=axis.label, value=value)

    def axis_row(self, axis: Axis) -> dict[str, Any]:
        """The required point's verdict and the edge of ``axis``."""
        seen: dict[float, dict[str, Any]] = {}

        def holds(v: float) -> bool:
            seen[v] = self.run_point(axis, v)
            return bool(seen[v]["balanced"])

        edge = find_edge(holds, axis.grid, resolution=axis.resolution, integer=axis.integer)
        fail = seen.get(edge.first_failing) if edge.first_failing is not None else None
        return {
            "axis": axis.label, "unit": axis.unit, "required": axis.required,
            "holds_at_required": seen[axis.required]["balanced"],
            "last_holding": edge.last_holding, "first_failing": edge.first_failing,
            "failure": None if fail is None else fail["failure"],
            "resolution": axis.resolution, "grid": list(axis.grid), "runs": edge.evaluations,
        }


def corners_row(sweep: Sweep, delta: float = 0.2) -> dict[str, Any]:
    """All 8 combinations of m, M, l at 1 +- ``delta`` on the rig at once (J following m and l)."""
    label = f"m, M, l all off at once, each x {1 - delta:g} or x {1 + delta:g} (8 corners)"
    failed = []
    for fm, fM, fl in itertools.product((1 - delta, 1 + delta), repeat=3):
        p = scaled_rig(scaled_rig(scaled_rig(sweep.p, "m", fm), "M", fM), "l", fl)
        r = sweep.run(p, [], label=label, value={"m": fm, "M": fM, "l": fl})
        if not r["balanced"]:
            failed.append(r)
    return {
        "axis": label, "unit": "x nominal", "required": delta, "holds_at_required": not failed,
        "last_holding": None, "first_failing": None,
        "failure": "; ".join(f"{r['value']}: {r['failure']}" for r in failed) or None,
        "resolution": None, "grid": [], "runs": 8,
    }


CORNERS_LABEL = "m, M, l all off at once (8 corners)"


def sweep_all(p: RigParams, *, duration: float = DURATION, seed: int = SEED,
              axes: Sequence[Axis] = AXES, on_step: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every axis' row, the corner check, and how long the sweep took [s]; ``on_step(label)`` as each row
    starts. A ``KeyboardInterrupt`` (SIGINT, or SIGTERM through :func:`hil.cli.signals.stop_signals`) ends
    it early: the rows so far, ``partial`` true and ``interrupted_by`` the signal's name."""
    wall0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    stopped_by = None
    step = on_step or (lambda label: None)
    sweep = None
    try:
        design = make_design(p, kind="voltage")
        sweep = Sweep(p, design, duration, seed)
        for a in axes:
            step(a.label)
            rows.append(sweep.axis_row(a))
        step(CORNERS_LABEL)
        rows.append(corners_row(sweep))
    except KeyboardInterrupt as err:
        stopped_by = getattr(err, "signal", "SIGINT")
    return {"params": p.name, "duration_s": duration, "seed": seed, "rate_hz": p.control.rate, "theta0_rad": 0.2,
            "rows": rows, "runs": sweep.runs if sweep else [], "wall_seconds": time.perf_counter() - wall0,
            "partial": stopped_by is not None, "interrupted_by": stopped_by}


def _fmt(v: float | None, unit: str) -> str:
    if v is None:
        return "-"
    if unit == "rate":
        return f"{v * 100:.0f} %"
    if unit == "cycles":
        return f"{v:.0f} cycles ({v:.0f} ms)"
    return f"x {v:.2f}"


def markdown(result: dict[str, Any]) -> str:
    """The sweep as a Markdown table."""
    out = ["| axis | required point | holds there | holds up to | breaks at (first failing) | resolution | runs |",
           "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        unit = r["unit"]
        req = f"+-{r['required'] * 100:.0f} %" if r["resolution"] is None else _fmt(r["required"], unit)
        if r["resolution"] is None:
            held, breaks, res = "-", "-" if r["failure"] is None else r["failure"], "-"
        else:
            held = _fmt(r["last_holding"], unit)
            if r["first_failing"] is None:
                breaks = f"not within the grid (up to {_fmt(r['grid'][-1], unit)})"
            else:
                breaks = f"{_fmt(r['first_failing'], unit)}: {r['failure']}"
            res = _fmt(r["resolution"], unit).replace(" cycles (1 ms)", " cycle").replace("x ", "")
        breaks = breaks.replace("|", "\\|")  # reasons quote |x| and |theta|: not cell borders
        out.append(f"| {r['axis']} | {req} | {'yes' if r['holds_at_required'] else '**NO**'} | {held} | {breaks} | "
                   f"{res} | {r['runs']} |")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    """``python3 -m hil.suites.robustness [--json] [--params P] [--set K=V] [--seed N] [--duration S]``.

    Exit 0 when every required point holds (or SIGINT/SIGTERM stopped it: the rows so far, marked partial),
    1 when one does not, 2 on a usage or parameter error. ``--quiet``/``--progress``: the status line on stderr.
    """
    from hil.cli.args import EXIT_USAGE, Parser, add_params_arguments, dumps_json, params_from_args, positive
    from hil.cli.progress import Progress, add_progress_arguments, progress_wanted
    from hil.cli.signals import stop_signals

    ap = Parser(prog="python3 -m hil.suites.robustness",
                description="Sweep encoder loss, delay and model mismatch to where the balance breaks.")
    add_params_arguments(ap, help_text="nominal rig parameters")
    ap.add_argument("--seed", type=int, default=SEED, help="random seed of the faults (default 1)")
    ap.add_argument("--duration", type=positive, default=DURATION, help="simulated seconds per run (default 5)")
    ap.add_argument("--json", action="store_true", help="machine-readable result")
    add_progress_arguments(ap)
    args = ap.parse_args(argv)
    try:
        p = params_from_args(args)
    except HilError as err:
        print(f"hil.suites.robustness: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    with stop_signals() as flag:
        with Progress("robustness", len(AXES) + 1, enabled=progress_wanted(args)) as progress:
            result = sweep_all(p, duration=args.duration, seed=args.seed, on_step=progress.step)
        flag.finish()  # the sweep has ended: a signal from here on only lets the output complete
        if args.json:
            print(dumps_json(result))
        else:
            print(markdown(result))
            print(f"\n{len(result['runs'])} lock-step runs of {result['duration_s']:g} s at "
                  f"{result['rate_hz']:g} Hz, seed {result['seed']}, {result['wall_seconds']:.0f} s")
            if result["partial"]:
                print(f"partial: stopped by {result['interrupted_by']} after {len(result['rows'])} of "
                      f"{len(AXES) + 1} rows")
    if result["partial"]:
        return 0
    return 0 if all(r["holds_at_required"] for r in result["rows"]) else 1

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

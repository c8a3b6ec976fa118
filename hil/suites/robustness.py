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
from dataclasses import dataclass, field, replace
from typing import Any

from hil import params as params_mod
from hil.errors import HilError
from hil.params import RigParams
from hil.sweep.engine import map_rows
from hil.sweep.spec import RunSpec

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


class EdgeSearch:
    """:func:`find_edge` as a state machine, so that many searches can run side by side on a sweep backend.

    :meth:`wanted` says which values to evaluate next (during the grid walk up to ``n`` grid points at
    once, during the bisection the one midpoint); :meth:`tell` takes each verdict. Points of the grid
    beyond its first failure may be evaluated when several are asked at once; they do not change the edge
    (the first failure along the grid is the one bisected), only the number of runs.
    """

    def __init__(self, grid: Sequence[float], *, resolution: float, integer: bool = False) -> None:
        if not grid:
            raise ValueError("find_edge needs a non-empty grid")
        if not resolution > 0:
            raise ValueError(f"resolution must be > 0, got {resolution!r}")
        self.grid, self.resolution, self.integer = tuple(grid), resolution, integer
        self.results: dict[float, bool] = {}
        self.good: float | None = None
        self.bad: float | None = None
        self._i = 0  # the grid walk's position
        self.done = False
        self._advance()

    def wanted(self, n: int = 1) -> list[float]:
        """The values to evaluate now (empty once done)."""
        if self.done:
            return []
        if self.bad is None:
            return [v for v in self.grid[self._i:self._i + max(1, n)] if v not in self.results]
        return [self._mid()]

    def tell(self, value: float, holds: bool) -> None:
        """The verdict at ``value``."""
        self.results[value] = bool(holds)
        self._advance()

    def _mid(self) -> float:
        assert self.good is not None and self.bad is not None
        mid = _snap((self.good + self.bad) / 2, self.resolution, towards=self.good)
        return int(mid) if self.integer else mid

    def _advance(self) -> None:
        if self.bad is None:
            while self._i < len(self.grid) and self.grid[self._i] in self.results:
                v = self.grid[self._i]
                if self.results[v]:
                    self.good, self._i = v, self._i + 1
                else:
                    self.bad = v
                    break
            if self.bad is None:
                self.done = self._i >= len(self.grid)
                return
            if self.good is None:
                self.done = True
                return
        else:
            for v, ok in self.results.items():  # a bisection verdict narrows the bracket
                if _between(v, self.good, self.bad):
                    if ok:
                        self.good = v
                    else:
                        self.bad = v
        while not self.done:
            close = abs(self.bad - self.good) <= self.resolution + 1e-9
            if close or (mid := self._mid()) in (self.good, self.bad):
                self.done = True
            elif mid in self.results:
                if self.results[mid]:
                    self.good = mid
                else:
                    self.bad = mid
            else:
                break

    @property
    def edge(self) -> Edge:
        """The result (meaningful once :attr:`done`)."""
        return Edge(self.good, self.bad, len(self.results))


def _between(v: float, a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and min(a, b) < v < max(a, b)


def find_edge(holds: Callable[[float], bool], grid: Sequence[float], *, resolution: float,
              integer: bool = False) -> Edge:
    """The first transition from holding to failing along ``grid``, bisected to ``resolution``.

    Parameters
    ----------
    holds : the predicate; called once per distinct value.
    grid : values ordered from the holding end outward (ascending or descending).
    resolution : the bisection stops when last holding and first failing are this close [axis unit];
        its midpoints are multiples of ``resolution`` (rounded towards the holding side).
    integer : the values are integers (give ``resolution=1``).

    Returns
    -------
    Edge : last holding value, first failing value (None if none failed), predicate calls.
    """
    search = EdgeSearch(grid, resolution=resolution, integer=integer)
    while not search.done:
        for v in search.wanted(1):
            search.tell(v, holds(v))
    return search.edge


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


def scale_overrides(p: RigParams, factors: dict[str, float]) -> list[str]:
    """``cartpole.*`` overrides for ``m``, ``M``, ``l`` scaled by ``factors``, J following the body it
    belongs to (m -> J m, l -> J l^2)."""
    cp = p.cartpole
    values = {k: getattr(cp, k) * f for k, f in factors.items()}
    j = cp.J * factors.get("m", 1.0) * factors.get("l", 1.0) ** 2
    if j != cp.J:
        values["J"] = j
    return [f"cartpole.{k}={v!r}" for k, v in values.items()]


def scaled_rig(p: RigParams, param: str, factor: float) -> RigParams:
    """The rig with ``cartpole.<param>`` scaled by ``factor`` (and J with it: m -> J m, l -> J l^2)."""
    return params_mod.rig_override(p, scale_overrides(p, {param: factor}))


@dataclass
class Runs:
    """Builds the lock-step runs of the sweep (plain :class:`RunSpec` data) and runs them in batches on a
    sweep backend; keeps each run's outcome."""

    params: str
    overrides: tuple[str, ...]
    p: RigParams
    backend: Any
    duration: float = DURATION
    seed: int = SEED
    runs: list[dict[str, Any]] = field(default_factory=list)
    rig_set: tuple[str, ...] = ()  # --rig-set assignments every run's rig gets on top (params.rig_override)

    def spec(self, axis: Axis | None, value: Any) -> RunSpec:
        """The run of ``axis`` at ``value`` (``axis`` None: ``value`` is the corner's factors)."""
        rig_set: list[str] = []
        faults: tuple[str, ...] = ()
        if axis is None:
            rig_set = scale_overrides(self.p, value)
        elif axis.kind == "loss":
            faults = (f"drop-encoder:rate={value!r}",)
        elif axis.kind == "delay":
            faults = (f"delay-encoder:cycles={int(value)}",)
        elif axis.kind.startswith("scale:"):
            rig_set = scale_overrides(self.p, {axis.kind.split(":", 1)[1]: value})
        else:
            raise ValueError(f"unknown axis kind {axis.kind!r}")
        return RunSpec(index=len(self.runs), params=self.params, set_=self.overrides,
                       rig_set=(*self.rig_set, *rig_set),
                       faults=faults, theta0=0.2, duration=self.duration, seed=self.seed)

    def batch(self, points: list[tuple[str, Axis | None, Any]]) -> list[dict[str, Any]]:
        """Run ``(label, axis, value)`` points at once; their outcomes in order (a run that raised is
        reported as not holding, its error as the failure)."""
        specs = []
        for _, axis, value in points:
            specs.append(replace(self.spec(axis, value), index=len(self.runs) + len(specs)))
        out = []
        for (label, _, value), row in zip(points, map_rows(self.backend, specs)):
            failure = row["error"] or (None if row["balanced"] else row["outcome"])
            out.append({"axis": label, "value": value, "balanced": bool(row["balanced"]) and not row["error"],
                        "final_mode": row.get("final_mode"), "reason": row.get("reason"),
                        "end_stop_impacts": row.get("end_stop_impacts"),
                        "final_theta_rad": row.get("final_theta_rad"),
                        "max_abs_theta_rad": row.get("max_abs_theta_rad"), "max_abs_x_m": row.get("max_abs_x_m"),
                        "failure": failure})
        self.runs.extend(out)
        return out


def axis_rows(runs: Runs, axes: Sequence[Axis], *, workers: int = 1,
              on_step: Callable[[int, str], None] | None = None) -> list[dict[str, Any]]:
    """The required point's verdict and the edge of every axis, searched side by side: each round asks
    every unfinished axis for its next values (about ``workers`` runs in all) and runs them as one batch.
    ``on_step(axes finished, what runs)`` as each batch starts."""
    searches = {a.label: EdgeSearch(a.grid, resolution=a.resolution, integer=a.integer) for a in axes}
    seen: dict[str, dict[float, dict[str, Any]]] = {a.label: {} for a in axes}
    by_label = {a.label: a for a in axes}
    while active := [label for label, s in searches.items() if not s.done]:
        per = max(1, -(-workers // len(active)))
        points = [(label, by_label[label], v) for label in active for v in searches[label].wanted(per)]
        if on_step is not None:
            on_step(len(axes) - len(active), f"{len(points)} runs ({len(runs.runs)} done): "
                    + ", ".join(sorted({p[0] for p in points})))
        for (label, _, v), out in zip(points, runs.batch(points)):
            seen[label][v] = out
            searches[label].tell(v, out["balanced"])
    rows = []
    for a in axes:
        edge = searches[a.label].edge
        fail = seen[a.label].get(edge.first_failing) if edge.first_failing is not None else None
        rows.append({
            "axis": a.label, "unit": a.unit, "required": a.required,
            "holds_at_required": seen[a.label][a.required]["balanced"],
            "last_holding": edge.last_holding, "first_failing": edge.first_failing,
            "failure": None if fail is None else fail["failure"],
            "resolution": a.resolution, "grid": list(a.grid), "runs": len(seen[a.label]),
        })
    return rows


def corners_row(runs: Runs, delta: float = 0.2) -> dict[str, Any]:
    """All 8 combinations of m, M, l at 1 +- ``delta`` on the rig at once (J following m and l)."""
    label = f"m, M, l all off at once, each x {1 - delta:g} or x {1 + delta:g} (8 corners)"
    corners = [{"m": fm, "M": fM, "l": fl} for fm, fM, fl in itertools.product((1 - delta, 1 + delta), repeat=3)]
    failed = [r for r in runs.batch([(label, None, c) for c in corners]) if not r["balanced"]]
    return {
        "axis": label, "unit": "x nominal", "required": delta, "holds_at_required": not failed,
        "last_holding": None, "first_failing": None,
        "failure": "; ".join(f"{r['value']}: {r['failure']}" for r in failed) or None,
        "resolution": None, "grid": [], "runs": 8,
    }


CORNERS_LABEL = "m, M, l all off at once (8 corners)"


def sweep_all(params: str = "default", overrides: Sequence[str] = (), *, duration: float = DURATION,
              seed: int = SEED, axes: Sequence[Axis] = AXES, workers: int | None = 1, scheduler: str | None = None,
              on_step: Callable[[int, str], None] | None = None) -> dict[str, Any]:
    """Every axis' row, the corner check, and how long the sweep took [s], on ``workers`` local processes
    or the Dask cluster at ``scheduler`` (the rows do not depend on which). ``on_step(rows finished,
    what)`` as each batch starts. A ``KeyboardInterrupt`` (SIGINT, or SIGTERM through
    :func:`hil.cli.signals.stop_signals`) ends it early: the rows so far, ``partial`` true and
    ``interrupted_by`` the signal's name."""
    from hil.sweep.backends import make_backend

    p = params_mod.load(params, overrides)
    wall0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    stopped_by = None
    step = on_step or (lambda done, what: None)
    backend = make_backend(workers, scheduler)
    runs = Runs(str(params), tuple(overrides), p, backend, duration, seed)
    try:
        rows.extend(axis_rows(runs, axes, workers=getattr(backend, "workers", 1), on_step=step))
        step(len(axes), CORNERS_LABEL)
        rows.append(corners_row(runs))
    except KeyboardInterrupt as err:
        stopped_by = getattr(err, "signal", "SIGINT")
    finally:
        backend.close()
    return {"params": p.name, "duration_s": duration, "seed": seed, "rate_hz": p.control.rate, "theta0_rad": 0.2,
            "rows": rows, "runs": runs.runs, "wall_seconds": time.perf_counter() - wall0,
            "backend": backend.name, "workers": getattr(backend, "workers", 1),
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
    from hil.cli.args import (
        EXIT_USAGE,
        Parser,
        add_params_arguments,
        dumps_json,
        params_from_args,
        positive,
    )
    from hil.cli.batch import add_backend_arguments
    from hil.cli.progress import Progress, add_progress_arguments, progress_wanted
    from hil.cli.signals import stop_signals

    ap = Parser(prog="python3 -m hil.suites.robustness",
                description="Sweep encoder loss, delay and model mismatch to where the balance breaks.")
    add_params_arguments(ap, help_text="nominal rig parameters")
    ap.add_argument("--seed", type=int, default=SEED, help="random seed of the faults (default 1)")
    ap.add_argument("--duration", type=positive, default=DURATION, help="simulated seconds per run (default 5)")
    ap.add_argument("--json", action="store_true", help="machine-readable result")
    add_backend_arguments(ap)
    add_progress_arguments(ap)
    args = ap.parse_args(argv)
    try:
        params_from_args(args)
    except HilError as err:
        print(f"hil.suites.robustness: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    with stop_signals() as flag:
        with Progress("robustness", len(AXES) + 1, enabled=progress_wanted(args)) as progress:
            try:
                result = sweep_all(args.params, args.overrides, duration=args.duration, seed=args.seed,
                                   workers=args.workers, scheduler=args.scheduler, on_step=progress.update)
            except HilError as err:
                print(f"hil.suites.robustness: error: {err}", file=sys.stderr)
                return EXIT_USAGE
        flag.finish()  # the sweep has ended: a signal from here on only lets the output complete
        if args.json:
            print(dumps_json(result))
        else:
            print(markdown(result))
            print(f"\n{len(result['runs'])} lock-step runs of {result['duration_s']:g} s at "
                  f"{result['rate_hz']:g} Hz, seed {result['seed']}, {result['wall_seconds']:.0f} s on "
                  f"{result['backend']} ({result['workers']} workers)")
            if result["partial"]:
                print(f"partial: stopped by {result['interrupted_by']} after {len(result['rows'])} of "
                      f"{len(AXES) + 1} rows")
    if result["partial"]:
        return 0
    return 0 if all(r["holds_at_required"] for r in result["rows"]) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

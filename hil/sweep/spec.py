"""What a sweep is: a list of runs, each fully described by plain data, built from a TOML file or by code.

A :class:`RunSpec` says everything one lock-step run needs (parameters, overrides for the design and the
rig, faults, start state, seed, duration, the run's kind); nothing about *where* it runs. A run's seed is
fixed when the sweep is built (from the sweep's seed and the run's index), so the rows do not depend on
the number of workers or on the backend.

The TOML form::

    [sweep]
    name = "coulomb"          # optional
    params = "default"        # preset or file; the design and, unless rig_set says otherwise, the rig
    set = []                  # section.key=value for design and rig
    rig_set = []              # section.key=value for the simulated rig alone (deliberate mismatch)
    faults = []               # --fault specs, e.g. "drop-encoder:rate=0.1"
    theta0 = 0.2              # rad from upright
    x0 = 0.0                  # m
    duration = 10.0           # s
    seed = 1                  # the sweep's seed; each run gets its own from it
    repeat = 1                # runs per point, each with its own seed

    [grid]                    # every combination (cartesian product)
    "rig.cartpole.coulomb" = [0.0, 0.5, 1.0]
    theta0 = [0.1, 0.2]

    [random]                  # and/or n random points (Monte Carlo), drawn from the sweep's seed
    n = 100
    "rig.cartpole.m" = { uniform = [0.09, 0.11] }
    "cartpole.l" = { normal = [0.25, 0.01] }

Axis names: a run field (``theta0``, ``x0``, ``duration``, ``disturbance``, ``fault``), ``rig.SECTION.KEY``
(the rig alone) or ``SECTION.KEY`` (design and rig). ``fault`` takes whole fault specs (``"none"`` for no
fault).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import HilError

RUN_FIELDS = ("theta0", "x0", "duration", "disturbance")  # axes that are fields of RunSpec
FAULT_AXIS = "fault"
DISTRIBUTIONS = ("uniform", "normal", "choice")
MAX_RUNS = 1_000_000


class SweepError(HilError):
    """A sweep file or definition that cannot be run."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep, as plain (picklable) data.

    index: position in the sweep (rows are keyed by it); kind: which run function
    (:data:`hil.sweep.execute.RUN_KINDS`); params: preset or file; set_: overrides for design and rig;
    rig_set: overrides for the rig alone; faults: fault specs; theta0 [rad], x0 [m], duration [s],
    disturbance [N std]; seed; point: the swept values, shown as the row's first columns; options:
    anything else the kind takes (plain data).
    """

    index: int
    kind: str = "sim"
    params: str = "default"
    set_: tuple[str, ...] = ()
    rig_set: tuple[str, ...] = ()
    faults: tuple[str, ...] = ()
    theta0: float = 0.2
    x0: float = 0.0
    duration: float = 5.0
    disturbance: float = 0.0
    seed: int = 0
    point: tuple[tuple[str, Any], ...] = ()
    options: tuple[tuple[str, Any], ...] = ()

    @property
    def run_id(self) -> str:
        """The row key: the run's index, zero-padded for sorting."""
        return f"{self.index:06d}"


@dataclass(frozen=True)
class Sweep:
    """A named list of runs and the names of the swept axes (the rows' leading columns)."""

    name: str
    runs: tuple[RunSpec, ...]
    axes: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)
    random_axes: tuple[str, ...] = ()  # the axes drawn at random (summarised in bins, not per value)


def run_seed(sweep_seed: int, index: int) -> int:
    """The seed of run ``index`` of a sweep seeded ``sweep_seed``: independent streams, fixed by position."""
    return int(np.random.SeedSequence([sweep_seed, index]).generate_state(1)[0])


def _as_list(v: Any, what: str) -> tuple[str, ...]:
    if isinstance(v, str):
        return (v,)
    if isinstance(v, Sequence) and all(isinstance(x, str) for x in v):
        return tuple(v)
    raise SweepError(f"{what}: expected a string or a list of strings, got {v!r}")


def _number(v: Any, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise SweepError(f"{what}: expected a finite number, got {v!r}")
    return float(v)


def _toml_value(v: Any) -> str:
    """``v`` as the right-hand side of a ``section.key=value`` override."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return v
    if isinstance(v, Sequence):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise SweepError(f"cannot use {v!r} as a parameter value")


def apply_point(base: RunSpec, point: Mapping[str, Any]) -> RunSpec:
    """``base`` with each axis of ``point`` applied (see the module's axis names)."""
    changes: dict[str, Any] = {}
    set_, rig_set, faults = list(base.set_), list(base.rig_set), list(base.faults)
    for name, value in point.items():
        if name in RUN_FIELDS:
            changes[name] = _number(value, name)
        elif name == FAULT_AXIS:
            specs = () if value in ("none", "", None) else _as_list(value, name)
            faults.extend(specs)
        elif name.startswith("rig."):
            rig_set.append(f"{name[4:]}={_toml_value(value)}")
        elif "." in name:
            set_.append(f"{name}={_toml_value(value)}")
        else:
            raise SweepError(f"unknown axis {name!r}: expected one of {', '.join(RUN_FIELDS)}, {FAULT_AXIS}, "
                             "SECTION.KEY or rig.SECTION.KEY")
    return replace(base, set_=tuple(set_), rig_set=tuple(rig_set), faults=tuple(faults),
                   point=tuple(point.items()), **changes)


def _draw(rng: np.random.Generator, name: str, dist: Any) -> Any:
    if not isinstance(dist, Mapping) or len(dist) != 1:
        raise SweepError(f"[random] {name}: expected one of {{ uniform = [lo, hi] }}, {{ normal = [mean, std] }}, "
                         f"{{ choice = [...] }}, got {dist!r}")
    (how, args), = dist.items()
    if how == "choice":
        if not isinstance(args, Sequence) or isinstance(args, str) or not args:
            raise SweepError(f"[random] {name}: choice needs a non-empty list")
        return args[int(rng.integers(len(args)))]
    if how not in DISTRIBUTIONS or not isinstance(args, Sequence) or len(args) != 2:
        raise SweepError(f"[random] {name}: {how!r} needs two numbers ({', '.join(DISTRIBUTIONS)})")
    a, b = (_number(x, f"[random] {name}") for x in args)
    if how == "uniform":
        if not a < b:
            raise SweepError(f"[random] {name}: uniform needs lo < hi, got {a:g}, {b:g}")
        return float(rng.uniform(a, b))
    if not b >= 0:
        raise SweepError(f"[random] {name}: normal needs std >= 0, got {b:g}")
    return float(rng.normal(a, b))


def points(grid: Mapping[str, Sequence[Any]] | None, random: Mapping[str, Any] | None,
           seed: int) -> tuple[list[dict[str, Any]], tuple[str, ...]]:
    """The sweep's points (dicts of axis -> value) and its axis names: the grid's product, then the random
    draws (each random point combined with every grid point when both are given)."""
    grid = dict(grid or {})
    for name, values in grid.items():
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
            raise SweepError(f"[grid] {name}: expected a non-empty list of values")
    combos = [dict(zip(grid, vs)) for vs in itertools.product(*grid.values())] if grid else [{}]
    axes = tuple(grid)
    if random:
        random = dict(random)
        n = random.pop("n", None)
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise SweepError(f"[random] n: expected a whole number >= 1, got {n!r}")
        if not random:
            raise SweepError("[random]: no axes to draw")
        rng = np.random.default_rng([seed, 0x5EED])
        draws = [{name: _draw(rng, name, dist) for name, dist in random.items()} for _ in range(n)]
        combos = [{**c, **d} for d in draws for c in combos]
        axes = axes + tuple(random)
    return combos, axes


BASE_KEYS = {"name", "params", "set", "rig_set", "faults", "theta0", "x0", "duration", "disturbance", "seed",
             "repeat", "kind", "options"}


def from_mapping(d: Mapping[str, Any], *, source: str = "sweep") -> Sweep:
    """A :class:`Sweep` from the TOML form's tables (see the module docstring)."""
    unknown = set(d) - {"sweep", "grid", "random"}
    if unknown:
        raise SweepError(f"{source}: unknown table(s) {', '.join(sorted(unknown))}; expected [sweep], [grid], "
                         "[random]")
    s = dict(d.get("sweep", {}))
    bad = set(s) - BASE_KEYS
    if bad:
        raise SweepError(f"{source}: [sweep] has unknown key(s) {', '.join(sorted(bad))}; known: "
                         f"{', '.join(sorted(BASE_KEYS))}")
    seed = s.get("seed", 1)
    repeat = s.get("repeat", 1)
    for what, v in (("seed", seed), ("repeat", repeat)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if what == "repeat" else 0):
            raise SweepError(f"{source}: [sweep] {what}: expected a whole number, got {v!r}")
    options = s.get("options", {})
    if not isinstance(options, Mapping):
        raise SweepError(f"{source}: [sweep] options: expected a table")
    base = RunSpec(index=0, kind=str(s.get("kind", "sim")), params=str(s.get("params", "default")),
                   set_=_as_list(s.get("set", []), "set"), rig_set=_as_list(s.get("rig_set", []), "rig_set"),
                   faults=_as_list(s.get("faults", []), "faults"),
                   theta0=_number(s.get("theta0", 0.2), "theta0"), x0=_number(s.get("x0", 0.0), "x0"),
                   duration=_number(s.get("duration", 5.0), "duration"),
                   disturbance=_number(s.get("disturbance", 0.0), "disturbance"),
                   options=tuple(sorted(options.items())))
    try:
        pts, axes = points(d.get("grid"), d.get("random"), seed)
    except SweepError as err:
        raise SweepError(f"{source}: {err}") from None
    if len(pts) * repeat > MAX_RUNS:
        raise SweepError(f"{source}: {len(pts) * repeat} runs; at most {MAX_RUNS}")
    runs = []
    for pt in pts:
        for _ in range(repeat):
            i = len(runs)
            try:
                runs.append(replace(apply_point(base, pt), index=i, seed=run_seed(seed, i)))
            except SweepError as err:
                raise SweepError(f"{source}: {err}") from None
    random_axes = tuple(k for k in d.get("random", {}) if k != "n")
    return Sweep(name=str(s.get("name", Path(source).stem)), runs=tuple(runs), axes=axes,
                 meta={"seed": seed, "repeat": repeat, "source": source}, random_axes=random_axes)


def load(path: str | Path) -> Sweep:
    """A sweep from a TOML file; :class:`SweepError` (naming the file) on any problem."""
    from hil.params import read_toml

    try:
        tables = read_toml(path)
    except HilError as err:
        raise SweepError(str(err)) from None
    return from_mapping(tables, source=str(path))


def sweep_of(name: str, runs: Iterable[RunSpec], axes: Sequence[str] = (), **meta: Any) -> Sweep:
    """A sweep built by code (the suites): runs renumbered in order."""
    return Sweep(name=name, runs=tuple(replace(r, index=i) for i, r in enumerate(runs)), axes=tuple(axes),
                 meta=meta)

"""One run of a sweep, wherever it runs: :func:`run_one` turns a :class:`RunSpec` into its row.

A row is a flat dict: the run's id, seed and swept values, the kind's result columns, ``error`` (None
unless the run raised: a run that raises is a failed row, never a crashed sweep) and ``wall_s``.
Run kinds are functions registered by name in :data:`RUN_KINDS`; ``sim`` is the lock-step run of
:func:`hil.app.sim.run_sim` (1 kHz by default, the same controller code as on a real rig). Suites add
their own kinds with :func:`run_kind`.
"""

from __future__ import annotations

import functools
import math
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

from hil.sweep.spec import RunSpec

RunFn = Callable[[RunSpec], dict[str, Any]]
RUN_KINDS: dict[str, RunFn] = {}
KIND_COLUMNS: dict[str, tuple[str, ...]] = {}
# per kind: checks a run's options before the sweep starts, raising ValueError (hil sweep exits 2)
KIND_OPTION_CHECKS: dict[str, Callable[[RunSpec], Any]] = {}
NONDETERMINISTIC = ("wall_s",)  # columns that differ between two runs of the same spec
SIM_OPTIONS = {"recover": bool, "hold": str, "rate": float, "q": list, "r": float, "ideal_timing": bool,
               "start": str, "swing_up": bool}
START_KINDS = ("upright", "hanging")  # option start: hanging makes theta0 the offset from hanging (pi + theta0)


def run_kind(name: str, columns: tuple[str, ...],
             options: Callable[[RunSpec], Any] | None = None) -> Callable[[RunFn], RunFn]:
    """Register ``fn`` as the run kind ``name`` whose rows have ``columns`` (after the common ones);
    ``options(spec)`` checks a run's options (ValueError when wrong) before a sweep's first run starts."""

    def register(fn: RunFn) -> RunFn:
        RUN_KINDS[name] = fn
        KIND_COLUMNS[name] = columns
        if options is not None:
            KIND_OPTION_CHECKS[name] = options
        return fn

    return register


# kinds that live in other modules: imported where a run needs them (a Dask worker imports nothing first)
KIND_MODULES = {"fault": "hil.suites.faults", "realism": "hil.suites.realism",
                "identify": "hil.suites.identify_recovery"}


def kind_function(kind: str) -> RunFn:
    """The run function of ``kind``, importing the module that registers it if this process has not."""
    if kind not in RUN_KINDS and kind in KIND_MODULES:
        import importlib

        importlib.import_module(KIND_MODULES[kind])
    if kind not in RUN_KINDS:
        raise KeyError(f"unknown run kind {kind!r}; known: {', '.join(sorted({*RUN_KINDS, *KIND_MODULES}))}")
    return RUN_KINDS[kind]


def columns_of(kind: str, axes: tuple[str, ...]) -> tuple[str, ...]:
    """The CSV header of a sweep of ``kind`` over ``axes``."""
    kind_function(kind)
    return ("run", "seed", *axes, *KIND_COLUMNS[kind], "error", "wall_s")


def run_one(spec: RunSpec) -> dict[str, Any]:
    """The row of ``spec``; an exception inside the run becomes the row's ``error`` (type and message)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"run": spec.run_id, "seed": spec.seed, **dict(spec.point)}
    try:
        fn = kind_function(spec.kind)
    except (KeyError, ImportError) as err:
        row["error"] = f"{type(err).__name__}: {err}"
    else:
        try:
            row.update(fn(spec))
            row["error"] = None
        except Exception as err:  # a failed run is a row, not a crashed sweep
            last = traceback.extract_tb(err.__traceback__)[-1] if err.__traceback__ else None
            where = f" ({last.filename.rsplit('/', 1)[-1]}:{last.lineno})" if last else ""
            row["error"] = f"{type(err).__name__}: {err}{where}"
    row["wall_s"] = time.perf_counter() - t0
    return row


@functools.lru_cache(maxsize=64)
def _design(params: str, set_: tuple[str, ...], rate: float | None, q: tuple[float, ...] | None,
            r: float | None) -> Any:
    """The design for ``params`` with ``set_``: computed once per worker process and reused."""
    from hil import params as params_mod
    from hil.control.design import make_design

    p = params_mod.load(params, set_)
    return make_design(p, kind="voltage", rate=rate, q=q, r=r)


def sim_options(spec: RunSpec) -> dict[str, Any]:
    """The ``sim`` kind's options, checked: ``recover``, ``hold``, ``rate`` [Hz], ``q``, ``r``."""
    opts = dict(spec.options)
    for k, v in opts.items():
        want = SIM_OPTIONS.get(k)
        if want is None:
            raise ValueError(f"unknown option {k!r} of a sim run; known: {', '.join(SIM_OPTIONS)}")
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) if want is float else isinstance(v, want)
        if not ok:
            raise ValueError(f"option {k}: expected {want.__name__}, got {v!r}")
    if opts.get("start", "upright") not in START_KINDS:
        raise ValueError(f"option start: one of {', '.join(START_KINDS)}, got {opts['start']!r}")
    return opts


SIM_COLUMNS = ("balanced", "caught", "outcome", "final_mode", "reason", "settle_time_s", "max_abs_theta_rad",
               "max_abs_x_m", "final_theta_rad", "final_x_m", "max_abs_voltage_v", "end_stop_impacts",
               "fault_count", "first_fault", "cycles", "swing_up_time_s", "catch_attempts", "swing_peak_abs_x_m")


@run_kind("sim", SIM_COLUMNS, options=sim_options)
def run_sim_kind(spec: RunSpec) -> dict[str, Any]:
    """A lock-step run of the rig (``params`` + ``set_`` + ``rig_set``) under the design and controller of
    ``params`` + ``set_``: catch from ``theta0``, balance for ``duration``."""
    from firmware_sim.faults import parse_fault
    from hil import params as params_mod
    from hil.app.outcome import why_not_balanced
    from hil.app.sim import SimConfig, run_sim

    opts = sim_options(spec)
    q = tuple(float(v) for v in opts["q"]) if "q" in opts else None
    design = _design(spec.params, spec.set_, opts.get("rate"), q, opts.get("r"))
    p = params_mod.load(spec.params, spec.set_)
    theta0 = math.pi + spec.theta0 if opts.get("start") == "hanging" else spec.theta0
    cfg = SimConfig(duration=spec.duration, theta0=theta0, x0=spec.x0, rate=1.0 / design.dt, lockstep=True,
                    seed=spec.seed, disturbance=spec.disturbance, faults=[parse_fault(f) for f in spec.faults],
                    hold=opts.get("hold", "off"), recover=bool(opts.get("recover", False)),
                    rig_params=params_mod.rig_override(p, spec.rig_set) if spec.rig_set else None,
                    ideal_timing=bool(opts.get("ideal_timing", False)), swing_up=bool(opts.get("swing_up", False)))
    res = run_sim(p, design, cfg)
    su = res.summary.get("swing_up") or {}
    s = res.summary
    caught = res.node.ctl.balance_start is not None
    return {
        "balanced": bool(s["balanced"]),
        "caught": caught,
        "outcome": "balanced" if s["balanced"] else why_not_balanced(s, caught=caught),
        "final_mode": s["final_mode"],
        "reason": s["reason"],
        "settle_time_s": s["settle_time_s"],
        "max_abs_theta_rad": s["max_abs_theta_rad"],
        "max_abs_x_m": s["max_abs_x_m"],
        "final_theta_rad": s["final_theta_rad"],
        "final_x_m": s["final_x_m"],
        "max_abs_voltage_v": s["max_abs_voltage_v"],
        "end_stop_impacts": s["end_stop_impacts"],
        "fault_count": len(s["faults"]),
        "first_fault": s["faults"][0]["reason"] if s["faults"] else "",
        "cycles": s["cycles"],
        "swing_up_time_s": su.get("swing_up_time_s"),
        "catch_attempts": len(su["attempts"]) if su else None,
        "swing_peak_abs_x_m": su.get("peak_abs_x_m"),
    }


def check_runs(specs: Sequence[RunSpec]) -> None:
    """Every run's inputs, checked before the first starts (each distinct combination once): the kind,
    the parameters with their overrides, the faults, the start state and duration, the options.
    Raises :class:`hil.errors.HilError` naming the first run that cannot run."""
    from firmware_sim.faults import parse_fault
    from hil import params as params_mod
    from hil.errors import HilError

    seen: set[tuple[Any, ...]] = set()
    for spec in specs:
        where = f"run {spec.run_id} ({', '.join(f'{k}={v}' for k, v in spec.point) or 'base'})"
        try:
            kind_function(spec.kind)
        except KeyError as err:
            raise HilError(f"{where}: {err.args[0]}") from None
        if not 0 < spec.duration <= 24 * 3600:
            raise HilError(f"{where}: duration {spec.duration:g} s outside (0, 86400]")
        key = (spec.params, spec.set_, spec.rig_set, spec.faults, spec.options)
        if key in seen:
            continue
        seen.add(key)
        try:
            p = params_mod.load(spec.params, spec.set_)
            if spec.rig_set:
                p = params_mod.rig_override(p, spec.rig_set)
            faults = [parse_fault(f) for f in spec.faults]
            check = KIND_OPTION_CHECKS.get(spec.kind)
            if check is not None:
                check(spec)
        except (HilError, ValueError) as err:
            raise HilError(f"{where}: {err}") from None
        if not abs(spec.x0) < p.track.length / 2:
            raise HilError(f"{where}: x0 {spec.x0:g} m is not inside the end stops (+-{p.track.length / 2:g} m)")
        for f in faults:
            if f.start >= spec.duration:
                raise HilError(f"{where}: fault {f.name} starts at {f.start:g} s, after the run's end")

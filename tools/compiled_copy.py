#!/usr/bin/env python3
"""A copy of the package with the lock-step loop's modules compiled by Cython, for long sweeps (JSON out).

    python3 tools/compiled_copy.py OUT [--module hil/node/telemetry.py ...] [--jobs 2]
    PYTHONPATH=OUT hil sweep tools/sweeps/monte-carlo.toml -o mc.csv

Copies ``hil/`` and ``firmware_sim/`` of this checkout to OUT and compiles the modules the loop runs through
(:data:`LOOP_MODULES`, or the ``--module`` ones) in place there, unchanged: Cython in its Python mode with
annotations left as annotations (``annotation_typing=False``), so every function keeps Python's semantics
(``tests/test_compiled_copy.py`` runs a lock-step loop both ways and compares the telemetry to the last digit).
The instructions a simulated ms executes hardly change, but the interpreter's dispatch between them goes:
about 1.5x the loop's speed on this VM (README, Measured figures).

It is a copy, not the checkout: in an in-place install a compiled module beside its ``.py`` would be imported
instead of it, so an edit of the source would silently not run until the next build. Here the copy is made
anew from the sources each time, and the checkout stays pure Python (with its compiled kernels,
``firmware_sim/_accel.pyx``). Needs Cython and a C compiler; a full copy takes about 2.5 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("hil", "firmware_sim")
# what a lock-step run goes through every simulated ms (tools/loop_profile.py's stages)
LOOP_MODULES = (
    "firmware_sim/bus_timing.py", "firmware_sim/nodes.py", "firmware_sim/rig.py", "firmware_sim/driver.py",
    "firmware_sim/encoder.py", "firmware_sim/plant.py",
    "hil/transport/frame_io.py", "hil/transport/inproc.py", "hil/transport/records.py",
    "hil/protocol/codec.py", "hil/protocol/counters.py",
    "hil/node/control_node.py", "hil/node/rig_io.py", "hil/node/telemetry.py",
    "hil/control/controller.py", "hil/control/estimator.py", "hil/control/monitor.py", "hil/control/angles.py",
    "hil/app/sim.py", "hil/timing/runner.py", "hil/timing/clock.py",
)
_BUILT = ("*.so", "*.c", "__pycache__", "*.egg-info")


def copy_sources(out: Path) -> None:
    """``hil/`` and ``firmware_sim/`` to ``out`` (sources and package data; no build products but the kernels)."""
    for pkg in PACKAGES:
        dest = out / pkg
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(REPO / pkg, dest, ignore=shutil.ignore_patterns(*_BUILT))
    for kernel in (REPO / "firmware_sim").glob("_accel*.so"):  # built by pip install -e: reuse it
        shutil.copy2(kernel, out / "firmware_sim" / kernel.name)


def compile_modules(out: Path, modules: list[str], jobs: int) -> None:
    """Compile ``modules`` (paths relative to ``out``) in place: Cython's C, then the extension beside each."""
    from Cython.Build import cythonize
    from setuptools import Extension
    from setuptools.dist import Distribution

    exts = [Extension(m[:-3].replace("/", "."), [m], extra_compile_args=["-O2", "-ffp-contract=off"]) for m in modules]
    if not list((out / "firmware_sim").glob("_accel*.so")):
        exts.append(Extension("firmware_sim._accel", ["firmware_sim/_accel.pyx"],
                              extra_compile_args=["-O2", "-ffp-contract=off"]))
        shutil.copy2(REPO / "firmware_sim" / "_accel.pyx", out / "firmware_sim" / "_accel.pyx")
    cwd = os.getcwd()
    os.chdir(out)
    try:
        built = cythonize(exts, nthreads=jobs, quiet=True,
                          compiler_directives={"language_level": 3, "annotation_typing": False, "binding": True})
        dist = Distribution({"ext_modules": built})
        cmd = dist.get_command_obj("build_ext")
        cmd.inplace, cmd.parallel = True, jobs
        cmd.build_temp = str(out / "build")
        cmd.ensure_finalized()
        cmd.run()
    finally:
        os.chdir(cwd)
    shutil.rmtree(out / "build", ignore_errors=True)
    for ext in built:  # the generated C is a build product: only the extensions stay
        for src in ext.sources:
            if src.endswith(".c"):
                (out / src).unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path,
                    help="the folder the compiled copy goes to (its hil/ and firmware_sim/ are replaced)")
    ap.add_argument("--module", action="append", dest="modules", metavar="PATH",
                    help="a module to compile, as a path inside the repo (repeatable; default: the loop's modules)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel compilations (default: cores)")
    args = ap.parse_args(argv)
    modules = args.modules or list(LOOP_MODULES)
    missing = [m for m in modules if not (REPO / m).is_file() or not m.endswith(".py")]
    if missing:
        print(f"compiled_copy: not a module of this checkout: {', '.join(missing)}", file=sys.stderr)
        return 2
    try:
        import Cython  # noqa: F401
    except ImportError:
        print("compiled_copy: needs Cython (pip install cython) and a C compiler", file=sys.stderr)
        return 2
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    copy_sources(out)
    compile_modules(out, modules, max(1, args.jobs))
    print(json.dumps({"out": str(out), "compiled": modules, "seconds": round(time.perf_counter() - t0, 1),
                      "use": f"PYTHONPATH={out} hil sweep SPEC.toml -o ROWS.csv"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

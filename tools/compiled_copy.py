#!/usr/bin/env python3
"""A copy of the package with the lock-step loop's modules compiled by Cython, for long sweeps (JSON out).

    python3 tools/compiled_copy.py OUT [--module hil/node/telemetry.py ...] [--jobs 2]
    PYTHONPATH=OUT hil sweep tools/sweeps/monte-carlo.toml -o mc.csv

Copies ``hil/`` and ``firmware_sim/`` of this checkout to OUT and compiles the modules the loop runs through
(:data:`LOOP_MODULES`, or the ``--module`` ones) in place there, unchanged: Cython in its Python mode with
annotations left as annotations (``annotation_typing=False``), so every function keeps Python's semantics.
Their plain classes become extension types (:func:`extension_types`): an augmenting ``.pxd`` written beside
the module for the build gives each an object slot per attribute its code sets on ``self``, so the methods
reach their own state in the instance's struct, not through ``getattr`` and the instance dict, which in
compiled code cost about a quarter of the loop's time (the interpreter specialises attribute access; Cython's
generic call does not). And the code the codec and the steady filter generate at load time is compiled too
(:func:`write_generated`, run through :mod:`hil.generated`). ``--plain`` does neither. ``tests/
test_compiled_copy.py`` runs lock-step loops both ways and compares their telemetry to the last digit. About
1.9x the package's speed on this VM (README, Measured figures).

It is a copy, not the checkout: in an in-place install a compiled module beside its ``.py`` would be imported
instead of it, so an edit of the source would silently not run until the next build. Here the copy is made
anew from the sources each time, and the checkout stays pure Python (with its compiled kernels,
``firmware_sim/_accel.pyx``). Needs Cython and a C compiler; a full copy takes about a minute on 2 cores.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import subprocess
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
_BUILT = ("*.so", "*.c", "__pycache__", "*.egg-info", "_generated_built.py")
# the generated sources' compiled twins (hil.generated), learnt by running RECORD_RUN in the copy
GENERATED_MODULE = "hil/_generated_built.py"
RECORD_RUN = """
from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.control.design import make_design
from hil.protocol import default_codec
p = params.load("default")
default_codec()
for rate in (None, 200.0):  # the steady filters of the default design at its 1 kHz and at 200 Hz
    d = make_design(p, rate=rate)
    run_sim(p, d, SimConfig(duration=0.01, rate=1.0 / d.dt))
"""


def copy_sources(out: Path) -> None:
    """``hil/`` and ``firmware_sim/`` to ``out`` (sources and package data; no build products but the kernels)."""
    for pkg in PACKAGES:
        dest = out / pkg
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(REPO / pkg, dest, ignore=shutil.ignore_patterns(*_BUILT))
    for kernel in (REPO / "firmware_sim").glob("_accel*.so"):  # built by pip install -e: reuse it
        shutil.copy2(kernel, out / "firmware_sim" / kernel.name)


def created_bare(sources: list[str]) -> frozenset[str]:
    """Names of classes the sources make with ``object.__new__`` (or a name bound to it): they stay Python
    classes (``object.__new__`` refuses an extension type)."""
    names: set[str] = set()
    for text in sources:
        tree = ast.parse(text)
        bare = {t.id for n in ast.walk(tree) if isinstance(n, ast.Assign) and ast.unparse(n.value) == "object.__new__"
                for t in n.targets if isinstance(t, ast.Name)}
        for n in ast.walk(tree):
            if isinstance(n, ast.Call) and n.args and isinstance(n.args[0], ast.Name) and (
                    ast.unparse(n.func) == "object.__new__" or (isinstance(n.func, ast.Name) and n.func.id in bare)):
                names.add(n.args[0].id)
    return frozenset(names)


def _self_stores(cls: ast.ClassDef) -> tuple[set[str], set[str]]:
    """(attributes the class's code assigns on ``self``, attributes it deletes from ``self``)."""
    stored, deleted = set(), set()
    for n in ast.walk(cls):
        if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id == "self":
            if isinstance(n.ctx, ast.Store):
                stored.add(n.attr)
            elif isinstance(n.ctx, ast.Del):
                deleted.add(n.attr)
    return stored, deleted


def _body_names(cls: ast.ClassDef) -> set[str]:
    """Names the class body itself binds (methods, properties, class attributes)."""
    names = set()
    for n in cls.body:
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(n.name)
        elif isinstance(n, (ast.Assign, ast.AugAssign)):
            for t in (n.targets if isinstance(n, ast.Assign) else [n.target]):
                names.update(x.id for x in ast.walk(t) if isinstance(x, ast.Name))
    return names


def extension_types(source: str, keep: frozenset[str] = frozenset()) -> str:
    """The augmenting ``.pxd`` of a module (Cython's way of typing a ``.py`` without touching it).

    Every plain class (no decorator, no base but a plain class of the same module, no ``__slots__``, no class
    attribute with an annotation and a value, not in ``keep``) becomes an extension type whose instance
    attributes (those its code assigns on ``self``) are object slots: its methods read and write them in
    the instance's struct instead of its dict. Python's semantics stay: a slot holds any object, the
    instances keep a ``__dict__`` (for attributes set from outside) and take weak references; attributes
    the module tests with ``hasattr``/``getattr`` or deletes, and names the class body binds itself, stay
    in the dict. "" when no class qualifies.
    """
    tree = ast.parse(source)
    probed = {n.args[1].value for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
              and n.func.id in ("hasattr", "getattr", "setattr", "delattr") and len(n.args) > 1
              and isinstance(n.args[1], ast.Constant) and isinstance(n.args[1].value, str)}
    typed: dict[str, set[str]] = {}  # class -> every slot, its bases' too
    out = []
    for cls in tree.body:
        if not isinstance(cls, ast.ClassDef) or cls.decorator_list or cls.keywords or cls.name in keep:
            continue
        if len(cls.bases) > 1 or any(not isinstance(b, ast.Name) or b.id not in typed for b in cls.bases):
            continue
        if any(isinstance(n, ast.AnnAssign) and n.value is not None for n in cls.body) or \
                "__slots__" in _body_names(cls):
            continue
        base = cls.bases[0].id if cls.bases else None
        inherited = typed[base] if base else set()
        stored, deleted = _self_stores(cls)
        stored |= {n.target.id for n in cls.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}
        slots = sorted(stored - deleted - probed - _body_names(cls) - inherited - {"__dict__", "__weakref__"})
        typed[cls.name] = inherited | set(slots)
        lines = [f"cdef class {cls.name}({base}):" if base else f"cdef class {cls.name}:"]
        if not base:
            lines += ["    cdef dict __dict__", "    cdef object __weakref__"]
        lines += [f"    cdef public object {name}" for name in slots]
        if len(lines) == 1:
            lines.append("    pass")
        out.append("\n".join(lines))
    return "\n\n".join(out) + "\n" if out else ""


def write_extension_types(out: Path, modules: list[str]) -> dict[str, list[str]]:
    """An augmenting ``.pxd`` beside each of ``modules`` in ``out`` (:func:`extension_types`); the classes
    made extension types, per module."""
    sources = {m: (out / m).read_text(encoding="utf-8") for m in modules}
    keep = created_bare(list(sources.values()))
    made = {}
    for m, text in sources.items():
        pxd = extension_types(text, keep)
        if pxd:
            (out / m).with_suffix(".pxd").write_text(pxd, encoding="utf-8")
            made[m] = [line.split()[2].split("(")[0].rstrip(":") for line in pxd.splitlines()
                       if line.startswith("cdef class")]
    return made


def generated_module(records: list[dict]) -> tuple[str, int]:
    """(the source of ``hil._generated_built``, how many generated sources it holds) from the records of
    :func:`hil.generated.define` (JSON lines: ``source``, ``names``): each distinct source of definitions only
    becomes a function of the namespace that binds the names it reads as its locals, runs the source's
    definitions inside (closures over them) and returns them; ``BUILT`` maps the source text to it."""
    sources: dict[str, list[str]] = {}
    for rec in records:
        sources.setdefault(rec["source"], rec["names"])
    out = ['"""Generated sources compiled (tools/compiled_copy.py): hil.generated.define runs these for the same',
           'text."""', ""]
    table = []
    for src, names in sources.items():
        tree = ast.parse(src)
        if not all(isinstance(n, ast.FunctionDef) for n in tree.body) or any(
                isinstance(n, (ast.Global, ast.Nonlocal)) or (isinstance(n, ast.Constant) and isinstance(n.value, str)
                                                              and "\n" in n.value) for n in ast.walk(tree)):
            continue  # only plain definitions move into a function unchanged (indenting keeps no multi-line text)
        defined = [n.name for n in tree.body]
        k = len(table)
        reads = [n for n in names if n not in defined and n.isidentifier()]
        out += ["", f"def _built{k}(ns):", *(f"    {n} = ns[{n!r}]" for n in reads),
                *(f"    {line}" if line else "" for line in src.splitlines()),
                "    return {" + ", ".join(f"{n!r}: {n}" for n in defined) + "}", ""]
        table.append(f"    {src!r}: _built{k},")
    out += ["", "BUILT = {", *table, "}", ""]
    return "\n".join(out), len(table)


def write_generated(out: Path) -> int:
    """Run :data:`RECORD_RUN` in the (not yet compiled) copy, recording the generated sources, and write
    :data:`GENERATED_MODULE` from them; how many it holds."""
    record = out / "generated.jsonl"
    record.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": str(out), "HIL_RECORD_GENERATED": str(record), "OPENBLAS_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-c", RECORD_RUN], check=True, cwd=out, env=env, capture_output=True)
    text, n = generated_module([json.loads(line) for line in record.read_text(encoding="utf-8").splitlines()])
    record.unlink()
    (out / GENERATED_MODULE).write_text(text, encoding="utf-8")
    return n


def compile_modules(out: Path, modules: list[str], jobs: int, *, types: bool = True) -> dict[str, list[str]]:
    """Compile ``modules`` (paths relative to ``out``) in place: Cython's C, then the extension beside each;
    with ``types``, their plain classes as extension types (:func:`extension_types`), which are returned."""
    from Cython.Build import cythonize
    from setuptools import Extension
    from setuptools.dist import Distribution

    exts = [Extension(m[:-3].replace("/", "."), [m], extra_compile_args=["-O2", "-ffp-contract=off"]) for m in modules]
    if not list((out / "firmware_sim").glob("_accel*.so")):
        exts.append(Extension("firmware_sim._accel", ["firmware_sim/_accel.pyx"],
                              extra_compile_args=["-O2", "-ffp-contract=off"]))
        shutil.copy2(REPO / "firmware_sim" / "_accel.pyx", out / "firmware_sim" / "_accel.pyx")
    made = write_extension_types(out, modules) if types else {}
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
    for m in made:
        (out / m).with_suffix(".pxd").unlink(missing_ok=True)
    return made


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path,
                    help="the folder the compiled copy goes to (its hil/ and firmware_sim/ are replaced)")
    ap.add_argument("--module", action="append", dest="modules", metavar="PATH",
                    help="a module to compile, as a path inside the repo (repeatable; default: the loop's modules)")
    ap.add_argument("--plain", action="store_true",
                    help="compile the modules alone: classes stay Python classes, generated code is exec'd"
                         " (default: plain classes as extension types, the generated sources compiled)")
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
    generated = write_generated(out) if not args.plain else 0
    made = compile_modules(out, [*modules, GENERATED_MODULE] if generated else modules, max(1, args.jobs),
                           types=not args.plain)
    print(json.dumps({"out": str(out), "compiled": modules, "extension_types": made, "generated_sources": generated,
                      "seconds": round(time.perf_counter() - t0, 1),
                      "use": f"PYTHONPATH={out} hil sweep SPEC.toml -o ROWS.csv"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

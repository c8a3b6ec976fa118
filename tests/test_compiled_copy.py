"""tools/compiled_copy.py: a copy of the package whose loop modules are compiled runs the same loop, to the last
digit, and the checkout itself is left as it was."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tools"))
import compiled_copy  # noqa: E402

from hil import generated  # noqa: E402

# each run: a balance with a disturbance, and a swing-up from hanging on a rig with dry friction
RUN = """
import importlib, json, sys
from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.control.design import make_design
modules = [importlib.import_module(m[:-3].replace("/", ".")) for m in sys.argv[1:]]
p = params.load("default")
d = make_design(p)
dry = params.rig_override(p, ("cartpole.coulomb=0.4", "cartpole.stiction=0.6"))
out = {"files": [m.__file__ for m in modules], "runs": []}
for cfg in (SimConfig(duration=1.0, theta0=0.15, seed=5, disturbance=0.3),
            SimConfig(duration=4.0, theta0=3.0, swing_up=True, rig_params=dry)):
    res = run_sim(p, d, cfg)
    tel = res.node.telemetry
    out["runs"].append({"rows": [list(r[:11]) for r in tel.rows], "truth": [list(t) for t in tel.truth],
                        "balanced": res.summary["balanced"], "outcome": res.summary["outcome"]})
print(json.dumps(out))
"""


def run_loop(pythonpath: Path, cwd: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", RUN, *compiled_copy.LOOP_MODULES], capture_output=True, text=True,
                         timeout=600, cwd=cwd,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(pythonpath), "OPENBLAS_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def copy(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The whole copy, as the sweeps use it: every loop module compiled, its plain classes extension types."""
    out = tmp_path_factory.mktemp("compiled")
    done = subprocess.run([sys.executable, str(REPO / "tools" / "compiled_copy.py"), str(out), "--jobs", "2"],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)
    assert report["compiled"] == list(compiled_copy.LOOP_MODULES)
    return out, report


def test_the_copy_runs_its_compiled_modules_and_the_same_loop_to_the_last_digit(copy: tuple[Path, dict],
                                                                                tmp_path: Path):
    out, _ = copy
    compiled = run_loop(out, tmp_path)
    assert all(f.startswith(str(out)) and f.endswith(".so") for f in compiled["files"]), compiled["files"]
    source = run_loop(REPO, tmp_path)
    assert all(f.endswith(".py") for f in source["files"])
    assert [r["truth"] for r in compiled["runs"]] == [r["truth"] for r in source["runs"]]
    assert [r["rows"] for r in compiled["runs"]] == [r["rows"] for r in source["runs"]]
    assert [(r["balanced"], r["outcome"]) for r in compiled["runs"]] == \
        [(r["balanced"], r["outcome"]) for r in source["runs"]]
    assert all(r["truth"] for r in source["runs"])


def test_the_loop_classes_of_the_copy_are_extension_types_with_slots(copy: tuple[Path, dict], tmp_path: Path):
    out, report = copy
    made = report["extension_types"]
    for cls in ("BusSchedule", "Rig", "Plant", "FrameIO", "Controller", "StateEstimator", "Telemetry"):
        assert any(cls in classes for classes in made.values()), cls
    probe = ("from firmware_sim.bus_timing import BusSchedule\n"
             "from hil.control.controller import Controller\n"
             "s = BusSchedule(500000.0)\n"
             "s.note = 1\n"  # an attribute the class never sets still goes to the instance dict
             "from hil import generated\n"
             "from hil.protocol import MotorCommand, default_codec\n"
             "_, encode = default_codec().values_encoder(MotorCommand)\n"
             "print(type(BusSchedule.__dict__['next_t']).__name__, type(Controller.__dict__['mode']).__name__,"
             " s.note, BusSchedule.__flags__ & (1 << 9) == 0, len(generated.BUILT) > 0, type(encode).__name__)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(out)})
    assert done.returncode == 0, done.stderr[-2000:]
    # the slots are descriptors of a type that is not a heap type; the codec's generated encoder runs compiled
    assert done.stdout.split() == ["getset_descriptor", "getset_descriptor", "1", "True", "True",
                                   "cython_function_or_method"]


SOURCE = """
import dataclasses

class Plain:
    limit = 3.0

    def __init__(self, a):
        self.a, self.b = a, 0
        self._c: list = []

    def grow(self):
        self.b += 1
        self.d = self.a
        if not hasattr(self, "cache"):
            self.cache = 1

    @property
    def twice(self):
        return 2 * self.a

class Child(Plain):
    def __init__(self, a):
        super().__init__(a)
        self.a = a
        self.e = None

class Declared:
    io: object

    def send(self):
        return self.io

@dataclasses.dataclass
class Record:
    x: float = 0.0

class Slotted:
    __slots__ = ("x",)

class FromOutside(Plain):
    pass

class Made:
    def __init__(self):
        self.k = 1

class Dropped:
    def __init__(self):
        self.k = 1
        del self.k

class Other(Record):
    pass
"""


def test_plain_classes_become_extension_types_of_the_attributes_their_code_sets_on_self():
    pxd = compiled_copy.extension_types(SOURCE, keep=frozenset({"Made"}))
    classes = {block.splitlines()[0]: block.splitlines()[1:] for block in pxd.strip().split("\n\n")}
    assert classes["cdef class Plain:"] == ["    cdef dict __dict__", "    cdef object __weakref__",
                                            "    cdef public object _c", "    cdef public object a",
                                            "    cdef public object b", "    cdef public object d"]
    # a subclass of the same module declares only what it adds; a class-body annotation is an attribute
    assert classes["cdef class Child(Plain):"] == ["    cdef public object e"]
    assert classes["cdef class Declared:"][2:] == ["    cdef public object io"]
    assert classes["cdef class FromOutside(Plain):"] == ["    pass"]
    assert classes["cdef class Dropped:"] == ["    cdef dict __dict__", "    cdef object __weakref__"]
    # decorated, slotted, made with object.__new__ (keep), or based on a class that stays Python: left alone
    assert not any(name in head for head in classes for name in ("Record", "Slotted", "Made", "Other"))


def test_no_qualifying_class_gives_no_declarations():
    assert compiled_copy.extension_types("import math\n\ndef f(x):\n    return math.sin(x)\n") == ""


def test_classes_made_with_object_new_are_found_through_a_bound_name():
    src = "_new = object.__new__\n\ndef f():\n    r = _new(Reading)\n    return object.__new__(Other), r\n"
    assert compiled_copy.created_bare([src]) == {"Reading", "Other"}


def test_the_checkout_keeps_no_compiled_module_beside_a_source(copy: Path):
    beside = [so for so in REPO.glob("[hf]*/**/*.so") if so.with_name(so.name.split(".")[0] + ".py").exists()]
    assert beside == []


def test_a_module_outside_the_checkout_is_refused(tmp_path: Path):
    done = subprocess.run([sys.executable, str(REPO / "tools" / "compiled_copy.py"), str(tmp_path / "x"),
                           "--module", "hil/no_such_module.py"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "not a module of this checkout: hil/no_such_module.py" in done.stderr


def test_a_generated_source_runs_the_same_through_its_compiled_twin_and_only_the_same_text_does():
    src = "def f(x):\n    return k * x + g(x)\n\n\ndef g(y):\n    return y - k\n"
    text, n = compiled_copy.generated_module([{"source": src, "names": ["k"]}, {"source": src, "names": ["k"]},
                                              {"source": "x = 1\n", "names": []},
                                              {"source": 'def s():\n    return """a\nb"""\n', "names": []}])
    assert n == 1  # one distinct source of definitions; an assignment, or text over lines, is not moved
    scope: dict = {}
    exec(compile(text, "<built>", "exec"), scope)
    twin = scope["BUILT"][src]({"k": 3.0})
    plain = generated.define(src, "<test>", {"k": 3.0})
    assert sorted(twin) == ["f", "g"]
    assert [twin["f"](v) for v in (0.5, -2.0, 1e9)] == [plain["f"](v) for v in (0.5, -2.0, 1e9)]
    assert "x = 1" not in text


def test_define_runs_the_source_and_records_it_when_asked(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    record = tmp_path / "generated.jsonl"
    monkeypatch.setenv(generated.RECORD_ENV, str(record))
    ns = generated.define("def h(v):\n    return v + c\n", "<test>", {"c": 2})
    assert ns["h"](1) == 3
    assert [json.loads(line) for line in record.read_text().splitlines()] == \
        [{"source": "def h(v):\n    return v + c\n", "names": ["c"]}]

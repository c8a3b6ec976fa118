"""tools/compiled_copy.py: a copy of the package whose loop modules are compiled runs the same loop, to the last
digit, and the checkout itself is left as it was."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# small modules the loop runs through every simulated ms (a whole copy takes minutes to build)
MODULES = ["hil/control/angles.py", "hil/protocol/counters.py", "hil/node/telemetry.py"]

RUN = """
import json, sys
from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.control.design import make_design
import hil.control.angles, hil.protocol.counters, hil.node.telemetry
p = params.load("default")
res = run_sim(p, make_design(p), SimConfig(duration=1.0, theta0=0.15, seed=5, disturbance=0.3))
tel = res.node.telemetry
print(json.dumps({"files": [m.__file__ for m in (hil.control.angles, hil.protocol.counters, hil.node.telemetry)],
                  "rows": [list(r[:10]) for r in tel.rows], "truth": [list(t) for t in tel.truth],
                  "balanced": res.summary["balanced"]}))
"""


def run_loop(pythonpath: Path, cwd: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", RUN], capture_output=True, text=True, timeout=600, cwd=cwd,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(pythonpath), "OPENBLAS_NUM_THREADS": "1"})
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


@pytest.fixture(scope="module")
def copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("compiled")
    done = subprocess.run([sys.executable, str(REPO / "tools" / "compiled_copy.py"), str(out), "--jobs", "2",
                           *(a for m in MODULES for a in ("--module", m))],
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(done.stdout)["compiled"] == MODULES
    return out


def test_the_copy_runs_its_compiled_modules_and_the_same_loop_to_the_last_digit(copy: Path, tmp_path: Path):
    compiled = run_loop(copy, tmp_path)
    assert all(f.startswith(str(copy)) and f.endswith(".so") for f in compiled["files"]), compiled["files"]
    source = run_loop(REPO, tmp_path)
    assert all(f.endswith(".py") for f in source["files"])
    assert compiled["truth"] == source["truth"] and compiled["rows"] == source["rows"]
    assert compiled["balanced"] == source["balanced"]


def test_the_checkout_keeps_no_compiled_module_beside_a_source(copy: Path):
    beside = [so for so in REPO.glob("[hf]*/**/*.so") if so.with_name(so.name.split(".")[0] + ".py").exists()]
    assert beside == []


def test_a_module_outside_the_checkout_is_refused(tmp_path: Path):
    done = subprocess.run([sys.executable, str(REPO / "tools" / "compiled_copy.py"), str(tmp_path / "x"),
                           "--module", "hil/no_such_module.py"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "not a module of this checkout: hil/no_such_module.py" in done.stderr

"""Every command as a lab would use it: a bad input is exit code 2 and one clear line before anything runs.

Each row runs a command as a subprocess (as a user would) and asserts exit code 2, a substring of the
message and no traceback; the errors come before a bus opens or a run starts, so a row costs only the
import time. Also: ``--json`` is valid JSON (no NaN/Infinity), and a closed stdout pipe is no traceback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HIL = ("-m", "hil.cli")
FW = ("-m", "firmware_sim.cli")
BUS = ("-i", "virtual", "-c", "inputs", "--ignore-config")
NO_DIR = "/nonexistent-dir-of-test-inputs"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    return env


def run(argv: tuple[str, ...], cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *argv], capture_output=True, text=True, timeout=timeout, cwd=cwd,
                          env=_env())


# (argv; "{tmp}" is the test's tmp_path), substring of the error line
BAD_INPUTS = [
    # hil sim
    ((*HIL, "sim", "--lockstep", "--duration", "1", "--telemetry", f"{NO_DIR}/x.csv"),
     f"--telemetry {NO_DIR}/x.csv: directory {NO_DIR} does not exist"),
    ((*HIL, "sim", "--plot", "{tmp}"), "is a directory"),
    ((*HIL, "sim", "--plot", "{tmp}/p.nosuchformat"), "--plot"),
    ((*HIL, "sim", "--trace", "{tmp}/t.foo"), "unknown file type '.foo'"),
    ((*HIL, "sim", "--trace", f"{NO_DIR}/t.log"), "--trace"),
    ((*HIL, "sim", "--x0", "1"), "--x0 1 m is not inside the end stops"),
    ((*HIL, "sim", "--fault", "stuck-encoder:at=99", "--duration", "5"), "would never start"),
    ((*HIL, "sim", "--duration", "100000"), "argument --duration"),
    ((*HIL, "sim", "--duration", "nan"), "argument --duration"),
    ((*HIL, "sim", "--rate", "5000"), "--rate 5000 Hz is outside 1..3700 Hz"),
    ((*HIL, "sim", "--rate", "0.5"), "--rate 0.5 Hz is outside"),
    ((*HIL, "sim", "--set", "control.rate=10000"), "control.rate 10000 Hz is outside"),
    ((*HIL, "sim", "--disturbance", "-1"), "argument --disturbance"),
    ((*HIL, "sim", "--theta0", "inf"), "argument --theta0"),
    # hil run
    ((*HIL, "run", *BUS, "-b", "-1"), "argument -b/--bitrate"),
    ((*HIL, "run", *BUS, "-b", "fast"), "argument -b/--bitrate"),
    ((*HIL, "run", *BUS, "--fd", "--data-bitrate", "0"), "argument --data-bitrate"),
    ((*HIL, "run", *BUS, "--data-bitrate", "2000000"), "--data-bitrate is the CAN FD data phase's bitrate: add --fd"),
    ((*FW, *BUS, "--data-bitrate", "2000000"), "add --fd, or drop --data-bitrate"),
    ((*HIL, "run", *BUS, "--bus-kwargs", "foo=bar", "--duration", "0.1"), "--bus-kwargs foo"),
    ((*HIL, "run", *BUS, "--bus-kwargs", "novalue"), "expected KEY=VALUE"),
    ((*HIL, "run", *BUS, "--spin-us", "-5"), "argument --spin-us"),
    ((*HIL, "run", *BUS, "--spin-us", "inf"), "argument --spin-us"),
    ((*HIL, "run", *BUS, "--lead-us", "nan"), "argument --lead-us"),
    ((*HIL, "run", *BUS, "--timer-slack-ns", "-1"), "argument --timer-slack-ns"),
    ((*HIL, "run", *BUS, "--telemetry", f"{NO_DIR}/t.csv"), "--telemetry"),
    ((*HIL, "run", *BUS, "--trace", "{tmp}/t.pcap"), "unknown file type '.pcap'"),
    ((*HIL, "run", *BUS, "--rate", "4000"), "outside 1..3700 Hz"),
    # hil run --design: options it would ignore, a design for other parameters ("{design}": hil design --json)
    ((*HIL, "run", *BUS, "--design", "{design}", "--q", "1,0,1,0"), "--q would be ignored: --design"),
    ((*HIL, "run", *BUS, "--design", "{design}", "--r", "0.2"), "--r would be ignored"),
    ((*HIL, "run", *BUS, "--design", "{design}", "--q", "1,0,1,0", "--r", "1"), "--q, --r would be ignored"),
    ((*HIL, "run", *BUS, "--design", "{design}", "--set", "control.rate=500"),
     "was made for other parameters than --params default: control.rate = 1000.0 there, 500.0 here"),
    ((*HIL, "run", *BUS, "--design", "{design}", "--set", "cartpole.m=0.2"),
     "was made for other parameters than --params default: cartpole.m = 0.109 there, 0.2 here"),
    ((*HIL, "run", *BUS, "--design", "{design}", "--params", "seed-001"),
     "was made for other parameters than --params seed-001"),
    ((*HIL, "run", *BUS, "--design", "{design_unmarked}"), "does not say which parameters it was made for"),
    ((*HIL, "run", *BUS, "--design", "{design_list}"), "not a design report"),
    # hil params
    ((*HIL, "params", "nope"), "neither a preset"),
    ((*HIL, "params", "default", "--set", "cartpole.m=-1"), "cartpole.m must be > 0"),
    ((*HIL, "params", "default", "--set", "cartpole.nope=1"), "unknown key cartpole.nope"),
    # hil check
    ((*HIL, "check", *BUS, "-b", "0"), "argument -b/--bitrate"),
    ((*HIL, "check", *BUS, "--duration", "0"), "argument --duration"),
    ((*HIL, "check", *BUS, "--bus-kwargs", "foo=1"), "--bus-kwargs foo"),
    # hil design
    ((*HIL, "design", "--rate", "5000"), "outside 1..3700 Hz"),
    ((*HIL, "design", "--q", "1,2,3"), "expected 4"),
    ((*HIL, "design", "--r", "-1"), "argument --r"),
    # hil plot
    ((*HIL, "plot", "t.csv", "-o", f"{NO_DIR}/p.png"), f"--output {NO_DIR}/p.png"),
    ((*HIL, "plot", "t.csv", "-o", "{tmp}"), "is a directory"),
    ((*HIL, "plot", "missing.csv", "-o", "{tmp}/p.png"), "cannot read telemetry"),
    ((*HIL, "plot", "{csv_other}", "-o", "{tmp}/p.png"), "not a hil telemetry file: no column t, theta_est"),
    ((*HIL, "plot", "{csv_ragged}", "-o", "{tmp}/p.png"), "the number of columns changed from 2 to 1"),
    # hil faults
    ((*HIL, "faults", "--params", "nope"), "neither a preset"),
    ((*HIL, "faults", "--seed", "x"), "argument --seed"),
    # hil bench
    ((*HIL, "bench", "--rate", "9000"), "outside 1..3700 Hz"),
    ((*HIL, "bench", "--plot", f"{NO_DIR}/b.png"), "--plot"),
    ((*HIL, "bench", "--spin-us", "-1"), "argument --spin-us"),
    ((*HIL, "bench", "-b", "-1"), "argument -b/--bitrate"),
    ((*HIL, "bench", "--cycles", "5"), "at least 10"),
    # firmware-sim
    ((*FW, *BUS, "--frame-log", f"{NO_DIR}/f.csv"), "--frame-log"),
    ((*FW, *BUS, "--frame-log", "{tmp}"), "is a directory"),
    ((*FW, *BUS, "--x0", "0.5"), "--x0 0.5 m is not inside the end stops"),
    ((*FW, *BUS, "-b", "-1"), "argument -b/--bitrate"),
    ((*FW, *BUS, "--disturbance", "-1"), "argument --disturbance"),
    ((*FW, *BUS, "--timer-slack-ns", "-1"), "argument --timer-slack-ns"),
    ((*FW, *BUS, "--bus-kwargs", "foo=bar"), "--bus-kwargs foo"),
]


def input_files(d: Path) -> dict[str, str]:
    """Write the rows' input files into directory ``d``: ``hil design --json`` of the default preset, the same
    without the parameters it was made for, a JSON file that is no design, and two CSV files that are no
    telemetry; returns each row placeholder's path."""
    res = run((*HIL, "design", "--json"), d)
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    (d / "d.json").write_text(res.stdout)
    (d / "unmarked.json").write_text(json.dumps({k: v for k, v in rep.items() if k != "design_params"}))
    (d / "list.json").write_text("[1, 2]")
    (d / "other.csv").write_text("a,b\n1,2\n")
    (d / "ragged.csv").write_text("t,mode\n1,2\n3\n")
    return {"{design}": str(d / "d.json"), "{design_unmarked}": str(d / "unmarked.json"),
            "{design_list}": str(d / "list.json"), "{csv_other}": str(d / "other.csv"),
            "{csv_ragged}": str(d / "ragged.csv")}


@pytest.fixture(scope="module")
def designs(tmp_path_factory) -> dict[str, str]:
    """The rows' input files (:func:`input_files`), made once for the module."""
    return input_files(tmp_path_factory.mktemp("designs"))


@pytest.mark.parametrize(("argv", "message"), BAD_INPUTS, ids=[" ".join(a[2:]) for a, _ in BAD_INPUTS])
def test_a_bad_input_is_exit_2_and_one_clear_line(argv, message, tmp_path, request):
    if any(a.startswith(("{design", "{csv")) for a in argv):
        for key, path in request.getfixturevalue("designs").items():
            argv = tuple(a.replace(key, path) for a in argv)
    argv = tuple(a.replace("{tmp}", str(tmp_path)) for a in argv)
    message = message.replace("{tmp}", str(tmp_path))
    res = run(argv, tmp_path)
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    errors = [line for line in res.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and message in errors[0], res.stderr
    assert not any(tmp_path.iterdir()) or argv[-1] == str(tmp_path), "nothing written before the error"


def _no_nan(constant: str) -> float:
    raise ValueError(f"not valid JSON: {constant}")


def test_sim_json_is_valid_json(tmp_path):
    res = run((*HIL, "sim", "--lockstep", "--duration", "0.3", "--json"), tmp_path)
    assert res.returncode in (0, 1) and "Traceback" not in res.stderr, res.stderr
    summary = json.loads(res.stdout, parse_constant=_no_nan)
    assert summary["settle_time_s"] is None or summary["settle_time_s"] >= 0  # NaN before: a run too short to settle


def test_dumps_json_writes_null_for_non_finite_floats():
    from hil.cli.report import dumps_json

    out = json.loads(dumps_json({"a": float("nan"), "b": [1.0, float("inf"), (float("-inf"),)], "c": {"d": 2}}),
                     parse_constant=_no_nan)
    assert out == {"a": None, "b": [1.0, None, [None]], "c": {"d": 2}}


@pytest.mark.parametrize("argv", [(*HIL, "design"), (*HIL, "design", "--json")], ids=["text", "json"])
def test_a_closed_stdout_pipe_is_no_traceback(argv, tmp_path):
    """``hil design | head -1``: the reader takes one line and goes away."""
    p = subprocess.Popen([sys.executable, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path,
                         env={**_env(), "PYTHONUNBUFFERED": "1"})
    p.stdout.readline()
    p.stdout.close()
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait(timeout=60) == 0, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err


def test_a_pipe_closed_before_any_output_is_no_traceback(tmp_path):
    """The reader is gone before the command writes: every write fails, still exit 0 and no traceback."""
    p = subprocess.Popen([sys.executable, *HIL, "design"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         cwd=tmp_path, env=_env())
    p.stdout.close()
    err = p.stderr.read().decode()
    p.stderr.close()
    assert p.wait(timeout=60) == 0, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err

"""``hil sweep``: one engine for many lock-step runs, the same rows wherever they run.

Specified here: the sweep file's grid and random points and their per-run seeds; the CSV cells round
trip; the same sweep gives identical rows serially, on a 2-worker pool and on a Dask cluster (scheduler
and two workers started here on 127.0.0.1, ended by PID); an interrupted sweep keeps its rows and
resumes to the same rows; a run that raises is a failed row; a stop signal ends the sweep with its
workers; bad sweep files are exit 2 with one line.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.cli.main import main
from hil.errors import HilError
from hil.params import tomllib
from hil.sweep import spec as sweep_spec
from hil.sweep.backends import Pool, Serial
from hil.sweep.engine import run_sweep
from hil.sweep.execute import NONDETERMINISTIC, columns_of, run_kind, run_one
from hil.sweep.spec import RunSpec, SweepError, from_mapping, sweep_of
from hil.sweep.store import RowWriter, decode, encode, read_rows

ROOT = Path(__file__).resolve().parents[1]

SMALL = """
[sweep]
name = "small"
duration = 1.0
seed = 7

[grid]
"rig.cartpole.coulomb" = [0.0, 0.5]
theta0 = [0.05, 0.45]
"""


def comparable(rows: list[dict]) -> list[dict]:
    return sorted(({k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in rows),
                  key=lambda r: r["run"])


def write_spec(tmp_path: Path, text: str = SMALL) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


# -- the sweep file ----------------------------------------------------------------------------------


def test_a_grid_is_every_combination_with_its_own_seed():
    sw = from_mapping({"sweep": {"seed": 3, "repeat": 2}, "grid": {"theta0": [0.1, 0.2], "cartpole.b": [0, 1]}})
    assert len(sw.runs) == 8
    assert sw.axes == ("theta0", "cartpole.b")
    assert {dict(r.point)["theta0"] for r in sw.runs} == {0.1, 0.2}
    assert len({r.seed for r in sw.runs}) == 8  # replicates differ by seed
    assert sw.runs[0].set_ == ("cartpole.b=0",)
    assert sw.runs[0].theta0 == 0.1


def test_rig_axes_change_the_rig_alone_and_faults_are_whole_specs():
    sw = from_mapping({"grid": {"rig.cartpole.m": [0.12], "fault": ["none", "drop-encoder:rate=0.1"]}})
    assert [r.rig_set for r in sw.runs] == [("cartpole.m=0.12",), ("cartpole.m=0.12",)]
    assert [r.set_ for r in sw.runs] == [(), ()]
    assert [r.faults for r in sw.runs] == [(), ("drop-encoder:rate=0.1",)]


def test_random_points_are_drawn_from_the_sweep_seed():
    d = {"sweep": {"seed": 5}, "random": {"n": 20, "rig.cartpole.m": {"uniform": [0.09, 0.11]},
                                          "theta0": {"choice": [0.1, 0.2]}}}
    a, b = from_mapping(d), from_mapping(d)
    assert [r.point for r in a.runs] == [r.point for r in b.runs]
    ms = [dict(r.point)["rig.cartpole.m"] for r in a.runs]
    assert all(0.09 <= m <= 0.11 for m in ms) and len(set(ms)) == 20
    other = from_mapping({**d, "sweep": {"seed": 6}})
    assert [r.point for r in other.runs] != [r.point for r in a.runs]


def test_a_runs_seed_depends_on_its_position_only():
    assert sweep_spec.run_seed(1, 4) == sweep_spec.run_seed(1, 4)
    assert sweep_spec.run_seed(1, 4) != sweep_spec.run_seed(1, 5)
    assert sweep_spec.run_seed(1, 4) != sweep_spec.run_seed(2, 4)


@pytest.mark.parametrize(("tables", "message"), [
    ({"grid": {"theta": [0.1]}}, "unknown axis 'theta'"),
    ({"grid": {"theta0": []}}, "non-empty list"),
    ({"grid": {"theta0": "0.1"}}, "non-empty list"),
    ({"random": {"theta0": {"uniform": [0, 1]}}}, "n: expected a whole number"),
    ({"random": {"n": 3, "theta0": {"uniform": [1, 0]}}}, "lo < hi"),
    ({"random": {"n": 3, "theta0": {"beta": [1, 2]}}}, "needs two numbers"),
    ({"sweep": {"repeat": 0}}, "repeat"),
    ({"sweep": {"durtion": 3}}, "unknown key(s) durtion"),
    ({"sweeps": {}}, "unknown table(s) sweeps"),
    ({"sweep": {"theta0": float("nan")}}, "finite number"),
])
def test_a_bad_sweep_definition_says_what_is_wrong(tables, message):
    with pytest.raises(SweepError, match=message.replace("(", r"\(").replace(")", r"\)")):
        from_mapping(tables)


# -- the rows on disk --------------------------------------------------------------------------------

cells = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                  st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=30),
                  st.lists(st.integers(-5, 5), max_size=4), st.dictionaries(st.text(max_size=4), st.integers(0, 9)))


@given(cells)
def test_a_cell_reads_back_as_what_was_written(v):
    assert decode(encode(v)) == v


def test_a_torn_last_line_is_dropped_and_cut_before_resuming(tmp_path):
    path = tmp_path / "rows.csv"
    w = RowWriter(path, ("run", "a"))
    w.write({"run": "000000", "a": 1})
    w.close()
    with open(path, "a") as f:
        f.write("000001,2")  # killed mid-row
    header, rows = read_rows(path)
    assert header == ("run", "a") and rows == [{"run": "000000", "a": 1}]
    w = RowWriter(path, ("run", "a"), resume=True)
    assert set(w.done) == {"000000"}
    w.write({"run": "000001", "a": 3})
    w.close()
    assert read_rows(path)[1] == [{"run": "000000", "a": 1}, {"run": "000001", "a": 3}]


def test_an_existing_file_is_not_overwritten_and_another_sweeps_file_is_not_resumed(tmp_path):
    path = tmp_path / "rows.csv"
    RowWriter(path, ("run", "a")).close()
    path.write_text("run,a\n000000,1\n")
    with pytest.raises(HilError, match="--resume"):
        RowWriter(path, ("run", "a"))
    with pytest.raises(HilError, match="not this sweep's"):
        RowWriter(path, ("run", "b"), resume=True)


# -- the same rows wherever they run -----------------------------------------------------------------

@run_kind("test-raises", ("value",))
def _raises_on_odd(spec: RunSpec) -> dict:
    if spec.index % 2:
        raise RuntimeError(f"run {spec.index} failed on purpose")
    return {"value": spec.seed % 1000}


def test_a_run_that_raises_is_a_failed_row_not_a_crashed_sweep(tmp_path):
    sw = sweep_of("raises", [RunSpec(index=0, kind="test-raises", seed=s) for s in range(4)])
    for backend in (Serial(), Pool(2)):
        path = tmp_path / f"{backend.name}.csv"
        res = run_sweep(sw, backend, RowWriter(path, columns_of("test-raises", ())))
        assert not res.partial and len(res.rows) == 4
        assert res.failed == ["000001", "000003"]
        assert "RuntimeError: run 1 failed on purpose" in res.rows[1]["error"]
        assert res.rows[0]["error"] is None and res.rows[2]["value"] == 2


def test_serial_and_a_two_worker_pool_give_identical_rows(tmp_path):
    sw = from_mapping(tomllib.loads(SMALL))
    cols = columns_of("sim", sw.axes)
    serial = run_sweep(sw, Serial(), RowWriter(tmp_path / "s.csv", cols))
    pool = run_sweep(sw, Pool(2), RowWriter(tmp_path / "p.csv", cols))
    assert comparable(serial.rows) == comparable(pool.rows)
    assert comparable(read_rows(tmp_path / "p.csv")[1]) == comparable(serial.rows)
    by_theta = {r["theta0"]: r["balanced"] for r in serial.rows}
    assert by_theta[0.05] is True and by_theta[0.45] is False  # the sweep measures something


def _wait_for(path: Path, timeout: float = 60.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.1)


def test_on_a_dask_cluster_the_rows_are_the_same(tmp_path):
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    sched_file = tmp_path / "scheduler.json"
    local = ["--host", "127.0.0.1", "--no-dashboard", "--dashboard-address", "127.0.0.1:0"]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--port", "0",
                               "--scheduler-file", str(sched_file), *local], env=env, cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        _wait_for(sched_file)
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file",
                                           str(sched_file), "--nthreads", "1", "--no-nanny", *local], env=env,
                                          cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        from distributed import Client

        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=60)
        spec_path = write_spec(tmp_path)
        assert main(["sweep", str(spec_path), "-o", str(tmp_path / "dask.csv"), "--scheduler", address,
                     "--quiet"]) == 0
        assert main(["sweep", str(spec_path), "-o", str(tmp_path / "serial.csv"), "--workers", "1",
                     "--quiet"]) == 0
        dask_rows, serial_rows = (read_rows(tmp_path / f)[1] for f in ("dask.csv", "serial.csv"))
        assert len(dask_rows) == 4 and not any(r["error"] for r in dask_rows)
        assert comparable(dask_rows) == comparable(serial_rows)
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_an_interrupted_sweep_resumes_to_the_same_rows(tmp_path, capsys):
    spec_path = write_spec(tmp_path)
    part, full = tmp_path / "part.csv", tmp_path / "full.csv"
    assert main(["sweep", str(spec_path), "-o", str(part), "--workers", "1", "--limit", "1", "--quiet"]) == 0
    assert len(read_rows(part)[1]) == 1
    assert "partial: " in capsys.readouterr().out
    assert main(["sweep", str(spec_path), "-o", str(part), "--workers", "2", "--resume", "--quiet", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["resumed"] == 1 and out["done"] == 4 and out["partial"] is False
    assert main(["sweep", str(spec_path), "-o", str(full), "--workers", "1", "--quiet"]) == 0
    assert comparable(read_rows(part)[1]) == comparable(read_rows(full)[1])


def _children(pid: int) -> list[int]:
    kids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(d.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stop_signal_keeps_the_rows_and_ends_the_workers(tmp_path, sig):
    spec_path = write_spec(tmp_path, SMALL.replace("duration = 1.0", "duration = 4.0").replace(
        "theta0 = [0.05, 0.45]", "theta0 = [0.05, 0.1, 0.15, 0.2, 0.25, 0.3]"))
    out = tmp_path / "rows.csv"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "sweep", str(spec_path), "-o", str(out),
                             "--workers", "2"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        workers: list[int] = []
        while time.monotonic() - t0 < 90:
            workers = workers or [p for p in _children(proc.pid) if _alive(p)]
            if out.exists() and len(read_rows(out)[1]) >= 1 and len(workers) >= 2:
                break
            time.sleep(0.1)
        assert len(workers) >= 2, "the pool's workers never started"
        proc.send_signal(sig)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    assert f"partial: stopped by {sig.name}" in stdout
    done = len(read_rows(out)[1])
    assert 1 <= done < 12
    time.sleep(0.5)
    assert not [w for w in workers if _alive(w)], "a worker outlived the sweep"


@pytest.mark.parametrize(("text", "message"), [
    ("[grid]\ntheta = [1]\n", "unknown axis 'theta'"),
    ("[sweep]\nparams = 'nonesuch'\n", "neither a preset"),
    ("[sweep]\nset = ['cartpole.q=1']\n", "cartpole"),
    ("[sweep]\nfaults = ['nonesuch:at=1']\n", "nonesuch"),
    ("[sweep]\nfaults = ['stuck-encoder:at=9']\nduration = 2.0\n", "after the run's end"),
    ("[sweep]\nx0 = 0.5\n", "end stops"),
    ("[sweep]\nduration = 0.0\n", "duration"),
    ("[sweep]\noptions = { speed = 1 }\n", "unknown option 'speed'"),
    # every kind's options are checked before the first run, not found wrong run by run
    ("[sweep]\nkind = 'identify'\noptions = { decay = 100.0 }\n", "option decay: expected 3..60 s"),
    ("[sweep]\nkind = 'identify'\noptions = { measured = 'cartpole.lenght' }\n", "'cartpole.lenght' is not a"),
    ("[sweep]\nkind = 'identify'\noptions = { nope = 1 }\n", "unknown option 'nope'"),
    ("[sweep]\nkind = 'fault'\noptions = { label = 'x', expect = 'maybe' }\n", "option expect"),
    ("[sweep]\nkind = 'realism'\noptions = { rate = 'fast' }\n", "option rate"),
    ("not toml [", "not valid TOML"),
])
def test_a_bad_sweep_file_is_exit_2_with_one_line(tmp_path, capsys, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["sweep", str(path), "-o", str(tmp_path / "rows.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (tmp_path / "rows.csv").exists()  # nothing ran


def test_the_row_of_a_lock_step_run_is_its_summary():
    row = run_one(RunSpec(index=3, seed=1, duration=1.0, theta0=0.1, point=(("theta0", 0.1),)))
    assert row["run"] == "000003" and row["error"] is None
    assert row["balanced"] is True and row["caught"] is True and row["cycles"] == 1000
    assert set(row) == set(columns_of("sim", ("theta0",)))

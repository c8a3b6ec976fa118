"""SIGINT and SIGTERM on the long commands: ``hil faults``, the robustness sweep and ``hil bench`` end cleanly with
what they have, marked partial, exit 0, no traceback, and no process of theirs left behind."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from hil.cli.signals import Interrupted, stop_signals

REPO = Path(__file__).resolve().parent.parent
SIGNALS = pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])


def descendants(pid: int) -> set[int]:
    """The PIDs of every living process below ``pid`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    out: set[int] = set()
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def alive(pid: int) -> bool:
    """Whether ``pid`` is a process that has not ended (a zombie has ended)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def command_of(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def is_cyclictest(pid: int) -> bool:
    """Whether ``pid`` runs the cyclictest executable (not merely names it in its arguments)."""
    return Path(command_of(pid).split(" ", 1)[0]).name == "cyclictest"


class Started:
    """A command started with its stderr read line by line."""

    def __init__(self, argv: list[str], env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", *argv],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})},
        )
        self.err_lines: list[str] = []

    def wait_for_line(self, done: Callable[[str], bool], timeout: float = 120.0) -> str:
        """Read stderr until a line satisfies ``done``; that line."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            ready, _, _ = select.select([self.proc.stderr], [], [], 1.0)
            if ready:
                line = self.proc.stderr.readline()
                assert line, f"stderr closed before the line came: {self.err_lines[-5:]}"
                self.err_lines.append(line)
                if done(line):
                    return line
        raise AssertionError(f"no such line within {timeout} s: {self.err_lines[-5:]}")

    def stop(self, sig: signal.Signals) -> tuple[int, str, str]:
        """Send ``sig`` by PID; (exit code, stdout, all of stderr)."""
        self.proc.send_signal(sig)
        try:
            out, err = self.proc.communicate(timeout=60)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.communicate()
        return self.proc.returncode, out, "".join(self.err_lines) + err


def test_the_stop_signals_become_a_flag_and_one_interruption_and_the_handlers_come_back():
    before = signal.getsignal(signal.SIGTERM)
    with stop_signals() as flag:
        with pytest.raises(Interrupted) as err:
            os.kill(os.getpid(), signal.SIGTERM)
            signal.sigtimedwait([], 0)  # let the handler run
            time.sleep(0.01)
        assert err.value.signal == "SIGTERM" and flag.name == "SIGTERM"
        os.kill(os.getpid(), signal.SIGINT)  # a second signal during the clean-up: noted, nothing raised
        time.sleep(0.01)
        assert flag.is_set()
    assert signal.getsignal(signal.SIGTERM) is before


def test_polled_stop_signals_raise_nothing():
    with stop_signals(raise_=False) as flag:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
        assert flag.name == "SIGINT"


@SIGNALS
def test_hil_faults_stops_with_the_rows_it_has(sig: signal.Signals):
    run = Started(["hil.cli.main", "faults", "--json", "--progress"])
    run.wait_for_line(lambda line: line.startswith("hil faults 2/"))  # the first row is done
    code, out, err = run.stop(sig)
    assert code == 0 and "Traceback" not in err
    r = json.loads(out)
    assert r["partial"] and r["interrupted_by"] == sig.name
    assert len(r["rows"]) >= 1 and r["rows"][0]["fault"] == "no fault" and r["not_run"]
    assert len(r["rows"]) + len(r["not_run"]) == 16


@SIGNALS
def test_the_robustness_sweep_stops_with_the_runs_it_has(sig: signal.Signals):
    run = Started(["hil.suites.robustness", "--json", "--progress", "--duration", "3"])
    run.wait_for_line(lambda line: "random encoder frame loss" in line and "1 s elapsed" in line)
    code, out, err = run.stop(sig)
    assert code == 0 and "Traceback" not in err
    r = json.loads(out)
    assert r["partial"] and r["interrupted_by"] == sig.name and len(r["rows"]) < 9


def test_the_robustness_sweep_says_partial_in_text():
    run = Started(["hil.suites.robustness", "--progress", "--duration", "3"])
    run.wait_for_line(lambda line: line.startswith("robustness 1/"))
    code, out, err = run.stop(signal.SIGTERM)
    assert code == 0 and "Traceback" not in err
    assert "partial: stopped by SIGTERM" in out


def stop_bench(sig: signal.Signals, *extra: str, wait_cyclictest: bool) -> dict[int, str]:
    """Start ``hil bench`` (one 60 s case), stop it with ``sig`` as its case starts or once cyclictest runs; check
    the partial result and that nothing it started is left; the processes it had started, PID -> command."""
    run = Started(["hil.cli.main", "bench", "--duration", "60", "--json", "--progress", *extra])
    run.wait_for_line(lambda line: line.startswith("hil bench 1/1"))
    pids: set[int] = set()
    end = time.monotonic() + 60
    while not pids and time.monotonic() < end:  # the case's process is there (maybe not yet exec'd)
        pids = descendants(run.proc.pid)
    while wait_cyclictest and time.monotonic() < end:  # it starts once the rig's frames flow
        pids |= descendants(run.proc.pid)
        if any(is_cyclictest(p) for p in pids):
            break
        time.sleep(0.2)
    assert pids
    started = {p: command_of(p) for p in pids}
    code, out, err = run.stop(sig)
    assert code == 0 and "Traceback" not in err
    r = json.loads(out)
    assert r["partial"] and r["interrupted_by"] == sig.name and r["cases"] == [] and len(r["not_run"]) == 1
    time.sleep(0.5)
    assert not [p for p in pids if alive(p)], [command_of(p) for p in pids if alive(p)]
    return started


def ran_cyclictest(started: dict[int, str]) -> bool:
    return any(Path(c.split(" ", 1)[0]).name == "cyclictest" for c in started.values())


@pytest.mark.realtime
@SIGNALS
@pytest.mark.parametrize("when", ["as the case starts", "with cyclictest running"])
def test_hil_bench_ends_its_case_and_cyclictest_and_says_partial(sig: signal.Signals, when: str):
    started = stop_bench(sig, wait_cyclictest=when == "with cyclictest running")
    if when == "with cyclictest running":
        assert any("hil.suites.bench.case" in c for c in started.values())
        if not ran_cyclictest(started):
            pytest.skip("cyclictest not installed: only the case process was checked")


@pytest.mark.realtime
@pytest.mark.skipif(os.geteuid() != 0, reason="twoproc runs in a private network namespace: root only")
def test_hil_bench_twoproc_ends_the_rig_process_too():
    started = stop_bench(signal.SIGTERM, "--setup", "twoproc", wait_cyclictest=True)
    assert any("firmware_sim.cli" in c for c in started.values())

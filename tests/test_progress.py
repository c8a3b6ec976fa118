"""The progress line: what runs, n/N, elapsed, time left; redrawn in place on a terminal, whole lines when forced,
nothing when stderr is not a terminal or with --quiet."""

from __future__ import annotations

import argparse
import io
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.cli.progress import FORCE_ENV, Progress, add_progress_arguments, progress_wanted
from tests.test_signals import Started

REPO = Path(__file__).resolve().parent.parent


class Terminal(io.StringIO):
    """A text stream that says it is a terminal, as a console's stderr does."""

    def isatty(self) -> bool:
        return True


class Clock:
    """A clock the test moves by hand [s]."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_progress_arguments(p)
    return p.parse_args(argv)


def test_wanted_on_a_terminal_off_elsewhere_off_with_quiet_on_when_forced(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv(FORCE_ENV, raising=False)
    assert progress_wanted(parse(), Terminal()) and not progress_wanted(parse(), io.StringIO())
    assert not progress_wanted(parse("--quiet"), Terminal())
    assert progress_wanted(parse("--progress"), io.StringIO())
    monkeypatch.setenv(FORCE_ENV, "1")
    assert progress_wanted(parse(), io.StringIO()) and not progress_wanted(parse("--quiet"), io.StringIO())
    with pytest.raises(SystemExit):
        parse("--quiet", "--progress")


def test_the_line_says_what_runs_n_of_n_elapsed_and_time_left():
    clock, out = Clock(), io.StringIO()
    with Progress("sweep", 4, enabled=True, stream=out, every=3600, clock=clock) as p:
        p.step("first")
        assert p.line() == "sweep 1/4: first (0 s elapsed, time left unknown)"
        clock.t += 10
        p.step("second")  # one done in 10 s: three left, ~30 s
        assert p.line() == "sweep 2/4: second (10 s elapsed, ~30 s left)"
        clock.t += 190
        p.step("third")  # two done in 200 s: two left (the third and the fourth), ~200 s
        assert p.line() == "sweep 3/4: third (3 min 20 s elapsed, ~3 min 20 s left)"
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("sweep 1/4: first") and lines[-1].startswith("sweep 3/4: third")


def test_before_a_step_finishes_the_time_left_comes_from_the_expected_length():
    clock = Clock()
    with Progress("bench", 2, enabled=True, stream=io.StringIO(), every=3600, expected_s=25, clock=clock) as p:
        p.step("case a")
        clock.t += 5
        assert p.line().endswith("(5 s elapsed, ~20 s left)")


def test_on_a_terminal_the_line_is_redrawn_in_place_and_ended_once():
    out = Terminal()
    with Progress("faults", 2, enabled=True, stream=out, every=3600, clock=Clock()) as p:
        p.step("a")
        p.step("b")
    text = out.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1


def test_disabled_it_writes_nothing():
    out = Terminal()
    with Progress("faults", 2, enabled=False, stream=out) as p:
        p.step("a")
    assert out.getvalue() == ""


def test_the_status_line_repeats_while_a_step_runs():
    out = io.StringIO()
    with Progress("long", 1, enabled=True, stream=out, every=0.05) as p:
        p.step("only")
        end = time.monotonic() + 10
        while out.getvalue().count("\n") < 3 and time.monotonic() < end:
            time.sleep(0.01)
    assert out.getvalue().count("long 1/1: only") >= 3


# -- the commands: off when stderr is not a terminal, on when forced ---------------------------------------------
def test_hil_faults_prints_no_progress_to_a_pipe_and_does_when_forced():
    quiet = Started(["hil.cli.main", "faults", "--json"], env={FORCE_ENV: "0"})
    forced = Started(["hil.cli.main", "faults", "--json"], env={FORCE_ENV: "1"})
    forced.wait_for_line(lambda line: line.startswith("hil faults 2/16"))
    _, _, err_forced = forced.stop(signal.SIGTERM)
    code, _, err_quiet = quiet.stop(signal.SIGTERM)
    assert "hil faults 1/16: no fault" in err_forced
    assert code == 0 and "hil faults" not in err_quiet


def test_the_robustness_sweep_and_bench_take_the_same_switches():
    for argv in (
        ["hil.suites.robustness", "--help"],
        ["hil.cli.main", "bench", "--help"],
        ["hil.cli.main", "faults", "--help"],
    ):
        res = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, cwd=REPO, timeout=60)
        assert res.returncode == 0 and "--quiet" in res.stdout and "--progress" in res.stdout

"""Memory stays flat over long runs: the controller keeps a bounded window, not every cycle.

A lab leaves a balancing rig running for hours; before, every telemetry row and three loop-timing
floats per cycle stayed in memory (a simulated hour grew by gigabytes). Measured here on lock-step runs
with a short window, so that a run ten times as long costs seconds.
"""

from __future__ import annotations

from pathlib import Path

from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.node.telemetry import read_csv

from .conftest import cached_design

P = params.load("default")


def rss_bytes() -> int:
    """This process's resident memory [bytes] (VmRSS)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def test_a_run_ten_times_as_long_keeps_the_same_window_and_about_the_same_memory(tmp_path):
    design = cached_design("default")
    short = run_sim(P, design, SimConfig(duration=5.0, window_s=2.0, telemetry=str(tmp_path / "short.csv")))
    before = rss_bytes()
    long = run_sim(P, design, SimConfig(duration=50.0, window_s=2.0, telemetry=str(tmp_path / "long.csv")))
    growth = rss_bytes() - before
    # every row of 50 s kept would be ~50 MB (about 1 kB a row at 1 kHz); the window is 2 s of rows
    assert growth < 15e6, f"resident memory grew {growth / 1e6:.1f} MB over a run 10x as long"
    for res, cycles in ((short, 5000), (long, 50_000)):
        assert res.timing.cycles == cycles and res.node.telemetry.count == cycles
        assert len(res.node.telemetry.rows) == 2000
        assert not res.timing.scheduled and not res.timing.started  # only the counts are kept
    assert long.summary["balanced"] and long.summary["settle_time_s"] < 3.0  # figures of the whole run
    assert read_csv(tmp_path / "long.csv")["t"].size == 50_000  # and the file has every row

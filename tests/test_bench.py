"""Tests of the bench suite's own figures: statistics on synthetic timestamps, miss and stall detection,
latency pairing, frame loss, CAN frame arithmetic, thresholds, the CLI's parsing and one short real run."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.cli.bench import build_cases
from hil.cli.main import main as hil_main
from hil.suites.bench.load import (
    frame_bits,
    load_frame_rate,
    load_frames,
    max_rate_for_bus,
    parse_cyclictest,
    worst_frame_bits,
)
from hil.suites.bench.stats import (
    check_thresholds,
    dist_us,
    episodes,
    frame_loss,
    latency_samples_stats,
    loop_stats,
    pair_first,
)
from hil.suites.bench.suite import sweep_summary
from hil.timing import SimClock, phase_lock, run_fixed_rate

P = 1e-3


# -- distributions ---------------------------------------------------------------------------------

def test_percentiles_of_uniform_distribution():
    rng = np.random.default_rng(1)
    d = dist_us(rng.uniform(0.0, 1e-3, 200_000))
    assert d["p50"] == pytest.approx(500, abs=10)
    assert d["p90"] == pytest.approx(900, abs=10)
    assert d["p99"] == pytest.approx(990, abs=5)
    assert d["max"] <= 1000.0
    assert sum(d["hist"]["counts"]) == d["n"] == 200_000


def test_percentiles_of_exponential_distribution():
    rng = np.random.default_rng(2)
    mean = 50e-6
    d = dist_us(rng.exponential(mean, 400_000))
    for q, key in ((0.5, "p50"), (0.9, "p90"), (0.99, "p99"), (0.999, "p99.9")):
        assert d[key] == pytest.approx(-math.log(1 - q) * 50.0, rel=0.05)


def test_histogram_bins_and_nan_and_negative():
    d = dist_us([0.5e-6, 1.5e-6, 150e-6, 150e-6, -1e-6, math.nan])
    assert d["n"] == 5
    counts = dict(zip(d["hist"]["edges_us"], d["hist"]["counts"]))
    assert counts[0.0] == 1 and counts[1.0] == 1 and counts[100.0] == 2
    assert d["hist"]["below"] == 1


def test_empty_distribution_is_nan():
    d = dist_us([])
    assert d["n"] == 0 and math.isnan(d["p99"])


@given(st.lists(st.floats(0, 1.0), min_size=1, max_size=300))
@settings(max_examples=60, deadline=None)
def test_percentiles_are_ordered_and_counted(values):
    d = dist_us(values)
    assert d["p50"] <= d["p90"] <= d["p99"] <= d["p99.9"] <= d["max"] + 1e-9
    assert sum(d["hist"]["counts"]) + d["hist"]["below"] == len(values)


# -- loop timing: period error, misses, stalls ---------------------------------------------------

def _synthetic(n, lateness):
    sch = np.arange(n) * P
    return sch, sch + lateness


def test_period_error_of_known_jitter():
    rng = np.random.default_rng(3)
    late = rng.uniform(10e-6, 30e-6, 20_000)
    s = loop_stats(*_synthetic(20_000, late), P)
    assert s["period_error_us"]["p50"] == pytest.approx(20, abs=0.5)
    assert s["misses"] == 0 and s["stalls"]["episodes"] == 0 and s["miss_rate"] == 0


def test_stall_episodes_are_counted_apart_from_the_distribution():
    n = 10_000
    late = np.full(n, 20e-6)
    late[1000] = 0.2  # one 200 ms stall, followed by skipped deadlines (as run_fixed_rate does)
    sch = np.arange(n) * P
    sch[1001:] += 0.2  # 200 deadlines skipped after the stalled cycle
    act = sch + late
    s = loop_stats(sch, act, P)
    assert s["stalls"]["episodes"] == 1
    assert s["stalls"]["skipped_deadlines"] == pytest.approx(200, abs=1)
    assert s["misses"] == 0
    assert s["period_error_us"]["max"] == pytest.approx(20, abs=0.01)
    assert s["period_error_all_us"]["max"] == pytest.approx(200_000, rel=0.01)
    assert s["stalls"]["longest_ms"] == pytest.approx(200, rel=0.01)


def test_cyclictest_style_catch_up_is_one_episode():
    # cyclictest does not skip: after a 50 ms stall the next wake-ups catch up, 1 ms less late each
    lat = [20e-6] * 100 + [0.050 - i * P for i in range(50)] + [20e-6] * 100
    s = latency_samples_stats(lat, P)
    assert s["stalls"]["episodes"] == 1
    assert s["misses"] == 0
    assert s["period_error_us"]["max"] == pytest.approx(20, abs=0.01)


def test_late_cycles_outside_stalls_are_misses():
    late = np.full(1000, 10e-6)
    late[[100, 400, 700]] = 1.5e-3  # late by more than a period, but no stall
    s = loop_stats(*_synthetic(1000, late), P)
    assert s["misses"] == 3 and s["late_cycles"] == 3 and s["stalls"]["episodes"] == 0
    assert s["miss_rate"] == pytest.approx(3 / 1000)


@given(st.lists(st.integers(0, 5), min_size=5, max_size=200), st.integers(0, 1000))
@settings(max_examples=60, deadline=None)
def test_skips_without_stall_are_misses(skips, seed):
    sch = np.cumsum([P * (1 + k) for k in skips])
    act = sch + 5e-6
    s = loop_stats(sch, act, P)
    assert s["misses"] == sum(skips[1:])
    assert s["stalls"]["episodes"] == 0


def test_episodes_of_mask():
    m = np.array([0, 1, 1, 0, 0, 1, 0, 1], dtype=bool)
    assert episodes(m) == [(1, 2), (5, 5), (7, 7)]


# -- a deliberately slowed loop --------------------------------------------------------------------

def test_slowed_loop_on_sim_clock_is_reported_as_missing_deadlines():
    clock = SimClock()

    def cycle(k, t):
        if k % 10 == 5:
            clock.advance(2.5 * P)  # this cycle takes 2.5 periods
        return True

    timing = run_fixed_rate(clock, P, cycle, cycles=1000)
    s = loop_stats(timing.scheduled, timing.started, P)
    slowed = len([k for k in range(1000) if k % 10 == 5])
    assert s["misses"] == timing.skipped == slowed  # every slowed cycle costs the next deadline, exactly
    assert s["stalls"]["episodes"] == 0


def test_slowed_real_loop_is_reported_as_missing_deadlines():
    """A real 1 kHz loop whose every 10th cycle sleeps 2 periods: the skipped deadlines are misses."""
    import time

    from hil.timing import RealClock

    def cycle(k, t):
        if k % 10 == 5:
            time.sleep(2 * P)
        return True

    timing = run_fixed_rate(RealClock(), P, cycle, duration=0.3)
    s = loop_stats(timing.scheduled, timing.started, P)
    # 20-30 slowed cycles; even a 100-300 ms VM stall inside the run leaves several outside it
    assert s["misses"] >= 3
    assert s["misses"] + s["stalls"]["skipped_deadlines"] >= 3


def test_slowed_bench_case_reports_misses():
    """The whole bench, in-process, 0.3 s, with every 10th cycle sleeping 2 periods (no timing asserted)."""
    from hil.suites.bench.case import run_case

    r = run_case({"duration": 0.3, "cyclictest": False, "slow_every": 10, "slow_periods": 2.0})
    assert r["loop"]["cycles"] > 0
    assert r["loop"]["misses"] + r["loop"]["stalls"]["skipped_deadlines"] >= 3
    assert set(r["latency"]) >= {"sample_age_us", "sensor_to_command_us", "sensor_to_actuator_us"}
    assert r["frames"]["EncoderSample"]["sent"] > 0
    assert r["cyclictest"]["available"] is False


# -- latency pairing and frame loss ---------------------------------------------------------------

def test_pair_first_pairs_each_sample_with_its_first_command():
    enc_t = np.arange(600) * P
    enc_k = np.arange(600) % 256
    cmd_t = enc_t + 150e-6
    cmd_t2 = enc_t + P + 100e-6  # a second command answering the same sample (no new one arrived)
    a, b = pair_first(enc_t, enc_k, np.r_[cmd_t, cmd_t2[::7]], np.r_[enc_k, enc_k[::7]])
    assert a.size == 600
    assert np.allclose(b - a, 150e-6)


def test_pair_first_ignores_wrapped_counter_beyond_max_delay():
    a, _ = pair_first([0.0], [5], [0.3], [5], max_delay=0.1)
    assert a.size == 0


@given(st.lists(st.floats(1e-6, 9e-4), min_size=1, max_size=200))
@settings(max_examples=40, deadline=None)
def test_pair_first_recovers_known_latencies(lats):
    enc_t = np.arange(len(lats)) * P
    a, b = pair_first(enc_t, np.arange(len(lats)), enc_t + np.asarray(lats), np.arange(len(lats)))
    assert np.allclose(b - a, lats)


def test_frame_loss_counts_lost_and_late_per_id():
    tx = [(i * P, 0x110, bytes([i % 256])) for i in range(100)]
    rx = [(t + 50e-6, i, d) for t, i, d in tx if d[0] not in (10, 20)]
    rx[30] = (rx[30][0] + 5e-3, rx[30][1], rx[30][2])
    out = frame_loss(tx, rx, late_after=P, names={0x110: "EncoderSample"})
    assert out["EncoderSample"] == {"sent": 100, "received": 98, "lost": 2, "late": 1, "late_in_stall": 0}


# -- CAN arithmetic, load, cyclictest parsing -------------------------------------------------------

def test_frame_bits_bounds():
    assert worst_frame_bits(8) == 135
    for i, d in load_frames(n=64):
        assert 111 <= frame_bits(i, d) <= 135
    # ID 0, no data: 34 zero bits (header and a zero CRC) stuffed to 40, + 13 unstuffed tail = 53 (by hand)
    assert frame_bits(0, b"") == 53
    assert 47 <= frame_bits(0x7FF, b"") <= worst_frame_bits(0)


def test_bus_limit_for_two_frames_per_cycle():
    assert max_rate_for_bus() == pytest.approx(3704, abs=1)  # the "about 3.7 kHz"


def test_load_rate_fills_the_share():
    frames = load_frames()
    mean_bits = np.mean([frame_bits(i, d) for i, d in frames])
    assert load_frame_rate(50, 1e6, frames) * mean_bits == pytest.approx(0.5e6)


def test_parse_cyclictest_verbose_lines():
    text = "Max CPUs = 2\n# /dev/cpu_dma_latency set to 0us\nThread 0 Interval: 1000\n       0:       0:      17\n" \
           "       0:       1:      25\n"
    assert np.allclose(parse_cyclictest(text), [17e-6, 25e-6])


# -- phase lock -----------------------------------------------------------------------------------

def test_phase_lock_moves_deadline_toward_lead_after_arrival():
    arrival = [0.0]
    lock = phase_lock(lambda: arrival[0], P, 100e-6, gain=0.5, max_step=1.0)
    assert lock(0, 300e-6) == pytest.approx(-100e-6)  # 200 us too late: half of it back
    assert lock(0, 50e-6) == pytest.approx(25e-6)
    assert lock(0, P + 100e-6) == pytest.approx(0.0, abs=1e-12)  # a whole period apart is in phase
    assert phase_lock(lambda: None, P, 100e-6)(0, 0.5) == 0.0


# -- thresholds, sweep, CLI -----------------------------------------------------------------------

def _result(p99=50.0, miss=0.0, lat=150.0, rate=1000.0):
    return {"rate_hz": rate, "loop": {"period_error_us": {"p99": p99}, "miss_rate": miss},
            "latency": {"sensor_to_command_us": {"p99": lat}}}


def test_thresholds():
    assert check_thresholds(_result(), max_p99_us=100, max_miss_rate=1e-3, max_latency_p99_us=200) == []
    fails = check_thresholds(_result(p99=150, miss=0.01, lat=250), max_p99_us=100, max_miss_rate=1e-3,
                             max_latency_p99_us=200)
    assert len(fails) == 3
    assert check_thresholds(_result(p99=math.nan), max_p99_us=100)  # no figure is not a pass


def test_sweep_picks_the_highest_rate_that_holds():
    results = [_result(rate=500), _result(rate=1000), _result(rate=2000, miss=0.05)]
    s = sweep_summary(results, {"max_miss_rate": 1e-3})
    assert s["highest_sustainable_hz"] == 1000
    loads = {r["rate_hz"]: r["bus_load_needed"] for r in s["rates"]}
    assert loads[2000] == pytest.approx(2 * loads[1000] - 0.01575, abs=1e-3)
    assert 3600 < s["bus_limit_hz"] < 3704


def test_a_rate_whose_case_crashed_does_not_hold_in_the_sweep():
    results = [_result(rate=500), {"label": "x", "rate_hz": 1000, "error": "no result (exit 1): boom"}]
    s = sweep_summary(results, {"max_miss_rate": 1e-3})
    assert s["highest_sustainable_hz"] == 500
    assert s["rates"][1]["fails"] == ["case failed: no result (exit 1): boom"]


def test_build_cases_product_and_usage_errors(capsys):
    from hil.cli.args import Parser as _Parser
    from hil.cli.bench import register as add_bench_parser

    parser = _Parser(prog="hil")
    add_bench_parser(parser.add_subparsers(dest="command", parser_class=_Parser))
    args = parser.parse_args(["bench", "--setup", "inproc,twoproc", "--scenario", "idle,cpu", "--sweep", "500,1000"])
    cases = build_cases(args)
    assert len(cases) == 8
    assert {c["rate"] for c in cases} == {500.0, 1000.0}
    with pytest.raises(SystemExit) as err:
        hil_main(["bench", "--scenario", "nonsense"])
    assert err.value.code == 2
    with pytest.raises(SystemExit) as err:
        hil_main(["bench", "--duration", "1", "--cycles", "100"])
    assert err.value.code == 2


@pytest.mark.parametrize("options", [[], ["--no-tuning"], ["--spin-us", "50", "--cpu", "1"], ["--fifo", "80"],
                                     ["--no-tuning", "--timer-slack-ns", "1"]])
def test_bench_and_run_read_the_shared_tuning_options_alike(options):
    from hil.cli.args import tuning_from_args
    from hil.cli.bench import tuning_from_args as bench_tuning
    from hil.cli.main import build_parser

    parser = build_parser()
    run = tuning_from_args(parser.parse_args(["run", "-i", "virtual", "-c", "x", *options]))
    bench = bench_tuning(parser.parse_args(["bench", *options]))
    assert bench == run.as_dict()
    expected = {"--spin-us": ("spin", 50e-6), "--cpu": ("cpus", [1]), "--fifo": ("fifo_priority", 80),
                "--timer-slack-ns": ("timer_slack_ns", 1)}
    for flag, (key, value) in expected.items():  # each option given lands in its field
        if flag in options:
            assert bench[key] == pytest.approx(value)
    base = {"spin": 0.0, "timer_slack_ns": None} if "--no-tuning" in options else {"spin": 200e-6, "timer_slack_ns": 1}
    for key, value in base.items():  # and the others keep the base tuning's
        if not any(expected[f][0] == key for f in options if f in expected):
            assert bench[key] == value


def test_the_bench_adds_its_own_gc_and_prealloc_switches_to_them():
    from hil.cli.bench import tuning_from_args as bench_tuning
    from hil.cli.main import build_parser

    t = bench_tuning(build_parser().parse_args(["bench", "--no-tuning", "--gc-freeze"]))
    assert (t["gc_freeze"], t["prealloc"], t["spin"]) == (True, False, 0.0)

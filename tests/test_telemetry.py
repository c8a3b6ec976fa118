"""Telemetry: a bounded window, statistics over the whole run, and a file streamed as the run goes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import params
from hil.app.outcome import settle_time
from hil.app.sim import SimConfig, run_sim
from hil.control.angles import wrap_angle
from hil.control.controller import Mode
from hil.node.telemetry import COLUMNS, FLUSH_PERIOD_S, LogHistogram, Telemetry, read_csv

from .conftest import cached_design
from .test_inputs import HIL, REPO, run

P = params.load("default")


def _row(t: float, theta: float = 0.0, age: float = 1e-4, sample: int = 0) -> tuple:
    """A telemetry row at ``t`` [s] with the estimate's angle ``theta`` [rad] (the rest plausible)."""
    return (t, int(Mode.BALANCING), theta, 0.0, theta, 0.0, 0.0, 0.0, 1.0, 1.0, sample, age, 1e-5, 2e-5, 1e-5, 1e-5)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(1e-7, 1.0), min_size=1, max_size=400), st.sampled_from([50, 90, 99, 99.9]))
def test_the_histogram_percentile_is_within_two_percent_of_a_sample_value_at_that_rank(values, q):
    h = LogHistogram()
    for v in values:
        h.add(v)
    v = np.sort(values)
    rank = max(1, math.ceil(q / 100 * len(v)))
    assert abs(h.percentile(q) - v[rank - 1]) <= 0.02 * v[rank - 1]
    assert h.max == v[-1] and h.min == v[0]


def test_the_histogram_takes_zero_negative_and_nan_without_failing():
    h = LogHistogram()
    for v in (0.0, -1e-5, math.nan, 1e-3):
        h.add(v)
    assert h.n == 3 and h.min == -1e-5 and h.percentile(99.9) == 1e-3
    assert math.isnan(LogHistogram().percentile(50))


def test_the_window_is_bounded_and_the_statistics_cover_every_row():
    tel = Telemetry(window=100)
    for k in range(10_000):
        tel.append(_row(k * 1e-3, theta=0.5 if k == 20 else 0.0))
    tel.close()
    assert len(tel.rows) == 100 and tel.count == 10_000 and tel.stats.rows == 10_000
    assert tel.stats.max_abs_theta == 0.5  # row 20 left the window long ago; the statistics kept it
    assert tel.stats.settle_time() == 21e-3
    assert tel.array()["t"][0] == 9.9


def test_a_whole_run_summary_equals_the_figures_computed_from_every_row():
    res = run_sim(P, cached_design("default"), SimConfig(duration=4.0, theta0=0.2))
    tel, s = res.node.telemetry.array(), res.summary
    assert tel["t"].size == res.timing.cycles == 4000  # 4 s fit in the window: every row is there
    theta = np.array([wrap_angle(v) for v in tel["theta_true"]])
    assert s["settle_time_s"] == settle_time(tel["t"] - tel["t"][0], theta)
    assert s["max_abs_theta_rad"] == np.max(np.abs(theta)) and s["max_abs_x_m"] == np.max(np.abs(tel["x_true"]))
    assert s["final_theta_rad"] == theta[-1] and s["max_abs_voltage_v"] == np.max(np.abs(tel["voltage"]))
    bal = tel["mode"] == int(Mode.BALANCING)
    rms = np.sqrt(np.mean((tel["x_est"][bal] - tel["x_true"][bal]) ** 2))
    assert math.isclose(s["estimate_rms_error"]["x"], rms, rel_tol=1e-9)
    compute = (tel["t_read"] + tel["t_estimate"] + tel["t_control"] + tel["t_write"]) * 1e6
    assert abs(s["compute_us"]["p50"] - np.percentile(compute, 50)) < 0.05 * np.percentile(compute, 50)
    assert s["compute_us"]["max"] == np.max(compute)


def test_the_file_is_flushed_each_second_of_the_run_before_it_ends(tmp_path):
    path = tmp_path / "t.csv"
    tel = Telemetry.open(path, period=1e-3)
    for k in range(2500):
        tel.append(_row(k * 1e-3))
    on_disk = read_csv(path)  # the run has not ended: the file holds what a crash would leave
    assert on_disk["t"][-1] >= 2.5 - 1e-3 - FLUSH_PERIOD_S - 1e-9
    tel.close()
    assert read_csv(path)["t"].size == 2500 and list(read_csv(path)) == list(COLUMNS)


def test_a_streamed_sim_file_holds_every_cycle_with_the_truth_and_hil_plot_draws_it(tmp_path):
    path = tmp_path / "run.csv"
    res = run_sim(P, cached_design("default"), SimConfig(duration=2.0, telemetry=str(path), window_s=0.5))
    data = read_csv(path)
    assert data["t"].size == res.timing.cycles == 2000 and len(res.node.telemetry.rows) == 500
    assert np.allclose(data["theta_true"][-500:], res.node.telemetry.array()["theta_true"], rtol=1e-8, atol=1e-12)
    png = tmp_path / "run.png"
    out = run((*HIL, "plot", str(path), "-o", str(png)), REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert png.stat().st_size > 10_000


def test_a_swing_up_is_logged_with_the_observers_full_circle_estimate_and_plotted_with_its_energy(tmp_path):
    """While swinging, the logged estimate is the one the energy law acts on (theta over the full circle, pi
    hanging); the plot shades the phases and adds the energy over 2 m g l (-1 hanging, 0 upright)."""
    import struct

    from hil.app.plot import energy_fraction, phase_spans, plot_run

    res = run_sim(P, cached_design("default"), SimConfig(duration=6.0, theta0=math.pi + 1e-3, swing_up=True))
    a = res.node.telemetry.array()
    swinging = (a["mode"] == int(Mode.SWING_UP)) & (a["t"] > a["t"][0] + 0.1)
    assert swinging.sum() > 1000
    err = np.remainder(a["theta_est"] - a["theta_true"] + np.pi, 2 * np.pi) - np.pi
    assert np.max(np.abs(err[swinging])) < 0.05
    rate_rms = np.sqrt(np.mean((a["theta_dot_est"] - a["theta_dot_true"])[swinging] ** 2))
    assert rate_rms < 0.1 * np.max(np.abs(a["theta_dot_true"][swinging]))  # the observer's lag, not a restart
    assert abs(a["theta_est"][swinging][0] - math.pi) < 0.1  # hanging: pi, not a wrapped -pi..pi
    e = energy_fraction(P.cartpole, a["theta_true"], a["theta_dot_true"])
    assert abs(e[0] + 1.0) < 0.01 and abs(e[-1]) < 0.01
    (s0, s1), = phase_spans(a["t"], a["mode"], Mode.SWING_UP)
    (b0, b1), = phase_spans(a["t"], a["mode"], Mode.BALANCING)
    assert s0 < s1 < b0 < b1 == a["t"][-1]
    assert res.summary["swing_up"]["balance_start_s"] == pytest.approx(b0 - a["t"][0] + P.control.rate ** -1, abs=0.01)
    png = tmp_path / "swing.png"
    plot_run(a, png, cartpole=P.cartpole)
    plain = tmp_path / "plain.png"
    plot_run(a, plain)
    height = [struct.unpack(">II", p.read_bytes()[16:24])[1] for p in (png, plain)]
    assert height[0] > height[1]  # the energy panel is there only with the rig's parameters


@settings(max_examples=200, deadline=None)
@given(theta=st.floats(-1e4, 1e4), est=st.floats(-10.0, 10.0))
def test_the_statistics_judge_the_true_angle_wrapped_as_wrap_angle_wraps_it(theta, est):
    """The row's true angle is wrapped to the nearest upright (whole turns of a swing-up do not count), the
    same number wrap_angle gives; the estimate's error while balancing counts no whole turns either."""
    tel = Telemetry(truth=True)
    tel.append((0.0, int(Mode.BALANCING), 0.0, 0.0, est, 0.0, 0.0, 0.0, 1.0, 1.0, 0, 1e-4, 1e-5, 1e-5, 1e-5, 1e-5))
    tel.add_truth((theta, 0.0, 0.0, 0.0), 1.0)
    tel.close()
    st_ = tel.stats
    assert st_.final_theta == wrap_angle(theta) and st_.max_abs_theta == abs(wrap_angle(theta))
    assert math.isclose(st_.estimate_rms_error()["theta"], abs(math.remainder(est - theta, 2.0 * math.pi)),
                        rel_tol=1e-12, abs_tol=1e-12)

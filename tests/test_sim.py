"""The whole loop in one process on python-can's virtual bus: caught, balanced, deterministic, robust."""

from __future__ import annotations

import math
import random
import sys

import can
import numpy as np
import pytest

from hil import params
from hil.app.sim import SimConfig, run_sim
from hil.control.controller import Mode
from hil.control.design import make_design
from hil.protocol import EncoderSample, MotorCommand, default_codec

from .conftest import cached_design, vm_rig

P = params.load("default")


@pytest.mark.parametrize("rate", [1000.0, 200.0])
def test_catches_and_balances_from_0_2_rad_in_lockstep(rate):
    res = run_sim(P, cached_design("default", rate=rate), SimConfig(duration=5.0, theta0=0.2, rate=rate))
    s = res.summary
    assert s["balanced"], s["reason"]
    assert s["settle_time_s"] is not None and s["settle_time_s"] < 3.0
    assert s["max_abs_x_m"] < P.track.length / 2 - 0.05 and s["end_stop_impacts"] == 0
    assert s["max_abs_voltage_v"] <= P.driver.v_limit
    assert abs(s["final_theta_rad"]) < math.radians(0.5) and abs(s["final_x_m"]) < 0.02
    assert s["cycles"] == int(5.0 * rate)
    # the estimate tracks the truth: RMS within a few encoder counts while balancing
    err = s["estimate_rms_error"]
    assert err["theta"] < 5 * P.encoders.pend_rad_per_count
    assert err["x"] < 50 * P.encoders.cart_m_per_count


def test_every_frame_is_accounted_for():
    res = run_sim(P, cached_design("default"), SimConfig(duration=2.0))
    f = res.summary["frames"]
    rig_sent, ctl_rx = f["rig"]["sent"], f["controller"]["received"]
    assert ctl_rx["EncoderSample"] == rig_sent["EncoderSample"] == 2000
    assert ctl_rx["DriverStatus"] == rig_sent["DriverStatus"]
    assert f["rig"]["received"]["ok"] == f["controller"]["sent"]["MotorCommand"]
    assert f["controller"]["dropped"] == {} and f["rig"]["dropped"] == {}
    assert f["controller"]["samples_lost_by_counter"] == 0


def test_same_seed_same_trajectory():
    cfg = SimConfig(duration=1.0, theta0=0.15, seed=7, disturbance=0.3)
    a = run_sim(P, cached_design("default"), cfg).node.telemetry
    b = run_sim(P, cached_design("default"), cfg).node.telemetry
    assert a.truth == b.truth
    assert [r[:10] for r in a.rows] == [r[:10] for r in b.rows]  # everything but the compute timings
    c = run_sim(P, cached_design("default"), SimConfig(duration=1.0, theta0=0.15, seed=8, disturbance=0.3))
    assert c.node.telemetry.truth != a.truth


def test_a_pendulum_too_far_out_is_never_caught_and_the_motor_stays_off():
    res = run_sim(P, cached_design("default"), SimConfig(duration=1.0, theta0=0.5))
    assert not res.summary["balanced"]
    tel = res.node.telemetry.array()
    assert np.all(tel["voltage"] == 0.0) and np.all(tel["enable"] == 0.0)


def test_a_fall_ends_in_a_safe_stop_with_the_motor_at_zero():
    # no drive authority: the catch fails, the angle limit trips, the motor is left at 0 V
    p = params.override(P, ["driver.v_limit=0.3"])
    res = run_sim(p, cached_design("default"), SimConfig(duration=2.0, theta0=0.25))
    assert res.summary["final_mode"] == "fault" and "angle limit" in res.summary["reason"]
    tel = res.node.telemetry.array()
    after = tel["t"] >= res.node.ctl.fault_time
    assert np.all(tel["voltage"][after] == 0.0)
    assert res.rig.driver.output() == 0.0


def test_malformed_and_foreign_frames_are_counted_and_dropped_without_disturbing_the_balance():
    codec = default_codec()
    rng = random.Random(3)
    loop_ids = set(codec.ids.values())
    enc_id, good = codec.encode(EncoderSample(0, 0, 0))
    cmd_id, cmd = codec.encode(MotorCommand(1.0, True, 0))

    def inject(k: int, t: float) -> list[can.Message]:
        if k % 10:
            return []
        kind = (k // 10) % 4
        if kind == 0:  # unknown IDs, any length
            arb = rng.choice([i for i in range(0x7FF) if i not in loop_ids])
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        elif kind == 1:  # wrong length on the encoder ID
            arb, data = enc_id, good[: rng.randrange(8)]
        elif kind == 2:  # bad CRC on the command ID
            arb, data = cmd_id, bytes([cmd[0] ^ 0x55]) + cmd[1:]
        else:  # bad CRC on the encoder ID
            arb, data = enc_id, good[:7] + bytes([good[7] ^ 0x01])
        return [can.Message(arbitration_id=arb, data=data, is_extended_id=False)]

    res = run_sim(P, cached_design("default"), SimConfig(duration=3.0, inject=inject))
    s = res.summary
    assert s["balanced"], s["reason"]
    ctl_drop, rig_drop = s["frames"]["controller"]["dropped"], s["frames"]["rig"]["dropped"]
    n = 3000 // 10 // 4
    assert ctl_drop["unknown_id"] == rig_drop["unknown_id"] == pytest.approx(n, abs=1)
    assert ctl_drop["bad_length"] == rig_drop["bad_length"] == pytest.approx(n, abs=1)
    assert ctl_drop["bad_crc"] == rig_drop["bad_crc"] == pytest.approx(2 * n, abs=2)
    assert res.rig.driver.trips == 0


@pytest.mark.realtime
def test_real_time_run_keeps_the_loop_going_and_reports_its_deadline_misses():
    res = run_sim(P, cached_design("default"), SimConfig(duration=2.0, lockstep=False))
    s = res.summary
    assert s["cycles"] + s["skipped_cycles"] >= 1900  # every deadline either run or counted as skipped
    assert isinstance(s["deadline_misses"], int)
    assert res.node.ctl.balance_start is not None  # it caught the pendulum
    assert s["frames"]["controller"]["received"]["EncoderSample"] > 1000
    assert s["final_mode"] in ("stopped", "fault") and res.rig.driver.output() == 0.0
    if s["final_mode"] == "fault":  # a VM stall can starve the loop; then it must have said so
        assert "stale" in s["reason"] or "watchdog" in s["reason"]
    assert res.node.ctl.mode in (Mode.STOPPED, Mode.FAULT)


@pytest.mark.realtime
def test_the_rig_thread_gets_the_gil_handed_over_quickly_and_the_interval_is_restored():
    from hil.app.sim import RIG_THREAD_SWITCH_INTERVAL_S

    before = sys.getswitchinterval()
    seen: list[float] = []
    res = run_sim(P, cached_design("default"), SimConfig(duration=0.3, lockstep=False),
                  should_stop=lambda: bool(seen.append(sys.getswitchinterval())))
    assert res.summary["cycles"] > 0
    assert seen and all(v == pytest.approx(RIG_THREAD_SWITCH_INTERVAL_S, rel=1e-3) for v in seen)  # microseconds inside
    assert sys.getswitchinterval() == before


# -- lock-step timing (issue 9): frames cross the modelled bus unless the run asks for ideal timing ------------


def delay_bounds(bitrate: float, p: params.RigParams = P) -> tuple[float, float]:
    """The sensor-to-actuator delay on an otherwise quiet bus [us], from the arithmetic: the sample is taken one
    worst-case EncoderSample before the read, the command leaves the compute latency after it, crosses the bus in
    111-135 bit times and acts at the next PWM update."""
    lead = 135 / bitrate
    arrive_lo, arrive_hi = p.control.compute_latency + 111 / bitrate, p.control.compute_latency + 135 / bitrate
    return (lead + arrive_lo) * 1e6, (lead + arrive_hi + p.driver.update_period) * 1e6


@pytest.mark.parametrize("bitrate", [1e6, 500e3])
def test_the_sensor_to_actuator_delay_is_what_the_bus_arithmetic_says(bitrate):
    rig = params.rig_override(P, [f"bus.bitrate={bitrate!r}"])
    res = run_sim(P, cached_design("default"), SimConfig(duration=2.0, rig_params=rig))
    s = res.summary
    assert s["balanced"], s["reason"]
    lo, hi = delay_bounds(bitrate)
    d = s["sensor_to_actuator_delay_us"]
    assert lo <= d["p50"] <= hi, (lo, d, hi)
    assert d["commands"] >= 2000
    tm = s["timing_model"]
    assert tm["kind"] == "bus" and tm["bitrate_bit_s"] == bitrate
    # two frames per millisecond and the rest: about 27 % of 1 Mbit/s, twice that at 500 kbit/s
    assert 0.2 * 1e6 / bitrate < tm["bus_busy_fraction"] < 0.35 * 1e6 / bitrate


def test_ideal_timing_is_todays_zero_delay_loop():
    res = run_sim(P, cached_design("default"), SimConfig(duration=2.0, ideal_timing=True))
    s = res.summary
    assert s["timing_model"] == {"kind": "ideal"}
    assert s["sensor_to_actuator_delay_us"]["max"] == pytest.approx(0.0, abs=1e-6)
    assert s["balanced"] and s["frames"]["controller"]["received"]["EncoderSample"] == 2000


def test_timed_and_ideal_runs_catch_alike_and_the_delay_costs_little():
    ideal = run_sim(P, cached_design("default"), SimConfig(duration=4.0, ideal_timing=True)).summary
    timed = run_sim(P, cached_design("default"), SimConfig(duration=4.0)).summary
    assert ideal["balanced"] and timed["balanced"]
    assert timed["settle_time_s"] == pytest.approx(ideal["settle_time_s"], rel=0.3)
    assert timed["max_abs_x_m"] == pytest.approx(ideal["max_abs_x_m"], rel=0.3)


def test_a_loaded_slow_bus_delays_but_the_loop_still_holds():
    rig = params.rig_override(P, ["bus.bitrate=500e3", "bus.load=0.3"])
    s = run_sim(P, cached_design("default"), SimConfig(duration=3.0, rig_params=rig)).summary
    assert s["balanced"], s["reason"]
    lo, _ = delay_bounds(500e3)
    assert s["sensor_to_actuator_delay_us"]["p50"] >= lo
    assert s["timing_model"]["foreign_frames_on_wire"] > 0
    assert s["timing_model"]["bus_busy_fraction"] > 0.3 + 0.4  # the foreign share on top of ours


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_slow_loop_at_rest_is_not_called_stuck(seed):
    """At 25 Hz one period's prediction spreads the cart's innovation over ~14 counts: two samples with the
    same counts while it moved 4 is noise, not a frozen encoder (this false fault stopped the SocketCAN
    suite's controller in CI within a second of the catch)."""
    p = params.load("default", vm_rig().OVERRIDES)
    res = run_sim(p, make_design(p, rate=25.0), SimConfig(duration=20.0, theta0=0.0, x0=0.05, rate=25.0, seed=seed,
                                                         disturbance=0.002, hold="start", recover=True))
    s = res.summary
    assert s["faults"] == [] and s["balanced"], s["outcome"]
    assert s["cycles"] == 500

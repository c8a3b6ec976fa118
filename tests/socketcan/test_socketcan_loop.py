"""``firmware-sim`` and ``hil run`` as two processes on a real SocketCAN bus (issue 3).

Two scenarios run once per session (see ``conftest.py`` and ``socketcan_harness.py``):

* **rig-first**: ``firmware-sim`` (pendulum held upright, cart 5 cm off centre), then ``hil run``;
  frames injected with ``cansend`` while balancing; the controller is SIGKILLed; after the watchdog
  trip, commands with stale and jumping counters are sent with ``cansend``.
* **hil-first**: ``hil run``, then ``firmware-sim`` (pendulum 0.05 rad off upright);
  frames injected while balancing; the rig is stopped and the controller must stop on stale data.

Every assertion is on what left the processes: the ``candump -L`` capture of the bus (decoded with
the project's DBC through cantools), both processes' ``--json`` reports and their exit codes.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import fields
from importlib import resources

import cantools
import pytest
from socketcan_harness import (
    AFTER_INJECTIONS_S,
    COUNTER_BITS,
    HIL_IDS,
    IDS,
    MARKER_ID,
    RATE_HZ,
    RIG_IDS,
    RIG_STALL_GAP_S,
    STALE_TIME_S,
    UNRELATED_ID,
    WATCHDOG_S,
    Frame,
    LoopRun,
    completed,
)

from hil import params as params_mod
from hil.node.rig_io import calibrate
from hil.protocol import NodeState

pytestmark = pytest.mark.socketcan

P = params_mod.load("default")
V_LIMIT = P.driver.v_limit
# The emulated VM stalls processes now and then (100-300 ms on this project's machines): time bounds
# that a real rig would meet to the millisecond get this much slack. Correctness, not real time.
VM_SLACK_S = 0.5
RIG_FILTER_IDS = frozenset({IDS["MotorCommand"], IDS["HeartbeatHil"]})
STATUS_PERIOD_S = 0.010  # the DBC's DriverStatus cycle time


@pytest.fixture(params=["rig-first", "hil-first"])
def run(request: pytest.FixtureRequest, loop_runs: dict) -> LoopRun:
    """Each scenario in turn."""
    return completed(loop_runs[request.param])


@pytest.fixture
def rig_first(loop_runs: dict) -> LoopRun:
    """The scenario that starts the rig first and SIGKILLs the controller."""
    return completed(loop_runs["rig-first"])


@pytest.fixture
def hil_first(loop_runs: dict) -> LoopRun:
    """The scenario that starts the controller first and stops the rig."""
    return completed(loop_runs["hil-first"])


def balance_window(run: LoopRun) -> tuple[float, float]:
    """(first, last) time of the controller's ACTIVE heartbeat; between them it sent no other state."""
    hb = run.decoded("HeartbeatHil")
    active = [f.t for f, rec in hb if rec.state == NodeState.ACTIVE]
    assert active, f"the controller never reported ACTIVE ({run.describe()})"
    t0, t1 = active[0], active[-1]
    others = [(f.t - t0, rec.state.name) for f, rec in hb if t0 <= f.t <= t1 and rec.state != NodeState.ACTIVE]
    assert not others, f"the controller left ACTIVE while balancing: {others[:5]}"
    return t0, t1


def between(frames: list[tuple[Frame, object]], t0: float, t1: float) -> list[tuple[Frame, object]]:
    """The (frame, record) pairs with t0 <= t <= t1."""
    return [(f, rec) for f, rec in frames if t0 <= f.t <= t1]


def stale_sample_verdict(received: dict[str, int]) -> dict[str, int]:
    """How the controller counted the injected duplicate sample.

    Arriving within ``max_sample_gap`` (10) samples of the original, it is a late frame: one
    ``stale_sample``. When ``cansend`` in the loaded VM delivers it later than that, its counter is
    a jump: dropped, followed (one ``counter_jump``), and the next real sample, a jump back, dropped
    too (a second ``counter_jump``; the one real sample that costs is in :func:`stale_sample_cost`).
    """
    return {k: received[k] for k in ("stale_sample", "counter_jump") if k in received}


def stale_sample_cost(received: dict[str, int]) -> int:
    """Real samples the injected duplicate cost the controller (see :func:`stale_sample_verdict`)."""
    return 1 if "counter_jump" in received else 0


def end_of_balance(run: LoopRun) -> float:
    """When the scenario ended the balance: the SIGKILL of hil, or the stop of the rig."""
    return run.events["kill_hil"] if run.order == "rig-first" else run.events["stop_rig"]


# -- the loop ------------------------------------------------------------------------------------------
def test_either_process_can_be_started_first(run: LoopRun) -> None:
    """Whichever process starts first waits for the other; then they balance together."""
    first_hil, first_rig = run.first(HIL_IDS), run.first(RIG_IDS)
    if run.order == "rig-first":
        assert run.events["rig_started"] < run.events["hil_started"]
        assert first_rig.t < first_hil.t, "the rig was on the bus before the controller"
    else:
        assert run.events["hil_started"] < run.events["rig_started"]
        assert first_hil.t < first_rig.t, "the controller was on the bus before the rig"
        idle = [rec.state for f, rec in run.decoded("HeartbeatHil") if f.t < first_rig.t]
        assert idle and set(idle) == {NodeState.IDLE}, "without encoder data the controller waits in IDLE"
        cmds = [rec for f, rec in run.decoded("MotorCommand") if f.t < first_rig.t]
        assert cmds and all(not c.enable and c.voltage == 0 for c in cmds), "and commands 0 V, disabled"
    t0, _ = balance_window(run)
    assert t0 > max(first_hil.t, first_rig.t)


def test_two_processes_balance_the_pendulum_for_5_s(run: LoopRun) -> None:
    """ACTIVE for >= 5 s, driver enabled, pendulum near upright and cart on the track, by the encoder frames."""
    t0, t1 = balance_window(run)
    assert t1 - t0 >= 5.0, f"balanced only {t1 - t0:.2f} s"
    assert t1 >= end_of_balance(run) - 0.5, "the controller balanced until the scenario stopped it"
    samples = [calibrate(P.encoders, rec) for _, rec in between(run.decoded("EncoderSample"), t0 + 2.0, t1)]
    # The simulated rig's clock pauses through host stalls (firmware_sim.rig.StallCompensatedClock), so in
    # the emulated VM it sends fewer samples per wall-clock second than its rate; far fewer is starvation.
    assert len(samples) >= 0.4 * RATE_HZ * (t1 - t0 - 2.0), f"only {len(samples)} samples in {t1 - t0 - 2:.1f} s"
    worst_theta = max(abs(th) for th, _ in samples)
    worst_x = max(abs(x) for _, x in samples)
    assert worst_theta < 0.05, f"|theta| up to {worst_theta:.3f} rad after the catch"
    assert worst_x < 0.15, f"|x| up to {worst_x:.3f} m"
    cmds = [rec for _, rec in between(run.decoded("MotorCommand"), t0 + 0.1, t1)]
    assert cmds and all(c.enable for c in cmds), "every command while balancing enables the driver"
    assert max(abs(c.voltage) for c in cmds) > 0.05, "the controller acts"
    assert max(abs(c.voltage) for c in cmds) <= V_LIMIT
    status = [rec for _, rec in between(run.decoded("DriverStatus"), t0 + 0.2, t1)]
    assert status and all(s.enabled and not s.watchdog_tripped and not s.fault_latched for s in status)
    assert all(not s.end_stop_neg and not s.end_stop_pos for s in status)
    last_second = [calibrate(P.encoders, rec) for _, rec in between(run.decoded("EncoderSample"), t1 - 1.0, t1)]
    if run.order == "rig-first":  # started 5 cm off centre: the controller keeps the cart near the centre
        assert max(abs(x) for _, x in last_second) < 0.04
    else:  # started 0.05 rad off upright
        assert max(abs(th) for th, _ in last_second) < 0.03
    assert run.rig_json is not None and run.rig_json["end_stop_impacts"] == 0


# -- the frames on the wire -----------------------------------------------------------------------------
def test_candump_records_the_loop_and_the_dbc_decodes_the_capture(run: LoopRun) -> None:
    """Only the DBC's six IDs, each with its DBC length; cantools decodes every frame as the codec does."""
    db = cantools.database.load_string(
        resources.files("hil.protocol").joinpath("pendulum.dbc").read_text(encoding="utf-8"), database_format="dbc")
    assert run.capture and run.capture[0].id == MARKER_ID, "candump recorded from before either process started"
    assert not run.capture_other_lines, f"candump reported: {run.capture_other_lines[:3]}"
    loop = run.loop_frames
    assert {f.id for f in loop} == set(IDS.values())
    for f in loop:
        msg = db.get_message_by_frame_id(f.id)
        assert len(f.data) == msg.length, f"{f.kind} with {len(f.data)} bytes"
        signals = db.decode_message(f.id, f.data, decode_choices=False)
        rec = f.record()  # the project's codec: the CRC must be right too
        for fld in fields(rec):
            if fld.name == "node":
                continue
            name = "".join(part.capitalize() for part in fld.name.split("_"))
            assert signals[name] == pytest.approx(float(getattr(rec, fld.name)), abs=1e-9), (f.kind, name)
    _, found = run.split_capture()
    assert len(found) == len(run.injected), "candump recorded every frame sent with cansend"


def test_rolling_counters_advance_by_one_with_no_frame_lost(run: LoopRun) -> None:
    """Per stream, every counter is the previous one plus one (mod 2^bits): nothing lost or repeated."""
    for kind, bits in COUNTER_BITS.items():
        counters = [rec.counter for _, rec in run.decoded(kind)]
        assert len(counters) > 10, kind
        steps = {(b - a) % (1 << bits) for a, b in itertools.pairwise(counters)}
        assert steps == {1}, f"{kind}: counter steps {sorted(steps)}"


def test_kernel_filters_deliver_each_process_only_its_ids(run: LoopRun) -> None:
    """The rig takes only the command and the controller's heartbeat; the controller only the rig's frames
    and its own command ID; the frame on an unrelated ID reaches neither."""
    assert any(f.id == UNRELATED_ID for f in run.injected)
    rig = run.rig_json
    assert rig is not None
    assert "unknown_id" not in rig["received"]
    assert not rig["io"].get("rx_filtered"), "the kernel filtered: nothing left to filter in software"
    if run.order == "rig-first":  # the rig listened from before the controller started to after it died
        expected = sum(1 for f in run.capture if f.id in RIG_FILTER_IDS)
        assert rig["io"]["rx"] == expected == sum(rig["received"].values())
    else:  # the controller listened from before the rig started to after it stopped
        frames = run.hil_json["frames"]
        assert "unknown_id" not in frames["received"] and not frames["io"].get("rx_filtered")
        theirs = sum(1 for f in run.capture if f.id in RIG_IDS)
        injected_cmds = sum(1 for f in run.injected if f.id == IDS["MotorCommand"])
        assert frames["io"]["rx"] == theirs + injected_cmds == sum(frames["received"].values())
        assert set(rig["received"]) <= {"ok", "ignored", "bad_crc"}, "no encoder or driver frame reached the rig"


def test_frames_are_counted_on_both_sides_and_none_is_unexplained(run: LoopRun) -> None:
    """The capture, the rig's and the controller's counts agree frame for frame."""
    rig = run.rig_json
    assert rig is not None and run.rig_rc == 0
    for kind in ("EncoderSample", "DriverStatus", "HeartbeatEncoder", "HeartbeatDriver"):
        assert rig["sent"].get(kind) == len(run.frames_of(kind)), f"rig sent {kind}"
    assert rig["io"]["tx"] == sum(rig["sent"].values()) and not rig["io"].get("tx_error")
    assert rig["driver"]["accepted"] == rig["received"]["ok"]
    commands, hil_beats = run.frames_of("MotorCommand"), run.frames_of("HeartbeatHil")
    if run.order == "rig-first":  # the rig heard all the controller sent, and the cansend commands
        assert rig["received"] == {"ok": len(commands) + 1, "ignored": len(hil_beats), "bad_length": 1,
                                   "bad_crc": 1, "bad_counter_repeat": 1, "bad_counter_jump": 1}
        assert rig["driver"]["rejected"] == 4
        return
    hil = run.hil_json
    assert hil is not None
    frames = hil["frames"]
    assert frames["sent"] == {"MotorCommand": len(commands), "HeartbeatHil": len(hil_beats)}
    assert frames["io"]["tx"] == len(commands) + len(hil_beats) and not frames["io"].get("tx_error")
    assert frames["received"] == {
        "EncoderSample": rig["sent"]["EncoderSample"] - stale_sample_cost(frames["received"]),
        "DriverStatus": rig["sent"]["DriverStatus"],
        "Heartbeat_encoder": rig["sent"]["HeartbeatEncoder"], "Heartbeat_driver": rig["sent"]["HeartbeatDriver"],
        "bad_length": 1, "bad_crc": 2, **stale_sample_verdict(frames["received"])}
    assert frames["samples_lost_by_counter"] == 0
    # the rig heard the controller from its start until it was stopped
    rig_times = [f.t for f in run.loop_frames if f.id in RIG_IDS]
    heard = sum(1 for f in commands + hil_beats if rig_times[0] + 0.05 <= f.t <= rig_times[-1] - 0.05)
    could = sum(1 for f in commands + hil_beats if run.events["rig_started"] <= f.t <= rig_times[-1] + 0.05)
    got = rig["received"]["ok"] + rig["received"]["ignored"]
    assert heard <= got <= could, f"rig received {got}, between {heard} and {could} expected"


def test_injected_frames_are_counted_and_dropped_without_disturbing_the_balance(run: LoopRun) -> None:
    """Wrong length, bad CRC, stale counter: counted by the receiver, dropped, balance goes on."""
    t0, t1 = balance_window(run)
    during = [f for f in run.injected if t0 < f.t < t1]
    assert len(during) >= 3, "the injections happened while balancing"
    assert t1 - max(f.t for f in during) >= AFTER_INJECTIONS_S - 0.5, "and the controller balanced on for seconds"
    rejected = [(f.t, rec.rejected_count) for f, rec in run.decoded("DriverStatus") if t0 <= f.t <= t1]
    assert rejected[0][1] == 0
    expected_rejections = 2 if run.order == "rig-first" else 1
    assert rejected[-1][1] == expected_rejections, "the driver counts the rejected command frames"
    assert run.rig_json["received"]["bad_crc"] == 1
    if run.order == "rig-first":
        assert run.rig_json["received"]["bad_length"] == 1
    else:
        received = run.hil_json["frames"]["received"]
        assert (received["bad_length"], received["bad_crc"]) == (1, 2)
        assert stale_sample_verdict(received) in ({"stale_sample": 1}, {"counter_jump": 2})
        assert "foreign_command" not in received
        assert "stale" in run.hil_json["reason"], "it stopped only when the rig stopped"


# -- stopping either process ----------------------------------------------------------------------------
def test_killing_the_controller_trips_the_rig_watchdog_to_zero_volts(rig_first: LoopRun) -> None:
    """SIGKILL hil while balancing: within the watchdog time the driver applies 0 V and says why."""
    run = rig_first
    t_kill = run.events["kill_hil"]
    commands = run.decoded("MotorCommand")
    last_cmd, last = commands[-1]
    assert last.enable, "the controller died balancing: no safe-stop command"
    assert last_cmd.t <= t_kill + VM_SLACK_S
    assert not [f for f in run.loop_frames if f.id in HIL_IDS and f.t > t_kill + VM_SLACK_S]
    status = [(f, rec) for f, rec in run.decoded("DriverStatus") if f.t > last_cmd.t]
    rearmed_at = run.events["inject_rearm_command"]
    trip_f, trip = next((f, rec) for f, rec in status if rec.watchdog_tripped)
    before = [rec for f, rec in status if f.t < trip_f.t]
    assert before and all(s.enabled for s in before), "the driver held the last command until the watchdog"
    assert trip.applied_voltage == 0.0 and not trip.enabled
    # The rig's clock is wall time less the host pauses it sat out (the part of each over --stall-gap, 50 ms):
    # never ahead of the wall clock. So the trip comes at least WATCHDOG_S of wall time after the last
    # command (it did not fire early); and the wall time less the most the rig's clock can have skipped in
    # the gaps between its status frames is at most a few periods over WATCHDOG_S (it did not fire late).
    # Its status frames come one per 10 ms of rig time (fewer where a pause made the node skip periods
    # rather than burst), so there are never more than WATCHDOG_S of them.
    delay = trip_f.t - last_cmd.t
    assert delay >= WATCHDOG_S - STATUS_PERIOD_S, f"the watchdog tripped {delay:.3f} s after the last command"
    times = [last_cmd.t] + [f.t for f, _ in status if f.t <= trip_f.t]
    paused = sum(max(0.0, b - a - RIG_STALL_GAP_S) for a, b in itertools.pairwise(times))
    assert delay - paused <= WATCHDOG_S + 3 * STATUS_PERIOD_S, \
        f"tripped {delay * 1e3:.0f} ms after the last command, of which the rig sat out at most {paused * 1e3:.0f}"
    expected = WATCHDOG_S / STATUS_PERIOD_S
    assert len(before) <= expected + 2, f"trip after {len(before)} status periods, {expected:g} expected"
    gap = trip_f.t - last_cmd.t
    assert WATCHDOG_S - 0.005 <= gap <= 10 * WATCHDOG_S, f"trip {gap * 1e3:.0f} ms after the last command"
    tripped = [rec for f, rec in status if trip_f.t <= f.t < rearmed_at]
    assert len(tripped) >= 10 and all(s.applied_voltage == 0 and not s.enabled and s.watchdog_tripped
                                      for s in tripped), "0 V, disabled, WatchdogTripped until re-armed"
    beats = [rec.state for f, rec in run.decoded("HeartbeatDriver") if trip_f.t + 0.15 < f.t < rearmed_at]
    assert beats and set(beats) == {NodeState.IDLE}
    assert run.rig_json["driver"]["watchdog_trips"] == 1 and not run.rig_json["driver"]["enabled"]
    assert run.hil_rc == -9 and run.hil_json is None


def test_driver_applies_the_counter_rules_to_cansend_commands(rig_first: LoopRun) -> None:
    """After the trip: a valid Enable=0 re-arms; the same frame again (stale counter) and a counter jump
    are rejected, each counted in DriverStatus.RejectedCount."""
    run = rig_first
    ev = run.events
    status = [(f.t, rec) for f, rec in run.decoded("DriverStatus") if f.t > ev["watchdog_tripped"]]
    rearmed = next(t for t, rec in status if not rec.watchdog_tripped)
    assert rearmed > ev["inject_rearm_command"], "the re-arm came from the cansend frame"
    assert all(not rec.enabled and rec.applied_voltage == 0 for _, rec in status), "and Enable=0 keeps 0 V"
    assert all(not rec.watchdog_tripped for t, rec in status if t >= rearmed)
    counts = [rec.rejected_count for _, rec in status]
    assert counts == sorted(counts) and counts[0] == 2 and counts[-1] == 4
    first_at = {n: next(t for t, rec in status if rec.rejected_count == n) for n in (3, 4)}
    assert ev["inject_repeated_command"] < first_at[3] < ev["inject_jumped_command"] < first_at[4]
    received = run.rig_json["received"]
    assert (received["bad_counter_repeat"], received["bad_counter_jump"]) == (1, 1)


def test_stopping_the_rig_stops_the_controller_on_stale_encoder_data(hil_first: LoopRun) -> None:
    """The rig goes silent: the controller faults on stale data, commands 0 V disabled and exits non-zero."""
    run = hil_first
    assert run.rig_rc == 0 and run.rig_json["stopped_by"] == "SIGTERM"
    assert run.hil_rc == 1, f"hil exited {run.hil_rc}"
    report = run.hil_json
    assert report is not None, f"no JSON from hil: {run.hil_stdout[-500:]!r}"
    assert report["final_mode"] == "fault" and not report["balanced"]
    assert report["reason"].startswith("encoder data stale"), report["reason"]
    samples = run.decoded("EncoderSample")
    last_sample = samples[-1][0].t
    commands = run.decoded("MotorCommand")
    after = [(f, rec) for f, rec in commands if f.t > last_sample]
    first_off = next(f for f, rec in after if not rec.enable)
    # Stale means no *accepted* sample for the stale time: the clock runs from the last sample the
    # controller took (its commands' SampleRef), which is the last on the bus unless the innovation
    # gate refused the final ones (a CI run had the last two refused: the stop came 439 ms after the
    # last sample on the bus and 515 ms after the last one taken).
    ref = next(rec.sample_ref for f, rec in reversed(commands) if f.t < first_off.t)
    taken = max(f.t for f, rec in samples if rec.counter == ref and f.t < first_off.t)
    waited = first_off.t - taken
    assert waited >= STALE_TIME_S - 0.005, f"stopped {waited * 1e3:.0f} ms after the last sample it took"
    delay = first_off.t - last_sample
    assert delay <= STALE_TIME_S + 5.0 / RATE_HZ + VM_SLACK_S, f"stopped {delay * 1e3:.0f} ms after the last sample"
    assert all(not rec.enable and rec.voltage == 0 for f, rec in after if f.t >= first_off.t)
    assert len([1 for f, rec in after if f.t >= first_off.t]) >= 3, "the safe stop repeats 0 V"
    assert run.decoded("HeartbeatHil")[-1][1].state == NodeState.FAULT
    assert run.loop_frames[-1].id in HIL_IDS, "nothing from the rig after it stopped"
    assert math.isfinite(report["final_theta_rad"])

"""Faults: every row of ``hil faults`` in lock-step, each fault's effect on frames alone, and stop signals.

A row that must stay balanced ends balanced. A row that must stop ends in a safe stop that comes within
``STOP_WITHIN_S`` of the fault's start, before the pendulum passed the angle limit or the cart hit an end
stop, and with the motor at 0 V within the driver's watchdog of the stop (the command that says so
cannot reach a rig that is off the bus; the watchdog then cuts the motor). The records are complete and
every injected frame is counted where the receiver drops it.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import signal
import subprocess
import sys
import time
from collections import Counter, deque
from pathlib import Path
from typing import Any

import can
import pytest

from firmware_sim.driver import MotorDriver
from firmware_sim.faults import FAULTS, Fault, FaultyIO, load_faults, parse_fault
from hil import params
from hil.errors import ParamsError
from hil.protocol import EncoderSample, Heartbeat, MotorCommand, NodeState, default_codec
from hil.suites.faults import FAULT_AT, SCENARIOS, Scenario, run_scenario

from .conftest import cached_design

P = params.load("default")
CODEC = default_codec()
ENC_ID = CODEC.frame_id("EncoderSample")
PERIOD = 1.0 / P.encoders.rate  # s: one encoder period = one control cycle at 1 kHz
REPO = Path(__file__).resolve().parents[1]

# A pendulum left alone near upright leaves the angle limit after theta(t) = theta0 cosh(w t), w = sqrt(m g l /
# (J + m l^2)) = 5.1 rad/s here: from the 0.5 deg settle band to theta_max = 0.6 rad that is acosh(69) / w = 0.96 s,
# and a controller driving the cart on a wrong estimate makes it sooner (0.7 s with a stuck encoder). A safe
# stop must come well inside that.
STOP_WITHIN_S = 0.6
ZERO_V_AFTER_STOP_S = P.driver.watchdog + 2 * PERIOD  # the watchdog, plus one tick to see it and one to act

@functools.cache
def row(label: str) -> dict[str, Any]:
    """The ``hil faults`` row of a scenario (seed 1, as the table in docs/faults.md)."""
    sc = next(s for s in SCENARIOS if s.label == label)
    return run_scenario(P, cached_design("default"), sc, seed=1)


def scenarios(expect: str | None = None) -> list[Any]:
    """SCENARIOS as pytest params (ids are the labels), those that must end ``expect`` (all when None)."""
    out = []
    for sc in SCENARIOS:
        if expect is not None and sc.expect != expect:
            continue
        out.append(pytest.param(sc, id=sc.label))
    return out


# -- every row of the table -------------------------------------------------------------------------------
@pytest.mark.parametrize("sc", scenarios("balanced"))
def test_a_fault_the_loop_must_ride_through_leaves_it_balanced(sc: Scenario):
    r = row(sc.label)
    assert r["outcome"] == "balanced" and r["ok"]
    assert r["stop_after_ms"] is None and r["end_stop_impacts"] == 0


@pytest.mark.parametrize("sc", scenarios("stop"))
def test_a_fault_the_loop_cannot_ride_through_ends_in_a_timely_safe_stop_at_0_volts(sc: Scenario):
    r = row(sc.label)
    assert r["outcome"].startswith("safe stop: "), r["outcome"]
    assert 0.0 <= r["stop_after_ms"] <= STOP_WITHIN_S * 1e3
    assert r["zero_volts_after_ms"] is not None  # and it stays at 0 V to the end of the run
    assert r["zero_volts_after_ms"] - r["stop_after_ms"] <= ZERO_V_AFTER_STOP_S * 1e3 + 1e-6
    assert r["max_abs_theta_before_stop_rad"] < P.limits.theta_max
    assert r["end_stop_impacts"] == 0


@pytest.mark.parametrize("name, words", [("stuck-encoder", "stuck"), ("driver-fault", "driver"),
                                         ("bus-off", "stale"), ("bus-errors", "bus errors"),
                                         ("foreign-command", "foreign node")])
def test_a_safe_stop_names_its_cause(name: str, words: str):
    sc = next(s for s in SCENARIOS if s.specs and s.specs[0].startswith(name + ":"))
    assert words in row(sc.label)["outcome"]


@pytest.mark.parametrize("sc", scenarios())
def test_the_records_of_every_run_are_complete(sc: Scenario):
    r = row(sc.label)
    assert r["frames_in_trace"] == r["frames_on_bus"] > 0
    assert r["telemetry_rows"] == r["cycles"] == round(sc.duration * P.control.rate)


@pytest.mark.parametrize("label, injected, dropped", [
    ("5 % corrupted, CRC broken", "corrupted_encoder_crc_broken", "bad_crc"),
    ("babbling node on ID 0x001, 4 frames per ms", "babble_frames", "unknown_id"),
    ("foreign node on the motor command ID", "foreign_commands", "foreign_command"),
    ("error frames on the bus", "error_frames", "error_frame"),
    ("30 % of encoder frames duplicated", "duplicated_encoder", "stale_sample"),
    ("20 % of encoder frames reordered", "reordered_encoder", "stale_sample"),
])
def test_every_injected_frame_is_dropped_by_the_controller_under_its_reason(label: str, injected: str, dropped: str):
    r = row(label)
    assert r["injected"][injected] > 0
    assert r["controller_dropped"] == {dropped: r["injected"][injected]}


@pytest.mark.parametrize("label", ["10 % random encoder frame loss", "encoder frames lost in bursts of 5 (2 %)",
                                   "5 % corrupted, CRC broken"])
def test_every_encoder_frame_that_never_arrived_intact_is_a_sample_lost_by_counter(label: str):
    r = row(label)
    lost = r["injected"].get("dropped_encoder", 0) + r["injected"].get("corrupted_encoder_crc_broken", 0)
    assert r["samples_lost"] == lost > 0


def test_corrupted_frames_whose_crc_holds_are_caught_only_by_counter_and_plausibility():
    r = row("5 % corrupted, CRC recomputed")
    caught = sum(r["controller_dropped"].values())
    assert set(r["controller_dropped"]) <= {"counter_jump", "stale_sample", "implausible", "innovation_gate"}
    # each dropped sample was a corrupted one (flips in the low count bits pass as plausible)
    assert 0 < caught <= r["injected"]["corrupted_encoder_crc_kept"]


def test_one_glitched_sample_is_gated_and_nothing_else_is_dropped():
    r = row("encoder glitch: +400 counts for one sample")
    assert r["injected"] == {"glitched_encoder": 1}
    assert sum(r["controller_dropped"].values()) == 1


def test_a_rig_off_the_bus_sends_and_takes_nothing_for_its_half_second():
    r = row("rig off the bus for 0.5 s")
    # 0.5 s of encoder samples (1 kHz), driver status (100 Hz) and two heartbeats (10 Hz each)
    assert r["injected"]["bus_off_lost_tx"] == round(0.5 * (1000 + 100 + 10 + 10))
    assert r["injected"]["bus_off_lost_rx"] >= round(0.5 * 1000)  # at least the controller's commands


def test_without_a_fault_nothing_is_injected_or_dropped_and_the_rig_never_drops():
    assert row("no fault")["injected"] == {} and row("no fault")["controller_dropped"] == {}
    assert all(row(sc.label)["rig_dropped"] == {} for sc in SCENARIOS)


# -- each fault on its own, on the frames ------------------------------------------------------------------
class WireLog:
    """A FrameIO look-alike: records what reaches the wire (time, frame); ``inbox`` is what the rig receives."""

    def __init__(self, clock: list[float]) -> None:
        self.clock = clock
        self.sent: list[tuple[float, can.Message]] = []
        self.inbox: deque[can.Message] = deque()
        self.stats: Counter[str] = Counter()
        self.last_error: str | None = None

    def send(self, arbitration_id: int, data: bytes) -> bool:
        self.sent.append((self.clock[0], can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)))
        return True

    def send_message(self, msg: can.Message) -> bool:
        self.sent.append((self.clock[0], msg))
        return True

    def recv(self, timeout: float = 0.0) -> can.Message | None:
        return self.inbox.popleft() if self.inbox else None

    def state(self) -> str:
        return "active"

    def shutdown(self) -> None:
        pass


def sample(k: int) -> EncoderSample:
    """The k-th encoder sample of a test stream: recognisable counts, the 8-bit counter k."""
    return EncoderSample(cart_count=10 * k, pend_count=-3 * k, counter=k % 256)


def stream(specs: list[str], n: int, *, seed: int = 0) -> tuple[WireLog, FaultyIO]:
    """n encoder periods through a FaultyIO: each sends sample k, then runs the period's faults (as Rig.tick)."""
    clock = [0.0]
    wire = WireLog(clock)
    fio = FaultyIO(wire, [parse_fault(s) for s in specs], now=lambda: clock[0], seed=seed, codec=CODEC,
                   encoder_period=PERIOD)
    for k in range(n):
        clock[0] = k * PERIOD
        fio.send(*CODEC.encode(sample(k)))
        fio.on_period()
    return wire, fio


def encoder_frames(wire: WireLog) -> list[tuple[float, EncoderSample | None, str]]:
    """(time on the wire [s], decoded sample or None, classify reason) of every encoder frame sent."""
    out = []
    for t, msg in wire.sent:
        if msg.arbitration_id == ENC_ID and not msg.is_error_frame:
            rec, reason = CODEC.classify(msg)
            out.append((t, rec, reason))
    return out


def test_every_fault_of_the_catalogue_is_described_and_parses_with_its_defaults():
    for name, (defaults, text) in FAULTS.items():
        f = parse_fault(name)
        assert text and f.params == {} and (f.start, f.duration) == (0.0, math.inf)  # from the start, for good
        for key, value in defaults.items():  # each default is itself a value the spec parser accepts
            assert parse_fault(f"{name}:{key}={value}").get(key) == value


def test_drop_loses_the_requested_fraction_of_encoder_frames_within_binomial_bounds():
    n, rate = 20000, 0.1
    wire, fio = stream([f"drop-encoder:rate={rate}"], n)
    lost = n - len(encoder_frames(wire))
    assert lost == fio.injected["dropped_encoder"]
    assert abs(lost - n * rate) <= 4 * math.sqrt(n * rate * (1 - rate))  # 4 sigma


def test_drop_in_bursts_loses_runs_of_burst_frames():
    wire, fio = stream(["drop-encoder:rate=0.01,burst=5"], 20000)
    counters = [rec.counter for _, rec, _ in encoder_frames(wire)]
    gaps = [(b - a) % 256 - 1 for a, b in itertools.pairwise(counters) if (b - a) % 256 != 1]
    assert gaps and all(g % 5 == 0 for g in gaps)
    assert sum(gaps) == fio.injected["dropped_encoder"]


def test_drop_touches_only_encoder_frames():
    clock = [0.0]
    wire = WireLog(clock)
    fio = FaultyIO(wire, [parse_fault("drop-encoder:rate=1")], now=lambda: clock[0], codec=CODEC)
    fio.send(*CODEC.encode(Heartbeat("encoder", NodeState.ACTIVE, 0)))
    fio.send(*CODEC.encode(sample(0)))
    assert [m.arbitration_id for _, m in wire.sent] == [CODEC.frame_id("HeartbeatEncoder")]


@pytest.mark.parametrize("cycles", [1, 2, 5])
def test_delay_releases_each_frame_after_n_encoder_periods_in_order(cycles: int):
    wire, fio = stream([f"delay-encoder:cycles={cycles}"], 50)
    frames = encoder_frames(wire)
    assert [rec.counter for _, rec, _ in frames] == list(range(50 - cycles))
    assert all(t == pytest.approx(rec.counter * PERIOD + cycles * PERIOD) for t, rec, _ in frames)
    assert fio.injected["delayed_encoder"] == 50


def test_duplicate_sends_each_chosen_frame_twice_back_to_back():
    wire, fio = stream(["duplicate-encoder:rate=1"], 20)
    assert [rec.counter for _, rec, _ in encoder_frames(wire)] == [k for k in range(20) for _ in (0, 1)]
    assert fio.injected["duplicated_encoder"] == 20


def test_reorder_swaps_a_frame_with_its_successor():
    wire, fio = stream(["reorder-encoder:rate=1"], 8)
    assert [rec.counter for _, rec, _ in encoder_frames(wire)] == [1, 0, 3, 2, 5, 4, 7, 6]
    assert fio.injected["reordered_encoder"] == 4


def test_corrupt_with_crc_break_always_fails_the_crc():
    wire, fio = stream(["corrupt-encoder:rate=1,crc=break"], 500)
    assert {reason for _, _, reason in encoder_frames(wire)} == {"bad_crc"}  # one flipped bit: a CRC sees it
    assert fio.injected["corrupted_encoder_crc_broken"] == 500


def test_corrupt_with_crc_keep_passes_the_crc_but_changes_the_payload():
    wire, fio = stream(["corrupt-encoder:rate=1,crc=keep"], 500)
    frames = encoder_frames(wire)
    assert len(frames) == 500 and {reason for _, _, reason in frames} == {"ok"}
    originals = [CODEC.encode(sample(k))[1] for k in range(500)]
    assert all(bytes(m.data) != o for (_, m), o in zip(wire.sent, originals))
    assert fio.injected["corrupted_encoder_crc_kept"] == 500


def test_stuck_freezes_the_counts_but_the_counter_keeps_advancing_until_the_window_ends():
    wire, _ = stream(["stuck-encoder:at=0.005,duration=0.010"], 30)
    recs = [rec for _, rec, _ in encoder_frames(wire)]
    assert [r.counter for r in recs] == list(range(30))
    assert all((r.cart_count, r.pend_count) == (sample(5).cart_count, sample(5).pend_count) for r in recs[5:15])
    assert all(r == sample(k) for k, r in enumerate(recs) if not 5 <= k < 15)


@pytest.mark.parametrize("axis", ["pend", "cart"])
def test_glitch_adds_counts_to_exactly_samples_samples(axis: str):
    wire, fio = stream([f"glitch-encoder:at=0.003,counts=400,samples=4,axis={axis}"], 20)
    recs = [rec for _, rec, _ in encoder_frames(wire)]
    for k, r in enumerate(recs):
        extra = 400 if 3 <= k < 7 else 0
        want = sample(k)
        assert (r.cart_count, r.pend_count, r.counter) == (
            want.cart_count + (extra if axis == "cart" else 0), want.pend_count + (extra if axis == "pend" else 0), k)
    assert fio.injected["glitched_encoder"] == 4


def test_bus_off_drops_both_ways_only_during_its_window():
    clock = [0.0]
    wire = WireLog(clock)
    fio = FaultyIO(wire, [parse_fault("bus-off:at=0.010,duration=0.005")], now=lambda: clock[0], codec=CODEC)
    cmd = can.Message(arbitration_id=CODEC.frame_id("MotorCommand"), data=CODEC.encode(MotorCommand(0.0, False, 0))[1],
                      is_extended_id=False)
    received, states = [], []
    for k in range(25):
        clock[0] = k * PERIOD
        fio.send(*CODEC.encode(sample(k)))
        wire.inbox.append(cmd)
        received.append(fio.recv(0.0) is not None)
        states.append(fio.state())
    window = [10 <= k < 15 for k in range(25)]
    assert [rec.counter for _, rec, _ in encoder_frames(wire)] == [k for k in range(25) if not window[k]]
    assert received == [not w for w in window]
    assert states == ["bus-off" if w else "active" for w in window]
    assert fio.injected == {"bus_off_lost_tx": 5, "bus_off_lost_rx": 5}
    assert not wire.inbox  # a frame that arrived while off the bus is gone, not delivered later


def test_bus_errors_babble_and_foreign_commands_come_once_per_encoder_period():
    wire, fio = stream(["bus-errors:rate=1", "babble:id=0x001,per_cycle=4", "foreign-command:per_cycle=2,voltage=5"],
                       10)
    kinds = Counter("error" if m.is_error_frame else CODEC.classify(m)[1] if m.arbitration_id != 0x001 else "babble"
                    for _, m in wire.sent if m.arbitration_id != ENC_ID or m.is_error_frame)
    assert kinds == {"error": 10, "babble": 40, "ok": 20}
    foreign = [CODEC.classify(m)[0] for _, m in wire.sent if m.arbitration_id == CODEC.frame_id("MotorCommand")]
    assert all(isinstance(c, MotorCommand) and c.voltage == 5.0 and c.enable for c in foreign)
    assert fio.injected == {"error_frames": 10, "babble_frames": 40, "foreign_commands": 20}


def test_driver_fault_latches_the_driver_once_at_its_start():
    class RigStub:
        driver = MotorDriver(P.driver)

    clock = [0.0]
    fio = FaultyIO(WireLog(clock), [parse_fault("driver-fault:at=0.002")], now=lambda: clock[0], codec=CODEC)
    fio.attach(RigStub())
    latched = []
    for k in range(6):
        clock[0] = k * PERIOD
        fio.pump()
        latched.append(RigStub.driver.fault_latched)
    assert latched == [False, False, True, True, True, True]
    assert fio.injected == {"driver_fault": 1} and RigStub.driver.output() == 0.0


MIXED = ["drop-encoder:rate=0.1", "corrupt-encoder:rate=0.1,crc=keep", "duplicate-encoder:rate=0.1",
         "reorder-encoder:rate=0.1", "babble:per_cycle=1"]


def test_same_seed_same_fault_decisions_frame_for_frame():
    a, _ = stream(MIXED, 2000, seed=7)
    b, _ = stream(MIXED, 2000, seed=7)
    c, _ = stream(MIXED, 2000, seed=8)
    wire = [[(t, m.arbitration_id, bytes(m.data)) for t, m in w.sent] for w in (a, b, c)]
    assert wire[0] == wire[1]
    assert wire[0] != wire[2]


def test_a_faults_own_seed_changes_its_stream():
    a, _ = stream(["drop-encoder:rate=0.5"], 500)
    b, _ = stream(["drop-encoder:rate=0.5,seed=3"], 500)
    assert [rec.counter for _, rec, _ in encoder_frames(a)] != [rec.counter for _, rec, _ in encoder_frames(b)]


# -- fault specs and scenario files ------------------------------------------------------------------------
@pytest.mark.parametrize("spec, want", [
    ("drop-encoder:rate=0.1", Fault("drop-encoder", params={"rate": 0.1})),
    ("stuck-encoder:at=3", Fault("stuck-encoder", start=3.0)),
    ("bus-off:start=2,duration=0.5", Fault("bus-off", start=2.0, duration=0.5)),
    ("babble:id=0x10, per_cycle=2", Fault("babble", params={"id": 16, "per_cycle": 2})),
    ("corrupt-encoder:rate=0.05,crc=keep,seed=4", Fault("corrupt-encoder", params={"rate": 0.05, "crc": "keep"},
                                                        seed=4)),
    ("delay-encoder:cycles=2", Fault("delay-encoder", params={"cycles": 2})),
])
def test_a_good_spec_parses_to_its_fault(spec: str, want: Fault):
    assert parse_fault(spec) == want


@pytest.mark.parametrize("spec, words", [
    ("no-such-fault", "unknown fault"),
    ("drop-encoder:speed=1", "unknown key 'speed'"),
    ("drop-encoder:rate", "expected key=value"),
    ("drop-encoder:rate=1.5", "rate must be within [0, 1]"),
    ("drop-encoder:rate=nan", "rate must be within [0, 1]"),
    ("drop-encoder:rate=lots", "rate='lots' is not a valid value"),
    ("corrupt-encoder:crc=maybe", "crc must be break or keep"),
    ("glitch-encoder:axis=z", "axis must be pend or cart"),
    ("stuck-encoder:at=-1", "start must be >= 0"),
    ("stuck-encoder:at=inf", "start must be >= 0"),
    ("bus-off:duration=0", "duration > 0"),
    ("babble:id=zz", "id='zz' is not a valid value"),
    ("babble:per_cycle=1.5", "not a valid value"),
])
def test_a_bad_spec_is_a_params_error_that_names_the_problem(spec: str, words: str):
    with pytest.raises(ParamsError) as err:
        parse_fault(spec)
    assert words in str(err.value)


@pytest.mark.parametrize("spec", ["foreign-command:voltage=40", "foreign-command:voltage=nan"])
def test_a_foreign_command_voltage_the_protocol_cannot_carry_is_refused(spec: str):
    with pytest.raises(ParamsError):
        parse_fault(spec)


def test_a_scenario_file_lists_fault_tables(tmp_path: Path):
    path = tmp_path / "s.toml"
    path.write_text('[[fault]]\nname = "drop-encoder"\nrate = 0.2\n\n'
                    '[[fault]]\nname = "bus-off"\nat = 2.0\nduration = 0.5\n', encoding="utf-8")
    assert load_faults(path) == [Fault("drop-encoder", params={"rate": 0.2}), Fault("bus-off", start=2.0, duration=0.5)]


@pytest.mark.parametrize("text, words", [
    ("[[fault]\nname = 1", "not valid TOML"),
    ('[[fault]]\nname = "drop-encoder"\n[other]\nx = 1\n', "expected only [[fault]] tables"),
    ("fault = 3\n", "expected only [[fault]] tables"),
    ("[[fault]]\nrate = 0.1\n", "fault #1 needs a name"),
    ('[[fault]]\nname = "warp-drive"\n', "unknown fault 'warp-drive'"),
    ('[[fault]]\nname = "drop-encoder"\nrate = "often"\n', "not a valid value"),
])
def test_a_bad_scenario_file_is_a_params_error_that_names_the_problem(tmp_path: Path, text: str, words: str):
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ParamsError) as err:
        load_faults(path)
    assert words in str(err.value)


def test_an_unreadable_scenario_file_is_a_params_error(tmp_path: Path):
    (tmp_path / "latin1.toml").write_bytes(b'[[fault]]\nname = "caf\xe9"\n')
    for path in (tmp_path / "missing.toml", tmp_path / "latin1.toml", tmp_path):
        with pytest.raises(ParamsError, match="cannot read"):
            load_faults(path)


def test_a_fault_acts_from_its_start_for_its_duration():
    f = parse_fault(f"bus-off:at={FAULT_AT},duration=0.5")
    assert [f.active(t) for t in (FAULT_AT - 1e-6, FAULT_AT, FAULT_AT + 0.499, FAULT_AT + 0.5)] == [
        False, True, True, False]


# -- stop signals end a run cleanly (real time) -----------------------------------------------------------------
def _catches(pid: int, sig: signal.Signals) -> bool:
    """True once process ``pid`` has a handler installed for ``sig`` (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (sig - 1) & 1)
    return False


def _run_and_signal(argv: list[str], sig: signal.Signals, *, after: float = 2.0) -> subprocess.CompletedProcess:
    """Start ``python3 -m argv``, wait for its stop handlers (SIGTERM caught), ``after`` s more, send ``sig``."""
    proc = subprocess.Popen([sys.executable, "-m", *argv], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + 30.0
        while not _catches(proc.pid, signal.SIGTERM) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(after)
        assert proc.poll() is None, "ended before the signal"
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_ends_hil_sim_with_exit_0_and_complete_files(tmp_path: Path, sig: signal.Signals):
    tel, trace = tmp_path / "t.csv", tmp_path / "t.log"
    res = _run_and_signal(["hil.cli.main", "sim", "--duration", "30", "--json", "--telemetry", str(tel),
                           "--trace", str(trace)], sig)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    s = json.loads(res.stdout)
    assert s["interrupted_by"] == sig.name and 0 < s["sim_seconds"] < 30
    rows = tel.read_text(encoding="utf-8").splitlines()
    assert len(rows) - 1 == s["cycles"] > 500  # a header, then one row per cycle run
    frames = s["frames"]
    on_bus = sum(frames["controller"]["sent"].values()) + sum(frames["rig"]["sent"].values())
    assert sum(1 for _ in can.LogReader(str(trace))) == on_bus


@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_signal_ends_firmware_sim_with_exit_0_and_its_report(sig: signal.Signals):
    res = _run_and_signal(["firmware_sim.cli", "-i", "virtual", "-c", "x", "--duration", "30", "--json"], sig)
    assert res.returncode == 0, res.stderr
    assert "Traceback" not in res.stderr
    out = json.loads(res.stdout)
    assert out["stopped_by"] == sig.name and out["seconds"] < 30
    assert out["sent"]["EncoderSample"] > 1000


# -- the table on the sweep engine -------------------------------------------------------------------------
def test_the_fault_table_gives_the_same_rows_serially_and_on_two_workers():
    from hil.suites.faults import scenario_specs, table_row
    from hil.sweep.backends import Pool, Serial
    from hil.sweep.engine import map_rows

    picked = tuple(sc for sc in SCENARIOS if sc.label in ("no fault", "stuck encoder", "motor driver fault"))
    specs = scenario_specs("default", seed=1, scenarios=picked)
    serial = [table_row(r) for r in map_rows(Serial(), specs)]
    pool = Pool(2)
    try:
        parallel = [table_row(r) for r in map_rows(pool, specs)]
    finally:
        pool.close()
    assert serial == parallel
    assert [r["fault"] for r in serial] == [sc.label for sc in picked]
    assert all(r["error"] is None and r["ok"] for r in serial)
    # the engine's row is the scenario's row as run_scenario gives it
    direct = {k: v for k, v in row("stuck encoder").items()}
    assert {k: v for k, v in serial[1].items() if k != "error"} == direct


def test_the_fault_kind_runs_the_rig_set_on_the_rig_alone():
    from hil.suites.faults import scenario_specs
    from hil.sweep.execute import run_one

    sc = next(s for s in SCENARIOS if s.label == "no fault")
    spec = scenario_specs("default", rig_set=("cartpole.coulomb=0.5", "cartpole.stiction=0.65"), scenarios=(sc,))[0]
    r = run_one(spec)
    assert r["error"] is None and r["ok"] and r["outcome"] == "balanced"
    assert r["frames_on_bus"] != row("no fault")["frames_on_bus"] or r["max_abs_x_before_stop_m"] != row(
        "no fault")["max_abs_x_before_stop_m"]

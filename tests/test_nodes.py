"""The rig's CAN nodes and the controller's hardware interface count every frame and drop bad ones."""

from __future__ import annotations

import uuid
from dataclasses import replace

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.driver import MotorDriver
from firmware_sim.nodes import DriverNode, EncoderNode, Periodic
from hil import params
from hil.node.rig_io import RigInterface, calibrate
from hil.protocol import EncoderSample, MotorCommand, default_codec
from hil.transport import BusOptions, FrameIO, open_bus
from hil.transport.inproc import InProcessBus

codec = default_codec()


@pytest.fixture
def buses():
    ch = f"test-{uuid.uuid4().hex}"
    a, b = open_bus(BusOptions.virtual(ch)), open_bus(BusOptions.virtual(ch))
    yield FrameIO(a, time_source=lambda: 0.0), FrameIO(b, time_source=lambda: 0.0)
    a.shutdown()
    b.shutdown()


def frame(arb: int, data: bytes, **kw) -> can.Message:
    return can.Message(arbitration_id=arb, data=data, is_extended_id=kw.pop("is_extended_id", False), **kw)


def test_periodic_schedules_on_absolute_times_and_skips_missed_periods():
    p = Periodic(0.01, start=0.0)
    assert p.due(0.0) and not p.due(0.005) and p.due(0.0101)
    assert p.due(0.2) and p.next == pytest.approx(0.21)


def test_driver_node_counts_every_kind_of_bad_frame():
    node = DriverNode(FrameIO(can.Bus(interface="virtual", channel=uuid.uuid4().hex, ignore_config=True)),
                      codec, MotorDriver(params.Driver()))
    cmd_id, good = codec.encode(MotorCommand(1.0, False, 0))
    bad_crc = bytes([good[0] ^ 0xFF]) + good[1:]
    cases = [
        (frame(0x555, b"\x00"), "unknown_id"),
        (frame(cmd_id, good[:5]), "bad_length"),
        (frame(cmd_id, bad_crc), "bad_crc"),
        (frame(cmd_id, good), "ok"),
        (frame(cmd_id, good), "bad_counter_repeat"),
        (frame(*codec.encode(EncoderSample(1, 2, 3))), "ignored"),
        (frame(cmd_id, good, is_extended_id=True), "extended"),
        (frame(0, b"", is_error_frame=True), "error_frame"),
        (frame(cmd_id, b"", is_remote_frame=True), "remote"),
    ]
    for msg, expected in cases:
        assert node.on_frame(msg, 0.0) == expected
    assert sum(node.stats.values()) == len(cases)
    assert node.driver.rejected == 3  # bad length, bad CRC, repeat on the command ID
    node.io.shutdown()


def test_controller_side_counts_drops_and_keeps_the_newest_sample(buses):
    ctl, rig = buses
    ri = RigInterface(ctl, codec, params.load("default").encoders)
    for c in (5, 6, 7):
        rig.send(*codec.encode(EncoderSample(100 * c, 10 * c, c)))
    rig.send(*codec.encode(EncoderSample(0, 0, 6)))  # a stale (backwards) counter
    rig.send(0x7AB, b"\x01\x02")
    arb, data = codec.encode(EncoderSample(1, 1, 8))
    rig.send(arb, data[:7])
    rig.send(*codec.encode(MotorCommand(1.0, True, 3)))  # someone else on our command ID
    r = ri.read(0.0)
    assert r.sample == EncoderSample(700, 70, 7) and r.samples_new == 3
    assert r.foreign_commands == 1
    assert ri.rx == {"EncoderSample": 3, "stale_sample": 1, "unknown_id": 1, "bad_length": 1, "foreign_command": 1}


def test_encoder_node_sends_at_its_rate_with_a_rolling_counter(buses):
    ctl, rig = buses
    node = EncoderNode(rig, codec, params.load("default").encoders)
    for k in range(300):
        node.tick(k * 0.001, 0.01, 0.02)
    counters = []
    while (m := ctl.recv(0)) is not None:
        rec = codec.decode(m.arbitration_id, bytes(m.data))
        if isinstance(rec, EncoderSample):
            counters.append(rec.counter)
    assert len(counters) == 300
    assert counters[:3] == [0, 1, 2] and counters[256] == 0
    assert node.sent["HeartbeatEncoder"] == 3


def test_the_rig_is_next_due_at_the_earliest_of_its_nodes_due_times(buses):
    """Rig.next_due is kept as an attribute: after every tick, and after a due time restarted from outside
    and taken in by reschedule, it is the earliest time any node has something to send."""
    from firmware_sim.rig import Rig

    _, io = buses
    rig = Rig(params.load("default"), io, t0=0.0)

    def earliest() -> float:
        enc, drv = rig.encoder_node, rig.driver_node
        return min(enc.sample_due.next, enc.heartbeat_due.next, drv.status_due.next, drv.heartbeat_due.next)

    assert rig.next_due() == earliest() == 0.0
    for _ in range(250):
        rig.tick(rig.next_due())
        assert rig.next_due() == earliest() > rig.t
    rig.encoder_node.sample_due.restart(rig.t + 0.5)
    rig.driver_node.status_due.restart(rig.t + 0.3)
    rig.reschedule()
    assert rig.next_due() == earliest() == rig.driver_node.heartbeat_due.next


def test_a_reading_sets_every_field_and_is_new_each_read(buses):
    """read() builds its Reading field by field: none may be left out, and the last one must not change."""
    from dataclasses import fields

    from hil.control.interfaces import Reading

    ctl, rig = buses
    ri = RigInterface(ctl, codec, params.load("default").encoders)
    rig.send(*codec.encode(EncoderSample(100, 10, 1)))
    first = ri.read(0.0)
    assert {f.name: getattr(first, f.name) for f in fields(Reading)}  # AttributeError for a field never set
    assert first.sample == EncoderSample(100, 10, 1) and first.samples_new == 1 and first.sample_time == 0.0
    rig.send(*codec.encode(EncoderSample(200, 20, 2)))
    second = ri.read(0.001)
    assert second is not first and first.sample == EncoderSample(100, 10, 1)
    assert second.sample == EncoderSample(200, 20, 2) and second.last_sample_time == 0.0
    third = ri.read(0.002)
    assert third.sample is None and third.samples_new == 0 and third.last_sample_time == 0.0
    assert (third.bus_errors, third.foreign_commands, third.bus_off, third.tx_failures_in_row) == (0, 0, False, 0)


@given(st.integers(-(2**23), 2**23 - 1), st.integers(-(2**23), 2**23 - 1), st.integers(0, 255),
       st.sampled_from(["default", "quanser-ip02"]), st.floats(-4.0, 4.0), st.floats(-0.5, 0.5),
       st.sampled_from([1, -1]), st.sampled_from([1, -1]))
def test_a_reading_holds_the_calibrated_sample_bit_for_bit(cart, pend, counter, preset, pend_offset, cart_offset,
                                                          cart_sign, pend_sign):
    """read() calibrates as calibrate() does (it writes the formula out): the same floats, whatever the counts,
    signs and offsets."""
    ch = f"test-{uuid.uuid4().hex}"
    ctl, rig = FrameIO(InProcessBus(ch), time_source=lambda: 0.0), FrameIO(InProcessBus(ch))
    enc = replace(params.load(preset).encoders, pend_offset_rad=pend_offset, cart_offset_m=cart_offset,
                  cart_sign=cart_sign, pend_sign=pend_sign)
    sample = EncoderSample(cart, pend, counter)
    rig.send(*codec.encode(sample))
    r = RigInterface(ctl, codec, enc).read(0.0)
    assert (r.theta, r.x) == calibrate(enc, sample)
    ctl.shutdown()
    rig.shutdown()

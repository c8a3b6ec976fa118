"""FrameIO: filters in software without ending a drain early, drops its own echoes, never raises; a failing
bus reaches the controller as words and does not make the rig's loop spin."""

from __future__ import annotations

import uuid

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_sim.rig import Rig, run_realtime
from hil import params
from hil.errors import BusError
from hil.node.rig_io import RigInterface
from hil.protocol import default_codec
from hil.timing import RealClock
from hil.transport import BusOptions, FrameIO, id_filters, open_bus, parse_bus_kwargs
from hil.transport.inproc import InProcessBus


def pair(**kw):
    ch = uuid.uuid4().hex
    return (FrameIO(open_bus(BusOptions.virtual(ch)), **kw),
            FrameIO(open_bus(BusOptions.virtual(ch))))


def test_a_drain_goes_past_frames_that_are_not_ours():
    rx, tx = pair(accept_ids={0x110})
    for arb in (0x555, 0x556, 0x110, 0x557, 0x110):
        tx.send(arb, b"\x00" * 8)
    got = []
    while (m := rx.recv(0.0)) is not None:
        got.append(m.arbitration_id)
    assert got == [0x110, 0x110]
    assert rx.stats["rx_filtered"] == 3
    rx.shutdown()
    tx.shutdown()


def test_error_frames_always_pass_the_filter():
    rx, tx = pair(accept_ids={0x110})
    tx.send_message(can.Message(arbitration_id=0x4, is_error_frame=True, data=bytes(8)))
    m = rx.recv(0.0)
    assert m is not None and m.is_error_frame and rx.stats["rx_error_frames"] == 1
    rx.shutdown()
    tx.shutdown()


def test_own_echoes_are_dropped_but_a_different_frame_on_the_same_id_is_not():
    ch = uuid.uuid4().hex
    io = FrameIO(open_bus(BusOptions.virtual(ch), receive_own_messages=True))
    io.send(0x101, b"\x01\x02")
    assert io.recv(0.0) is None and io.stats["rx_own_echo"] == 1
    other = FrameIO(open_bus(BusOptions.virtual(ch)))
    other.send(0x101, b"\x09\x09")
    m = io.recv(0.0)
    assert m is not None and bytes(m.data) == b"\x09\x09"
    io.shutdown()
    other.shutdown()


def test_a_closed_bus_is_counted_not_raised():
    io = FrameIO(open_bus(BusOptions.virtual(uuid.uuid4().hex)))
    io.bus.shutdown()
    assert io.send(0x101, b"\x00") is False and io.stats["tx_error"] == 1
    assert io.recv(0.0) is None and io.stats["rx_fault"] == 1


def test_opening_errors_are_bus_errors_with_a_hint():
    with pytest.raises(BusError, match="cannot open CAN bus socketcan:nonexistent9"):
        open_bus(BusOptions(interface="socketcan", channel="nonexistent9", ignore_config=True))
    with pytest.raises(BusError, match="no --interface"):
        open_bus(BusOptions(ignore_config=True))


def test_bus_kwargs_and_filters():
    assert parse_bus_kwargs(["a=1", "b=x", "c=[1, 2]"]) == {"a": 1, "b": "x", "c": [1, 2]}
    with pytest.raises(BusError):
        parse_bus_kwargs(["novalue"])
    assert id_filters([0x110, 0x101, 0x110]) == [{"can_id": 0x101, "can_mask": 0x7FF, "extended": False},
                                                 {"can_id": 0x110, "can_mask": 0x7FF, "extended": False}]


def test_commands_the_bus_refuses_reach_the_controller_with_the_backends_words():
    io = FrameIO(open_bus(BusOptions.virtual(uuid.uuid4().hex)))
    io.bus.shutdown()
    rig = RigInterface(io, default_codec(), params.load("default").encoders)
    assert [rig.write(0.0, 1.0, True) for _ in range(3)] == [False] * 3
    r = rig.read(0.0)
    assert r.tx_failures_in_row == 3 and r.tx_error_text.startswith("send 0x101:")


def test_the_rig_loop_waits_instead_of_spinning_on_a_bus_that_fails_at_once():
    io = FrameIO(open_bus(BusOptions.virtual(uuid.uuid4().hex)))
    rig = Rig(params.load("default"), io)
    io.bus.shutdown()
    clock = RealClock()
    run_realtime(rig, clock, until=clock.now() + 0.2)
    assert 0 < io.stats["rx_fault"] < 1000  # waits of at most 2.5 ms: ~80; a spin would be ~10^5


@given(arb=st.integers(0, 0x7FF), data=st.binary(max_size=8))
def test_a_sent_data_frame_has_every_attribute_python_cans_constructor_gives_it(arb, data):
    """FrameIO builds its frames without python-can's keyword constructor: every slot is what that gives."""
    from hil.transport.frame_io import _WireMessage

    fast, ref = _WireMessage.data_frame(arb, data), can.Message(arbitration_id=arb, data=data, is_extended_id=False)
    for name in can.Message.__slots__:
        if name != "__weakref__":
            assert getattr(fast, name) == getattr(ref, name) and type(getattr(fast, name)) is type(getattr(ref, name))


def inproc_pair(**kw):
    ch = uuid.uuid4().hex
    return FrameIO(InProcessBus(ch, receive_own_messages=True), **kw), FrameIO(InProcessBus(ch))


@given(st.lists(st.sampled_from([0x110, 0x120, 0x555, "error", "echo"]), max_size=12))
def test_drain_takes_what_recv_would_take_one_by_one(kinds):
    """hil-inproc's straight path of drain() gives recv's frames, order, stamps and counters, echoes and
    foreign IDs dropped, error frames kept; an empty queue is an empty list."""
    results = []
    for take in ("recv", "drain"):
        clock = iter(range(1000))
        rx, tx = inproc_pair(accept_ids={0x110, 0x120}, time_source=lambda c=clock: float(next(c)))
        for i, kind in enumerate(kinds):
            if kind == "error":
                tx.send_message(can.Message(arbitration_id=0x40, is_error_frame=True, data=b"", is_extended_id=False))
            elif kind == "echo":
                rx.send(0x120, bytes([i]))  # our own frame, handed back by receive_own_messages
            else:
                tx.send(kind, bytes([i]))
        if take == "recv":
            got = []
            while (m := rx.recv(0.0)) is not None:
                got.append(m)
        else:
            got = rx.drain()
            assert rx.drain() == []
        results.append(([(m.arbitration_id, bytes(m.data), m.is_error_frame, m.timestamp) for m in got],
                        {k: v for k, v in rx.stats.items() if k.startswith("rx")}))
        rx.shutdown()
        tx.shutdown()
    assert results[0] == results[1]


def test_drain_of_a_closed_bus_is_counted_not_raised():
    for io in (FrameIO(open_bus(BusOptions.virtual(uuid.uuid4().hex))),
               FrameIO(open_bus(BusOptions.in_process(uuid.uuid4().hex)))):
        io.bus.shutdown()
        assert io.drain() == [] and io.stats["rx_fault"] == 1

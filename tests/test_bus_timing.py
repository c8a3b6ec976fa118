"""The bus timing of lock-step runs: frame lengths from the frame's own bits, arbitration, delivery."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_sim.bus_timing import (
    BusSchedule,
    crc15_bits,
    data_frame_bits,
    frame_bits,
    frame_time,
    message_bits,
    next_update,
    stuff_bits,
)

ids11 = st.integers(0, 0x7FF)
ids29 = st.integers(0, 0x1FFFFFFF)
payloads = st.binary(min_size=0, max_size=8)


def bits_of(value: int, n: int) -> list[int]:
    return [(value >> i) & 1 for i in range(n - 1, -1, -1)]


def stuffed(bits: list[int]) -> list[int]:
    """The stuffing rule written out: after five equal bits on the wire, one of the other value."""
    out: list[int] = []
    for b in bits:
        out.append(b)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - b)
    return out


def crc15_reference(bits: list[int]) -> int:
    """ISO 11898-1's CRC register, one bit at a time."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def base_frame_body(arb: int, data: bytes) -> list[int]:
    """SOF, ID, RTR, IDE, r0, DLC, data: the bits the CRC covers, for an 11-bit data frame."""
    return [0, *bits_of(arb, 11), 0, 0, 0, *bits_of(len(data), 4), *bits_of(int.from_bytes(data, "big"), 8 * len(data))]


def test_an_8_byte_frame_is_111_bits_plus_0_to_24_stuff_bits():
    lengths = {frame_bits(a, bytes([v]) * 8) for a in (0x000, 0x101, 0x555, 0x7FF) for v in (0x00, 0x55, 0xFF, 0x0F)}
    assert min(lengths) >= 111 and max(lengths) <= 135
    assert frame_bits(0x101, bytes(8), worst_case=True) == 111 + 24
    assert frame_bits(0x101, b"", worst_case=True) == 47 + (34 - 1) // 4  # no data: 47 bits + 8 stuff bits
    assert frame_bits(0x1ABCDEF, bytes(8), extended=True, worst_case=True) == 131 + 29


@pytest.mark.parametrize("bitrate", [1_000_000, 500_000])
def test_frame_time_is_the_bits_over_the_bitrate(bitrate):
    data = bytes([0x12, 0x34, 0x56, 0x78, 0x9A, 0xBC, 0xDE, 0xF0])
    n = frame_bits(0x110, data)
    assert frame_time(0x110, data, bitrate) == pytest.approx(n / bitrate, rel=1e-12)
    # the arithmetic of a full frame: 111-135 us at 1 Mbit/s, twice that at 500 kbit/s
    assert 111 / bitrate <= frame_time(0x110, data, bitrate) <= 135 / bitrate
    assert frame_time(0x110, data, bitrate, worst_case=True) == pytest.approx(135 / bitrate, rel=1e-12)


def test_an_all_zero_frame_needs_a_stuff_bit_every_four_after_the_first_five():
    # ID 0, DLC 0: SOF + 11 ID + RTR + IDE + r0 = 15 zeros, then DLC 0000: runs of dominant bits all along
    body = base_frame_body(0, b"")
    assert body[:19] == [0] * 19
    n = frame_bits(0, b"")
    wire = stuffed(body + bits_of(crc15_reference(body), 15))
    assert n == len(wire) + 13
    assert n - 47 >= 4  # 19 zeros alone force four stuff bits


@settings(max_examples=300, deadline=None)
@given(ids11, payloads)
def test_stuff_bits_match_the_rule_written_out(arb, data):
    body = base_frame_body(arb, data)
    field = body + bits_of(crc15_reference(body), 15)
    wire = stuffed(field)
    assert frame_bits(arb, data) == len(wire) + 13
    assert all(len(set(wire[i : i + 6])) == 2 for i in range(len(wire) - 5))  # never six equal bits on the wire
    assert frame_bits(arb, data) <= frame_bits(arb, data, worst_case=True)


@settings(max_examples=500, deadline=None)
@given(ids11, st.one_of(payloads, st.binary(min_size=8, max_size=8)))
def test_the_data_frame_lookup_counts_what_the_general_path_counts(arb, data):
    """The per-frame path of lock-step runs (the CRC a table a byte, no carry; 8 bytes written out) is
    frame_bits bit for bit."""
    body = base_frame_body(arb, data)
    wire = stuffed(body + bits_of(crc15_reference(body), 15))
    assert data_frame_bits(arb, data) == frame_bits(arb, data) == len(wire) + 13
    assert data_frame_bits(arb, bytearray(data)) == frame_bits(arb, data)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**120 - 1), st.integers(1, 120))
def test_the_table_driven_helpers_match_the_bitwise_definitions(value, n):
    value &= (1 << n) - 1
    bits = bits_of(value, n)
    assert crc15_bits(value, n) == crc15_reference(bits)
    assert stuff_bits(value, n) == len(stuffed(bits)) - n


@settings(max_examples=200, deadline=None)
@given(ids11, payloads)
def test_a_frame_followed_by_its_crc_has_a_zero_remainder(arb, data):
    body = base_frame_body(arb, data)
    v = int("".join(map(str, body)), 2)
    crc = crc15_bits(v, len(body))
    assert crc15_bits((v << 15) | crc, len(body) + 15) == 0


@settings(max_examples=100, deadline=None)
@given(ids29, payloads)
def test_29_bit_frames_take_20_bits_more_before_stuffing(arb, data):
    n = frame_bits(arb, data, extended=True)
    assert 67 + 8 * len(data) <= n <= 67 + 8 * len(data) + (54 + 8 * len(data) - 1) // 4


def test_python_can_messages_remote_and_error_frames():
    msg = can.Message(arbitration_id=0x110, data=bytes(range(8)), is_extended_id=False)
    assert message_bits(msg) == frame_bits(0x110, bytes(range(8)))
    remote = can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=8, is_extended_id=False)
    assert 47 <= message_bits(remote) <= 47 + 8  # no data field, the DLC still says 8
    assert message_bits(can.Message(is_error_frame=True)) == 17
    with pytest.raises(ValueError):
        message_bits(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))


def run_schedule(sched: BusSchedule, until: float = math.inf) -> None:
    while (t := sched.next_event()) <= until and t < math.inf:
        sched.step()


def deliveries(frames: list[tuple[float, int, int, str]], bitrate: float = 1e6) -> list[tuple[str, float]]:
    """Queue (ready, id, bits, name) frames on an idle bus; (name, arrival) in arrival order."""
    sched = BusSchedule(bitrate)
    got: list[tuple[str, float]] = []
    for ready, arb, bits, name in frames:
        sched.queue(ready, arb, bits, lambda t, name=name: got.append((name, t)))
    run_schedule(sched)
    return got


def test_a_lone_frame_arrives_one_frame_time_after_it_was_handed_over():
    assert deliveries([(1.0, 0x110, 120, "sample")]) == [("sample", pytest.approx(1.0 + 120e-6))]
    assert deliveries([(1.0, 0x110, 120, "sample")], bitrate=500e3) == [("sample", pytest.approx(1.0 + 240e-6))]


def test_the_lowest_id_wins_among_frames_waiting_together():
    got = deliveries([(0.0, 0x710, 100, "heartbeat"), (0.0, 0x120, 100, "status"), (0.0, 0x110, 100, "sample")])
    assert [n for n, _ in got] == ["sample", "status", "heartbeat"]
    assert [t for _, t in got] == pytest.approx([100e-6, 200e-6, 300e-6])


def test_a_frame_on_the_wire_is_not_pre_empted():
    # the status starts at 0; the command (lower ID) is handed over during it and waits for its end
    got = deliveries([(0.0, 0x120, 130, "status"), (50e-6, 0x101, 110, "command")])
    assert got == [("status", pytest.approx(130e-6)), ("command", pytest.approx(240e-6))]


def test_a_start_is_decided_only_when_time_reaches_it():
    # a frame queued later, but ready before the first one's ready time, goes first
    sched = BusSchedule(1e6)
    got: list[str] = []
    sched.queue(1e-3, 0x110, 100, lambda t: got.append("late-ready"))
    assert sched.next_event() == pytest.approx(1e-3)
    sched.queue(0.5e-3, 0x710, 100, lambda t: got.append("early-ready"))
    run_schedule(sched)
    assert got == ["early-ready", "late-ready"]


@pytest.mark.parametrize("load", [0.25, 0.5])
def test_foreign_load_takes_its_share_of_the_bus_time(load):
    sched = BusSchedule(500e3, load=load, load_id=0x100)
    run_schedule(sched, until=1.0)
    assert sched.busy_time == pytest.approx(load, rel=0.01)
    assert sched.waiting() == 0  # foreign frames are not ours to wait for


def test_foreign_load_delays_our_frames_by_at_most_a_frame_or_two():
    delays = []
    sched = BusSchedule(500e3, load=0.5, load_id=0x100)
    for k in range(200):
        ready = k * 1e-3
        sched.queue(ready, 0x110, 120, lambda t, ready=ready: delays.append(t - ready))
        run_schedule(sched, until=ready + 0.9e-3)
    alone = 120 / 500e3
    load_frame = frame_bits(0x100, bytes(range(8))) / 500e3
    assert len(delays) == 200
    assert min(delays) == pytest.approx(alone)
    assert max(delays) <= alone + 2 * load_frame + 1e-9
    assert sum(d > alone + 1e-9 for d in delays) > 20  # the load really got in the way, often


def test_the_pwm_update_grid():
    assert next_update(0.00012, 0.0, 50e-6) == pytest.approx(0.00015)
    assert next_update(0.00015, 0.0, 50e-6) == pytest.approx(0.00015)  # on an update: that one
    assert next_update(0.00012, 0.0, 0.0) == 0.00012  # no PWM grid: at once

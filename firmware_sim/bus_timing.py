"""CAN bus timing for lock-step runs: how long a frame is on the wire, and when it reaches the others.

Pure arithmetic (ISO 11898-1 classic frames): :func:`frame_bits` counts a frame's bits from its start of
frame through the interframe space, with the stuff bits it really has (computed from its bits, CRC
included) or the most it could have. An 8-byte data frame with an 11-bit ID is 111 bits plus 0-24 stuff
bits (111-135 us at 1 Mbit/s), with a 29-bit ID 131 plus 0-29.

:class:`BusSchedule` is the wire itself: frames wait from the moment their sender hands them over
(``ready`` [s]); when the bus goes idle the lowest ID among the waiting frames wins arbitration and is
sent whole (a frame in transmission is never pre-empted); a receiver has it at the end of its last bit.
An optional foreign node loads the bus with periodic frames of one ID (``load`` = their share of the
bus time), on the wire only: every node of ours filters that ID out, as the kernel filters do on a rig.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from itertools import repeat
from operator import add
from typing import Any

import can

from firmware_sim import accel

# bits after the CRC, never stuffed: CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 interframe space
_TAIL_BITS = 13
# an error frame as the wire sees it: 6-bit error flag, 8-bit delimiter, interframe space
ERROR_FRAME_BITS = 6 + 8 + 3
_CRC15_POLY = 0x4599


def _crc15_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ _CRC15_POLY) if crc & 0x4000 else crc << 1
        table.append(crc & 0x7FFF)
    return tuple(table)


_CRC15 = _crc15_table()


def crc15_bits(value: int, nbits: int) -> int:
    """CAN's CRC-15 (polynomial 0x4599, initial 0) of the ``nbits`` bits of ``value``, most significant first."""
    crc = 0
    lead = nbits % 8
    for i in range(nbits - 1, nbits - 1 - lead, -1):  # the bits before the byte-aligned rest, one by one
        top = ((value >> i) & 1) ^ ((crc >> 14) & 1)
        crc = ((crc << 1) & 0x7FFF) ^ (_CRC15_POLY if top else 0)
    rest = nbits - lead
    for byte in (value & ((1 << rest) - 1)).to_bytes(rest // 8, "big"):
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15[((crc >> 7) ^ byte) & 0xFF]
    return crc


# Bit stuffing as a state machine: the state is (last bit, run length 1..4) packed as last * 5 + run, 0 at
# the start of frame. After five equal bits the transmitter inserts one of the other value, which then
# starts a run of its own (ISO 11898-1, 10.5).
def _stuff_bit(state: int, bit: int) -> tuple[int, int]:
    last, run = divmod(state, 5)
    run = run + 1 if run and bit == last else 1
    if run == 5:
        return (1 - bit) * 5 + 1, 1
    return bit * 5 + run, 0


def _stuff_table(width: int) -> tuple[int, ...]:
    """For every stuffing state and every ``width``-bit value (most significant first): the stuff bits it
    needs times 16 plus the state after it. Up to 4 bits one bit at a time, wider ones as their leading bits
    followed by the last 4 (two lookups an entry: the import builds the 8-bit table in a millisecond)."""
    table = []
    if width <= 4:
        for state in range(10):
            for bits in range(1 << width):
                s, n = state, 0
                for i in range(width - 1, -1, -1):
                    s, k = _stuff_bit(s, (bits >> i) & 1)
                    n += k
                table.append(n * 16 + s)
        return tuple(table)
    lead_width = width - 4
    lead, last = _stuff_table(lead_width), _stuff_table(4)
    for state in range(10):
        for bits in range(1 << width):
            e = lead[(state << lead_width) + (bits >> 4)]
            f = last[(e & 15) * 16 + (bits & 15)]
            table.append(((e >> 4) + (f >> 4)) * 16 + (f & 15))
    return tuple(table)


_STUFF = _stuff_table(8)


def stuff_bits(value: int, nbits: int) -> int:
    """How many stuff bits a transmitter inserts into the ``nbits`` bits of ``value`` (most significant first)."""
    state, total = 0, 0
    lead = nbits % 8
    for i in range(nbits - 1, nbits - 1 - lead, -1):
        state, k = _stuff_bit(state, (value >> i) & 1)
        total += k
    rest = nbits - lead
    for byte in (value & ((1 << rest) - 1)).to_bytes(rest // 8, "big"):
        entry = _STUFF[state * 256 + byte]
        total += entry >> 4
        state = entry & 15
    return total


def worst_stuff_bits(nbits: int) -> int:
    """The most stuff bits ``nbits`` stuffed bits can need: one per four after the first, (n - 1) // 4."""
    return (nbits - 1) // 4


_STUFF7 = _stuff_table(7)
# (ID, DLC, extended, remote) -> (header bits, CRC register, stuffing state, stuff bits) after the header
_HEADERS: dict[tuple[int, int, bool, bool], tuple[int, int, int, int]] = {}
_HEADERS_MAX = 4096


def _header(arbitration_id: int, n: int, extended: bool, remote: bool) -> tuple[int, int, int, int]:
    """The header's bits through the CRC register and the stuffing state machine, one bit at a time."""
    if extended:  # SOF, ID[28:18], SRR, IDE, ID[17:0], RTR, r1, r0, DLC
        head = ((arbitration_id >> 18) & 0x7FF) << 27 | 0b11 << 25 | (arbitration_id & 0x3FFFF) << 7
        nbits = 39
    else:  # SOF, ID, RTR, IDE, r0, DLC
        head = (arbitration_id & 0x7FF) << 7
        nbits = 19
    head |= int(remote) << 6 | (n & 0xF)
    crc, state, total = 0, 0, 0
    for i in range(nbits - 1, -1, -1):
        bit = (head >> i) & 1
        top = bit ^ ((crc >> 14) & 1)
        crc = ((crc << 1) & 0x7FFF) ^ (_CRC15_POLY if top else 0)
        state, k = _stuff_bit(state, bit)
        total += k
    return nbits, crc, state, total


def frame_bits(
    arbitration_id: int,
    data: bytes,
    *,
    extended: bool = False,
    remote: bool = False,
    dlc: int | None = None,
    worst_case: bool = False,
) -> int:
    """Bits a classic CAN frame occupies the bus for, interframe space and stuff bits included.

    ``data`` is the payload (a remote frame sends none; its ``dlc`` still goes out). With ``worst_case``
    the stuff bits are the most the frame's length allows, otherwise the ones its bits really need: the
    header's effect on the CRC and the stuffing is kept per ID and length, the data and the CRC go a byte
    at a time through tables (a few microseconds a frame: this runs for every frame of a lock-step run).
    """
    n = len(data) if dlc is None else dlc
    payload = b"" if remote else data
    key = (arbitration_id, n, extended, remote)
    head = _HEADERS.get(key)
    if head is None:
        head = _header(arbitration_id, n, extended, remote)
        if len(_HEADERS) < _HEADERS_MAX:
            _HEADERS[key] = head
    nbits, crc, state, total = head
    stuffed_bits = nbits + 8 * len(payload) + 15
    if worst_case:
        return stuffed_bits + worst_stuff_bits(stuffed_bits) + _TAIL_BITS
    table, crc_table = _STUFF, _CRC15
    for byte in payload:
        crc = ((crc << 8) & 0x7FFF) ^ crc_table[((crc >> 7) ^ byte) & 0xFF]
        entry = table[state * 256 + byte]
        total += entry >> 4
        state = entry & 15
    entry = table[state * 256 + (crc >> 7)]
    total += entry >> 4
    total += _STUFF7[(entry & 15) * 128 + (crc & 0x7F)] >> 4
    return stuffed_bits + total + _TAIL_BITS


def _crc15_after_zeros(crc: int, nbytes: int) -> int:
    """The CRC-15 register ``crc`` after ``nbytes`` zero bytes more."""
    for _ in range(nbytes):
        crc = ((crc << 8) & 0x7FFF) ^ _CRC15[(crc >> 7) & 0xFF]
    return crc


# The CRC is linear: the register after a payload is the header's register carried through as many zero
# bytes, XOR each byte's own effect at its distance from the end. _CRC15_AT[k][byte]: the register, from
# 0, after ``byte`` and k zero bytes.
_CRC15_AT = tuple(tuple(_crc15_after_zeros(_CRC15[b], k) for b in range(256)) for k in range(8))


def _stuff_rows(table: tuple[int, ...], width: int) -> tuple[int, ...]:
    """:func:`_stuff_table` ``table`` of ``width`` with each entry the next row's offset times 8 plus the stuff
    bits (at most 2 per byte): ``entry = rows[(entry_before >> 3) + byte]`` walks the stuffing state machine one
    lookup a byte."""
    return tuple((e & 15) * (1 << width) * 8 + (e >> 4) for e in table)


_STUFF7_ROWS = _stuff_rows(_STUFF7, 7)
# The stuffing state machine over data bytes with the running count of stuff bits in the entry:
# _STUFF_RUN[state * 8192 + total * 256 + byte] = next state * 8192 + (total + the byte's stuff bits) * 256, so
# ``entry = _STUFF_RUN[entry + byte]`` is the whole step of a byte (total < 32: 8 bytes and a CRC need <= 20).
def _stuff_run() -> tuple[int, ...]:
    """:data:`_STUFF_RUN`, each state's row of 256 built once and shifted per running total (at C speed)."""
    out: list[int] = []
    for state in range(10):
        row = [(e & 15) * 8192 + (e >> 4) * 256 for e in _STUFF[state * 256:(state + 1) * 256]]
        for total in range(32):
            out.extend(map(add, row, repeat(total * 256, 256)))
    return tuple(out)


_STUFF_RUN = _stuff_run()
_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7 = _CRC15_AT
# 11-bit data frames by ID * 16 + length: (bits but the data's and CRC's stuff bits, the header's CRC register
# carried through the data's length, stuffing entry after the header, the data's CRC tables in order)
_DATA_HEADERS: dict[int, tuple[int, int, int, tuple[tuple[int, ...], ...]]] = {}


def _data_header(arbitration_id: int, n: int) -> tuple[int, int, int, tuple[tuple[int, ...], ...]]:
    nbits, crc, state, total = _header(arbitration_id, n, False, False)
    head = (nbits + 8 * n + 15 + total + _TAIL_BITS, _crc15_after_zeros(crc, n), state * 8192,
            _CRC15_AT[n - 1::-1] if n else ())
    if len(_DATA_HEADERS) < _HEADERS_MAX:
        _DATA_HEADERS[(arbitration_id & 0x7FF) * 16 + n] = head
    return head


def data_frame_bits(arbitration_id: int, data: bytes) -> int:
    """:func:`frame_bits` of an 11-bit data frame of up to 8 bytes (what every frame of a lock-step run is),
    the same count by table lookups: the CRC a lookup a byte with no carry between bytes, the stuffing and its
    running count one; an 8-byte payload (the frames sent every cycle) written out."""
    n = len(data)
    head = _DATA_HEADERS.get((arbitration_id & 0x7FF) * 16 + n)
    if head is None:
        if n > 8:
            return frame_bits(arbitration_id, data)
        head = _data_header(arbitration_id, n)
    bits, crc, e, crc_tables = head
    run = _STUFF_RUN
    if n == 8:
        d0, d1, d2, d3, d4, d5, d6, d7 = data
        crc ^= _C7[d0] ^ _C6[d1] ^ _C5[d2] ^ _C4[d3] ^ _C3[d4] ^ _C2[d5] ^ _C1[d6] ^ _C0[d7]
        e = run[run[run[run[run[run[run[run[e + d0] + d1] + d2] + d3] + d4] + d5] + d6] + d7]
    else:
        for table, byte in zip(crc_tables, data):
            crc ^= table[byte]
            e = run[e + byte]
    e = run[e + (crc >> 7)]
    return bits + ((e >> 8) & 31) + (_STUFF7_ROWS[(e >> 13) * 128 + (crc & 0x7F)] & 7)


python_data_frame_bits = data_frame_bits
if accel.kernels is not None:  # the same count compiled, through these tables (the tests hold the two equal)
    accel.kernels.use_tables(_CRC15, _STUFF, _STUFF7)
    data_frame_bits = accel.kernels.data_frame_bits


def message_bits(msg: can.Message, *, worst_case: bool = False) -> int:
    """:func:`frame_bits` of a python-can message; an error frame counts :data:`ERROR_FRAME_BITS`."""
    if msg.is_error_frame:
        return ERROR_FRAME_BITS
    if msg.is_fd:
        raise ValueError("CAN FD frames are not modelled (two bitrates, another CRC)")
    return frame_bits(
        msg.arbitration_id,
        bytes(msg.data),
        extended=msg.is_extended_id,
        remote=msg.is_remote_frame,
        dlc=msg.dlc,
        worst_case=worst_case,
    )


def frame_time(arbitration_id: int, data: bytes, bitrate: float, **kwargs: Any) -> float:
    """Seconds the frame occupies the bus at ``bitrate`` [bit/s] (:func:`frame_bits` over the bitrate)."""
    return frame_bits(arbitration_id, data, **kwargs) / bitrate


class BusSchedule:
    """One CAN bus in simulated time: frames queue, win arbitration by lowest ID, arrive at their end.

    ``queue(ready, id, bits, deliver)`` hands a frame over at ``ready`` [s]; ``deliver(t)`` is called when
    its last bit has crossed the bus (:meth:`step`). The caller moves time forward: :meth:`next_event` is
    the next moment something happens (a frame ends, or a waiting frame starts on an idle bus), and
    :meth:`step` makes it happen. A start is decided only once time has reached it, so a frame queued
    later but ready by then still takes part in that arbitration. ``busy`` says whether the next event
    ends a frame (True) or starts one (False).

    Foreign load: with ``load`` (0 <= load < 1) a foreign node offers a frame of ``load_id`` with
    ``load_bits`` bits every ``load_bits / (bitrate * load)`` seconds from ``t0``; it goes nowhere.
    Before any frame the bus is idle.
    """

    def __init__(
        self, bitrate: float, *, t0: float = 0.0, load: float = 0.0, load_id: int = 0x100, load_bits: int | None = None
    ) -> None:
        if not bitrate > 0:
            raise ValueError(f"bitrate must be > 0, got {bitrate!r}")
        if not 0.0 <= load < 1.0:
            raise ValueError(f"load must be in [0, 1), got {load!r}")
        self.bit_time = 1.0 / bitrate
        # [ready, id, seq, duration, deliver, args]; a handful at most
        self._pending: list[list[Any]] = []
        self._seq = 0
        self._free = -math.inf  # the bus is idle from this time on (it has been idle before the run)
        self._current: list[Any] | None = None  # the waiting frame's list above, now on the wire
        self._end = -math.inf  # when the frame on the wire ends [s]
        self.busy = False
        # :meth:`next_event`, kept up to date by queue and step (the lock-step loop reads it many times a
        # cycle: an attribute, not a scan of the waiting frames)
        self.next_t = math.inf
        self.sent = 0
        self.foreign_sent = 0
        self.busy_time = 0.0
        self.load_id = load_id
        self._load_bits = load_bits if load_bits is not None else frame_bits(load_id, bytes(range(8)))
        self._load_period = self._load_bits * self.bit_time / load if load > 0 else math.inf
        if load > 0:
            self._queue_load(t0)

    def _queue_load(self, ready: float) -> None:
        self._pending.append([ready, self.load_id, -1, self._load_bits * self.bit_time, None, ()])
        self._refresh()

    def queue(self, ready: float, arbitration_id: int, bits: int, deliver: Callable[..., Any], *args: Any) -> None:
        """A frame of ``bits`` bits handed over at ``ready`` [s]; ``deliver(t, *args)`` runs when it has arrived
        at ``t``."""
        self.queue_args(ready, arbitration_id, bits, deliver, args)

    def queue_args(self, ready: float, arbitration_id: int, bits: int, deliver: Callable[..., Any],
                   args: tuple[Any, ...]) -> None:
        """:meth:`queue` with the arguments of ``deliver`` as one tuple (the per-frame path of :class:`QueuedIO`)."""
        self._seq += 1
        self._pending.append([ready, arbitration_id, self._seq, bits * self.bit_time, deliver, args])
        if self._current is None:
            start = ready if ready > self._free else self._free
            if start < self.next_t:
                self.next_t = start

    def _refresh(self) -> None:
        """Recompute :attr:`next_t` from the frame on the wire or the waiting frames."""
        if self._current is not None:
            self.next_t = self._end
            return
        pending = self._pending
        if not pending:
            self.next_t = math.inf
            return
        first = pending[0][0] if len(pending) == 1 else min(f[0] for f in pending)
        self.next_t = first if first > self._free else self._free

    def next_event(self) -> float:
        """When the next frame ends (``busy``) or the next waiting frame starts [s]; inf when nothing waits."""
        return self.next_t

    def step(self) -> None:
        """Make the event of :meth:`next_event` happen: deliver the frame that ends, or start the winner."""
        cur = self._current
        if cur is not None:
            self._current = None
            self.busy = False
            end = self._free = self._end
            self._refresh()
            if cur[4] is not None:
                self.sent += 1
                cur[4](end, *cur[5])
            return
        start = self.next_t
        if start == math.inf:
            return
        pending = self._pending
        if len(pending) == 1:  # the common case: one frame waits, and next_t is its start
            best = pending.pop()
        else:
            best = None
            for f in pending:
                if f[0] <= start and (best is None or f[1] < best[1] or (f[1] == best[1] and f[2] < best[2])):
                    best = f
            assert best is not None
            pending.remove(best)
        end = self._end = self.next_t = start + best[3]
        self._current = best
        self.busy = True
        self.busy_time += best[3]
        if best[4] is None:  # the foreign node offers its next frame a period after this one was due
            self.foreign_sent += 1
            self._queue_load(best[0] + self._load_period)

    @property
    def idle_since(self) -> float:
        """When the last frame ended [s] (-inf before the first)."""
        return self._free

    def waiting(self) -> int:
        """Frames of ours queued or on the wire (the foreign load's are not counted)."""
        n = sum(1 for f in self._pending if f[4] is not None)
        return n + (1 if self._current is not None and self._current[4] is not None else 0)


class QueuedIO:
    """A FrameIO whose sends go to a :class:`BusSchedule` first and to the real bus when they arrive.

    ``t`` [s] is the moment the owner hands its frames over (the caller sets it before the owner runs);
    receiving goes straight to the wrapped FrameIO. Sends always succeed here: a refusal of the real
    bus is still counted by the wrapped FrameIO when the frame arrives. ``arrived(t)``, when given, is
    told the arrival time [s] of each frame after it went to the real bus.
    """

    def __init__(self, io: Any, schedule: BusSchedule, arrived: Callable[[float], Any] | None = None) -> None:
        self.io = io
        self.schedule = schedule
        self.arrived = arrived
        self.t = 0.0
        self.recv = io.recv
        self.stats = io.stats
        self.bus = io.bus
        self._queue = schedule.queue_args
        self._send = io.send

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Queue one classic 11-bit data frame at ``self.t``."""
        if type(data) is not bytes:
            data = bytes(data)  # the sender may reuse its buffer before the frame goes out
        self._queue(self.t, arbitration_id, data_frame_bits(arbitration_id, data), self._deliver,
                    (arbitration_id, data))
        return True

    def _deliver(self, t: float, arbitration_id: int, data: bytes) -> None:
        self._send(arbitration_id, data)
        if self.arrived is not None:
            self.arrived(t)

    def send_message(self, msg: can.Message) -> bool:
        """Queue any python-can message (error frames win arbitration: they do not take part in it)."""
        prio = -1 if msg.is_error_frame else msg.arbitration_id
        self.schedule.queue(self.t, prio, message_bits(msg), self._deliver_message, msg)
        return True

    def _deliver_message(self, t: float, msg: can.Message) -> None:
        self.io.send_message(msg)
        if self.arrived is not None:
            self.arrived(t)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.io, name)

    def shutdown(self) -> None:
        """Shut the wrapped FrameIO down."""
        self.io.shutdown()


def next_update(t: float, t0: float, period: float) -> float:
    """The first update instant at or after ``t`` [s] on a grid of ``period`` [s] from ``t0`` (``t`` if 0)."""
    if period <= 0:
        return t
    k = math.ceil((t - t0) / period - 1e-9)
    return t0 + k * period

"""Typed, pure encode/decode of the project's frames, from the one DBC (``pendulum.dbc``).

Every bit position, scale and range comes from the DBC as cantools parses it; this module maps record
fields to signals by name (field ``cart_count`` <-> signal ``CartCount``) and adds the CRC that the DBC's
comment defines. ``encode`` refuses out-of-range values, never wraps them; ``decode`` raises
:class:`ProtocolError` whose ``reason`` is a counter key: ``unknown_id``, ``bad_length``, ``bad_crc``,
``bad_value``. Callers count and drop; nothing here touches a bus.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Callable
from dataclasses import astuple, dataclass, fields
from importlib import resources

import cantools
import numpy as np

from hil.errors import ProtocolError
from hil.generated import define

DBC_FILE = "pendulum.dbc"


class NodeState(enum.IntEnum):
    """The heartbeat's State values (the DBC's VAL_ table)."""

    BOOT = 0
    IDLE = 1
    ARMED = 2
    ACTIVE = 3
    STOPPED = 4
    FAULT = 5


@dataclass(frozen=True, slots=True)
class EncoderSample:
    """Encoder node -> controller: raw counts and the 8-bit sample counter."""

    cart_count: int
    pend_count: int
    counter: int


@dataclass(frozen=True, slots=True)
class MotorCommand:
    """Controller -> driver: voltage [V], enable, 4-bit rolling counter, the sample it answers."""

    voltage: float
    enable: bool
    counter: int
    sample_ref: int = 0


@dataclass(frozen=True, slots=True)
class DriverStatus:
    """Driver -> controller: what the driver does now [V, A] and its flags.

    ``current_limited``: the amplifier holds the current at its limit (last, with a default, so that
    positional construction from before the flag existed still means the same).
    """

    applied_voltage: float
    current: float
    enabled: bool
    watchdog_tripped: bool
    fault_latched: bool
    end_stop_neg: bool
    end_stop_pos: bool
    clamped: bool
    counter: int
    rejected_count: int
    current_limited: bool = False


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Any node -> all: node name (``hil``, ``encoder``, ``driver``), its state, an 8-bit counter."""

    node: str
    state: NodeState
    counter: int


Record = EncoderSample | MotorCommand | DriverStatus | Heartbeat
HEARTBEAT_MESSAGES = {"hil": "HeartbeatHil", "encoder": "HeartbeatEncoder", "driver": "HeartbeatDriver"}


def _signal_name(field_name: str) -> str:
    return "".join(part.capitalize() for part in field_name.split("_"))


# Every reason :meth:`Codec.classify` can give for dropping a frame.
DROP_REASONS = ("error_frame", "remote", "extended", "unknown_id", "bad_length", "bad_crc", "bad_value")


def crc8_sae_j1850(data: bytes, *, register: int = 0xFF) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xor-out 0xFF (check("123456789") = 0x4B).

    ``register`` continues a CRC whose earlier bytes were already fed (see :func:`crc8_register`).
    """
    table = _CRC_TABLE
    for byte in data:
        register = table[register ^ byte]
    return register ^ 0xFF


def crc8_register(prefix: bytes) -> int:
    """The CRC-8/SAE-J1850 shift register after feeding ``prefix`` (before the final xor)."""
    return crc8_sae_j1850(prefix) ^ 0xFF


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


@functools.cache
def crc_chunk_table(length: int, offset: int) -> bytes:
    """What the payload bytes ``offset`` and ``offset + 1`` of a ``length``-byte payload add to its CRC-8
    (xor), indexed by their little-endian 16-bit value (one byte's 256 entries at the payload's end).

    The CRC's register step is linear (``table[a ^ b] = table[a] ^ table[b]``), so a byte's share is
    the register after that byte alone, fed from a zero register, then walked through the zero bytes
    after it; the ID bytes and the initial register only add a constant (the CRC of a zero payload).
    """
    def share(position: int) -> np.ndarray:
        out = []
        for b in range(256):
            r = _CRC_TABLE[b]
            for _ in range(length - 1 - position):
                r = _CRC_TABLE[r]
            out.append(r)
        return np.array(out, dtype=np.uint8)

    lo = share(offset)
    if offset + 1 >= length:
        return lo.tobytes()
    return (share(offset + 1)[:, None] ^ lo[None, :]).tobytes()  # [hi * 256 + lo]



@dataclass(frozen=True, slots=True)
class _Field:
    """One signal's place in the payload, compiled from the DBC (little-endian integer signals)."""

    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float

    @property
    def mask(self) -> int:
        return (1 << self.length) - 1

    @property
    def integer(self) -> bool:
        return self.scale == 1 and self.offset == 0


class _MessageCodec:
    """One DBC message compiled to shifts and masks: its record type, signal layout and CRC field.

    cantools parses the DBC; the layout (start bit, length, sign, scale, offset, range of every signal)
    is read from its parse and compiled at load time into one straight-line Python function per
    direction (:meth:`source`): a handful of integer operations per signal with the constants inlined,
    several times faster than ``Message.encode``; the tests check it bit for bit against cantools.
    """

    def __init__(self, message: cantools.database.Message, record: type, fixed: dict[str, object]) -> None:
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.record = record
        self.fixed = fixed
        by_name = {}
        for sig in message.signals:
            if sig.byte_order != "little_endian" or sig.is_float or sig.is_multiplexer or sig.multiplexer_ids:
                raise RuntimeError(f"{message.name}.{sig.name}: only plain little-endian integer signals")
            by_name[sig.name] = _Field(sig.name, sig.start, sig.length, sig.is_signed, float(sig.scale),
                                       float(sig.offset), float(sig.minimum), float(sig.maximum))
        self.crc = by_name.pop("CRC", None)
        self.fields = [f.name for f in fields(record) if f.name not in fixed]
        self.bool_fields = {f.name for f in fields(record) if f.type == "bool"}
        missing = {_signal_name(f) for f in self.fields} - set(by_name)
        if missing:  # pragma: no cover - a DBC/record mismatch is a programming error
            raise RuntimeError(f"{message.name}: DBC lacks signals {missing}")
        self.layout = [(f, by_name[_signal_name(f)]) for f in self.fields]
        self.id_bytes = self.frame_id.to_bytes(2, "big")
        self.crc_register = crc8_register(self.id_bytes)  # the ID bytes never change: feed them once
        names = [f.name for f in fields(record)]
        self.fixed_args = [(names.index(k), v) for k, v in fixed.items()]
        self.decoders = [(f.start, f.mask, f.length if f.signed else 0, attr in self.bool_fields,
                          None if f.integer else (f.scale, f.offset)) for attr, f in self.layout]
        self.crc_clear = ~(self.crc.mask << self.crc.start) if self.crc else -1
        self.crc_tables: dict[str, bytes] = {}  # filled by source(): the chunk tables its CRC expression names
        # encode(rec) -> bytes, decode(data) -> record: generated from the layout above (see source())
        self.encode, self.decode = self._compile()

    def crc_of(self, word: int) -> int:
        """CRC-8 over the ID bytes and the payload ``word`` with its CRC field cleared."""
        return crc8_sae_j1850((word & self.crc_clear).to_bytes(self.length, "little"), register=self.crc_register)

    def source(self) -> str:
        """Python source of this message's ``encode(rec) -> bytes``, ``encode_values(*fields) -> bytes`` (the
        same without a record: a sender's hot path) and ``decode(data) -> record``.

        Generated from the layout: every start bit, mask, scale, offset and limit is a literal; the range
        checks of all signals are one chained comparison (a value that cannot be compared, or any out of
        range, goes to ``refuse``, which names the first bad signal); the CRC is the zero payload's xor one
        chunk-table look-up per 16 payload bits (:meth:`_crc_expr`); the record is built by setting its
        slots. Nothing in it is written by hand per message.
        """
        values = [f"v{n}" for n in range(len(self.layout))]
        checks, parts = [], []
        for n, (_attr, f) in enumerate(self.layout):
            checks.append(f"{f.minimum!r} <= v{n} <= {f.maximum!r}")
            # an offset of 0 and a start of 0 are left out (x - 0.0 is x, for -0.0 too; << 0 is nothing)
            shifted = f"v{n} - {f.offset!r}" if f.offset != 0 else f"v{n}"
            raw = f"int(v{n})" if f.integer else f"round(({shifted}) / {f.scale!r})"
            parts.append(f"(({raw} & {f.mask:#x}) << {f.start})" if f.start else f"({raw} & {f.mask:#x})")
        args = ", ".join(values) + ("," if len(values) == 1 else "")
        body = ["    try:", f"        ok = {' and '.join(checks) or 'True'}", "    except TypeError:",
                "        ok = False", "    if not ok:", f"        refuse(({args}))",
                f"    word = {' | '.join(parts) or '0'}"]
        if self.crc is not None:
            body.append(f"    word |= ({self._crc_expr('word')}) << {self.crc.start}")
        body.append(f"    return word.to_bytes({self.length}, 'little')")
        enc = ["def encode(rec):"] + [f"    v{n} = rec.{attr}" for n, (attr, _f) in enumerate(self.layout)] + body
        enc_values = [f"def encode_values({', '.join(values)}):", *body]

        dec = ["def decode(data):",
               f"    if len(data) != {self.length}:",
               f"        raise ProtocolError({self.name + f' (0x{self.frame_id:03X}): length '!r} + str(len(data))"
               f" + {f', expected {self.length}'!r}, 'bad_length')",
               "    word = int.from_bytes(data, 'little')"]
        if self.crc is not None:
            dec += [f"    if (word >> {self.crc.start}) & {self.crc.mask:#x} != {self._crc_expr('word')}:",
                    f"        raise ProtocolError({f'{self.name} (0x{self.frame_id:03X}): CRC mismatch'!r}, 'bad_crc')"]
        args: list[str] = []
        for n, (attr, f) in enumerate(self.layout):
            dec.append(f"    r{n} = (word >> {f.start}) & {f.mask:#x}" if f.start else f"    r{n} = word & {f.mask:#x}")
            if f.signed:
                dec += [f"    if r{n} >> {f.length - 1}:", f"        r{n} -= {1 << f.length:#x}"]
            if attr in self.bool_fields:
                args.append(f"bool(r{n})")
            elif f.integer:
                args.append(f"r{n}")
            else:  # + 0.0 changes r * scale only where that is -0.0: never for an integer times a positive scale
                args.append(f"r{n} * {f.scale!r}" if f.offset == 0 and f.scale > 0 else
                            f"r{n} * {f.scale!r} + {f.offset!r}")
        for index, value in self.fixed_args:
            args.insert(index, repr(value))
        # the record's slots set straight (its frozen __init__ sets each through object.__setattr__)
        dec.append("    rec = new(record)")
        dec += [f"    set{i}(rec, {a})" for i, a in enumerate(args)]
        dec.append("    return rec")
        return "\n".join(enc + enc_values + dec) + "\n"

    def _crc_expr(self, word: str) -> str:
        """An expression for :meth:`crc_of` of the payload integer ``word`` (its CRC field's bits are masked
        out here, so ``word`` may hold them): the CRC is affine in the payload bits, so it is the CRC of an
        all-zero payload xor one look-up per 16-bit chunk in :func:`crc_chunk_table` (four look-ups for
        eight bytes, where a byte-wise walk takes eight and a loop over ``to_bytes`` more)."""
        assert self.crc is not None
        terms = [str(crc8_sae_j1850(bytes(self.length), register=self.crc_register))]
        for k in range(0, self.length, 2):
            keep = (self.crc_clear >> 8 * k) & (0xFFFF if k + 1 < self.length else 0xFF)
            if keep:
                self.crc_tables[f"crc{k}"] = crc_chunk_table(self.length, k)
                terms.append(f"crc{k}[({word} >> {8 * k}) & {keep:#x}]" if k else f"crc{k}[{word} & {keep:#x}]")
        return " ^ ".join(terms)

    def refuse(self, values: tuple) -> None:
        """Raise :class:`ProtocolError` (``bad_value``) naming the first value of ``values`` (the layout's
        order) that is not a number inside its signal's range."""
        for v, (_attr, f) in zip(values, self.layout):
            if not (isinstance(v, (int, float)) and f.minimum <= v <= f.maximum):
                raise ProtocolError(f"{self.name}.{f.name}: {v!r} is outside [{f.minimum:g}, {f.maximum:g}]",
                                    "bad_value")
        raise ProtocolError(f"{self.name}: values {values!r} refused", "bad_value")  # pragma: no cover

    def _compile(self) -> tuple[Callable[[Record], bytes], Callable[[bytes | bytearray], Record]]:
        names = [f.name for f in fields(self.record)]
        namespace: dict[str, object] = {"ProtocolError": ProtocolError, "record": self.record,
                                        "refuse": self.refuse, "new": object.__new__}
        namespace.update({f"set{i}": getattr(self.record, name).__set__ for i, name in enumerate(names)})
        source = self.source()  # (fills crc_tables)
        namespace.update(self.crc_tables)
        define(source, f"<codec {self.name}>", namespace)
        self.encode_values: Callable[..., bytes] = namespace["encode_values"]  # type: ignore[assignment]
        return namespace["encode"], namespace["decode"]  # type: ignore[return-value]


class Codec:
    """The protocol: load the DBC once, then ``encode(record) -> (id, bytes)`` and ``decode(id, bytes)``."""

    def __init__(self, dbc_text: str | None = None) -> None:
        if dbc_text is None:
            dbc_text = resources.files("hil.protocol").joinpath(DBC_FILE).read_text(encoding="utf-8")
        self.db = cantools.database.load_string(dbc_text, database_format="dbc", strict=True)
        self._by_name: dict[str, _MessageCodec] = {}
        self._by_id: dict[int, _MessageCodec] = {}
        specs: list[tuple[str, type, dict[str, object]]] = [
            ("EncoderSample", EncoderSample, {}),
            ("MotorCommand", MotorCommand, {}),
            ("DriverStatus", DriverStatus, {}),
        ]
        specs += [(msg, Heartbeat, {"node": node}) for node, msg in HEARTBEAT_MESSAGES.items()]
        for name, record, fixed in specs:
            mc = _MessageCodec(self.db.get_message_by_name(name), record, fixed)
            self._by_name[name] = mc
            self._by_id[mc.frame_id] = mc
        # record type -> its message, for the types that have exactly one (not Heartbeat)
        self._by_type = {mc.record: mc for mc in self._by_name.values() if not mc.fixed}

    def frame_id(self, message_name: str) -> int:
        """The arbitration ID of a DBC message by name."""
        return self._by_name[message_name].frame_id

    def period(self, message_name: str) -> float:
        """The DBC's cycle time of a message [s] (GenMsgCycleTime)."""
        return (self._by_name[message_name].message.cycle_time or 0) / 1000.0

    def signal_limits(self, message_name: str, signal_name: str) -> tuple[float, float]:
        """(minimum, maximum) of a signal in physical units, as the DBC defines them."""
        sig = self._by_name[message_name].message.get_signal_by_name(signal_name)
        return float(sig.minimum), float(sig.maximum)

    def signal_bits(self, message_name: str, signal_name: str) -> int:
        """The width of a signal in bits, as the DBC defines it."""
        return int(self._by_name[message_name].message.get_signal_by_name(signal_name).length)

    def received_by(self, *nodes: str) -> frozenset[int]:
        """The IDs of the messages any of ``nodes`` (DBC node names) receives, by the DBC's signal receivers."""
        return frozenset(mc.frame_id for mc in self._by_name.values()
                         if any(set(nodes) & set(sig.receivers) for sig in mc.message.signals))

    @property
    def ids(self) -> dict[str, int]:
        """Message name -> arbitration ID, for every message of the protocol."""
        return {name: mc.frame_id for name, mc in self._by_name.items()}

    def _codec_for(self, rec: Record) -> _MessageCodec:
        if isinstance(rec, Heartbeat):
            try:
                return self._by_name[HEARTBEAT_MESSAGES[rec.node]]
            except KeyError:
                raise ProtocolError(f"no heartbeat message for node {rec.node!r}", "bad_value") from None
        return self._by_name[type(rec).__name__]

    def encode(self, rec: Record) -> tuple[int, bytes]:
        """(arbitration ID, payload) of a record; :class:`ProtocolError` for out-of-range values."""
        mc = self._by_type.get(type(rec)) or self._codec_for(rec)  # a heartbeat's message depends on its node
        return mc.frame_id, mc.encode(rec)

    def encoder(self, record_type: type) -> tuple[int, Callable[[Record], bytes]]:
        """(arbitration ID, ``encode(record) -> payload``) of a record type with one message (not Heartbeat),
        looked up once for a sender's hot path; ``encode`` raises as :meth:`encode` does."""
        mc = self._by_type[record_type]
        return mc.frame_id, mc.encode

    def values_encoder(self, record_type: type) -> tuple[int, Callable[..., bytes]]:
        """As :meth:`encoder`, with ``encode(*fields) -> payload`` taking the record's fields in their order
        (no record built: a sender's hot path); ``encode`` raises as :meth:`encode` does."""
        mc = self._by_type[record_type]
        return mc.frame_id, mc.encode_values

    def crc_bits(self, arbitration_id: int) -> range:
        """The payload bit positions (little-endian bit numbering) of a message's CRC field; empty without one."""
        crc = self._by_id[arbitration_id].crc
        return range(crc.start, crc.start + crc.length) if crc is not None else range(0)

    def reseal(self, arbitration_id: int, data: bytes) -> bytes:
        """``data`` with its CRC field recomputed (a frame altered on purpose that must still pass the CRC)."""
        mc = self._by_id[arbitration_id]
        if mc.crc is None:
            return bytes(data)
        word = int.from_bytes(data, "little")
        word = (word & mc.crc_clear) | (mc.crc_of(word) << mc.crc.start)
        return word.to_bytes(mc.length, "little")

    def classify(self, frame: object) -> tuple[Record | None, str]:
        """(record, ``ok``) for a frame of ours, else (None, why it is dropped).

        ``frame`` is anything with python-can's attribute names (``arbitration_id``, ``data``,
        ``is_error_frame``, ``is_remote_frame``, ``is_extended_id``). Drop reasons: ``error_frame``,
        ``remote``, ``extended`` and :meth:`decode`'s.
        """
        try:  # a python-can Message has all three: read them straight, the getattr defaults are for others
            error, remote, extended = frame.is_error_frame, frame.is_remote_frame, frame.is_extended_id  # type: ignore[attr-defined]
        except AttributeError:
            error, remote, extended = (getattr(frame, a, False) for a in ("is_error_frame", "is_remote_frame",
                                                                           "is_extended_id"))
        if error:
            return None, "error_frame"
        if remote:
            return None, "remote"
        if extended:
            return None, "extended"
        mc = self._by_id.get(frame.arbitration_id)  # type: ignore[attr-defined]
        try:
            if mc is not None and mc.record is not Heartbeat:  # decode's common case, without the call
                return mc.decode(frame.data), "ok"  # type: ignore[attr-defined]
            return self.decode(frame.arbitration_id, frame.data), "ok"  # type: ignore[attr-defined]
        except ProtocolError as err:
            return None, err.reason

    def decode(self, arbitration_id: int, data: bytes | bytearray) -> Record:
        """The record in a frame; :class:`ProtocolError` (with ``reason``) for anything not ours or bad."""
        mc = self._by_id.get(arbitration_id)
        if mc is None:
            raise ProtocolError(f"unknown arbitration ID 0x{arbitration_id:X}", "unknown_id")
        rec = mc.decode(data)
        if mc.record is Heartbeat:  # its state as the enum
            try:
                rec = Heartbeat(rec.node, NodeState(rec.state), rec.counter)
            except ValueError:
                raise ProtocolError(f"heartbeat state {rec.state} out of range", "bad_value") from None
        return rec


def as_tuple(rec: Record) -> tuple:
    """Record fields as a tuple (for logs and comparisons)."""
    return astuple(rec)


_DEFAULT: Codec | None = None


def default_codec() -> Codec:
    """The codec of the packaged DBC, loaded once per process."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = Codec()
    return _DEFAULT

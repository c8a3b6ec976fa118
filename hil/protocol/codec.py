"""Typed, pure encode/decode of the project's frames, from the one DBC (``pendulum.dbc``).

Every byte position comes from the DBC through cantools; this module only maps records to signal
dictionaries (field ``cart_counts`` <-> signal ``CartCount``), and adds the CRC that the DBC's comment
defines. ``encode`` refuses out-of-range values (cantools ``strict``); ``decode`` raises
:class:`ProtocolError` whose ``reason`` is a counter key: ``unknown_id``, ``bad_length``, ``bad_crc``,
``bad_value``. Callers count and drop; nothing here touches a bus.
"""

from __future__ import annotations

import enum
import re
from dataclasses import astuple, dataclass, fields
from importlib import resources
from typing import Union

import cantools

from hil.errors import ProtocolError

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
    """Driver -> controller: what the driver does now [V, A] and its flags."""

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


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """Any node -> all: node name (``hil``, ``encoder``, ``driver``), its state, an 8-bit counter."""

    node: str
    state: NodeState
    counter: int


Record = Union[EncoderSample, MotorCommand, DriverStatus, Heartbeat]
HEARTBEAT_MESSAGES = {"hil": "HeartbeatHil", "encoder": "HeartbeatEncoder", "driver": "HeartbeatDriver"}


def _signal_name(field_name: str) -> str:
    return "".join(part.capitalize() for part in field_name.split("_"))


def _field_name(signal_name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", signal_name).lower()


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, no reflection, xor-out 0xFF (check("123456789") = 0x4B)."""
    crc = 0xFF
    for byte in data:
        crc = _CRC_TABLE[crc ^ byte]
    return crc ^ 0xFF


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ 0x1D) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return table


_CRC_TABLE = _crc_table()


class _MessageCodec:
    """One DBC message: its record type, signal names and (if it has a CRC field) the CRC placement."""

    def __init__(self, message: cantools.database.Message, record: type, fixed: dict[str, object]) -> None:
        self.message = message
        self.frame_id = message.frame_id
        self.length = message.length
        self.record = record
        self.fixed = fixed
        names = {s.name for s in message.signals}
        self.has_crc = "CRC" in names
        self.fields = [f.name for f in fields(record) if f.name not in fixed]
        self.bool_fields = {f.name for f in fields(record) if f.type == "bool"}
        self.signals = [_signal_name(f) for f in self.fields]
        by_name = {s.name: s for s in message.signals}
        self.ranges = [(sig, by_name[sig].minimum, by_name[sig].maximum) for sig in self.signals]
        missing = set(self.signals) - names
        if missing:  # pragma: no cover - a DBC/record mismatch is a programming error
            raise RuntimeError(f"{message.name}: DBC lacks signals {missing}")
        self.id_bytes = self.frame_id.to_bytes(2, "big")
        if self.has_crc:
            zero = {s.name: 0 for s in message.signals}
            base = int.from_bytes(message.encode(zero, scaling=False, strict=False), "little")
            self.crc_placed = [
                int.from_bytes(message.encode({**zero, "CRC": v}, scaling=False, strict=False), "little") ^ base
                for v in range(256)
            ]
            self.crc_mask = self.crc_placed[0xFF]

    def crc_of(self, data: bytes) -> int:
        cleared = (int.from_bytes(data, "little") & ~self.crc_mask).to_bytes(self.length, "little")
        return crc8_sae_j1850(self.id_bytes + cleared)

    def encode(self, rec: Record) -> bytes:
        values = {}
        for f, (sig, lo, hi) in zip(self.fields, self.ranges):
            val = getattr(rec, f)
            if isinstance(val, bool):
                val = int(val)
            # range check here (NaN fails it too), so cantools can skip its slower strict mode
            if not (isinstance(val, (int, float)) and lo <= val <= hi):
                raise ProtocolError(
                    f"{self.message.name}.{sig}: {val!r} is outside [{lo}, {hi}]", "bad_value"
                )
            values[sig] = val
        if self.has_crc:
            values["CRC"] = 0
        try:
            data = self.message.encode(values, strict=False)
        except (cantools.database.EncodeError, ValueError, TypeError) as err:  # pragma: no cover
            raise ProtocolError(f"{self.message.name}: cannot encode {rec!r}: {err}", "bad_value") from err
        if self.has_crc:
            word = int.from_bytes(data, "little") | self.crc_placed[self.crc_of(data)]
            data = word.to_bytes(self.length, "little")
        return data

    def decode(self, data: bytes) -> Record:
        if len(data) != self.length:
            raise ProtocolError(
                f"{self.message.name} (0x{self.frame_id:03X}): length {len(data)}, expected {self.length}",
                "bad_length",
            )
        raw = self.message.decode(data, decode_choices=False, scaling=True)
        if self.has_crc and raw["CRC"] != self.crc_of(data):
            raise ProtocolError(f"{self.message.name} (0x{self.frame_id:03X}): CRC mismatch", "bad_crc")
        kwargs = dict(self.fixed)
        for f, sig in zip(self.fields, self.signals):
            kwargs[f] = bool(raw[sig]) if f in self.bool_fields else raw[sig]
        return self.record(**kwargs)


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

    def frame_id(self, message_name: str) -> int:
        """The arbitration ID of a DBC message by name."""
        return self._by_name[message_name].frame_id

    def period(self, message_name: str) -> float:
        """The DBC's cycle time of a message [s] (GenMsgCycleTime)."""
        return (self._by_name[message_name].message.cycle_time or 0) / 1000.0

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
        mc = self._codec_for(rec)
        return mc.frame_id, mc.encode(rec)

    def classify(self, frame: object) -> tuple[Record | None, str]:
        """(record, ``ok``) for a frame of ours, else (None, why it is dropped).

        ``frame`` is anything with python-can's attribute names (``arbitration_id``, ``data``,
        ``is_error_frame``, ``is_remote_frame``, ``is_extended_id``). Drop reasons: ``error_frame``,
        ``remote``, ``extended`` and :meth:`decode`'s.
        """
        if getattr(frame, "is_error_frame", False):
            return None, "error_frame"
        if getattr(frame, "is_remote_frame", False):
            return None, "remote"
        if getattr(frame, "is_extended_id", False):
            return None, "extended"
        try:
            return self.decode(frame.arbitration_id, frame.data), "ok"
        except ProtocolError as err:
            return None, err.reason

    def decode(self, arbitration_id: int, data: bytes | bytearray) -> Record:
        """The record in a frame; :class:`ProtocolError` (with ``reason``) for anything not ours or bad."""
        mc = self._by_id.get(arbitration_id)
        if mc is None:
            raise ProtocolError(f"unknown arbitration ID 0x{arbitration_id:X}", "unknown_id")
        rec = mc.decode(bytes(data))
        if isinstance(rec, Heartbeat):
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

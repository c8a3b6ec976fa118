"""The CAN protocol: the DBC both sides load, and the typed codec around it."""

from hil.protocol.codec import (
    DROP_REASONS,
    Codec,
    DriverStatus,
    EncoderSample,
    Heartbeat,
    MotorCommand,
    NodeState,
    Record,
    crc8_sae_j1850,
    default_codec,
)
from hil.protocol.counters import RollingCounter, next_counter

__all__ = [
    "DROP_REASONS",
    "Codec",
    "DriverStatus",
    "EncoderSample",
    "Heartbeat",
    "MotorCommand",
    "NodeState",
    "Record",
    "RollingCounter",
    "crc8_sae_j1850",
    "default_codec",
    "next_counter",
]

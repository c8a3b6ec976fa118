"""The CAN protocol: the DBC both sides load, the typed codec around it, counters, and the IDs each side takes."""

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
from hil.protocol.ids import all_ids, controller_ids, rig_ids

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
    "all_ids",
    "controller_ids",
    "crc8_sae_j1850",
    "default_codec",
    "next_counter",
    "rig_ids",
]

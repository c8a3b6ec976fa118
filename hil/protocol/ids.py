"""The IDs each side of the bus takes, from the DBC's receivers: what the kernel filters and FrameIO pass.

The controller (``HIL``) takes what the DBC addresses to it, and its own command ID as well: a
MotorCommand it did not send is a foreign sender, which it must see to stop. The rig (``ENCODER`` and
``DRIVER``) takes what the DBC addresses to either node.
"""

from __future__ import annotations

from hil.protocol.codec import Codec


def controller_ids(codec: Codec) -> frozenset[int]:
    """IDs the controller process receives."""
    return codec.received_by("HIL") | {codec.frame_id("MotorCommand")}


def rig_ids(codec: Codec) -> frozenset[int]:
    """IDs the rig (encoder node and motor driver) receives."""
    return codec.received_by("ENCODER", "DRIVER")


def all_ids(codec: Codec) -> frozenset[int]:
    """Every ID of the protocol (a bring-up listener takes them all)."""
    return frozenset(codec.ids.values())

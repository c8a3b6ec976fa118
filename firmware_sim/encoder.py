"""The encoder node's firmware behaviour: quantise the true cart position and pendulum angle to counts."""

from __future__ import annotations

import math

from hil.params import Encoders
from hil.protocol import default_codec

# the EncoderSample's count fields (the DBC); hardware counters wrap at this width
COUNT_BITS = default_codec().signal_bits("EncoderSample", "CartCount")


_HALF, _FULL = 1 << (COUNT_BITS - 1), 1 << COUNT_BITS


def wrap_signed(value: int, bits: int = COUNT_BITS) -> int:
    """``value`` wrapped into the signed range of ``bits`` bits, as a hardware counter does."""
    half = 1 << (bits - 1)
    return ((value + half) % (1 << bits)) - half


def to_counts(enc: Encoders, x: float, theta: float) -> tuple[int, int]:
    """(cart counts, pendulum counts) an ideal incremental encoder reads at x [m], theta [rad].

    The inverse of the calibration x = sign * counts * res + offset, floored to whole counts and wrapped
    as :func:`wrap_signed` does at the DBC's count width (written out: this runs every sample).
    """
    floor = math.floor
    cart = floor((x - enc.cart_offset_m) / (enc.cart_sign * enc.cart_m_per_count))
    pend = floor((theta - enc.pend_offset_rad) / (enc.pend_sign * enc.pend_rad_per_count))
    return ((cart + _HALF) % _FULL) - _HALF, ((pend + _HALF) % _FULL) - _HALF

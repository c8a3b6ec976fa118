"""The CAN codec: lossless within resolution, refuses out-of-range values, drops bad frames with a reason."""

from __future__ import annotations

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.errors import ProtocolError
from hil.protocol import (
    DriverStatus,
    EncoderSample,
    Heartbeat,
    MotorCommand,
    NodeState,
    crc8_sae_j1850,
    default_codec,
)
from hil.protocol.codec import as_tuple

codec = default_codec()
i24 = st.integers(-(2**23), 2**23 - 1)
volts = st.floats(-30.0, 30.0, allow_nan=False)
amps = st.floats(-30.0, 30.0, allow_nan=False)

encoder_samples = st.builds(EncoderSample, i24, i24, st.integers(0, 255))
commands = st.builds(MotorCommand, volts, st.booleans(), st.integers(0, 15), st.integers(0, 255))
statuses = st.builds(DriverStatus, volts, amps, st.booleans(), st.booleans(), st.booleans(), st.booleans(),
                     st.booleans(), st.booleans(), st.integers(0, 15), st.integers(0, 255), st.booleans())
heartbeats = st.builds(Heartbeat, st.sampled_from(["hil", "encoder", "driver"]), st.sampled_from(list(NodeState)),
                       st.integers(0, 255))


def test_crc_is_crc8_sae_j1850():
    assert crc8_sae_j1850(b"123456789") == 0x4B  # the catalogue check value


def test_golden_frames():
    assert codec.encode(EncoderSample(12345, -300, 7)) == (0x110, bytes.fromhex("393000d4feff07cb"))
    assert codec.encode(MotorCommand(-3.21, True, 5, 200)) == (0x101, bytes.fromhex("76f351c8000000d6"))
    assert codec.encode(Heartbeat("driver", NodeState.ACTIVE, 9)) == (0x711, bytes.fromhex("0309"))


@given(encoder_samples)
def test_encoder_samples_round_trip_exactly(rec):
    assert codec.decode(*codec.encode(rec)) == rec


@given(commands)
def test_commands_round_trip_within_a_millivolt(rec):
    out = codec.decode(*codec.encode(rec))
    assert abs(out.voltage - rec.voltage) <= 0.0005 + 1e-12
    assert (out.enable, out.counter, out.sample_ref) == (rec.enable, rec.counter, rec.sample_ref)


@given(statuses)
def test_statuses_round_trip_within_resolution(rec):
    out = codec.decode(*codec.encode(rec))
    assert abs(out.applied_voltage - rec.applied_voltage) <= 0.0005 + 1e-12
    assert abs(out.current - rec.current) <= 0.0005 + 1e-12
    assert out.counter == rec.counter and out.rejected_count == rec.rejected_count
    assert (out.enabled, out.fault_latched, out.end_stop_pos) == (rec.enabled, rec.fault_latched, rec.end_stop_pos)
    assert out.current_limited == rec.current_limited


def test_current_limited_is_bit_38_of_driver_status():
    """The flag sits between Clamped (bit 37) and the counter (bits 40-43); bit 39 stays spare."""
    base = DriverStatus(1.0, 2.0, True, False, False, False, False, False, 3, 4)
    arb, plain = codec.encode(base)
    _, flagged = codec.encode(DriverStatus(1.0, 2.0, True, False, False, False, False, False, 3, 4, True))
    word = int.from_bytes(plain, "little") ^ int.from_bytes(flagged, "little")
    assert word & ((1 << 56) - 1) == 1 << 38  # only bit 38 differs outside the CRC byte
    assert codec.decode(arb, flagged).current_limited and not codec.decode(arb, plain).current_limited


@given(heartbeats)
def test_heartbeats_round_trip(rec):
    assert codec.decode(*codec.encode(rec)) == rec


@given(st.one_of(encoder_samples, commands, statuses, heartbeats))
def test_compiled_layout_writes_the_same_bits_as_cantools(rec):
    arb, data = codec.encode(rec)
    msg = codec.db.get_message_by_frame_id(arb)
    ref = msg.decode(data, decode_choices=False)
    again = msg.encode(ref, strict=True)
    assert again == data  # cantools re-encodes our bytes (CRC included) to the same bytes


@given(st.floats(30.0005, 1e9) | st.floats(-1e9, -30.0005) | st.just(float("nan")) | st.just(float("inf")))
def test_out_of_range_voltages_are_refused_not_wrapped(v):
    with pytest.raises(ProtocolError) as err:
        codec.encode(MotorCommand(v, True, 0, 0))
    assert err.value.reason == "bad_value" and "MotorCommand.Voltage" in str(err.value)


@pytest.mark.parametrize("rec", [EncoderSample(2**23, 0, 0), EncoderSample(0, 0, 256), MotorCommand(0.0, True, 16, 0)])
def test_out_of_range_integers_are_refused(rec):
    with pytest.raises(ProtocolError, match="outside"):
        codec.encode(rec)


@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_any_frame_decodes_or_fails_with_a_counted_reason(arb, data):
    try:
        codec.decode(arb, data)
    except ProtocolError as err:
        assert err.reason in {"unknown_id", "bad_length", "bad_crc", "bad_value"}


@given(encoder_samples, st.integers(0, 63))
def test_a_single_bit_flip_breaks_the_crc(rec, bit):
    arb, data = codec.encode(rec)
    flipped = bytearray(data)
    flipped[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ProtocolError) as err:
        codec.decode(arb, bytes(flipped))
    assert err.value.reason == "bad_crc"


def test_wrong_length_and_unknown_id_reasons():
    arb, data = codec.encode(MotorCommand(1.0, True, 1, 0))
    with pytest.raises(ProtocolError) as err:
        codec.decode(arb, data[:7])
    assert err.value.reason == "bad_length"
    with pytest.raises(ProtocolError) as err:
        codec.decode(0x7FF, data)
    assert err.value.reason == "unknown_id"


def test_the_dbc_documents_ids_periods_and_units():
    db = cantools.database.load_file("hil/protocol/pendulum.dbc")
    names = {m.name for m in db.messages}
    assert {"EncoderSample", "MotorCommand", "DriverStatus", "HeartbeatHil", "HeartbeatEncoder",
            "HeartbeatDriver"} <= names
    for m in db.messages:
        assert m.comment and m.cycle_time, m.name
    assert db.get_message_by_name("MotorCommand").get_signal_by_name("Voltage").unit == "V"
    assert codec.period("EncoderSample") == 0.001 and codec.period("DriverStatus") == 0.01


@given(encoder_samples, st.integers(0, 55))
def test_reseal_makes_an_altered_frame_pass_the_crc_again(rec, bit):
    arb, data = codec.encode(rec)
    altered = bytearray(data)
    altered[bit // 8] ^= 1 << (bit % 8)  # a payload bit, not the CRC byte
    resealed = codec.reseal(arb, bytes(altered))
    assert resealed[:7] == bytes(altered[:7])
    codec.decode(arb, resealed)  # no ProtocolError: the CRC holds


def test_crc_bits_name_the_field_that_the_crc_check_reads():
    """Flipping a bit inside crc_bits breaks only the CRC (reseal mends it); heartbeats have none."""
    for rec in (EncoderSample(5, -7, 3), MotorCommand(1.5, True, 2, 9)):
        arb, data = codec.encode(rec)
        bits = codec.crc_bits(arb)
        assert len(bits) == 8 and bits.stop <= 8 * len(data)
        for k in bits:
            altered = bytearray(data)
            altered[k // 8] ^= 1 << (k % 8)
            with pytest.raises(ProtocolError, match="CRC"):
                codec.decode(arb, bytes(altered))
            assert codec.reseal(arb, bytes(altered)) == data
    assert codec.crc_bits(codec.frame_id("HeartbeatHil")) == range(0)


# -- the generated fast path against cantools and the reference CRC ---------------------------------------

OUR_IDS = sorted(codec.ids.values())


def reference_crc(arb: int, data: bytes) -> int:
    """CRC-8/SAE-J1850 over the two ID bytes and the payload with its CRC field zeroed (the DBC's comment)."""
    bits = codec.crc_bits(arb)
    word = int.from_bytes(data, "little") & ~(((1 << len(bits)) - 1) << bits.start)
    return crc8_sae_j1850(arb.to_bytes(2, "big") + word.to_bytes(len(data), "little"))


@given(st.one_of(encoder_samples, commands, statuses, heartbeats))
def test_the_generated_encoder_seals_every_frame_with_the_reference_crc(rec):
    arb, data = codec.encode(rec)
    bits = codec.crc_bits(arb)
    if bits:
        assert (int.from_bytes(data, "little") >> bits.start) & 0xFF == reference_crc(arb, data)


@given(st.sampled_from(OUR_IDS), st.binary(min_size=8, max_size=8))
def test_the_generated_decoder_reads_every_signal_as_cantools_does(arb, payload):
    """Any payload, resealed with the reference CRC: each field equals cantools' decode of that signal."""
    msg = codec.db.get_message_by_frame_id(arb)
    data = payload[: msg.length]
    if codec.crc_bits(arb):
        bits = codec.crc_bits(arb)
        word = int.from_bytes(data, "little") & ~(0xFF << bits.start)
        data = (word | reference_crc(arb, data) << bits.start).to_bytes(msg.length, "little")
    ref = msg.decode(data, decode_choices=False, scaling=True)
    try:
        rec = codec.decode(arb, data)
    except ProtocolError as err:  # only a heartbeat state outside the enum may be refused
        assert err.reason == "bad_value" and ref["State"] not in set(NodeState)
        return
    for name, value in ref.items():
        if name == "CRC":
            continue
        field = "".join("_" + ch.lower() if ch.isupper() else ch for ch in name).lstrip("_")
        assert getattr(rec, field) == value, name  # bit for bit: the same float


@given(st.one_of(encoder_samples, commands, statuses))
def test_the_values_encoder_writes_the_bytes_the_record_encoder_writes(rec):
    arb, encode_values = codec.values_encoder(type(rec))
    assert (arb, encode_values(*as_tuple(rec))) == codec.encode(rec)


@given(st.one_of(encoder_samples, commands, statuses, heartbeats))
def test_a_decoded_record_is_an_ordinary_record(rec):
    """Built by setting its slots, it still equals, hashes and prints as one built by its constructor."""
    out = codec.decode(*codec.encode(rec))
    same = type(out)(*as_tuple(out))
    assert out == same and hash(out) == hash(same) and repr(out) == repr(same)
    with pytest.raises(AttributeError):
        out.counter = 1  # type: ignore[misc]  # still frozen


@pytest.mark.parametrize("bad", [None, "1.0", 1j, [1.0]])
def test_values_that_are_not_numbers_are_refused_with_a_reason(bad):
    _, encode_values = codec.values_encoder(MotorCommand)
    for values in ((bad, True, 0, 0), (0.0, True, bad, 0)):
        with pytest.raises(ProtocolError) as err:
            encode_values(*values)
        assert err.value.reason == "bad_value"
        assert ("Voltage" if values[0] is bad else "Counter") in str(err.value)
    with pytest.raises(ProtocolError, match=r"MotorCommand\.SampleRef"):
        codec.encode(MotorCommand(0.0, True, 0, 256))

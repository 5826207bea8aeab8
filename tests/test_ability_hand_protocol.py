"""The Ability Hand UART codec: checksums, byte stuffing, FSR packing, commands, replies, units, the FSR force
conversion and the streaming decoder. (tests/test_ability_hand_maker_client.py checks the same codec against
PSYONIC's own client.)"""

import math
import struct

import numpy as np
import pytest

from vitadrake.hardware import ability_hand_protocol as ahp

POSITIONS = (0.5, 1.0, 1.5, 0.2, 0.3, -1.2)
FSR = tuple((100 + 137 * i) % 4096 for i in range(30))


# -- checksum and stuffing ----------------------------------------------------------------------------------


def test_hand_computed_checksum():
    # read-only, variant 1, no data: 0x50 + 0xA0 = 0xF0 = 240; (-240) & 0xFF = 16 = 0x10
    payload = ahp.encode_command("read_only", None, 1)
    assert payload == bytes([0x50, 0xA0, 0x10])
    # the maker's connection probe, read-only variant 3: 0x50 + 0xA2 = 0xF2 -> 0x0E
    assert ahp.encode_command("read_only", variant=3) == bytes([0x50, 0xA2, 0x0E])
    # position 10 deg on the index: round(10 * 32767 / 150) = 2184 = 0x0888; 0x50 + 0x10 + 0x88 + 0x08 = 0xF0
    payload = ahp.encode_command("position", [10, 0, 0, 0, 0, 0], 1, unit="deg")
    assert payload == bytes([0x50, 0x10, 0x88, 0x08] + [0] * 10 + [0x10])
    assert ahp.checksum(b"\x01\x02\x03") == 0xFA
    assert ahp.checksum(b"") == 0
    assert ahp.checksum_ok(payload)
    assert not ahp.checksum_ok(payload[:-1] + bytes([0x11]))


def test_stuffing_of_delimiter_and_escape():
    assert ahp.stuff(b"\x01\x7e\x02\x7d\x03") == b"\x01\x7d\x5e\x02\x7d\x5d\x03"
    assert ahp.unstuff(b"\x01\x7d\x5e\x02\x7d\x5d\x03") == b"\x01\x7e\x02\x7d\x03"
    data = bytes(range(256))
    assert ahp.unstuff(ahp.stuff(data)) == data
    framed = ahp.frame(data)
    assert framed[0] == framed[-1] == 0x7E and 0x7E not in framed[1:-1]
    for bad in (b"\x01\x7e", b"\x7d", b"\x7d\x00"):
        with pytest.raises(ValueError, match="data"):
            ahp.unstuff(bad)


def test_frame_with_0x7e_and_0x7d_inside_round_trips_through_decoder():
    # a position whose counts are 0x7E7D puts both special bytes into the payload
    counts = 0x7D7E
    rad = math.radians(counts / ahp.POSITION_SCALE)
    payload = ahp.encode_command("position", [rad, 0, 0, 0, 0, 0], 1)
    assert payload[2:4] == b"\x7e\x7d"
    wire = ahp.frame(payload)
    assert wire.count(0x7E) == 2 and b"\x7d\x5e\x7d\x5d" in wire
    dec = ahp.FrameDecoder("command")
    assert dec.feed(wire) == [payload]
    assert dec.bad_frames == 0
    assert ahp.decode_command(payload).counts[0] == counts


# -- FSR --------------------------------------------------------------------------------------------------------


def test_fsr_hand_worked_example():
    # v0 = 0x123, v1 = 0x456: b0 = 0x23, b1 = 0x01 | (0x6 << 4) = 0x61, b2 = 0x456 >> 4 = 0x45
    packed = ahp.pack_fsr([0x123, 0x456] + [0] * 28)
    assert packed[:3] == bytes([0x23, 0x61, 0x45])
    assert packed[3:] == bytes(42)
    assert ahp.unpack_fsr(packed)[:2] == (0x123, 0x456)


@pytest.mark.parametrize("values", [
    [0] * 30, [4095] * 30, [0, 4095] * 15, [4095, 0] * 15, list(FSR), [(i * 977) % 4096 for i in range(30)]])
def test_fsr_round_trip(values):
    packed = ahp.pack_fsr(values)
    assert len(packed) == 45
    assert ahp.unpack_fsr(packed) == tuple(values)


def test_fsr_validation():
    with pytest.raises(ValueError, match=r"values\[3\].*0\.\.4095"):
        ahp.pack_fsr([0, 0, 0, 4096] + [0] * 26)
    with pytest.raises(ValueError, match=r"values\[0\]"):
        ahp.pack_fsr([-1] + [0] * 29)
    with pytest.raises(ValueError, match=r"values\[1\]"):
        ahp.pack_fsr([0, 1.5] + [0] * 28)
    with pytest.raises(ValueError, match="values: expected 30"):
        ahp.pack_fsr([0] * 29)
    with pytest.raises(ValueError, match="data: expected 45"):
        ahp.unpack_fsr(bytes(44))


# -- commands -------------------------------------------------------------------------------------------------


COMMAND_VALUES = {"position": POSITIONS, "velocity": (1.0, -2.0, 0.5, 0.0, 3.0, -0.25),
                  "torque": (0.1, -0.2, 0.5, 0.0, 1.0, -1.5), "duty": (10.0, -20.0, 100.0, -100.0, 0.0, 33.3)}
HALF_COUNT = {"position": math.radians(0.5 / ahp.POSITION_SCALE), "velocity": math.radians(0.5 / ahp.VELOCITY_SCALE),
              "torque": 0.5 / ahp.CURRENT_SCALE, "duty": 0.5 * 100 / ahp.DUTY_LIMIT}


@pytest.mark.parametrize("variant", [1, 2, 3])
@pytest.mark.parametrize("kind", ["position", "velocity", "torque", "duty"])
def test_motion_command_round_trip(kind, variant):
    values = COMMAND_VALUES[kind]
    payload = ahp.encode_command(kind, values, variant)
    assert len(payload) == 15 and payload[0] == 0x50
    assert payload[1] == ahp.COMMAND_KINDS[kind] + variant - 1
    assert ahp.checksum_ok(payload)
    cmd = ahp.decode_command(payload)
    assert (cmd.kind, cmd.variant, cmd.header, cmd.is_motion) == (kind, variant, payload[1], True)
    assert cmd.values == pytest.approx(values, abs=HALF_COUNT[kind])


@pytest.mark.parametrize("variant", [1, 2, 3])
def test_read_only_command_carries_no_data(variant):
    payload = ahp.encode_command("read_only", variant=variant)
    assert payload == bytes([0x50, 0xA0 + variant - 1, ahp.checksum([0x50, 0xA0 + variant - 1])])
    cmd = ahp.decode_command(payload)
    assert (cmd.kind, cmd.variant, cmd.values, cmd.is_motion) == ("read_only", variant, (), False)
    with pytest.raises(ValueError, match="read-only command carries no data"):
        ahp.encode_command("read_only", [0] * 6, variant)
    with pytest.raises(ValueError, match="read_only command .* is 3 bytes, got 15"):
        ahp.decode_command(bytes([0x50, 0xA0] + [0] * 12 + [0x10]))   # the old 15-byte form


def test_units_of_torque_and_duty():
    # torque: A x 620.606079; duty: percent -100..100 onto -3546..3546
    counts = struct.unpack("<6h", ahp.encode_command("torque", [1.0, -0.5, 0, 0, 0, 0.01])[2:14])
    assert counts == (621, -310, 0, 0, 0, 6)
    counts = struct.unpack("<6h", ahp.encode_command("duty", [100, -100, 50, 0, 1, -25])[2:14])
    assert counts == (3546, -3546, 1773, 0, 35, -886)
    with pytest.raises(ValueError, match=r"values\[2\].*-100\.\.100"):
        ahp.encode_command("duty", [0, 0, 100.5, 0, 0, 0])
    assert ahp.counts_to_amps(621) == pytest.approx(621 / 620.606079)


def test_register_and_grip_messages():
    read = ahp.encode_register_read(0x1234)
    assert read == bytes([0x50, 0xDA, 0x34, 0x12, 0, 0, ahp.checksum([0x50, 0xDA, 0x34, 0x12])])
    cmd = ahp.decode_command(read)
    assert (cmd.kind, cmd.variant, cmd.values, cmd.is_motion) == ("register_read", None, (0x1234,), False)
    write = ahp.encode_register_write(46, -7)
    assert len(write) == 11 and write[2:10] == struct.pack("<ii", 46, -7) and ahp.checksum_ok(write)
    assert ahp.decode_command(write).values == (46, -7)
    grip = ahp.encode_grip(3, 0x80)
    assert grip == bytes([0x50, 0x1D, 3, 0x80, ahp.checksum([0x50, 0x1D, 3, 0x80])])
    cmd = ahp.decode_command(grip)
    assert (cmd.kind, cmd.values, cmd.is_motion) == ("grip", (3, 0x80), True)
    with pytest.raises(ValueError, match="register: expected an int32"):
        ahp.encode_register_read(2**31)
    with pytest.raises(ValueError, match="speed: expected a speed byte"):
        ahp.encode_grip(1, 256)
    with pytest.raises(ValueError, match="grip command .* is 5 bytes, got 4"):
        ahp.decode_command(grip[:-2] + bytes([ahp.checksum(grip[:-2])]))


def test_command_units_rad_and_deg_agree():
    deg = [10, 20, 30, 40, 50, -60]
    assert ahp.encode_command("position", deg, 1, unit="deg") == ahp.encode_command(
        "position", [math.radians(d) for d in deg], 1)
    counts = struct.unpack("<6h", ahp.encode_command("position", deg, 1, unit="deg")[2:14])
    assert counts == tuple(round(d * 32767 / 150) for d in deg)


def test_command_validation():
    with pytest.raises(ValueError, match="kind"):
        ahp.encode_command("grip", POSITIONS, 1)
    with pytest.raises(ValueError, match="variant"):
        ahp.encode_command("position", POSITIONS, 4)
    with pytest.raises(ValueError, match="variant"):
        ahp.encode_command("position", POSITIONS, 0)
    with pytest.raises(ValueError, match="values: expected 6"):
        ahp.encode_command("position", POSITIONS[:5], 1)
    with pytest.raises(ValueError, match=r"values\[2\].*int16"):
        ahp.encode_command("position", [0, 0, 151, 0, 0, 0], 1, unit="deg")
    with pytest.raises(ValueError, match=r"values\[0\].*int16"):
        ahp.encode_command("position", [-2.7, 0, 0, 0, 0, 0], 1)  # -154.7 deg
    with pytest.raises(ValueError, match=r"values\[1\].*finite"):
        ahp.encode_command("position", [0, math.nan, 0, 0, 0, 0], 1)
    with pytest.raises(ValueError, match=r"values\[5\].*int16"):
        ahp.encode_command("torque", [0, 0, 0, 0, 0, 60.0], 1)   # 37236 counts
    with pytest.raises(ValueError, match=r"values\[0\]: expected a number"):
        ahp.encode_command("torque", ["a lot", 0, 0, 0, 0, 0], 1)
    with pytest.raises(ValueError, match="unit"):
        ahp.encode_command("position", POSITIONS, 1, unit="grad")
    with pytest.raises(ValueError, match="values"):
        ahp.encode_command("position", None, 1)
    good = ahp.encode_command("position", POSITIONS, 1)
    with pytest.raises(ValueError, match="checksum"):
        ahp.decode_command(good[:-1] + bytes([(good[-1] + 1) & 0xFF]))
    with pytest.raises(ValueError, match="15 bytes"):
        ahp.decode_command(good[:-2])
    with pytest.raises(ValueError, match="address 0x51"):
        ahp.decode_command(b"\x51" + good[1:])
    with pytest.raises(ValueError, match="header"):
        ahp.decode_command(good[:1] + b"\x13" + good[2:])


# -- replies --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", [1, 2, 3])
@pytest.mark.parametrize("base", [0x10, 0x20, 0x30, 0x40, 0xA0])
def test_reply_round_trip(base, variant):
    header = base + variant - 1
    currents = (0.1, -0.2, 0.3, -0.4, 0.5, -0.6)
    velocities = (0.5, -1.0, 2.0, 0.0, 0.25, -3.0)
    fsr = None if variant == 3 else FSR
    payload = ahp.encode_reply(header, POSITIONS, currents=currents, velocities=velocities, fsr=fsr, status=-90)
    assert len(payload) == {1: 72, 2: 72, 3: 39}[variant]
    assert payload[0] == header and ahp.checksum_ok(payload)
    assert payload[-2] == 0xA6   # -90 as a signed byte
    reply = ahp.decode_reply(payload)
    assert (reply.header, reply.variant, reply.status) == (header, variant, -90)
    assert reply.positions == pytest.approx(POSITIONS, abs=math.radians(0.5 / ahp.POSITION_SCALE))
    if variant in (1, 3):
        assert reply.currents == pytest.approx(currents, abs=0.5 / ahp.CURRENT_SCALE)
    else:
        assert reply.currents is None
    if variant in (2, 3):
        # a reply's velocity counts are four times finer than a command's
        assert reply.velocities == pytest.approx(velocities, abs=math.radians(0.5 / ahp.REPLY_VELOCITY_SCALE))
    else:
        assert reply.velocities is None
    assert reply.fsr == fsr
    # and through the wire
    dec = ahp.FrameDecoder("reply")
    assert dec.feed(ahp.frame(payload)) == [payload]


def test_reply_layout_variant_1():
    payload = ahp.encode_reply(0xA0, [math.radians(150 * 100 / 32767)] + [0] * 5,
                               currents=[7 / ahp.CURRENT_SCALE, 0, 0, 0, 0, 0], fsr=[0x123, 0x456] + [0] * 28,
                               status=0x02)
    assert payload[1:5] == struct.pack("<hh", 100, 7)
    assert payload[25:28] == bytes([0x23, 0x61, 0x45])
    assert payload[70] == 0x02
    assert payload[71] == (-sum(payload[:71])) & 0xFF


def test_reply_layout_variant_3_interleaves_position_and_current_then_lists_velocities():
    deg = [10.0, 20.0, 30.0, 40.0, 50.0, -60.0]
    amps = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    deg_s = [100.0, -200.0, 300.0, 0.0, 5.0, -700.0]
    payload = ahp.encode_reply(0xA2, [math.radians(d) for d in deg], currents=amps,
                               velocities=[math.radians(v) for v in deg_s], status=-1)
    values = struct.unpack("<12h6hb", payload[1:38])
    assert values[0:12:2] == tuple(round(d * 32767 / 150) for d in deg)
    assert values[1:12:2] == tuple(round(a * 620.606079) for a in amps)
    assert values[12:18] == tuple(round(v * 4 * 32767 / 3000) for v in deg_s)   # x (3000 / 32767) / 4 deg/s
    assert values[18] == -1 and len(payload) == 39
    with pytest.raises(ValueError, match=r"velocities\[0\].*int16"):
        ahp.encode_reply(0xA2, [0] * 6, velocities=[math.radians(751)] + [0] * 5)   # beyond the reply's range


def test_reply_validation():
    with pytest.raises(ValueError, match="fsr"):
        ahp.encode_reply(0xA0, POSITIONS)
    with pytest.raises(ValueError, match="fsr"):
        ahp.encode_reply(0xA2, POSITIONS, fsr=FSR)
    with pytest.raises(ValueError, match="header"):
        ahp.encode_reply(0xA3, POSITIONS)
    with pytest.raises(ValueError, match=r"positions\[1\]"):
        ahp.encode_reply(0xA2, [0, 3.0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="positions: expected 6"):
        ahp.encode_reply(0xA2, [0] * 7)
    with pytest.raises(ValueError, match="status: expected the signed collision byte"):
        ahp.encode_reply(0xA2, POSITIONS, status=128)
    good = ahp.encode_reply(0xA0, POSITIONS, fsr=FSR)
    with pytest.raises(ValueError, match="72 bytes"):
        ahp.decode_reply(good[:-1])
    with pytest.raises(ValueError, match="checksum"):
        ahp.decode_reply(good[:-1] + bytes([(good[-1] + 1) & 0xFF]))
    with pytest.raises(ValueError, match="header"):
        ahp.decode_reply(b"\x55" + good[1:])


# -- FSR force ------------------------------------------------------------------------------------------------


def test_fsr_force_is_the_makers_conversion_and_its_inverse_gives_the_counts_back():
    # By hand: D = 150 -> V = 0.120849609; 33000 / V = 273066.7; 121591 / 283066.7 + 0.878894 = 1.30845 N
    assert ahp.fsr_force_n(150) == pytest.approx(1.30845, abs=1e-5)
    assert ahp.fsr_force_n(0) == 0.0
    assert ahp.fsr_force_n(1) == pytest.approx(ahp.FSR_C2, abs=0.01)   # any reading is at least ~0.88 N
    assert ahp.FSR_FORCE_MAX_N == pytest.approx(6.958, abs=1e-3)
    counts = np.arange(1, 4096)
    forces = ahp.fsr_force_n(counts)
    assert np.all(np.diff(forces) > 0)                                   # monotone: invertible
    np.testing.assert_allclose(ahp.fsr_counts_from_force(forces), counts, atol=1e-6)
    assert ahp.fsr_counts_from_force(ahp.FSR_C2) == 0.0 and ahp.fsr_counts_from_force(0.3) == 0.0
    assert ahp.fsr_counts_from_force(7.0) > 4095 and ahp.fsr_counts_from_force(50.0) == math.inf  # saturated
    with pytest.raises(ValueError, match="counts"):
        ahp.fsr_force_n(-1)
    with pytest.raises(ValueError, match="force_n"):
        ahp.fsr_counts_from_force(math.nan)


def test_contact_force_is_the_conversion_above_an_unloaded_sensor():
    # 12.1591 D / (4096 + D): 0 at 0 counts, ~337 counts per newton near 0, 0.43 N at 150, 6.08 N at 4095
    assert ahp.fsr_contact_force_n(0) == 0.0
    assert ahp.fsr_contact_force_n(150) == pytest.approx(ahp.fsr_force_n(150) - ahp.FSR_C2)
    assert ahp.fsr_contact_force_n(150) == pytest.approx(12.1591 * 150 / 4246, rel=1e-6) == pytest.approx(0.4295, abs=1e-4)
    assert ahp.fsr_contact_force_n(4095) == pytest.approx(ahp.FSR_FORCE_MAX_N - ahp.FSR_C2)
    counts = np.arange(0, 4096)
    np.testing.assert_allclose(ahp.fsr_counts_from_contact_force(ahp.fsr_contact_force_n(counts)), counts, atol=1e-6)
    assert ahp.fsr_counts_from_contact_force(0.01) == pytest.approx(0.01 * 4096 / 12.1591, rel=1e-3)
    assert ahp.fsr_counts_from_contact_force(-1.0) == 0.0 and ahp.fsr_counts_from_contact_force(6.1) > 4095
    with pytest.raises(ValueError, match="force_n"):
        ahp.fsr_counts_from_contact_force([0.0, math.inf])


# -- streaming decoder ----------------------------------------------------------------------------------------


def _reply(i, variant=1):
    header = 0xA0 + variant - 1
    pos = [0.01 * i] * 5 + [-0.01 * i]
    return ahp.encode_reply(header, pos, fsr=None if variant == 3 else FSR, status=i & 0xFF)


def test_decoder_byte_by_byte_and_in_odd_chunks():
    payloads = [_reply(i, 1 + i % 3) for i in range(9)]
    wire = b"".join(ahp.frame(p) for p in payloads)
    for chunk in (1, 2, 7, 64, len(wire)):
        dec = ahp.FrameDecoder("reply")
        out = []
        for k in range(0, len(wire), chunk):
            out += dec.feed(wire[k:k + chunk])
        assert out == payloads and dec.bad_frames == 0 and dec.good_frames == 9


def test_decoder_counts_bad_frames_and_continues():
    good = [_reply(i) for i in range(4)]
    bad_checksum = bytearray(good[1])
    bad_checksum[-1] ^= 0x01
    truncated = ahp.frame(good[2])[:30]  # the frame is cut off; the next frame's delimiter ends it
    wire = (b"\x13\x37 leading garbage"           # before any delimiter
            + ahp.frame(good[0])
            + ahp.frame(bytes(bad_checksum))
            + b"\x7e\x01\x02\x03\x7e"               # garbage between delimiters (unknown first byte)
            + truncated
            + ahp.frame(good[3])
            + b"\x7e\xa0\x7d\x01\x7e"               # invalid escape
            + b"\x7e" + bytes([0xA0]) * 200 + b"\x7e"  # overlong
            + ahp.frame(good[1]))
    dec = ahp.FrameDecoder("reply")
    out = []
    for k in range(0, len(wire), 5):
        out += dec.feed(wire[k:k + 5])
    assert out == [good[0], good[3], good[1]]
    assert dec.errors == {"garbage": 2, "bad_checksum": 1, "bad_length": 1, "bad_escape": 1, "overlong": 1}
    assert dec.bad_frames == 6 and dec.good_frames == 3


def test_decoder_length_must_match_the_headers_variant():
    v1 = _reply(0, 1)
    v3 = _reply(0, 3)
    # a 39-byte body under a variant-1 header (checksum fixed up): wrong length for its variant
    fake = bytearray(v3)
    fake[0] = 0xA0
    fake[-1] = ahp.checksum(fake[:-1])
    dec = ahp.FrameDecoder("reply")
    assert dec.feed(ahp.frame(bytes(fake)) + ahp.frame(v1)) == [v1]
    assert dec.errors == {"bad_length": 1}


def test_decoder_takes_commands_of_every_length():
    commands = [ahp.encode_command("read_only", variant=3), ahp.encode_command("position", POSITIONS, 1),
                ahp.encode_grip(1), ahp.encode_register_read(7), ahp.encode_register_write(7, 1)]
    dec = ahp.FrameDecoder("command")
    assert dec.feed(b"".join(ahp.frame(c) for c in commands)) == commands and dec.bad_frames == 0
    assert dec.feed(ahp.frame(commands[1][:3])) == [] and dec.errors == {"bad_length": 1}


def test_decoder_expect_modes():
    cmd = ahp.encode_command("read_only", None, 1)
    rep = _reply(0)
    wire = ahp.frame(cmd) + ahp.frame(rep)
    assert ahp.FrameDecoder("any").feed(wire) == [cmd, rep]
    dec = ahp.FrameDecoder("command")
    assert dec.feed(wire) == [cmd] and dec.errors == {"garbage": 1}
    dec = ahp.FrameDecoder("reply")
    assert dec.feed(wire) == [rep] and dec.errors == {"garbage": 1}
    with pytest.raises(ValueError, match="expect"):
        ahp.FrameDecoder("both")

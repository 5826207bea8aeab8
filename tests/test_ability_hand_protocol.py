"""The Ability Hand UART codec: checksums, byte stuffing, FSR packing, commands, replies, streaming decoder."""

import math
import struct

import pytest

from vitadrake.hardware import ability_hand_protocol as ahp

POSITIONS = (0.5, 1.0, 1.5, 0.2, 0.3, -1.2)
FSR = tuple((100 + 137 * i) % 4096 for i in range(30))


# -- checksum and stuffing ----------------------------------------------------------------------------------


def test_hand_computed_checksum():
    # read-only, variant 1, all zeros: 0x50 + 0xA0 = 0xF0 = 240; (-240) & 0xFF = 16 = 0x10
    payload = ahp.encode_command("read_only", None, 1)
    assert payload == bytes([0x50, 0xA0] + [0] * 12 + [0x10])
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


@pytest.mark.parametrize("variant", [1, 2, 3])
@pytest.mark.parametrize("kind", ["position", "velocity", "torque", "voltage", "read_only"])
def test_command_round_trip(kind, variant):
    values = {"position": POSITIONS, "velocity": (1.0, -2.0, 0.5, 0.0, 3.0, -0.25),
              "torque": (100, -200, 300, 0, 32767, -32768), "voltage": (1, 2, 3, 4, 5, -6),
              "read_only": (0, 0, 0, 0, 0, 0)}[kind]
    payload = ahp.encode_command(kind, values, variant)
    assert len(payload) == 15 and payload[0] == 0x50
    assert payload[1] == ahp.COMMAND_KINDS[kind] + variant - 1
    assert ahp.checksum_ok(payload)
    cmd = ahp.decode_command(payload)
    assert (cmd.kind, cmd.variant, cmd.header) == (kind, variant, payload[1])
    if kind == "position":
        tol = math.radians(0.5 / ahp.POSITION_SCALE)  # half a count
        assert all(abs(a - b) <= tol for a, b in zip(cmd.values, values))
    elif kind == "velocity":
        tol = math.radians(0.5 / ahp.VELOCITY_SCALE)
        assert all(abs(a - b) <= tol for a, b in zip(cmd.values, values))
    else:
        assert cmd.values == tuple(values)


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
        ahp.encode_command("torque", [0, 0, 0, 0, 0, 40000], 1)
    with pytest.raises(ValueError, match="unit"):
        ahp.encode_command("position", POSITIONS, 1, unit="grad")
    with pytest.raises(ValueError, match="values"):
        ahp.encode_command("position", None, 1)
    good = ahp.encode_command("position", POSITIONS, 1)
    with pytest.raises(ValueError, match="checksum"):
        ahp.decode_command(good[:-1] + bytes([(good[-1] + 1) & 0xFF]))
    with pytest.raises(ValueError, match="15 bytes"):
        ahp.decode_command(good[:-2])
    with pytest.raises(ValueError, match="header"):
        ahp.decode_command(good[:1] + b"\x13" + good[2:])


# -- replies --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", [1, 2, 3])
@pytest.mark.parametrize("base", [0x10, 0x20, 0x30, 0x40, 0xA0])
def test_reply_round_trip(base, variant):
    header = base + variant - 1
    currents = (10, -20, 30, -40, 50, -60)
    velocities = (0.5, -1.0, 2.0, 0.0, 0.25, -3.0)
    fsr = None if variant == 3 else FSR
    payload = ahp.encode_reply(header, POSITIONS, currents=currents, velocities=velocities, fsr=fsr, status=0x5A)
    assert len(payload) == {1: 72, 2: 72, 3: 39}[variant]
    assert payload[0] == header and ahp.checksum_ok(payload)
    reply = ahp.decode_reply(payload)
    assert (reply.header, reply.variant, reply.status) == (header, variant, 0x5A)
    tol = math.radians(0.5 / ahp.POSITION_SCALE)
    assert all(abs(a - b) <= tol for a, b in zip(reply.positions, POSITIONS))
    vtol = math.radians(0.5 / ahp.VELOCITY_SCALE)
    if variant in (1, 3):
        assert reply.currents == currents
    else:
        assert reply.currents is None
    if variant in (2, 3):
        assert all(abs(a - b) <= vtol for a, b in zip(reply.velocities, velocities))
    else:
        assert reply.velocities is None
    assert reply.fsr == fsr
    # and through the wire
    dec = ahp.FrameDecoder("reply")
    assert dec.feed(ahp.frame(payload)) == [payload]


def test_reply_layout_variant_1():
    payload = ahp.encode_reply(0xA0, [math.radians(150 * 100 / 32767)] + [0] * 5, currents=[7, 0, 0, 0, 0, 0],
                               fsr=[0x123, 0x456] + [0] * 28, status=0x02)
    assert payload[1:5] == struct.pack("<hh", 100, 7)
    assert payload[25:28] == bytes([0x23, 0x61, 0x45])
    assert payload[70] == 0x02
    assert payload[71] == (-sum(payload[:71])) & 0xFF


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
    with pytest.raises(ValueError, match="status"):
        ahp.encode_reply(0xA2, POSITIONS, status=256)
    good = ahp.encode_reply(0xA0, POSITIONS, fsr=FSR)
    with pytest.raises(ValueError, match="72 bytes"):
        ahp.decode_reply(good[:-1])
    with pytest.raises(ValueError, match="checksum"):
        ahp.decode_reply(good[:-1] + bytes([(good[-1] + 1) & 0xFF]))
    with pytest.raises(ValueError, match="header"):
        ahp.decode_reply(b"\x55" + good[1:])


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

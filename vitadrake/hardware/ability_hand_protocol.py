"""PSYONIC Ability Hand UART codec (pure Python, no Drake Systems).

The wire format follows the "Hardware facts" of ``DESIGN.md``:

* address ``0x50``, 460800 baud, byte stuffing on: each frame is sent as ``0x7E + stuffed(payload) + 0x7E``
  where ``0x7E`` and ``0x7D`` inside the payload become ``0x7D, b ^ 0x20``;
* command payload ``[addr, header, 6 x int16 LE, checksum]`` (15 bytes), the six values ordered
  (index, middle, ring, pinky, thumb flexor, thumb rotator) -- :data:`JOINT_NAMES`;
* checksum ``(-sum(bytes)) & 0xFF`` over all preceding bytes of the payload, so a valid payload sums to 0
  modulo 256;
* headers: position ``0x10-0x12``, velocity ``0x20-0x22``, torque ``0x30-0x32``, voltage ``0x40-0x42``,
  read-only ``0xA0-0xA2``; the low nibble 0/1/2 picks reply variant 1/2/3;
* replies have no address byte.  Variants 1 and 2 are 72 bytes: header + 6 x (int16 position, int16
  current [variant 1] or velocity [variant 2]) + 45 bytes of FSR + 1 status byte + checksum.  Variant 3 is
  39 bytes and has no FSR.

Units (the driver side works in SI, the wire in int16):

* positions: **radians** at this API (``encode_command(..., unit="deg")`` accepts degrees for position and
  velocity commands); on the wire ``int16 = deg * 32767 / 150`` (:data:`POSITION_SCALE`), rounded to
  nearest;
* velocities: rad/s at this API; on the wire ``int16 = deg/s * 32767 / 3000`` (:data:`VELOCITY_SCALE`,
  a decision of this module: DESIGN.md does not give the velocity scale);
* torque / voltage command values and reply currents: raw int16 counts, passed through unconverted
  (DESIGN.md gives no scale for them);
* FSR: 30 unsigned 12-bit counts, :func:`pack_fsr` / :func:`unpack_fsr`.

Decisions this module makes where DESIGN.md is silent (documented so that the driver and the virtual hand
agree):

* a reply's header byte echoes the header of the command that asked for it, so its low nibble names the
  reply variant;
* variant 3 is 39 bytes = header + 6 x (int16 position, int16 current, int16 velocity) + status + checksum
  (1 + 36 + 1 + 1), i.e. it carries both currents and velocities and no FSR;
* the status byte is passed through as an int (no bit meanings are assigned here).
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

ADDRESS = 0x50
BAUD_RATE = 460800
FRAME_DELIMITER = 0x7E
ESCAPE = 0x7D
ESCAPE_XOR = 0x20
API_TIMEOUT_S = 0.3  # the hand leaves API mode after this long without a message

JOINT_NAMES = ("index", "middle", "ring", "pinky", "thumb_flexor", "thumb_rotator")
NUM_JOINTS = 6
NUM_FSR = 30
FSR_MAX = 4095
FSR_PACKED_BYTES = 45

POSITION_SCALE = 32767.0 / 150.0   # int16 counts per degree
VELOCITY_SCALE = 32767.0 / 3000.0  # int16 counts per degree per second (decision, see module doc)

COMMAND_KINDS = {"position": 0x10, "velocity": 0x20, "torque": 0x30, "voltage": 0x40, "read_only": 0xA0}
_KIND_BY_BASE = {base: kind for kind, base in COMMAND_KINDS.items()}
VARIANTS = (1, 2, 3)

COMMAND_LENGTH = 1 + 1 + 2 * NUM_JOINTS + 1              # 15
REPLY_LENGTHS = {1: 72, 2: 72, 3: 39}
MAX_PAYLOAD_LENGTH = max(REPLY_LENGTHS.values())


# ---------------------------------------------------------------------------------------------------------
# checksum and byte stuffing


def checksum(data: bytes | bytearray | Iterable[int]) -> int:
    """``(-sum(bytes)) & 0xFF``: the byte that makes the whole payload sum to 0 modulo 256."""
    return (-sum(bytes(data))) & 0xFF


def checksum_ok(payload: bytes | bytearray) -> bool:
    """True if the payload's last byte is the checksum of the bytes before it."""
    return len(payload) >= 2 and (sum(payload) & 0xFF) == 0


def stuff(payload: bytes | bytearray) -> bytes:
    """Escape 0x7E / 0x7D inside ``payload`` (``0x7D, b ^ 0x20``); no delimiters are added."""
    out = bytearray()
    for b in payload:
        if b in (FRAME_DELIMITER, ESCAPE):
            out.append(ESCAPE)
            out.append(b ^ ESCAPE_XOR)
        else:
            out.append(b)
    return bytes(out)


def unstuff(data: bytes | bytearray) -> bytes:
    """Undo :func:`stuff`.  Raises ValueError on a bare 0x7E, a dangling 0x7D or a bad escape."""
    out = bytearray()
    escaped = False
    for i, b in enumerate(data):
        if escaped:
            v = b ^ ESCAPE_XOR
            if v not in (FRAME_DELIMITER, ESCAPE):
                raise ValueError(f"data: invalid escape 0x7D 0x{b:02X} at byte {i}")
            out.append(v)
            escaped = False
        elif b == ESCAPE:
            escaped = True
        elif b == FRAME_DELIMITER:
            raise ValueError(f"data: unescaped frame delimiter 0x7E at byte {i}")
        else:
            out.append(b)
    if escaped:
        raise ValueError("data: ends inside an escape (dangling 0x7D)")
    return bytes(out)


def frame(payload: bytes | bytearray) -> bytes:
    """The bytes to put on the wire: ``0x7E + stuff(payload) + 0x7E``."""
    return bytes([FRAME_DELIMITER]) + stuff(payload) + bytes([FRAME_DELIMITER])


# ---------------------------------------------------------------------------------------------------------
# headers


def header_for(kind: str, variant: int) -> int:
    """The header byte of a command ``kind`` asking for reply ``variant`` (1, 2 or 3)."""
    if kind not in COMMAND_KINDS:
        raise ValueError(f"kind: unknown command kind {kind!r}; expected one of {sorted(COMMAND_KINDS)}")
    if isinstance(variant, bool) or variant not in VARIANTS:
        raise ValueError(f"variant: must be 1, 2 or 3, got {variant!r}")
    return COMMAND_KINDS[kind] | (variant - 1)


def parse_header(header: int) -> tuple[str, int]:
    """``(kind, variant)`` of a header byte; ValueError for an unknown header."""
    base, nibble = header & 0xF0, header & 0x0F
    if base not in _KIND_BY_BASE or nibble > 2:
        raise ValueError(f"header: unknown header byte 0x{header:02X}")
    return _KIND_BY_BASE[base], nibble + 1


def is_valid_header(header: int) -> bool:
    try:
        parse_header(header)
    except ValueError:
        return False
    return True


# ---------------------------------------------------------------------------------------------------------
# unit conversion


def _to_int16(value: float, scale: float, name: str) -> int:
    if not math.isfinite(value):
        raise ValueError(f"{name}: must be finite, got {value!r}")
    counts = round(value * scale)
    if not -32768 <= counts <= 32767:
        raise ValueError(f"{name}: {value!r} is {counts} counts, outside int16 [-32768, 32767]")
    return counts


def rad_to_counts(rad: float, name: str = "position") -> int:
    """Radians to the wire's int16 (``deg * 32767 / 150``); ValueError beyond int16."""
    return _to_int16(math.degrees(rad), POSITION_SCALE, name)


def counts_to_rad(counts: int) -> float:
    return math.radians(counts / POSITION_SCALE)


def rad_s_to_counts(rad_s: float, name: str = "velocity") -> int:
    return _to_int16(math.degrees(rad_s), VELOCITY_SCALE, name)


def counts_to_rad_s(counts: int) -> float:
    return math.radians(counts / VELOCITY_SCALE)


def _exactly(values, count: int, name: str, what: str = "values") -> list:
    """``values`` as a list of exactly ``count`` items, or ValueError naming ``name``."""
    try:
        values = list(values)
    except TypeError:
        raise ValueError(f"{name}: expected {count} {what}, got {values!r}") from None
    if len(values) != count:
        raise ValueError(f"{name}: expected {count} {what}, got {len(values)}")
    return values


def _six(values, name: str) -> list:
    return _exactly(values, NUM_JOINTS, name)


def _raw_int16(v, name: str) -> int:
    if isinstance(v, bool) or int(v) != v:
        raise ValueError(f"{name}: raw int16 counts must be integers, got {v!r}")
    v = int(v)
    if not -32768 <= v <= 32767:
        raise ValueError(f"{name}: {v} outside int16 [-32768, 32767]")
    return v


# ---------------------------------------------------------------------------------------------------------
# FSR packing


def pack_fsr(values: Sequence[int]) -> bytes:
    """30 unsigned 12-bit values -> 45 bytes, two values per three bytes
    (``b0 = v0 & 0xFF; b1 = (v0 >> 8) | ((v1 & 0xF) << 4); b2 = v1 >> 4``)."""
    values = _exactly(values, NUM_FSR, "values", "FSR values")
    for i, v in enumerate(values):
        if isinstance(v, bool) or int(v) != v or not 0 <= v <= FSR_MAX:
            raise ValueError(f"values[{i}]: FSR value must be an integer in 0..{FSR_MAX}, got {v!r}")
    out = bytearray()
    for v0, v1 in zip(values[0::2], values[1::2]):
        v0, v1 = int(v0), int(v1)
        out += bytes([v0 & 0xFF, (v0 >> 8) | ((v1 & 0xF) << 4), v1 >> 4])
    return bytes(out)


def unpack_fsr(data: bytes | bytearray) -> tuple[int, ...]:
    """45 bytes -> 30 unsigned 12-bit values (inverse of :func:`pack_fsr`)."""
    if len(data) != FSR_PACKED_BYTES:
        raise ValueError(f"data: expected {FSR_PACKED_BYTES} bytes of packed FSR, got {len(data)}")
    out = []
    for i in range(0, FSR_PACKED_BYTES, 3):
        b0, b1, b2 = data[i], data[i + 1], data[i + 2]
        out.append(b0 | ((b1 & 0x0F) << 8))
        out.append((b1 >> 4) | (b2 << 4))
    return tuple(out)


# ---------------------------------------------------------------------------------------------------------
# commands


@dataclass(frozen=True)
class Command:
    """A decoded command.  ``values`` are in the API's units: rad (position), rad/s (velocity), raw int16
    counts (torque, voltage, and the ignored values of a read-only command)."""

    kind: str
    variant: int
    values: tuple
    counts: tuple[int, ...]
    header: int


def encode_command(kind: str, values: Sequence[float] | None = None, variant: int = 1, *,
                   unit: str = "rad", address: int = ADDRESS) -> bytes:
    """The unstuffed 15-byte payload of a command (use :func:`frame` to put it on the wire).

    ``kind``: "position" (values in rad, or deg with ``unit="deg"``), "velocity" (rad/s or deg/s),
    "torque" / "voltage" (raw int16 counts), "read_only" (values optional, sent as given or zeros; the hand
    ignores them).  ``variant`` (1, 2, 3) is the reply variant asked for.
    """
    header = header_for(kind, variant)
    if unit not in ("rad", "deg"):
        raise ValueError(f"unit: must be 'rad' or 'deg', got {unit!r}")
    if not 0 <= address <= 0xFF:
        raise ValueError(f"address: must be a byte, got {address!r}")
    if values is None:
        if kind != "read_only":
            raise ValueError(f"values: a {kind} command needs {NUM_JOINTS} values")
        values = [0] * NUM_JOINTS
    values = _six(values, "values")
    counts = []
    for i, v in enumerate(values):
        name = f"values[{i}]"
        if kind in ("position", "velocity"):
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{name}: expected a number, got {v!r}") from None
            rad = math.radians(v) if unit == "deg" else v
            counts.append(rad_to_counts(rad, name) if kind == "position" else rad_s_to_counts(rad, name))
        else:
            counts.append(_raw_int16(v, name))
    body = bytes([address, header]) + struct.pack("<6h", *counts)
    return body + bytes([checksum(body)])


def decode_command(payload: bytes | bytearray, *, address: int = ADDRESS) -> Command:
    """Decode an unstuffed command payload; ValueError for a wrong length, address, header or checksum."""
    payload = bytes(payload)
    if len(payload) != COMMAND_LENGTH:
        raise ValueError(f"payload: a command is {COMMAND_LENGTH} bytes, got {len(payload)}")
    if payload[0] != address:
        raise ValueError(f"payload: address 0x{payload[0]:02X}, expected 0x{address:02X}")
    kind, variant = parse_header(payload[1])
    if not checksum_ok(payload):
        raise ValueError(f"payload: bad checksum 0x{payload[-1]:02X}, expected 0x{checksum(payload[:-1]):02X}")
    counts = struct.unpack("<6h", payload[2:14])
    if kind == "position":
        values = tuple(counts_to_rad(c) for c in counts)
    elif kind == "velocity":
        values = tuple(counts_to_rad_s(c) for c in counts)
    else:
        values = tuple(counts)
    return Command(kind, variant, values, tuple(counts), payload[1])


# ---------------------------------------------------------------------------------------------------------
# replies


@dataclass(frozen=True)
class Reply:
    """A decoded reply.  ``positions`` rad; ``currents`` raw int16 counts (variants 1 and 3, else None);
    ``velocities`` rad/s (variants 2 and 3, else None); ``fsr`` 30 values (variants 1 and 2, else None)."""

    header: int
    variant: int
    positions: tuple[float, ...]
    currents: tuple[int, ...] | None
    velocities: tuple[float, ...] | None
    fsr: tuple[int, ...] | None
    status: int


def encode_reply(header: int, positions: Sequence[float], *, currents: Sequence[int] | None = None,
                 velocities: Sequence[float] | None = None, fsr: Sequence[int] | None = None,
                 status: int = 0) -> bytes:
    """The unstuffed payload of a reply to a command with ``header`` (its low nibble picks the variant).

    ``positions`` rad, ``velocities`` rad/s, ``currents`` raw int16; absent currents / velocities are sent
    as zeros; ``fsr`` is required for variants 1 and 2 and must be None for variant 3.
    """
    if not isinstance(header, int) or not 0 <= header <= 0xFF:
        raise ValueError(f"header: must be a byte, got {header!r}")
    _, variant = parse_header(header)
    positions = _six(positions, "positions")
    pos_counts = [rad_to_counts(float(p), f"positions[{i}]") for i, p in enumerate(positions)]
    cur_counts = [0] * NUM_JOINTS if currents is None else [
        _raw_int16(c, f"currents[{i}]") for i, c in enumerate(_six(currents, "currents"))]
    vel_counts = [0] * NUM_JOINTS if velocities is None else [
        rad_s_to_counts(float(v), f"velocities[{i}]") for i, v in enumerate(_six(velocities, "velocities"))]
    if isinstance(status, bool) or not isinstance(status, int) or not 0 <= status <= 0xFF:
        raise ValueError(f"status: must be a byte 0..255, got {status!r}")
    body = bytearray([header])
    for j in range(NUM_JOINTS):
        if variant == 1:
            body += struct.pack("<hh", pos_counts[j], cur_counts[j])
        elif variant == 2:
            body += struct.pack("<hh", pos_counts[j], vel_counts[j])
        else:
            body += struct.pack("<hhh", pos_counts[j], cur_counts[j], vel_counts[j])
    if variant in (1, 2):
        if fsr is None:
            raise ValueError(f"fsr: reply variant {variant} carries {NUM_FSR} FSR values; got None")
        body += pack_fsr(fsr)
    elif fsr is not None:
        raise ValueError("fsr: reply variant 3 carries no FSR values; pass None")
    body.append(status)
    body.append(checksum(body))
    assert len(body) == REPLY_LENGTHS[variant]
    return bytes(body)


def decode_reply(payload: bytes | bytearray) -> Reply:
    """Decode an unstuffed reply payload; ValueError for an unknown header, wrong length or bad checksum."""
    payload = bytes(payload)
    if not payload:
        raise ValueError("frame: empty")
    _, variant = parse_header(payload[0])
    if len(payload) != REPLY_LENGTHS[variant]:
        raise ValueError(f"frame: reply variant {variant} is {REPLY_LENGTHS[variant]} bytes, got {len(payload)}")
    if not checksum_ok(payload):
        raise ValueError(f"frame: bad checksum 0x{payload[-1]:02X}, expected 0x{checksum(payload[:-1]):02X}")
    if variant == 3:
        triples = struct.unpack("<18h", payload[1:37])
        pos, cur, vel = triples[0::3], triples[1::3], triples[2::3]
        currents, velocities, fsr = tuple(cur), tuple(counts_to_rad_s(v) for v in vel), None
    else:
        pairs = struct.unpack("<12h", payload[1:25])
        pos, second = pairs[0::2], pairs[1::2]
        currents = tuple(second) if variant == 1 else None
        velocities = tuple(counts_to_rad_s(v) for v in second) if variant == 2 else None
        fsr = unpack_fsr(payload[25:70])
    return Reply(payload[0], variant, tuple(counts_to_rad(p) for p in pos), currents, velocities, fsr,
                 payload[-2])


# ---------------------------------------------------------------------------------------------------------
# streaming decoder


class FrameDecoder:
    """Streaming de-framer: feed arbitrary byte chunks, get complete, checksum-valid unstuffed payloads.

    ``expect``: "reply" (frames must be replies of the length their header's variant needs), "command"
    (15-byte commands to ``address``) or "any" (either).  Bad frames never raise; they are counted in
    :attr:`bad_frames` with a reason in :attr:`errors` (a Counter): "garbage" (bytes before the first
    delimiter, or a frame whose first byte is neither the address nor a known header), "bad_escape",
    "bad_length" (wrong length for its kind / variant, which covers truncated frames), "bad_checksum" and
    "overlong" (more than the longest frame's bytes without a delimiter).  Empty frames (two delimiters in a
    row, as between a frame's closing and the next's opening delimiter) are not errors.
    """

    def __init__(self, expect: str = "any", *, address: int = ADDRESS):
        if expect not in ("any", "reply", "command"):
            raise ValueError(f"expect: must be 'any', 'reply' or 'command', got {expect!r}")
        self.expect = expect
        self.address = address
        self.errors: Counter = Counter()
        self.good_frames = 0
        self._buf = bytearray()
        self._escaped = False
        self._synced = False   # seen a delimiter yet
        self._dropping = False  # inside a frame already counted as bad; skip until the next delimiter

    @property
    def bad_frames(self) -> int:
        return sum(self.errors.values())

    def _bad(self, reason: str) -> None:
        self.errors[reason] += 1
        self._buf.clear()
        self._escaped = False
        self._dropping = True

    def _check(self, payload: bytes) -> str | None:
        """The reason the payload is bad, or None."""
        first = payload[0]
        if first == self.address and self.expect in ("any", "command"):
            if len(payload) != COMMAND_LENGTH:
                return "bad_length"
            if not is_valid_header(payload[1]):
                return "garbage"
        elif is_valid_header(first) and self.expect in ("any", "reply"):
            if len(payload) != REPLY_LENGTHS[parse_header(first)[1]]:
                return "bad_length"
        else:
            return "garbage"
        if not checksum_ok(payload):
            return "bad_checksum"
        return None

    def feed(self, data: bytes | bytearray) -> list[bytes]:
        """Consume ``data``; return the complete good payloads it finished, in order."""
        frames = []
        for b in bytes(data):
            if b == FRAME_DELIMITER:
                if not self._synced:
                    self._synced = True
                    if self._buf:
                        self.errors["garbage"] += 1
                elif self._dropping:
                    pass
                elif self._escaped:
                    self.errors["bad_escape"] += 1
                elif self._buf:
                    payload = bytes(self._buf)
                    reason = self._check(payload)
                    if reason is None:
                        self.good_frames += 1
                        frames.append(payload)
                    else:
                        self.errors[reason] += 1
                self._buf.clear()
                self._escaped = False
                self._dropping = False
                continue
            if self._dropping:
                continue
            if not self._synced:
                self._buf.append(b)  # only its emptiness matters; cap it
                if len(self._buf) > MAX_PAYLOAD_LENGTH:
                    del self._buf[:-1]
                continue
            if self._escaped:
                v = b ^ ESCAPE_XOR
                self._escaped = False
                if v not in (FRAME_DELIMITER, ESCAPE):
                    self._bad("bad_escape")
                    continue
                self._buf.append(v)
            elif b == ESCAPE:
                self._escaped = True
            else:
                self._buf.append(b)
            if len(self._buf) > MAX_PAYLOAD_LENGTH:
                self._bad("overlong")
        return frames

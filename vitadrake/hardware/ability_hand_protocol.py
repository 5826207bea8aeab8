"""PSYONIC Ability Hand UART codec (no Drake Systems), as the maker's own Python client speaks it.

The reference is PSYONIC's ``ability-hand`` package (0.2.2, module ``ah_wrapper``: ``ah_api.py`` builds
messages, ``ah_parser.py`` reads replies, ``functions.py`` holds the constants); the "Hardware facts"
of ``DESIGN.md`` summarise it. This module does not import that client: it writes files into the working
directory and exits the process when no hand answers. The tests check both directions against it.

Framing: address ``0x50``, 460800 baud, byte stuffing on: a frame is ``0x7E + stuffed(payload) + 0x7E``
where ``0x7E`` and ``0x7D`` inside the payload become ``0x7D, b ^ 0x20``. Every payload ends with the
checksum ``(-sum(bytes)) & 0xFF`` of the bytes before it, so a valid payload sums to 0 modulo 256.

Commands (host to hand), by header:

* motion ``[addr, header, 6 x int16 LE, checksum]`` (15 bytes), the six values ordered (index, middle,
  ring, pinky, thumb flexor, thumb rotator) -- :data:`JOINT_NAMES`: position ``0x10-0x12``, velocity
  ``0x20-0x22``, torque ``0x30-0x32``, duty ``0x40-0x42``;
* read-only (the client's "misc" messages) ``0xA0-0xA2``: ``[addr, header, checksum]``, no data;
* the low nibble 0/1/2 of those headers picks reply variant 1/2/3 (the client's ``reply_mode`` 0/1/2);
* register read ``[addr, 0xDA, int32 LE register, checksum]``, register write ``[addr, 0xDE, int32 LE
  register, int32 LE value, checksum]``, grip ``[addr, 0x1D, grip, speed, checksum]``. The maker's
  client reads no reply to these, and neither does this module define one.

Replies (hand to host, no address byte; the header echoes the command's, its low nibble the variant):

* variants 1 and 2, 72 bytes: header, 6 x (int16 position, int16 current [1] or velocity [2]), 45 bytes
  of FSR, the status byte, checksum;
* variant 3, 39 bytes: header, 6 x (int16 position, int16 current), 6 x int16 velocity, the status byte,
  checksum (no FSR);
* the status byte is signed: the hand's collision ("hot/cold") byte, 0 when nothing collided.

Units, SI at this API and the maker's scales on the wire:

* position: rad; ``int16 = deg * 32767 / 150`` (:data:`POSITION_SCALE`);
* velocity: rad/s; a command's ``int16 = deg/s * 32767 / 3000`` (:data:`VELOCITY_SCALE`), while a reply's
  counts are four times finer: ``deg/s = counts * (3000 / 32767) / 4`` (:data:`REPLY_VELOCITY_SCALE`);
* current: A; ``int16 = A * 620.606079`` both ways (:data:`CURRENT_SCALE`: torque commands and reply
  currents);
* duty: percent, -100..100 mapped linearly to -3546..3546 (:data:`DUTY_LIMIT`);
* FSR: 30 unsigned 12-bit counts (index 0-5, middle 6-11, ring 12-17, pinky 18-23, thumb 24-29);
  :func:`fsr_force_n` is the maker's conversion of a count to newtons and :func:`fsr_counts_from_force`
  its inverse. The conversion reads ``FSR_C2`` (0.88 N) at the first count, the unloaded sensor, which
  the maker's client tares away (its ``Hand`` subtracts the first reading); the contact force on a pad is
  what it reads above that: :func:`fsr_contact_force_n`, inverted by :func:`fsr_counts_from_contact_force`,
  which the simulated taxels use, so a threshold in counts is the same force in simulation and on the hand.

Where the maker's client truncates toward zero (``int()``) this module rounds to the nearest count, so
an encoded value is within half a count of the request rather than within one.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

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

POSITION_SCALE = 32767.0 / 150.0         # int16 counts per degree
VELOCITY_SCALE = 32767.0 / 3000.0        # command counts per degree per second
REPLY_VELOCITY_SCALE = 4.0 * VELOCITY_SCALE  # reply counts per degree per second (ah_parser: x 1/4)
CURRENT_SCALE = 620.606079               # counts per ampere (torque commands and reply currents)
DUTY_LIMIT = 3546                        # counts at 100 % duty

# The maker's FSR conversion (ah_parser._convert_fsr): F = C1 / (33000 / (D * 3.3 / 4096) + 10000) + C2.
FSR_C1 = 121591.0
FSR_C2 = 0.878894
FSR_VOLTS_PER_COUNT = 3.3 / 4096.0

MOTION_KINDS = {"position": 0x10, "velocity": 0x20, "torque": 0x30, "duty": 0x40}
READ_ONLY = 0xA0
REGISTER_READ = 0xDA
REGISTER_WRITE = 0xDE
GRIP = 0x1D
COMMAND_KINDS = {**MOTION_KINDS, "read_only": READ_ONLY}   # the kinds that ask for a reply variant
_KIND_BY_BASE = {base: kind for kind, base in COMMAND_KINDS.items()}
VARIANTS = (1, 2, 3)

MOTION_COMMAND_LENGTH = 1 + 1 + 2 * NUM_JOINTS + 1           # 15
COMMAND_LENGTHS = {"position": 15, "velocity": 15, "torque": 15, "duty": 15, "read_only": 3,
                   "register_read": 7, "register_write": 11, "grip": 5}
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
    """The header byte of a command ``kind`` (motion or "read_only") asking for reply ``variant`` (1-3)."""
    if kind not in COMMAND_KINDS:
        raise ValueError(f"kind: unknown command kind {kind!r}; expected one of {sorted(COMMAND_KINDS)}")
    if isinstance(variant, bool) or variant not in VARIANTS:
        raise ValueError(f"variant: must be 1, 2 or 3, got {variant!r}")
    return COMMAND_KINDS[kind] | (variant - 1)


def parse_header(header: int) -> tuple[str, int]:
    """``(kind, variant)`` of a motion, read-only or reply header byte; ValueError for any other."""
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


def command_kind(header: int) -> str:
    """The kind of command a header byte starts (any command, including register and grip messages)."""
    if header == REGISTER_READ:
        return "register_read"
    if header == REGISTER_WRITE:
        return "register_write"
    if header == GRIP:
        return "grip"
    return parse_header(header)[0]


def _command_length(header: int) -> int | None:
    try:
        return COMMAND_LENGTHS[command_kind(header)]
    except ValueError:
        return None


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
    """A velocity command's int16 (``deg/s * 32767 / 3000``)."""
    return _to_int16(math.degrees(rad_s), VELOCITY_SCALE, name)


def counts_to_rad_s(counts: int) -> float:
    """A velocity command's int16 back to rad/s."""
    return math.radians(counts / VELOCITY_SCALE)


def reply_rad_s_to_counts(rad_s: float, name: str = "velocity") -> int:
    """A reply's velocity int16 (four times a command's resolution); ValueError beyond int16 (~13 rad/s)."""
    return _to_int16(math.degrees(rad_s), REPLY_VELOCITY_SCALE, name)


def reply_counts_to_rad_s(counts: int) -> float:
    return math.radians(counts / REPLY_VELOCITY_SCALE)


REPLY_VELOCITY_MAX_RAD_S = reply_counts_to_rad_s(32767)   # ~13.09 rad/s


def amps_to_counts(amps: float, name: str = "current") -> int:
    return _to_int16(amps, CURRENT_SCALE, name)


def counts_to_amps(counts: int) -> float:
    return counts / CURRENT_SCALE


def duty_to_counts(percent: float, name: str = "duty") -> int:
    """Duty percent (-100..100) to counts (-3546..3546); ValueError outside -100..100."""
    if not math.isfinite(percent) or not -100.0 <= percent <= 100.0:
        raise ValueError(f"{name}: duty must be a percentage in -100..100, got {percent!r}")
    return round(percent * DUTY_LIMIT / 100.0)


def counts_to_duty(counts: int) -> float:
    return counts * 100.0 / DUTY_LIMIT


def fsr_force_n(counts):
    """The maker's conversion of raw FSR counts to newtons (ah_parser): ``C1 / (33000 / (D * 3.3 / 4096)
    + 10000) + C2``, 0 for D = 0. So any reading above 0 is at least ``C2`` (0.88 N, the calibration's
    intercept) and 4095 is 6.96 N. Scalars give a float, arrays an array."""
    d = np.asarray(counts, dtype=float)
    if np.any(d < 0) or not np.all(np.isfinite(d)):
        raise ValueError(f"counts: FSR counts must be finite and >= 0, got {counts!r}")
    with np.errstate(divide="ignore"):
        force = np.where(d > 0, FSR_C1 / (33000.0 / (d * FSR_VOLTS_PER_COUNT) + 10000.0) + FSR_C2, 0.0)
    return float(force) if force.ndim == 0 else force


FSR_FORCE_MAX_N = fsr_force_n(FSR_MAX)   # 6.96 N: what a saturated sensor reads


def fsr_counts_from_force(force_n):
    """The inverse of :func:`fsr_force_n` as real-valued counts: ``D = 33000 g / (V (C1 - 10000 g))`` with
    ``g = F - C2``, ``V = 3.3 / 4096``. Forces up to ``C2`` give 0. Beyond ``FSR_FORCE_MAX_N`` the counts
    exceed ``FSR_MAX`` (inf from the curve's asymptote ``C2 + C1 / 10000`` = 13.04 N on): a saturated
    sensor, which the caller clips to 12 bits after adding any noise (as does the rounding)."""
    f = np.asarray(force_n, dtype=float)
    if not np.all(np.isfinite(f)):
        raise ValueError(f"force_n: forces must be finite, got {force_n!r}")
    g = f - FSR_C2
    below = FSR_C1 / 10000.0
    ok = (g > 0) & (g < below)
    safe = np.where(ok, g, 0.0)
    counts = np.where(ok, 33000.0 * safe / (FSR_VOLTS_PER_COUNT * (FSR_C1 - 10000.0 * safe)), 0.0)
    counts = np.where(g >= below, np.inf, counts)
    return float(counts) if counts.ndim == 0 else counts


def fsr_contact_force_n(counts):
    """The contact force on a pad from raw counts: the maker's conversion above what it reads on an
    unloaded sensor, ``fsr_force_n(D) - FSR_C2`` (0 for D = 0) ``= 12.1591 D / (4096 + D)`` N: about 337
    counts per newton near 0, 150 counts at 0.43 N, 4095 at 6.08 N."""
    force = np.where(np.asarray(counts, dtype=float) > 0, np.asarray(fsr_force_n(counts)) - FSR_C2, 0.0)
    return float(force) if force.ndim == 0 else force


def fsr_counts_from_contact_force(force_n):
    """Real-valued counts a pad reads under ``force_n`` of contact force (the inverse of
    :func:`fsr_contact_force_n`: ``fsr_counts_from_force(FSR_C2 + force_n)``); 0 for no force, above
    ``FSR_MAX`` from 6.08 N on (saturated: the caller clips, after adding any noise)."""
    f = np.asarray(force_n, dtype=float)
    if not np.all(np.isfinite(f)):
        raise ValueError(f"force_n: forces must be finite, got {force_n!r}")
    counts = np.where(f > 0, np.asarray(fsr_counts_from_force(FSR_C2 + np.maximum(f, 0.0))), 0.0)
    return float(counts) if counts.ndim == 0 else counts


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


def _number(v, name: str) -> float:
    if isinstance(v, bool):
        raise ValueError(f"{name}: expected a number, got {v!r}")
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {v!r}") from None


def _integer(v, name: str, lo: int, hi: int, what: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
        raise ValueError(f"{name}: expected {what} ({lo}..{hi}), got {v!r}")
    return int(v)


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
    """A decoded command.  ``kind``: "position" / "velocity" / "torque" / "duty" (``values`` six numbers
    in rad, rad/s, A, percent), "read_only" (no values), "register_read" (``values = (register,)``),
    "register_write" (``(register, value)``) or "grip" (``(grip, speed)``).  ``variant`` is the reply
    variant asked for (1-3), None for register and grip messages.  ``counts`` are the raw integers."""

    kind: str
    variant: int | None
    values: tuple
    counts: tuple[int, ...]
    header: int

    @property
    def is_motion(self) -> bool:
        """Whether the command can move the hand (motion commands and grips)."""
        return self.kind in MOTION_KINDS or self.kind == "grip"


_TO_COUNTS = {"position": rad_to_counts, "velocity": rad_s_to_counts, "torque": amps_to_counts,
              "duty": duty_to_counts}
_FROM_COUNTS = {"position": counts_to_rad, "velocity": counts_to_rad_s, "torque": counts_to_amps,
                "duty": counts_to_duty}


def _sealed(body: bytes) -> bytes:
    return body + bytes([checksum(body)])


def _check_address(address) -> int:
    return _integer(address, "address", 0, 0xFF, "a byte")


def encode_command(kind: str, values: Sequence[float] | None = None, variant: int = 1, *,
                   unit: str = "rad", address: int = ADDRESS) -> bytes:
    """The unstuffed payload of a motion or read-only command (use :func:`frame` to put it on the wire).

    ``kind``: "position" (values in rad, or deg with ``unit="deg"``), "velocity" (rad/s, or deg/s), "torque"
    (A), "duty" (percent, -100..100) -- 15 bytes --, or "read_only" (no values: 3 bytes).  ``variant``
    (1, 2, 3) is the reply variant asked for.
    """
    header = header_for(kind, variant)
    if unit not in ("rad", "deg"):
        raise ValueError(f"unit: must be 'rad' or 'deg', got {unit!r}")
    address = _check_address(address)
    if kind == "read_only":
        if values is not None:
            raise ValueError("values: a read-only command carries no data; pass None")
        return _sealed(bytes([address, header]))
    if values is None:
        raise ValueError(f"values: a {kind} command needs {NUM_JOINTS} values")
    counts = []
    for i, v in enumerate(_six(values, "values")):
        name = f"values[{i}]"
        v = _number(v, name)
        if unit == "deg" and kind in ("position", "velocity"):
            v = math.radians(v)
        counts.append(_TO_COUNTS[kind](v, name))
    return _sealed(bytes([address, header]) + struct.pack("<6h", *counts))


def encode_register_read(register: int, *, address: int = ADDRESS) -> bytes:
    """``[addr, 0xDA, int32 LE register, checksum]`` (7 bytes)."""
    register = _integer(register, "register", -2**31, 2**31 - 1, "an int32 register address")
    return _sealed(bytes([_check_address(address), REGISTER_READ]) + struct.pack("<i", register))


def encode_register_write(register: int, value: int, *, address: int = ADDRESS) -> bytes:
    """``[addr, 0xDE, int32 LE register, int32 LE value, checksum]`` (11 bytes)."""
    register = _integer(register, "register", -2**31, 2**31 - 1, "an int32 register address")
    value = _integer(value, "value", -2**31, 2**31 - 1, "an int32")
    return _sealed(bytes([_check_address(address), REGISTER_WRITE]) + struct.pack("<ii", register, value))


def encode_grip(grip: int, speed: int = 0xFF, *, address: int = ADDRESS) -> bytes:
    """``[addr, 0x1D, grip, speed, checksum]`` (5 bytes): a grip (see PSYONIC's API) at ``speed`` (1..254:
    finger period 2 s .. 0.29 s; 255: 0.2 s)."""
    grip = _integer(grip, "grip", 0, 0xFF, "a grip number byte")
    speed = _integer(speed, "speed", 0, 0xFF, "a speed byte")
    return _sealed(bytes([_check_address(address), GRIP, grip, speed]))


def decode_command(payload: bytes | bytearray, *, address: int = ADDRESS) -> Command:
    """Decode an unstuffed command payload; ValueError for a wrong length, address, header or checksum."""
    payload = bytes(payload)
    if len(payload) < 3:
        raise ValueError(f"payload: a command is at least 3 bytes, got {len(payload)}")
    if payload[0] != address:
        raise ValueError(f"payload: address 0x{payload[0]:02X}, expected 0x{address:02X}")
    kind = command_kind(payload[1])
    if len(payload) != COMMAND_LENGTHS[kind]:
        raise ValueError(f"payload: a {kind} command (header 0x{payload[1]:02X}) is {COMMAND_LENGTHS[kind]} "
                         f"bytes, got {len(payload)}")
    if not checksum_ok(payload):
        raise ValueError(f"payload: bad checksum 0x{payload[-1]:02X}, expected 0x{checksum(payload[:-1]):02X}")
    header = payload[1]
    if kind == "register_read":
        counts = struct.unpack("<i", payload[2:6])
        return Command(kind, None, counts, counts, header)
    if kind == "register_write":
        counts = struct.unpack("<ii", payload[2:10])
        return Command(kind, None, counts, counts, header)
    if kind == "grip":
        counts = (payload[2], payload[3])
        return Command(kind, None, counts, counts, header)
    variant = parse_header(header)[1]
    if kind == "read_only":
        return Command(kind, variant, (), (), header)
    counts = struct.unpack("<6h", payload[2:14])
    return Command(kind, variant, tuple(_FROM_COUNTS[kind](c) for c in counts), tuple(counts), header)


# ---------------------------------------------------------------------------------------------------------
# replies


@dataclass(frozen=True)
class Reply:
    """A decoded reply.  ``positions`` rad; ``currents`` A (variants 1 and 3, else None); ``velocities``
    rad/s (variants 2 and 3, else None); ``fsr`` 30 raw counts (variants 1 and 2, else None); ``status``
    the signed collision ("hot/cold") byte."""

    header: int
    variant: int
    positions: tuple[float, ...]
    currents: tuple[float, ...] | None
    velocities: tuple[float, ...] | None
    fsr: tuple[int, ...] | None
    status: int

    @property
    def fsr_force_n(self) -> tuple[float, ...] | None:
        """The FSR readings in newtons by the maker's conversion (None without FSR)."""
        return None if self.fsr is None else tuple(float(f) for f in fsr_force_n(self.fsr))


def encode_reply(header: int, positions: Sequence[float], *, currents: Sequence[float] | None = None,
                 velocities: Sequence[float] | None = None, fsr: Sequence[int] | None = None,
                 status: int = 0) -> bytes:
    """The unstuffed payload of a reply to a command with ``header`` (its low nibble picks the variant).

    ``positions`` rad, ``velocities`` rad/s (at most ~13 rad/s: the reply's resolution), ``currents`` A;
    absent currents / velocities are sent as zeros; ``fsr`` (30 counts) is required for variants 1 and 2
    and must be None for variant 3; ``status`` is the signed collision byte, -128..127.
    """
    if isinstance(header, bool) or not isinstance(header, int) or not 0 <= header <= 0xFF:
        raise ValueError(f"header: must be a byte, got {header!r}")
    _, variant = parse_header(header)
    positions = _six(positions, "positions")
    pos = [rad_to_counts(_number(p, f"positions[{i}]"), f"positions[{i}]") for i, p in enumerate(positions)]
    cur = [0] * NUM_JOINTS if currents is None else [
        amps_to_counts(_number(c, f"currents[{i}]"), f"currents[{i}]") for i, c in enumerate(_six(currents, "currents"))]
    vel = [0] * NUM_JOINTS if velocities is None else [
        reply_rad_s_to_counts(_number(v, f"velocities[{i}]"), f"velocities[{i}]")
        for i, v in enumerate(_six(velocities, "velocities"))]
    status = _integer(status, "status", -128, 127, "the signed collision byte")
    body = bytearray([header])
    if variant == 3:
        for j in range(NUM_JOINTS):
            body += struct.pack("<hh", pos[j], cur[j])
        body += struct.pack("<6h", *vel)
    else:
        second = cur if variant == 1 else vel
        for j in range(NUM_JOINTS):
            body += struct.pack("<hh", pos[j], second[j])
    if variant in (1, 2):
        if fsr is None:
            raise ValueError(f"fsr: reply variant {variant} carries {NUM_FSR} FSR values; got None")
        body += pack_fsr(fsr)
    elif fsr is not None:
        raise ValueError("fsr: reply variant 3 carries no FSR values; pass None")
    body += struct.pack("<b", status)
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
    pairs = struct.unpack("<12h", payload[1:25])
    pos, second = pairs[0::2], pairs[1::2]
    currents = velocities = fsr = None
    if variant == 3:
        currents = second
        velocities = struct.unpack("<6h", payload[25:37])
    else:
        if variant == 1:
            currents = second
        else:
            velocities = second
        fsr = unpack_fsr(payload[25:70])
    status = struct.unpack("<b", payload[-2:-1])[0]
    return Reply(payload[0], variant, tuple(counts_to_rad(p) for p in pos),
                 None if currents is None else tuple(counts_to_amps(c) for c in currents),
                 None if velocities is None else tuple(reply_counts_to_rad_s(v) for v in velocities),
                 fsr, status)


# ---------------------------------------------------------------------------------------------------------
# streaming decoder


class FrameDecoder:
    """Streaming de-framer: feed arbitrary byte chunks, get complete, checksum-valid unstuffed payloads.

    ``expect``: "reply" (frames must be replies of the length their header's variant needs), "command"
    (commands to ``address``, of the length their header needs) or "any" (either).  Bad frames never
    raise; they are counted in :attr:`bad_frames` with a reason in :attr:`errors` (a Counter): "garbage"
    (bytes before the first delimiter, or a frame whose first byte is neither the address nor a known
    header), "bad_escape", "bad_length" (wrong length for its kind / variant, which covers truncated
    frames), "bad_checksum" and "overlong" (more than the longest frame's bytes without a delimiter).
    Empty frames (two delimiters in a row, as between a frame's closing and the next's opening delimiter)
    are not errors.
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
            if len(payload) < 2:
                return "bad_length"
            length = _command_length(payload[1])
            if length is None:
                return "garbage"
            if len(payload) != length:
                return "bad_length"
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

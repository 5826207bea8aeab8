"""Universal Robots RTDE (Real-Time Data Exchange) codec: packet framing, the variable table, recipes.

Pure Python (struct), no sockets and no Drake Systems; the virtual controller
(:mod:`vitadrake.hardware.virtual.ur`) and the tests both speak through it.

Protocol notes (UR's RTDE guide, protocol version 2, what ur_rtde 1.6 uses):

* TCP port 30004, everything big-endian.  A packet is ``>H size, B type`` followed by its payload;
  ``size`` counts the three header bytes too.
* Packet types (ASCII letters): ``V`` request protocol version, ``v`` get URControl version, ``M``
  text message, ``U`` data package, ``O`` setup outputs, ``I`` setup inputs, ``S`` start, ``P`` pause.
* ``V``: client sends ``>H version``; the controller answers ``>B accepted``.
* ``v``: empty request; the answer is ``>IIII`` major, minor, bugfix, build.
* ``O`` (v2): client sends ``>d frequency`` + comma-separated variable names; the answer is ``>B recipe
  id`` + comma-separated type names, ``NOT_FOUND`` in place of a name the controller does not have.
  (Protocol v1 had no frequency field.)
* ``I``: client sends comma-separated names; the answer is ``>B recipe id`` + types, ``IN_USE`` for an
  input another client holds, ``NOT_FOUND`` for an unknown one; recipe id 0 means the setup failed.
* ``S`` / ``P``: empty requests, answered ``>B accepted``.
* ``U``: ``>B recipe id`` + the recipe's values packed in order (outputs from the controller at the
  requested frequency, inputs from the client whenever it wants to change them).
* ``M`` (v2, controller to client): ``>B len`` message, ``>B len`` source, ``>B warning level``.

Value types: ``BOOL`` and ``UINT8`` (1 byte), ``UINT32`` / ``INT32`` (4), ``UINT64`` / ``DOUBLE`` (8),
``VECTOR3D`` (3 doubles), ``VECTOR6D`` (6 doubles), ``VECTOR6INT32`` / ``VECTOR6UINT32`` (6 x 4 bytes).

The variable table (:data:`OUTPUT_TYPES`, :data:`INPUT_TYPES`) is the standard list of the RTDE guide for
e-Series software 5.x, general-purpose registers included (bits 64..127, int and double 0..47).
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Iterable, Mapping, Sequence

PORT = 30004
HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size  # 3
PROTOCOL_VERSION = 2

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")
PACKET_TYPES = {REQUEST_PROTOCOL_VERSION: "REQUEST_PROTOCOL_VERSION", GET_URCONTROL_VERSION: "GET_URCONTROL_VERSION",
                TEXT_MESSAGE: "TEXT_MESSAGE", DATA_PACKAGE: "DATA_PACKAGE",
                CONTROL_PACKAGE_SETUP_OUTPUTS: "CONTROL_PACKAGE_SETUP_OUTPUTS",
                CONTROL_PACKAGE_SETUP_INPUTS: "CONTROL_PACKAGE_SETUP_INPUTS",
                CONTROL_PACKAGE_START: "CONTROL_PACKAGE_START", CONTROL_PACKAGE_PAUSE: "CONTROL_PACKAGE_PAUSE"}

NOT_FOUND = "NOT_FOUND"
IN_USE = "IN_USE"

# type name -> struct format of one value (big-endian)
TYPE_FORMATS = {
    "BOOL": ">?", "UINT8": ">B", "UINT32": ">I", "UINT64": ">Q", "INT32": ">i", "DOUBLE": ">d",
    "VECTOR3D": ">3d", "VECTOR6D": ">6d", "VECTOR6INT32": ">6i", "VECTOR6UINT32": ">6I",
}
_STRUCTS = {name: struct.Struct(fmt) for name, fmt in TYPE_FORMATS.items()}
_VECTOR_LENGTHS = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}
VECTOR_TYPES = set(_VECTOR_LENGTHS)

# Text message warning levels (protocol v2).
EXCEPTION_MESSAGE, ERROR_MESSAGE, WARNING_MESSAGE, INFO_MESSAGE = 0, 1, 2, 3


def _build_output_types() -> dict[str, str]:
    t = {"timestamp": "DOUBLE"}
    for name in ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
                 "actual_current", "actual_current_window", "joint_control_output", "actual_TCP_pose",
                 "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed"):
        t[name] = "VECTOR6D"
    t["actual_digital_input_bits"] = "UINT64"
    t["joint_temperatures"] = "VECTOR6D"
    t["actual_execution_time"] = "DOUBLE"
    t["robot_mode"] = "INT32"
    t["joint_mode"] = "VECTOR6INT32"
    t["safety_mode"] = "INT32"
    t["safety_status"] = "INT32"
    t["actual_tool_accelerometer"] = "VECTOR3D"
    for name in ("speed_scaling", "target_speed_fraction", "actual_momentum", "actual_main_voltage",
                 "actual_robot_voltage", "actual_robot_current"):
        t[name] = "DOUBLE"
    t["actual_joint_voltage"] = "VECTOR6D"
    t["actual_digital_output_bits"] = "UINT64"
    t["runtime_state"] = "UINT32"
    t["elbow_position"] = "VECTOR3D"
    t["elbow_velocity"] = "VECTOR3D"
    t["robot_status_bits"] = "UINT32"
    t["safety_status_bits"] = "UINT32"
    t["analog_io_types"] = "UINT32"
    for name in ("standard_analog_input0", "standard_analog_input1", "standard_analog_output0",
                 "standard_analog_output1", "io_current"):
        t[name] = "DOUBLE"
    t["euromap67_input_bits"] = "UINT32"
    t["euromap67_output_bits"] = "UINT32"
    t["euromap67_24V_voltage"] = "DOUBLE"
    t["euromap67_24V_current"] = "DOUBLE"
    t["tool_mode"] = "UINT32"
    t["tool_analog_input_types"] = "UINT32"
    t["tool_analog_input0"] = "DOUBLE"
    t["tool_analog_input1"] = "DOUBLE"
    t["tool_output_voltage"] = "INT32"
    t["tool_output_current"] = "DOUBLE"
    t["tool_temperature"] = "DOUBLE"
    t["tcp_force_scalar"] = "DOUBLE"
    for side in ("output", "input"):
        t[f"{side}_bit_registers0_to_31"] = "UINT32"
        t[f"{side}_bit_registers32_to_63"] = "UINT32"
        for i in range(64, 128):
            t[f"{side}_bit_register_{i}"] = "BOOL"
        for i in range(48):
            t[f"{side}_int_register_{i}"] = "INT32"
        for i in range(48):
            t[f"{side}_double_register_{i}"] = "DOUBLE"
    t["tool_output_mode"] = "UINT8"
    t["tool_digital_output0_mode"] = "UINT8"
    t["tool_digital_output1_mode"] = "UINT8"
    t["payload"] = "DOUBLE"
    t["payload_cog"] = "VECTOR3D"
    t["payload_inertia"] = "VECTOR6D"
    t["script_control_line"] = "UINT32"
    t["ft_raw_wrench"] = "VECTOR6D"
    t["joint_position_deviation_ratio"] = "DOUBLE"
    t["collision_detection_ratio"] = "DOUBLE"
    t["time_scale_source"] = "UINT32"
    return t


def _build_input_types() -> dict[str, str]:
    t = {"speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE"}
    for name in ("standard_digital_output_mask", "standard_digital_output", "configurable_digital_output_mask",
                 "configurable_digital_output", "tool_digital_output_mask", "tool_digital_output",
                 "standard_analog_output_mask", "standard_analog_output_type"):
        t[name] = "UINT8"
    t["standard_analog_output_0"] = "DOUBLE"
    t["standard_analog_output_1"] = "DOUBLE"
    t["input_bit_registers0_to_31"] = "UINT32"
    t["input_bit_registers32_to_63"] = "UINT32"
    for i in range(64, 128):
        t[f"input_bit_register_{i}"] = "BOOL"
    for i in range(48):
        t[f"input_int_register_{i}"] = "INT32"
    for i in range(48):
        t[f"input_double_register_{i}"] = "DOUBLE"
    t["external_force_torque"] = "VECTOR6D"
    return t


OUTPUT_TYPES: dict[str, str] = _build_output_types()
INPUT_TYPES: dict[str, str] = _build_input_types()


class RtdeProtocolError(ValueError):
    """A packet or payload that does not follow the protocol."""


# -- values ------------------------------------------------------------------------------------------------

def value_size(type_name: str) -> int:
    return _STRUCTS[type_name].size


def pack_value(type_name: str, value) -> bytes:
    try:
        s = _STRUCTS[type_name]
    except KeyError:
        raise RtdeProtocolError(f"unknown RTDE type {type_name!r}") from None
    if type_name in VECTOR_TYPES:
        values = list(value)
        if len(values) != _VECTOR_LENGTHS[type_name]:
            raise RtdeProtocolError(f"{type_name} needs {_VECTOR_LENGTHS[type_name]} values, got {len(values)}")
        return s.pack(*values)
    return s.pack(value)


def unpack_value(type_name: str, data: bytes, offset: int = 0):
    """``(value, new offset)``; vectors come back as tuples."""
    s = _STRUCTS[type_name]
    if offset + s.size > len(data):
        raise RtdeProtocolError(f"{type_name} at byte {offset}: payload too short ({len(data)} bytes)")
    values = s.unpack_from(data, offset)
    return (values if type_name in VECTOR_TYPES else values[0]), offset + s.size


# -- packets -----------------------------------------------------------------------------------------------

def pack_packet(packet_type: int, payload: bytes = b"") -> bytes:
    size = HEADER_SIZE + len(payload)
    if size > 0xFFFF:
        raise RtdeProtocolError(f"packet of {size} bytes does not fit the 16-bit size field")
    return HEADER.pack(size, packet_type) + payload


class PacketReader:
    """Splits a byte stream into ``(type, payload)`` packets; keeps a partial packet for the next feed."""

    def __init__(self):
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buffer += data
        packets = []
        while len(self._buffer) >= HEADER_SIZE:
            size, ptype = HEADER.unpack_from(self._buffer, 0)
            if size < HEADER_SIZE:
                self._buffer.clear()  # no way to resynchronize inside a corrupt stream
                raise RtdeProtocolError(f"packet size {size} is smaller than its header")
            if len(self._buffer) < size:
                break
            packets.append((ptype, bytes(self._buffer[HEADER_SIZE:size])))
            del self._buffer[:size]
        return packets

    @property
    def pending(self) -> int:
        return len(self._buffer)


def _u8(payload: bytes, what: str) -> int:
    if len(payload) < 1:
        raise RtdeProtocolError(f"{what}: empty payload")
    return payload[0]


def encode_protocol_version_request(version: int = PROTOCOL_VERSION) -> bytes:
    return pack_packet(REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))


def decode_protocol_version_request(payload: bytes) -> int:
    if len(payload) != 2:
        raise RtdeProtocolError(f"protocol version request: expected 2 bytes, got {len(payload)}")
    return struct.unpack(">H", payload)[0]


def encode_accepted_reply(packet_type: int, accepted: bool) -> bytes:
    """The one-byte ``accepted`` answer to ``V``, ``S`` and ``P``."""
    return pack_packet(packet_type, struct.pack(">B", 1 if accepted else 0))


def decode_accepted_reply(payload: bytes) -> bool:
    return bool(_u8(payload, "accepted reply"))


def encode_controller_version_request() -> bytes:
    return pack_packet(GET_URCONTROL_VERSION)


def encode_controller_version_reply(major: int, minor: int, bugfix: int, build: int) -> bytes:
    return pack_packet(GET_URCONTROL_VERSION, struct.pack(">IIII", major, minor, bugfix, build))


def decode_controller_version_reply(payload: bytes) -> tuple[int, int, int, int]:
    if len(payload) != 16:
        raise RtdeProtocolError(f"controller version: expected 16 bytes, got {len(payload)}")
    return struct.unpack(">IIII", payload)


def _names(text: bytes) -> list[str]:
    return [n.strip() for n in text.decode("ascii", errors="replace").split(",") if n.strip()]


def encode_setup_outputs_request(names: Sequence[str], frequency: float,
                                 protocol_version: int = PROTOCOL_VERSION) -> bytes:
    body = ",".join(names).encode("ascii")
    if protocol_version >= 2:
        body = struct.pack(">d", frequency) + body
    return pack_packet(CONTROL_PACKAGE_SETUP_OUTPUTS, body)


def decode_setup_outputs_request(payload: bytes, protocol_version: int = PROTOCOL_VERSION
                                 ) -> tuple[float | None, list[str]]:
    """``(frequency or None for protocol v1, names)``.  A trailing comma (ur_rtde sends one) is ignored."""
    if protocol_version >= 2:
        if len(payload) < 8:
            raise RtdeProtocolError("setup outputs: missing the frequency field")
        return struct.unpack(">d", payload[:8])[0], _names(payload[8:])
    return None, _names(payload)


def encode_setup_inputs_request(names: Sequence[str]) -> bytes:
    return pack_packet(CONTROL_PACKAGE_SETUP_INPUTS, ",".join(names).encode("ascii"))


def decode_setup_inputs_request(payload: bytes) -> list[str]:
    return _names(payload)


def encode_setup_reply(packet_type: int, recipe_id: int, types: Sequence[str]) -> bytes:
    """The answer to ``O`` or ``I``: recipe id + comma-separated types (or NOT_FOUND / IN_USE)."""
    return pack_packet(packet_type, struct.pack(">B", recipe_id) + ",".join(types).encode("ascii"))


def decode_setup_reply(payload: bytes) -> tuple[int, list[str]]:
    return _u8(payload, "setup reply"), _names(payload[1:])


def encode_start_request() -> bytes:
    return pack_packet(CONTROL_PACKAGE_START)


def encode_pause_request() -> bytes:
    return pack_packet(CONTROL_PACKAGE_PAUSE)


def encode_text_message(message: str, source: str = "vitadrake", level: int = INFO_MESSAGE) -> bytes:
    m, s = message.encode("utf-8")[:255], source.encode("utf-8")[:255]
    return pack_packet(TEXT_MESSAGE, struct.pack(">B", len(m)) + m + struct.pack(">B", len(s)) + s
                       + struct.pack(">B", level))


def decode_text_message(payload: bytes) -> tuple[str, str, int]:
    try:
        n = payload[0]
        message = payload[1:1 + n].decode("utf-8", errors="replace")
        k = payload[1 + n]
        source = payload[2 + n:2 + n + k].decode("utf-8", errors="replace")
        level = payload[2 + n + k]
    except IndexError:
        raise RtdeProtocolError("text message: payload too short") from None
    return message, source, level


# -- recipes -----------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Recipe:
    """An agreed list of variables: ``pack`` / ``unpack`` the payload of a ``U`` data package."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    def __post_init__(self):
        if len(self.names) != len(self.types):
            raise RtdeProtocolError(f"recipe {self.recipe_id}: {len(self.names)} names but {len(self.types)} types")
        for n, t in zip(self.names, self.types):
            if t not in _STRUCTS:
                raise RtdeProtocolError(f"recipe {self.recipe_id}: variable {n!r} has no usable type ({t})")

    @classmethod
    def from_table(cls, recipe_id: int, names: Iterable[str], table: Mapping[str, str]) -> Recipe:
        names = tuple(names)
        return cls(recipe_id, names, tuple(table[n] for n in names))

    @property
    def payload_size(self) -> int:
        return 1 + sum(value_size(t) for t in self.types)

    def pack_payload(self, values: Mapping[str, object] | Sequence[object]) -> bytes:
        if isinstance(values, Mapping):
            missing = [n for n in self.names if n not in values]
            if missing:
                raise RtdeProtocolError(f"recipe {self.recipe_id}: no value for {missing}")
            values = [values[n] for n in self.names]
        if len(values) != len(self.names):
            raise RtdeProtocolError(f"recipe {self.recipe_id}: {len(self.names)} values needed, got {len(values)}")
        return struct.pack(">B", self.recipe_id) + b"".join(pack_value(t, v) for t, v in zip(self.types, values))

    def pack(self, values) -> bytes:
        """A whole ``U`` packet."""
        return pack_packet(DATA_PACKAGE, self.pack_payload(values))

    def unpack(self, payload: bytes) -> dict[str, object]:
        if not payload or payload[0] != self.recipe_id:
            raise RtdeProtocolError(f"data package for recipe {payload[:1].hex() or '?'}, expected {self.recipe_id}")
        if len(payload) != self.payload_size:
            raise RtdeProtocolError(f"recipe {self.recipe_id}: payload of {len(payload)} bytes, "
                                    f"expected {self.payload_size}")
        out, offset = {}, 1
        for n, t in zip(self.names, self.types):
            out[n], offset = unpack_value(t, payload, offset)
        return out

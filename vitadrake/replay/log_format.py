"""The vitadrake session log: an MCAP file of JSON messages, one channel per topic.

A session log holds everything the estimator was given during a run, at full precision, so a replay
reproduces the run exactly. Every message is UTF-8 JSON (MCAP message encoding ``json``, schema
encoding ``jsonschema``); binary fields are base64 strings (``"contentEncoding": "base64"``), as
Foxglove reads JSON. Topics with a Foxglove schema use it, so Foxglove shows the images, the camera
model and the camera frame without a converter; the rest use the documented ``vitadrake.*`` JSON
schemas below (``SCHEMAS``).

Static topics (one message each, written first, log time 0):

=====================  ==========================  ================================================
topic                  schema                      content
=====================  ==========================  ================================================
/vitadrake/session     vitadrake.Session           format version, joint names (plant order), taxel
                                                   count, whether a label image and the estimate are
                                                   recorded, the frame period (s), free-form
                                                   metadata (JSON object)
/vitadrake/scenario    vitadrake.Scenario          the scenario YAML text, verbatim
/camera/calibration    foxglove.CameraCalibration  width, height (px), K (3x3 row-major, px), P, no
                                                   distortion (Drake's pinhole camera)
=====================  ==========================  ================================================

Per-frame topics (one message each per frame; the MCAP ``sequence`` field and the JSON ``frame``
field, where there is one, carry the frame index; log time = the frame's Drake time in ns):

=====================  ==========================  ================================================
topic                  schema                      content
=====================  ==========================  ================================================
/camera/color          foxglove.RawImage           ``rgba8``: ImageRgba8U bytes, row-major
/camera/depth          foxglove.RawImage           ``32FC1``: ImageDepth32F, metres, float32 little
                                                   endian raw bytes (NaN, inf and 0 kept bit-exact)
/camera/label          foxglove.RawImage           ``16UC1``: ImageLabel16I int16 little-endian
                       (only if recorded)          bytes (Drake's labels are >= 0, so Foxglove's
                                                   unsigned view shows the same values; the reader
                                                   decodes int16)
/tf                    foxglove.FrameTransform     X_WC as ``world`` -> ``camera`` (m, quaternion);
                                                   for display only: a quaternion is not bit-exact
/robot/positions       vitadrake.JointPositions    joint angles (rad or m), plant order, with names
/hand/taxels           vitadrake.TaxelValues       raw taxel readings (sensor units), hand order
/vitadrake/estimate    vitadrake.Estimate          the estimator's output from the frame's inputs
                       (only if recorded)          (``vitadrake run`` records it): the pose
                                                   (X_WO, and the backbone's X_WO_visual) as
                                                   row-major 4x4s, pose_valid, refined, the pose
                                                   source (vision, repaired_by_touch, held_by_touch,
                                                   last_good_pose, none), how well touch determines
                                                   it (constrained directions 0..6 and the six
                                                   singular values, m, largest first)
/vitadrake/frame       vitadrake.Frame             the frame's Drake time (s, exact float), host
                                                   wall-clock time (s), X_WC as a row-major 4x4
                                                   (exact), the frame's topics. Written last: a
                                                   frame is complete when its marker and every topic
                                                   it lists were read
=====================  ==========================  ================================================

A frame is one tick of the estimator: its time is the tick's, its inputs are what the estimator read
at that tick, and its estimate is what the estimator computed from them then (the recorder writes the
frame one period later, when that result is out: Drake runs an instant's publish events before its
updates). So frame k's estimate is row k of trajectory.npz -- whose time is one period later, the
instant the episode log sampled it -- and a log holds as many frames as trajectory.npz rows; a replay
of the log reproduces them (``vitadrake replay`` writes them to its own trajectory.npz). In format
version 2 logs the estimate was the one out at the frame's time, the previous frame's (at the first
frame: ``none``), and the last frame had no row.

MCAP times: a per-frame message's log time is the frame's Drake time (ns, from the start of the run),
its publish time the host's wall-clock time (ns since the Unix epoch) when it was written; the
static messages have both 0. The MCAP header's profile is ``vitadrake``.

Numbers in JSON are written with Python's shortest round-trip ``repr``, so float64 values read back
bit-identical; non-finite values, which JSON has no numbers for, are the strings ``"NaN"``,
``"Infinity"`` and ``"-Infinity"`` (a NaN's payload bits are not kept). Timestamps in Foxglove
messages are ``{"sec", "nsec"}`` of the Drake time rounded to the nanosecond; the exact time is the
marker's ``time_s``.
"""

import base64
import dataclasses
import json
import math
from collections.abc import Iterable

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.sensors import (
    CameraInfo,
    ImageDepth32F,
    ImageLabel16I,
    ImageRgba8U,
)

from vitadrake.estimation.types import POSE_SOURCES

# 2: the optional /vitadrake/estimate topic (a version 1 reader would take its frames for incomplete).
# 3: a frame's estimate is the one computed from its own inputs (version 2: the previous frame's); the
#    messages are the same.
FORMAT_VERSION = 3
PROFILE = "vitadrake"            # MCAP header profile (free-form: no well-known profile fits JSON logs)
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

TOPIC_SESSION = "/vitadrake/session"
TOPIC_SCENARIO = "/vitadrake/scenario"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_COLOR = "/camera/color"
TOPIC_DEPTH = "/camera/depth"
TOPIC_LABEL = "/camera/label"
TOPIC_TF = "/tf"
TOPIC_POSITIONS = "/robot/positions"
TOPIC_TAXELS = "/hand/taxels"
TOPIC_ESTIMATE = "/vitadrake/estimate"
TOPIC_FRAME = "/vitadrake/frame"

STATIC_TOPICS = (TOPIC_SESSION, TOPIC_SCENARIO, TOPIC_CALIBRATION)
FRAME_TOPICS = (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_LABEL, TOPIC_TF, TOPIC_POSITIONS, TOPIC_TAXELS, TOPIC_ESTIMATE,
                TOPIC_FRAME)
IMAGE_TOPICS = (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_LABEL)

WORLD_FRAME_ID = "world"
CAMERA_FRAME_ID = "camera"   # Drake's camera frame C is the optical frame Foxglove expects (+z forward)

# Image kinds: (RawImage encoding, numpy dtype (little endian), channels, Drake image class).
IMAGE_KINDS = {
    TOPIC_COLOR: ("rgba8", np.dtype("u1"), 4, ImageRgba8U),
    TOPIC_DEPTH: ("32FC1", np.dtype("<f4"), 1, ImageDepth32F),
    TOPIC_LABEL: ("16UC1", np.dtype("<i2"), 1, ImageLabel16I),
}

# ---------------------------------------------------------------------------------------------------
# Schemas. Foxglove's are written out with the fields Foxglove reads (same names, same types).

_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_FLOAT = {"oneOf": [{"type": "number"}, {"type": "string", "enum": ["NaN", "Infinity", "-Infinity"]}]}
_FLOATS = {"type": "array", "items": _FLOAT}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}


def _object(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": properties}


SCHEMAS = {
    "foxglove.RawImage": _object("foxglove.RawImage", "A raw image", {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0}, "height": {"type": "integer", "minimum": 0},
        "encoding": {"type": "string"}, "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"}}),
    "foxglove.CameraCalibration": _object("foxglove.CameraCalibration", "Camera calibration parameters", {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0}, "height": {"type": "integer", "minimum": 0},
        "distortion_model": {"type": "string"},
        "D": {"type": "array", "items": {"type": "number"}},
        "K": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
        "R": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
        "P": {"type": "array", "items": {"type": "number"}, "minItems": 12, "maxItems": 12}}),
    "foxglove.FrameTransform": _object("foxglove.FrameTransform", "A transform between two frames", {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT}),
    "vitadrake.Session": _object("vitadrake.Session", "What a vitadrake session log records", {
        "format_version": {"type": "integer"},
        "vitadrake_version": {"type": "string"},
        "joint_names": {"type": "array", "items": {"type": "string"},
                        "description": "robot_positions entries, in the robot plant's order"},
        "taxel_count": {"type": "integer", "minimum": 0, "description": "taxel_values entries"},
        "label_image": {"type": "boolean", "description": "whether /camera/label is recorded"},
        "estimate": {"type": "boolean", "description": "whether /vitadrake/estimate is recorded"},
        "period_s": {"type": ["number", "null"], "description": "recording period, seconds"},
        "metadata": {"type": "object", "description": "free-form (host, operator, notes, ...)"}}),
    "vitadrake.Scenario": _object("vitadrake.Scenario", "The scenario the session ran", {
        "yaml": {"type": "string", "description": "the scenario YAML text, verbatim"}}),
    "vitadrake.JointPositions": _object("vitadrake.JointPositions", "robot_positions of one frame", {
        "timestamp": _TIME, "frame": {"type": "integer"},
        "name": {"type": "array", "items": {"type": "string"}},
        "position": {**_FLOATS, "description": "rad (revolute) or m (prismatic), plant order"}}),
    "vitadrake.TaxelValues": _object("vitadrake.TaxelValues", "taxel_values of one frame", {
        "timestamp": _TIME, "frame": {"type": "integer"},
        "values": {**_FLOATS, "description": "raw readings, one per taxel, the hand's own order"}}),
    "vitadrake.Estimate": _object("vitadrake.Estimate", "The estimator's output computed from one frame's inputs", {
        "timestamp": _TIME, "frame": {"type": "integer"},
        "pose_source": {"type": "string", "enum": list(POSE_SOURCES),
                        "description": "where X_WO came from: vision agreed with touch, repaired by touch, held "
                                       "by touch alone (vision lost), the last good pose, or none yet"},
        "constrained_directions": {"type": "integer", "minimum": 0, "maximum": 6,
                                   "description": "pose directions the active taxels determine"},
        "touch_singular_values": {**_FLOATS, "minItems": 6, "maxItems": 6,
                                  "description": "of the contact Jacobian, m, largest first"},
        "pose_valid": {"type": "boolean", "description": "whether X_WO is a pose"},
        "refined": {"type": "boolean", "description": "whether the refiner ran on this frame"},
        "X_WO": {**_FLOATS, "minItems": 16, "maxItems": 16, "description": "output pose in W, row-major 4x4"},
        "X_WO_visual": {**_FLOATS, "minItems": 16, "maxItems": 16,
                        "description": "the backbone's pose in W, row-major 4x4 (NaN: none)"}}),
    "vitadrake.Frame": _object("vitadrake.Frame", "One frame's timing and camera pose; written last", {
        "timestamp": _TIME, "frame": {"type": "integer"},
        "time_s": {**_FLOAT, "description": "Drake time of the frame, seconds (exact)"},
        "host_time_s": {**_FLOAT, "description": "host wall-clock time when written, seconds"},
        "X_WC": {**_FLOATS, "minItems": 16, "maxItems": 16, "description": "camera pose in W, row-major 4x4"},
        "topics": {"type": "array", "items": {"type": "string"}}}),
}

TOPIC_SCHEMAS = {
    TOPIC_SESSION: "vitadrake.Session", TOPIC_SCENARIO: "vitadrake.Scenario",
    TOPIC_CALIBRATION: "foxglove.CameraCalibration", TOPIC_COLOR: "foxglove.RawImage",
    TOPIC_DEPTH: "foxglove.RawImage", TOPIC_LABEL: "foxglove.RawImage", TOPIC_TF: "foxglove.FrameTransform",
    TOPIC_POSITIONS: "vitadrake.JointPositions", TOPIC_TAXELS: "vitadrake.TaxelValues",
    TOPIC_ESTIMATE: "vitadrake.Estimate", TOPIC_FRAME: "vitadrake.Frame",
}


def schema_bytes(name: str) -> bytes:
    return json.dumps(SCHEMAS[name], sort_keys=True).encode()


# ---------------------------------------------------------------------------------------------------
# Scalars, times and JSON.

_NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def encode_float(x: float):
    x = float(x)
    if math.isfinite(x):
        return x
    return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")


def encode_floats(values) -> list:
    a = np.asarray(values, dtype=np.float64).ravel()
    if np.isfinite(a).all():
        return a.tolist()   # Python floats: json writes their shortest round-trip repr
    return [encode_float(x) for x in a.tolist()]


def decode_float(x) -> float:
    return _NONFINITE[x] if isinstance(x, str) else float(x)


def decode_floats(values) -> np.ndarray:
    return np.array([decode_float(x) for x in values], dtype=np.float64)


def time_ns(t_s: float) -> int:
    """A Drake time (s) as an MCAP log time (ns, rounded; negative times are not representable)."""
    if not (math.isfinite(t_s) and t_s >= 0):
        raise ValueError(f"a log time must be finite and >= 0 s, got {t_s}")
    return round(t_s * 1e9)


def foxglove_time(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def dumps(message: dict) -> bytes:
    # allow_nan=False: a stray NaN would make invalid JSON that Foxglove refuses.
    return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()


def loads(data: bytes) -> dict:
    return json.loads(data)


# ---------------------------------------------------------------------------------------------------
# Images.

def image_array(image, topic: str) -> np.ndarray:
    """The pixels of a Drake image (or an array) as the (H, W[, C]) array recorded on ``topic``."""
    _, dtype, channels, _ = IMAGE_KINDS[topic]
    a = np.asarray(image.data if hasattr(image, "data") else image)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] != channels:
        raise ValueError(f"{topic}: expected an image with {channels} channel(s), got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=dtype)


def encode_raw_image(topic: str, image, t_ns: int) -> bytes:
    encoding, dtype, channels, _ = IMAGE_KINDS[topic]
    a = image_array(image, topic)
    h, w = a.shape[:2]
    head = dumps({"timestamp": foxglove_time(t_ns), "frame_id": CAMERA_FRAME_ID, "width": w, "height": h,
                  "encoding": encoding, "step": w * channels * dtype.itemsize})
    # Base64 never needs JSON escaping: splicing it in skips json's scan of ~400 kB a frame.
    return b"".join((head[:-1], b',"data":"', base64.b64encode(a.tobytes()), b'"}'))


def decode_raw_image(topic: str, data: bytes) -> np.ndarray:
    """The (H, W, C) array of a RawImage message on ``topic`` (a read-only view of the decoded bytes)."""
    encoding, dtype, channels, _ = IMAGE_KINDS[topic]
    m = loads(data)
    if m["encoding"] != encoding:
        raise ValueError(f"{topic}: expected encoding {encoding!r}, got {m['encoding']!r}")
    w, h, step = m["width"], m["height"], m["step"]
    raw = np.frombuffer(base64.b64decode(m["data"]), dtype=np.uint8).reshape(h, step)
    row = w * channels * dtype.itemsize
    return raw[:, :row].view(dtype).reshape(h, w, channels)   # step may include padding


def drake_image(topic: str, pixels: np.ndarray):
    """A Drake image (ImageRgba8U, ImageDepth32F or ImageLabel16I by topic) holding ``pixels``."""
    _, _, channels, cls = IMAGE_KINDS[topic]
    h, w = pixels.shape[:2]
    image = cls(w, h)
    image.mutable_data[:] = pixels.reshape(h, w, channels)
    return image


# ---------------------------------------------------------------------------------------------------
# Static messages.

def encode_session(joint_names: Iterable[str], taxel_count: int, label_image: bool,
                   period_s: float | None, metadata: dict | None, vitadrake_version: str,
                   estimate: bool = False) -> bytes:
    return dumps({"format_version": FORMAT_VERSION, "vitadrake_version": vitadrake_version,
                  "joint_names": [str(n) for n in joint_names], "taxel_count": int(taxel_count),
                  "label_image": bool(label_image), "estimate": bool(estimate),
                  "period_s": None if period_s is None else float(period_s), "metadata": dict(metadata or {})})


def encode_scenario(yaml_text: str) -> bytes:
    return dumps({"yaml": str(yaml_text)})


def encode_camera_calibration(camera_info: CameraInfo, t_ns: int = 0) -> bytes:
    fx, fy = camera_info.focal_x(), camera_info.focal_y()
    cx, cy = camera_info.center_x(), camera_info.center_y()
    return dumps({"timestamp": foxglove_time(t_ns), "frame_id": CAMERA_FRAME_ID,
                  "width": camera_info.width(), "height": camera_info.height(),
                  "distortion_model": "", "D": [],
                  "K": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
                  "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                  "P": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]})


def decode_camera_calibration(data: bytes) -> CameraInfo:
    m = loads(data)
    K = m["K"]
    return CameraInfo(width=m["width"], height=m["height"], focal_x=K[0], focal_y=K[4],
                      center_x=K[2], center_y=K[5])


# ---------------------------------------------------------------------------------------------------
# Per-frame messages.

def encode_frame_transform(X_WC: RigidTransform, t_ns: int) -> bytes:
    p = X_WC.translation()
    q = X_WC.rotation().ToQuaternion()
    return dumps({"timestamp": foxglove_time(t_ns), "parent_frame_id": WORLD_FRAME_ID,
                  "child_frame_id": CAMERA_FRAME_ID,
                  "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                  "rotation": {"x": q.x(), "y": q.y(), "z": q.z(), "w": q.w()}})


def encode_joint_positions(frame: int, joint_names, positions, t_ns: int) -> bytes:
    return dumps({"timestamp": foxglove_time(t_ns), "frame": int(frame), "name": list(joint_names),
                  "position": encode_floats(positions)})


def decode_joint_positions(data: bytes) -> np.ndarray:
    return decode_floats(loads(data)["position"])


def encode_taxel_values(frame: int, values, t_ns: int) -> bytes:
    return dumps({"timestamp": foxglove_time(t_ns), "frame": int(frame), "values": encode_floats(values)})


def decode_taxel_values(data: bytes) -> np.ndarray:
    return decode_floats(loads(data)["values"])


def encode_frame_marker(frame: int, time_s: float, host_time_s: float, X_WC: RigidTransform,
                        topics: Iterable[str], t_ns: int) -> bytes:
    return dumps({"timestamp": foxglove_time(t_ns), "frame": int(frame), "time_s": encode_float(time_s),
                  "host_time_s": encode_float(host_time_s), "X_WC": encode_floats(X_WC.GetAsMatrix4()),
                  "topics": list(topics)})


def decode_frame_marker(data: bytes) -> dict:
    """{frame, time_s, host_time_s, X_WC (RigidTransform), topics (tuple)} of a vitadrake.Frame message."""
    m = loads(data)
    return {"frame": int(m["frame"]), "time_s": decode_float(m["time_s"]),
            "host_time_s": decode_float(m["host_time_s"]),
            "X_WC": RigidTransform(decode_floats(m["X_WC"]).reshape(4, 4)), "topics": tuple(m["topics"])}


# ---------------------------------------------------------------------------------------------------
# The estimate.

@dataclasses.dataclass(frozen=True)
class FrameEstimate:
    """What /vitadrake/estimate records of a frame: the estimator's output pose ``X_WO`` (its
    ``X_WO_refined``) and the backbone's ``X_WO_visual`` (RigidTransforms; NaN where there is none),
    ``pose_valid``, ``refined``, ``pose_source`` (one of POSE_SOURCES), ``constrained_directions``
    (0..6) and ``touch_singular_values`` (6,), as ``refinement.touch_determination`` gives them."""

    pose_source: str
    constrained_directions: int
    touch_singular_values: np.ndarray
    pose_valid: bool
    refined: bool
    X_WO: RigidTransform
    X_WO_visual: RigidTransform

    @classmethod
    def from_result(cls, result) -> "FrameEstimate":
        """The estimate of an estimator's FrameResult (vitadrake.estimation.types)."""
        return cls(pose_source=result.pose_source, constrained_directions=int(result.constrained_directions),
                   touch_singular_values=np.array(result.touch_singular_values, dtype=np.float64),
                   pose_valid=bool(result.pose_valid), refined=bool(result.refined),
                   X_WO=RigidTransform(result.X_WO_refined), X_WO_visual=RigidTransform(result.X_WO_visual))


def check_estimate(estimate: FrameEstimate, where: str) -> None:
    """ValueError naming the field when ``estimate`` cannot be recorded as a vitadrake.Estimate."""
    if not isinstance(estimate, FrameEstimate):
        raise ValueError(f"{where}: estimate must be a FrameEstimate, got {type(estimate).__name__}")
    if estimate.pose_source not in POSE_SOURCES:
        raise ValueError(f"{where}: estimate.pose_source {estimate.pose_source!r} is not one of {', '.join(POSE_SOURCES)}")
    d = estimate.constrained_directions
    if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or not 0 <= d <= 6:
        raise ValueError(f"{where}: estimate.constrained_directions must be an integer 0..6, got {d!r}")
    if np.shape(estimate.touch_singular_values) != (6,):
        raise ValueError(f"{where}: estimate.touch_singular_values must hold 6 values, got shape "
                         f"{np.shape(estimate.touch_singular_values)}")


def encode_estimate(frame: int, estimate: FrameEstimate, t_ns: int) -> bytes:
    return dumps({"timestamp": foxglove_time(t_ns), "frame": int(frame), "pose_source": estimate.pose_source,
                  "constrained_directions": int(estimate.constrained_directions),
                  "touch_singular_values": encode_floats(estimate.touch_singular_values),
                  "pose_valid": bool(estimate.pose_valid), "refined": bool(estimate.refined),
                  "X_WO": encode_floats(estimate.X_WO.GetAsMatrix4()),
                  "X_WO_visual": encode_floats(estimate.X_WO_visual.GetAsMatrix4())})


def decode_estimate(data: bytes) -> FrameEstimate:
    m = loads(data)
    sigma = decode_floats(m["touch_singular_values"])
    sigma.flags.writeable = False
    return FrameEstimate(pose_source=str(m["pose_source"]), constrained_directions=int(m["constrained_directions"]),
                         touch_singular_values=sigma, pose_valid=bool(m["pose_valid"]), refined=bool(m["refined"]),
                         X_WO=RigidTransform(decode_floats(m["X_WO"]).reshape(4, 4)),
                         X_WO_visual=RigidTransform(decode_floats(m["X_WO_visual"]).reshape(4, 4)))

"""SessionLog: reads a vitadrake session log (see log_format), complete or cut short.

The file is scanned once, record by record, from the start: no summary or index is needed, so a log
whose recording was interrupted (no summary, no footer, a chunk cut in half) opens too. Every chunk
that is whole and passes its CRC is kept. A log cut short (a record that ends past the end of the file,
no footer) stops the scan there, with a :class:`TruncatedLogWarning` saying how many frames were
recovered. A whole chunk that fails its CRC or does not decompress (a corrupt byte on the disk) is
skipped, with a :class:`CorruptLogWarning` naming its byte offset, and the scan reads on: the frames in
later good chunks are kept. A frame counts only when its ``/vitadrake/frame`` marker and every message
the marker lists were read.

The scan keeps the small messages (timing, poses, joint positions, taxels) decoded in memory and only
the location of the images; :meth:`SessionLog.frame` reads a frame's chunk again when asked (the last
few chunks and frames are memoized, so a replay in time order decodes each chunk once). A long log
therefore costs memory for its vectors, not its images.
"""

import dataclasses
import functools
import os
import struct
import warnings
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk
from pydrake.math import RigidTransform
from pydrake.systems.sensors import CameraInfo

from vitadrake.replay import log_format as lf

MCAP_MAGIC = b"\x89MCAP0\r\n"


class SessionLogError(ValueError):
    """A file that is not a readable vitadrake session log (the message names the file)."""


class SessionLogWarning(UserWarning):
    """Frames of the log could not be read (see the subclasses); the others were recovered."""


class TruncatedLogWarning(SessionLogWarning):
    """The log ends before its footer: the recording was interrupted; complete frames were recovered."""


class CorruptLogWarning(SessionLogWarning):
    """Whole chunks of the log are corrupt (CRC or decompression fails): they were skipped, the frames
    of the other chunks were recovered."""


@dataclasses.dataclass(frozen=True)
class LogFrame:
    """One recorded frame. The arrays are read-only: ``color`` (H, W, 4) uint8, ``depth`` (H, W, 1)
    float32 metres, ``label`` (H, W, 1) int16 or None, ``robot_positions`` (n,), ``taxel_values`` (m,).
    ``estimate``: the estimator's output computed from this frame's inputs (a log_format.FrameEstimate:
    pose, pose source, constrained directions, touch singular values; in a format version 2 log, the
    previous frame's), None when the log does not record it."""

    index: int                 # the frame index the recorder gave it (0, 1, ...)
    time_s: float              # Drake time of the frame
    host_time_s: float         # host wall-clock time when it was written
    X_WC: RigidTransform
    robot_positions: np.ndarray
    taxel_values: np.ndarray
    color: np.ndarray
    depth: np.ndarray
    label: np.ndarray | None = None
    estimate: lf.FrameEstimate | None = None

    def color_image(self):
        return lf.drake_image(lf.TOPIC_COLOR, self.color)

    def depth_image(self):
        return lf.drake_image(lf.TOPIC_DEPTH, self.depth)

    def label_image(self):
        return None if self.label is None else lf.drake_image(lf.TOPIC_LABEL, self.label)


@dataclasses.dataclass
class _FrameEntry:   # what the scan keeps of a frame: everything but the pixels
    marker: dict
    robot_positions: np.ndarray
    taxel_values: np.ndarray
    image_chunks: dict[str, int]   # topic -> index into SessionLog._chunks
    estimate: lf.FrameEstimate | None = None


def _read_chunk(body: bytes, validate_crc: bool = True):
    """The records of one Chunk record's body; raises if it is cut short or fails its CRC."""
    return breakup_chunk(Chunk.read(ReadDataStream(BytesIO(body))), validate_crc=validate_crc)


class SessionLog:
    """A session log opened for reading. ``len(log)`` frames, in time order: ``log.frame(i)``,
    ``iter(log)``; static data: ``scenario_text``, ``camera_info``, ``X_WC`` (of the first frame),
    ``joint_names``, ``taxel_count``, ``has_label_image``, ``has_estimate``, ``period_s``, ``metadata``;
    ``estimates``: every frame's estimate (read without the images); ``truncated``
    tells whether the recording was cut short (a :class:`TruncatedLogWarning` is issued on opening one
    unless ``warn=False``)."""

    def __init__(self, path, *, warn: bool = True):
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"session log {self.path} does not exist (or is not a file)")
        self._chunks = []            # (offset, length) of each good Chunk record's body
        self._channels = {}          # channel id -> topic
        self._static = {}            # static topic -> message bytes
        self.truncated = False
        self.truncation_reason = ""
        self.corrupt_chunks: list[int] = []   # byte offsets of the chunks skipped as corrupt
        self._corrupt_before_good = False     # the first chunk of the file was corrupt
        entries = self._scan()
        if lf.TOPIC_SESSION not in self._static:
            why = (f": its first chunk (at byte {self.corrupt_chunks[0]}) is corrupt" if self._corrupt_before_good
                   else ": the recording was cut before its first chunk" if self.truncated else "")
            raise SessionLogError(
                f"{self.path} is an MCAP file but has no vitadrake channels (no {lf.TOPIC_SESSION} message{why})")
        session = lf.loads(self._static[lf.TOPIC_SESSION])
        if session.get("format_version", 0) > lf.FORMAT_VERSION:
            raise SessionLogError(f"{self.path} has log format version {session['format_version']}; this "
                                  f"vitadrake reads up to {lf.FORMAT_VERSION}")
        self.session = session
        self.format_version: int = int(session.get("format_version", 0))
        self.joint_names: tuple[str, ...] = tuple(session["joint_names"])
        self.taxel_count: int = int(session["taxel_count"])
        self.has_label_image: bool = bool(session["label_image"])
        self.has_estimate: bool = bool(session.get("estimate", False))   # format version 2 on
        self.metadata: dict = dict(session.get("metadata", {}))
        self.scenario_text: str = lf.loads(self._static[lf.TOPIC_SCENARIO])["yaml"] \
            if lf.TOPIC_SCENARIO in self._static else ""
        self.camera_info: CameraInfo | None = lf.decode_camera_calibration(self._static[lf.TOPIC_CALIBRATION]) \
            if lf.TOPIC_CALIBRATION in self._static else None
        complete = {i: e for i, e in entries.items() if _is_complete(e)}
        self.incomplete_frames = len(entries) - len(complete)
        # Time order (ties keep recording order).
        self._entries = sorted(complete.values(), key=lambda e: (e.marker["time_s"], e.marker["frame"]))
        self.frame_times_s = np.array([e.marker["time_s"] for e in self._entries], dtype=np.float64)
        self.frame_times_s.flags.writeable = False
        recorded = session.get("period_s")
        self.period_s: float | None = float(recorded) if recorded is not None else (
            float(np.median(np.diff(self.frame_times_s))) if len(self) > 1 else None)
        # Memos only (outputs never depend on them): replay in time order decodes each chunk once.
        self._chunk_images = functools.lru_cache(maxsize=2)(self._chunk_images_uncached)
        self._frame_memo = functools.lru_cache(maxsize=2)(self._frame_uncached)
        if self.truncated and warn:
            span = (f" (t = {self.frame_times_s[0]:.3f} .. {self.frame_times_s[-1]:.3f} s)" if len(self) else "")
            warnings.warn(f"session log {self.path} is truncated ({self.truncation_reason}): the recording was "
                          f"interrupted; recovered {len(self)} complete frames{span}"
                          f"{f', dropped {self.incomplete_frames} incomplete' if self.incomplete_frames else ''}",
                          TruncatedLogWarning, stacklevel=2)
        if self.corrupt_chunks and warn:
            where = ", ".join(str(b) for b in self.corrupt_chunks[:5]) + (", ..." if len(self.corrupt_chunks) > 5 else "")
            warnings.warn(f"session log {self.path}: {len(self.corrupt_chunks)} corrupt chunk"
                          f"{'s' if len(self.corrupt_chunks) > 1 else ''} at byte {where} skipped (CRC or "
                          f"decompression fails); recovered {len(self)} complete frames from the other chunks"
                          f"{f', dropped {self.incomplete_frames} incomplete' if self.incomplete_frames else ''}",
                          CorruptLogWarning, stacklevel=2)

    # -- frames ----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._entries)

    @property
    def num_frames(self) -> int:
        return len(self._entries)

    def __iter__(self) -> Iterator[LogFrame]:
        return (self.frame(i) for i in range(len(self)))

    @property
    def estimates(self) -> list:
        """Each frame's estimate (log_format.FrameEstimate, time order; None for every frame of a log
        that does not record it), read without decoding any image."""
        return [e.estimate for e in self._entries]

    @property
    def X_WC(self) -> RigidTransform:
        """The camera pose (calibration) of the first frame; every frame carries its own as ``X_WC``."""
        return self._entries[0].marker["X_WC"] if len(self) else RigidTransform()

    @property
    def start_time_s(self) -> float:
        return float(self.frame_times_s[0]) if len(self) else 0.0

    @property
    def end_time_s(self) -> float:
        """Time of the last frame: advance a Simulator to it (then ``AdvancePendingEvents()``) to replay
        every frame."""
        return float(self.frame_times_s[-1]) if len(self) else 0.0

    @property
    def duration_s(self) -> float:
        return self.end_time_s - self.start_time_s

    def index_at(self, t: float, tolerance_s: float = 0.0) -> int:
        """Position (time order) of the last frame with ``time_s <= t + tolerance_s``; 0 before the first."""
        i = int(np.searchsorted(self.frame_times_s, t + tolerance_s, side="right")) - 1
        return max(i, 0)

    def frame(self, i: int) -> LogFrame:
        """The ``i``-th frame in time order."""
        return self._frame_memo(i)

    def _frame_uncached(self, i: int) -> LogFrame:
        if not 0 <= i < len(self):
            raise IndexError(f"session log {self.path} has {len(self)} frames, asked for frame {i}")
        e = self._entries[i]
        frame = e.marker["frame"]
        pixels = {topic: self._chunk_images(chunk)[(topic, frame)] for topic, chunk in e.image_chunks.items()}
        return LogFrame(index=frame, time_s=e.marker["time_s"], host_time_s=e.marker["host_time_s"],
                        X_WC=e.marker["X_WC"], robot_positions=e.robot_positions, taxel_values=e.taxel_values,
                        color=pixels[lf.TOPIC_COLOR], depth=pixels[lf.TOPIC_DEPTH],
                        label=pixels.get(lf.TOPIC_LABEL), estimate=e.estimate)

    # -- file ------------------------------------------------------------------------------------------
    def _records(self, f):
        """Yields (opcode, body offset, body) of every whole top-level record; sets ``truncated``."""
        size = os.fstat(f.fileno()).st_size
        while True:
            head = f.read(9)
            if len(head) < 9:
                self._truncate("it ends without an MCAP footer")
                return
            opcode, length = struct.unpack("<BQ", head)
            offset = f.tell()
            # Compare with the file size before reading: a cut-short record never allocates its length.
            body = f.read(length) if length <= size - offset else b""
            if len(body) < length:
                self._truncate(f"its last record (at byte {offset - 9}) is cut short")
                return
            if opcode == Opcode.FOOTER:
                if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    self._truncate("its closing magic bytes are missing")
                return
            yield opcode, offset, body

    def _truncate(self, reason: str) -> None:
        self.truncated = True
        self.truncation_reason = reason

    def _scan(self) -> dict[int, _FrameEntry]:
        entries: dict[int, _FrameEntry] = {}
        with open(self.path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise SessionLogError(f"{self.path} is not an MCAP file (it does not start with the MCAP magic "
                                      "bytes); a vitadrake session log is an MCAP file written by `vitadrake run`")
            data_ended = False
            for opcode, offset, body in self._records(f):
                # The summary after DataEnd repeats what the data section said; read on only to see
                # that the file ends with its footer.
                data_ended = data_ended or opcode == Opcode.DATA_END
                if data_ended:
                    continue
                if opcode == Opcode.CHUNK:
                    # The record is whole (its length fits the file), so a zstd, lz4, CRC or parse
                    # error is corruption inside it: skip it, the records after it are framed anyway.
                    try:
                        records = _read_chunk(body)
                    except Exception:  # noqa: BLE001
                        self._corrupt_before_good = self._corrupt_before_good or not self._chunks
                        self.corrupt_chunks.append(offset - 9)
                        continue
                    self._chunks.append((offset, len(body)))
                    chunk_id = len(self._chunks) - 1
                elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                    records = [_read_top_level(opcode, body)]
                    chunk_id = None   # not written by SessionLogWriter; images then cannot be located
                else:
                    continue
                for r in records:
                    if isinstance(r, Channel):
                        self._channels[r.id] = r.topic
                    elif isinstance(r, Message) and r.channel_id in self._channels:
                        self._take(entries, self._channels[r.channel_id], r, chunk_id)
        return entries

    def _take(self, entries, topic: str, m: Message, chunk_id) -> None:
        if topic in lf.STATIC_TOPICS:
            self._static.setdefault(topic, m.data)
            return
        if topic not in lf.FRAME_TOPICS:
            return   # someone else's topic: ignored
        e = entries.setdefault(m.sequence, _FrameEntry(marker=None, robot_positions=None, taxel_values=None,
                                                        image_chunks={}))
        if topic in lf.IMAGE_TOPICS and chunk_id is not None:
            e.image_chunks[topic] = chunk_id
        elif topic == lf.TOPIC_POSITIONS:
            e.robot_positions = _readonly(lf.decode_joint_positions(m.data))
        elif topic == lf.TOPIC_TAXELS:
            e.taxel_values = _readonly(lf.decode_taxel_values(m.data))
        elif topic == lf.TOPIC_ESTIMATE:
            e.estimate = lf.decode_estimate(m.data)
        elif topic == lf.TOPIC_FRAME:
            e.marker = lf.decode_frame_marker(m.data)

    def _chunk_images_uncached(self, chunk_id: int) -> dict:
        """{(topic, frame): pixels} of the images in one chunk (read from the file again)."""
        offset, length = self._chunks[chunk_id]
        with open(self.path, "rb") as f:
            f.seek(offset)
            body = f.read(length)
        images = {}
        for r in _read_chunk(body, validate_crc=False):   # validated by the scan already
            if isinstance(r, Message):
                topic = self._channels.get(r.channel_id)
                if topic in lf.IMAGE_TOPICS:
                    images[(topic, r.sequence)] = lf.decode_raw_image(topic, r.data)
        return images

    def __repr__(self) -> str:
        return (f"SessionLog({str(self.path)!r}: {len(self)} frames, {self.duration_s:.3f} s"
                f"{', truncated' if self.truncated else ''})")


def _is_complete(e: _FrameEntry) -> bool:
    """A frame counts when its marker and every topic the marker lists were read."""
    if e.marker is None or e.robot_positions is None or e.taxel_values is None:
        return False
    read = set(e.image_chunks) | {lf.TOPIC_TF, lf.TOPIC_POSITIONS, lf.TOPIC_TAXELS}
    if e.estimate is not None:
        read.add(lf.TOPIC_ESTIMATE)
    return set(e.marker["topics"]) <= read


def _read_top_level(opcode: int, body: bytes):
    stream = ReadDataStream(BytesIO(body))
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    return Message.read(stream, len(body))


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a

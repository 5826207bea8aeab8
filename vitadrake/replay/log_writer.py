"""SessionLogWriter: writes a vitadrake session log (see log_format) as a chunked MCAP file.

Durability: the file is written at its final path from the start, and the writer ends a chunk (and
hands it to the operating system) after the frame that fills it to ``chunk_size_bytes`` or that comes
``flush_interval_s`` after the previous flush, whichever is first. The static messages (session,
scenario, calibration) are flushed as soon as they are written. So a process killed at any moment
(even with SIGKILL, which runs no clean-up) leaves a valid MCAP prefix holding every frame up to the
last flush; :class:`~vitadrake.replay.log_reader.SessionLog` recovers them. Chunks always end on a
frame boundary, so :attr:`frames_flushed` is exactly the count a reader recovers after a kill.
``fsync=True`` also forces each flushed chunk to the disk (survives a power cut, not only a crash).

The flush interval is checked when a frame is written: frames arrive every camera period, far more
often than the interval.

``close()`` writes the MCAP summary (schemas, channels, chunk and message indexes, statistics) and the
footer, which makes the log seekable for third-party readers such as Foxglove.
"""

import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from mcap.writer import CompressionType, Writer
from pydrake.math import RigidTransform
from pydrake.systems.sensors import CameraInfo

import vitadrake
from vitadrake.replay import log_format as lf

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class SessionLogWriter:
    """Writes one session log at ``path``.

    Call :meth:`write_header` once, then :meth:`write_frame` for every frame, then :meth:`close`
    (or use the writer as a context manager). ``overwrite=False`` refuses an existing file.
    ``on_flush(frames_flushed)``, if given, is called after every flush (e.g. to show progress)."""

    def __init__(self, path, *, overwrite: bool = False, chunk_size_bytes: int = 4 * 2**20,
                 flush_interval_s: float = 1.0, compression: str = "zstd", fsync: bool = False,
                 on_flush: Callable[[int], None] | None = None):
        if compression not in COMPRESSION:
            raise ValueError(f"SessionLogWriter compression must be one of {sorted(COMPRESSION)}, got {compression!r}")
        if not chunk_size_bytes > 0 or not flush_interval_s > 0:
            raise ValueError("SessionLogWriter chunk_size_bytes and flush_interval_s must be positive, got "
                             f"{chunk_size_bytes} and {flush_interval_s}")
        self.path = Path(path)
        try:
            # "x": exclusive creation, so two recorders never write the same log.
            self._file = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115 - held until close()
        except FileExistsError:
            raise FileExistsError(f"session log {self.path} already exists (pass overwrite=True to replace it)") \
                from None
        self._chunk_size = int(chunk_size_bytes)
        self._flush_interval_s = float(flush_interval_s)
        self._fsync = bool(fsync)
        self._on_flush = on_flush
        # The mcap Writer would end a chunk in the middle of a frame when it fills; a huge chunk size
        # leaves every chunk boundary to flush(), at frame boundaries.
        self._mcap = Writer(self._file, chunk_size=2**62, compression=COMPRESSION[compression])
        self._mcap.start(profile=lf.PROFILE, library=f"vitadrake {vitadrake.__version__}")
        self._channels = {}
        self._header = None          # (joint_names, taxel_count, label_image, camera size, estimate) once written
        self._frames_written = 0
        self._frames_flushed = 0
        self._last_time_s = -float("inf")
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._closed = False

    # -- properties ------------------------------------------------------------------------------------
    @property
    def frames_written(self) -> int:
        return self._frames_written

    @property
    def frames_flushed(self) -> int:
        """Frames handed to the operating system so far: what a reader recovers if the process dies now."""
        return self._frames_flushed

    @property
    def closed(self) -> bool:
        return self._closed

    # -- writing ---------------------------------------------------------------------------------------
    def write_header(self, scenario_text: str, camera_info: CameraInfo, joint_names: Iterable[str],
                     taxel_count: int, *, label_image: bool = False, period_s: float | None = None,
                     metadata: dict | None = None, estimate: bool = False) -> None:
        """The static messages, once, before the first frame; flushed at once. ``estimate``: every
        frame carries the estimator's output (``write_frame``'s ``estimate``) on /vitadrake/estimate."""
        self._check_open()
        if self._header is not None:
            raise RuntimeError(f"session log {self.path}: write_header was already called")
        joint_names = tuple(str(n) for n in joint_names)
        schema_ids = {name: self._mcap.register_schema(name, lf.SCHEMA_ENCODING, lf.schema_bytes(name))
                      for name in sorted(set(lf.TOPIC_SCHEMAS.values()))}
        topics = lf.STATIC_TOPICS + tuple(t for t in lf.FRAME_TOPICS if (label_image or t != lf.TOPIC_LABEL)
                                          and (estimate or t != lf.TOPIC_ESTIMATE))
        for topic in topics:
            self._channels[topic] = self._mcap.register_channel(topic, lf.MESSAGE_ENCODING,
                                                                schema_ids[lf.TOPIC_SCHEMAS[topic]])
        self._add(lf.TOPIC_SESSION, 0, 0, lf.encode_session(joint_names, taxel_count, label_image, period_s,
                                                            metadata, vitadrake.__version__, estimate))
        self._add(lf.TOPIC_SCENARIO, 0, 0, lf.encode_scenario(scenario_text))
        self._add(lf.TOPIC_CALIBRATION, 0, 0, lf.encode_camera_calibration(camera_info))
        self._header = (joint_names, int(taxel_count), bool(label_image), (camera_info.width(), camera_info.height()),
                        bool(estimate))
        self.flush()

    def write_frame(self, time_s: float, color_image, depth_image, X_WC: RigidTransform, robot_positions,
                    taxel_values, label_image=None, host_time_s: float | None = None,
                    estimate: lf.FrameEstimate | None = None) -> int:
        """Writes one frame (Drake images or arrays; ``label_image`` and ``estimate``, a
        log_format.FrameEstimate, iff the header said so); returns its index. Flushes when the chunk is
        full or ``flush_interval_s`` has passed."""
        self._check_open()
        if self._header is None:
            raise RuntimeError(f"session log {self.path}: write_header must come before write_frame")
        joint_names, taxel_count, has_label, size, has_estimate = self._header
        frame = self._frames_written
        t_ns = lf.time_ns(time_s)
        if time_s < self._last_time_s:   # e.g. a second Simulator run into the same log
            raise ValueError(f"session log {self.path}: frame {frame} at t = {time_s} s comes before the previous "
                             f"frame's t = {self._last_time_s} s; a log's frames go forward in time")
        host_time_s = time.time() if host_time_s is None else float(host_time_s)
        images = {lf.TOPIC_COLOR: color_image, lf.TOPIC_DEPTH: depth_image}
        if has_label:
            if label_image is None:
                raise ValueError(f"session log {self.path} records label images: frame {frame} has none")
            images[lf.TOPIC_LABEL] = label_image
        elif label_image is not None:
            raise ValueError(f"session log {self.path} was opened without label images (write_header label_image)")
        if has_estimate and estimate is None:
            raise ValueError(f"session log {self.path} records the estimate: frame {frame} has none")
        if not has_estimate and estimate is not None:
            raise ValueError(f"session log {self.path} was opened without the estimate (write_header estimate)")
        if estimate is not None:
            lf.check_estimate(estimate, f"session log {self.path} frame {frame}")
        # Validate the whole frame before writing any of it, so a bad frame never leaves a partial one.
        arrays = {topic: lf.image_array(image, topic) for topic, image in images.items()}
        for topic, a in arrays.items():
            if (a.shape[1], a.shape[0]) != size:
                raise ValueError(f"session log {self.path}: {topic} is {a.shape[1]}x{a.shape[0]}, the camera "
                                 f"calibration says {size[0]}x{size[1]}")
        q = lf.encode_floats(robot_positions)
        if len(q) != len(joint_names):
            raise ValueError(f"session log {self.path}: robot_positions has {len(q)} values, expected "
                             f"{len(joint_names)} ({', '.join(joint_names)})")
        taxels = lf.encode_floats(taxel_values)
        if len(taxels) != taxel_count:
            raise ValueError(f"session log {self.path}: taxel_values has {len(taxels)} values, expected {taxel_count}")
        pub_ns = int(host_time_s * 1e9)
        for topic, a in arrays.items():
            self._add(topic, t_ns, pub_ns, lf.encode_raw_image(topic, a, t_ns), frame)
        self._add(lf.TOPIC_TF, t_ns, pub_ns, lf.encode_frame_transform(X_WC, t_ns), frame)
        self._add(lf.TOPIC_POSITIONS, t_ns, pub_ns, lf.encode_joint_positions(frame, joint_names, q, t_ns), frame)
        self._add(lf.TOPIC_TAXELS, t_ns, pub_ns, lf.encode_taxel_values(frame, taxels, t_ns), frame)
        topics = tuple(arrays) + (lf.TOPIC_TF, lf.TOPIC_POSITIONS, lf.TOPIC_TAXELS)
        if estimate is not None:
            self._add(lf.TOPIC_ESTIMATE, t_ns, pub_ns, lf.encode_estimate(frame, estimate, t_ns), frame)
            topics += (lf.TOPIC_ESTIMATE,)
        self._add(lf.TOPIC_FRAME, t_ns, pub_ns,
                  lf.encode_frame_marker(frame, time_s, host_time_s, X_WC, topics, t_ns), frame)
        self._frames_written += 1
        self._last_time_s = float(time_s)
        if (self._pending_bytes >= self._chunk_size
                or time.monotonic() - self._last_flush >= self._flush_interval_s):
            self.flush()
        return frame

    def flush(self) -> None:
        """Ends the chunk in progress and hands it to the operating system (and the disk if ``fsync``)."""
        self._check_open()
        self._mcap.flush()   # ends the chunk, flushes the Python file buffer
        if self._fsync:
            os.fsync(self._file.fileno())
        self._pending_bytes = 0
        self._last_flush = time.monotonic()
        self._frames_flushed = self._frames_written
        if self._on_flush is not None:
            self._on_flush(self._frames_flushed)

    def close(self) -> None:
        """Writes the summary and footer and closes the file (a second call does nothing)."""
        if self._closed:
            return
        self._mcap.finish()
        self._file.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._file.close()
        self._closed = True
        self._frames_flushed = self._frames_written

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- helpers ---------------------------------------------------------------------------------------
    def _add(self, topic: str, t_ns: int, pub_ns: int, data: bytes, sequence: int = 0) -> None:
        self._mcap.add_message(self._channels[topic], log_time=t_ns, data=data, publish_time=pub_ns,
                               sequence=sequence)
        self._pending_bytes += len(data)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"session log {self.path} is closed")

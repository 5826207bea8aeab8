"""RealSenseCamera: an Intel RealSense's aligned color + depth stream as a Drake LeafSystem.

The system reads frames from a *frame source*: any object with

* ``start() -> StreamInfo`` (resolution, intrinsics of the color stream, depth scale in m per unit),
* ``poll() -> RawFrame | None`` (the newest aligned frame pair, or None when nothing new arrived; never
  blocks), and ``stop()``.

:class:`RealSenseFrameSource` is the one on ``pyrealsense2`` (the optional extra ``realsense``:
``pip install 'vitadrake[realsense]'``): a live device by serial number, or a recording played back in
real time (``enable_device_from_file``: ``.bag``, or ``.db3``, which librealsense 2.59's recorder writes);
depth is aligned to the color stream by ``rs.align``, so both images share the color camera's
intrinsics, which go into the CameraInfo. (Played back through ``rs.pipeline``, a recording's first
frame pair sometimes does not come out: the pipeline's first frameset can be incomplete; seen with 2.59.) The virtual devices
supply another source (vitadrake.hardware.virtual.camera), and tests a fake one: the conversion
below is the same whatever the source.

Conversion (:func:`color_image_from_raw`, :func:`depth_image_from_z16`): ``rgb8`` (or ``bgr8``) pixels
become ``ImageRgba8U`` with alpha 255; ``z16`` depth units times the depth scale become
``ImageDepth32F`` metres, a 0 ("no data") stays 0, which Drake and the backbones read as invalid.

Every ``poll_period_s`` (default half a frame period, so a frame is picked up within half a period of
its arrival) a periodic unrestricted update polls the source; a new frame is converted and kept in
the Context's abstract state. Outputs: ``color_image``, ``depth_image``, ``frame_number`` (1; the
source's frame counter, 0 before the first frame) and ``status`` (:class:`CameraStatus`: frames taken,
frames dropped -- gaps in the source's frame numbers, i.e. frames the station never saw --, polls that
found nothing new, source errors, and unpaired frames: a color frame delivered with a depth frame half
the slower stream's frame period or more away from it, which librealsense's pipeline does when one
stream's frames arrive late; such a frame is refused, and so also counted as dropped). A source error
is counted and reported, never raised: the outputs keep the last frame. The source is the one I/O
resource held by the system (the documented exception to "all state in the Context").
"""

import dataclasses
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

EXTRA_HINT = "pip install 'vitadrake[realsense]' (or pip install pyrealsense2)"


@dataclasses.dataclass(frozen=True)
class StreamInfo:
    """What a started source streams: ``width`` x ``height`` pixels, the color camera's pinhole
    intrinsics (``fx``, ``fy``, ``ppx``, ``ppy`` in pixels, RealSense's names), ``depth_scale_m`` (metres
    per depth unit; 0.001 on D400 cameras), ``fps`` and the color format ("rgb8" or "bgr8");
    ``depth_fps``: the depth stream's rate, when it differs from the color's."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    depth_scale_m: float = 0.001
    fps: float = 30.0
    color_format: str = "rgb8"
    depth_fps: float | None = None

    def pair_tolerance_ms(self) -> float:
        """How far apart a color and a depth frame may be and still be one moment's pair: half the
        slower stream's frame period, the tolerance of librealsense's own syncer."""
        return 500.0 / min(self.fps, self.depth_fps or self.fps)


@dataclasses.dataclass(frozen=True)
class RawFrame:
    """One aligned frame pair as the source delivers it: ``color`` (H, W, 3) uint8, ``depth`` (H, W)
    uint16 depth units, the source's ``frame_number`` (increasing) and ``timestamp_ms`` (device clock),
    both the color frame's; ``depth_timestamp_ms``: the depth frame's, on the same clock (NaN: the source
    pairs its frames itself and does not say)."""

    color: np.ndarray
    depth: np.ndarray
    frame_number: int
    timestamp_ms: float = float("nan")
    depth_timestamp_ms: float = float("nan")


@dataclasses.dataclass
class CameraFrame:
    """The frame the system holds (its abstract state): the pixels of the ImageRgba8U (H, W, 4) and the
    ImageDepth32F (H, W, 1) as arrays (Drake images cannot be copied as Python state)."""

    color: np.ndarray
    depth: np.ndarray
    frame_number: int = 0
    timestamp_ms: float = float("nan")
    host_time_s: float = float("nan")


@dataclasses.dataclass
class CameraStatus:
    frames: int = 0                 # new frames taken
    dropped_frames: int = 0         # frames skipped in the source's numbering
    empty_polls: int = 0            # polls that found no new frame
    unpaired_frames: int = 0        # color and depth from different moments, refused (see _poll)
    last_unpaired_frame_number: int = 0
    errors: int = 0                 # polls that raised (the source's message in last_error)
    last_frame_number: int = 0
    last_frame_host_time_s: float = float("nan")
    last_error: str = ""


def camera_info_from_stream(info: StreamInfo) -> CameraInfo:
    """Drake's CameraInfo of the (aligned) stream: the color camera's pinhole model."""
    return CameraInfo(int(info.width), int(info.height), float(info.fx), float(info.fy), float(info.ppx),
                      float(info.ppy))


def color_image_from_raw(color: np.ndarray, width: int, height: int, color_format: str = "rgb8",
                         out: ImageRgba8U | None = None) -> ImageRgba8U:
    """``rgb8``/``bgr8`` pixels (H, W, 3) uint8 as an ImageRgba8U (alpha 255)."""
    color = np.asarray(color)
    if color.shape != (height, width, 3) or color.dtype != np.uint8:
        raise ValueError(f"RealSenseCamera color frame: expected ({height}, {width}, 3) uint8 {color_format}, got "
                         f"{color.shape} {color.dtype}")
    if color_format not in ("rgb8", "bgr8"):
        raise ValueError(f"RealSenseCamera color format: expected rgb8 or bgr8, got {color_format!r}")
    image = out if out is not None else ImageRgba8U(width, height)
    data = image.mutable_data
    data[:, :, :3] = color if color_format == "rgb8" else color[:, :, ::-1]
    data[:, :, 3] = 255
    return image


def depth_image_from_z16(depth: np.ndarray, width: int, height: int, depth_scale_m: float,
                         out: ImageDepth32F | None = None) -> ImageDepth32F:
    """``z16`` depth units (H, W) uint16 times ``depth_scale_m`` as an ImageDepth32F in metres (0 = no data
    stays 0)."""
    depth = np.asarray(depth)
    if depth.shape != (height, width) or depth.dtype != np.uint16:
        raise ValueError(f"RealSenseCamera depth frame: expected ({height}, {width}) uint16 z16, got "
                         f"{depth.shape} {depth.dtype}")
    if not depth_scale_m > 0:
        raise ValueError(f"RealSenseCamera depth scale: must be positive, got {depth_scale_m}")
    image = out if out is not None else ImageDepth32F(width, height)
    # float32 product, as the camera's own SDK computes metres (units * scale in float).
    image.mutable_data[:, :, 0] = depth.astype(np.float32) * np.float32(depth_scale_m)
    return image


def _fill(output, pixels: np.ndarray) -> None:
    output.get_mutable_value().mutable_data[:] = pixels


def import_pyrealsense2():
    """The ``pyrealsense2`` module, or an ImportError saying which extra installs it."""
    try:
        import pyrealsense2 as rs
    except ImportError as error:
        # An installed wheel can fail too (it needs the system's libusb-1.0): say what failed.
        raise ImportError(f"RealSenseCamera needs pyrealsense2, which cannot be imported ({error}): "
                          f"{EXTRA_HINT}") from error
    return rs


class RealSenseFrameSource:
    """Aligned color + depth from ``pyrealsense2``: a live camera (``serial_number``, "" = the first one)
    or a recording (``playback_file``, ``.bag`` or ``.db3``, played in real time, once, from the first
    :meth:`poll` on)."""

    def __init__(self, width: int = 640, height: int = 480, fps: float = 30.0, serial_number: str = "",
                 playback_file: str = ""):
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.serial_number, self.playback_file = str(serial_number), str(playback_file)
        self._rs = None
        self._pipeline = None
        self._align = None
        self._paused = None   # a playback held until the first poll

    def start(self) -> StreamInfo:
        rs = self._rs = import_pyrealsense2()
        config = rs.config()
        if self.playback_file:
            config.enable_device_from_file(self.playback_file, repeat_playback=False)
        elif self.serial_number:
            config.enable_device(self.serial_number)
        # A recording plays the streams it holds; a device is asked for the configured ones.
        if not self.playback_file:
            config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, int(self.fps))
            config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, int(self.fps))
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as error:
            where = self.playback_file or (f"serial {self.serial_number}" if self.serial_number else "any device")
            raise RuntimeError(f"RealSenseCamera: cannot start the stream ({where}): {error}") from error
        device = profile.get_device()
        if self.playback_file:
            playback = device.as_playback()
            playback.set_real_time(True)
            # Hold the recording until the first poll, so frames are not lost while the Diagram is built.
            playback.pause()
            self._paused = playback
        depth_scale = float(device.first_depth_sensor().get_depth_scale())
        color = profile.get_stream(rs.stream.color).as_video_stream_profile()
        intr = color.get_intrinsics()
        fmt = {rs.format.rgb8: "rgb8", rs.format.bgr8: "bgr8"}.get(color.format())
        if fmt is None:
            raise RuntimeError(f"RealSenseCamera: the color stream is {color.format()}, expected rgb8 or bgr8")
        self._align = rs.align(rs.stream.color)  # depth resampled into the color camera
        depth_fps = float(profile.get_stream(rs.stream.depth).fps())
        return StreamInfo(intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy, depth_scale,
                          float(color.fps()), fmt, depth_fps)

    def poll(self) -> RawFrame | None:
        if self._paused is not None:
            self._paused.resume()
            self._paused = None
        frames = self._pipeline.poll_for_frames()
        if not frames:
            return None
        aligned = self._align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            return None
        return RawFrame(np.asanyarray(color.get_data()).copy(), np.asanyarray(depth.get_data()).copy(),
                        int(color.get_frame_number()), *self._timestamps(frames))

    def _timestamps(self, frames) -> tuple[float, float]:
        """The color and the depth frame's times (ms), on one clock: their own when both are stamped in
        the same domain, else their arrival times (as librealsense's syncer compares them); NaN for the
        depth when neither can be compared."""
        color, depth = frames.get_color_frame(), frames.get_depth_frame()
        t_color = float(color.get_timestamp())
        if color.get_frame_timestamp_domain() == depth.get_frame_timestamp_domain():
            return t_color, float(depth.get_timestamp())
        arrival = self._rs.frame_metadata_value.time_of_arrival
        if color.supports_frame_metadata(arrival) and depth.supports_frame_metadata(arrival):
            # the pair is checked on arrival times; the frame keeps its device time
            offset = float(color.get_frame_metadata(arrival)) - t_color
            return t_color, float(depth.get_frame_metadata(arrival)) - offset
        return t_color, float("nan")

    def stop(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None


class RealSenseCamera(LeafSystem):
    def __init__(self, source, poll_period_s: float | None = None):
        """``source``: a frame source (see the module docstring), started here (the CameraInfo must be
        known when the Diagram is built). ``poll_period_s``: default half the stream's frame period."""
        super().__init__()
        info = source.start()
        self._source = source  # the I/O resource, not state
        self.stream_info = info
        self.camera_info = camera_info_from_stream(info)
        period = poll_period_s if poll_period_s is not None else 0.5 / info.fps
        if not period > 0:
            raise ValueError(f"RealSenseCamera: poll_period_s must be positive, got {period}")
        w, h = info.width, info.height
        self._frame_index = self.DeclareAbstractState(AbstractValue.Make(
            CameraFrame(np.zeros((h, w, 4), np.uint8), np.zeros((h, w, 1), np.float32))))
        self._status_index = self.DeclareAbstractState(AbstractValue.Make(CameraStatus()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._poll)
        self.DeclareForcedUnrestrictedUpdateEvent(self._poll)   # a poll on demand (the station's wait for a first frame)
        state = {self.all_state_ticket()}
        self.DeclareAbstractOutputPort("color_image", lambda: AbstractValue.Make(ImageRgba8U(w, h)),
                                       lambda c, o: _fill(o, self._frame(c).color), prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort("depth_image", lambda: AbstractValue.Make(ImageDepth32F(w, h)),
                                       lambda c, o: _fill(o, self._frame(c).depth), prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("frame_number", 1, lambda c, o: o.SetFromVector([self._frame(c).frame_number]),
                                     prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(CameraStatus()),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._status_index).get_value()),
                                       prerequisites_of_calc=state)

    def _frame(self, context) -> CameraFrame:
        return context.get_abstract_state(self._frame_index).get_value()

    def _poll(self, context, state) -> None:
        status = dataclasses.replace(context.get_abstract_state(self._status_index).get_value())
        try:
            raw = self._source.poll()
        except Exception as error:  # noqa: BLE001 -- a device fault is reported, never fatal
            status.errors += 1
            status.last_error = f"{type(error).__name__}: {error}"
            state.get_mutable_abstract_state(self._status_index).set_value(status)
            return
        if raw is None or raw.frame_number in (status.last_frame_number, status.last_unpaired_frame_number):
            status.empty_polls += 1
            state.get_mutable_abstract_state(self._status_index).set_value(status)
            return
        info = self.stream_info
        # librealsense's pipeline hands out the newest frame of each stream: when one stream's frames
        # arrive late (USB load; seen in playback too), color k comes paired with depth k+2. Such a pair
        # is refused, with the syncer's own tolerance (half a frame period), and the last frame kept.
        skew_ms = abs(raw.timestamp_ms - raw.depth_timestamp_ms)
        if skew_ms >= info.pair_tolerance_ms():   # NaN (no depth time given) compares False: taken
            status.unpaired_frames += 1
            status.last_unpaired_frame_number = int(raw.frame_number)
            status.last_error = (f"frame {raw.frame_number}: color and depth {skew_ms:.1f} ms apart "
                                 f"(at least half the slower stream's frame period, "
                                 f"{info.pair_tolerance_ms():.1f} ms); frame refused")
            state.get_mutable_abstract_state(self._status_index).set_value(status)
            return
        try:
            color = color_image_from_raw(raw.color, info.width, info.height, info.color_format)
            depth = depth_image_from_z16(raw.depth, info.width, info.height, info.depth_scale_m)
        except ValueError as error:  # a malformed frame is a fault of that frame only
            status.errors += 1
            status.last_error = str(error)
            state.get_mutable_abstract_state(self._status_index).set_value(status)
            return
        if status.frames and raw.frame_number > status.last_frame_number + 1:
            status.dropped_frames += raw.frame_number - status.last_frame_number - 1
        now = time.time()
        status.frames += 1
        status.last_frame_number = int(raw.frame_number)
        status.last_frame_host_time_s = now
        state.get_mutable_abstract_state(self._frame_index).set_value(
            CameraFrame(np.array(color.data), np.array(depth.data), int(raw.frame_number), float(raw.timestamp_ms), now))
        state.get_mutable_abstract_state(self._status_index).set_value(status)

    def close(self) -> None:
        self._source.stop()

"""RealSenseCamera with a fake frame source: rgb8/bgr8 and z16 conversion into Drake images, intrinsics into
CameraInfo, dropped frames counted from frame-number gaps, polls without a new frame, source errors and
malformed frames counted (never raised), and the error that names the extra when pyrealsense2 is missing.

And for real, with pyrealsense2 (the realsense extra, also in the test extra): a recording written by
pyrealsense2's own ``software_device`` and ``recorder`` (no camera needed; 2.59 writes a ``.db3``) played
back through ``RealSenseFrameSource`` and ``RealSenseCamera``: depth scale, the color camera's
intrinsics, depth aligned into the color camera (``rs.align``) and the frames in their recorded order."""

import dataclasses
import gc
import importlib.util
import os
import sys
import time

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus

from vitadrake.hardware.realsense_camera import (
    RawFrame,
    RealSenseCamera,
    RealSenseFrameSource,
    StreamInfo,
    color_image_from_raw,
    depth_image_from_z16,
)

W, H = 8, 6
INFO = StreamInfo(W, H, fx=7.5, fy=7.0, ppx=3.6, ppy=2.4, depth_scale_m=0.00025, fps=10.0, color_format="rgb8")


def raw(k: int) -> RawFrame:
    rng = np.random.default_rng(k)
    depth = rng.integers(0, 65536, (H, W), dtype=np.uint16)
    depth[0, 0] = 0
    return RawFrame(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), depth, frame_number=k, timestamp_ms=100.0 * k)


class FakeSource:
    """Serves a script: one entry per poll (a RawFrame, None, or an exception to raise)."""

    def __init__(self, script, info=INFO):
        self.script, self.info, self.polls, self.stopped = list(script), info, 0, False

    def start(self):
        return self.info

    def poll(self):
        self.polls += 1
        item = self.script.pop(0) if self.script else None
        if isinstance(item, Exception):
            raise item
        return item

    def stop(self):
        self.stopped = True


def run(source, polls: int):
    builder = DiagramBuilder()
    camera = builder.AddSystem(RealSenseCamera(source, poll_period_s=0.05))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(0.05 * (polls - 1) + 1e-6)   # polls at 0, 0.05, ...
    context = camera.GetMyContextFromRoot(simulator.get_context())
    return camera, context


def test_conversion_of_pixels_and_depth_units():
    frame = raw(3)
    color = color_image_from_raw(frame.color, W, H, "rgb8")
    assert np.array_equal(color.data[:, :, :3], frame.color) and np.all(color.data[:, :, 3] == 255)
    bgr = color_image_from_raw(frame.color[:, :, ::-1], W, H, "bgr8")
    assert np.array_equal(bgr.data, color.data)
    depth = depth_image_from_z16(frame.depth, W, H, 0.00025)
    assert depth.data.dtype == np.float32
    assert np.array_equal(depth.data[:, :, 0], frame.depth.astype(np.float32) * np.float32(0.00025))
    assert depth.data[0, 0, 0] == 0.0   # no data stays 0
    with pytest.raises(ValueError, match=r"depth frame: expected \(6, 8\) uint16"):
        depth_image_from_z16(frame.depth.astype(np.int32), W, H, 0.001)
    with pytest.raises(ValueError, match="color frame"):
        color_image_from_raw(frame.color[:, :4], W, H)


def test_camera_outputs_latest_frame_and_intrinsics():
    camera, context = run(FakeSource([raw(1), raw(2)]), polls=2)
    info = camera.camera_info
    assert (info.width(), info.height()) == (W, H)
    assert (info.focal_x(), info.focal_y(), info.center_x(), info.center_y()) == (7.5, 7.0, 3.6, 2.4)
    color = camera.GetOutputPort("color_image").Eval(context)
    depth = camera.GetOutputPort("depth_image").Eval(context)
    assert np.array_equal(color.data[:, :, :3], raw(2).color)
    assert np.array_equal(depth.data[:, :, 0], raw(2).depth.astype(np.float32) * np.float32(INFO.depth_scale_m))
    assert camera.GetOutputPort("frame_number").Eval(context)[0] == 2
    status = camera.GetOutputPort("status").Eval(context)
    assert (status.frames, status.dropped_frames, status.empty_polls) == (2, 0, 0)


def test_a_color_frame_paired_with_another_moments_depth_is_refused():
    def pair(k, depth_k):   # color k with the depth of frame depth_k (100 ms a frame, 10 fps)
        return dataclasses.replace(raw(k), depth=raw(depth_k).depth, depth_timestamp_ms=100.0 * depth_k)

    near = dataclasses.replace(raw(4), depth_timestamp_ms=100.0 * 4 + 49.0)   # within half a period
    script = [pair(1, 1), pair(2, 4), pair(2, 4), raw(3), near]
    camera, context = run(FakeSource(script), polls=len(script))
    status = camera.GetOutputPort("status").Eval(context)
    assert status.unpaired_frames == 1          # frame 2 (200 ms apart), counted once though seen twice
    assert status.empty_polls == 1 and status.errors == 0
    assert "frame 2: color and depth 200.0 ms apart" in status.last_error
    assert status.frames == 3 and status.last_frame_number == 4   # 1; 3 (no depth time: taken); 4 (49 ms)
    assert status.dropped_frames == 1                              # 2 never reached the station
    depth = camera.GetOutputPort("depth_image").Eval(context).data[:, :, 0]
    assert np.array_equal(depth, raw(4).depth.astype(np.float32) * np.float32(INFO.depth_scale_m))
    # the tolerance is half the slower stream's period: depth at 5 fps allows 100 ms, at 10 fps 50 ms
    late_60 = dataclasses.replace(raw(2), depth_timestamp_ms=100.0 * 2 + 60.0)
    slow_depth = dataclasses.replace(INFO, depth_fps=5.0)
    assert (slow_depth.pair_tolerance_ms(), INFO.pair_tolerance_ms()) == (100.0, 50.0)
    for info, taken in ((slow_depth, 2), (INFO, 1)):
        camera, context = run(FakeSource([pair(1, 1), late_60], info=info), polls=2)
        assert camera.GetOutputPort("status").Eval(context).frames == taken
    # refused, the last good frame stays out
    camera, context = run(FakeSource([pair(1, 1), pair(2, 4)]), polls=2)
    assert camera.GetOutputPort("frame_number").Eval(context)[0] == 1
    assert np.array_equal(camera.GetOutputPort("color_image").Eval(context).data[:, :, :3], raw(1).color)


def test_dropped_and_repeated_frames_and_faults_are_counted_not_raised():
    bad = RawFrame(np.zeros((H, W, 4), np.uint8), raw(0).depth, 9)   # 4 channels: malformed
    script = [raw(1), None, raw(1), raw(5), RuntimeError("USB hiccup"), bad, raw(6)]
    camera, context = run(FakeSource(script), polls=len(script))
    status = camera.GetOutputPort("status").Eval(context)
    assert status.frames == 3                  # 1, 5, 6
    assert status.dropped_frames == 3          # 2, 3, 4 never arrived
    assert status.empty_polls == 2             # None, and frame 1 again
    assert status.errors == 2                  # the exception and the malformed frame
    assert status.last_frame_number == 6
    assert np.array_equal(camera.GetOutputPort("color_image").Eval(context).data[:, :, :3], raw(6).color)


def test_close_stops_the_source():
    source = FakeSource([])
    camera = RealSenseCamera(source)
    camera.close()
    assert source.stopped


def test_missing_pyrealsense2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)   # import fails as if not installed
    with pytest.raises(ImportError, match=r"vitadrake\[realsense\]"):
        RealSenseCamera(RealSenseFrameSource(640, 480, 30.0, playback_file="session.bag"))


# -- a real recording, written by pyrealsense2 itself ----------------------------------------------------------

# Depth 40x30 (f 50 px), color 80x60 (f 100 px): the same field of view at twice the resolution. The depth
# camera sits 2 cm to the color camera's -x (depth-to-color translation +2 cm in x), so after alignment a
# point at z metres lands fx * 0.02 / z color pixels right of where the intrinsics alone put it.
D_W, D_H, D_F = 40, 30, 50.0
C_W, C_H, C_F = 80, 60, 100.0
BASELINE_M = 0.02
DEPTH_UNITS_M = 0.0001          # a D405's 0.1 mm units
FPS = 10
N_FRAMES = 6
PATCH = (slice(12, 18), slice(17, 23))   # depth rows 12-17, columns 17-22: centre (14.5, 19.5)


def require_pyrealsense2():
    """pyrealsense2. Where the wheel is installed but the system lacks the libusb-1.0 it links to (a
    fresh machine: Debian's libusb-1.0-0, which .ci/run installs), the test skips saying so, unless
    VITADRAKE_REQUIRE_REALSENSE is set (.ci/run sets it): there it fails. Any other import error fails."""
    if importlib.util.find_spec("pyrealsense2") is None:
        pytest.skip("pyrealsense2 is not installed: pip install -e '.[realsense]'")
    try:
        import pyrealsense2
    except ImportError as error:
        if "libusb" in str(error) and not os.environ.get("VITADRAKE_REQUIRE_REALSENSE"):
            pytest.skip(f"pyrealsense2 cannot load the system's libusb-1.0 ({error}): apt-get install libusb-1.0-0")
        raise
    return pyrealsense2


def recorded_depth(k: int) -> np.ndarray:
    """Frame k (0-based): a background at 2 m and a near patch at 1 m + 1 cm per frame, in depth units."""
    depth = np.full((D_H, D_W), 20000, np.uint16)
    depth[PATCH] = 10000 + 100 * k
    return depth


def recorded_color(k: int) -> np.ndarray:
    color = np.zeros((C_H, C_W, 3), np.uint8)
    color[..., 0] = 10 * (k + 1)     # the frame's index in red
    color[..., 1] = np.arange(C_W, dtype=np.uint8)[None, :]
    return color


def write_recording(rs, path, color_lag: int = 0):
    """``color_lag``: color frame k is sent with depth frame k + color_lag (late, as under USB load);
    the recorder stamps arrival times, so it also plays back late."""
    device = rs.software_device()
    depth_sensor, color_sensor = device.add_sensor("Depth"), device.add_sensor("Color")

    def stream(kind, fmt, bpp, w, h, f, uid):
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = w, h, f, f, w / 2, h / 2
        intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
        s = rs.video_stream()
        s.type, s.index, s.uid, s.width, s.height, s.fps, s.bpp, s.fmt, s.intrinsics = \
            kind, 0, uid, w, h, FPS, bpp, fmt, intr
        return s

    depth_profile = depth_sensor.add_video_stream(stream(rs.stream.depth, rs.format.z16, 2, D_W, D_H, D_F, 0))
    color_profile = color_sensor.add_video_stream(stream(rs.stream.color, rs.format.rgb8, 3, C_W, C_H, C_F, 1))
    depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
    extrinsics = rs.extrinsics()
    extrinsics.rotation, extrinsics.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [BASELINE_M, 0.0, 0.0]
    depth_profile.register_extrinsics_to(color_profile, extrinsics)
    recorder = rs.recorder(str(path), device)
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    sink = rs.syncer()
    depth_sensor.start(sink)
    color_sensor.start(sink)
    for step in range(N_FRAMES + color_lag):
        for sensor, profile, k, bpp in ((depth_sensor, depth_profile, step, 2),
                                        (color_sensor, color_profile, step - color_lag, 3)):
            if not 0 <= k < N_FRAMES:
                continue
            pixels = recorded_depth(k) if sensor is depth_sensor else recorded_color(k)
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = pixels, bpp, pixels.shape[1] * bpp
            f.timestamp, f.domain, f.frame_number = 1000.0 * k / FPS, rs.timestamp_domain.hardware_clock, k + 1
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
        time.sleep(1.0 / FPS)   # the recorder stamps arrival times: record at the stream's rate
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder, sink, depth_profile, color_profile, depth_sensor, color_sensor, device
    gc.collect()   # the recorder writes the file out when it goes


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rs = require_pyrealsense2()
    path = tmp_path_factory.mktemp("realsense") / "session.db3"
    write_recording(rs, path)
    assert path.read_bytes()[:16] == b"SQLite format 3\x00"   # a rosbag2 .db3
    return path


@pytest.fixture(scope="module")
def late_color_recording(tmp_path_factory):
    rs = require_pyrealsense2()
    path = tmp_path_factory.mktemp("realsense") / "late_color.db3"
    write_recording(rs, path, color_lag=2)
    return path


def test_a_recording_plays_back_with_depth_scale_intrinsics_and_alignment(recording):
    source = RealSenseFrameSource(playback_file=str(recording))
    info = source.start()
    time.sleep(N_FRAMES / FPS + 0.4)   # longer than the recording: it waits for the first poll
    try:
        frames = []
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and (not frames or frames[-1].frame_number < N_FRAMES):
            raw = source.poll()
            if raw is not None:
                frames.append(raw)
            time.sleep(0.005)
    finally:
        source.stop()
    # the depth sensor's units; the color camera's intrinsics (depth is aligned into it)
    assert info.depth_scale_m == pytest.approx(DEPTH_UNITS_M, rel=1e-6)
    assert (info.width, info.height, info.fx, info.fy, info.ppx, info.ppy) == (C_W, C_H, C_F, C_F, C_W / 2, C_H / 2)
    assert info.color_format == "rgb8" and info.fps == FPS and info.depth_fps == FPS
    # the frames in their recorded order, to the last (played in real time, a late poll may skip one)
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(set(numbers)) and numbers[-1] == N_FRAMES and len(numbers) >= N_FRAMES - 2
    # each pair says when its depth was taken; under load the pipeline can pair a late color frame with a
    # later depth (see the late-color test): those the camera refuses, so only paired frames are read here
    assert all(np.isfinite(f.depth_timestamp_ms) for f in frames)
    paired = [f for f in frames if f.depth_timestamp_ms == f.timestamp_ms]
    assert paired and paired[-1].frame_number == N_FRAMES
    for f in paired:
        k = f.frame_number - 1
        assert np.array_equal(f.color, recorded_color(k))
        assert f.timestamp_ms == pytest.approx(1000.0 * k / FPS)
        # aligned depth is on the color grid; the near patch (1 m) moved by the baseline's 2 px, the
        # background (2 m) by 1 px, beyond what the intrinsics' 2x scaling alone gives
        assert f.depth.shape == (C_H, C_W) and f.depth.dtype == np.uint16
        near = np.argwhere(f.depth == 10000 + 100 * k)
        v, u = near.mean(axis=0)
        assert v == pytest.approx(2 * (14.5 - D_H / 2) + C_H / 2, abs=0.1)                           # 29
        assert u == pytest.approx(2 * (19.5 - D_W / 2) + C_W / 2 + C_F * BASELINE_M / 1.0, abs=0.1)  # 41
        assert len(near) == pytest.approx(12 * 12, abs=30)   # a 6x6 depth patch covers ~12x12 color pixels
        assert f.depth[5, 10] == 20000 and set(np.unique(f.depth)) == {20000, 10000 + 100 * k}


def test_a_recording_plays_through_the_camera_system_in_order(recording):
    camera = RealSenseCamera(RealSenseFrameSource(playback_file=str(recording)))
    builder = DiagramBuilder()
    builder.AddSystem(camera)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = camera.GetMyContextFromRoot(simulator.get_mutable_context())
    seen = []

    def monitor(root_context):
        number = int(camera.GetOutputPort("frame_number").Eval(context)[0])
        if number and (not seen or seen[-1][0] != number):
            color = camera.GetOutputPort("color_image").Eval(context).data
            depth = camera.GetOutputPort("depth_image").Eval(context).data
            seen.append((number, int(color[0, 0, 0]), float(depth[29, 41, 0]), float(depth[5, 10, 0])))
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    simulator.set_target_realtime_rate(1.0)   # the recording plays in real time
    try:
        simulator.AdvanceTo(N_FRAMES / FPS + 0.5)
    finally:
        camera.close()
    status = camera.GetOutputPort("status").Eval(context)
    numbers = [n for n, *_ in seen]
    assert numbers == sorted(set(numbers)) and numbers[-1] == N_FRAMES and len(numbers) >= 3
    assert status.frames == len(numbers) and status.errors == 0
    assert status.dropped_frames == numbers[-1] - numbers[0] + 1 - len(numbers)   # a slow poll skips, counted
    for number, red, near_m, far_m in seen:
        k = number - 1
        assert red == 10 * (k + 1)
        assert near_m == np.float32(10000 + 100 * k) * np.float32(DEPTH_UNITS_M) == pytest.approx(1.0 + 0.01 * k)
        assert far_m == pytest.approx(2.0, rel=1e-6)
    info = camera.camera_info
    assert (info.width(), info.height(), info.focal_x(), info.center_x()) == (C_W, C_H, C_F, C_W / 2)


def test_late_color_in_a_recording_is_never_paired_with_later_depth(late_color_recording):
    """Played back, librealsense's own pipeline pairs color k with depth k+2 when the color arrives two
    frames late (measured with 2.59: (1, 3), (2, 4), ...). The camera refuses those pairs."""
    camera = RealSenseCamera(RealSenseFrameSource(playback_file=str(late_color_recording)), poll_period_s=0.01)
    builder = DiagramBuilder()
    builder.AddSystem(camera)
    simulator = Simulator(builder.Build())
    context = camera.GetMyContextFromRoot(simulator.get_mutable_context())
    seen = []

    def monitor(root_context):
        number = int(camera.GetOutputPort("frame_number").Eval(context)[0])
        if number and (not seen or seen[-1][0] != number):
            seen.append((number, float(camera.GetOutputPort("depth_image").Eval(context).data[29, 41, 0])))
        return EventStatus.Succeeded()

    simulator.set_monitor(monitor)
    simulator.set_target_realtime_rate(1.0)
    try:
        simulator.AdvanceTo((N_FRAMES + 2) / FPS + 0.5)
    finally:
        camera.close()
    status = camera.GetOutputPort("status").Eval(context)
    assert status.unpaired_frames >= 1 and "ms apart" in status.last_error
    assert seen and seen[-1][0] == N_FRAMES     # the last pair (6, 6) comes out whole
    for number, near_m in seen:                 # every frame taken has its own depth
        assert near_m == pytest.approx(1.0 + 0.01 * (number - 1))


class _Frame:
    """The few pyrealsense2 frame calls ``RealSenseFrameSource`` makes for the pair's times."""

    def __init__(self, t_ms, domain, arrival_ms=None):
        self.t_ms, self.domain, self.arrival_ms = t_ms, domain, arrival_ms

    def get_timestamp(self):
        return self.t_ms

    def get_frame_timestamp_domain(self):
        return self.domain

    def supports_frame_metadata(self, key):
        return self.arrival_ms is not None

    def get_frame_metadata(self, key):
        return self.arrival_ms


class _Frameset:
    def __init__(self, color, depth):
        self.color, self.depth = color, depth

    def get_color_frame(self):
        return self.color

    def get_depth_frame(self):
        return self.depth


def test_the_pair_is_timed_on_one_clock():
    """Same domain: the frames' own times. Different domains (e.g. a color sensor without metadata on
    the system clock): their arrival times, as librealsense's syncer compares them; neither: no time."""
    import types

    source = RealSenseFrameSource()
    source._rs = types.SimpleNamespace(frame_metadata_value=types.SimpleNamespace(time_of_arrival="arrival"))
    assert source._timestamps(_Frameset(_Frame(100.0, "hw"), _Frame(133.0, "hw"))) == (100.0, 133.0)
    # color at 5000 ms system time arrived at 9000; depth (hardware clock) arrived 70 ms later
    t_color, t_depth = source._timestamps(_Frameset(_Frame(5000.0, "sys", 9000.0), _Frame(12.0, "hw", 9070.0)))
    assert (t_color, t_depth) == (5000.0, 5070.0)
    t_color, t_depth = source._timestamps(_Frameset(_Frame(5000.0, "sys"), _Frame(12.0, "hw")))
    assert t_color == 5000.0 and np.isnan(t_depth)

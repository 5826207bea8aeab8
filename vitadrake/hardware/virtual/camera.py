"""RecordedFrameSource: a frame source for RealSenseCamera that plays a drive recording's camera frames.

It stands in for a RealSense (or its ``.bag`` playback) in the virtual station: the frames are the
simulated camera's, already in the camera's own formats (``rgb8`` color, ``z16`` depth in 1 mm units,
depth aligned to color, the simulated camera's pinhole intrinsics), so RealSenseCamera's conversion
runs exactly as on a device. Frame ``k`` (frame number ``k + 1``) is served from
``frame_times[k]`` on the shared :class:`~vitadrake.hardware.virtual.drive.VirtualClock`, as a live
camera serves its newest frame; a poll that comes late skips frames, which the camera counts as dropped.
"""

import numpy as np

from vitadrake.hardware.realsense_camera import RawFrame, StreamInfo
from vitadrake.hardware.virtual.drive import DriveRecording, VirtualClock, sample_index


class RecordedFrameSource:
    def __init__(self, drive: DriveRecording, clock: VirtualClock):
        if len(drive.frame_times) == 0:
            raise ValueError("RecordedFrameSource: the drive recording has no camera frames")
        self._drive, self._clock = drive, clock
        self.polls = 0

    def start(self) -> StreamInfo:
        w, h, fx, fy, ppx, ppy = self._drive.intrinsics
        return StreamInfo(int(w), int(h), float(fx), float(fy), float(ppx), float(ppy), self._drive.depth_scale_m,
                          self._drive.fps, "rgb8")

    def poll(self):
        self.polls += 1
        k = sample_index(np.asarray(self._drive.frame_times), self._clock.elapsed())
        return RawFrame(self._drive.color[k], self._drive.depth[k], k + 1, 1000.0 * float(self._drive.frame_times[k]))

    def stop(self) -> None:
        pass

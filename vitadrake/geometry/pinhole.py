"""Where a pixel's centre lies in a pinhole camera's intrinsics (a Drake ``CameraInfo``).

vitadrake's backbones, the hardware front end and the recorded logs take intrinsics with each pixel's
centre at integer coordinates, as OpenCV does and as librealsense's deprojection is used: pixel (u, v)
looks along ((u - cx) / fx, (v - cy) / fy, 1). Drake's render engines put a pixel's centre half a pixel
further on, at (u + 0.5, v + 0.5) in the CameraInfo's coordinates, whose origin is the image's corner:
RenderEngineVtk's depth of a tilted plane, rendered with cx = 159.5, matches the rays (u - 159.0) / fx
to float precision (tests/test_pinhole.py). Unconverted, the DepthTracker on rendered depth sat half a
pixel off in both image directions: 1.4 mm at 0.67 m for a 240-pixel focal length, on every shipped
object.

``centred_from_rendered`` turns the intrinsics a Drake camera renders with into the ones its images are
measured with (the simulated front end gives those to the backbones, as a RealSense would);
``rendered_from_centred`` turns measured intrinsics into the ones Drake must render with to draw what
that camera sees (the robot mask on hardware, the ONNX backbone's crops).
"""

from __future__ import annotations

from pydrake.systems.sensors import CameraInfo

# Drake's pixel centres, in pixels from the integer ones.
RENDER_PIXEL_CENTRE = 0.5


def _shifted(info: CameraInfo, shift: float) -> CameraInfo:
    return CameraInfo(info.width(), info.height(), info.focal_x(), info.focal_y(), info.center_x() + shift,
                      info.center_y() + shift)


def centred_from_rendered(info: CameraInfo) -> CameraInfo:
    """The intrinsics, pixel centres at integers, of the images a Drake camera with ``info`` renders."""
    return _shifted(info, -RENDER_PIXEL_CENTRE)


def rendered_from_centred(info: CameraInfo) -> CameraInfo:
    """The CameraInfo a Drake camera renders with to draw the images of a camera whose intrinsics, pixel
    centres at integers, are ``info``."""
    return _shifted(info, RENDER_PIXEL_CENTRE)

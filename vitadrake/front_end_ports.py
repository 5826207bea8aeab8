"""FrontEndPorts: the seam between a front end (simulation, hardware, replay) and the estimation half.

Its own module so that front ends and ``vitadrake.station`` both import it without importing each
other (``station`` builds the simulated front end; the front ends fill these ports).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from pydrake.math import RigidTransform
from pydrake.systems.sensors import CameraInfo


@dataclasses.dataclass
class FrontEndPorts:
    """The output ports (of systems already in the builder) a front end offers the estimation half.

    robot_positions: vector, the robots' joint angles in RobotModel order.
    taxel_values: vector, raw readings of every hand's taxels, hands in scenario order.
    color_image / depth_image / label_image / object_mask: the first camera's images (None: no camera;
        label_image: simulation only; object_mask: ImageLabel16I, non-zero = object, first frame).
    robot_mask: ImageLabel16I, non-zero = the robots' own pixels in that camera, for the DepthTracker's
        ``exclude_robot`` (vitadrake.robot_mask: from the label image in simulation, rendered from the
        measured or recorded joints on hardware and in replay; None without a camera).
    camera_info / X_WC: that camera's intrinsics and calibrated pose in W.
    X_WO_true: abstract RigidTransform, the ground truth (simulation only; None elsewhere).
    object_label: the object's value in label_image.
    support_plane_z_m: the height in W of the table top the objects rest on, when the front end knows
        it (simulation: the scene's table); the refiner keeps its poses above it unless the scenario's
        ``estimator.refiner.support_plane_z_m`` is set (None: not known, hardware and replay).
    """

    robot_positions: object
    taxel_values: object
    color_image: object = None
    depth_image: object = None
    label_image: object = None
    object_mask: object = None
    robot_mask: object = None
    camera_info: Optional[CameraInfo] = None
    X_WC: Optional[RigidTransform] = None
    X_WO_true: object = None
    object_label: int = 1
    support_plane_z_m: Optional[float] = None

"""The robots' own pixels in the camera, for the DepthTracker's ``exclude_robot``.

Two ways to the same ``robot_mask`` port (ImageLabel16I, 1 = robot, 0 = not):

* :class:`RobotMask` takes the robot's bodies out of a label image. The simulated front end feeds it
  its camera's label image, where MultibodyPlant labels each body's visual geometry by its index.
* :func:`add_rendered_robot_mask` renders that label image itself, from the robot model posed at the
  front end's ``robot_positions``: the measured joints on hardware, the recorded ones in a replay. It
  holds a SceneGraph of its own with a copy of the RobotModel's perception geometry (the project's
  model files, no object, no table; vitadrake.sim.render_scene.copy_perception_geometry, the copy the
  simulated cameras render) and a VTK label camera at the calibrated ``X_WC`` with the camera's intrinsics,
  so the mask is where the robot's model says the robot is. An error in the calibration or in the
  model moves it off the robot's real pixels, so it is dilated by ``margin_px``.

The label image renders only when the mask is evaluated, so only a backbone that reads it pays for it.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera, FramePoseVector,
                              MakeRenderEngineVtk, RenderCameraCore, RenderEngineVtkParams, Role, SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageLabel16I, RgbdSensor

from vitadrake.geometry.pinhole import rendered_from_centred
from vitadrake.profiling import section
from vitadrake.sim.render_scene import copy_perception_geometry

RENDERER_NAME = "robot_mask_vtk"
# Clipping of the label camera: nothing of the robot nearer than 1 cm or beyond 10 m is drawn.
CLIPPING_M = (0.01, 10.0)
# Where the frames go for a frame without valid joints: beyond the clipping range of any camera.
FAR_AWAY_M = 1e4


class RobotMask(LeafSystem):
    """``robot_mask`` (ImageLabel16I, 1 = robot) from the ``label_image`` input: the pixels whose label is
    one of ``labels`` (the robot's bodies), grown by ``margin_px`` pixels (a square neighbourhood).
    Stateless."""

    def __init__(self, width: int, height: int, labels: Sequence[int], margin_px: int = 0):
        super().__init__()
        if int(margin_px) < 0:
            raise ValueError(f"margin_px: expected a number of pixels >= 0, got {margin_px}")
        self._labels = np.array(sorted(int(v) for v in labels), dtype=np.int64)
        self._size = (int(width), int(height))
        self._margin = int(margin_px)
        self.DeclareAbstractInputPort("label_image", AbstractValue.Make(ImageLabel16I(*self._size)))
        self.DeclareAbstractOutputPort("robot_mask", lambda: AbstractValue.Make(ImageLabel16I(*self._size)),
                                       self._calc)

    def _calc(self, context, output):
        with section("render"):
            label = self.get_input_port(0).Eval(context).data[:, :, 0]
        mask = np.isin(label, self._labels)
        if self._margin:
            mask = _dilate(mask, self._margin)
        output.get_mutable_value().mutable_data[:, :, 0] = mask.astype(np.int16)


def _dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """``mask`` grown by ``radius`` pixels in every direction (a (2r+1)^2 square), separably."""
    grown = mask.copy()
    for shift in range(1, radius + 1):
        grown[shift:, :] |= mask[:-shift, :]
        grown[:-shift, :] |= mask[shift:, :]
    rows = grown.copy()
    for shift in range(1, radius + 1):
        grown[:, shift:] |= rows[:, :-shift]
        grown[:, :-shift] |= rows[:, shift:]
    return grown


class RobotBodyPoses(LeafSystem):
    """Input ``robot_positions`` (the RobotModel's order); output ``frame_poses`` (FramePoseVector): each
    render frame at the pose of the robot body it copies, by the RobotModel's forward kinematics. A
    non-finite input (a bad reading) puts every frame out of the camera's range, so that frame's mask is
    empty (as if ``exclude_robot`` were off) rather than wrong or a stopped Diagram. Stateless."""

    def __init__(self, robot_model, frames: Sequence[tuple]):
        super().__init__()
        self._robot_model = robot_model
        # (render frame id, index into robot_model.bodies)
        self._frames = [(frame_id, int(k)) for frame_id, k in frames]
        self.DeclareVectorInputPort("robot_positions", robot_model.num_positions())
        self.DeclareAbstractOutputPort("frame_poses", lambda: AbstractValue.Make(FramePoseVector()), self._calc)

    def _calc(self, context, output):
        q = np.asarray(self.get_input_port(0).Eval(context), dtype=float)
        vector = output.get_mutable_value()
        if not np.all(np.isfinite(q)):
            for frame_id, _ in self._frames:
                vector.set_value(frame_id, RigidTransform(p=[0.0, 0.0, FAR_AWAY_M]))
            return
        R, p = self._robot_model.body_poses(q)
        for frame_id, k in self._frames:
            vector.set_value(frame_id, RigidTransform(RotationMatrix(R[k]), p[k]))


def add_rendered_robot_mask(builder, robot_model, robot_positions, camera_info: CameraInfo, X_WC: RigidTransform,
                            margin_px: int = 3, name: str = "robot_mask"):
    """Adds the systems that render the robots' mask (see the module docstring) and returns its output
    port. ``robot_positions``: the front end's output port of the robots' joint angles (RobotModel
    order); ``camera_info``, ``X_WC``: the camera's intrinsics and calibrated pose in W (+z out of the
    lens, +x right, +y down in the image, as Drake's cameras); ``margin_px``: the mask's dilation."""
    scene_graph = builder.AddNamedSystem(f"{name}_scene_graph", SceneGraph())
    scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
    source = scene_graph.RegisterSource("robot_model")
    frames, _ = copy_perception_geometry(robot_model.plant, robot_model.scene_graph, scene_graph, source)
    body_position = {body.index(): k for k, body in enumerate(robot_model.bodies)}
    frames = [(frame_id, body_position[body_index]) for frame_id, body_index in frames]
    inspector = robot_model.scene_graph.model_inspector()
    labels = {int(inspector.GetPerceptionProperties(g).GetProperty("label", "id"))
              for g in inspector.GetAllGeometryIds(Role.kPerception)}
    poses = builder.AddNamedSystem(f"{name}_body_poses", RobotBodyPoses(robot_model, frames))
    builder.Connect(robot_positions, poses.get_input_port(0))
    builder.Connect(poses.get_output_port(0), scene_graph.get_source_pose_port(source))
    # camera_info is the measured camera's (pixel centres at integers); Drake renders half a pixel on.
    core = RenderCameraCore(RENDERER_NAME, rendered_from_centred(camera_info), ClippingRange(*CLIPPING_M),
                            RigidTransform())
    camera = builder.AddNamedSystem(f"{name}_camera", RgbdSensor(SceneGraph.world_frame_id(), X_WC,
                                                                 ColorRenderCamera(core, False),
                                                                 DepthRenderCamera(core, DepthRange(*CLIPPING_M))))
    builder.Connect(scene_graph.get_query_output_port(), camera.query_object_input_port())
    mask = builder.AddNamedSystem(name, RobotMask(camera_info.width(), camera_info.height(), sorted(labels), margin_px))
    builder.Connect(camera.label_image_output_port(), mask.get_input_port(0))
    return mask.get_output_port(0)

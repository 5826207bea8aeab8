"""VitaZeroEstimator: the ViTa-Zero method as one Drake Diagram.

    X_WO_visual ─────────────┬───────────────┬──────────────────┐
    taxel_values ──┐         v               v                  v
    robot_positions┴> TactileSensor ─> FeasibilityChecker ─> TactileRefiner ─> PoseSelector ─> FrameMemory ─> outputs
                 └──> RobotPointCloud ───────^──────────────────^                              │
                                    memory (previous frame, from state) <──────────────────────┘

Inputs: ``X_WO_visual`` (RigidTransform, from the backbone), ``robot_positions`` (the robot plant's
positions), ``taxel_values`` (raw readings, hands in scenario order) and, optionally, ``visual_status``
(the backbone's BackboneStatus: while it says "lost" the visual pose is ignored and the last pose is
held by touch; unconnected, the backbone is taken to be tracking). The visual pose, from the last
frame's image, is carried to this frame by the palm of the hand that holds the object before it is
checked (VisualLatency, visual_latency.py; ``compensate_latency``). Outputs (latched each frame at
``period_s``): ``X_WO_refined``, ``X_WO_visual``, ``feasibility`` (FeasibilityReport of the visual
pose), ``active_taxels_W`` (N x 3), ``frame_result`` (everything, including the refinement and the
stage timings), ``timings_ms``, and ``reseed_pose`` (Reseed: the refined pose for the backbone to track
from on the next frame, carried a frame ahead by the holding hand; valid only after a refinement). The
feedback from FrameMemory goes through state, so there is no algebraic loop.

With ``tactile_period_s`` set (None by default: off), a TactileRateStep (tactile_rate.py) runs every
tactile period between camera frames: it reads the tactile sensor and the robot point cloud at that
instant, carries the last pose by the held object's motion with the hand, checks it and repairs it by
touch, and takes the camera frame's pose when FrameMemory latches one. ``X_WO_refined`` is then its
output, published at the tactile rate; the other outputs stay the camera frame's, and
``tactile_tick`` (TactileTick) says what the last tactile step did.
"""

import dataclasses
from typing import Optional

import numpy as np
from pydrake.systems.framework import Diagram, DiagramBuilder

from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.feasibility_checker import FeasibilityChecker
from vitadrake.estimation.frame_memory import FrameMemorySystem
from vitadrake.estimation.pose_selector import PoseSelector
from vitadrake.estimation.refinement import RefinerParams
from vitadrake.estimation.robot_cloud import RobotPointCloud
from vitadrake.estimation.tactile_refiner import TactileRefiner
from vitadrake.estimation.tactile_rate import TactileRateStep
from vitadrake.estimation.tactile_sensor import TactileParams, TactileSensor
from vitadrake.estimation.visual_latency import VisualLatency
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.robot_model import RobotModel


@dataclasses.dataclass
class EstimatorParams:
    period_s: float = 1.0 / 30.0        # the camera frame period
    tactile: TactileParams = dataclasses.field(default_factory=TactileParams)
    feasibility: FeasibilityParams = dataclasses.field(default_factory=FeasibilityParams)
    refiner: RefinerParams = dataclasses.field(default_factory=RefinerParams)
    # The tactile-rate pose between camera frames (tactile_rate.py), s: None (off) or a period shorter
    # than ``period_s``, e.g. 0.005-0.01.
    tactile_period_s: Optional[float] = None
    # Make up the visual pose's frame of latency, and the reseed's, by the motion of the palm that
    # holds the object (visual_latency.py); False checks the backbone's pose as it comes, a frame behind.
    compensate_latency: bool = True

    def validate_tactile_period(self) -> None:
        """ValueError naming ``estimator.tactile_period_s`` unless it is None or a positive period
        shorter than the camera's (``period_s``)."""
        t = self.tactile_period_s
        if t is None:
            return
        if not (isinstance(t, (int, float)) and np.isfinite(t) and 0 < t < self.period_s):
            raise ValueError(f"scenario field 'estimator.tactile_period_s': expected a period in seconds, positive "
                             f"and shorter than a camera frame (estimator.period_s = {self.period_s:.6g} s), e.g. "
                             f"0.005, or omit it to keep the pose at the camera rate; got {t!r}")


OUTPUTS = ("X_WO_refined", "X_WO_visual", "feasibility", "active_taxels_W", "frame_result", "timings_ms",
           "reseed_pose")


class VitaZeroEstimator(Diagram):
    def __init__(self, object_model: ObjectModel, robot_model: RobotModel,
                 params: EstimatorParams = EstimatorParams()):
        super().__init__()
        params.refiner.validate()
        params.validate_tactile_period()
        builder = DiagramBuilder()
        tactile = builder.AddNamedSystem("tactile_sensor", TactileSensor(robot_model, params.tactile))
        cloud = builder.AddNamedSystem("robot_point_cloud", RobotPointCloud(robot_model))
        checker = builder.AddNamedSystem("feasibility_checker", FeasibilityChecker(object_model, params.feasibility))
        refiner = builder.AddNamedSystem("tactile_refiner",
                                         TactileRefiner(object_model, params.refiner, params.feasibility))
        selector = builder.AddNamedSystem("pose_selector", PoseSelector(object_model, params.refiner))
        memory = builder.AddNamedSystem("frame_memory", FrameMemorySystem(object_model, params.period_s,
                                                                          reseed_ahead=params.compensate_latency))
        latency = builder.AddNamedSystem("visual_latency", VisualLatency(params.compensate_latency))

        values = builder.ExportInput(tactile.GetInputPort("taxel_values"), "taxel_values")
        q = builder.ExportInput(tactile.GetInputPort("robot_positions"), "robot_positions")
        builder.ConnectInput(q, cloud.GetInputPort("robot_positions"))
        # The checker and the refiner see the visual pose carried to this frame; the selector keeps the
        # backbone's in the frame's result, beside it.
        X_visual = builder.ExportInput(latency.GetInputPort("X_WO_visual"), "X_WO_visual")
        builder.ConnectInput(X_visual, selector.GetInputPort("X_WO_visual"))
        builder.Connect(latency.GetOutputPort("X_WO"), checker.GetInputPort("X_WO"))
        builder.Connect(latency.GetOutputPort("X_WO"), refiner.GetInputPort("X_WO_visual"))
        builder.Connect(latency.GetOutputPort("visual_pose_now"), selector.GetInputPort("visual_pose_now"))
        builder.Connect(tactile.GetOutputPort("active_taxels"), latency.GetInputPort("active_taxels"))
        builder.Connect(memory.GetOutputPort("memory"), latency.GetInputPort("memory"))
        status = builder.ExportInput(refiner.GetInputPort("visual_status"), "visual_status")
        builder.ConnectInput(status, selector.GetInputPort("visual_status"))
        for system in (checker, refiner):
            builder.Connect(tactile.GetOutputPort("active_taxels"), system.GetInputPort("active_taxels"))
            builder.Connect(cloud.GetOutputPort("robot_points_W"), system.GetInputPort("robot_points_W"))
        builder.Connect(tactile.GetOutputPort("active_taxels"), selector.GetInputPort("active_taxels"))
        builder.Connect(checker.GetOutputPort("feasibility"), refiner.GetInputPort("feasibility"))
        builder.Connect(checker.GetOutputPort("feasibility"), selector.GetInputPort("feasibility"))
        builder.Connect(refiner.GetOutputPort("refinement"), selector.GetInputPort("refinement"))
        builder.Connect(selector.GetOutputPort("frame_result"), memory.GetInputPort("frame_result"))
        for system in (checker, refiner, selector):
            builder.Connect(memory.GetOutputPort("memory"), system.GetInputPort("memory"))
        tactile_rate = None
        if params.tactile_period_s is not None:
            tactile_rate = builder.AddNamedSystem("tactile_rate", TactileRateStep(
                object_model, robot_model, params.tactile_period_s, params.refiner, params.feasibility))
            builder.ConnectInput(values, tactile_rate.GetInputPort("taxel_values"))
            builder.ConnectInput(q, tactile_rate.GetInputPort("robot_positions"))
            builder.Connect(tactile.GetOutputPort("active_taxels"), tactile_rate.GetInputPort("active_taxels"))
            builder.Connect(memory.GetOutputPort("memory"), tactile_rate.GetInputPort("memory"))
            builder.Connect(memory.GetOutputPort("frame_result"), tactile_rate.GetInputPort("frame_result"))
        for name in OUTPUTS:
            source = tactile_rate if tactile_rate is not None and name == "X_WO_refined" else memory
            builder.ExportOutput(source.GetOutputPort(name), name)
        if tactile_rate is not None:
            builder.ExportOutput(tactile_rate.GetOutputPort("tactile_tick"), "tactile_tick")
        builder.BuildInto(self)
        self.set_name("vitazero_estimator")
        self.object_model = object_model
        self.robot_model = robot_model
        self.params = params

    def fix_robot_inputs(self, context, taxel_values, robot_positions=None) -> None:
        """Hold the tactile and joint inputs constant in ``context`` (this Diagram's own context, e.g.
        from ``GetMyContextFromRoot``): a rigid test robot, a replayed frame. Positions default to the
        robot plant's default positions."""
        if robot_positions is None:
            robot_positions = self.robot_model.default_positions()
        self.GetInputPort("taxel_values").FixValue(context, taxel_values)
        self.GetInputPort("robot_positions").FixValue(context, robot_positions)

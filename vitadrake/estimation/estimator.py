"""VitaZeroEstimator: the ViTa-Zero method as one Drake Diagram.

    X_WO_visual ─────────────┬───────────────┬──────────────────┐
    taxel_values ──┐         v               v                  v
    robot_positions┴> TactileSensor ─> FeasibilityChecker ─> TactileRefiner ─> PoseSelector ─> FrameMemory ─> outputs
                 └──> RobotPointCloud ───────^──────────────────^                              │
                                    memory (previous frame, from state) <──────────────────────┘

Inputs: ``X_WO_visual`` (RigidTransform, from the backbone), ``robot_positions`` (the robot plant's
positions), ``taxel_values`` (raw readings, hands in scenario order) and, optionally, ``visual_status``
(the backbone's BackboneStatus: while it says "lost" the visual pose is ignored and the last pose is
held by touch; unconnected, the backbone is taken to be tracking). Outputs (latched each frame at
``period_s``): ``X_WO_refined``, ``X_WO_visual``, ``feasibility`` (FeasibilityReport of the visual
pose), ``active_taxels_W`` (N x 3), ``frame_result`` (everything, including the refinement and the
stage timings), ``timings_ms``, and ``reseed_pose`` (Reseed: the refined pose for the backbone to track
from on the next frame; valid only after a refinement). The feedback from FrameMemory goes through
state, so there is no algebraic loop.
"""

import dataclasses

from pydrake.systems.framework import Diagram, DiagramBuilder

from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.feasibility_checker import FeasibilityChecker
from vitadrake.estimation.frame_memory import FrameMemorySystem
from vitadrake.estimation.pose_selector import PoseSelector
from vitadrake.estimation.refinement import RefinerParams
from vitadrake.estimation.robot_cloud import RobotPointCloud
from vitadrake.estimation.tactile_refiner import TactileRefiner
from vitadrake.estimation.tactile_sensor import TactileSensor
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.robot_model import RobotModel


@dataclasses.dataclass
class EstimatorParams:
    period_s: float = 1.0 / 30.0        # the camera frame period
    feasibility: FeasibilityParams = dataclasses.field(default_factory=FeasibilityParams)
    refiner: RefinerParams = dataclasses.field(default_factory=RefinerParams)


OUTPUTS = ("X_WO_refined", "X_WO_visual", "feasibility", "active_taxels_W", "frame_result", "timings_ms",
           "reseed_pose")


class VitaZeroEstimator(Diagram):
    def __init__(self, object_model: ObjectModel, robot_model: RobotModel,
                 params: EstimatorParams = EstimatorParams()):
        super().__init__()
        params.refiner.validate()
        builder = DiagramBuilder()
        tactile = builder.AddNamedSystem("tactile_sensor", TactileSensor(robot_model))
        cloud = builder.AddNamedSystem("robot_point_cloud", RobotPointCloud(robot_model))
        checker = builder.AddNamedSystem("feasibility_checker", FeasibilityChecker(object_model, params.feasibility))
        refiner = builder.AddNamedSystem("tactile_refiner",
                                         TactileRefiner(object_model, params.refiner, params.feasibility))
        selector = builder.AddNamedSystem("pose_selector", PoseSelector(object_model, params.refiner))
        memory = builder.AddNamedSystem("frame_memory", FrameMemorySystem(object_model, params.period_s))

        builder.ExportInput(tactile.GetInputPort("taxel_values"), "taxel_values")
        q = builder.ExportInput(tactile.GetInputPort("robot_positions"), "robot_positions")
        builder.ConnectInput(q, cloud.GetInputPort("robot_positions"))
        X_visual = builder.ExportInput(checker.GetInputPort("X_WO"), "X_WO_visual")
        builder.ConnectInput(X_visual, refiner.GetInputPort("X_WO_visual"))
        builder.ConnectInput(X_visual, selector.GetInputPort("X_WO_visual"))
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
        for name in OUTPUTS:
            builder.ExportOutput(memory.GetOutputPort(name), name)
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

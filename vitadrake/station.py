"""The station: one Drake Diagram built from a Scenario, a front end wired to the ViTa-Zero estimator.

The seam is :class:`FrontEndPorts`: the output ports a front end offers (robot positions, raw taxel
values, the first camera's images with its intrinsics and calibrated pose ``X_WC``, optionally an
object mask for the first frame and, in simulation only, the ground truth). ``add_estimation`` wires
the scenario's backbone and the estimator behind them:

    front end --color, depth, X_WC, mask--> backbone (scenario.backbone) --X_WO--> estimator.X_WO_visual
              --robot_positions, taxel_values-------------------------------> estimator
    estimator.reseed_pose --> backbone.reseed_pose (the paper's loop: track from the refined pose)
    ground truth --> synthetic backbone only, the Meshcat view and the episode log; never the estimator
    EpisodeMonitor --> VectorLogSinks: a flat row per frame (poses, feasibility, taxels, status, times)
    TactileRateMonitor --> VectorLogSink (with estimator.tactile_period_s): a row per tactile step (truth,
              the tactile-rate pose, the camera frame's pose held, the step's time)

``build_station(scenario)`` builds the simulated station (vitadrake.sim.front_end). Hardware and
replay front ends fill the same ports.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource, VectorLogSink

from vitadrake.backbones.contract import BACKBONE_STATES, BackboneStatus, nan_pose
from vitadrake.estimation.estimator import VitaZeroEstimator
from vitadrake.estimation.tactile_rate import TICK_SOURCES, TactileTick
from vitadrake.estimation.types import POSE_SOURCES, FrameResult
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.geometry.descriptions import load_arm_description, load_hand_description
from vitadrake.front_end_ports import FrontEndPorts  # noqa: F401 - re-exported: the seam's home
from vitadrake.profiling import section
from vitadrake.scenario import Scenario, resolve_path, validate_scenario

# The estimator stages whose times the episode log keeps; "total" is their sum on the frame (a frame
# that needs no refinement costs the tactile stage and the check only).
STAGES = ("tactile", "feasibility", "refinement", "total")


def _pose_vector(X: RigidTransform) -> np.ndarray:
    M = X.GetAsMatrix4()
    return np.concatenate([M[:3, :3].ravel(), M[:3, 3]])


def pose_from_vector(v) -> RigidTransform:
    """The RigidTransform of a 12-vector (rotation row-major, then translation); NaN gives nan_pose()."""
    v = np.asarray(v, dtype=float)
    M = np.eye(4)
    M[:3, :3] = v[:9].reshape(3, 3)
    M[:3, 3] = v[9:12]
    return RigidTransform(M) if np.all(np.isfinite(M)) else nan_pose()


def _declare_truth_latch(system: LeafSystem, period_s: float, truth_port) -> None:
    """Gives ``system`` discrete state 0: the ground truth (a 12-vector, NaN without truth) latched
    every ``period_s`` at the instants the estimator latches its results, so a log row pairs each
    result with the truth of the instant it was computed for (see EpisodeMonitor)."""
    def latch(context, state):
        X_true = truth_port.Eval(context) if truth_port.HasValue(context) else nan_pose()
        state.get_mutable_vector(0).SetFromVector(_pose_vector(X_true))

    system.DeclareDiscreteState(np.full(12, np.nan))
    system.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, latch)


def _declare_status_latch(system: LeafSystem, period_s: float, status_port) -> int:
    """Gives ``system`` an abstract state (index returned): the backbone's status latched every
    ``period_s``, so a row shows the status its estimate was selected with (read live, it was the next
    frame's: ``lost`` beside ``vision``). An unrestricted update, as the backbone's and FrameMemory's:
    Drake applies those before discrete updates, so a discrete latch would see the new status."""
    def latch(context, state):
        state.get_mutable_abstract_state(index).set_value(status_port.Eval(context))

    index = system.DeclareAbstractState(AbstractValue.Make(BackboneStatus()))
    system.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, latch)
    return index


class EpisodeMonitor(LeafSystem):
    """One flat vector a frame for the episode log (``FIELDS`` names its entries), from the
    estimator's ``frame_result``, the backbone's ``status``, the ground truth and the plant's contact
    results (the deepest penetration of any robot geometry into an object in this frame's step).

    Timing: Drake handles an instant's publish events (the log's sampling) before its updates, so the
    row sampled at a frame instant t holds the estimator's result latched at the previous frame t - T
    (computed from the inputs at t - T). The truth it is scored against is latched the same way, by this
    system's own update every ``period_s``: otherwise a moving object's pose error would include its
    motion over one frame (at 0.5 m/s, 17 mm at 30 Hz). So is the backbone's status (state, confidence,
    update time): the row's is the one the row's estimate was selected with."""

    FIELDS = (tuple(f"X_true_{i}" for i in range(12)) + tuple(f"X_visual_{i}" for i in range(12))
              + tuple(f"X_refined_{i}" for i in range(12))
              + ("pose_valid", "refined", "inputs_valid", "feasible", "contact_ok", "penetration_ok",
                 "kinematic_ok", "active_taxels", "backbone_state", "backbone_confidence",
                 "max_penetration_m") + tuple(f"time_{s}_ms" for s in STAGES) + ("time_backbone_ms",)
              # Where the output pose came from (an index into POSE_SOURCES) and how well touch
              # determines it (constrained directions 0..6, the smallest singular value).
              + ("pose_source", "constrained_directions", "touch_sigma_min")
              # Whether the visual pose was carried to its frame by the holding palm (visual_latency.py).
              + ("visual_carried",))

    def __init__(self, period_s: float, plant=None, object_bodies=(), robot_bodies=()):
        super().__init__()
        self._objects = {int(b.index()) for b in object_bodies}
        self._robots = {int(b.index()) for b in robot_bodies}
        self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
        self.DeclareAbstractInputPort("backbone_status", AbstractValue.Make(BackboneStatus()))
        self.DeclareAbstractInputPort("X_WO_true", AbstractValue.Make(RigidTransform()))
        _declare_truth_latch(self, period_s, self.get_input_port(2))
        self._status_index = _declare_status_latch(self, period_s, self.get_input_port(1))
        if plant is not None:
            self.DeclareAbstractInputPort("contact_results", plant.get_contact_results_output_port().Allocate())
        self.DeclareVectorOutputPort("row", len(self.FIELDS), self._calc)
        # The penetration alone, for a log sampled between frames (cheaper than the whole row).
        self.DeclareVectorOutputPort("max_penetration_m", 1,
                                     lambda c, o: o.SetFromVector([self.max_penetration(c)]))

    def max_penetration(self, context) -> float:
        """The deepest robot-object point contact now, m (0 without contact results)."""
        with section("episode_log"):
            return self._max_penetration(context)

    def _max_penetration(self, context) -> float:
        if self.num_input_ports() < 4 or not self.get_input_port(3).HasValue(context):
            return 0.0
        results = self.get_input_port(3).Eval(context)
        deepest = 0.0
        for k in range(results.num_point_pair_contacts()):
            info = results.point_pair_contact_info(k)
            pair = {int(info.bodyA_index()), int(info.bodyB_index())}
            if pair & self._objects and pair & self._robots:
                deepest = max(deepest, float(info.point_pair().depth))
        return deepest

    def _calc(self, context, output: BasicVector):
        with section("episode_log"):
            self._calc_row(context, output)

    def _calc_row(self, context, output: BasicVector):
        result: FrameResult = self.get_input_port(0).Eval(context)
        status: BackboneStatus = context.get_abstract_state(self._status_index).get_value()
        X_true_vector = context.get_discrete_state(0).value()
        report = result.feasibility
        flags = [report is not None and report.valid and getattr(report, name) for name in
                 ("feasible", "contact_ok", "penetration_ok", "kinematic_ok")]
        stages = [float(result.timings_ms.get(s, np.nan)) for s in STAGES[:-1]]
        total = float(np.nansum(stages)) if result.timings_ms else np.nan
        times = stages + [total, float(status.time_ms)]
        row = np.concatenate([
            X_true_vector, _pose_vector(result.X_WO_visual), _pose_vector(result.X_WO_refined),
            [float(result.pose_valid), float(result.refined), float(report is not None and report.valid)],
            np.asarray(flags, dtype=float), [float(len(result.active_taxels))],
            [float(BACKBONE_STATES.index(status.state)), float(status.confidence), self.max_penetration(context)],
            times,
            [float(POSE_SOURCES.index(result.pose_source)), float(result.constrained_directions),
             float(result.touch_singular_values[-1])], [float(result.visual_carried)]])
        output.SetFromVector(row)


class TactileRateMonitor(LeafSystem):
    """One flat vector a tactile step for the tactile-rate log (``FIELDS``): the ground truth, the
    estimator's ``X_WO_refined`` (published at the tactile rate), the last camera frame's output pose
    (``frame_result``, held between frames: the baseline the tactile rate must beat) and what the
    step did (``tactile_tick``). As in EpisodeMonitor, the truth is latched every ``period_s`` (the
    tactile period) so that each row's poses, latched at the previous step, meet the truth of that step."""

    FIELDS = (tuple(f"X_true_{i}" for i in range(12)) + tuple(f"X_tactile_{i}" for i in range(12))
              + tuple(f"X_camera_{i}" for i in range(12))
              + ("tactile_valid", "camera_valid", "step_ms", "step_cpu_ms", "source", "from_camera", "active_taxels"))

    def __init__(self, period_s: float):
        super().__init__()
        self.DeclareAbstractInputPort("X_WO_refined", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
        self.DeclareAbstractInputPort("tactile_tick", AbstractValue.Make(TactileTick()))
        self.DeclareAbstractInputPort("X_WO_true", AbstractValue.Make(RigidTransform()))
        _declare_truth_latch(self, period_s, self.get_input_port(3))
        self.DeclareVectorOutputPort("row", len(self.FIELDS), self._calc)

    def _calc(self, context, output: BasicVector):
        with section("episode_log"):
            X_tactile = self.get_input_port(0).Eval(context)
            result: FrameResult = self.get_input_port(1).Eval(context)
            tick: TactileTick = self.get_input_port(2).Eval(context)
            output.SetFromVector(np.concatenate([
                context.get_discrete_state(0).value(), _pose_vector(X_tactile), _pose_vector(result.X_WO_refined),
                [float(result.pose_valid or tick.pose_valid), float(result.pose_valid), tick.time_ms, tick.cpu_ms,
                 float(TICK_SOURCES.index(tick.source)), float(tick.from_camera), float(tick.active_taxels)]]))


@dataclasses.dataclass
class Estimation:
    """The estimation half ``add_estimation`` built."""

    backbone: object
    backbone_name: str
    estimator: VitaZeroEstimator
    monitor: EpisodeMonitor
    monitor_log: VectorLogSink
    penetration_log: Optional[VectorLogSink]
    tactile_log: Optional[VectorLogSink] = None   # TactileRateMonitor rows, with estimator.tactile_period_s


def robot_model_of(scenario: Scenario) -> RobotModel:
    """The estimator's RobotModel of the scenario's robots (the plant order of ``robot_positions``)."""
    specs = []
    for i, robot in enumerate(scenario.robots):
        hand = load_hand_description(resolve_path(scenario, robot.hand, f"robots[{i}].hand"))
        arm = load_arm_description(resolve_path(scenario, robot.arm, f"robots[{i}].arm")) if robot.arm else None
        specs.append(RobotSpec(hand=hand, arm=arm, X_WB=robot.X_WB.GetDeterministicValue(),
                               X_FH=robot.X_FH.GetDeterministicValue(), name=robot.name))
    return RobotModel(specs)


def make_shipped_backbone(base: str, scenario: Scenario, object_model: ObjectModel, camera_info, object_label: int):
    """The shipped backbone ``base`` with the scenario's ``backbone.parameters``, whatever name the scenario
    gives it: a suite file's named backbone (vitadrake.eval.evaluate.suite_backbones), with
    ``functools.partial(make_shipped_backbone, base)`` as its factory."""
    renamed = dataclasses.replace(scenario, backbone=dataclasses.replace(scenario.backbone, name=base))
    return make_backbone(renamed, object_model, camera_info, object_label)


def make_backbone(scenario: Scenario, object_model: ObjectModel, camera_info, object_label: int):
    """The scenario's backbone System (not yet added to a builder): a registered backbone
    (vitadrake.backbones.registry) by its factory, a shipped one here."""
    from vitadrake.backbones.registry import registered_backbone

    config = scenario.backbone
    period = scenario.estimator.period_s
    custom = registered_backbone(config.name)
    needs_images = custom.images if custom is not None else config.name != "synthetic"
    if needs_images and camera_info is None:
        raise ValueError(f"scenario field 'cameras': the {config.name} backbone needs a camera; the scenario has none")
    if custom is not None:
        return custom.fn(scenario, object_model, camera_info, object_label)
    params = shipped_backbone_params(config, scenario)
    if config.name == "synthetic":
        from vitadrake.backbones.synthetic import SyntheticBackbone

        params.object_label = object_label
        return SyntheticBackbone(params, period)
    if config.name == "depth_tracker":
        from vitadrake.backbones.depth_tracker import DepthTracker

        params.object_label = object_label
        return DepthTracker(object_model, camera_info, period, params)
    from vitadrake.backbones import onnx_pose

    return onnx_pose.OnnxPoseBackbone(object_model, camera_info, period, params)


def shipped_backbone_params(config, scenario: Optional[Scenario] = None):
    """The parsed ``backbone.parameters`` of the shipped backbone ``config`` names (ValueError naming the
    field for a bad one): the synthetic backbone's (seeded by the scenario's ``random_seed``), the
    DepthTracker's, the onnx backbone's. Without a ``scenario`` (a suite checking its backbones before
    any episode), the synthetic one is seeded 0 and the onnx one's parameters are not parsed (its model
    paths resolve against the scenario): None."""
    if config.name == "synthetic":
        from vitadrake.backbones.synthetic import params_from_backbone_config

        return params_from_backbone_config(config, seed=scenario.random_seed if scenario is not None else 0)
    if config.name == "depth_tracker":
        from vitadrake.backbones.depth_tracker import params_from_backbone_config

        return params_from_backbone_config(config)
    if config.name == "onnx":
        if scenario is None:
            return None
        from vitadrake.backbones import onnx_pose

        return onnx_pose.params_from_backbone_config(config, scenario)
    raise ValueError(f"scenario field 'backbone.name': {config.name!r} is unknown")


def estimator_params(scenario: Scenario, ports: FrontEndPorts):
    """The scenario's estimator parameters, with the front end's table top as the refiner's support
    plane where the scenario sets none (``RefinerParams.support_plane_z_m``)."""
    params = scenario.estimator
    if params.refiner.support_plane_z_m is None and ports.support_plane_z_m is not None:
        refiner = dataclasses.replace(params.refiner, support_plane_z_m=float(ports.support_plane_z_m))
        params = dataclasses.replace(params, refiner=refiner)
    return params


def add_estimation(builder, scenario: Scenario, ports: FrontEndPorts, object_model: ObjectModel,
                   robot_model: RobotModel, meshcat=None, plant=None, object_bodies=(), robot_bodies=(),
                   penetration_period_s: Optional[float] = None) -> Estimation:
    """Adds the scenario's backbone, the estimator, the episode monitor and logs (and, with ``meshcat``,
    the EstimateView) behind ``ports``. ``plant`` and the bodies (simulation) feed the penetration
    monitor, logged every frame in the row and every ``penetration_period_s`` on its own."""
    period = scenario.estimator.period_s
    backbone = builder.AddSystem(make_backbone(scenario, object_model, ports.camera_info, ports.object_label))
    estimator = builder.AddNamedSystem("estimator", VitaZeroEstimator(object_model, robot_model,
                                                                      estimator_params(scenario, ports)))
    names = {backbone.get_input_port(k).get_name() for k in range(backbone.num_input_ports())}
    if ports.color_image is not None:
        builder.Connect(ports.color_image, backbone.GetInputPort("color_image"))
        builder.Connect(ports.depth_image, backbone.GetInputPort("depth_image"))
        x_wc = builder.AddNamedSystem("X_WC", ConstantValueSource(AbstractValue.Make(ports.X_WC)))
        builder.Connect(x_wc.get_output_port(), backbone.GetInputPort("X_WC"))
        if "label_image" in names and ports.label_image is not None:
            builder.Connect(ports.label_image, backbone.GetInputPort("label_image"))
        if "object_mask" in names and ports.object_mask is not None:
            builder.Connect(ports.object_mask, backbone.GetInputPort("object_mask"))
        if "robot_mask" in names and ports.robot_mask is not None:
            builder.Connect(ports.robot_mask, backbone.GetInputPort("robot_mask"))
    if getattr(getattr(backbone, "params", None), "exclude_robot", False) and (
            ports.color_image is None or ports.robot_mask is None):
        # The DepthTracker's exclude_robot (on by default) reads the robot's pixels: refused rather than a
        # tracker that silently takes the hand for the object.
        raise ValueError("scenario field 'backbone.parameters.exclude_robot': this front end gives no robot mask "
                         "(FrontEndPorts.robot_mask: the robots' pixels in its camera); give one, or set "
                         "exclude_robot: false")
    if "X_WO_true" in names:
        if ports.X_WO_true is None:
            raise ValueError("scenario field 'backbone.name': the synthetic backbone needs ground truth, which only "
                             "the simulated front end has")
        builder.Connect(ports.X_WO_true, backbone.GetInputPort("X_WO_true"))
    builder.Connect(estimator.GetOutputPort("reseed_pose"), backbone.GetInputPort("reseed_pose"))
    builder.Connect(backbone.GetOutputPort("X_WO"), estimator.GetInputPort("X_WO_visual"))
    builder.Connect(backbone.GetOutputPort("status"), estimator.GetInputPort("visual_status"))
    builder.Connect(ports.robot_positions, estimator.GetInputPort("robot_positions"))
    builder.Connect(ports.taxel_values, estimator.GetInputPort("taxel_values"))

    monitor = builder.AddNamedSystem("episode_monitor", EpisodeMonitor(period, plant, object_bodies, robot_bodies))
    builder.Connect(estimator.GetOutputPort("frame_result"), monitor.GetInputPort("frame_result"))
    builder.Connect(backbone.GetOutputPort("status"), monitor.GetInputPort("backbone_status"))
    if ports.X_WO_true is not None:
        builder.Connect(ports.X_WO_true, monitor.GetInputPort("X_WO_true"))
    if plant is not None:
        builder.Connect(plant.get_contact_results_output_port(), monitor.GetInputPort("contact_results"))
    # The log samples at the frame instants. Drake publishes an instant before updating at it, so the
    # row sampled at t holds the frame latched at t - period, with the truth latched then (EpisodeMonitor).
    monitor_log = builder.AddNamedSystem("episode_log", VectorLogSink(len(EpisodeMonitor.FIELDS), period))
    builder.Connect(monitor.get_output_port(0), monitor_log.get_input_port())
    penetration_log = None
    if penetration_period_s:
        penetration_log = builder.AddNamedSystem("penetration_log", VectorLogSink(1, penetration_period_s))
        builder.Connect(monitor.GetOutputPort("max_penetration_m"), penetration_log.get_input_port())
    tactile_log = None
    if scenario.estimator.tactile_period_s is not None:
        # Sampled at the tactile steps (before the step's update at that instant, as Drake orders them):
        # each row holds the previous step's pose with the truth latched at that step.
        tactile_monitor = builder.AddNamedSystem("tactile_rate_monitor", TactileRateMonitor(scenario.estimator.tactile_period_s))
        for name in ("X_WO_refined", "frame_result", "tactile_tick"):
            builder.Connect(estimator.GetOutputPort(name), tactile_monitor.GetInputPort(name))
        if ports.X_WO_true is not None:
            builder.Connect(ports.X_WO_true, tactile_monitor.GetInputPort("X_WO_true"))
        tactile_log = builder.AddNamedSystem("tactile_rate_log", VectorLogSink(len(TactileRateMonitor.FIELDS),
                                                                               scenario.estimator.tactile_period_s))
        builder.Connect(tactile_monitor.get_output_port(0), tactile_log.get_input_port())
    if meshcat is not None:
        from vitadrake.viz.estimate_view import EstimateView

        view = builder.AddNamedSystem("estimate_view", EstimateView(meshcat, object_model, period))
        builder.Connect(estimator.GetOutputPort("frame_result"), view.GetInputPort("frame_result"))
        if ports.X_WO_true is not None:
            builder.Connect(ports.X_WO_true, view.GetInputPort("X_WO_true"))
    return Estimation(backbone, scenario.backbone.name, estimator, monitor, monitor_log, penetration_log, tactile_log)


@dataclasses.dataclass
class Station:
    """What ``build_station`` made: the Diagram, the front end's handles and the estimation half's."""

    diagram: object
    scenario: Scenario
    front_end: object            # SimFrontEnd (simulation)
    estimation: Estimation
    object_model: ObjectModel
    robot_model: RobotModel
    meshcat: object = None

    # Shortcuts used by runners and tests.
    @property
    def estimator(self) -> VitaZeroEstimator:
        return self.estimation.estimator

    @property
    def backbone(self):
        return self.estimation.backbone

    @property
    def scene(self):
        return self.front_end.scene

    @property
    def plan(self):
        return self.front_end.plan

    def initialize_context(self, context) -> None:
        self.front_end.initialize_context(context)


def build_station(scenario: Scenario, meshcat=None, progress: bool = True) -> Station:
    """The simulated station of ``scenario`` (see the module docstring). ``meshcat``: a
    ``pydrake.geometry.Meshcat`` to draw the scene and the estimate in (None: no visualization);
    ``progress``: show the progress of baking a new object's signed-distance grid."""
    from vitadrake.sim.front_end import add_sim_front_end

    validate_scenario(scenario)
    builder = DiagramBuilder()
    robot_model = robot_model_of(scenario)
    sim = add_sim_front_end(builder, scenario, robot_model, progress=progress)
    plant = sim.scene.plant
    robot_bodies = [plant.get_body(b) for instance in sim.scene.robot_instances() for b in plant.GetBodyIndices(instance)]
    estimation = add_estimation(builder, scenario, sim.ports, sim.object_models[0], robot_model, meshcat, plant,
                                sim.scene.object_bodies, robot_bodies,
                                penetration_period_s=5 * scenario.plant_config.time_step)
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams

        MeshcatVisualizer.AddToBuilder(builder, sim.scene.scene_graph, meshcat,
                                       MeshcatVisualizerParams(publish_period=scenario.estimator.period_s))
    diagram = builder.Build()
    diagram.set_name("vitadrake_station")
    return Station(diagram, scenario, sim, estimation, sim.object_models[0], robot_model, meshcat)

"""The simulated front end: the scenario's plant driven along its task plan, with cameras and taxels.

``add_sim_front_end(builder, scenario, robot_model)`` adds to a DiagramBuilder:

    scene (MultibodyPlant + SceneGraph, vitadrake.sim.scene)
      <- TrajectorySources: the task plan's arm and hand joint trajectories as PD desired states
      -> render SceneGraph (vitadrake.sim.render_scene: the plant's perception geometry, posed from its
         body poses; the only SceneGraph with a RenderEngineVtk, so the plant's steps never move it)
         -> RgbdSensor per camera: color, depth (-> DepthNoise), label, each rendered only when a
            consumer evaluates it (the backbone at its frame instants)
      -> robot positions (a MatrixGain selecting the robots' q from the plant state)
           -> ContactForceTaxels (the plant's contact forces on the fingertips; or SimulatedTaxels, the
              skin compression at each taxel point, with ``noise.taxels.model: penetration``):
              raw 12-bit taxel values
      ObjectTruth: the objects' true poses (ground truth, for the synthetic backbone and the logs only)

and returns a :class:`SimFrontEnd` whose ``ports`` (a ``vitadrake.front_end_ports.FrontEndPorts``) are what the
estimation half of the station consumes, the same seam the hardware and replay front ends fill.

Cameras are Drake ``RgbdSensor``s without a sample-and-hold: an image is rendered when something
evaluates it, at the backbone's frame instants (``estimator.period_s``, which must match the camera's
``fps``), and only the images a consumer uses are rendered (the depth tracker never asks for color;
the label image only for the first frame's mask). A held ``RgbdSensorDiscrete`` renders all three
images every frame whether used or not, which cost about a third of the run time here.

The first camera is the one the backbone sees. Its first frame's object mask comes from the label image
(as a user segments the first frame for FoundationPose); after that the depth tracker segments by its
own projected model unless the scenario sets ``use_label_image``.

Checked before simulation starts (ValueError naming the scenario field): a camera that sees less than
half of the object at its initial pose, mismatched renderers, robots without arms; the scene and the
task plan check the rest (missing meshes, object sizes, objects inside the table, unknown task
parameters, an object beyond the arm's reach). A task whose arm motion IK cannot solve is simulated with
the robots at home and reported as a failed task (``TaskPlan.failure``; vitadrake.sim.tasks).
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams, SceneGraph
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.primitives import MatrixGain, TrajectorySource
from pydrake.systems.sensors import CameraInfo, ImageLabel16I, RgbdSensor
from pydrake.trajectories import PiecewisePolynomial

from vitadrake.geometry.descriptions import load_arm_description, load_hand_description
from vitadrake.front_end_ports import FrontEndPorts
from vitadrake.geometry.object_model import ObjectModel, load_object_model
from vitadrake.geometry.pinhole import centred_from_rendered
from vitadrake.geometry.pose import transform_points
from vitadrake.profiling import section
from vitadrake.robot_mask import RobotMask
from vitadrake.scenario import Scenario, check_fixed_pose, resolve_path
from vitadrake.sim.arm_ik import ArmIk
from vitadrake.sim.carry_check import CarryChecker
from vitadrake.sim.depth_noise import DepthNoise, DepthNoiseParams
from vitadrake.sim.render_scene import add_render_scene
from vitadrake.sim.scene import SimScene, build_scene
from vitadrake.sim.contact_force_taxels import ContactForceTaxelParams, ContactForceTaxels
from vitadrake.sim.simulated_taxels import SimulatedTaxelParams, SimulatedTaxels
from vitadrake.sim.grasps import GraspChecker
from vitadrake.sim.tasks import RobotTaskInput, TaskPlan, is_mirrored_hand, plan_task


class ObjectTruth(LeafSystem):
    """The simulator's ground truth: from the plant's body poses, ``X_WO_true`` (the first object's
    pose) and ``object_poses`` (every object's, in scenario order, for SimulatedTaxels)."""

    def __init__(self, plant, bodies):
        super().__init__()
        self._indices = [int(b.index()) for b in bodies]
        self.DeclareAbstractInputPort("body_poses", plant.get_body_poses_output_port().Allocate())
        self.DeclareAbstractOutputPort("X_WO_true", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._poses(c)[0]))
        self.DeclareAbstractOutputPort("object_poses",
                                       lambda: AbstractValue.Make([RigidTransform() for _ in self._indices]),
                                       lambda c, o: o.set_value(self._poses(c)))

    def _poses(self, context):
        with section("ground_truth"):
            poses = self.get_input_port(0).Eval(context)
            return [RigidTransform(poses[i]) for i in self._indices]


class FirstFrameMask(LeafSystem):
    """``object_mask`` (ImageLabel16I, 1 = object) from the label image of the first camera frame only
    (t < half a period); an empty mask afterwards, so the label image is rendered once."""

    def __init__(self, width: int, height: int, label: int, period_s: float):
        super().__init__()
        self._label, self._period = int(label), float(period_s)
        self._size = (int(width), int(height))
        self.DeclareAbstractInputPort("label_image", AbstractValue.Make(ImageLabel16I(*self._size)))
        self.DeclareAbstractOutputPort("object_mask", lambda: AbstractValue.Make(ImageLabel16I(*self._size)),
                                       self._calc)

    def _calc(self, context, output):
        mask = output.get_mutable_value()
        if context.get_time() < 0.5 * self._period:
            with section("render"):
                label = self.get_input_port(0).Eval(context).data[:, :, 0]
            mask.mutable_data[:, :, 0] = (label == self._label).astype(np.int16)
        else:
            mask.mutable_data[:] = 0


def _actuator_permutation(plant, instance, joint_names: List[str], what: str) -> np.ndarray:
    """Index into ``joint_names`` for each actuator of ``instance`` (actuator order)."""
    order = []
    for index in plant.GetJointActuatorIndices(instance):
        name = plant.get_joint_actuator(index).joint().name()
        if name not in joint_names:
            raise ValueError(f"{what}: actuated joint {name!r} is not in the descriptor's joints {joint_names}")
        order.append(joint_names.index(name))
    return np.array(order, dtype=int)


def _desired_state_source(builder, trajectory: PiecewisePolynomial, permutation: np.ndarray, name: str):
    """A TrajectorySource of [q_d; v_d] in actuator order from a trajectory in descriptor order: its
    values at its breaks, rows permuted, re-fitted as a shape-preserving cubic (monotone between the
    knots, no overshoot, continuous v_d); a constant trajectory stays a constant."""
    breaks = np.array(trajectory.get_segment_times())
    values = np.hstack([trajectory.value(t) for t in breaks])[permutation]
    if trajectory.get_number_of_segments() and np.allclose(values, values[:, :1]):
        permuted = PiecewisePolynomial.ZeroOrderHold(breaks, values)
    else:
        permuted = PiecewisePolynomial.CubicShapePreserving(breaks, values, True)
    return builder.AddNamedSystem(name, TrajectorySource(permuted, output_derivative_order=1))


def _check_camera_sees(scenario: Scenario, index: int, X_WC: RigidTransform, info: CameraInfo,
                       points_W: np.ndarray, normals_W: np.ndarray) -> None:
    """Raise ValueError naming ``cameras[index].X_PB`` when less than half of the first object's surface
    that faces the camera at its initial pose projects into the camera's image: ``points_W`` (N, 3) and
    ``normals_W`` (N, 3), surface samples even by area and their outward normals. (The share the
    DepthTracker's ``min_in_view_share`` judges by. Counted over the mesh's vertices, which crowd where it
    is finely tessellated, the shipped mug under sim_pick_out_of_view's camera was refused at 33-46%,
    its rounded bottom below the image; over its whole surface, the soap bar's underside and back
    counted against it.)"""
    facing = np.einsum("ij,ij->i", normals_W, X_WC.translation() - points_W) > 0
    p_C = X_WC.inverse().multiply(points_W[facing].T)
    K = np.array(info.intrinsic_matrix())
    z = p_C[2]
    in_front = z > 0.01
    u = K[0, 0] * p_C[0] / np.where(in_front, z, 1) + K[0, 2]
    v = K[1, 1] * p_C[1] / np.where(in_front, z, 1) + K[1, 2]
    inside = in_front & (u >= 0) & (u < info.width()) & (v >= 0) & (v < info.height())
    share = float(inside.mean()) if len(inside) else 0.0
    if share < 0.5:
        raise ValueError(f"scenario field 'cameras[{index}].X_PB': camera {scenario.cameras[index].name!r} sees "
                         f"{100 * share:.0f}% of the surface of object {scenario.objects[0].name!r} that faces it "
                         "at its initial pose (at least 50% must be in view); point the camera at the object")


def sensor_params(params_class, config, **derived):
    """``params_class`` (a simulated sensor's parameter dataclass) from a scenario noise section: every
    field the two share, by name (tests/test_scenario.py checks the names and defaults agree), plus the
    fields the station derives (``seed``, ``period_s``)."""
    names = {f.name for f in dataclasses.fields(params_class)}
    shared = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name in names}
    return params_class(**shared, **derived)


def _taxel_bodies_in(plant, robot_model) -> List[int]:
    """The simulated plant's BodyIndex of the body each of ``robot_model``'s taxels sits on (the two
    plants are built by the same add_robot, so model instance and body names agree)."""
    out = []
    for k in robot_model.taxels.body_index:
        body = robot_model.bodies[int(k)]
        instance = plant.GetModelInstanceByName(robot_model.plant.GetModelInstanceName(body.model_instance()))
        out.append(int(plant.GetBodyByName(body.name(), instance).index()))
    return out


@dataclasses.dataclass
class SimFrontEnd:
    """What ``add_sim_front_end`` built: the estimator-facing ports and the simulator's own handles."""

    ports: FrontEndPorts
    scene: SimScene
    plan: TaskPlan
    object_models: List[ObjectModel]
    truth: ObjectTruth
    arm_joint_names: Dict[str, List[str]]

    def initialize_context(self, context) -> None:
        """Puts the arms at the plan's first posture and the objects at their initial poses."""
        plant = self.scene.plant
        plant_context = plant.GetMyMutableContextFromRoot(context)
        q = plant.GetPositions(plant_context)
        for robot in self.scene.robots:
            if robot.arm_instance is None:
                continue
            arm_q0 = self.plan.arm_q[robot.name].value(0.0).ravel()
            for name, value in zip(self.arm_joint_names[robot.name], arm_q0):
                q[plant.GetJointByName(name, robot.arm_instance).position_start()] = value
        plant.SetPositions(plant_context, q)
        self.scene.set_initial_object_poses(plant_context)


def add_sim_front_end(builder, scenario: Scenario, robot_model, progress: bool = True) -> SimFrontEnd:
    """Adds the simulated front end of ``scenario`` to ``builder`` (see the module docstring).
    ``progress``: show the progress of baking a new object's signed-distance grid."""
    scene = build_scene(scenario, builder)
    plant = scene.plant
    period = scenario.estimator.period_s
    iks = []
    for i, robot in enumerate(scenario.robots):
        hand = load_hand_description(resolve_path(scenario, robot.hand, f"robots[{i}].hand"))
        if not robot.arm:
            raise ValueError(f"scenario field 'robots[{i}].arm': the scripted tasks need an arm on every robot")
        arm = load_arm_description(resolve_path(scenario, robot.arm, f"robots[{i}].arm"))
        X_WB, X_FH = robot.X_WB.GetDeterministicValue(), robot.X_FH.GetDeterministicValue()
        iks.append((robot.name, hand, arm, ArmIk(hand, arm, X_WB, X_FH), X_WB))
    object_models = [load_object_model(o.mesh_path, progress=progress) for o in scene.objects]

    # The task plan: arm and hand trajectories into the PD controllers.
    first = scene.objects[0]
    vertices_O = np.asarray(object_models[0].mesh.vertices)      # the same OBJ the scene loaded
    # The giver's open hand against the object and the table, for the grasp planner (no grasp when static).
    checker = None if scenario.task.name == "static" else GraspChecker(iks[0][1], first.collision_pieces,
                                                                      scene.table_top_z)
    # A handover's taker: its open hand on its way in against the object and the giver's holding hand.
    take_checker = (GraspChecker(iks[1][1], first.collision_pieces, scene.table_top_z, other_hand=iks[0][1])
                    if scenario.task.name == "handover" and len(iks) > 1 else None)
    # The giver's arm against the object it carries.
    giver_robot = scenario.robots[0]
    carry_checker = None if scenario.task.name == "static" else CarryChecker(
        iks[0][1], iks[0][2], iks[0][4], giver_robot.X_FH.GetDeterministicValue(), first.collision_pieces)
    plan = plan_task(scenario.task, scenario.duration_s,
                     [RobotTaskInput(name, ik, X_WB.translation(), is_mirrored_hand(ik)) for name, _, _, ik, X_WB in iks],
                     first.X_WO_initial, vertices_O, checker=checker, take_checker=take_checker,
                     faces_O=np.asarray(object_models[0].mesh.faces), carry_checker=carry_checker)
    arm_joint_names = {}
    for (name, hand, arm, _, _), robot in zip(iks, scene.robots):
        arm_joint_names[name] = list(arm.joints)
        arm_src = _desired_state_source(builder, plan.arm_q[name],
                                        _actuator_permutation(plant, robot.arm_instance, list(arm.joints),
                                                              f"arm of robot {name!r}"), f"{name}_arm_plan")
        builder.Connect(arm_src.get_output_port(), plant.get_desired_state_input_port(robot.arm_instance))
        hand_src = _desired_state_source(builder, plan.hand_q[name],
                                         _actuator_permutation(plant, robot.hand_instance, list(hand.actuated_joints),
                                                               f"hand of robot {name!r}"), f"{name}_hand_plan")
        builder.Connect(hand_src.get_output_port(), plant.get_desired_state_input_port(robot.hand_instance))

    # Ground truth and robot positions.
    truth = builder.AddNamedSystem("object_truth", ObjectTruth(plant, scene.object_bodies))
    builder.Connect(plant.get_body_poses_output_port(), truth.get_input_port(0))
    nq, nv = plant.num_positions(), plant.num_velocities()
    selector = np.zeros((len(scene.robot_position_indices), nq + nv))
    selector[np.arange(len(scene.robot_position_indices)), scene.robot_position_indices] = 1.0
    robot_q = builder.AddNamedSystem("robot_positions", MatrixGain(selector))
    builder.Connect(plant.get_state_output_port(), robot_q.get_input_port())

    taxel_noise = scenario.noise.taxels
    # The taxels are read whenever the estimator asks (stateless, from the plant's state); their noise is
    # drawn afresh each reading period: the camera frame's, or the tactile step's when that is on.
    taxel_period = scenario.estimator.tactile_period_s or period
    if taxel_noise.model == "force":
        taxels = builder.AddNamedSystem("simulated_taxels", ContactForceTaxels(
            robot_model, _taxel_bodies_in(plant, robot_model), [int(b.index()) for b in scene.object_bodies],
            plant.get_contact_results_output_port().Allocate().get_value(),
            sensor_params(ContactForceTaxelParams, taxel_noise, seed=int(scenario.random_seed), period_s=taxel_period)))
        builder.Connect(plant.get_contact_results_output_port(), taxels.GetInputPort("contact_results"))
    else:
        taxel_params = sensor_params(SimulatedTaxelParams, taxel_noise, seed=int(scenario.random_seed), period_s=taxel_period)
        taxels = builder.AddNamedSystem("simulated_taxels", SimulatedTaxels(robot_model, object_models, taxel_params))
        builder.Connect(truth.GetOutputPort("object_poses"), taxels.GetInputPort("object_poses"))
    builder.Connect(robot_q.get_output_port(), taxels.GetInputPort("robot_positions"))

    # Cameras.
    object_label = int(first.body.index())   # MultibodyPlant labels visual geometry by body index
    ports = FrontEndPorts(robot_positions=robot_q.get_output_port(), taxel_values=taxels.GetOutputPort("taxel_values"),
                          X_WO_true=truth.GetOutputPort("X_WO_true"), object_label=object_label,
                          support_plane_z_m=scene.table_top_z)
    render = None
    if scenario.cameras:
        # The cameras' own SceneGraph (vitadrake.sim.render_scene): a render engine in the plant's would
        # have its poses updated on every 1 ms step.
        render = add_render_scene(builder, plant, scene.scene_graph, scenario.cameras[0].renderer_name,
                                  MakeRenderEngineVtk(RenderEngineVtkParams()))
    for i, config in enumerate(scenario.cameras):
        if config.renderer_name != scenario.cameras[0].renderer_name:
            raise ValueError(f"scenario field 'cameras[{i}].renderer_name': every camera must use the same "
                             f"renderer ({scenario.cameras[0].renderer_name!r})")
        color_camera, depth_camera = config.MakeCameras()
        check_fixed_pose(config.X_PB, f"cameras[{i}].X_PB")   # a calibrated camera
        X_WB_cam = config.X_PB.GetDeterministicValue()
        if abs(config.fps * period - 1.0) > 1e-6:
            raise ValueError(f"scenario field 'cameras[{i}].fps': {config.fps} Hz, but the estimator's frames come every "
                             f"{period:.6g} s (estimator.period_s); the camera is sampled at the estimator's frames, so "
                             f"set fps to {1.0 / period:.6g}")
        camera = builder.AddNamedSystem(f"camera_{config.name}", RgbdSensor(SceneGraph.world_frame_id(), X_WB_cam,
                                                                            color_camera, depth_camera))
        builder.Connect(render.scene_graph.get_query_output_port(), camera.query_object_input_port())
        if i > 0:
            continue
        info = color_camera.core().intrinsics()
        X_WC = X_WB_cam @ color_camera.core().sensor_pose_in_camera_body()
        X_WO, model = first.X_WO_initial, object_models[0]
        _check_camera_sees(scenario, i, X_WC, info, transform_points(X_WO, model.points_O),
                           model.normals_O @ X_WO.rotation().matrix().T)
        # The backbones measure the images with pixel centres at integers, as on hardware (pinhole).
        ports.camera_info, ports.X_WC = centred_from_rendered(info), X_WC
        ports.color_image, ports.label_image = camera.color_image_output_port(), camera.label_image_output_port()
        depth = scenario.noise.depth
        ports.depth_image = camera.depth_image_32F_output_port()
        if depth.enabled:
            noise = builder.AddNamedSystem("depth_noise", DepthNoise(
                info.width(), info.height(),
                sensor_params(DepthNoiseParams, depth, seed=int(scenario.random_seed), period_s=1.0 / config.fps)))
            builder.Connect(camera.depth_image_32F_output_port(), noise.get_input_port(0))
            ports.depth_image = noise.get_output_port(0)
        mask = builder.AddNamedSystem("first_frame_mask", FirstFrameMask(info.width(), info.height(), object_label,
                                                                         period))
        builder.Connect(ports.label_image, mask.get_input_port(0))
        ports.object_mask = mask.get_output_port(0)
        robot_labels = [int(b) for instance in scene.robot_instances() for b in plant.GetBodyIndices(instance)]
        robot_mask = builder.AddNamedSystem("robot_mask", RobotMask(info.width(), info.height(), robot_labels))
        builder.Connect(ports.label_image, robot_mask.get_input_port(0))
        ports.robot_mask = robot_mask.get_output_port(0)
    return SimFrontEnd(ports, scene, plan, object_models, truth, arm_joint_names)

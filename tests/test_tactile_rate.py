"""The pose at the tactile rate (estimator.tactile_period_s): the step that carries the pose with the
hand between camera frames, the estimator publishing it, the scenario option, and a short fast carry."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.pose_source import PoseSource
from vitadrake.estimation.refinement import RefinerParams
from vitadrake.estimation.tactile_rate import TactileTick, tactile_step
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, RobotCloud
from vitadrake.eval.cases import make_grasp_case, write_case_robot
from vitadrake.geometry.descriptions import HandDescription
from vitadrake.geometry.pose import transform_points
from vitadrake.geometry.robot_model import RobotModel, RobotSpec

CAMERA_PERIOD = 0.1
TACTILE_PERIOD = 0.02
SPEED = np.array([0.1, 0.0, 0.0])    # the hand slides 1 cm a camera frame, 2 mm a tactile step


def _box_taxels(X_WO: RigidTransform):
    """Six taxels on three faces of the 6 x 4 x 10 cm box (conftest), spread so their rigid motion is
    determined: their indices and their points in W."""
    p_O = np.array([[0.03, 0.01, 0.02], [0.03, -0.01, -0.03], [-0.03, 0.0, 0.03], [-0.03, 0.01, -0.02],
                    [0.01, 0.02, 0.0], [-0.01, 0.02, 0.04]])
    return np.arange(6), transform_points(X_WO, p_O)


def _taxels(indices, p_WS):
    return ActiveTaxels(indices=indices, p_WS=p_WS, n_WS=np.zeros_like(p_WS))


def test_the_step_carries_the_pose_with_a_rigidly_moving_hand(box_model):
    X_WO = RigidTransform(RollPitchYaw(0.1, -0.2, 0.3), [0.4, 0.1, 0.2])
    idx, p_WS = _box_taxels(X_WO)
    camera = FrameMemory(has_pose=True, X_WO=X_WO, taxel_indices=idx, p_WS=p_WS, frame=1,
                         pose_source="repaired_by_touch")
    cloud = RobotCloud(p_WR=np.zeros((0, 3)))
    params, feasibility = RefinerParams(), FeasibilityParams(contact_threshold_m=0.002)
    # The hand (and the object it holds) moves 3 mm and turns 2 degrees between steps.
    motion = RigidTransform(RollPitchYaw(0.0, 0.0, np.radians(2.0)), [0.003, -0.001, 0.002])
    tick = TactileTick()
    X_true = X_WO
    for k in range(3):
        X_true = motion @ X_true
        p_WS = transform_points(motion, p_WS)
        tick = tactile_step(box_model, _taxels(idx, p_WS), cloud, camera, tick, params, feasibility)
        # The first step starts from the newly latched camera frame, the next ones from the last step.
        assert tick.from_camera == (k == 0) and tick.camera_frame == 1
        assert tick.pose_valid and tick.source == "carried"
        np.testing.assert_allclose(tick.X_WO.GetAsMatrix4(), X_true.GetAsMatrix4(), atol=1e-9)
        # It remembers the taxels and their contact patch on the object for the next step's check.
        np.testing.assert_array_equal(tick.memory.taxel_indices, idx)
        np.testing.assert_allclose(tick.memory.contact_points_O, box_model.closest_surface_points(
            transform_points(tick.X_WO.inverse(), p_WS)), atol=1e-12)
    # Nothing touches: the pose is held where the last step left it.
    held = tactile_step(box_model, _taxels(np.zeros(0, dtype=int), np.zeros((0, 3))), cloud, camera, tick, params,
                        feasibility)
    assert held.source == "held" and np.allclose(held.X_WO.GetAsMatrix4(), X_true.GetAsMatrix4())
    # A step that fails (here: a NaN robot cloud) holds the pose and says why, without raising.
    broken = tactile_step(box_model, _taxels(idx, p_WS), RobotCloud(p_WR=np.full((2, 3), np.nan)), camera, tick,
                          params, feasibility)
    assert broken.source == "held" and "tactile-rate step failed" in broken.problems[0]
    # No pose from a camera frame yet: none to carry.
    none = tactile_step(box_model, _taxels(idx, p_WS), cloud, FrameMemory(frame=1), TactileTick(), params, feasibility)
    assert not none.pose_valid and none.source == "none"


def test_touch_corrects_a_carried_pose_that_floats_off_the_taxels(box_model):
    X_WO = RigidTransform([0.4, 0.1, 0.2])
    idx, p_WS = _box_taxels(X_WO)
    # The remembered pose is 4 mm off along x, where the taxels pinch the box: they no longer touch it.
    X_off = RigidTransform([0.404, 0.1, 0.2])
    camera = FrameMemory(has_pose=True, X_WO=X_off, taxel_indices=idx, p_WS=p_WS, frame=1, pose_source="vision")
    tick = tactile_step(box_model, _taxels(idx, p_WS), RobotCloud(p_WR=np.zeros((0, 3))), camera, TactileTick(),
                        RefinerParams(), FeasibilityParams(contact_threshold_m=0.002))
    # Repaired by touch (the refiner): at least halfway back to where the taxels hold the box.
    assert tick.source == "refined"
    assert abs(tick.X_WO.translation()[0] - 0.4) < 0.002


def test_the_pose_is_repaired_at_most_once_a_camera_frame(box_model):
    X_WO = RigidTransform([0.4, 0.1, 0.2])
    idx, p_WS = _box_taxels(X_WO)
    camera = FrameMemory(has_pose=True, X_WO=RigidTransform([0.404, 0.1, 0.2]), taxel_indices=idx, p_WS=p_WS,
                         frame=1, pose_source="vision")
    cloud, params = RobotCloud(p_WR=np.zeros((0, 3))), RefinerParams()
    # A contact threshold no repair meets: the repaired pose stays infeasible.
    strict = FeasibilityParams(contact_threshold_m=1e-9)
    taxels = _taxels(idx, p_WS)
    first = tactile_step(box_model, taxels, cloud, camera, TactileTick(), params, strict)
    assert first.source == "refined" and first.repaired_since_camera
    # The next step carries the repaired pose instead of running the refiner again on the same taxels.
    second = tactile_step(box_model, taxels, cloud, camera, first, params, strict)
    assert second.source == "carried" and second.repaired_since_camera
    np.testing.assert_allclose(second.X_WO.GetAsMatrix4(), first.X_WO.GetAsMatrix4(), atol=1e-12)
    # A new camera frame may be repaired again.
    newer = FrameMemory(**{**camera.__dict__, "frame": 2})
    third = tactile_step(box_model, taxels, cloud, newer, second, params, strict)
    assert third.from_camera and third.source == "refined"


@pytest.fixture(scope="module")
def sliding_grasp(mug_model, tmp_path_factory):
    """The constructed mug grasp (eval.cases) on a hand that slides along x on a prismatic joint."""
    case = make_grasp_case(mug_model, seed=3)
    folder = tmp_path_factory.mktemp("sliding_robot")
    rigid = write_case_robot(case, folder)
    urdf = (folder / rigid.model).read_text().replace(
        '<link name="base">',
        '<link name="rail"><inertial><mass value="1"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" '
        'iyz="0"/></inertial></link>\n<joint name="slide" type="prismatic"><parent link="rail"/><child link="base"/>'
        '<axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="10" velocity="10"/></joint>\n<link name="base">', 1)
    (folder / rigid.model).write_text(urdf)
    hand = HandDescription(name=rigid.name, model=rigid.model, taxels=rigid.taxels, base_frame="rail",
                           source_dir=rigid.source_dir)
    return case, RobotModel([RobotSpec(hand=hand)])


def _run_sliding(mug_model, sliding_grasp, tactile_period_s, duration=0.5):
    """The estimator on the sliding hand: the backbone sees each camera frame's true pose one frame
    late (as a tracker's latched output is). Returns (times, X_WO_refined, X_WO_true) sampled at
    every tactile step."""
    case, robot = sliding_grasp
    builder = DiagramBuilder()
    params = EstimatorParams(period_s=CAMERA_PERIOD, tactile_period_s=tactile_period_s)
    estimator = builder.AddSystem(VitaZeroEstimator(mug_model, robot, params))
    frames = np.arange(0.0, duration + CAMERA_PERIOD, CAMERA_PERIOD)

    def truth(t):
        return RigidTransform(SPEED * t) @ case.X_WO_true

    lagged = [truth(max(0.0, t - CAMERA_PERIOD)) for t in frames]
    source = builder.AddSystem(PoseSource(frames, lagged))
    builder.Connect(source.get_output_port(), estimator.GetInputPort("X_WO_visual"))
    slide = builder.AddSystem(TrajectorySource(PiecewisePolynomial.FirstOrderHold(
        [0.0, 10.0], np.array([[0.0, SPEED[0] * 10.0]]))))
    builder.Connect(slide.get_output_port(), estimator.GetInputPort("robot_positions"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    est_context = estimator.GetMyContextFromRoot(context)
    estimator.GetInputPort("taxel_values").FixValue(est_context, case.taxel_values)
    simulator = Simulator(diagram, context)
    times, poses = np.arange(TACTILE_PERIOD, duration, TACTILE_PERIOD) + 1e-4, []
    for t in times:
        simulator.AdvanceTo(t)
        poses.append(RigidTransform(estimator.GetOutputPort("X_WO_refined").Eval(est_context)))
    return estimator, est_context, times, poses, [truth(t - 1e-4) for t in times]


def test_the_estimator_publishes_the_pose_between_camera_frames_only_when_on(mug_model, sliding_grasp):
    _, _, times, off, truth = _run_sliding(mug_model, sliding_grasp, None)
    estimator, context, _, on, _ = _run_sliding(mug_model, sliding_grasp, TACTILE_PERIOD)
    x_off = np.array([X.translation()[0] for X in off])
    x_on = np.array([X.translation()[0] for X in on])
    same_frame = np.floor(times[1:] / CAMERA_PERIOD) == np.floor(times[:-1] / CAMERA_PERIOD)
    # Off: X_WO_refined changes at camera frames only; on: at every tactile step, following the hand.
    assert np.all(np.diff(x_off)[same_frame] == 0.0)
    assert np.all(np.diff(x_on)[same_frame] > 0.5 * SPEED[0] * TACTILE_PERIOD)
    pe_on = np.array([np.linalg.norm(X.translation() - T.translation()) for X, T in zip(on, truth)])
    pe_off = np.array([np.linalg.norm(X.translation() - T.translation()) for X, T in zip(off, truth)])
    late = times > CAMERA_PERIOD + TACTILE_PERIOD     # after the first camera pose has been carried
    assert pe_on[late].mean() < 0.25 * pe_off[late].mean(), (pe_on[late].mean(), pe_off[late].mean())
    tick = estimator.GetOutputPort("tactile_tick").Eval(context)
    assert tick.pose_valid and tick.source in ("carried", "refined") and tick.time_ms > 0 and tick.cpu_ms >= 0
    # Off, the estimator has no tactile step to report.
    assert not VitaZeroEstimator(mug_model, sliding_grasp[1], EstimatorParams()).HasOutputPort("tactile_tick")


@pytest.mark.parametrize("value", [0.0, -0.005, 0.05, float("nan")])
def test_a_bad_tactile_period_is_refused_naming_the_field(value):
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario, validate_scenario

    scenario = load_scenario(diagrams_dir() / "sim_fast_carry.yaml",
                             scenario_text=f"{{estimator: {{tactile_period_s: {value}}}}}")
    with pytest.raises(ValueError, match=r"estimator\.tactile_period_s.*shorter than a camera frame"):
        validate_scenario(scenario)


@pytest.fixture(scope="module")
def fast_carry(tmp_path_factory):
    import json

    from vitadrake.eval.episode import run_episode
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    out = tmp_path_factory.mktemp("fast_carry")
    metrics = run_episode(load_scenario(diagrams_dir() / "sim_fast_carry.yaml"), str(out), progress=False,
                          record=False)
    return metrics, json.loads((out / "metrics.json").read_text())


def test_a_fast_carry_is_tracked_better_at_the_tactile_rate_than_by_holding_the_camera_pose(fast_carry):
    metrics, written = fast_carry
    assert written["tactile_rate"] == metrics["tactile_rate"]
    task = metrics["task_success"]
    assert task["success"] and task["checks"] == {"held": True, "lifted": True}, task
    rate = metrics["tactile_rate"]
    assert rate["period_s"] == 0.005 and rate["ticks"] > 400
    # Every 5 ms step against the last camera frame's pose held until the next frame.
    assert rate["pe_mean_m"] < rate["hold_last_pe_mean_m"], rate
    carry = rate["carry"]
    assert carry["speed_mean_m_per_s"] >= 0.5, carry
    assert carry["pe_mean_m"] < carry["hold_last_pe_mean_m"], carry
    assert rate["sources"]["carried"] + rate["sources"]["refined"] > carry["ticks"]
    assert rate["from_camera"] >= metrics["frames"] - 1
    step = rate["step_ms"]
    assert step["ticks"] >= rate["ticks"] and 0 < step["median"] <= step["p90"] and step["cpu_median"] > 0


def test_off_the_station_has_no_tactile_step_and_the_taxels_keep_the_camera_rate():
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario
    from vitadrake.station import build_station

    off = build_station(load_scenario(diagrams_dir() / "sim_fast_carry.yaml",
                                      scenario_text="{estimator: {tactile_period_s: null}}"))
    assert off.estimation.tactile_log is None and not off.estimator.HasOutputPort("tactile_tick")
    taxels = off.diagram.GetSubsystemByName("simulated_taxels")
    assert taxels.params.period_s == off.scenario.estimator.period_s
    on = build_station(load_scenario(diagrams_dir() / "sim_fast_carry.yaml"))
    assert on.estimation.tactile_log is not None and on.estimator.HasOutputPort("tactile_tick")
    assert on.diagram.GetSubsystemByName("simulated_taxels").params.period_s == 0.005


def test_the_steps_robot_cloud_is_the_part_of_the_robot_near_the_object():
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario
    from vitadrake.station import robot_model_of

    robot = robot_model_of(load_scenario(diagrams_dir() / "sim_fast_carry.yaml"))
    q = robot.default_positions()
    full = robot.robot_points_W(q)
    center = robot.taxels_W(q)[0].mean(axis=0)          # among the fingers
    near = robot.robot_points_near_W(q, center, 0.1)
    inside = np.linalg.norm(full - center, axis=1) <= 0.1
    # Exactly the points within the sphere, in the full cloud's order.
    assert 100 < inside.sum() < 0.5 * len(full)
    np.testing.assert_array_equal(near, full[inside])
    assert robot.robot_points_near_W(q, center + 5.0, 0.1).shape == (0, 3)


class _DenseRobot:
    """A stand-in robot whose cloud fills a 40 cm cube 4 mm apart: every region a cull could reach has
    points (a real hand's would leave gaps where a too-small reach goes unnoticed)."""

    def __init__(self, center):
        axis = np.arange(-0.2, 0.2, 0.004)
        self.p_WR = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3) + center

    def robot_points_near_W(self, q, center_W, radius, poses=None):
        offset = self.p_WR - center_W
        return self.p_WR[np.einsum("ij,ij->i", offset, offset) <= radius * radius]


def test_the_steps_cloud_holds_every_robot_point_the_refiner_and_the_check_can_use(mug_model):
    from vitadrake.estimation.refinement import cull_robot_points
    from vitadrake.estimation.tactile_rate import step_cloud_W

    X_WO = RigidTransform(RollPitchYaw(0.3, -0.2, 1.0), [0.4, 0.1, 0.2])
    robot = _DenseRobot(X_WO.translation())
    cloud = step_cloud_W(robot, mug_model, None, X_WO)
    assert 0 < len(cloud) < 0.5 * len(robot.p_WR)
    # The mug moved by 3 cm each way (more than a camera frame's carry, at 0.8 m/s) from the pose the
    # step's cloud was taken about: the refiner's cull and the penetration check see the same points.
    # Among the shifts, the one towards the mug's farthest point (its handle), which reaches furthest.
    cull = RefinerParams().cull_distance_m
    far_O = mug_model.mesh.vertices[np.argmax(np.linalg.norm(mug_model.mesh.vertices - mug_model.center_O, axis=1))]
    toward = X_WO.rotation() @ (far_O - mug_model.center_O)
    shifts = np.vstack([np.zeros(3), 0.03 * np.eye(3), -0.03 * np.eye(3), 0.03 * toward / np.linalg.norm(toward)])
    for shift in shifts:
        X = RigidTransform(X_WO.rotation(), X_WO.translation() + shift)
        wanted = cull_robot_points(mug_model, X, robot.p_WR, cull)
        assert len(wanted) > 1000
        np.testing.assert_array_equal(cull_robot_points(mug_model, X, cloud, cull), wanted)
        voxels = mug_model.occupied_voxels(transform_points(X.inverse(), robot.p_WR))
        assert len(voxels) > 100
        np.testing.assert_array_equal(mug_model.occupied_voxels(transform_points(X.inverse(), cloud)), voxels)


def test_the_sliding_hands_palm_is_the_body_that_slides(sliding_grasp):
    """Its base frame is the rail, welded to the world; the palm that carries a held pose is the
    body all its taxels are on, which slides."""
    _, robot = sliding_grasp
    assert [b.name() for b in robot.palm_bodies()] == ["base"]
    moved = robot.palm_poses_W(np.array([0.02]))[0] @ np.linalg.inv(robot.palm_poses_W(np.array([0.0]))[0])
    np.testing.assert_allclose(moved[:3, 3], [0.02, 0.0, 0.0], atol=1e-12)

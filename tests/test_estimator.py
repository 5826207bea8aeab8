"""The VitaZeroEstimator Diagram end to end, on a constructed grasp written as a rigid robot."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.pose_source import PoseSource
from vitadrake.eval.cases import make_grasp_case, perturb_pose, write_case_robot
from vitadrake.geometry.pose import pose_error
from vitadrake.geometry.robot_model import RobotModel, RobotSpec

PERIOD = 0.1


@pytest.fixture(scope="module")
def grasp(mug_model, tmp_path_factory):
    case = make_grasp_case(mug_model, seed=3)
    robot = RobotModel([RobotSpec(hand=write_case_robot(case, tmp_path_factory.mktemp("case_robot")))])
    return case, robot


def run(mug_model, robot, case, poses, params=EstimatorParams(period_s=PERIOD), taxel_values=None):
    """Feed one visual pose per frame; return the latched FrameResult of every frame."""
    builder = DiagramBuilder()
    estimator = builder.AddSystem(VitaZeroEstimator(mug_model, robot, params))
    source = builder.AddSystem(PoseSource(np.arange(len(poses)) * PERIOD, poses))
    builder.Connect(source.get_output_port(), estimator.GetInputPort("X_WO_visual"))
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    est_context = estimator.GetMyContextFromRoot(context)
    estimator.fix_robot_inputs(est_context, case.taxel_values if taxel_values is None else taxel_values)
    simulator = Simulator(diagram, context)
    results = []
    for k in range(len(poses)):
        simulator.AdvanceTo(k * PERIOD + PERIOD / 2)
        results.append(estimator.GetOutputPort("frame_result").Eval(est_context))
    return estimator, est_context, results


def test_active_taxels_follow_the_readings(mug_model, grasp):
    case, robot = grasp
    _, _, results = run(mug_model, robot, case, [case.X_WO_true])
    assert np.array_equal(results[0].active_taxels.indices, case.active_indices)
    np.testing.assert_allclose(results[0].active_taxels.p_WS, case.p_WS[case.active_indices], atol=1e-12)


def test_feasible_pose_passes_through_unchanged(mug_model, grasp):
    case, robot = grasp
    estimator, ctx, results = run(mug_model, robot, case, [case.X_WO_true, case.X_WO_true])
    for r in results:
        assert r.feasibility.feasible and not r.refined
        np.testing.assert_array_equal(r.X_WO_refined.GetAsMatrix4(), case.X_WO_true.GetAsMatrix4())
    assert not estimator.GetOutputPort("reseed_pose").Eval(ctx).valid


def test_infeasible_pose_is_refined_and_reseeds(mug_model, grasp):
    case, robot = grasp
    X_off = perturb_pose(case.X_WO_true, np.random.default_rng(3), 0.008, np.radians(3), mug_model.center_O)
    # Tight thresholds make an 8 mm offset infeasible (the paper's 5 cm contact threshold would not).
    params = EstimatorParams(period_s=PERIOD, feasibility=FeasibilityParams(contact_threshold_m=0.003))
    estimator, ctx, results = run(mug_model, robot, case, [X_off], params)
    r = results[0]
    assert not r.feasibility.contact_ok and r.refined
    assert r.feasibility_refined.contact_ok
    assert pose_error(r.X_WO_refined, case.X_WO_true)[0] < pose_error(X_off, case.X_WO_true)[0]
    reseed = estimator.GetOutputPort("reseed_pose").Eval(ctx)
    assert reseed.valid and np.allclose(reseed.X_WO.GetAsMatrix4(), r.X_WO_refined.GetAsMatrix4())
    assert set(r.timings_ms) >= {"tactile", "feasibility", "refinement"}


def test_jump_of_the_contact_patch_is_flagged(mug_model, grasp):
    case, robot = grasp
    # The visual estimate flips the mug half a turn about its axis between two frames: the taxels then
    # touch another part of the mug, which the kinematic constraint catches.
    flip = RigidTransform(RollPitchYaw(0, 0, np.pi), [0, 0, 0])
    X_flipped = case.X_WO_true @ flip
    _, _, results = run(mug_model, robot, case, [case.X_WO_true, X_flipped])
    assert results[0].feasibility.kinematic_ok
    assert not results[1].feasibility.kinematic_ok
    assert results[1].feasibility.kinematic_motion_m > FeasibilityParams().kinematic_threshold_m


def test_bad_frame_holds_the_last_good_pose(mug_model, grasp):
    case, robot = grasp
    nan_pose = RigidTransform()
    nan_pose.set_translation([np.nan, 0, 0])
    estimator, ctx, results = run(mug_model, robot, case, [case.X_WO_true, nan_pose, case.X_WO_true])
    bad = results[1]
    assert not bad.feasibility.valid and bad.pose_valid
    assert any("X_WO_visual" in p for p in bad.problems)
    np.testing.assert_array_equal(bad.X_WO_refined.GetAsMatrix4(), case.X_WO_true.GetAsMatrix4())
    assert results[2].feasibility.valid  # and the next good frame is used again


def test_bad_first_frame_says_no_pose_yet(mug_model, grasp):
    case, robot = grasp
    values = case.taxel_values.copy()
    values[0] = np.nan
    _, _, results = run(mug_model, robot, case, [case.X_WO_true], taxel_values=values)
    assert not results[0].pose_valid
    assert any("taxel_values" in p for p in results[0].problems)


def test_wrong_sized_inputs_are_rejected_by_name(mug_model, grasp):
    case, robot = grasp
    estimator = VitaZeroEstimator(mug_model, robot)
    context = estimator.CreateDefaultContext()
    with pytest.raises(RuntimeError, match="taxel_values|size"):
        estimator.GetInputPort("taxel_values").FixValue(context, np.zeros(5))
    from vitadrake.estimation.tactile_sensor import active_taxels
    bad = active_taxels(robot, np.zeros(5), np.zeros(robot.num_positions()))
    assert not bad.valid and "expected 30" in bad.problems[0]
    bad = active_taxels(robot, np.zeros(30), np.zeros(robot.num_positions() + 2))
    assert not bad.valid and "robot_positions" in bad.problems[0]

"""The VitaZeroEstimator Diagram end to end, on a constructed grasp written as a rigid robot."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from vitadrake.backbones.contract import BackboneStatus
from vitadrake.estimation.estimator import EstimatorParams, VitaZeroEstimator
from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.pose_source import PoseSource
from vitadrake.estimation.refinement import RefinerParams, touch_determination
from vitadrake.eval.cases import CASE_TACTILE, make_grasp_case, perturb_pose, write_case_robot
from vitadrake.geometry.pose import pose_error
from vitadrake.geometry.robot_model import RobotModel, RobotSpec

PERIOD = 0.1


@pytest.fixture(scope="module")
def grasp(mug_model, tmp_path_factory):
    case = make_grasp_case(mug_model, seed=3)
    robot = RobotModel([RobotSpec(hand=write_case_robot(case, tmp_path_factory.mktemp("case_robot")))])
    return case, robot


# The cases' readings are made at their contacts (no skin spreading them): every taxel over its threshold
# is a contact (CASE_TACTILE).
def run(mug_model, robot, case, poses, params=EstimatorParams(period_s=PERIOD, tactile=CASE_TACTILE), taxel_values=None,
        states=None):
    """Feed one visual pose per frame (and, given ``states``, one backbone status state per frame on
    ``visual_status``); return the latched FrameResult of every frame."""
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
        if states is not None:
            # The frame at k * PERIOD reads the status fixed before it.
            estimator.GetInputPort("visual_status").FixValue(est_context, BackboneStatus(states[k], label="test"))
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
        assert r.feasibility.feasible and not r.refined and r.pose_source == "vision"
        np.testing.assert_array_equal(r.X_WO_refined.GetAsMatrix4(), case.X_WO_true.GetAsMatrix4())
    assert not estimator.GetOutputPort("reseed_pose").Eval(ctx).valid


def test_infeasible_pose_is_refined_and_reseeds(mug_model, grasp):
    case, robot = grasp
    X_off = perturb_pose(case.X_WO_true, np.random.default_rng(3), 0.008, np.radians(3), mug_model.center_O)
    # Tight thresholds make an 8 mm offset infeasible (the paper's 5 cm contact threshold would not).
    params = EstimatorParams(period_s=PERIOD, tactile=CASE_TACTILE, feasibility=FeasibilityParams(contact_threshold_m=0.003))
    estimator, ctx, results = run(mug_model, robot, case, [X_off], params)
    r = results[0]
    assert not r.feasibility.contact_ok and r.refined and r.pose_source == "repaired_by_touch"
    assert r.feasibility_refined.contact_ok
    assert pose_error(r.X_WO_refined, case.X_WO_true)[0] < pose_error(X_off, case.X_WO_true)[0]
    assert set(r.timings_ms) >= {"tactile", "feasibility", "refinement"}
    # By default a repair is output but does not reseed the tracker (RefinerParams.reseed_repairs); with
    # reseeding on, a repair of 8 mm is still within the visual estimate's noise (reseed_min_sigma:
    # one standard deviation, 1 cm), which reseeding would fold into the tracker's drift.
    assert not r.reseed and not estimator.GetOutputPort("reseed_pose").Eval(ctx).valid
    params.refiner = RefinerParams(reseed_repairs=True)
    estimator, ctx, results = run(mug_model, robot, case, [X_off], params)
    assert results[0].refinement.visual_sigmas < 1.0 and not results[0].reseed
    params.refiner = RefinerParams(reseed_repairs=True, reseed_min_sigma=0.0)
    estimator, ctx, results = run(mug_model, robot, case, [X_off], params)
    reseed = estimator.GetOutputPort("reseed_pose").Eval(ctx)
    assert reseed.valid and np.allclose(reseed.X_WO.GetAsMatrix4(), results[0].X_WO_refined.GetAsMatrix4())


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
    assert not bad.feasibility.valid and bad.pose_valid and bad.pose_source == "last_good_pose"
    assert any("X_WO_visual" in p for p in bad.problems)
    np.testing.assert_array_equal(bad.X_WO_refined.GetAsMatrix4(), case.X_WO_true.GetAsMatrix4())
    assert results[2].feasibility.valid  # and the next good frame is used again


def test_bad_first_frame_says_no_pose_yet(mug_model, grasp):
    case, robot = grasp
    values = case.taxel_values.copy()
    values[0] = np.nan
    _, _, results = run(mug_model, robot, case, [case.X_WO_true], taxel_values=values)
    assert not results[0].pose_valid and results[0].pose_source == "none"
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


def test_a_lost_backbone_pose_is_ignored_and_the_pose_held_by_touch(mug_model, grasp):
    case, robot = grasp
    # The backbone tracks on the first frame, then says it has lost the object and freezes 3 cm off:
    # within the 5 cm contact threshold, so a tracking backbone's pose would pass as feasible.
    X_frozen = perturb_pose(case.X_WO_true, np.random.default_rng(5), 0.03, np.radians(4), mug_model.center_O)
    _, _, results = run(mug_model, robot, case, [case.X_WO_true, X_frozen, X_frozen, case.X_WO_true],
                                  states=["tracking", "lost", "lost", "tracking"])
    assert results[0].pose_source == "vision"
    for r in results[1:3]:
        assert r.pose_source == "held_by_touch" and r.refined and r.pose_valid
        assert r.refinement.chosen_start.startswith("held")
        assert pose_error(r.X_WO_refined, case.X_WO_true)[0] < 0.002
    # Refined, so the held pose reseeds the backbone; vision is trusted again once it tracks.
    assert results[3].pose_source == "vision"
    # Without the status input the frozen pose would have been taken as vision.
    _, _, unaware = run(mug_model, robot, case, [case.X_WO_true, X_frozen])
    assert unaware[1].pose_source == "vision" and pose_error(unaware[1].X_WO_refined, case.X_WO_true)[0] > 0.02


def test_lost_without_touch_holds_the_last_good_pose(mug_model, grasp):
    case, robot = grasp
    X_frozen = perturb_pose(case.X_WO_true, np.random.default_rng(5), 0.03, np.radians(4), mug_model.center_O)
    values = np.zeros_like(case.taxel_values)        # nothing touches
    _, _, results = run(mug_model, robot, case, [case.X_WO_true, X_frozen], taxel_values=values,
                        states=["tracking", "lost"])
    assert results[1].pose_source == "last_good_pose" and not results[1].refined
    np.testing.assert_array_equal(results[1].X_WO_refined.GetAsMatrix4(), case.X_WO_true.GetAsMatrix4())
    assert any("lost" in p for p in results[1].problems)


def test_each_frame_says_how_well_touch_determines_the_pose(mug_model, grasp):
    case, robot = grasp
    _, _, results = run(mug_model, robot, case, [case.X_WO_true])
    # The constructed grasp spreads its contacts so that they pin all six pose parameters.
    assert results[0].constrained_directions == 6
    assert results[0].touch_singular_values.shape == (6,) and results[0].touch_singular_values[-1] >= 0.1
    _, _, untouched = run(mug_model, robot, case, [case.X_WO_true], taxel_values=np.zeros_like(case.taxel_values))
    assert untouched[0].constrained_directions == 0


def test_contacts_on_one_face_leave_three_directions_free(box_model):
    # The 6 x 4 x 10 cm box at the origin: a 3 x 3 patch of taxels on its +x face fixes the motion
    # along x and the two tilts of the face; sliding in the face and turning about x stay free.
    y, z = np.meshgrid([-0.012, 0.0, 0.012], [-0.03, 0.0, 0.03])
    face = np.stack([np.full(9, 0.03), y.ravel(), z.ravel()], axis=1)
    count, sigma = touch_determination(box_model, RigidTransform(), face)
    assert count == 3 and sigma[3] < 1e-6
    # A pinch across opposite faces plus one finger on a third face still slides along z; a pad on the
    # top pins that too.
    opposite = face * [-1, 1, 1]
    side = np.array([[0.01, 0.02, 0.0], [-0.01, 0.02, 0.02], [0.0, 0.02, -0.02]])
    top = np.array([[0.01, 0.0, 0.05], [-0.01, 0.01, 0.05], [0.0, -0.01, 0.05]])
    assert touch_determination(box_model, RigidTransform(), np.concatenate([face, opposite, side]))[0] == 5
    assert touch_determination(box_model, RigidTransform(), np.concatenate([face, opposite, side, top]))[0] == 6


def test_touch_carries_a_vision_pose_over_its_frame_of_latency():
    from vitadrake.estimation.tactile_refiner import carried_pose
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory

    # Taxels spread over a hand that moves 5 mm along x a frame.
    p0 = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.03]])
    step = np.array([0.005, 0.0, 0.0])
    idx = np.arange(4)
    now = ActiveTaxels(indices=idx, p_WS=p0 + 2 * step, n_WS=np.zeros((4, 3)))
    X = RigidTransform([0.3, 0.0, 0.1])
    memory = FrameMemory(has_pose=True, X_WO=X, taxel_indices=idx, p_WS=p0 + step, previous_taxel_indices=idx,
                         previous_p_WS=p0, pose_source="vision", pose_behind=True)
    # A vision pose not carried to its frame is the backbone's of the frame before the last: carried
    # over both frames' motion.
    np.testing.assert_allclose(carried_pose(memory, now).translation(), X.translation() + 2 * step, atol=1e-9)
    # A vision pose the hand carried to its frame (visual_latency.py) is current: one frame's motion.
    memory.pose_behind = False
    np.testing.assert_allclose(carried_pose(memory, now).translation(), X.translation() + step, atol=1e-9)
    # So is a pose touch already holds.
    memory.pose_source = "held_by_touch"
    np.testing.assert_allclose(carried_pose(memory, now).translation(), X.translation() + step, atol=1e-9)
    # A hand that turns carries the pose round with it.
    turn = RigidTransform(RollPitchYaw(0, 0, 0.1), [0, 0, 0])
    turned = ActiveTaxels(indices=idx, p_WS=(turn @ (p0 + step).T).T, n_WS=np.zeros((4, 3)))
    np.testing.assert_allclose(carried_pose(memory, turned).GetAsMatrix4(), (turn @ X).GetAsMatrix4(), atol=1e-9)


def _palm(translation, yaw=0.0):
    return RigidTransform(RollPitchYaw(0, 0, yaw), translation).GetAsMatrix4()


def test_a_held_pose_moves_with_the_palm_not_with_the_closing_fingers():
    """A grasp closing on an object that stands still: the fingertips' taxels move 3 mm towards it,
    the palm does not, so the held pose stays; carried by the taxels' own motion it would walk off
    with them. When the palm moves and turns, the pose goes round with it."""
    from vitadrake.estimation.tactile_refiner import carried_pose
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory

    p0 = np.array([[0.03, 0.0, 0.0], [-0.03, 0.0, 0.0], [0.0, 0.03, 0.01], [0.0, -0.03, 0.02]])
    closed = p0 * 0.9 + [0.0, 0.0, 0.003]   # every fingertip closer to the centre, and sliding up 3 mm
    idx, hands = np.arange(4), np.zeros(4, dtype=int)
    X = RigidTransform([0.3, 0.0, 0.1])
    palm = np.stack([_palm([0.2, 0.0, 0.2])])
    memory = FrameMemory(has_pose=True, X_WO=X, taxel_indices=idx, p_WS=p0, X_WH=palm, pose_source="held_by_touch")
    now = ActiveTaxels(indices=idx, p_WS=closed, n_WS=np.zeros((4, 3)), hands=hands, X_WH=palm)
    np.testing.assert_allclose(carried_pose(memory, now).GetAsMatrix4(), X.GetAsMatrix4(), atol=1e-12)
    # Carried by the taxels' own motion (carry_by="taxels", the paper's), it walks off with them.
    assert np.linalg.norm(carried_pose(memory, now, "taxels").translation() - X.translation()) > 0.002
    # The palm lifts 2 cm and turns 0.2 rad: the pose is carried by exactly that motion.
    lifted = np.stack([_palm([0.2, 0.0, 0.22], yaw=0.2)])
    motion = RigidTransform(lifted[0] @ np.linalg.inv(palm[0]))
    now = ActiveTaxels(indices=idx, p_WS=closed, n_WS=np.zeros((4, 3)), hands=hands, X_WH=lifted)
    np.testing.assert_allclose(carried_pose(memory, now).GetAsMatrix4(), (motion @ X).GetAsMatrix4(), atol=1e-12)
    # Nothing touching in both frames: nothing shows the object is held.
    alone = ActiveTaxels(indices=np.array([7]), p_WS=p0[:1], n_WS=np.zeros((1, 3)), hands=hands[:1], X_WH=lifted)
    assert carried_pose(memory, alone) is None


def test_a_pose_held_by_two_hands_moves_with_the_hand_most_of_its_taxels_are_on():
    from vitadrake.estimation.tactile_refiner import carried_pose
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory

    p = np.array([[0.03, 0.0, 0.0], [-0.03, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, -0.03, 0.0]])
    idx, hands = np.array([0, 1, 2, 40]), np.array([0, 0, 0, 1])   # three on the taker, one on the giver
    X = RigidTransform([0.3, 0.0, 0.1])
    before = np.stack([_palm([0.2, 0.0, 0.2]), _palm([0.4, 0.0, 0.2])])
    after = np.stack([_palm([0.2, 0.05, 0.2]), _palm([0.45, 0.0, 0.2])])   # the taker moves 5 cm in y
    memory = FrameMemory(has_pose=True, X_WO=X, taxel_indices=idx, p_WS=p, X_WH=before, pose_source="held_by_touch")
    now = ActiveTaxels(indices=idx, p_WS=p, n_WS=np.zeros((4, 3)), hands=hands, X_WH=after)
    np.testing.assert_allclose(carried_pose(memory, now).translation(), X.translation() + [0.0, 0.05, 0.0],
                               atol=1e-12)


def test_frame_memory_remembers_the_palms_of_this_frame_and_the_last(box_model):
    from vitadrake.estimation.frame_memory import remember
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory, FrameResult

    palms = [np.stack([_palm([0.0, 0.0, 0.01 * k])]) for k in range(3)]
    memory = FrameMemory()
    for X_WH in palms:
        taxels = ActiveTaxels(indices=np.array([0]), p_WS=np.array([[0.03, 0.0, 0.0]]), n_WS=np.zeros((1, 3)),
                              hands=np.array([0]), X_WH=X_WH)
        memory = remember(box_model, FrameResult(pose_valid=True, active_taxels=taxels), memory)
    np.testing.assert_array_equal(memory.X_WH, palms[2])
    np.testing.assert_array_equal(memory.previous_X_WH, palms[1])

"""The visual pose's and the reseed's frame of latency, made up by the hand that holds the object."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from vitadrake.estimation.feasibility import FeasibilityReport
from vitadrake.estimation.frame_memory import remember
from vitadrake.estimation.pose_selector import select_pose
from vitadrake.estimation.tactile_refiner import Refinement
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, FrameResult
from vitadrake.estimation.visual_latency import VisualLatency, palm_motion, reseed_pose_ahead, visual_pose_now

# Two hands; the object is held by hand 1, whose palm moves 8 mm along x and turns 0.05 rad about z a frame.
STEP = RigidTransform(RollPitchYaw(0, 0, 0.05), [0.008, 0.0, 0.0])
IDX = np.array([3, 4, 7])


def palms(k: int) -> np.ndarray:
    still = RigidTransform([0.0, 0.5, 0.2]).GetAsMatrix4()
    moving = RigidTransform([0.2, -0.3, 0.3]).GetAsMatrix4()
    for _ in range(k):
        moving = STEP.GetAsMatrix4() @ moving
    return np.stack([still, moving])


def taxels(k: int, indices=IDX, hand: int = 1) -> ActiveTaxels:
    return ActiveTaxels(indices=np.asarray(indices), p_WS=np.zeros((len(indices), 3)), n_WS=np.zeros((len(indices), 3)),
                        hands=np.full(len(indices), hand), X_WH=palms(k))


def held_pose(k: int) -> RigidTransform:
    """The object's true pose at frame k: fixed in the moving palm."""
    return RigidTransform(palms(k)[1]) @ RigidTransform(RollPitchYaw(0.3, 0.1, -0.2), [0.01, 0.02, 0.06])


def latched(k: int, X_WO: RigidTransform, indices=IDX, X_WO_backbone=None) -> FrameMemory:
    """The memory after frame k, whose taxels were latched then and the frame before, and whose
    backbone pose was that of frame k - 1's image (the object moving with the palm, by default)."""
    return FrameMemory(has_pose=True, X_WO=X_WO, frame=k, taxel_indices=np.asarray(indices), hands=np.ones(len(indices), int),
                       X_WH=palms(k), taxels_frame=k, previous_taxel_indices=np.asarray(indices),
                       previous_X_WH=palms(k - 1), previous_taxels_frame=k - 1,
                       X_WO_backbone=held_pose(k - 1) if X_WO_backbone is None else X_WO_backbone)


def test_the_visual_pose_of_the_last_frames_image_is_carried_to_this_frame_by_the_holding_palm():
    X_then, X_now = held_pose(4), held_pose(5)
    now = visual_pose_now(X_then, taxels(5), latched(4, RigidTransform()))
    assert now.carried
    np.testing.assert_allclose(now.X_WO.GetAsMatrix4(), X_now.GetAsMatrix4(), atol=1e-12)
    # Held by the other hand, which stands still: carried by its (zero) motion, so the pose stays.
    other = visual_pose_now(X_then, taxels(5, hand=0), latched(4, RigidTransform()))
    assert other.carried and other.X_WO.IsNearlyEqualTo(X_then, 1e-12)


def test_a_palm_that_moves_while_vision_sees_the_object_stand_still_does_not_carry_it():
    # The lift-off: the palm rises a frame before the grip takes the object along; vision saw the object
    # stay where it was, so the palm's motion is not the object's yet.
    X_still = held_pose(3)
    memory = latched(4, RigidTransform(), X_WO_backbone=X_still)
    now = visual_pose_now(X_still, taxels(5), memory)
    assert not now.carried and now.X_WO.IsExactlyEqualTo(X_still)
    # Nor without the last frame's backbone pose to compare with (it had none yet).
    memory.X_WO_backbone = RigidTransform([np.nan, np.nan, np.nan])
    assert not visual_pose_now(held_pose(4), taxels(5), memory).carried


@pytest.mark.parametrize("case", ["no common taxel", "no taxel now", "last frame's taxels are older",
                                  "invalid pose", "invalid taxels"])
def test_the_visual_pose_is_left_as_it_came_where_nothing_shows_a_hand_holds_the_object(case):
    X_then = held_pose(4)
    now_taxels, memory = taxels(5), latched(4, RigidTransform())
    if case == "no common taxel":
        now_taxels = taxels(5, indices=[10, 11])
    elif case == "no taxel now":
        now_taxels = taxels(5, indices=[])
    elif case == "last frame's taxels are older":
        memory.taxels_frame = 3    # an unusable frame kept frame 3's taxels and palms
    elif case == "invalid pose":
        X_then = RigidTransform([np.nan, np.nan, np.nan])   # the backbone has no pose yet
    elif case == "invalid taxels":
        now_taxels.valid = False
    result = visual_pose_now(X_then, now_taxels, memory)
    assert not result.carried
    assert result.X_WO is X_then or np.array_equal(result.X_WO.GetAsMatrix4(), X_then.GetAsMatrix4(), equal_nan=True)


def test_palm_motion_takes_the_hand_most_common_taxels_are_on():
    now = ActiveTaxels(indices=np.array([1, 2, 3]), hands=np.array([0, 1, 1]), X_WH=palms(2))
    motion = palm_motion(palms(1), np.array([1, 2, 3]), now.X_WH, now.indices, now.hands)
    np.testing.assert_allclose(motion, STEP.GetAsMatrix4(), atol=1e-12)
    assert palm_motion(palms(1)[:1], np.array([1]), now.X_WH, now.indices, now.hands) is None   # palms differ


def test_the_reseed_is_carried_a_frame_ahead_while_the_hand_moves_it():
    # The backbone takes the reseed on its next frame as the object's pose then.
    memory = latched(5, held_pose(5))
    np.testing.assert_allclose(reseed_pose_ahead(memory).GetAsMatrix4(), held_pose(6).GetAsMatrix4(), atol=1e-12)
    # Not touched in the frame before: no motion to carry it by.
    memory.previous_taxels_frame = 3
    assert reseed_pose_ahead(memory).IsExactlyEqualTo(held_pose(5))
    memory = latched(5, held_pose(5))
    memory.previous_taxel_indices = np.array([20])
    assert reseed_pose_ahead(memory).IsExactlyEqualTo(held_pose(5))


def test_a_vision_output_is_the_carried_pose_and_the_result_keeps_the_backbones_beside_it():
    X_then, X_now = held_pose(4), held_pose(5)
    feasible = FeasibilityReport(valid=True, feasible=True)
    memory = latched(4, held_pose(4))
    now = visual_pose_now(X_then, taxels(5), memory)
    result = select_pose(X_then, feasible, Refinement(), taxels(5), memory, visual_now=now)
    assert result.pose_source == "vision" and result.visual_carried
    np.testing.assert_allclose(result.X_WO_refined.GetAsMatrix4(), X_now.GetAsMatrix4(), atol=1e-12)
    np.testing.assert_allclose(result.X_WO_visual.GetAsMatrix4(), X_then.GetAsMatrix4(), atol=0)
    # Remembered as current: a hold on the next frame carries it over one frame, not two.
    assert not remember_model_free(result, memory).pose_behind
    # Without the carry the output is the backbone's pose, remembered as a frame behind.
    plain = select_pose(X_then, feasible, Refinement(), taxels(5), memory)
    assert not plain.visual_carried and plain.X_WO_refined.IsExactlyEqualTo(X_then)
    assert remember_model_free(plain, memory).pose_behind


def remember_model_free(result: FrameResult, memory: FrameMemory) -> FrameMemory:
    class NoModel:   # remember() asks the model only for the contact patch
        @staticmethod
        def closest_surface_points(p):
            return np.asarray(p)
    return remember(NoModel(), result, memory)


def test_the_system_passes_the_pose_through_when_the_carry_is_off():
    X_then = held_pose(4)
    for enabled, expected in ((True, held_pose(5)), (False, X_then)):
        system = VisualLatency(enabled)
        context = system.CreateDefaultContext()
        system.GetInputPort("X_WO_visual").FixValue(context, X_then)
        system.GetInputPort("active_taxels").FixValue(context, taxels(5))
        system.GetInputPort("memory").FixValue(context, latched(4, RigidTransform()))
        out = system.GetOutputPort("visual_pose_now").Eval(context)
        assert out.carried is enabled
        np.testing.assert_allclose(system.GetOutputPort("X_WO").Eval(context).GetAsMatrix4(), expected.GetAsMatrix4(),
                                   atol=1e-12)


def test_frame_memory_publishes_the_reseed_a_frame_ahead_unless_told_not_to():
    from vitadrake.estimation.frame_memory import FrameMemorySystem

    memory = latched(5, held_pose(5))
    memory.refined = True
    for ahead, expected in ((True, held_pose(6)), (False, held_pose(5))):
        system = FrameMemorySystem(None, 0.1, reseed_ahead=ahead)
        context = system.CreateDefaultContext()
        context.get_mutable_abstract_state(0).set_value(memory)   # the memory, the first abstract state
        reseed = system.GetOutputPort("reseed_pose").Eval(context)
        assert reseed.valid
        np.testing.assert_allclose(reseed.X_WO.GetAsMatrix4(), expected.GetAsMatrix4(), atol=1e-12)

"""The test-time optimization on constructed grasps with known ground truth (vitadrake.eval.cases)."""

import dataclasses

import numpy as np
import pytest
from pydrake.math import RigidTransform

from vitadrake.estimation.feasibility import FeasibilityParams, check_feasibility
from vitadrake.estimation.refinement import RefinerParams, refine_pose
from vitadrake.eval.bench import robustness
from vitadrake.eval.cases import make_grasp_case, perturb_pose
from vitadrake.geometry.pose import apply_delta, pose_error, transform_points


# The constructed grasps' taxels are point sensors: each active taxel lies on the surface at the
# contact. The solver's precision on them is measured with the point sensing model (no patches, no
# penetration tolerance); the shipped default reads a taxel as touching anywhere on its patch, which
# cannot place a pose to 2 mm (tests of that model are at the end of this file).
POINT = RefinerParams(taxel_patch_radius_m=0.0, penetration_tolerance_m=0.0)


@pytest.fixture(scope="module")
def mug_case(mug_model):
    return make_grasp_case(mug_model, seed=3)


def _active(case):
    a = case.active_indices
    return case.p_WS[a], case.n_WS[a], a


def _exact_taxel_distances(model, X_WO, p_WS):
    return np.abs(model.exact_signed_distance(transform_points(X_WO.inverse(), p_WS))[0])


def test_case_ground_truth_is_physical(mug_model, mug_case):
    p_WS, _, _ = _active(mug_case)
    assert 3 <= len(p_WS) <= 12
    assert _exact_taxel_distances(mug_model, mug_case.X_WO_true, p_WS).max() < 0.0015
    phi, _ = mug_model.signed_distance(transform_points(mug_case.X_WO_true.inverse(), mug_case.p_WR))
    assert phi.min() > -0.0006  # no finger passes into the object at the truth


def _penetrating_pose(model, case):
    """The truth shifted against a pad (n_WS points from the pad into the object) by 3-8 mm: of those,
    the shift that drives the fingers deepest into the mug wall."""
    p_WS, n_WS, a = _active(case)
    shifts = [RigidTransform(case.X_WO_true.rotation(), case.X_WO_true.translation() - d * n)
              for n in n_WS for d in (0.003, 0.005, 0.008)]
    return max(shifts, key=lambda X: check_feasibility(model, X, p_WS, a, case.p_WR).penetration_ratio)


def test_penetrating_pose_is_repaired(mug_model, mug_case):
    p_WS, n_WS, a = _active(mug_case)
    X_bad = _penetrating_pose(mug_model, mug_case)
    before = check_feasibility(mug_model, X_bad, p_WS, a, mug_case.p_WR)
    assert not before.penetration_ok, before.summary()
    result = refine_pose(mug_model, X_bad, p_WS, n_WS, mug_case.p_WR)
    after = check_feasibility(mug_model, result.X_WO, p_WS, a, mug_case.p_WR)
    assert after.penetration_ratio < FeasibilityParams().penetration_threshold
    assert pose_error(result.X_WO, mug_case.X_WO_true)[0] < pose_error(X_bad, mug_case.X_WO_true)[0]
    assert result.exact_penetration_max_m < 0.002


@pytest.mark.parametrize("model,bound", [("point", 0.002), ("patch", 0.0025)])
def test_offset_pose_is_pulled_into_contact(mug_model, mug_case, model, bound):
    """The point model puts every taxel centre on the surface; the patch model (the default) only
    its patch, to its contact tolerance, so a centre may stay a little farther off (2.03 mm here)."""
    params = POINT if model == "point" else RefinerParams()
    p_WS, n_WS, _ = _active(mug_case)
    # n_WS points from the pad into the object: moving the object 6 mm along it opens a gap under that
    # pad; a small rotation on top moves the other contacts too.
    X_off = perturb_pose(RigidTransform(mug_case.X_WO_true.rotation(), mug_case.X_WO_true.translation() + 0.006 * n_WS[0]),
                         np.random.default_rng(3), 0.0, np.radians(2), mug_model.center_O)
    assert _exact_taxel_distances(mug_model, X_off, p_WS).max() > 0.004
    result = refine_pose(mug_model, X_off, p_WS, n_WS, mug_case.p_WR, params)
    assert _exact_taxel_distances(mug_model, result.X_WO, p_WS).max() < bound
    assert result.exact_contact_max_m < bound
    assert result.energy_final < result.energy_initial


def test_true_pose_is_a_rest_state(mug_model, mug_case):
    p_WS, n_WS, _ = _active(mug_case)
    result = refine_pose(mug_model, mug_case.X_WO_true, p_WS, n_WS, mug_case.p_WR)
    dt, angle = pose_error(result.X_WO, mug_case.X_WO_true)
    assert dt < 0.0015 and angle < np.radians(1.5)


def test_robustness_of_the_converged_solve(mug_model):
    """200 seeded starts, 1 cm and 5 degrees around the truth of a mug grasped by five fingers:
    at least 90% land within 2 mm and 2 degrees."""
    report = robustness(mug_model, POINT, starts=200)
    assert report["success_rate"] >= 0.90, report


def test_a_single_local_solve_is_not_enough(mug_model):
    """The multi-start is what buys the robustness above: one start and no screening lands far less often."""
    single = robustness(mug_model, dataclasses.replace(POINT, num_starts=1, coarse_iterations=0, screen_iterations=0),
                        starts=60)
    multi = robustness(mug_model, POINT, starts=60)
    assert single["success_rate"] < multi["success_rate"]


def test_paper_preset_moves_at_most_about_a_centimetre(mug_model):
    """Ten Adam steps of 1e-3 cannot close a 3 cm gap; the converged solve mostly does. Over several
    constructed grasps and directions, not one: which grasp a seed makes depends on the mug's surface
    samples, and so on the mesh libraries' versions. (Measured with the lock: 26 of 36 such gaps closed
    to 0.2 mm, the rest left 7-48 mm off, nearly all along one axis: a 3 cm start is beyond what the
    converged solve reliably repairs.)"""
    params = RefinerParams.paper()
    closed, cases = 0, 0
    for seed in range(6):
        case = make_grasp_case(mug_model, seed=seed)
        p_WS, n_WS, _ = _active(case)
        for gap in np.eye(3) * 0.03:
            X_far = apply_delta(case.X_WO_true, np.concatenate([np.zeros(3), gap]))
            result = refine_pose(mug_model, X_far, p_WS, n_WS, case.p_WR, params)
            moved = np.linalg.norm(result.X_WO.translation() - X_far.translation())
            assert 0 < moved <= params.adam_iterations * params.adam_learning_rate * np.sqrt(3) + 1e-9
            assert result.iterations == 10 and result.solver == "adam"
            assert pose_error(result.X_WO, case.X_WO_true)[0] > 0.003
            converged = refine_pose(mug_model, X_far, p_WS, n_WS, case.p_WR, POINT)
            closed += pose_error(converged.X_WO, case.X_WO_true)[0] < 0.003
            cases += 1
    assert closed >= cases / 2, f"the converged solve closed {closed} of {cases} 3 cm gaps"


def test_icp_baseline_reduces_taxel_distance(mug_model, mug_case):
    p_WS, n_WS, _ = _active(mug_case)
    X_off = perturb_pose(mug_case.X_WO_true, np.random.default_rng(5), 0.004, np.radians(2))
    result = refine_pose(mug_model, X_off, p_WS, n_WS, mug_case.p_WR, RefinerParams.icp())
    assert result.method == "icp"
    assert _exact_taxel_distances(mug_model, result.X_WO, p_WS).mean() < \
        _exact_taxel_distances(mug_model, X_off, p_WS).mean()


def test_terms_can_be_switched_off(mug_model, mug_case):
    p_WS, n_WS, a = _active(mug_case)
    X_off = perturb_pose(mug_case.X_WO_true, np.random.default_rng(3), 0.008, np.radians(3))
    no_attraction = refine_pose(mug_model, X_off, p_WS, n_WS, mug_case.p_WR, RefinerParams(attraction=False))
    # Without attraction nothing pulls the taxels onto the surface.
    assert _exact_taxel_distances(mug_model, no_attraction.X_WO, p_WS).max() > 0.002
    X_bad = _penetrating_pose(mug_model, mug_case)
    no_repulsion = refine_pose(mug_model, X_bad, p_WS, n_WS, mug_case.p_WR,
                               RefinerParams(repulsion=False, attraction=False))
    # With neither spring the regularizer keeps the start.
    assert pose_error(no_repulsion.X_WO, X_bad)[0] < 1e-6


def test_motion_initialization_is_used(mug_model, mug_case):
    p_WS, n_WS, _ = _active(mug_case)
    # The visual pose is lost (half a turn off and 8 cm away) while the hand holds the object where
    # the motion of the taxels says: the motion start finds it; without it the refiner cannot.
    X_lost = perturb_pose(mug_case.X_WO_true, np.random.default_rng(7), 0.08, np.pi, mug_model.center_O)
    result = refine_pose(mug_model, X_lost, p_WS, n_WS, mug_case.p_WR, extra_starts=[mug_case.X_WO_true])
    assert result.chosen_start.startswith("motion")
    # Within 3 mm: the rest state of this grasp's energy is itself about a millimetre from the truth.
    assert pose_error(result.X_WO, mug_case.X_WO_true)[0] < 0.003
    without = refine_pose(mug_model, X_lost, p_WS, n_WS, mug_case.p_WR, RefinerParams(motion_initialization=False),
                          extra_starts=[mug_case.X_WO_true])
    assert not without.chosen_start.startswith("motion")
    assert pose_error(without.X_WO, mug_case.X_WO_true)[0] > 0.005


@pytest.mark.parametrize("field,value", [("method", "lbfgs"), ("solver", "snopt"), ("contact_scale_m", 0.0),
                                         ("num_starts", 0)])
def test_bad_parameters_are_named(field, value):
    with pytest.raises(ValueError, match=field.split("_")[0]):
        RefinerParams(**{field: value}).validate()


# --- The patch sensing model (the default): contacts at a pad's edge, rejection, least motion --------

def _pad(center, normal_in, radius=0.009, spacing=0.0025):
    """Points of a flat round pad (robot points) centred at ``center`` whose taxel normal (pointing
    into the object) is ``normal_in``."""
    n = np.asarray(normal_in, float) / np.linalg.norm(normal_in)
    e1 = np.cross(n, [0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    g = np.arange(-radius, radius + 1e-9, spacing)
    u, v = [a.reshape(-1) for a in np.meshgrid(g, g)]
    keep = u**2 + v**2 <= radius**2 + 1e-12
    return center + u[keep, None] * e1 + v[keep, None] * e2, n


def _edge_grasp(box_model, tilt=np.radians(20), radius=0.009):
    """The box at the identity, pinched on its +-x faces by pads tilted by ``tilt`` about z (each
    touching the face only at its rim, its taxel centre radius * sin(tilt) off the face) and resting
    flat on its +y face: taxel centres (N, 3), normals (N, 3), robot points."""
    lo, hi = box_model.mesh.bounds
    off = radius * np.sin(tilt)
    pads = [_pad(np.array([hi[0] + off, 0.0, 0.01]), [-np.cos(tilt), np.sin(tilt), 0.0], radius),
            _pad(np.array([lo[0] - off, 0.0, 0.01]), [np.cos(tilt), -np.sin(tilt), 0.0], radius),
            _pad(np.array([0.0, hi[1], 0.01]), [0.0, -1.0, 0.0], radius)]
    centres = np.array([[hi[0] + off, 0.0, 0.01], [lo[0] - off, 0.0, 0.01], [0.0, hi[1], 0.01]])
    return centres, np.array([n for _, n in pads]), np.concatenate([p for p, _ in pads])


def test_pad_edge_contacts_leave_the_true_pose_in_place(box_model):
    """A pad touching a face at its rim leaves its taxel centre 3 mm off the face. The point model
    (every centre onto the surface) turns the true pose by degrees; the patch model leaves it
    within 0.3 mm (measured: the point model moved it 2-3 mm at the surface)."""
    p_WS, n_WS, p_WR = _edge_grasp(box_model)
    X_true = RigidTransform()
    phi, _ = box_model.signed_distance(p_WS)
    assert phi[:2].min() > 0.002   # the tilted pads: their taxel centres are off the surface at the truth
    new = refine_pose(box_model, X_true, p_WS, n_WS, p_WR)
    dt, angle = pose_error(new.X_WO, X_true)
    assert dt < 0.0003 and angle * box_model.radius < 0.0003, (dt, np.degrees(angle))
    old = refine_pose(box_model, X_true, p_WS, n_WS, p_WR, POINT)
    dt_old, angle_old = pose_error(old.X_WO, X_true)
    assert max(dt_old, angle_old * box_model.radius) > 0.001, (dt_old, np.degrees(angle_old))


def test_a_refinement_that_does_not_explain_the_touch_better_is_rejected(box_model):
    from vitadrake.estimation.refinement import acceptance

    p_WS, n_WS, p_WR = _edge_grasp(box_model)
    X_true = RigidTransform()
    # The point model's pose from the truth: its springs are at rest, the patches' are not better.
    moved = refine_pose(box_model, X_true, p_WS, n_WS, p_WR, POINT)
    verdict = acceptance(box_model, X_true, moved, p_WS, n_WS, p_WR)
    assert not verdict.accepted and "rejected" in verdict.notes[-1]
    # A visual pose 4 mm into the +x pad is repaired: the touch energy drops, the pose is accepted.
    X_bad = RigidTransform([0.004, 0.0, 0.0])
    repaired = acceptance(box_model, X_bad, refine_pose(box_model, X_bad, p_WS, n_WS, p_WR), p_WS, n_WS, p_WR)
    assert repaired.accepted and repaired.touch_energy_refined < repaired.touch_energy_visual - 1.0
    assert pose_error(repaired.X_WO, X_true)[0] < pose_error(X_bad, X_true)[0]
    # Far outside the visual estimate's uncertainty (3 sigma: 3 cm), a pose is rejected however well it fits.
    far = dataclasses.replace(repaired, X_WO=RigidTransform([0.0, 0.0, 0.05]), notes=[])
    assert not acceptance(box_model, X_true, far, p_WS, n_WS, p_WR).accepted


def test_touch_on_one_face_moves_the_pose_only_along_its_normal(box_model):
    """One flat pad on the +x face determines the motion along x (and the tilts), not the slide
    along y and z nor the turn about x: a visual pose 4 mm into the pad is pushed out along x and
    kept where vision put it in the rest (least motion)."""
    lo, hi = box_model.mesh.bounds
    p_WR, n = _pad(np.array([hi[0], 0.0, 0.01]), [-1.0, 0.0, 0.0])
    p_WS, n_WS = np.array([[hi[0], 0.0, 0.01]]), n[None]
    X_visual = RigidTransform([0.004, 0.0015, -0.002])   # 4 mm into the pad, off in y and z as vision may be
    result = refine_pose(box_model, X_visual, p_WS, n_WS, p_WR)
    motion = result.X_WO.translation() - X_visual.translation()
    assert 0.001 < -motion[0] < 0.0045, motion           # out of the pad, by no more than needed
    assert np.all(np.abs(motion[1:]) < 0.0003), motion   # the free slide is left to vision
    rotation = result.X_WO.rotation().multiply(X_visual.rotation().inverse()).ToAngleAxis()
    assert rotation.angle() * box_model.radius < 0.0005


def test_a_rejected_refinement_keeps_the_visual_pose_and_does_not_reseed(box_model):
    from vitadrake.estimation.feasibility import FeasibilityReport
    from vitadrake.estimation.pose_selector import select_pose
    from vitadrake.estimation.tactile_refiner import Refinement
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory

    X_visual = RigidTransform([0.3, 0.0, 0.1])
    rejected = refine_pose(box_model, X_visual, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    rejected.X_WO, rejected.accepted = RigidTransform([0.3, 0.01, 0.1]), False
    rejected.notes.append("refined pose rejected, the visual pose kept: ...")
    report = FeasibilityReport(feasible=False, penetration_ok=False)
    result = select_pose(X_visual, report, Refinement(rejected), ActiveTaxels(), FrameMemory())
    assert result.pose_source == "vision" and not result.refined and result.pose_valid
    assert np.allclose(result.X_WO_refined.GetAsMatrix4(), X_visual.GetAsMatrix4())
    assert result.refinement is rejected and "rejected" in result.problems[-1]


def test_least_motion_gives_back_a_slide_touch_does_not_ask_for(box_model):
    """A solve that pushed the box out of the pad and also slid it 6 mm along the face (a direction
    one flat pad leaves free) is moved back towards the visual pose as far as the touch allows:
    half way, where the pad is within the 2 mm penetration tolerance."""
    from vitadrake.estimation.refinement import _least_motion, taxel_patches

    lo, hi = box_model.mesh.bounds
    p_WR, n = _pad(np.array([hi[0], 0.0, 0.01]), [-1.0, 0.0, 0.0])
    p_WS, n_WS = np.array([[hi[0], 0.0, 0.01]]), n[None]
    params = RefinerParams()
    X_visual = RigidTransform([0.004, 0.0, 0.0])   # 4 mm into the pad
    X_opt = RigidTransform([0.0, 0.006, 0.0])      # out of it, and slid 6 mm
    patches = taxel_patches(p_WS, p_WR, params.taxel_patch_radius_m)
    X = _least_motion(box_model, X_visual, X_opt, p_WS, n_WS, p_WR, patches, params)
    assert 0.0015 < X.translation()[0] <= 0.0021 and X.translation()[1] < 0.0035, X.translation()
    off = dataclasses.replace(params, least_motion_slack=-1.0)
    X_rest = refine_pose(box_model, X_visual, p_WS, n_WS, p_WR, off).X_WO
    assert X_rest.translation()[0] <= 0.0021   # without it the solve, too, stops at the tolerance


def test_a_repair_far_beyond_the_visual_uncertainty_is_taken_when_touch_shows_vision_failed(box_model):
    """The uncertainty bound of the acceptance holds while vision may be right; a visual pose whose
    taxels lie centimetres off the surface is not, and its repair is accepted however far it moves."""
    from vitadrake.estimation.refinement import acceptance

    p_WS, n_WS, p_WR = _edge_grasp(box_model)
    X_true = RigidTransform()
    fitted = dataclasses.replace(refine_pose(box_model, X_true, p_WS, n_WS, p_WR, POINT), X_WO=X_true, notes=[])
    X_lost = RigidTransform([0.0, 0.06, 0.0])   # 6 cm along the pads: every taxel far off the surface
    verdict = acceptance(box_model, X_lost, dataclasses.replace(fitted, notes=[]), p_WS, n_WS, p_WR)
    assert verdict.visual_sigmas > 3.0 and verdict.visual_touch_gap_m > 0.02
    assert verdict.accepted and "vision taken to have failed" in verdict.notes[-1]
    # With the rule off, the same repair is rejected for leaving the visual uncertainty.
    off = RefinerParams(vision_failed_touch_gap_m=float("inf"))
    assert not acceptance(box_model, X_lost, dataclasses.replace(fitted, notes=[]), p_WS, n_WS, p_WR, off).accepted


def test_a_repair_reseeds_the_tracker_only_when_touch_shows_vision_failed(box_model):
    """By default a repair does not reseed the backbone (RefinerParams.reseed_repairs), except where the
    touch put the visual pose beyond its uncertainty: a drifted tracker is then started from the repair."""
    from vitadrake.estimation.feasibility import FeasibilityReport
    from vitadrake.estimation.pose_selector import select_pose
    from vitadrake.estimation.tactile_refiner import Refinement
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory

    X_visual = RigidTransform([0.3, 0.0, 0.1])
    repaired = refine_pose(box_model, X_visual, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    repaired.X_WO, repaired.accepted, repaired.visual_sigmas = RigidTransform([0.3, 0.005, 0.1]), True, 2.0
    report = FeasibilityReport(feasible=False, contact_ok=False)
    for gap, reseed in ((0.004, False), (0.05, True)):
        repaired.visual_touch_gap_m = gap
        result = select_pose(X_visual, report, Refinement(repaired), ActiveTaxels(), FrameMemory())
        assert result.pose_source == "repaired_by_touch" and result.reseed == reseed, gap


def _turned_over(X: RigidTransform) -> RigidTransform:
    """``X`` turned half a turn about the box's z axis, which maps the box (and its touch) onto itself."""
    from pydrake.math import RotationMatrix

    return RigidTransform(X.rotation() @ RotationMatrix.MakeZRotation(np.pi), X.translation())


def test_a_held_poses_repair_is_taken_only_near_the_pose_carried_with_the_hand(box_model):
    """hold_by_touch's acceptance (held=True): the carried pose is the prior. A repair that fits the
    touch is taken within hold_max_sigma of it; the same fit turned half over (as well explained,
    63 deviations away) is a new error, not a repair, and is rejected."""
    from vitadrake.estimation.refinement import acceptance

    p_WS, n_WS, p_WR = _edge_grasp(box_model)
    X_carried = RigidTransform([0.004, 0.0, 0.0])   # carried 4 mm into the +x pad
    repaired = refine_pose(box_model, X_carried, p_WS, n_WS, p_WR)
    taken = acceptance(box_model, X_carried, dataclasses.replace(repaired, notes=[]), p_WS, n_WS, p_WR, held=True)
    assert taken.accepted and taken.visual_sigmas < 3.0
    over = dataclasses.replace(repaired, X_WO=_turned_over(repaired.X_WO), notes=[])
    verdict = acceptance(box_model, X_carried, over, p_WS, n_WS, p_WR, held=True)
    assert verdict.touch_energy_refined == pytest.approx(taken.touch_energy_refined, abs=0.5)
    assert not verdict.accepted and verdict.visual_sigmas > 20 and "carried pose kept" in verdict.notes[-1]
    # The bound is what rejects it.
    loose = RefinerParams(hold_max_sigma=100.0)
    over = dataclasses.replace(over, notes=[])
    assert acceptance(box_model, X_carried, over, p_WS, n_WS, p_WR, loose, held=True).accepted


def test_a_repair_where_vision_failed_is_bounded_by_the_pose_carried_with_the_hand(box_model):
    """Where the touch shows vision has failed, the repair is not taken however far it went: it must
    lie within hold_max_sigma of the last pose carried with the hand (X_prior). Measured without the
    bound: the spray nozzle's grasp was repaired to a pose turned over and 105 mm off."""
    from vitadrake.estimation.refinement import acceptance

    p_WS, n_WS, p_WR = _edge_grasp(box_model)
    X_true = RigidTransform()
    fitted = dataclasses.replace(refine_pose(box_model, X_true, p_WS, n_WS, p_WR, POINT), X_WO=X_true, notes=[])
    X_lost = RigidTransform([0.0, 0.06, 0.0])
    near = acceptance(box_model, X_lost, dataclasses.replace(fitted, notes=[]), p_WS, n_WS, p_WR,
                      X_prior=RigidTransform([0.002, 0.0, 0.0]))
    assert near.accepted and near.prior_sigmas < 1.0 and "last pose carried with the hand" in near.notes[-1]
    far = acceptance(box_model, X_lost, dataclasses.replace(fitted, notes=[]), p_WS, n_WS, p_WR,
                     X_prior=_turned_over(X_true))
    assert not far.accepted and far.prior_sigmas > 20 and "from the last pose carried" in far.notes[-1]
    # A carried pose the touch shows to have failed as well (a tracker that drifted off without saying
    # so left its poses in the output: the eye-drop bottle's handover, 38 cm off) bounds nothing.
    adrift = acceptance(box_model, X_lost, dataclasses.replace(fitted, notes=[]), p_WS, n_WS, p_WR,
                        X_prior=RigidTransform([0.0, 0.3, 0.0]))
    assert adrift.accepted and np.isnan(adrift.prior_sigmas)


def test_hold_by_touch_keeps_the_carried_pose_when_the_repair_turns_it_over(box_model, monkeypatch):
    """End to end through hold_by_touch: the backbone is lost, the carried pose is 4 mm into a pad.
    Its own repair is taken; a solve that returns the fit turned over is refused and the carried pose
    held (the source stays 'held: carried', the rejection in its notes)."""
    from vitadrake.estimation import tactile_refiner
    from vitadrake.estimation.types import ActiveTaxels, FrameMemory, RobotCloud

    p_WS, n_WS, p_WR = _edge_grasp(box_model)
    X_carried = RigidTransform([0.004, 0.0, 0.0])
    idx = np.arange(len(p_WS))
    taxels = ActiveTaxels(indices=idx, p_WS=p_WS, n_WS=n_WS)
    memory = FrameMemory(has_pose=True, X_WO=X_carried, taxel_indices=idx, p_WS=p_WS, pose_source="held_by_touch")
    # The paper's thresholds pass a pose this near; any voxel in a pad makes it infeasible here.
    params, fp = RefinerParams(), FeasibilityParams(penetration_threshold=1e-9)
    assert not check_feasibility(box_model, X_carried, p_WS, idx, p_WR, None, None, fp).feasible
    held = tactile_refiner.hold_by_touch(box_model, taxels, RobotCloud(p_WR=p_WR), memory, params, fp)
    assert held.result.chosen_start.startswith("held: ") and held.result.chosen_start != "held: carried"
    assert pose_error(held.result.X_WO, RigidTransform())[0] < 0.002
    real = tactile_refiner.refine_pose

    def turned_over(*args, **kwargs):
        result = real(*args, **kwargs)
        return dataclasses.replace(result, X_WO=_turned_over(result.X_WO))

    monkeypatch.setattr(tactile_refiner, "refine_pose", turned_over)
    kept = tactile_refiner.hold_by_touch(box_model, taxels, RobotCloud(p_WR=p_WR), memory, params, fp)
    assert kept.result.chosen_start == "held: carried" and not kept.result.accepted
    np.testing.assert_allclose(kept.result.X_WO.GetAsMatrix4(), X_carried.GetAsMatrix4(), atol=1e-12)
    assert "carried pose kept" in kept.result.notes[-1]


# --- The support plane: the table the object rests on ------------------------------------------------

def test_support_points_lie_under_the_object_on_a_grid_fixed_in_the_world(box_model):
    from vitadrake.estimation.refinement import support_points

    lo, hi = box_model.mesh.bounds          # the 6 x 4 x 10 cm box about its centre
    X_resting = RigidTransform([0.0013, -0.0021, -lo[2]])     # its bottom on the plane z = 0
    p = support_points(box_model, X_resting, 0.0, 0.02)
    assert len(p) and np.all(p[:, 2] == 0.0)
    # Under the box's footprint, grown by at most the distance; 5 mm apart on multiples of 5 mm in W.
    assert np.allclose(np.round(p[:, :2] / 0.005) * 0.005, p[:, :2])
    x, y = p[:, 0] - 0.0013, p[:, 1] + 0.0021
    assert x.min() < lo[0] + 0.003 and x.max() > hi[0] - 0.003 and y.min() < lo[1] + 0.003 and y.max() > hi[1] - 0.003
    assert np.all(np.abs(x) < hi[0] + 0.0201) and np.all(np.abs(y) < hi[1] + 0.0201)
    # Lifted farther than the distance, none; no plane known, none.
    assert len(support_points(box_model, RigidTransform([0.0, 0.0, -lo[2] + 0.03]), 0.0, 0.02)) == 0
    assert len(support_points(box_model, X_resting, None, 0.02)) == 0


def _one_side_pad(box_model, z, radius=0.009):
    """One flat pad on the +x face of the box at the identity, at height ``z``: it determines x only."""
    lo, hi = box_model.mesh.bounds
    p_WR, n = _pad(np.array([hi[0], 0.0, z]), [-1.0, 0.0, 0.0], radius)
    return np.array([[hi[0], 0.0, z]]), n[None], p_WR


def test_a_repair_is_lifted_out_of_the_table_it_was_pushed_into(box_model):
    """The box on a table (its bottom at the plane), touched on one side face, its visual pose 8 mm into
    the table: with the table known, the repair lifts it out (its bottom within the penetration
    tolerance of the plane) and acceptance takes it; without, the touch leaves the height to vision."""
    from vitadrake.estimation.refinement import acceptance

    lo, hi = box_model.mesh.bounds
    p_WS, n_WS, p_WR = _one_side_pad(box_model, 0.0)
    table = RefinerParams(support_plane_z_m=float(lo[2]))
    X_visual = RigidTransform([0.0, 0.0, -0.008])
    lifted = acceptance(box_model, X_visual, refine_pose(box_model, X_visual, p_WS, n_WS, p_WR, table),
                        p_WS, n_WS, p_WR, table)
    assert lifted.accepted and lifted.touch_energy_refined < lifted.touch_energy_visual - 1.0
    bottom = lo[2] + lifted.X_WO.translation()[2]
    assert lo[2] - 0.0025 < bottom < lo[2] + 0.001, bottom - lo[2]
    assert lifted.exact_penetration_max_m < 0.0025
    for off in (RefinerParams(), RefinerParams(support_plane_z_m=float(lo[2]), support_plane=False)):
        kept = refine_pose(box_model, X_visual, p_WS, n_WS, p_WR, off)
        assert abs(kept.X_WO.translation()[2] + 0.008) < 0.0005, kept.X_WO.translation()


def test_the_table_is_never_taken_for_a_taxels_contact(box_model):
    """A small pad (5 mm) on the +x face 4 mm above the table, and a visual pose 5 mm off the pad. The
    table's points under the box lie on its bottom face, and were they part of the taxel's patch (the
    24 points nearest the taxel) the taxel would count as touching and the box would stay 5 mm off
    (measured). The repair pulls it back towards the pad as it does with no table known."""
    lo, hi = box_model.mesh.bounds
    p_WS, n_WS, p_WR = _one_side_pad(box_model, lo[2] + 0.004, radius=0.005)
    X_visual = RigidTransform([-0.005, 0.0, 0.0])
    result = refine_pose(box_model, X_visual, p_WS, n_WS, p_WR, RefinerParams(support_plane_z_m=float(lo[2])))
    alone = refine_pose(box_model, X_visual, p_WS, n_WS, p_WR, RefinerParams())
    assert result.X_WO.translation()[0] > -0.003, result.X_WO.translation()
    assert np.allclose(result.X_WO.translation(), alone.X_WO.translation(), atol=1e-4)


@pytest.mark.parametrize("value", [float("nan"), "table", True])
def test_a_bad_support_height_is_named(value):
    with pytest.raises(ValueError, match="support_plane_z_m"):
        RefinerParams(support_plane_z_m=value).validate()

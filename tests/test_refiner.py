"""The test-time optimization on constructed grasps with known ground truth (vitadrake.eval.cases)."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from vitadrake.estimation.feasibility import FeasibilityParams, check_feasibility
from vitadrake.estimation.refinement import RefinerParams, refine_pose
from vitadrake.eval.bench import robustness
from vitadrake.eval.cases import make_grasp_case, perturb_pose
from vitadrake.geometry.pose import apply_delta, pose_error, transform_points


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


def test_offset_pose_is_pulled_into_contact(mug_model, mug_case):
    p_WS, n_WS, _ = _active(mug_case)
    # n_WS points from the pad into the object: moving the object 6 mm along it opens a gap under that
    # pad; a small rotation on top moves the other contacts too.
    X_off = perturb_pose(RigidTransform(mug_case.X_WO_true.rotation(), mug_case.X_WO_true.translation() + 0.006 * n_WS[0]),
                         np.random.default_rng(3), 0.0, np.radians(2), mug_model.center_O)
    assert _exact_taxel_distances(mug_model, X_off, p_WS).max() > 0.004
    result = refine_pose(mug_model, X_off, p_WS, n_WS, mug_case.p_WR)
    assert _exact_taxel_distances(mug_model, result.X_WO, p_WS).max() < 0.002
    assert result.exact_contact_max_m < 0.002
    assert result.energy_final < result.energy_initial


def test_true_pose_is_a_rest_state(mug_model, mug_case):
    p_WS, n_WS, _ = _active(mug_case)
    result = refine_pose(mug_model, mug_case.X_WO_true, p_WS, n_WS, mug_case.p_WR)
    dt, angle = pose_error(result.X_WO, mug_case.X_WO_true)
    assert dt < 0.0015 and angle < np.radians(1.5)


def test_robustness_of_the_converged_solve(mug_model):
    """200 seeded starts, 1 cm and 5 degrees around the truth of a mug grasped by five fingers:
    at least 90% land within 2 mm and 2 degrees."""
    report = robustness(mug_model, starts=200)
    assert report["success_rate"] >= 0.90, report


def test_a_single_local_solve_is_not_enough(mug_model):
    """The multi-start is what buys the robustness above: one start and no screening lands far less often."""
    single = robustness(mug_model, RefinerParams(num_starts=1, coarse_iterations=0, screen_iterations=0), starts=60)
    multi = robustness(mug_model, starts=60)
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
            converged = refine_pose(mug_model, X_far, p_WS, n_WS, case.p_WR)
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

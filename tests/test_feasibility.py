"""The three feasibility constraints, computed by hand on the 6 x 4 x 10 cm box (conftest.py).

The box's frame O is its centre; its faces are at x = +-3 cm, y = +-2 cm, z = +-5 cm. Its solid voxel
grid has 1920 voxels of 5 mm. The object pose X_WO is not the identity in most tests, so that the
world-to-object transforms are exercised too.
"""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix

from conftest import BOX_EXTENTS
from vitadrake.estimation.feasibility import FeasibilityParams, FeasibilityReport, check_feasibility
from vitadrake.geometry.pose import transform_points

HALF = np.asarray(BOX_EXTENTS) / 2
NUM_VOXELS = 1920
X_WO = RigidTransform(RollPitchYaw(0.4, -0.3, 1.2), [0.5, -0.2, 0.8])
NO_ROBOT = np.zeros((0, 3))


def _on_face_x(y, z, out=0.0):
    """Points on (or ``out`` metres outside) the +x face, in O."""
    y, z = np.broadcast_arrays(np.atleast_1d(y), np.atleast_1d(z))
    return np.column_stack([np.full(y.shape, HALF[0] + out), y, z])


def _check(model, p_OS, indices, p_OR=NO_ROBOT, X=X_WO, **kwargs):
    """check_feasibility with taxels and robot points given in O, posed in W by X."""
    return check_feasibility(model, X, transform_points(X, p_OS), np.asarray(indices), transform_points(X, p_OR),
                             **kwargs)


# ------------------------------------------------------------------ contact

def test_taxel_7mm_outside_a_face(box_model):
    report = _check(box_model, _on_face_x(0.005, 0.01, out=0.007), [4])
    assert report.valid
    assert report.contact_distance_m == pytest.approx(0.007, abs=5e-4)
    assert report.contact_ok and report.feasible  # default theta_c 0.05
    tight = _check(box_model, _on_face_x(0.005, 0.01, out=0.007), [4],
                   params=FeasibilityParams(contact_threshold_m=0.005))
    assert tight.contact_distance_m == pytest.approx(0.007, abs=5e-4)
    assert not tight.contact_ok and not tight.feasible
    assert tight.penetration_ok and tight.kinematic_ok


def test_taxel_7mm_inside_counts_its_depth(box_model):
    report = _check(box_model, _on_face_x(0.0, -0.02, out=-0.007), [0],
                    params=FeasibilityParams(contact_threshold_m=0.005))
    assert report.contact_distance_m == pytest.approx(0.007, abs=5e-4)
    assert not report.contact_ok


def test_contact_value_is_the_max_over_taxels(box_model):
    touching = _on_face_x(0.0, 0.0)
    far = np.array([[0.0, 0.0, HALF[2] + 0.03]])  # 3 cm above the top face
    report = _check(box_model, np.vstack([touching, far]), [2, 9])
    assert report.contact_distance_m == pytest.approx(0.03, abs=5e-4)
    assert report.contact_ok  # 0.03 <= 0.05
    assert not _check(box_model, np.vstack([touching, far]), [2, 9],
                      params=FeasibilityParams(contact_threshold_m=0.02)).contact_ok
    # The touching taxel alone is in contact (a min over taxels would have reported this for both).
    assert _check(box_model, touching, [2]).contact_distance_m == pytest.approx(0.0, abs=5e-4)


def test_no_active_taxels(box_model):
    report = _check(box_model, np.zeros((0, 3)), np.zeros(0, dtype=int),
                    params=FeasibilityParams(contact_threshold_m=0.0))
    assert report.contact_ok and report.contact_distance_m == 0.0
    assert report.num_active_taxels == 0 and len(report.active_taxel_indices) == 0
    assert report.contact_points_O.shape == (0, 3)
    assert report.feasible


# ------------------------------------------------------------------ penetration

@pytest.mark.parametrize("k, ok", [(0, True), (15, True), (16, False), (100, False)])
def test_penetration_of_k_voxels(box_model, k, ok):
    # theta_p 0.008 of 1920 voxels is 15.36 voxels: 15 pass, 16 fail.
    centers = box_model.voxel_centers_O()[np.random.default_rng(k).choice(NUM_VOXELS, size=k, replace=False)]
    robot = np.vstack([centers, centers + 0.001, _on_face_x(0.0, 0.0, out=0.004)])  # repeats and an outside point
    report = _check(box_model, _on_face_x(0.0, 0.0), [0], p_OR=robot)
    assert report.penetration_ratio == k / NUM_VOXELS
    assert report.penetration_ok is ok and report.feasible is ok
    assert report.contact_ok and report.kinematic_ok


def test_penetration_threshold_is_a_parameter(box_model):
    centers = box_model.voxel_centers_O()[:96]  # 5 %
    taxel = _on_face_x(0.0, 0.0)
    report = _check(box_model, taxel, [0], p_OR=centers, params=FeasibilityParams(penetration_threshold=0.05))
    assert report.penetration_ratio == 0.05 and report.penetration_ok
    report = _check(box_model, taxel, [0], p_OR=centers, params=FeasibilityParams(penetration_threshold=0.049))
    assert not report.penetration_ok


def test_robot_outside_the_box_does_not_penetrate(box_model):
    robot = np.vstack([_on_face_x(np.linspace(-0.02, 0.02, 50), 0.0, out=0.001),
                       _on_face_x(0.0, np.linspace(-0.05, 0.05, 50), out=0.03)])
    report = _check(box_model, _on_face_x(0.0, 0.0), [0], p_OR=robot,
                    params=FeasibilityParams(penetration_threshold=0.0))
    assert report.penetration_ratio == 0.0 and report.penetration_ok


# ------------------------------------------------------------------ kinematic

PATCH_Y = np.array([-0.01, 0.0, 0.01, 0.005])
PATCH_Z = np.array([0.01, 0.02, 0.0, -0.01])


def test_same_patch_has_no_motion(box_model):
    patch = _on_face_x(PATCH_Y, PATCH_Z)
    first = _check(box_model, patch, [3, 4, 5, 6])
    again = _check(box_model, patch, [3, 4, 5, 6], previous_indices=first.active_taxel_indices,
                   previous_contacts_O=first.contact_points_O, params=FeasibilityParams(kinematic_threshold_m=0.0))
    assert again.kinematic_motion_m == 0.0 and again.kinematic_ok


def test_patch_shifted_by_a_2cm_translation_of_the_object(box_model):
    """The taxels stay where they are in W; the object slides 2 cm along z (a face tangent)."""
    p_WS = transform_points(X_WO, _on_face_x(PATCH_Y, PATCH_Z))
    # Frame 1: taxels 7, 3, 5 active, plus taxel 0 far from the others (not active in frame 2).
    prev_points_W = np.vstack([p_WS[:3], transform_points(X_WO, [[0.0, 0.0, -HALF[2]]])])
    first = check_feasibility(box_model, X_WO, prev_points_W, np.array([7, 3, 5, 0]), NO_ROBOT)
    # Frame 2: the object moved +2 cm along its z axis; taxels 5, 3, 7 (another order) and the new taxel 9
    # touches the opposite face. Only 3, 5 and 7 are common to both frames.
    X_WO_moved = X_WO @ RigidTransform([0.0, 0.0, 0.02])
    now_points_W = np.vstack([p_WS[[2, 1, 0]], transform_points(X_WO_moved, [[-HALF[0], 0.0, 0.0]])])
    kwargs = dict(previous_indices=first.active_taxel_indices, previous_contacts_O=first.contact_points_O)
    report = check_feasibility(box_model, X_WO_moved, now_points_W, np.array([5, 3, 7, 9]), NO_ROBOT,
                               **kwargs)
    assert report.kinematic_motion_m == pytest.approx(0.02, abs=5e-4)
    assert report.kinematic_ok and report.feasible  # 0.02 <= theta_d 0.03
    assert report.contact_distance_m < 5e-4
    strict = check_feasibility(box_model, X_WO_moved, now_points_W, np.array([5, 3, 7, 9]), NO_ROBOT,
                               params=FeasibilityParams(kinematic_threshold_m=0.015), **kwargs)
    assert not strict.kinematic_ok and not strict.feasible
    # Without any common taxel there is nothing to compare.
    alone = check_feasibility(box_model, X_WO_moved, now_points_W[3:], np.array([9]), NO_ROBOT, **kwargs)
    assert alone.kinematic_motion_m == 0.0


def test_flipping_the_box_about_its_long_axis_moves_the_patch(box_model):
    """Rotated 180 degrees about z, the box puts its -x face where the +x face was: the taxels still touch
    a face (contact holds), but the patch is on the other side of the object."""
    p_WS = transform_points(X_WO, _on_face_x(PATCH_Y, PATCH_Z))
    indices = np.array([1, 2, 3, 4])
    first = check_feasibility(box_model, X_WO, p_WS, indices, NO_ROBOT)
    X_WO_flipped = X_WO @ RigidTransform(RotationMatrix.MakeZRotation(np.pi))
    report = check_feasibility(box_model, X_WO_flipped, p_WS, indices, NO_ROBOT,
                               previous_indices=first.active_taxel_indices,
                               previous_contacts_O=first.contact_points_O,
                               params=FeasibilityParams(kinematic_threshold_m=0.03))
    assert report.contact_ok and report.contact_distance_m < 5e-4
    # Each contact point goes from (0.03, y, z) to (-0.03, -y, z); the value is their mean motion.
    expected = np.mean(np.hypot(2 * HALF[0], 2 * np.asarray(PATCH_Y)))
    assert report.kinematic_motion_m == pytest.approx(expected, abs=5e-4)
    assert not report.kinematic_ok and not report.feasible
    assert "kinematic FAIL" in report.summary()


def test_half_turn_of_a_box_held_on_both_sides_is_flagged(box_model):
    """Taxels on two opposite faces, point-symmetric about the long axis: half a turn swaps the two sides,
    which leaves the patch's centroid where it was but moves every contact point 6 cm or more."""
    p_OS = np.vstack([_on_face_x(PATCH_Y, PATCH_Z), -_on_face_x(PATCH_Y, -PATCH_Z)])
    p_WS = transform_points(X_WO, p_OS)
    indices = np.arange(8)
    first = check_feasibility(box_model, X_WO, p_WS, indices, NO_ROBOT)
    np.testing.assert_allclose(first.contact_points_O.mean(axis=0), [0.0, 0.0, PATCH_Z.mean()], atol=5e-4)
    X_WO_turned = X_WO @ RigidTransform(RotationMatrix.MakeZRotation(np.pi))
    report = check_feasibility(box_model, X_WO_turned, p_WS, indices, NO_ROBOT,
                               previous_indices=first.active_taxel_indices,
                               previous_contacts_O=first.contact_points_O)
    np.testing.assert_allclose(report.contact_points_O.mean(axis=0), first.contact_points_O.mean(axis=0), atol=5e-4)
    assert report.contact_ok
    assert report.kinematic_motion_m >= 2 * HALF[0] - 5e-4
    assert not report.kinematic_ok and not report.feasible


# ------------------------------------------------------------------ report fields

def test_report_fields(box_model):
    p_OS = np.vstack([_on_face_x(0.01, 0.02, out=0.004),          # 4 mm off the +x face
                      [[0.0, HALF[1] - 0.003, -0.03]],            # 3 mm inside the +y face
                      [[-0.01, 0.005, -HALF[2] - 0.01]]])         # 1 cm below the bottom
    indices = np.array([11, 2, 29])
    report = _check(box_model, p_OS, indices)
    assert isinstance(report, FeasibilityReport) and report.valid and report.problems == []
    assert report.num_active_taxels == 3
    assert report.active_taxel_indices.dtype.kind == "i"
    np.testing.assert_array_equal(report.active_taxel_indices, indices)
    assert report.contact_points_O.shape == (3, 3)
    expected = np.array([[HALF[0], 0.01, 0.02], [0.0, HALF[1], -0.03], [-0.01, 0.005, -HALF[2]]])
    np.testing.assert_allclose(report.contact_points_O, expected, atol=5e-4)
    phi, _ = box_model.exact_signed_distance(report.contact_points_O)
    assert np.all(np.abs(phi) < 5e-4)
    assert report.contact_distance_m == pytest.approx(0.01, abs=5e-4)
    assert report.penetration_ratio == 0.0 and report.kinematic_motion_m == 0.0
    assert "contact ok (10.0 mm)" in report.summary()

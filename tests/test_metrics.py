"""Pose metrics on cases computable by hand."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from vitadrake.eval.metrics import add_error, adds_error, auc, position_error

CUBE = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * 0.05


def test_identity_is_zero():
    X = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.1, 0.2, 0.3])
    assert add_error(CUBE, X, X) == pytest.approx(0.0, abs=1e-15)
    assert adds_error(CUBE, X, X) == pytest.approx(0.0, abs=1e-15)
    assert position_error(X, X) == 0.0


def test_pure_translation():
    X_gt = RigidTransform([0.1, 0.0, 0.0])
    X_est = RigidTransform([0.1, 0.003, 0.004])
    assert add_error(CUBE, X_est, X_gt) == pytest.approx(0.005)
    assert position_error(X_est, X_gt) == pytest.approx(0.005)
    # ADD-S takes the nearest estimated point: 5 mm is less than the cube's 10 cm spacing.
    assert adds_error(CUBE, X_est, X_gt) == pytest.approx(0.005)
    # 4x4 arrays work the same.
    assert add_error(CUBE, X_est.GetAsMatrix4(), X_gt.GetAsMatrix4()) == pytest.approx(0.005)


def test_symmetric_object_rotated_onto_itself():
    """A quarter turn maps the cube's corners onto each other: ADD-S is zero, ADD is not."""
    X_gt = RigidTransform()
    X_est = RigidTransform(RotationMatrix.MakeZRotation(np.pi / 2))
    assert adds_error(CUBE, X_est, X_gt) == pytest.approx(0.0, abs=1e-12)
    # Each corner moves to its neighbour 10 cm away.
    assert add_error(CUBE, X_est, X_gt) == pytest.approx(0.1)


def test_auc_by_the_trapezoid_rule():
    # All errors zero: accuracy 1 at every threshold -> 100.
    assert auc([0.0, 0.0]) == pytest.approx(100.0)
    # All errors above the range stay in the denominator -> 0.
    assert auc([0.2, 0.5]) == pytest.approx(0.0)
    # One error of exactly 0.05 m among two zeros: accuracy 2/3 below 0.05, 1 from 0.05 on. With 1 mm
    # steps the step at 0.05 spans one trapezoid: area = 0.049*2/3 + 0.001*(2/3+1)/2 + 0.05*1.
    expected = (0.049 * 2 / 3 + 0.001 * (2 / 3 + 1) / 2 + 0.05) / 0.1 * 100
    assert auc([0.0, 0.0, 0.05]) == pytest.approx(expected)
    # Over a 10 cm range with a single 0 error and a single 10 cm error: 50 + half a step.
    assert auc([0.0, 0.1]) == pytest.approx((0.099 * 0.5 + 0.001 * 0.75) / 0.1 * 100)


def test_nan_poses_count_as_failures():
    X = RigidTransform()
    bad = np.full((4, 4), np.nan)
    assert add_error(CUBE, bad, X) == np.inf
    assert adds_error(CUBE, X, bad) == np.inf
    assert position_error(bad, X) == np.inf
    assert auc([0.0, np.inf]) == pytest.approx(auc([0.0, 1.0]))
    assert auc([0.0, np.nan]) == pytest.approx(auc([0.0, 1.0]))


def test_mismatched_shapes_are_rejected():
    with pytest.raises(ValueError, match="model_points"):
        add_error(np.zeros((5, 2)), RigidTransform(), RigidTransform())
    with pytest.raises(ValueError, match="X_est.*4x4"):
        add_error(CUBE, np.eye(3), RigidTransform())
    with pytest.raises(ValueError, match="errors_m"):
        auc([])


def test_adds_of_many_frames_is_the_definition_frame_by_frame(monkeypatch):
    """adds_errors (one KD-tree of the model in its own frame, queried in each estimate's frame) equals
    the definition, nearest estimated-posed point to each ground-truth-posed point by brute force, on
    random poses of an asymmetric cloud; a frame without a pose is infinite; query chunks change nothing."""
    import vitadrake.eval.metrics as metrics
    from pydrake.math import RollPitchYaw

    rng = np.random.default_rng(4)
    points = rng.uniform([-0.05, -0.02, 0.0], [0.06, 0.03, 0.1], (300, 3))
    poses = [RigidTransform(RollPitchYaw(*rng.uniform(-np.pi, np.pi, 3)), rng.uniform(-0.2, 0.2, 3))
             for _ in range(12)]
    truths = [X @ RigidTransform(RollPitchYaw(*rng.normal(0, 0.2, 3)), rng.normal(0, 0.01, 3)) for X in poses]
    estimates = list(poses)
    estimates[5] = np.full((4, 4), np.nan)

    def by_definition(X_est, X_gt):
        est = points @ X_est.rotation().matrix().T + X_est.translation()
        gt = points @ X_gt.rotation().matrix().T + X_gt.translation()
        return np.mean(np.min(np.linalg.norm(gt[:, None, :] - est[None, :, :], axis=2), axis=1))

    expected = np.array([np.inf if k == 5 else by_definition(X, T) for k, (X, T) in enumerate(zip(estimates, truths))])
    np.testing.assert_allclose(metrics.adds_errors(points, estimates, truths), expected, rtol=1e-12, atol=1e-15)
    monkeypatch.setattr(metrics, "_ADDS_QUERY_POINTS", 700)   # two frames a query
    np.testing.assert_allclose(metrics.adds_errors(points, estimates, truths), expected, rtol=1e-12, atol=1e-15)
    assert adds_error(points, estimates[3], truths[3]) == pytest.approx(expected[3], rel=1e-12)
    assert np.all(np.isinf(metrics.adds_errors(points, [estimates[5]], [truths[5]])))
    with pytest.raises(ValueError, match="estimates, truths"):
        metrics.adds_errors(points, estimates, truths[:-1])


def test_first_registration_is_the_backbones_first_pose_against_the_truth():
    from pydrake.math import RollPitchYaw

    from vitadrake.backbones.contract import nan_pose
    from vitadrake.eval.episode import first_registration

    X_gt = RigidTransform(RollPitchYaw(0.1, 0.2, 0.3), [0.5, 0.2, 0.04])
    X_first = X_gt @ RigidTransform(RollPitchYaw(0, 0, np.radians(12)), [0.003, -0.004, 0.0])
    # Frame 0 has no pose yet; frame 1 is the registration; frame 2 (exact) must not be taken.
    report = first_registration(CUBE, [nan_pose(), X_first, X_gt], [X_gt] * 3)
    assert report["frame"] == 1
    assert report["translation_error_m"] == pytest.approx(0.005)
    assert report["rotation_error_deg"] == pytest.approx(12.0)
    assert report["add_m"] == pytest.approx(add_error(CUBE, X_first, X_gt))
    assert report["add_s_m"] == pytest.approx(adds_error(CUBE, X_first, X_gt))
    assert first_registration(CUBE, [nan_pose()], [X_gt]) is None

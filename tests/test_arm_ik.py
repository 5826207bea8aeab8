"""ArmIk: Drake inverse kinematics of a UR5e carrying an Ability Hand, for the scripted tasks."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from vitadrake.geometry.descriptions import load_arm_description, load_hand_description
from vitadrake.paths import model_path
from vitadrake.sim.arm_ik import ArmIk, IkError, interpolate_pose
from vitadrake.sim.tasks import UR5E_HOME


@pytest.fixture(scope="module")
def ik():
    return ArmIk(load_hand_description(model_path("hands/ability_hand_right.yaml")),
                 load_arm_description(model_path("arms/ur5e.yaml")), RigidTransform(), RigidTransform())


def _palm_down(p):
    return RigidTransform(RollPitchYaw(-np.pi / 2, 0.0, -0.3), p)


def test_solve_reaches_the_pose_and_keeps_the_wrist_off_the_table(ik):
    X = _palm_down([0.5, 0.15, 0.10])
    q = ik.solve(X, UR5E_HOME)
    X_reached = ik.hand_pose(q)
    assert np.linalg.norm(X_reached.translation() - X.translation()) < 2e-4
    assert np.allclose(X_reached.rotation().matrix(), X.rotation().matrix(), atol=2e-3)
    for frame in ik._low_frames:     # every link beyond the shoulder stays above the table top
        assert frame.CalcPoseInWorld(ik.context).translation()[2] >= ik.min_link_height_m - 1e-4


def test_solve_path_follows_the_straight_segment(ik):
    X_a, X_b = _palm_down([0.5, 0.15, 0.25]), _palm_down([0.5, 0.15, 0.10])
    q_a = ik.solve(X_a, UR5E_HOME)
    path = ik.solve_path(X_a, X_b, q_a, samples=5)
    assert path.shape == (5, 6)
    for s, q in zip(np.linspace(0.2, 1.0, 5), path):
        expected = interpolate_pose(X_a, X_b, s).translation()
        assert np.linalg.norm(ik.hand_pose(q).translation() - expected) < 2e-4


def test_nearest_equivalent_keeps_the_pose_and_unwinds(ik):
    q = ik.solve(_palm_down([0.45, 0.1, 0.2]), UR5E_HOME)
    wound = q.copy()
    wound[5] += 2 * np.pi if wound[5] < 0 else -2 * np.pi          # the same pose, one turn away
    back = ik.nearest_equivalent(wound, q)
    np.testing.assert_allclose(back, q, atol=1e-9)
    np.testing.assert_allclose(ik.hand_pose(back).GetAsMatrix4(), ik.hand_pose(wound).GetAsMatrix4(), atol=1e-9)


def test_an_unreachable_pose_is_an_error_naming_it(ik):
    with pytest.raises(IkError, match=r"no arm configuration reaches the hand pose p_WH = \[2.0"):
        ik.solve(_palm_down([2.0, 0.0, 0.1]), UR5E_HOME, restarts=2)


def test_reach_bounds_every_configuration_and_is_nearly_tight(ik):
    """``reach``: no joint angles put the hand farther from the shoulder's circle than the bound (so a
    pose past it can be refused before IK). It is a sum of link lengths, loose by the wrist's right
    angles: an outstretched UR5e puts the hand 0.95 m out of the bound's 1.15 m."""
    rng = np.random.default_rng(3)
    farthest = 0.0
    for q in rng.uniform(-np.pi, np.pi, size=(400, 6)):
        distance, reach = ik.reach(ik.hand_pose(q).translation())
        assert distance <= reach + 1e-9
        farthest = max(farthest, distance)
    stretched = np.array([0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0])
    distance, reach = ik.reach(ik.hand_pose(stretched).translation())
    assert reach == pytest.approx(1.1498, abs=1e-3) and distance > 0.8 * reach and farthest > 0.8 * reach
    assert ik.reach([0.9, 0.9, 0.05])[0] > reach > ik.reach([0.5, 0.2, 0.05])[0]

"""The paper's platform from the shipped models: two UR5e arms, each carrying an Ability Hand."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from vitadrake.estimation.estimator import VitaZeroEstimator
from vitadrake.estimation.tactile_sensor import active_taxels
from vitadrake.geometry import four_bar
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.paths import model_path


@pytest.fixture(scope="module")
def platform():
    arm = model_path("arms/ur5e.yaml")
    return RobotModel([
        RobotSpec.from_files(model_path("hands/ability_hand_right.yaml"), arm, name="right",
                             X_WB=RigidTransform([0.0, -0.4, 0.0])),
        RobotSpec.from_files(model_path("hands/ability_hand_left.yaml"), arm, name="left",
                             X_WB=RigidTransform(RollPitchYaw(0, 0, np.pi), [0.0, 0.4, 0.0])),
    ])


def test_sizes(platform):
    assert platform.num_positions() == 2 * (6 + 10)
    assert platform.num_taxels() == 60
    assert platform.taxels.names[0] == "right/fsr0" and platform.taxels.names[30] == "left/fsr0"
    assert platform.num_points > 1000


def test_distal_joints_follow_the_four_bar(platform):
    names = platform.position_names()
    q = platform.default_positions()
    q[names.index("right_hand_index_q1_q")] = 0.9
    q[names.index("left_hand_pinky_q1_q")] = 1.3
    q = platform.apply_couplings(q)
    assert q[names.index("right_hand_index_q2_q")] == pytest.approx(float(four_bar.distal_angle(0.9)), abs=1e-12)
    assert q[names.index("left_hand_pinky_q2_q")] == pytest.approx(float(four_bar.distal_angle(1.3)), abs=1e-12)
    assert q[names.index("right_hand_middle_q2_q")] == pytest.approx(float(four_bar.distal_angle(0.0)), abs=1e-12)


def test_arm_motion_moves_the_hand_taxels(platform):
    names = platform.position_names()
    q = platform.default_positions()
    p0, _ = platform.taxels_W(q)
    q[names.index("right_arm_shoulder_pan_joint_q")] = 0.5
    p1, _ = platform.taxels_W(q)
    assert np.linalg.norm(p1[:30] - p0[:30], axis=1).min() > 0.01   # the right hand moved
    np.testing.assert_allclose(p1[30:], p0[30:], atol=1e-12)           # the left did not


def test_tactile_sensor_on_both_hands(platform, box_model):
    values = np.zeros(60)
    values[[4, 35]] = 2000.0
    taxels = active_taxels(platform, values, platform.default_positions())
    assert taxels.valid and list(taxels.indices) == [4, 35]
    p_WS, _ = platform.taxels_W(platform.default_positions())
    np.testing.assert_allclose(taxels.p_WS, p_WS[[4, 35]])
    estimator = VitaZeroEstimator(box_model, platform)
    assert estimator.GetInputPort("robot_positions").size() == 32
    assert estimator.GetInputPort("taxel_values").size() == 60

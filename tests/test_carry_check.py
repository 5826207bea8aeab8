"""The carried object against the carrying arm (vitadrake.sim.carry_check) and the pick plans that keep it
clear: carried the other way, or cut short."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix

from vitadrake.geometry.descriptions import load_arm_description, load_hand_description, load_object_description
from vitadrake.geometry.mesh_io import load_mesh
from vitadrake.paths import models_dir
from vitadrake.scenario import TaskConfig
from vitadrake.sim.arm_ik import ArmIk
from vitadrake.sim.carry_check import CarryChecker
from vitadrake.sim.grasps import GraspChecker
from vitadrake.sim.scene import convex_decomposition
from vitadrake.sim.tasks import UR5E_HOME, RobotTaskInput, plan_task

HAND = load_hand_description(models_dir() / "hands" / "ability_hand_right.yaml")
ARM = load_arm_description(models_dir() / "arms" / "ur5e.yaml")
# Where sim_pick_out_of_view's seed 2 stands the camera (its carry, 30 cm towards the robot's base, drove
# the camera into the upper arm at the end of the carry and the camera fell).
X_WO_SEED2 = RigidTransform(RotationMatrix.MakeZRotation(np.deg2rad(17.9092)), [0.4811, 0.2259, 0.0379])
OUT_OF_VIEW_PICK = {"carry_m": 0.30, "carry_s": 1.5, "return_s": 1.5}


@pytest.fixture(scope="module")
def camera():
    desc = load_object_description(models_dir() / "objects" / "camera" / "camera.yaml")
    mesh = load_mesh(desc.mesh_path(), scale=desc.scale)        # as the simulator loads it
    return mesh, convex_decomposition(mesh)


@pytest.fixture(scope="module")
def ik():
    return ArmIk(HAND, ARM, RigidTransform(), RigidTransform())


def carry_checker(pieces, clearance_m=0.01):
    return CarryChecker(HAND, ARM, RigidTransform(), RigidTransform(), pieces, clearance_m=clearance_m)


def pick(ik, camera, checker, **parameters):
    mesh, pieces = camera
    task = TaskConfig(name="pick", parameters={**OUT_OF_VIEW_PICK, **parameters})
    return plan_task(task, 9.5, [RobotTaskInput("right", ik, np.zeros(3))], X_WO_SEED2, np.asarray(mesh.vertices),
                     checker=GraspChecker(HAND, pieces), faces_O=np.asarray(mesh.faces), carry_checker=checker)


def X_HO_of(plan):
    return plan.grasp.X_WH.inverse() @ X_WO_SEED2


def test_the_object_is_measured_against_the_arms_links_not_the_hand_that_holds_it(ik, camera):
    checker = carry_checker(camera[1], clearance_m=0.2)
    plant, context = checker.plant, checker._plant_context
    # The object put by the middle of the upper arm (at home), between the shoulder's and the elbow's
    # frames: the upper arm is nearest, within centimetres; half a metre above, nothing is within 20 cm.
    q = plant.GetPositions(context)
    q[checker._arm_indices] = UR5E_HOME
    plant.SetPositions(context, q)
    p_WU, p_WF = (plant.GetBodyByName(name, checker.arm_instance).EvalPoseInWorld(context).translation()
                  for name in ("upper_arm_link", "forearm_link"))
    X_WH = checker._hand_frame.CalcPoseInWorld(context)
    distance, link = checker.closest(UR5E_HOME, X_WH.inverse() @ RigidTransform((p_WU + p_WF) / 2))
    assert link == "upper_arm_link" and distance < 0.08, (distance, link)
    assert checker.closest(UR5E_HOME, X_WH.inverse() @ RigidTransform((p_WU + p_WF) / 2 + [0, 0, 0.5])) == (np.inf, "")
    # Held in the hand as a pick holds it, with the fingers on it: the nearest is the wrist, 8 cm away.
    plan = pick(ik, camera, None, carry_m=0.0)
    q_grasp = plan.arm_q["right"].value(4.0).ravel()
    distance, link = checker.closest(q_grasp, X_HO_of(plan))
    assert link == "wrist_3_link" and 0.05 < distance < 0.2, (distance, link)
    assert carry_checker(camera[1]).closest(q_grasp, X_HO_of(plan)) == (np.inf, "")


def test_a_carry_into_the_arm_is_turned_away_or_cut_short(ik, camera):
    checker = carry_checker(camera[1])
    # Planned as before the check: the carry brings the camera within a centimetre of the upper arm.
    unchecked = pick(ik, camera, None)
    assert unchecked.failure is None
    t_hit, _, link = checker.first_hit(unchecked.arm_q["right"], X_HO_of(unchecked), 4.0, 9.5)
    assert link == "upper_arm_link" and 5.5 < t_hit < 7.0, (t_hit, link)     # in the carry (5.5-7.0 s)
    # Checked: the same grasp, the other way being out of reach, carried only as far as stays clear.
    plan = pick(ik, camera, checker)
    assert plan.failure is None, plan.failure
    assert plan.grasp.describe() == unchecked.grasp.describe()
    assert checker.first_hit(plan.arm_q["right"], X_HO_of(plan), 4.0, 9.5) is None
    carry = plan.expectation["carry"]
    assert "cut short from 30 cm" in carry and "upper_arm_link" in carry and "not the other way" in carry, carry
    carried = np.array(carry.split("[")[1].split("]")[0].split(","), dtype=float)
    assert 0.15 < np.linalg.norm(carried) < 0.28, carried
    # A carry that keeps clear is left as it is.
    short = pick(ik, camera, checker, carry_m=0.15)
    assert short.expectation["carry"].endswith(" m"), short.expectation["carry"]


def test_a_pick_that_cannot_keep_the_object_clear_of_the_arm_is_a_failed_plan_saying_why(ik, camera):
    # 50 cm of clearance: the object is too near the arm from the moment it is grasped.
    plan = pick(ik, camera, carry_checker(camera[1], clearance_m=0.5))
    assert plan.failure is not None
    assert "the arm's own" in plan.failure and "must keep 500 mm clear" in plan.failure, plan.failure
    assert "not the other way" in plan.failure, plan.failure


def test_the_return_brings_the_object_back_to_the_lifted_place_turned_about_the_vertical(ik, camera):
    """sim_pick_out_of_view's return_turn_deg: the arm brings the object back to where it was lifted to,
    turned by that angle about the vertical through its centre (the lost tracker alone, frozen where the
    object left the image, then has nothing to take back)."""
    checker = carry_checker(camera[1])
    straight, turned = (pick(ik, camera, checker, return_turn_deg=turn) for turn in (0.0, 90.0))
    assert straight.failure is None and turned.failure is None, (straight.failure, turned.failure)
    assert "turned" not in straight.expectation["carry"]
    assert "back turned 90 deg about the vertical" in turned.expectation["carry"], turned.expectation["carry"]
    (_, _, t_lifted), (_, _, t_back) = (next(p for p in turned.phases if p[0] == name) for name in ("lift", "return"))
    X_HO = X_HO_of(turned)

    def X_WO(plan, t):
        return ik.hand_pose(plan.arm_q["right"].value(t).ravel()) @ X_HO

    lifted, back, straight_back = X_WO(turned, t_lifted), X_WO(turned, t_back), X_WO(straight, t_back)
    # Back at the lifted place (IK is solved to 1 mm), the straight return unturned, the turned one turned
    # a quarter turn about the vertical, its axis still upright.
    assert np.linalg.norm(back.translation() - lifted.translation()) < 0.003
    assert np.linalg.norm(straight_back.translation() - lifted.translation()) < 0.003
    assert straight_back.rotation().multiply(lifted.rotation().inverse()).ToAngleAxis().angle() < np.deg2rad(1.0)
    turn = back.rotation().multiply(lifted.rotation().inverse()).ToAngleAxis()
    assert abs(np.rad2deg(turn.angle()) - 90.0) < 1.0 and abs(turn.axis()[2]) > 0.999, (turn.angle(), turn.axis())

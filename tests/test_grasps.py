"""Grasps chosen from the mesh (vitadrake.sim.grasps) and the task plans built on them."""

import dataclasses
import types

import numpy as np
import pytest
import trimesh
from pydrake.math import RigidTransform, RotationMatrix

from conftest import make_l_bracket_mesh
from vitadrake.eval.evaluate import OBJECTS
from vitadrake.geometry.descriptions import load_arm_description, load_hand_description
from vitadrake.geometry.mesh_io import write_obj_with_normals
from vitadrake.paths import models_dir
from vitadrake.scenario import TaskConfig, load_scenario
from vitadrake.sim import tasks
from vitadrake.sim.arm_ik import ArmIk, IkError
from vitadrake.sim.grasps import (GRASP_FAMILIES, GraspChecker, GraspParams, approach_direction, closed_posture_of,
                                  plan_grasps, propose_grasps)
from vitadrake.sim.scene import convex_decomposition
from vitadrake.sim.tasks import UR5E_HOME, RobotTaskInput, plan_task

HAND = models_dir() / "hands" / "ability_hand_right.yaml"


@pytest.fixture(scope="module")
def ik():
    return ArmIk(load_hand_description(HAND), load_arm_description(models_dir() / "arms" / "ur5e.yaml"),
                 RigidTransform(), RigidTransform())


def checker_for(mesh):
    return GraspChecker(load_hand_description(HAND), convex_decomposition(mesh))


def standing(mesh, xy=(0.5, 0.2), yaw_deg=10.0):
    """The pose standing ``mesh`` (centred) on the table at ``xy``, turned ``yaw_deg`` about z."""
    return RigidTransform(RotationMatrix.MakeZRotation(np.deg2rad(yaw_deg)), [xy[0], xy[1], -mesh.bounds[0, 2]])


def plan_of(ik, mesh, task="pick", grasp="auto", duration=8.0):
    """The plan of ``task`` for ``mesh`` standing on the table (``standing``), as the simulator plans it:
    with its collision checker and the mesh's faces."""
    X_WO = standing(mesh)
    return plan_task(TaskConfig(name=task, grasp=grasp), duration, [RobotTaskInput("right", ik, np.zeros(3))], X_WO,
                     np.asarray(mesh.vertices), checker=checker_for(mesh), faces_O=np.asarray(mesh.faces))


def simulated(mesh, tmp_path, scenario_file="sim_pick.yaml", grasp="auto") -> dict:
    """metrics.json of the shipped scenario run end to end in the simulator with ``mesh`` as its object
    (no camera, the synthetic backbone: only the task is under test), the grasp of family ``grasp``."""
    from vitadrake.eval.episode import run_episode
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import with_object

    path = tmp_path / "object.obj"
    write_obj_with_normals(mesh, path)
    scenario = with_object(load_scenario(diagrams_dir() / scenario_file,
                                         scenario_text=f"{{cameras: [], backbone: {{name: synthetic}}, "
                                                       f"task: {{grasp: {grasp}}}}}"), path)
    return run_episode(scenario, str(tmp_path / "out"), progress=False)


def test_a_camera_sized_box_gets_the_top_pinch_across_its_narrowest_side(ik):
    mesh = trimesh.creation.box(extents=(0.11, 0.068, 0.076))       # the shipped camera's box
    plan = plan_of(ik, mesh)
    assert plan.failure is None
    assert plan.grasp.family == "top_pinch" and plan.grasp.width_m == pytest.approx(0.068, abs=1e-6)
    expected = approach_direction(standing(mesh), np.asarray(mesh.vertices), np.zeros(3))
    np.testing.assert_allclose(plan.grasp.approach_W, expected)
    # Along its 11 cm the hand cannot open wide enough: that side was proposed and rejected, saying so.
    assert any(r.startswith("top_pinch") and "width across the pinch, 110 mm, is outside the top_pinch's opening (15-75 mm)"
               in r for r in plan.grasp_rejections), plan.grasp_rejections
    assert plan.expectation["grasp"] == plan.grasp.describe()


def test_an_object_wider_than_the_hand_opens_is_refused_with_the_reason(ik):
    mesh = trimesh.creation.box(extents=(0.13, 0.10, 0.07))
    plan = plan_of(ik, mesh)
    assert plan.failure.startswith("no feasible grasp: ")
    assert (plan.failure.count("top_pinch's opening (15-75 mm)") == plan.failure.count("tilted_pinch's opening (15-90 mm)")
            == plan.failure.count("edge_pinch's opening (15-90 mm)") >= 2)
    # The power wrap closes round the whole section: 164 mm across its diagonal.
    assert plan.failure.count("the object is 164 mm across at its widest (horizontally), more than the power_wrap "
                              "closes round (100 mm)") == 2
    assert plan.failure.count("is outside the") + 2 == len(plan.grasp_rejections)
    for t in (0.0, 4.0, 8.0):                     # nothing moves
        np.testing.assert_allclose(plan.arm_q["right"].value(t).ravel(), UR5E_HOME)
    assert plan.phases == [("hold", 0.0, 8.0)]


def test_a_box_too_wide_for_the_top_pinch_gets_the_tilted_one(ik):
    """8 cm across (the shipped box's narrow side): the top pinch opens to 75 mm, the tilted one to 90."""
    mesh = trimesh.creation.box(extents=(0.12, 0.08, 0.07))
    plan = plan_of(ik, mesh)
    assert plan.failure is None and plan.grasp.family == "tilted_pinch"
    assert plan.grasp.width_m == pytest.approx(0.08, abs=1e-6)
    assert any(r.startswith("top_pinch") and "80 mm, is outside the top_pinch's opening" in r
               for r in plan.grasp_rejections), plan.grasp_rejections


def test_a_low_object_is_pinched_with_the_fingers_tilted_down(ik):
    """A 4 cm puck: the top pinch's wrist would go below the arm's 7 cm clearance over the table (or its
    thumb into the table), so every top pinch is rejected and the tilted pinch is taken."""
    mesh = trimesh.creation.cylinder(radius=0.02, height=0.04, sections=48)
    plan = plan_of(ik, mesh)
    assert plan.failure is None and plan.grasp.family == "tilted_pinch", plan.grasp_rejections
    top = [r for r in plan.grasp_rejections if r.startswith("top_pinch")]
    assert len(top) >= 2 and all("no arm configuration" in r or "into the table" in r for r in top), top
    # The fingers point down by the tilt: the hand base's z axis (the fingers) has a downward component.
    fingers_W = plan.grasp.X_WH.rotation().matrix()[:, 2]
    assert fingers_W[2] == pytest.approx(-np.sin(np.deg2rad(35.0)), abs=1e-9)
    # Named, the top pinch alone: no feasible grasp, each rejection said.
    only_top = plan_of(ik, mesh, grasp="top_pinch")
    assert only_top.failure.startswith("no feasible grasp: top_pinch")
    assert "tilted_pinch" not in only_top.failure


def tilted_pose(mesh, shift_m=0.0):
    """The tilted pinch's hand pose (approach along +y) of ``mesh`` standing at (0.5, 0.2), moved
    ``shift_m`` back along its fingers."""
    from vitadrake.sim import grasps

    X_WO, vertices = standing(mesh, yaw_deg=0.0), np.asarray(mesh.vertices)
    X_WG = grasps.grasp_frame(X_WO, grasps.object_box_O(vertices)[0], np.array([0.0, 1.0, 0.0]), grasps.TILT_RAD)
    X_WH = grasps.grasp_pose(X_WG, grasps.object_extents_G(X_WO, vertices, X_WG), GraspParams())
    return X_WO, RigidTransform(X_WH.rotation(), X_WH.translation() - shift_m * X_WH.rotation().matrix()[:, 2])


def test_the_closing_hand_says_where_each_digit_comes_to_rest():
    """The tilted pinch of a 26 mm slab 50 mm across: every digit stops on the table before it reaches
    the slab (a scoop). Of a 42 mm box as wide, the fingers land on the box. Moved 24 mm back along its
    fingers, the slab's far top edge is under the fingertips."""
    p = GraspParams()
    slab, box = trimesh.creation.box(extents=(0.10, 0.05, 0.026)), trimesh.creation.box(extents=(0.10, 0.05, 0.042))
    X_WO, X_WH = tilted_pose(slab)
    rest = checker_for(slab).closing_contacts(X_WH, X_WO, p.open_posture, p.closed_posture)
    assert rest == ["table"] * 5 + ["fixed"]           # index .. pinky, thumb flexor; the rotator does not move
    X_WO, X_WH = tilted_pose(box)
    rest = checker_for(box).closing_contacts(X_WH, X_WO, p.open_posture, p.closed_posture)
    assert rest[:4] == ["object"] * 4 and rest[5] == "fixed", rest
    X_WO, X_WH = tilted_pose(slab, 0.024)
    rest = checker_for(slab).closing_contacts(X_WH, X_WO, p.open_posture, p.closed_posture)
    assert rest[:4] == ["object"] * 4, rest


def test_the_grasp_task_refuses_a_scoop_and_takes_the_edge_pinch(ik):
    """The slab's tilted pinch only catches it as the hand lifts: the pick keeps it (the lift catches the
    slab), the grasp task, which holds the hand where it closed, rejects it and moves the pinch back along
    its fingers until they land on the slab's far edge."""
    slab = trimesh.creation.box(extents=(0.10, 0.05, 0.026))
    pick = plan_of(ik, slab)
    assert pick.failure is None and pick.grasp.family == "tilted_pinch", pick.grasp_rejections
    grasp = plan_of(ik, slab, task="grasp")
    assert grasp.failure is None and grasp.grasp.family == "edge_pinch", grasp.grasp_rejections
    assert grasp.grasp.shift_m == pytest.approx(0.024) and "24 mm back" in grasp.grasp.describe()
    assert any(r.startswith("tilted_pinch") and "stop on the table before any touches the object (a scoop" in r
               for r in grasp.grasp_rejections), grasp.grasp_rejections
    # The chosen pose is the tilted one from the same side moved back along the fingers, and its
    # fingers land on the slab.
    p, X_WO = GraspParams(), standing(slab)
    tilted = next(c for c in propose_grasps(X_WO, np.asarray(slab.vertices), np.zeros(3), p, ("tilted_pinch",))
                  if np.allclose(c.approach_W, grasp.grasp.approach_W))
    R = tilted.X_WH.rotation().matrix()
    np.testing.assert_allclose(grasp.grasp.X_WH.rotation().matrix(), R, atol=1e-12)
    np.testing.assert_allclose(grasp.grasp.X_WH.translation(), tilted.X_WH.translation() - 0.024 * R[:, 2], atol=1e-12)
    assert checker_for(slab).closing_contacts(grasp.grasp.X_WH, X_WO, p.open_posture,
                                              p.closed_posture).count("object") >= 2
    # Named alone with the tilted pinch, the grasp task has no feasible grasp and says why.
    only_tilted = plan_of(ik, slab, task="grasp", grasp="tilted_pinch")
    assert only_tilted.failure.startswith("no feasible grasp: ") and "a scoop" in only_tilted.failure
    # Without the collision checker nothing can place an edge pinch: refused, saying so.
    candidates = propose_grasps(X_WO, np.asarray(slab.vertices), np.zeros(3), p, ("edge_pinch",))
    ranked = plan_grasps(candidates, X_WO, p, ik, UR5E_HOME.copy(), checker=None)
    across = [c for c in ranked if c.width_m < 0.06]     # not its 10 cm, beyond the opening
    assert across and all("needs the collision checker" in c.rejected for c in across)


def test_the_next_grasp_is_tried_when_the_arm_motion_of_the_best_cannot_be_solved(ik, monkeypatch):
    mesh = trimesh.creation.box(extents=(0.05, 0.04, 0.08))
    best = plan_of(ik, mesh)
    calls = []
    real = tasks.trajectories

    def first_fails(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise IkError("a joint limit on the way")
        return real(*args, **kwargs)

    monkeypatch.setattr(tasks, "trajectories", first_fails)
    second = plan_of(ik, mesh)
    assert len(calls) == 2 and second.failure is None
    assert second.grasp.describe() != best.grasp.describe()
    assert any("the arm's motion cannot be solved: a joint limit on the way" in r for r in second.grasp_rejections)

    monkeypatch.setattr(tasks, "trajectories", lambda *a, **k: (_ for _ in ()).throw(IkError("never")))
    none = plan_of(ik, mesh)
    assert none.failure.startswith("no feasible grasp could be planned: ")
    # Every feasible grasp was tried, up to MAX_GRASP_TRIES, each failure said.
    tried = none.failure.count("cannot be solved: never")
    assert 2 <= tried <= tasks.MAX_GRASP_TRIES


def test_the_checker_finds_the_open_hand_in_the_table_or_the_object():
    mesh = trimesh.creation.box(extents=(0.05, 0.04, 0.08))
    checker = checker_for(mesh)
    X_WO = standing(mesh, yaw_deg=0.0)
    open_hand = GraspParams().open_posture
    far = RigidTransform([0.0, 0.0, 0.5])
    assert checker.penetration(far, X_WO, open_hand) == (0.0, "")
    # The hand flat on the table, fingers along x, palm down (H's y = -z_W), its base 1 cm high: the palm
    # (and the thumb under it) are in the table.
    R = RotationMatrix(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]).T)
    depth, what = checker.penetration(RigidTransform(R, [0.0, 0.0, 0.01]), X_WO, open_hand)
    assert what == "table" and depth > 0.01
    # The top pinch's own pose touches nothing: the thumb stops short of the object's near side and
    # 2.6 cm above the table.
    pinch = propose_grasps(X_WO, np.asarray(mesh.vertices), np.zeros(3), GraspParams(), ("top_pinch",))[0]

    def moved(dp_W):
        return checker.penetration(RigidTransform(pinch.X_WH.rotation(), pinch.X_WH.translation() + dp_W), X_WO,
                                   open_hand)

    assert moved(np.zeros(3)) == (0.0, "")
    # 2 cm further along the approach the thumb is in the object's near side.
    depth, what = moved(0.02 * pinch.approach_W)
    assert what == "object" and depth > 0.01
    # Lowered 2 and 3 cm, the thumb is in the table, a centimetre deeper for each.
    (d2, w2), (d3, w3) = moved([0.0, 0.0, -0.02]), moved([0.0, 0.0, -0.03])
    assert w2 == w3 == "table" and d3 - d2 == pytest.approx(0.01, abs=1e-6)


LEFT_HAND = models_dir() / "hands" / "ability_hand_left.yaml"


@pytest.fixture(scope="module")
def left_ik():
    """The shipped handover's taker: a UR5e with the left Ability Hand, 0.9 m along y from the giver."""
    return ArmIk(load_hand_description(LEFT_HAND), load_arm_description(models_dir() / "arms" / "ur5e.yaml"),
                 RigidTransform([0.0, 0.9, 0.0]), RigidTransform())


def handover_of(ik, left_ik, mesh, tolerance_m=None):
    """The handover plan of ``mesh`` between the right robot at the origin and the left at (0, 0.9), the
    taker's way in checked against the giver's hand (at ``tolerance_m``, when given)."""
    take_checker = GraspChecker(load_hand_description(LEFT_HAND), convex_decomposition(mesh),
                                other_hand=load_hand_description(HAND))
    if tolerance_m is not None:
        take_checker.tolerance_m = tolerance_m
    robots = [RobotTaskInput("right", ik, np.zeros(3)),
              RobotTaskInput("left", left_ik, np.array([0.0, 0.9, 0.0]), tasks.is_mirrored_hand(left_ik))]
    return plan_task(TaskConfig(name="handover"), 15.0, robots, standing(mesh), np.asarray(mesh.vertices),
                     checker=checker_for(mesh), take_checker=take_checker), take_checker


def test_the_checker_finds_the_other_hand_but_lets_it_hold_the_object():
    mesh = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    checker = GraspChecker(load_hand_description(LEFT_HAND), convex_decomposition(mesh),
                           other_hand=load_hand_description(HAND))
    X_WO, open_hand = RigidTransform([0.0, 0.0, 0.3]), np.zeros(6)
    X_WH = RigidTransform([0.0, 0.0, 0.6])                       # clear of the table and the object
    assert checker.penetration(X_WH, X_WO, open_hand) == (0.0, "")   # the other hand out of the way
    depth, what = checker.penetration(X_WH, X_WO, open_hand, other=(X_WH, open_hand))
    assert what == "other hand" and depth > 0.02
    assert checker.penetration(X_WH, X_WO, open_hand, other=(RigidTransform([0.0, 0.0, 1.0]), open_hand)) == (0.0, "")
    # The other hand in the object (it holds it) counts for nothing.
    assert checker.penetration(X_WH, X_WO, open_hand, other=(RigidTransform([0.0, 0.0, 0.28]), open_hand)) == (0.0, "")


def test_the_handovers_take_is_free_of_the_givers_hand(ik, left_ik):
    """The 8 cm box: the giver pinches it across its 80 mm (tilted); of the taker's grasps under it, the
    one across the giver's (its 120 mm side) comes in clear of the giver's hand, the one along the
    giver's fingers would go through them and is rejected, saying so."""
    mesh = trimesh.creation.box(extents=(0.12, 0.08, 0.05))
    plan, take_checker = handover_of(ik, left_ik, mesh)
    assert plan.failure is None, plan.failure
    assert plan.take.family == "under_pinch" and plan.take.width_m == pytest.approx(0.12, abs=1e-6)
    giver_fingers = plan.grasp.X_WH.rotation().matrix()[:, 2]
    assert abs(plan.take.approach_W @ giver_fingers) < 1e-9           # across the giver's fingers
    assert any("under_pinch" in r and "into the giver's hand on its way in" in r for r in plan.take_rejections), \
        plan.take_rejections
    assert plan.expectation["take"] == plan.take.describe()
    # The taker's way in, replayed against the giver's hand where it holds the object at the meeting
    # point, stays within the tolerance.
    t_met = next(t0 for name, t0, _ in plan.phases if name == "take")     # the giver at the meeting point
    X_give = next(w for w in plan.waypoints if abs(w.t - t_met) < 1e-9).X_WH["right"]
    X_WO_meet = X_give @ plan.grasp.X_WH.inverse() @ standing(mesh)
    holding = checker_for(mesh).contact_posture(plan.grasp.X_WH, standing(mesh), GraspParams().open_posture,
                                                GraspParams().closed_posture)
    depth, _ = take_checker.path_penetration([plan.take.X_WH_stage, plan.take.X_WH_pregrasp, plan.take.X_WH],
                                             X_WO_meet, GraspParams().open_posture,
                                             other=(X_give, holding))
    assert depth <= take_checker.tolerance_m


def _taker_posture_when_taken(plan):
    t_taken = next(t1 for name, _, t1 in plan.phases if name == "take")
    return plan.hand_q["left"].value(t_taken).ravel()


def test_a_take_across_more_than_the_pinch_opens_holds_the_object_on_the_palm_thumb_not_flexed(ik, left_ik):
    # The 120 x 80 x 50 mm box's only take clear of the giver is across its 120 mm: no finger reaches its
    # far side, and a flexed thumb pushed it off the palm when the giver let go (the shipped box's
    # handover: 0 of 5; with the thumb not flexed, 5 of 5).
    plan, _ = handover_of(ik, left_ik, trimesh.creation.box(extents=(0.12, 0.08, 0.05)))
    assert plan.take.width_m == pytest.approx(0.12, abs=1e-6)
    posture = _taker_posture_when_taken(plan)
    closed = np.array(GraspParams().closed_posture)
    np.testing.assert_allclose(posture[[0, 1, 2, 3, 5]], closed[[0, 1, 2, 3, 5]], atol=1e-9)
    assert posture[4] == pytest.approx(0.0, abs=1e-9)


def test_a_take_within_the_pinch_opening_comes_first_and_keeps_its_thumb(ik, left_ik):
    # A camera-like body 110 x 68 x 75 mm: the giver pinches its 68 mm; both takes are clear of the
    # giver, across its fingers (110 mm, proposed first) and along them (68 mm). The one the pinch
    # spans is taken, with the thumb flexed as the pinch closes it.
    plan, _ = handover_of(ik, left_ik, trimesh.creation.box(extents=(0.110, 0.068, 0.075)))
    assert plan.failure is None, plan.failure
    assert plan.take.width_m == pytest.approx(0.068, abs=1e-6), plan.expectation["take"]
    assert not plan.take_rejections, plan.take_rejections           # the wider one was feasible too
    assert _taker_posture_when_taken(plan)[4] == pytest.approx(GraspParams().closed_posture[4], abs=1e-9)


def test_take_closed_posture_unflexes_the_thumb_only_beyond_the_opening():
    from vitadrake.sim.grasps import OPENING_M, take_closed_posture

    closed = (1.2, 1.2, 1.2, 1.2, 0.5, -1.6)
    high = OPENING_M["top_pinch"][1]
    for width, thumb in ((high, 0.5), (high + 0.001, 0.0), (0.03, 0.5)):
        take = types.SimpleNamespace(width_m=width)
        np.testing.assert_allclose(take_closed_posture(take, closed), closed[:4] + (thumb, -1.6))


def test_a_handover_with_no_take_clear_of_the_giver_is_a_failed_plan(ik, left_ik):
    mesh = trimesh.creation.box(extents=(0.12, 0.08, 0.05))
    plan, _ = handover_of(ik, left_ik, mesh, tolerance_m=-1.0)    # every way in "collides"
    assert "no feasible grasp for the taker: the taker's under_pinch" in plan.failure, plan.failure
    for t in (0.0, 7.0, 15.0):                     # nothing moves
        np.testing.assert_allclose(plan.arm_q["left"].value(t).ravel(), UR5E_HOME)
        np.testing.assert_allclose(plan.arm_q["right"].value(t).ravel(), UR5E_HOME)


def test_every_family_is_proposed_from_each_side_that_does_not_face_the_robot():
    mesh = trimesh.creation.box(extents=(0.05, 0.04, 0.08))
    candidates = propose_grasps(standing(mesh, yaw_deg=0.0), np.asarray(mesh.vertices), np.zeros(3), GraspParams())
    # The hole pinch only where a hole is (test_the_hole_pinch_takes_a_wall_with_a_gap_behind_it).
    families = [f for f in GRASP_FAMILIES if f != "hole_pinch"]
    assert {c.family for c in candidates} == set(families)
    for family in families:
        # The side pinch from each side twice: level, and with its fingers pitched down.
        sides = [c for c in candidates if c.family == family and (family != "side_pinch" or c.pitch_rad == 0.0)]
        # From the base at the origin the object at (0.5, 0.2) is approached along +x and +y; -x and -y
        # (cosines -0.93 and -0.37 with the base-to-object direction) would reach back towards the robot.
        np.testing.assert_allclose(sorted(c.alignment for c in sides), [0.371391, 0.928477], atol=1e-6)
        np.testing.assert_allclose(sorted(tuple(np.round(c.approach_W, 9)) for c in sides), [(0, 1, 0), (1, 0, 0)],
                                   atol=1e-9)
    pitched = [c for c in candidates if c.family == "side_pinch" and c.pitch_rad != 0.0]
    assert len(pitched) == 2 and all(c.pitch_rad == pytest.approx(np.deg2rad(35.0)) for c in pitched)


def test_an_unknown_grasp_family_is_refused_naming_the_field():
    from vitadrake.scenario import validate_scenario

    scenario = load_scenario(None, scenario_text="{task: {name: pick, grasp: hook_grip}}")
    with pytest.raises(ValueError, match=r"'task.grasp': 'hook_grip' is not a grasp family; known: auto, top_pinch"):
        validate_scenario(scenario)
    assert validate_scenario(load_scenario(None, scenario_text="{task: {name: pick, grasp: tilted_pinch}}"))


def test_a_low_puck_is_picked_with_the_tilted_pinch(tmp_path):
    """End to end in the simulator: the 4 cm puck the top pinch could not reach is lifted and carried."""
    task = simulated(trimesh.creation.cylinder(radius=0.02, height=0.04, sections=48), tmp_path)["task_success"]
    assert task["success"], task
    assert task["grasp"].startswith("tilted_pinch") and task["lift_m"] > 0.15


def test_a_slab_too_thin_for_the_tilted_pinch_is_picked_with_the_edge_pinch(ik):
    """15 mm: the tilted pinch's thumb or fingertips would go into the table; moved back along its fingers
    the pinch fits. 12 mm: no shift within the opening lands two fingers on it, and the plan says so."""
    plan = plan_of(ik, trimesh.creation.box(extents=(0.10, 0.06, 0.015)))
    assert plan.failure is None and plan.grasp.family == "edge_pinch", plan.grasp_rejections
    assert any(r.startswith("tilted_pinch") and "into the table" in r for r in plan.grasp_rejections)
    thinner = plan_of(ik, trimesh.creation.box(extents=(0.10, 0.06, 0.012)))
    assert thinner.failure.startswith("no feasible grasp: ")
    assert "fewer than 2 of the closing fingers come to rest on the object before the table" in thinner.failure


def test_a_low_slab_is_held_where_it_stands_by_the_edge_pinch(tmp_path):
    """End to end in the simulator, the grasp task: the tilted pinch's fingers would stop on the table
    beside the 26 mm slab and never touch it; the edge pinch's land on it and hold it."""
    metrics = simulated(trimesh.creation.box(extents=(0.10, 0.05, 0.026)), tmp_path, "sim_grasp.yaml")
    task = metrics["task_success"]
    assert task["success"], task
    assert task["grasp"].startswith("edge_pinch") and "24 mm back" in task["grasp"]
    assert metrics["touch"]["frames_with_contact"] > 0       # the taxels felt it on the table


@pytest.mark.parametrize("task", ["pick", "grasp"])
@pytest.mark.parametrize("name", OBJECTS)
def test_every_shipped_object_gets_a_feasible_grasp_where_the_pick_stands_it(name, task, ik):
    """Each shipped object at the shipped pick's nominal place (0.5, 0.2) on the table: a grasp is found
    and the arm's motion solved, of the family measured (the wide and the low ones tilted; in the grasp
    task, whose hand holds where it closed, the low and narrow ones' tilted pinch is a scoop: edge)."""
    from vitadrake.geometry.descriptions import load_object_description
    from vitadrake.geometry.mesh_io import load_mesh

    desc = load_object_description(models_dir() / "objects" / name / f"{name}.yaml")
    mesh = load_mesh(desc.mesh_path(), scale=desc.scale)       # as the simulator loads it
    plan = plan_task(TaskConfig(name=task), 8.0, [RobotTaskInput("right", ik, np.zeros(3))],
                     standing(mesh, yaw_deg=0.0), np.asarray(mesh.vertices), checker=checker_for(mesh))
    assert plan.failure is None, plan.failure
    tilted = {"mug", "box", "tape_roll", "tin", "stapler", "soap_bar", "block"}
    edge = {"stapler", "soap_bar", "block"} if task == "grasp" else set()
    expected = "edge_pinch" if name in edge else "tilted_pinch" if name in tilted else "top_pinch"
    assert plan.grasp.family == expected, plan.grasp.describe()


def wrap_of(mesh, mirrored=False, yaw_deg=0.0):
    X_WO = standing(mesh, yaw_deg=yaw_deg)
    params = dataclasses.replace(GraspParams(), center_x_m=0.015) if mirrored else GraspParams()
    return X_WO, propose_grasps(X_WO, np.asarray(mesh.vertices), np.zeros(3), params, ("power_wrap",), mirrored)


@pytest.mark.parametrize("mirrored", [False, True])
def test_the_power_wrap_puts_the_palm_on_the_side_and_the_fingers_round_it(mirrored):
    """A 6 cm tall cylinder's wrap from +x: the palm faces +x against its side at the box centre's
    height, the fingers run horizontally across the approach, either hand's thumb below them; the hand
    comes in horizontally from 10 cm back and closes its fingers near their limit."""
    mesh = trimesh.creation.cylinder(radius=0.03, height=0.16, sections=48)
    X_WO, wraps = wrap_of(mesh, mirrored)
    wrap = next(c for c in wraps if np.allclose(c.approach_W, [1.0, 0.0, 0.0]))
    R = wrap.X_WH.rotation().matrix()
    np.testing.assert_allclose(R[:, 1], [1.0, 0.0, 0.0], atol=1e-9)              # palm normal: the approach
    assert abs(R[2, 2]) < 1e-9                                                   # fingers horizontal
    thumb_side = R[:, 0] if mirrored else -R[:, 0]                               # the thumb's side of the hand
    np.testing.assert_allclose(thumb_side, [0.0, 0.0, -1.0], atol=1e-9)          # ... is down
    # The palm's front face (palm_front_y_m along H's y) on the near side of the cylinder, at its height.
    p_W = wrap.X_WH.translation()
    palm_x = p_W[0] + GraspParams().palm_front_y_m
    assert palm_x == pytest.approx(X_WO.translation()[0] - 0.03, abs=1e-3)
    # center_x_m puts the object's centre 15 mm to the thumb's side of the hand base: the base 15 mm above it.
    assert p_W[2] == pytest.approx(0.08 + 0.015, abs=1e-6)
    np.testing.assert_allclose(wrap.X_WH_pregrasp.translation() - p_W, [-0.10, 0.0, 0.0], atol=1e-9)
    assert wrap.width_m == pytest.approx(0.06, abs=1e-3)
    assert wrap.closed_posture[:4] == (1.7,) * 4 and wrap.closed_posture[4:] == GraspParams().closed_posture[4:]


def test_a_tall_body_too_wide_for_every_pinch_is_wrapped(ik):
    """9.5 cm across and 16 cm tall: wider than the pinches open, so the power wrap (20-100 mm) is the grasp;
    11 cm is refused by it too, saying so, and a square prism by its diagonal; a 9 cm tall one is too
    low for it (the wrist would be under the arm's 7 cm above the table)."""
    plan = plan_of(ik, trimesh.creation.cylinder(radius=0.0475, height=0.16, sections=48))
    assert plan.failure is None and plan.grasp.family == "power_wrap", plan.grasp_rejections
    assert any(r.startswith("tilted_pinch") and "outside the tilted_pinch's opening" in r
               for r in plan.grasp_rejections)
    np.testing.assert_allclose(plan.hand_q["right"].value(plan.phases[2][2]).ravel()[:4], 1.7)   # closed: settle's end
    # The grasp task, which holds the hand where it closed, takes it too: its fingers close on the body.
    held = plan_of(ik, trimesh.creation.cylinder(radius=0.0475, height=0.16, sections=48), task="grasp")
    assert held.failure is None and held.grasp.family == "power_wrap", held.grasp_rejections
    wider = plan_of(ik, trimesh.creation.cylinder(radius=0.055, height=0.16, sections=48))
    assert "the object is 110 mm across at its widest (horizontally), more than the power_wrap closes" in wider.failure
    # A square prism's corners (the wrap named: the pinches take these): 70 mm is 99 mm across its diagonal
    # and wrapped; 80 mm, 113, is not.
    prism = plan_of(ik, trimesh.creation.box(extents=(0.07, 0.07, 0.15)), grasp="power_wrap")
    assert prism.failure is None and prism.grasp.family == "power_wrap"
    assert "113 mm across at its widest" in plan_of(ik, trimesh.creation.box(extents=(0.08, 0.08, 0.15)),
                                                    grasp="power_wrap").failure
    low = plan_of(ik, trimesh.creation.cylinder(radius=0.0475, height=0.09, sections=48))
    assert "too low for the power wrap: the hand would ride" in low.failure


def test_a_tall_body_too_wide_for_every_pinch_is_picked_with_the_power_wrap(tmp_path):
    """End to end in the simulator: the 9.5 cm wide, 16 cm tall cylinder is wrapped, lifted and carried."""
    task = simulated(trimesh.creation.cylinder(radius=0.0475, height=0.16, sections=48), tmp_path)["task_success"]
    assert task["success"], task
    assert task["grasp"].startswith("power_wrap") and task["lift_m"] > 0.15


def tube(outer, wall, height):
    """An open tube (a bore along z), centred."""
    m = trimesh.boolean.difference([trimesh.creation.cylinder(radius=outer, height=height, sections=64),
                                    trimesh.creation.cylinder(radius=outer - wall, height=2 * height, sections=64)],
                                   engine="manifold")
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


def open_box(extents, wall):
    """A box open at the top (walls and bottom ``wall`` thick), centred."""
    cavity = trimesh.creation.box(extents=(extents[0] - 2 * wall, extents[1] - 2 * wall, extents[2]))
    cavity.apply_translation([0.0, 0.0, wall])
    m = trimesh.boolean.difference([trimesh.creation.box(extents=extents), cavity], engine="manifold")
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


def test_the_line_through_a_tube_crosses_its_two_walls():
    from vitadrake.sim.grasps import solid_intervals

    m = tube(0.04, 0.01, 0.10)
    X_WO = RigidTransform([0.5, 0.2, 0.05])
    intervals = solid_intervals(m, X_WO, [0.5, 0.2, 0.05], np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(intervals, [(-0.04, -0.03), (0.03, 0.04)], atol=2e-4)   # 64-gon: 0.1 mm inside
    assert solid_intervals(m, X_WO, [0.5, 0.2, 0.2], np.array([1.0, 0.0, 0.0])) == []     # above it: none


def test_the_hole_pinch_takes_a_wall_with_a_gap_behind_it(ik):
    """An open box 13 x 10 x 8 cm (6 mm walls): wider than every other family holds, so the wall round its
    cavity is pinched, thumb outside and fingertips in; a solid box of the same size gets no hole pinch;
    without the mesh's faces nothing is proposed; a tube whose wall is 25 mm is refused by its opening."""
    box = open_box((0.13, 0.10, 0.08), 0.006)
    X_WO = standing(box)
    plan = plan_of(ik, box)
    assert plan.failure is None and plan.grasp.family == "hole_pinch", plan.grasp_rejections
    assert plan.grasp.width_m == pytest.approx(0.006, abs=5e-4)
    assert any("164 mm across at its widest" in r for r in plan.grasp_rejections)     # the wrap's
    params = GraspParams()
    solid = trimesh.creation.box(extents=(0.13, 0.10, 0.08))
    assert propose_grasps(standing(solid), np.asarray(solid.vertices), np.zeros(3), params, ("hole_pinch",),
                          faces_O=np.asarray(solid.faces)) == []
    assert propose_grasps(X_WO, np.asarray(box.vertices), np.zeros(3), params, ("hole_pinch",)) == []
    thick = tube(0.05, 0.025, 0.10)
    plan = plan_of(ik, thick, grasp="hole_pinch")
    assert "25 mm, is outside the hole_pinch's opening (3-20 mm)" in plan.failure


@pytest.mark.parametrize("mirrored", [False, True])
def test_the_side_pinch_is_the_top_pinch_rolled_onto_the_objects_side(mirrored):
    """A 4 x 4 x 12 cm box approached along +x: the palm against its side, facing across the approach
    (either hand's thumb below its fingers), the fingers horizontal along the approach, the object's near
    side just beyond the thumb's pad and its side on the palm's front face; the pitched one points its
    fingers 35 degrees down, turned about the palm's normal; both come straight down from 10 cm above."""
    mesh = trimesh.creation.box(extents=(0.04, 0.04, 0.12))
    X_WO = standing(mesh, yaw_deg=0.0)
    params = dataclasses.replace(GraspParams(), center_x_m=0.015) if mirrored else GraspParams()
    side = [c for c in propose_grasps(X_WO, np.asarray(mesh.vertices), np.zeros(3), params, ("side_pinch",), mirrored)
            if np.allclose(c.approach_W, [1.0, 0.0, 0.0])]
    level, pitched = sorted(side, key=lambda c: c.pitch_rad)
    R = level.X_WH.rotation().matrix()
    palm_normal = np.array([0.0, 1.0, 0.0]) if mirrored else np.array([0.0, -1.0, 0.0])
    np.testing.assert_allclose(R[:, 1], palm_normal, atol=1e-9)                 # across the approach
    np.testing.assert_allclose(R[:, 2], [1.0, 0.0, 0.0], atol=1e-9)             # fingers along it
    thumb_side = R[:, 0] if mirrored else -R[:, 0]
    np.testing.assert_allclose(thumb_side, [0.0, 0.0, -1.0], atol=1e-9)
    c_W = X_WO.translation()
    p_H = level.X_WH.inverse().multiply(c_W)          # the box centre in the hand's frame
    assert p_H[1] == pytest.approx(params.palm_front_y_m + 0.02, abs=1e-9)       # its side on the palm
    assert p_H[2] == pytest.approx(params.near_side_z_m + 0.02, abs=1e-9)        # near side beyond the thumb
    assert p_H[0] == pytest.approx(params.center_x_m, abs=1e-9)
    R = pitched.X_WH.rotation().matrix()
    np.testing.assert_allclose(R[:, 1], palm_normal, atol=1e-9)
    np.testing.assert_allclose(R[:, 2], [np.cos(np.deg2rad(35.0)), 0.0, -np.sin(np.deg2rad(35.0))], atol=1e-9)
    for c in (level, pitched):
        np.testing.assert_allclose(c.X_WH_pregrasp.translation() - c.X_WH.translation(), [0.0, 0.0, 0.10], atol=1e-9)
        assert c.width_m == pytest.approx(0.04, abs=1e-9) and c.closed_posture is None


def test_the_side_pinch_is_taken_level_on_a_tall_body_pitched_on_a_lower_one_and_refused_when_too_wide(ik):
    """Named: a 12 cm tall box 4 cm square is side-pinched level; a 10 cm tall cylinder would hold the
    level hand 6.5 cm high, under the wrist's 7 cm, so its pitched one is taken; a prism 80 mm square is
    wider than the side pinch opens (75 mm: 80 mm prisms dropped in the simulator)."""
    plan = plan_of(ik, trimesh.creation.box(extents=(0.04, 0.04, 0.12)), grasp="side_pinch")
    assert plan.failure is None and plan.grasp.family == "side_pinch" and plan.grasp.pitch_rad == 0.0
    assert plan.grasp.describe() == "side_pinch from [0.98, 0.17] (width 40 mm)"
    plan = plan_of(ik, trimesh.creation.cylinder(radius=0.025, height=0.10, sections=48), grasp="side_pinch")
    assert plan.failure is None and plan.grasp.pitch_rad == pytest.approx(np.deg2rad(35.0)), plan.grasp_rejections
    assert plan.grasp.describe().endswith("(width 50 mm, fingers 35 degrees down)")
    assert any("too low for the side pinch: the hand would ride 6.5 cm high" in r for r in plan.grasp_rejections)
    wide = plan_of(ik, trimesh.creation.box(extents=(0.08, 0.08, 0.12)), grasp="side_pinch")
    assert "80 mm, is outside the side_pinch's opening (15-75 mm)" in wide.failure


def test_the_level_side_pinch_is_refused_where_its_thumb_would_not_reach_the_object(ik):
    """The level side pinch's thumb stands out in front of the palm: on a cylinder 36 mm across (the
    shipped bottle's body) it closes touching nothing, and the pinch is refused saying so, the pitched
    one taken; a box 30 mm square (30 mm deep across the approach) is within the thumb's reach and keeps
    the level one."""
    thin = plan_of(ik, trimesh.creation.cylinder(radius=0.018, height=0.14, sections=48), grasp="side_pinch")
    assert thin.failure is None and thin.grasp.pitch_rad > 0.0
    assert any("the closing thumb would not reach the object's near side (none)" in r for r in thin.grasp_rejections)
    deep = plan_of(ik, trimesh.creation.box(extents=(0.03, 0.03, 0.12)), grasp="side_pinch")
    assert deep.failure is None and deep.grasp.pitch_rad == 0.0, deep.grasp_rejections
    assert deep.grasp.describe() == "side_pinch from [0.98, 0.17] (width 30 mm)"


def test_a_domed_body_is_picked_with_the_side_pinch_named(tmp_path):
    """End to end in the simulator: a capsule 4 cm across and 12 cm tall, its top a dome, is pinched by
    its middle from the side, lifted and carried: with the fingers pitched down, since the level pinch's
    thumb would not reach its near side (the shipped bottle, 36 mm across, was not lifted at any of seeds
    0-4 by the level one, which was taken before that check)."""
    mesh = trimesh.creation.capsule(height=0.08, radius=0.02, count=[24, 24])
    task = simulated(mesh, tmp_path, grasp="side_pinch")["task_success"]
    assert task["success"], task
    assert task["grasp"].startswith("side_pinch") and "fingers 35 degrees down" in task["grasp"]
    assert task["lift_m"] > 0.15


def test_the_power_wrap_refuses_a_side_that_leans(ik):
    """A cone 98 mm at its foot and 72 at its top leans 6 degrees: refused with the reason (it was pushed
    away as the hand lifted); the shipped bottle, whose side is upright where the palm holds it, is not."""
    cone = trimesh.creation.revolve(np.array([[0, 0], [0.049, 0], [0.036, 0.13], [0, 0.13]]), sections=64)
    cone.apply_translation(-cone.bounds.mean(axis=0))
    plan = plan_of(ik, cone, grasp="power_wrap")
    assert "the object's side leans 6 degrees from upright where the power wrap holds it (at most 3" in plan.failure
    from vitadrake.geometry.descriptions import load_object_description
    from vitadrake.geometry.mesh_io import load_mesh

    desc = load_object_description(models_dir() / "objects" / "bottle" / "bottle.yaml")
    bottle = load_mesh(desc.mesh_path(), scale=desc.scale)
    plan = plan_of(ik, bottle, grasp="power_wrap")
    assert plan.failure is None and plan.grasp.family == "power_wrap"


def test_an_open_box_too_wide_for_every_other_grasp_is_picked_by_its_wall(tmp_path):
    """End to end in the simulator: the open box's wall is pinched, and the box lifted and carried."""
    task = simulated(open_box((0.13, 0.10, 0.08), 0.006), tmp_path)["task_success"]
    assert task["success"], task
    assert task["grasp"].startswith("hole_pinch") and task["lift_m"] > 0.15


def test_how_far_the_hand_goes_into_the_table_is_its_depth_below_the_top():
    # The open hand pointing straight down onto the table, well away from the object, lowered 1 cm at a
    # time. Drake's (FCL's) depth of a fingertip cylinder deep in the table's box was no depth at all:
    # "would go 483.5 mm into the table", the table being 100 mm thick.
    checker = checker_for(trimesh.creation.box(extents=(0.04, 0.04, 0.04)))
    X_WO = RigidTransform([0.5, 0.2, 0.02])
    down = RotationMatrix.MakeXRotation(np.pi)        # H's z (the fingers) along -W's z
    open_hand = GraspParams().open_posture
    heights = np.arange(0.20, 0.115, -0.01)          # the fingertips from above the top to 6 cm into it
    depths = []
    for z in heights:
        depth, what = checker.penetration(RigidTransform(down, [0.0, 0.2, z]), X_WO, open_hand)
        depths.append(depth)
        assert what in ("table", "")
    depths = np.array(depths)
    touching = depths > 0.002
    assert touching.sum() >= 4 and depths.max() < 0.1
    # Each centimetre lower is a centimetre deeper.
    np.testing.assert_allclose(np.diff(depths[touching]), 0.01, atol=1e-6)


def test_the_pick_refuses_a_hand_that_closes_on_air(ik):
    # The pick took a tilted pinch across the bracket's 4 cm whose digits all closed touching nothing
    # (['none', 'none', 'none', 'none', 'none', 'fixed']): the task failed, lift 0.0 cm.
    bracket, p = make_l_bracket_mesh(), GraspParams()
    plan = plan_of(ik, bracket)
    assert plan.failure is None, plan.grasp_rejections
    assert any("the closing fingers would touch neither the object nor the table" in r for r in plan.grasp_rejections), \
        plan.grasp_rejections
    rest = checker_for(bracket).closing_contacts(plan.grasp.X_WH, standing(bracket), p.open_posture,
                                                 closed_posture_of(plan.grasp, p))
    assert {"object", "table"} & set(rest), (plan.grasp.describe(), rest)

"""Scripted manipulation tasks: end-effector waypoints and hand closures, turned into joint trajectories.

A task is a timeline of *waypoints*, each a time, a pose of every robot's hand base H in W and a hand
posture (the hand's actuated joints in its command order: index, middle, ring, pinky, thumb flexor,
thumb rotator). ``plan_task`` builds it from the scenario and the object's initial pose, then solves
each arm's joint angles along it with :class:`~vitadrake.sim.arm_ik.ArmIk` (straight end-effector
segments, densified; chains of them anchored at their lowest pose, see ``_solve_chain``) and returns a
:class:`TaskPlan`: per robot, a ``PiecewisePolynomial`` of the arm's desired joint angles and one of the
hand's, which the station feeds to the plant's PD controllers as ``[q_d; v_d]``. Nothing holds the
object but contact: it is a free body, and the hands close on it under PD control with a bounded grip
torque (vitadrake.sim.scene).

The first robot's grasp is chosen from the object's mesh by vitadrake.sim.grasps (``plan_grasps``: a
top, tilted or edge pinch from one side of the object's box, a power wrap round its side or a pinch of
the wall round a hole, checked against the hand's opening, the arm's reach and IK, and collisions on the
approach, and for the grasp task against a scoop, ranked); ``task.grasp`` may name a family. The grasp's
numbers are task parameters (``vitadrake.sim.task_vocabulary.GRASP_PARAMETERS``). A left hand (thumb at
+x: ``is_mirrored_hand``) uses the mirror image.

Tasks (``TaskConfig.name``) and their parameters (``TaskConfig.parameters``, SI units; unknown names
are errors; defaults in ``vitadrake.sim.task_vocabulary.TASK_PARAMETERS``):

- ``grasp``: approach (``approach_s``), close (``close_s``), hold for the rest of the duration.
- ``pick``: grasp, lift by ``lift_height_m`` (0.18) in ``lift_s``, carry sideways (across the approach)
  by ``carry_m`` (0.15) in ``carry_s``, with ``return_s`` > 0 (default 0: off) carry it back to the
  lifted pose in that time, turned by ``return_turn_deg`` (default 0) on the way about the vertical
  through the object frame's origin (its centre), hold. Success needs a rise of at least ``min_lift_m`` (0.15). A carry that
  would bring the object within ``CARRY_CLEARANCE_M`` of the carrying arm (vitadrake.sim.carry_check)
  goes the other way, else is cut short (``_plan_clear_of_the_arm``).
- ``handover``: the first robot grasps the object and lifts it to the meeting point (between the two
  bases, ``meet_forward_m`` ahead of them, ``meet_height_m`` high); the second comes up under it palm up
  (staged ``stage_back_m`` back along its fingers so its arm never sweeps through the object), stops
  ``taker_clearance_m`` short of its bottom and pinches it across the faces the first hand leaves free
  (the first of vitadrake.sim.grasps' ``plan_takes``: across the giver's fingers, else along them, its
  way in clear of the giver's hand);
  the first hand opens (thumb swung out) in ``release_s`` and withdraws ``withdraw_m`` up; the second
  holds. Needs two robots.
- ``static``: the robots stay at home; the object rests on the table, unoccluded (the control scene on
  which refinement must change nothing).

A hand pose farther from its robot than the arm reaches at all is refused before planning (ValueError
naming ``objects[0].X_WO_initial`` or ``task.parameters``). An object with no feasible grasp (wider than
the hand opens on every side, every grasp colliding or out of IK's reach), or a plan whose arm motion IK
cannot solve for any of the best grasps (a pose against a joint limit), is not an error: the plan keeps
every robot at home for the whole duration, the object stays where it stands, and ``TaskPlan.failure``
says why; the episode reports a failed task with that reason.

Success (``TaskPlan.expectation``, judged by vitadrake.eval.episode at the end of the run): ``static``:
the object moved less than 5 mm; ``grasp``: it touches the grasping hand; ``pick``: it is held and rose
at least ``min_lift_m``; ``handover``: it is held by the second hand, no longer touches the first and is
at least ``min_height_m`` above where it started.
"""

from __future__ import annotations

import dataclasses
from typing import Dict, List, Optional

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.trajectories import PiecewisePolynomial

from vitadrake.sim.arm_ik import ArmIk, IkError, interpolate_pose
from vitadrake.sim.carry_check import CarryChecker
from vitadrake.sim.grasps import (GraspCandidate, GraspChecker, GraspParams, closed_posture_of, object_box_O, offset,
                                  plan_grasps, plan_takes, propose_grasps, propose_takes, take_closed_posture)
from vitadrake.sim.task_vocabulary import GRASP_FAMILIES, check_families, task_parameters

# How a failure that lists every grasp tried (each "<grasp>: <why it was rejected>", joined by "; ")
# begins; vitadrake.eval.episode prints such a list one grasp to a line.
NO_GRASP = "no feasible grasp: "
NO_GRASP_PLANNED = "no feasible grasp could be planned: "
NO_TAKE = "no feasible grasp for the taker: "
REJECTION_LISTS = (NO_GRASP, NO_GRASP_PLANNED, NO_TAKE)

# UR5e home: elbow up, wrist pointing the tool down and forward (joint order of ur_rtde).
UR5E_HOME = np.array([np.pi, -1.75, 1.85, -1.7, -1.5708, 0.0])


@dataclasses.dataclass
class Waypoint:
    t: float
    X_WH: Dict[str, RigidTransform]         # per robot name
    hand: Dict[str, np.ndarray]             # per robot name, actuated hand joints (command order)
    straight: bool = True                   # follow a straight end-effector segment to this waypoint


@dataclasses.dataclass
class TaskPlan:
    name: str
    duration_s: float
    arm_q: Dict[str, PiecewisePolynomial]   # per robot: arm joints (descriptor order)
    hand_q: Dict[str, PiecewisePolynomial]  # per robot: actuated hand joints (command order)
    phases: List[tuple]                     # (name, t_start, t_end)
    expectation: dict                       # what success means, see the module docstring
    waypoints: List[Waypoint] = dataclasses.field(default_factory=list)
    # Why the arm motion could not be solved (IkError), None when it was: the robots then hold their
    # home posture for the whole duration (``arm_q``, ``hand_q``) and the object is left where it stands;
    # ``waypoints`` keep what was asked for.
    failure: Optional[str] = None
    # The giver's grasp (vitadrake.sim.grasps; None for ``static``) and why the grasps ranked before it,
    # or left out, were not taken.
    grasp: Optional[GraspCandidate] = None
    grasp_rejections: List[str] = dataclasses.field(default_factory=list)
    # A handover's take (the taker's grasp, vitadrake.sim.grasps.propose_takes) and why the takes before
    # it were not taken.
    take: Optional[GraspCandidate] = None
    take_rejections: List[str] = dataclasses.field(default_factory=list)
    # Why the plan failed when the carried object would hit the carrying arm (CarryChecker), else None.
    carry_hit: Optional[str] = None
    # When that was in a pick's carry: the share of the carry done by then.
    carry_share: Optional[float] = None


def _same(X_a: RigidTransform, X_b: RigidTransform) -> bool:
    return bool(np.allclose(X_a.GetAsMatrix4(), X_b.GetAsMatrix4(), atol=1e-9))


def _solve_chain(ik: ArmIk, poses: List[RigidTransform], q_seed: np.ndarray, samples: int) -> List[np.ndarray]:
    """IK along a chain of poses joined by straight segments: per segment, the densified samples
    (``samples`` of them; one when the pose does not change). The chain is anchored at its lowest pose,
    the one nearest the table and so the most constrained, solved first from ``q_seed``; the rest is
    solved outwards from it, so the whole chain stays on the branch that reaches the anchor (solving
    from the top down can pick a branch that dead-ends above the object). Returns [q at poses[0]] +
    one array of samples per segment."""
    anchor = int(np.argmin([X.translation()[2] for X in poses]))
    q_at = {anchor: ik.nearest_equivalent(ik.solve(poses[anchor], q_seed), q_seed)}
    segments = {}
    for i in range(anchor, len(poses) - 1):                     # forwards from the anchor
        path = (np.array([q_at[i]]) if _same(poses[i], poses[i + 1])
                else ik.solve_path(poses[i], poses[i + 1], q_at[i], samples=samples))
        segments[i], q_at[i + 1] = path, path[-1]
    for i in range(anchor, 0, -1):                              # backwards to the chain's start
        if _same(poses[i], poses[i - 1]):
            back = np.array([q_at[i]])
        else:
            back = ik.solve_path(poses[i], poses[i - 1], q_at[i], samples=samples)
        q_at[i - 1] = back[-1]
        # The segment i-1 -> i, forwards: the backward samples reversed, ending at q_at[i].
        segments[i - 1] = np.vstack([back[:-1][::-1], [q_at[i]]]) if len(back) > 1 else np.array([q_at[i]])
    return [q_at[0]] + [segments[i] for i in range(len(poses) - 1)]


def trajectories(waypoints: List[Waypoint], iks: Dict[str, ArmIk], q_home: Dict[str, np.ndarray],
                 samples_per_segment: int = 6):
    """Arm and hand PiecewisePolynomials through ``waypoints``. Waypoints joined by straight segments
    form chains solved by ``_solve_chain``; a waypoint reached by a joint-space move (``straight``
    False) starts a new chain, seeded by the previous chain's last posture."""
    arm_q, hand_q = {}, {}
    starts = [0] + [i for i in range(1, len(waypoints)) if not waypoints[i].straight]
    bounds = list(zip(starts, starts[1:] + [len(waypoints)]))
    for name, ik in iks.items():
        times, qs = [], []
        seed = q_home[name]
        for first, stop in bounds:
            chain = waypoints[first:stop]
            try:
                solved = _solve_chain(ik, [w.X_WH[name] for w in chain], seed, samples_per_segment)
            except IkError as error:
                raise IkError(f"robot {name!r}, between t = {chain[0].t:.2f} and {chain[-1].t:.2f} s: {error}") from None
            # A chain's first posture: reached from the previous chain by a joint-space move.
            times.append(chain[0].t)
            qs.append(solved[0])
            for a, b, path in zip(chain[:-1], chain[1:], solved[1:]):
                for j, q in enumerate(path):
                    times.append(a.t + (b.t - a.t) * (j + 1) / len(path))
                    qs.append(q)
            seed = qs[-1]
        arm_q[name] = PiecewisePolynomial.CubicShapePreserving(np.array(times), np.array(qs).T, True)
        hand_times = np.array([w.t for w in waypoints])
        hand_values = np.array([w.hand[name] for w in waypoints]).T
        hand_q[name] = PiecewisePolynomial.FirstOrderHold(hand_times, hand_values)
    return arm_q, hand_q


# ---------------------------------------------------------------------------------------------------
# Task scripts

def grasp_params_of(params: dict, base: "GraspParams" = None) -> "GraspParams":
    """GraspParams with the task's grasp parameters (``GRASP_PARAMETERS`` names) applied."""
    base = base or GraspParams()
    fingers = params["finger_close_rad"]
    closed = (fingers, fingers, fingers, fingers, params["thumb_flex_rad"], params["thumb_rotation_rad"])
    opened = tuple(base.open_posture[:5]) + (params["thumb_rotation_rad"],)
    return dataclasses.replace(base, closed_posture=closed, open_posture=opened, clearance_m=params["clearance_m"],
                               center_x_m=params["center_x_m"], near_side_z_m=params["near_side_z_m"],
                               wrap_close_rad=params["wrap_close_rad"])
# How still the object must stay in the static control, m.
STATIC_TOLERANCE_M = 0.005


@dataclasses.dataclass
class RobotTaskInput:
    """What the planner needs of one robot: its name, IK, base position, and whether its hand is the
    mirror image of the one ``GraspParams`` describes (a left Ability Hand: thumb at +x)."""

    name: str
    ik: ArmIk
    base_p_W: np.ndarray
    mirrored: bool = False


def is_mirrored_hand(ik: ArmIk) -> bool:
    """Whether the robot's hand is the mirror image of the right Ability Hand that GraspParams
    describes: its thumb's first link sits on the hand base's +x side (a left hand)."""
    plant = ik.plant
    if not plant.HasBodyNamed("thumb_L1", ik.hand_instance):
        return False
    X_WB = ik.hand_frame.CalcPoseInWorld(ik.context)
    X_WT = plant.GetBodyByName("thumb_L1", ik.hand_instance).EvalPoseInWorld(ik.context)
    return bool((X_WB.inverse() @ X_WT).translation()[0] > 0)


def _mirrored(grasp: GraspParams, mirrored: bool) -> GraspParams:
    return dataclasses.replace(grasp, center_x_m=-grasp.center_x_m) if mirrored else grasp


def plan_task(task, duration_s: float, robots: List[RobotTaskInput], X_WO: RigidTransform,
              vertices_O: np.ndarray, grasp: Optional[GraspParams] = None,
              checker: Optional[GraspChecker] = None, take_checker: Optional[GraspChecker] = None,
              faces_O: Optional[np.ndarray] = None, carry_checker: Optional[CarryChecker] = None) -> TaskPlan:
    """The plan of ``task`` (a ``TaskConfig``) for the object whose initial pose is ``X_WO`` and whose
    mesh vertices (in O) are ``vertices_O`` (and its triangles ``faces_O``, with which the hole pinch finds
    holes and the power wrap checks the side it holds: without them the one proposes nothing, the other
    does not check): the first robot grasps it (and, for a handover, gives it to the second); every other
    robot stays home. The grasp is the best of ``plan_grasps`` (families:
    ``task.grasp``; collisions on the approach checked with ``checker`` when given) whose whole arm motion
    IK solves, trying at most ``MAX_GRASP_TRIES`` in rank order; a handover's take is the first of
    ``plan_takes`` (its way in checked against the giver's hand with ``take_checker``, a checker of the
    taker's hand with the giver's as its other hand, when given). Raises ValueError for unknown parameters
    or grasp families, a duration too short for the script, a handover with fewer than two robots, or a
    hand pose farther from a robot than its arm can reach (``_check_reach``). When no grasp is feasible
    or the arm motion cannot be solved otherwise (IkError: a pose against a joint limit or the table, a
    wrist that cannot turn so), the plan holds every robot at home and says why in ``TaskPlan.failure``:
    a failed task, not an error."""
    params = task_parameters(task)
    families = grasp_families(task)
    if grasp is None:
        grasp = grasp_params_of(params) if "finger_close_rad" in params else GraspParams()
    if task.name == "handover" and len(robots) < 2:
        raise ValueError("scenario field 'robots': the handover task needs two robots (the first gives, the second "
                         f"takes); the scenario has {len(robots)}")
    if task.name == "static":
        return _plan_with(task, params, duration_s, robots, X_WO, vertices_O, grasp, None)
    giver = robots[0]
    grasp_giver = _mirrored(grasp, giver.mirrored)
    candidates = propose_grasps(X_WO, vertices_O, giver.base_p_W, grasp_giver, families, giver.mirrored, faces_O)
    # The grasp task holds the hand where it closed: a scoop (fingers stopped on the table, the object
    # caught only by a lift) never holds it there.
    ranked = plan_grasps(candidates, X_WO, grasp_giver, giver.ik, UR5E_HOME.copy(), checker,
                         hold_standing=task.name == "grasp")
    feasible = [c for c in ranked if c.rejected is None]
    rejections = [f"{c.describe()}: {c.rejected}" for c in ranked if c.rejected is not None]
    if not feasible:
        # Timed on the first proposal (every family proposes at least one: one of an object's box axes
        # is always horizontal), so that an object out of reach is still refused up front (ValueError);
        # anything else fails with the rejections as the reason.
        plan = _plan_with(task, params, duration_s, robots, X_WO, vertices_O, grasp, candidates[0],
                          failure=NO_GRASP + "; ".join(rejections))
        plan.grasp_rejections = rejections
        return plan
    for candidate in feasible[:MAX_GRASP_TRIES]:
        plan = _plan_clear_of_the_arm(task, params, duration_s, robots, X_WO, vertices_O, grasp, candidate,
                                      checker=checker, take_checker=take_checker, carry_checker=carry_checker)
        if plan.failure is None:
            break
        rejections.append(f"{candidate.describe()}: {plan.failure}")
    if plan.failure is not None:
        plan.failure = NO_GRASP_PLANNED + "; ".join(rejections)
    plan.grasp_rejections = rejections
    return plan


# How many feasible grasps plan_task tries, best first, before it reports a failed plan.
MAX_GRASP_TRIES = 3
# A pick's carry that would bring the object to the arm is cut this share of the carry short of where it
# would (the hit is found at 50 ms steps, and the object lags and slips in the hand).
CARRY_CUT_MARGIN = 0.1


def _plan_clear_of_the_arm(task, params, duration_s, robots, X_WO, vertices_O, grasp, candidate,
                           **checkers) -> TaskPlan:
    """``_plan_with`` on ``candidate``, and for a pick whose carry would bring the object within the
    carry checker's clearance of the arm (carried towards the robot's base, ``TaskPlan.carry_hit``): the
    same carry the other way, else the carry cut short of where it would meet the arm. What was given up
    and why is in the plan's ``expectation["carry"]`` (``task_success.carry``), or its failure."""
    plan = _plan_with(task, params, duration_s, robots, X_WO, vertices_O, grasp, candidate, **checkers)
    if plan.carry_hit is None or task.name != "pick" or params["carry_m"] <= 0:
        return plan
    given_up = [f"not {plan.expectation['carry']}: {plan.carry_hit}"]
    other = _plan_with(task, params, duration_s, robots, X_WO, vertices_O, grasp, candidate, carry_side=-1.0,
                       **checkers)
    if other.failure is None:
        other.expectation["carry"] += f" ({given_up[0]})"
        return other
    given_up.append(f"not the other way, {other.expectation['carry']}: {other.failure}")
    if plan.carry_share is not None and plan.carry_share > 2 * CARRY_CUT_MARGIN:
        cut = dict(params, carry_m=params["carry_m"] * (plan.carry_share - CARRY_CUT_MARGIN))
        short = _plan_with(task, cut, duration_s, robots, X_WO, vertices_O, grasp, candidate, **checkers)
        if short.failure is None:
            short.expectation["carry"] += (f", cut short from {params['carry_m'] * 100:.0f} cm ("
                                           + "; ".join(given_up) + ")")
            return short
        given_up.append(f"not cut short to {cut['carry_m'] * 100:.0f} cm: {short.failure}")
    plan.failure = "; ".join(given_up)
    return plan


def grasp_families(task) -> tuple:
    """The grasp families ``task.grasp`` allows: all of ``GRASP_FAMILIES`` for "auto", else the one named
    (ValueError naming the field for an unknown name)."""
    return GRASP_FAMILIES if task.grasp == "auto" else check_families([task.grasp])


def _plan_with(task, params, duration_s: float, robots: List[RobotTaskInput], X_WO: RigidTransform,
               vertices_O: np.ndarray, grasp: GraspParams, candidate: Optional[GraspCandidate],
               failure: Optional[str] = None, checker: Optional[GraspChecker] = None,
               take_checker: Optional[GraspChecker] = None, carry_checker: Optional[CarryChecker] = None,
               carry_side: float = 1.0) -> TaskPlan:
    """The plan of ``task`` on the giver's grasp ``candidate`` (None for ``static``); see ``plan_task``.
    With a ``failure`` already known, the timeline is checked but no arm motion is solved (nor a take
    checked): the plan holds every robot at home and says why. ``checker``, ``take_checker``,
    ``carry_checker``: see ``plan_task``. ``carry_side``: +1 carries a pick to the side
    ``z x approach``, -1 to the other."""
    homes = {r.name: UR5E_HOME.copy() for r in robots}
    X_home = {r.name: r.ik.hand_pose(homes[r.name]) for r in robots}
    rest = np.zeros(6)
    giver = robots[0]
    grasp_giver = _mirrored(grasp, giver.mirrored)
    open_hand = np.array(grasp_giver.open_posture, dtype=float)
    # A family may close its own way (the power wrap's fingers further than the pinches').
    closed = grasp_giver.closed_posture if candidate is None else closed_posture_of(candidate, grasp_giver)
    closed_hand = np.array(closed, dtype=float)
    # Each robot's timeline: (t, X_WH, hand posture, straight); robots without entries stay home.
    timeline: Dict[str, list] = {r.name: [(0.0, X_home[r.name], rest, True)] for r in robots}
    phases = []
    carry_window = None   # a pick's carry: (start, end), s
    expectation = {"task": task.name, "robot": giver.name}
    end = 0.0
    take, take_rejections = None, []
    if task.name == "static":
        phases.append(("rest", 0.0, duration_s))
        expectation["max_motion_m"] = STATIC_TOLERANCE_M
    else:
        approach = candidate.approach_W
        X_grasp, X_above = candidate.X_WH, candidate.X_WH_pregrasp
        t_above, t_at = 0.6 * params["approach_s"], params["approach_s"]
        t_closed = t_at + params["close_s"]
        t_settled = t_closed + 0.5
        timeline[giver.name] += [(t_above, X_above, open_hand, False), (t_at, X_grasp, open_hand, True),
                                 (t_closed, X_grasp, closed_hand, True), (t_settled, X_grasp, closed_hand, True)]
        phases += [("approach", 0.0, t_at), ("close", t_at, t_closed), ("settle", t_closed, t_settled)]
        end = t_settled
        expectation["held"] = True
        expectation["grasp"] = candidate.describe()
        if task.name == "pick":
            X_lifted = offset(X_grasp, [0.0, 0.0, params["lift_height_m"]])
            side = carry_side * np.cross([0.0, 0.0, 1.0], approach)    # sideways: across the approach
            X_carried = offset(X_lifted, params["carry_m"] * side)
            t_lifted = t_settled + params["lift_s"]
            t_carried = t_lifted + params["carry_s"]
            carry_window = (t_lifted, t_carried)
            timeline[giver.name] += [(t_lifted, X_lifted, closed_hand, True), (t_carried, X_carried, closed_hand, True)]
            phases += [("lift", t_settled, t_lifted), ("carry", t_lifted, t_carried)]
            expectation["min_lift_m"] = params["min_lift_m"]
            if params["carry_m"] > 0:
                expectation["carry"] = f"p_WH + {np.round(params['carry_m'] * side[:2], 3).tolist()} m"
            end = t_carried
            if params["return_s"] > 0:   # carried back to the lifted pose (out of a camera's view and back)
                X_returned = turned_about_vertical(X_lifted, (X_lifted @ X_grasp.inverse() @ X_WO).translation(),
                                                   np.radians(params["return_turn_deg"]))
                timeline[giver.name].append((t_carried + params["return_s"], X_returned, closed_hand, True))
                if params["return_turn_deg"] != 0 and "carry" in expectation:
                    expectation["carry"] += f", back turned {params['return_turn_deg']:g} deg about the vertical"
                phases.append(("return", t_carried, t_carried + params["return_s"]))
                end = t_carried + params["return_s"]
        if task.name == "handover":
            end, take, take_failure, take_rejections = _plan_handover(
                params, grasp, timeline, phases, expectation, robots, X_WO, vertices_O, X_grasp, closed_hand,
                open_hand, t_settled, checker, take_checker, check=failure is None)
            failure = failure or take_failure
    if duration_s < end - 1e-9:
        raise ValueError(f"scenario field 'duration_s': the {task.name} script needs at least {end:.2f} s, got "
                         f"{duration_s}")
    _check_reach(timeline, robots, phases)
    waypoints = _merge_timelines(timeline, robots, duration_s)
    if duration_s > end + 1e-6 and end > 0:
        phases.append(("hold", end, duration_s))
    if failure is None:
        try:
            arm_q, hand_q = trajectories(waypoints, {r.name: r.ik for r in robots}, homes)
        except IkError as error:
            failure = f"the arm's motion cannot be solved: {error}"
    carry_hit = carry_share = None
    if failure is None and carry_checker is not None and candidate is not None:
        # From the closed grasp until the giver lets go (the pick: to the end of its script).
        t_let_go = next((t0 for name, t0, _ in phases if name == "release"), end)
        hit = carry_checker.first_hit(arm_q[giver.name], X_grasp.inverse() @ X_WO, t_settled, t_let_go)
        if hit is not None:
            t_hit, distance, link = hit
            phase = next((p for p, t0, t1 in phases if t0 - 1e-9 <= t_hit <= t1 + 1e-9), "hold")
            carry_hit = (f"the object would come within {max(distance, 0.0) * 1000:.0f} mm of the arm's own {link} "
                         f"({phase}, t = {t_hit:.2f} s; it must keep {carry_checker.clearance_m * 1000:.0f} mm clear)")
            failure = carry_hit
            if carry_window is not None and carry_window[0] <= t_hit <= carry_window[1]:
                carry_share = (t_hit - carry_window[0]) / (carry_window[1] - carry_window[0])
    if failure is not None:
        return TaskPlan(task.name, duration_s, *_hold_home(homes, duration_s), [("hold", 0.0, duration_s)],
                        expectation, waypoints, failure=failure, grasp=candidate, take=take,
                        take_rejections=take_rejections, carry_hit=carry_hit, carry_share=carry_share)
    return TaskPlan(task.name, duration_s, arm_q, hand_q, phases, expectation, waypoints, grasp=candidate, take=take,
                    take_rejections=take_rejections)


def turned_about_vertical(X_WH: RigidTransform, p_WC: np.ndarray, angle_rad: float) -> RigidTransform:
    """``X_WH`` turned by ``angle_rad`` about the vertical line through the point ``p_WC``."""
    p_WC = np.asarray(p_WC, dtype=float)
    return RigidTransform(p_WC) @ RigidTransform(RotationMatrix.MakeZRotation(angle_rad)) @ RigidTransform(-p_WC) @ X_WH


def _hold_home(homes: Dict[str, np.ndarray], duration_s: float) -> tuple:
    """Arm and hand trajectories that keep every robot at home (hand at rest) from 0 to ``duration_s``."""
    times = np.array([0.0, duration_s])
    arm_q = {name: PiecewisePolynomial.ZeroOrderHold(times, np.column_stack([q, q])) for name, q in homes.items()}
    hand_q = {name: PiecewisePolynomial.ZeroOrderHold(times, np.zeros((6, 2))) for name in homes}
    return arm_q, hand_q


def _check_reach(timeline: Dict[str, list], robots, phases) -> None:
    """ValueError naming the scenario field when a hand pose of the plan lies farther from its robot than
    the arm reaches at all (``ArmIk.reach``): known before any IK is solved. Poses up to the end of the
    grasp follow from the object's pose; later ones from the task's parameters."""
    grasped_by = next((t1 for name, _, t1 in phases if name == "settle"), 0.0)
    by_name = {r.name: r for r in robots}
    for name, entries in timeline.items():
        for t, X_WH, *_ in entries:
            distance, reach = by_name[name].ik.reach(X_WH.translation())
            if distance <= reach + 1e-6:
                continue
            phase = next((p for p, t0, t1 in phases if t0 - 1e-9 <= t <= t1 + 1e-9), "start")
            field = "objects[0].X_WO_initial" if t <= grasped_by + 1e-9 else "task.parameters"
            raise ValueError(f"scenario field '{field}': out of reach: robot {name!r} would need its hand at p_WH = "
                             f"{np.round(X_WH.translation(), 3).tolist()} ({phase}, t = {t:.2f} s), {distance:.2f} m "
                             f"from its shoulder, and its arm reaches at most {reach:.2f} m")


def _plan_handover(params, grasp, timeline, phases, expectation, robots, X_WO, vertices_O, X_grasp, closed_hand,
                   open_hand, t_settled, checker: Optional[GraspChecker] = None,
                   take_checker: Optional[GraspChecker] = None, check: bool = True) -> tuple:
    """The handover after the giver's grasp: the giver lifts the object to the meeting point, the taker
    comes up under it (palm up: the best of ``plan_takes``, checked against the giver's hand with
    ``take_checker`` when given; with ``check`` False, as when the giver's grasp already failed, the
    first proposal unchecked), closes, the giver opens and withdraws upwards, the taker holds.
    Returns (the script's end time, the take, why no take is feasible or None, the takes rejected)."""
    giver, taker = robots[0], robots[1]
    failure = None
    meet = 0.5 * (giver.base_p_W + taker.base_p_W)
    meet = np.array([meet[0] + params["meet_forward_m"], meet[1], params["meet_height_m"]])
    # The object rides with the giver's hand: its pose at the meeting point follows from the grasp.
    X_HO = X_grasp.inverse() @ X_WO
    box_center_O, _ = object_box_O(vertices_O)
    c_at_grasp = X_WO.multiply(box_center_O)
    X_give = RigidTransform(X_grasp.rotation(), X_grasp.translation() + (meet - c_at_grasp))
    X_WO_meet = X_give @ X_HO
    t_lifted = t_settled + params["lift_s"]
    timeline[giver.name].append((t_lifted, X_give, closed_hand, True))
    grasp_taker = _mirrored(dataclasses.replace(grasp, clearance_m=params["taker_clearance_m"]), taker.mirrored)
    taker_open = np.array(grasp_taker.open_posture, dtype=float)
    taker_closed = np.array(grasp_taker.closed_posture, dtype=float)
    takes = propose_takes(X_WO_meet, vertices_O, X_grasp, taker.base_p_W, grasp_taker, grasp.pregrasp_up_m,
                          params["stage_back_m"])
    rejections = []
    if check:
        # The giver's hand as it holds the object: closed until it touches (its targets lie beyond contact).
        giver_holding = (closed_hand if checker is None else
                         checker.contact_posture(X_grasp, X_WO, open_hand, closed_hand))
        takes = plan_takes(takes, X_WO_meet, taker_open, taker.ik, UR5E_HOME.copy(), take_checker,
                           (X_give, giver_holding))
        rejections = [f"the taker's {t.describe()}: {t.rejected}" for t in takes if t.rejected is not None]
        if takes[0].rejected is not None:
            failure = NO_TAKE + "; ".join(rejections)
    take = takes[0]
    taker_closed = take_closed_posture(take, taker_closed)
    expectation["take"] = take.describe()
    X_take, X_below, X_stage = take.X_WH, take.X_WH_pregrasp, take.X_WH_stage
    t_stage = t_lifted + params["approach_s"] * 0.5
    t_below = t_lifted + params["approach_s"] * 0.8
    t_take = t_lifted + params["approach_s"]
    t_taken = t_take + params["close_s"]
    t_released = t_taken + params["release_s"]
    t_withdrawn = t_released + params["withdraw_s"]
    timeline[taker.name] += [(t_lifted, timeline[taker.name][0][1], np.zeros(6), True),
                             (t_stage, X_stage, taker_open, True), (t_below, X_below, taker_open, True),
                             (t_take, X_take, taker_open, True), (t_taken, X_take, taker_closed, True)]
    X_away = offset(X_give, [0.0, 0.0, params["withdraw_m"]])
    # The giver lets go with its thumb swung out too (rotator 0): a thumb left under the object would lift
    # it out of the taker's hand on the way up.
    released = np.zeros(6)
    timeline[giver.name] += [(t_taken, X_give, closed_hand, True), (t_released, X_give, released, True),
                             (t_withdrawn, X_away, released, True)]
    phases += [("lift", t_settled, t_lifted), ("take", t_lifted, t_taken), ("release", t_taken, t_released),
               ("withdraw", t_released, t_withdrawn)]
    expectation.update({"held": True, "robot": taker.name, "released_by": giver.name,
                        "min_height_m": params["min_height_m"]})
    return t_withdrawn, take, failure, rejections


def _merge_timelines(timeline: Dict[str, list], robots, duration_s: float) -> List[Waypoint]:
    """Waypoints at every time any robot has one. At another robot's time, a robot's pose and posture
    are interpolated between its own entries around it (held after its last one), so adding a robot
    never changes another's motion."""
    times = sorted({round(t, 9) for entries in timeline.values() for t, *_ in entries} | {round(duration_s, 9)})
    times = [t for t in times if t <= duration_s + 1e-9]
    waypoints = []
    for t in times:
        X, hands, straight = {}, {}, True
        for r in robots:
            entries = timeline[r.name]
            done = [e for e in entries if e[0] <= t + 1e-9]
            later = [e for e in entries if e[0] > t + 1e-9]
            current = done[-1]
            X[r.name], hands[r.name] = current[1], current[2]
            if abs(current[0] - t) > 1e-9 and later:
                nxt = later[0]
                share = (t - current[0]) / (nxt[0] - current[0])
                X[r.name] = interpolate_pose(current[1], nxt[1], share)
                hands[r.name] = (1 - share) * np.asarray(current[2]) + share * np.asarray(nxt[2])
                if not nxt[3]:
                    straight = False
            if abs(current[0] - t) <= 1e-9 and not current[3]:
                straight = False
        waypoints.append(Waypoint(t, X, hands, straight))
    return waypoints

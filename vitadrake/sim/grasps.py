"""Grasps chosen from the object's mesh: candidates proposed by family, rejected by the hand's opening
range, the arm's reach and IK, and collisions on the approach, and ranked.

Geometry only (no Systems): the task scripts (vitadrake.sim.tasks) ask ``plan_grasps`` for a ranked list
of feasible grasps and build their timeline on the best one, falling back to the next when the arm's
whole motion cannot be solved.

A grasp is described in a grasp frame G (origin at the object's bounding-box centre, z up, y the
horizontal approach direction, x = y cross z) by ``GraspParams``: the hand base frame H's axes in G and
where the object sits in H. ``grasp_pose`` puts the hand so the object's extents in G (its near side,
top, ...: ``object_extents_G``) land where the params say.

Families (``GRASP_FAMILIES``, from vitadrake.sim.task_vocabulary; a scenario names one with
``task.grasp``, "auto" tries them all):

- ``top_pinch``: the hand comes straight down with its palm on the object's top, fingers pointing away
  from the robot along the approach, the thumb rotated under the palm on the object's near side; closing
  pinches the object between the thumb's pad and the curling fingertips, along the approach. Proposed
  from each horizontal face direction of the object's box (x_O, y_O, -x_O, -y_O projected on the table)
  that does not point back at the robot.
- ``tilted_pinch``: the same pinch with the fingers pitched ``TILT_RAD`` down from the horizontal: the
  wrist rides higher, so a low object (whose top pinch would fold the wrist into the table) can still be
  reached (the hand is placed by the object's extents along the tilted axes). Pitched, the fingertips
  reach further down the far side, so it holds wider objects too. 35 degrees was chosen once, not tuned.
- ``edge_pinch``: the tilted pinch moved back along its fingers by the first of ``EDGE_SHIFTS_M`` at
  which at least ``EDGE_MIN_DIGITS`` closing digits come to rest on the object, not the table
  (``place_edge_pinch``, by ``GraspChecker.closing_contacts``): the fingertips land on the far top edge
  of a low, flat object and draw it to the thumb. On such an object the tilted pinch is a scoop, its
  fingers stopping on the table beside it (caught only as the hand lifts).
- ``power_wrap``: the hand comes in horizontally, its palm's normal along one of the same directions,
  and puts its palm on the object's side at the height of the box centre (``wrap_frame``): the fingers
  lie horizontal, across the approach, and close round the far side to ``GraspParams.wrap_close_rad``,
  the thumb below them on the near side. The same hand-object placement as the top pinch, turned on its
  side: it holds a tall body by its middle, where the pinches hold it by its top. With the mesh's faces,
  a side leaning more than ``WRAP_MAX_TAPER_RAD`` from upright where the palm holds it is refused.
- ``hole_pinch``: where the line along the approach through the box centre, at half its height, crosses
  a wall and then a gap of at least ``HOLE_MIN_GAP_M`` (a cup's or a bin's cavity, a tube's bore: found
  by casting that line against the mesh, ``solid_intervals``), the top pinch (or the tilted one) of that
  wall alone: the thumb on its outer face, the fingertips curling down into the gap onto its inner face.
  Checked, like the edge pinch, by where the closing fingers land (at least ``EDGE_MIN_DIGITS`` on the
  object). Needs the mesh's faces (``propose_grasps``' ``faces_O``). Like the top pinch it needs a body
  about 6 cm tall or more: on rings 25 and 40 mm tall every proposal put the open hand into the table
  or the wall.
- ``side_pinch``: the top pinch rolled onto the object's side (``side_frame``): the palm on the side
  across the approach, facing it horizontally, the fingers horizontal along the approach beside the
  object, curling round its far side, the thumb below them on its near side; the hand comes straight
  down beside it. The object is pinched along the approach at the height of its box centre, so its top
  need not carry the palm (a cone's point, a capsule's dome). Proposed level and with the fingers pitched
  ``TILT_RAD`` down (turned about the palm's normal: the wrist rides higher, so a body about 10 cm tall
  can still be reached); the level one holds the wrist level with the hand, like the power wrap, and
  is refused when its closing thumb, which stands out in front of the palm, would not reach the
  object's near side (cylinders under about 50 mm across, boxes under 30 mm deep across the approach:
  the shipped bottle, 36 mm, was not lifted at any of seeds 0-4 by the level one; the pitched one,
  whose fingers draw the object in, lifted it at all five).

The opening of each family (``OPENING_M``) bounds the object's width along the approach, horizontally:
measured on the shipped right Ability Hand in the simulator, on boxes made for it (13 cm long, 5 and
9 cm tall): the top pinch holds 68 mm and drops 80, the tilted pinch holds 90 mm and drops 100. The power
wrap's: it holds an object whose width across the approach is at least 20 mm and whose horizontal
section is at most 100 mm across at its widest (``horizontal_diameter``), measured at seeds 0-2 on
cylinders 16 cm tall (25 to 100 mm held, 110 dropped) and square prisms 15 cm tall (60 and 70 mm held,
99 mm across their diagonal; 80 and 90 mm dropped, 113 and 127). The hole pinch's, the wall's thickness:
3 to 20 mm held (tubes 10 cm tall, 80-90 mm across; an open box 130 x 100 x 80 mm with 6 mm walls, the
shipped mug's 4 mm), 25 dropped: past about 20 mm the fingers' roots are over the wall, not the gap.
The side pinch's, the same as the top pinch's: measured at seeds 0-2 on square prisms 12 cm tall (60 and
70 mm held, 80 and 90 dropped) and cylinders as tall (60 to 90 mm held: the fingertips close round them).

Rejections, in order (``GraspCandidate.rejected`` says which and why): the width across the pinch out of
the family's opening (a power wrap also by its section's widest extent, and by a side leaning more than
``WRAP_MAX_TAPER_RAD``); an edge pinch that no shift places, a hole pinch whose closing fingers do not
land on its wall; the hand pose out of the arm's reach (``ArmIk.reach``); a power wrap or a level side
pinch whose hand base would ride lower than the arm keeps its wrist (``ArmIk.min_link_height_m``: the
wrist is level with the hand, so objects under about 10 cm tall); a level side pinch whose closing
thumb does not reach the object; no IK solution at the grasp or the pregrasp pose; the open hand
penetrating the object or the table by more than ``GraspChecker.tolerance_m`` anywhere on its straight
approach (Drake's SceneGraph penetration query on the object's convex pieces, the ones the simulator
collides with); with ``hold_standing`` (the grasp task, which holds the hand where it closed), a scoop:
no closing digit touches the object before the table; without it, a hand that closes on air (no closing
digit touches the object or the table). The rest are ranked (``rank_key``): the family's
order in ``GRASP_FAMILIES`` (the power wrap, the hole pinch and the side pinch last: taken only when no
other family is feasible, or when named), then the narrowest width across the pinch (widths within
``WIDTH_TIE_M`` tie), an edge pinch's shift (least first), then the approach best aligned with the
direction from the robot's base to the object. For the shipped camera, spray nozzle and eye-drop
bottle this is the top pinch the scripted grasp always used (the same arm plans at seeds 0-4 of every
task); the box and the mug, 80 mm across, get the tilted pinch; in the grasp task the soap bar, the
block and the stapler get the edge pinch (their tilted pinch is a scoop).

A handover's second grasp, the taker's (``propose_takes``, ``plan_takes``): the top pinch turned palm up
under the object held by the giver, its fingers across the giver's (the faces the giver leaves free),
else along them; rejected when out of the taker's reach or IK, or when its open hand, on its way in,
goes into the giver's hand (``GraspChecker`` with ``other_hand``; the giver's posture that of its first
touch, ``GraspChecker.contact_posture``) or the object. The feasible takes whose width across the
pinch is within the top pinch's opening come first (``plan_takes``); a wider one is not refused: the
taker holds the object on its palm, its thumb not flexed (``take_closed_posture``). Measured (seed 0,
the contact forces round the release): across the box's 120 mm the taker's fingers lie under it and
its flexed thumb pushed the near side 8-9 N with no finger on the far side to oppose it; when the
giver let go the box was thrown off the palm (the mug squeezed out at 19.5 N). Over seeds 0-4 the
box's handover went from 0 to 5 of 5, the mug's from 0 to 2, the stapler's (130 mm) from 4 to 3, the
tin and the soap bar (84 and 92 mm) held at 5 of 5; the camera, taken along the giver's fingers now
(68 mm, not 110), at 5 of 5, and the spray nozzle (33 mm, not 80) at 5 of 5.
"""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np
from pydrake.geometry import (Box, Capsule, CollisionFilterDeclaration, Convex, Cylinder, Ellipsoid, GeometrySet,
                             ProximityProperties, Sphere)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.framework import DiagramBuilder

from vitadrake.geometry.descriptions import HandDescription
from vitadrake.geometry.robot_model import add_robot, coupling_function
from vitadrake.sim.arm_ik import ArmIk, IkError, interpolate_pose
from vitadrake.sim.scene import TABLE_SIZE_M
from vitadrake.sim.task_vocabulary import GRASP_FAMILIES, check_families

# The object's width along the approach (horizontal) each family holds, m (see the module docstring);
# the edge pinch's width plus its shift back.
# The power wrap's: its width across the approach, and its section's widest extent (at most the upper
# bound); the hole pinch's: the wall's thickness.
OPENING_M = {"top_pinch": (0.015, 0.075), "tilted_pinch": (0.015, 0.090), "edge_pinch": (0.015, 0.090),
             "power_wrap": (0.020, 0.100), "hole_pinch": (0.003, 0.020), "side_pinch": (0.015, 0.075)}
# How far the tilted and edge pinches point their fingers down from the horizontal.
TILT_RAD = np.deg2rad(35.0)
# The edge pinch: the tilted pinch moved back along its fingers by the first of these shifts at which
# at least EDGE_MIN_DIGITS of the closing digits come to rest on the object, not the table, m.
EDGE_SHIFTS_M = (0.008, 0.016, 0.024, 0.032, 0.040)
EDGE_MIN_DIGITS = 2
# A digit touches when one of its links goes this far into the object (or this much deeper into the
# table than at the open posture) while it closes (GraspChecker.closing_contacts), m.
DIGIT_CONTACT_M = 0.001
# The power wrap's band: heights about the box centre over the middle of its palm, m. There the object's
# side must stand within WRAP_MAX_TAPER_RAD of upright (its reach from the centre line, towards the hand
# and across, over the band): the wrap was measured on upright sides; a 6-degree cone and a vase whose
# side leans 16 degrees there were pushed away or over as the hand lifted.
WRAP_BAND_M = (-0.015, 0.0, 0.015)
WRAP_MAX_TAPER_RAD = np.deg2rad(3.0)
# The hole pinch: the gap behind the wall it pinches must be at least this wide for the fingertips to go
# in (a finger's link is about 20 mm across, and curls), m.
HOLE_MIN_GAP_M = 0.025
# The thumb's flexor in the hand's command order (index, middle, ring, pinky, thumb flexor, thumb rotator).
THUMB_FLEXOR = 4
# Extents across the pinch within this of the narrowest tie (the mug's body vs its handle side: no tie).
WIDTH_TIE_M = 0.005


@dataclasses.dataclass
class GraspParams:
    """How the hand holds an object, in the hand base frame H of the shipped Ability Hands.

    H: fingers along +z, palm normal +y (the side the fingers close towards), finger joint axes ~x,
    thumb at -x. The top grasp puts the palm on the object's top (H's y down), the fingers pointing
    away from the robot over the object's far side and the thumb on its near side.

    palm_front_y_m: the palm's front face along H's y.
    near_side_z_m: where the object's near side sits along the fingers (H's z). The thumb, rotated fully
        under the palm (rotator -1.6 rad, flexor 0), reaches z = 0.073 m with its pad facing +z, 7-10 cm
        in front of the palm, so the near side is put 6 mm beyond it; the object is then pinched along
        z between the thumb's pad and the curling fingertips.
    center_x_m: the object's centre across the hand (H's x).
    clearance_m: gap between the palm and the object's top when the hand arrives.
    pregrasp_up_m: the approach starts this far above the grasp and comes straight down (along W's z).
    open_posture, closed_posture: the actuated joints (index, middle, ring, pinky, thumb flexor, thumb
        rotator: the hand's command order) before and after closing, rad. The closed targets lie beyond
        contact: the fingers stop on the object and the PD error squeezes it.
    """

    palm_front_y_m: float = 0.024
    near_side_z_m: float = 0.079
    center_x_m: float = -0.015
    clearance_m: float = 0.0
    pregrasp_up_m: float = 0.10
    open_posture: tuple = (0.0, 0.0, 0.0, 0.0, 0.0, -1.6)
    closed_posture: tuple = (1.2, 1.2, 1.2, 1.2, 0.5, -1.6)
    # H's axes x, y, z in the grasp frame G (z up, y the approach direction, x = y cross z): fingers
    # along the approach, palm down.
    hand_axes_G: tuple = ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0))
    # The power wrap closes its four fingers to this (near their 1.74 rad limit: beyond contact for any
    # body it holds, down to 20 mm across), the thumb as ``closed_posture`` says.
    wrap_close_rad: float = 1.7


def object_box_O(mesh_vertices: np.ndarray) -> tuple:
    """(centre, half-extents) of an object's axis-aligned bounding box in its frame O."""
    lo, hi = mesh_vertices.min(axis=0), mesh_vertices.max(axis=0)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def away_direction(X_WO: RigidTransform, from_p_W) -> np.ndarray:
    """The horizontal unit direction from ``from_p_W`` to the object's origin (x when they are above one
    another)."""
    away = X_WO.translation() - np.asarray(from_p_W, dtype=float)
    away[2] = 0.0
    return away / np.linalg.norm(away) if np.linalg.norm(away) > 1e-6 else np.array([1.0, 0.0, 0.0])


def approach_candidates(X_WO: RigidTransform, vertices_O: np.ndarray, from_p_W: np.ndarray) -> list:
    """(width, alignment, direction) of each horizontal approach a pinch can come from: the object's
    box axes x_O, y_O, -x_O, -y_O projected on the table (an axis standing upright gives none), those
    pointing back at ``from_p_W`` (the robot's base; alignment <= -0.2) left out. ``width``: the object's
    extent along the direction; ``alignment``: its cosine with the base-to-object direction."""
    away = away_direction(X_WO, from_p_W)
    p_W = X_WO.multiply(vertices_O.T)
    candidates = []
    for axis in (0, 1):
        d = X_WO.rotation().matrix()[:, axis].copy()
        d[2] = 0.0
        if np.linalg.norm(d) < 0.3:      # the object lies on its side along this axis
            continue
        d /= np.linalg.norm(d)
        width = float(np.ptp(d @ p_W))
        for sign in (1.0, -1.0):
            if sign * d @ away > -0.2:
                candidates.append((width, float(sign * d @ away), sign * d))
    return candidates


def approach_direction(X_WO: RigidTransform, vertices_O: np.ndarray, from_p_W: np.ndarray) -> np.ndarray:
    """The horizontal unit direction the top pinch approaches along when nothing rules it out: of
    ``approach_candidates``, the one across which the object is narrowest (a mug is grasped across its
    body, not along its handle), ties (within ``WIDTH_TIE_M``) going to the one best aligned with the
    base-to-object direction; with no candidate, the base-to-object direction itself."""
    candidates = approach_candidates(X_WO, vertices_O, from_p_W)
    if not candidates:
        return away_direction(X_WO, from_p_W)
    best_width = min(c[0] for c in candidates)
    return max((c for c in candidates if c[0] <= best_width + WIDTH_TIE_M), key=lambda c: c[1])[2]


def grasp_frame(X_WO: RigidTransform, box_center_O: np.ndarray, approach_W: np.ndarray,
                pitch_rad: float = 0.0) -> RigidTransform:
    """G: origin at the object's box centre in W, y the approach direction pitched ``pitch_rad`` down from
    the horizontal (``approach_W``), z perpendicular to it, upwards, x = y cross z (horizontal)."""
    c_W = X_WO.multiply(box_center_O)
    y = np.asarray(approach_W, dtype=float)
    z = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    R = RotationMatrix(np.column_stack([x, y, z])) @ RotationMatrix.MakeXRotation(-pitch_rad)
    return RigidTransform(R, c_W)


def object_extents_G(X_WO: RigidTransform, vertices_O: np.ndarray, X_WG: RigidTransform) -> dict:
    """How far the object reaches from G's origin: ``near`` (against G's y, towards the approaching
    robot), ``far`` (along G's y), ``top`` (up), ``bottom`` (down), ``side`` (half-width along G's x)."""
    p_G = X_WG.inverse().multiply(X_WO.multiply(vertices_O.T))
    return {"near": float(-p_G[1].min()), "far": float(p_G[1].max()), "top": float(p_G[2].max()),
            "bottom": float(-p_G[2].min()), "side": float(0.5 * (p_G[0].max() - p_G[0].min()))}


def grasp_pose(X_WG: RigidTransform, extents: dict, params: GraspParams) -> RigidTransform:
    """The hand base pose X_WH of the pinch (see ``GraspParams``) of an object whose box centre is G's
    origin and whose extents are ``extents`` (from ``object_extents_G``)."""
    R_GH = RotationMatrix(np.array(params.hand_axes_G, dtype=float).T)   # columns: H's axes in G
    # Along the fingers the object's near side is just beyond the opposed thumb's pad.
    p_HC = np.array([params.center_x_m, params.palm_front_y_m + extents["top"] + params.clearance_m,
                     params.near_side_z_m + extents["near"]])
    X_GH = RigidTransform(R_GH, -R_GH.multiply(p_HC))
    return X_WG @ X_GH


def offset(X_WH: RigidTransform, dp_W) -> RigidTransform:
    return RigidTransform(X_WH.rotation(), X_WH.translation() + np.asarray(dp_W, dtype=float))


def pregrasp_pose(X_WH: RigidTransform, params: "GraspParams") -> RigidTransform:
    """Where a grasp's straight approach starts: ``params.pregrasp_up_m`` above the grasp ``X_WH``."""
    return offset(X_WH, [0.0, 0.0, params.pregrasp_up_m])


@dataclasses.dataclass
class GraspCandidate:
    """One proposed grasp. ``width_m``: the object's width along the approach (horizontal); ``alignment``: the
    approach's cosine with the base-to-object direction; ``rejected``: why it was ruled out (None: it
    was not); ``q_grasp``: the arm's joint angles at the grasp, once IK found them."""

    family: str
    approach_W: np.ndarray
    pitch_rad: float
    X_WH: RigidTransform
    X_WH_pregrasp: RigidTransform
    width_m: float
    alignment: float
    rejected: Optional[str] = None
    q_grasp: Optional[np.ndarray] = None
    # A take (``propose_takes``): where the hand is staged before it slides in under the object.
    X_WH_stage: Optional[RigidTransform] = None
    # An edge pinch: how far the hand was moved back along its fingers (``place_edge_pinch``), m.
    shift_m: float = 0.0
    # The hand's closed posture when the family's differs from ``GraspParams.closed_posture`` (the power
    # wrap's), else None: see ``closed_posture_of``.
    closed_posture: Optional[tuple] = None
    # A power wrap: the object's widest horizontal extent (``horizontal_diameter``), which its fingers
    # close round, m.
    section_m: float = 0.0
    # A power wrap: how much the object's reach from its centre line changes over the heights the palm
    # holds (``WRAP_BAND_M``; see ``_propose_wraps``), m.
    upright_m: float = 0.0

    def describe(self) -> str:
        d = np.round(self.approach_W[:2], 2).tolist()
        back = f", {1000 * self.shift_m:.0f} mm back" if self.shift_m else ""
        # The side pinch comes level or pitched; the tilted families' pitch is their name's.
        pitched = self.family == "side_pinch" and self.pitch_rad
        down = f", fingers {np.degrees(self.pitch_rad):.0f} degrees down" if pitched else ""
        return f"{self.family} from {d} (width {1000 * self.width_m:.0f} mm{back}{down})"


def closed_posture_of(candidate: GraspCandidate, params: GraspParams) -> tuple:
    """The posture the hand closes towards in ``candidate``: its family's own, else ``params``'."""
    return candidate.closed_posture if candidate.closed_posture is not None else tuple(params.closed_posture)


def wrap_frame(X_WO: RigidTransform, box_center_O: np.ndarray, palm_normal_W: np.ndarray,
               mirrored: bool = False) -> RigidTransform:
    """The power wrap's grasp frame, for ``grasp_pose``: origin at the object's box centre, z pointing
    back at the hand (against the horizontal ``palm_normal_W``), y horizontal across it (W's z cross the
    palm normal; reversed for a mirrored hand, so either hand's thumb is below its fingers), x = y cross
    z (up for the right hand). The top pinch's hand axes in this frame put the palm on the object's
    side, the fingers round it horizontally and the thumb on its near side, under the index finger."""
    c_W = X_WO.multiply(box_center_O)
    n = np.asarray(palm_normal_W, dtype=float)
    y = np.cross([0.0, 0.0, 1.0], n) * (-1.0 if mirrored else 1.0)
    z = -n
    return RigidTransform(RotationMatrix(np.column_stack([np.cross(y, z), y, z])), c_W)


def side_frame(X_WO: RigidTransform, box_center_O: np.ndarray, approach_W: np.ndarray,
               mirrored: bool = False, pitch_rad: float = 0.0) -> RigidTransform:
    """The side pinch's grasp frame, for ``grasp_pose``: origin at the object's box centre, y the horizontal
    ``approach_W``, z horizontal across it, pointing back at the hand, which stands on the side ``up x
    approach`` of the object (the other side for a mirrored hand, so either hand's thumb is below its
    fingers), x = y cross z (up for the right hand). The top pinch's hand axes in this frame put the palm
    on the object's side, across the approach, the fingers along the approach beside it and curling round
    its far side, the thumb on its near side: the top pinch rolled onto its side. ``pitch_rad`` turns the
    frame about its z, the palm's normal, so that the fingers point that far down from the horizontal.
    Level, it is the power wrap's frame (``wrap_frame``) with the palm's normal across the approach."""
    across_W = np.cross(np.asarray(approach_W, dtype=float), [0.0, 0.0, 1.0])
    X_WG = wrap_frame(X_WO, box_center_O, -across_W if mirrored else across_W, mirrored)
    return X_WG @ RigidTransform(RotationMatrix.MakeZRotation(-pitch_rad if mirrored else pitch_rad))


def propose_grasps(X_WO: RigidTransform, vertices_O: np.ndarray, base_p_W: np.ndarray, params: GraspParams,
                   families: Sequence[str] = GRASP_FAMILIES, mirrored: bool = False,
                   faces_O: Optional[np.ndarray] = None) -> List[GraspCandidate]:
    """Every candidate of ``families`` for the object at ``X_WO``, unranked and unchecked (see the module
    docstring). ``params`` is the hand's grasp (already mirrored for a left hand); ``mirrored``: the hand
    is a left one (the power wrap's and the side pinch's frames turn so that its thumb stays below
    the fingers); ``faces_O``: the mesh's triangles (vertex indices), which the hole pinch needs to find a
    hole (without them it proposes nothing)."""
    box_center_O, _ = object_box_O(vertices_O)
    families = check_families(families)
    # One mesh (and one ray-casting tree, built on first use) for the families that cast lines against it.
    mesh_O = None
    if faces_O is not None and {"power_wrap", "hole_pinch"} & set(families):
        import trimesh

        mesh_O = trimesh.Trimesh(vertices_O, faces_O, process=False)
    out = []
    for family in families:
        if family == "power_wrap":
            out += _propose_wraps(X_WO, vertices_O, base_p_W, params, box_center_O, mirrored, mesh_O)
            continue
        if family == "hole_pinch":
            if mesh_O is not None:
                out += _propose_hole_pinches(X_WO, mesh_O, base_p_W, params, box_center_O)
            continue
        # The pinches, from each approach at each of the family's pitches. The edge pinch starts as the
        # tilted pinch; plan_grasps moves it back (place_edge_pinch). The side pinch comes level and pitched.
        pitches = ((0.0, TILT_RAD) if family == "side_pinch"
                   else (TILT_RAD,) if family in ("tilted_pinch", "edge_pinch") else (0.0,))
        for (width, alignment, approach), pitch in itertools.product(
                approach_candidates(X_WO, vertices_O, base_p_W), pitches):
            X_WG = (side_frame(X_WO, box_center_O, approach, mirrored, pitch) if family == "side_pinch"
                    else grasp_frame(X_WO, box_center_O, approach, pitch))
            X_WH = grasp_pose(X_WG, object_extents_G(X_WO, vertices_O, X_WG), params)
            out.append(GraspCandidate(family, approach, pitch, X_WH, pregrasp_pose(X_WH, params), width, alignment))
    return out


def horizontal_diameter(p_W: np.ndarray, directions: int = 90) -> float:
    """The widest horizontal extent of the points ``p_W`` (3 x N): the largest spread of their projections
    on ``directions`` horizontal directions 180/directions degrees apart (2 degrees: within 0.02%)."""
    angles = np.linspace(0.0, np.pi, directions, endpoint=False)
    spread = np.ptp(np.column_stack([np.cos(angles), np.sin(angles)]) @ p_W[:2], axis=1)
    return float(spread.max())


def _propose_wraps(X_WO, vertices_O, base_p_W, params: GraspParams, box_center_O, mirrored: bool,
                   mesh_O=None) -> list:
    """The power wrap from each of ``approach_candidates``' directions, the palm's normal along it: the
    hand comes in horizontally from ``params.pregrasp_up_m`` back, its palm on the object's side at the
    height of the box centre, and wraps its fingers round the object across the approach (``width_m``:
    the object's extent that way). With the mesh (``mesh_O``, trimesh), ``upright_m`` is how much the side's
    reach from the centre line varies over ``WRAP_BAND_M`` (``section_reaches``), towards the hand and
    across, checked by ``plan_grasps`` against ``WRAP_MAX_TAPER_RAD``."""
    p_W = X_WO.multiply(vertices_O.T)
    section = horizontal_diameter(p_W)
    closed = (params.wrap_close_rad,) * 4 + tuple(params.closed_posture[4:])
    out = []
    for _, alignment, normal in approach_candidates(X_WO, vertices_O, base_p_W):
        X_WG = wrap_frame(X_WO, box_center_O, normal, mirrored)
        X_WH = grasp_pose(X_WG, object_extents_G(X_WO, vertices_O, X_WG), params)
        X_back = offset(X_WH, -params.pregrasp_up_m * normal)
        across = X_WG.rotation().matrix()[:, 1]
        upright = 0.0
        if mesh_O is not None:
            reaches = [section_reaches(mesh_O, X_WO, X_WG.translation(), u, p_W[2].min(), p_W[2].max())
                       for u in (-normal, across, -across)]
            upright = max((float(np.ptp(r)) if len(r) else 0.0) for r in reaches)
        out.append(GraspCandidate("power_wrap", normal, 0.0, X_WH, X_back, float(np.ptp(across @ p_W)), alignment,
                                  closed_posture=closed, section_m=section, upright_m=upright))
    return out


def section_reaches(mesh_O, X_WO: RigidTransform, c_W: np.ndarray, u_W: np.ndarray, bottom: float,
                    top: float) -> np.ndarray:
    """How far the object reaches from the vertical line through ``c_W`` along the horizontal ``u_W``, at
    each of the heights ``WRAP_BAND_M`` about ``c_W`` that lie within the object (``bottom``-``top``,
    2 mm in); heights whose line misses the object are left out."""
    out = []
    for h in WRAP_BAND_M:
        if bottom + 0.002 < c_W[2] + h < top - 0.002:
            intervals = solid_intervals(mesh_O, X_WO, np.asarray(c_W, float) + [0.0, 0.0, h], u_W)
            if intervals:
                out.append(intervals[-1][1])
    return np.array(out)


def solid_intervals(mesh_O, X_WO: RigidTransform, p_W: np.ndarray, d_W: np.ndarray) -> list:
    """Where the line through ``p_W`` along the unit ``d_W`` runs inside the object (watertight ``mesh_O``
    at ``X_WO``): (enter, leave) distances along it from ``p_W``, in order. A ray from beyond the object's
    bounding sphere, its hits paired in turn."""
    X_OW = X_WO.inverse()
    reach = float(np.linalg.norm(np.ptp(mesh_O.vertices, axis=0))) + 0.05
    start_O = X_OW.multiply(np.asarray(p_W, float) - reach * np.asarray(d_W, float))
    d_O = X_OW.rotation().multiply(np.asarray(d_W, float))
    hits, _, _ = mesh_O.ray.intersects_location([start_O], [d_O], multiple_hits=True)
    if len(hits) == 0:
        return []
    t = np.unique(np.round((hits - start_O) @ d_O, 7)) - reach    # a hit on an edge is reported twice
    return [(float(t[k]), float(t[k + 1])) for k in range(0, len(t) - 1, 2)]


def _propose_hole_pinches(X_WO, mesh_O, base_p_W, params: GraspParams, box_center_O) -> list:
    """The hole pinch from each of ``approach_candidates``' directions along which the line through the
    box centre, at half the object's height, crosses the object's near wall and then a gap of at least
    ``HOLE_MIN_GAP_M`` (a hole, a cavity, the inside of a ring): the top pinch and the tilted pinch of that
    wall alone, the wall taken as a box (its thickness along the approach, the object's height and width),
    the thumb on its outer face and the fingertips reaching down into the gap behind it. ``width_m``: the
    wall's thickness along the approach."""
    vertices_O = np.asarray(mesh_O.vertices)
    c_W = X_WO.multiply(box_center_O)
    p_W = X_WO.multiply(vertices_O.T)
    top, bottom = float(p_W[2].max()), float(p_W[2].min())
    out = []
    for _, alignment, d in approach_candidates(X_WO, vertices_O, base_p_W):
        intervals = solid_intervals(mesh_O, X_WO, c_W, d)
        if len(intervals) < 2 or intervals[1][0] - intervals[0][1] < HOLE_MIN_GAP_M:
            continue
        across = np.cross(d, [0.0, 0.0, 1.0])
        (enter, leave), half_side = intervals[0], 0.5 * float(np.ptp(across @ p_W))
        wall_W = c_W + 0.5 * (enter + leave) * d
        # The wall as a box: its thickness along d, the object's height, the object's width across.
        corners = np.array([wall_W + a * 0.5 * (leave - enter) * d + b * half_side * across
                            + np.array([0.0, 0.0, z - wall_W[2]])
                            for a in (-1, 1) for b in (-1, 1) for z in (bottom, top)])
        for pitch in (0.0, TILT_RAD):
            X_WG = grasp_frame(RigidTransform(wall_W), np.zeros(3), d, pitch)
            extents = object_extents_G(RigidTransform(), corners, X_WG)
            X_WH = grasp_pose(X_WG, extents, params)
            out.append(GraspCandidate("hole_pinch", d, pitch, X_WH, pregrasp_pose(X_WH, params), leave - enter,
                                      alignment))
    return out


def rank_key(candidate: GraspCandidate, narrowest: dict) -> tuple:
    """Sort key of a feasible candidate (smaller first): its family's order, its width across the pinch
    (within ``WIDTH_TIE_M`` of the family's narrowest: a tie), an edge pinch's shift back (least first:
    the thumb nearest the object), then the approach's alignment with the base-to-object direction (best
    first). ``narrowest``: per family, the narrowest feasible width."""
    width = candidate.width_m
    tied = width <= narrowest[candidate.family] + WIDTH_TIE_M
    return (GRASP_FAMILIES.index(candidate.family), 0.0 if tied else width, candidate.shift_m, -candidate.alignment)


def lowest_along(shape, X_WG: RigidTransform, n_W: np.ndarray) -> Optional[float]:
    """The least ``n_W . p_W`` over the points p of ``shape`` posed at ``X_WG`` (``n_W`` a unit vector):
    how far the shape reaches against ``n_W``, for a Box, Cylinder, Capsule, Sphere or Ellipsoid (Drake's
    shapes, centred on their frame; a cylinder's and a capsule's axis its z). None for other shapes."""
    n_G = X_WG.rotation().inverse().multiply(np.asarray(n_W, dtype=float))
    centre = float(np.asarray(n_W, dtype=float) @ X_WG.translation())
    if isinstance(shape, Box):
        return centre - 0.5 * float(np.abs(n_G) @ np.array([shape.width(), shape.depth(), shape.height()]))
    if isinstance(shape, (Cylinder, Capsule)):
        along = 0.5 * shape.length() * abs(n_G[2])
        across = shape.radius() * (np.sqrt(max(0.0, 1.0 - n_G[2] ** 2)) if isinstance(shape, Cylinder) else 1.0)
        return centre - along - across
    if isinstance(shape, Sphere):
        return centre - shape.radius()
    if isinstance(shape, Ellipsoid):
        return centre - float(np.linalg.norm(np.array([shape.a(), shape.b(), shape.c()]) * n_G))
    return None


class GraspChecker:
    """The open hand against the object and the table: a plant holding the hand (base welded at W's
    origin), the object's convex pieces and the table's box on free bodies, posed relative to the hand
    for each query. ``tolerance_m``: the penetration a candidate may show (the palm lands on the top
    with no clearance, so it touches).

    With ``other_hand`` (the hand already holding the object, in a handover) that hand is an obstacle
    too, on a free base, posed and postured per query (``penetration``'s ``other``); it may touch the
    object and the table (it holds the one, and is never near the other)."""

    def __init__(self, hand: HandDescription, object_pieces: Sequence[Path], table_top_z: float = 0.0,
                 table_size_m: tuple = TABLE_SIZE_M, tolerance_m: float = 0.003,
                 other_hand: Optional[HandDescription] = None):
        self.tolerance_m = float(tolerance_m)
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        parser = Parser(self.plant)
        parser.SetAutoRenaming(True)
        self.hand = hand
        self.hand_instance, _ = add_robot(parser, hand, None, RigidTransform(), RigidTransform(), "grasp")
        inertia = SpatialInertia.SolidSphereWithMass(0.1, 0.05)
        self.object_body = self.plant.AddRigidBody("grasp_object", self.plant.AddModelInstance("grasp_object"), inertia)
        self.table_body = self.plant.AddRigidBody("grasp_table", self.plant.AddModelInstance("grasp_table"), inertia)
        props = ProximityProperties()
        object_ids = [self.plant.RegisterCollisionGeometry(self.object_body, RigidTransform(), Convex(str(p)),
                                                           f"object_{k}", props) for k, p in enumerate(object_pieces)]
        self.table_top_z = float(table_top_z)
        self._X_TtopT = RigidTransform([0.0, 0.0, -table_size_m[2] / 2])   # the box's centre below its top face
        table_id = self.plant.RegisterCollisionGeometry(self.table_body, RigidTransform(), Box(*table_size_m),
                                                        "table", props)
        self._other = None
        if other_hand is not None:
            other_instance = parser.AddModels(str(other_hand.model_path()))[0]   # not welded: a free base
            self._other = _HandJoints(self.plant, other_instance, other_hand)
        self.plant.Finalize()
        # Only the hand's pairs with the object, the table or the other hand matter (the object rests on
        # the table, and the other hand holds it).
        obstacles = GeometrySet(object_ids + [table_id])
        other_ids = []
        if self._other is not None:
            other_ids = [gid for b in self.plant.GetBodyIndices(self._other.instance)
                         for gid in self.plant.GetCollisionGeometriesForBody(self.plant.get_body(b))]
            obstacles.Add(other_ids)
        self.scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeWithin(obstacles))
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self._plant_context = self.plant.GetMyMutableContextFromRoot(self._context)
        self._names = {gid: "object" for gid in object_ids}
        self._names[table_id] = "table"
        self._names.update({gid: "other hand" for gid in other_ids})
        self._hand = _HandJoints(self.plant, self.hand_instance, hand)

    def penetration(self, X_WH: RigidTransform, X_WO: RigidTransform, posture, other: Optional[tuple] = None) -> tuple:
        """(depth, what): the deepest penetration of the hand at ``X_WH`` with its actuated joints at
        ``posture`` (command order) into the object at ``X_WO``, the table or the other hand, m, and which
        ("object", "table", "other hand"; "" when nothing touches). ``other``: (X_WH, posture) of the other
        hand (only with ``other_hand``; without it, that hand is put out of the way)."""
        deepest, what = 0.0, ""
        for _, obstacle, depth in self._touches(X_WH, X_WO, posture, other):
            if depth > deepest:
                deepest, what = depth, obstacle
        return deepest, what

    def _touches(self, X_WH: RigidTransform, X_WO: RigidTransform, posture, other: Optional[tuple] = None) -> list:
        """(hand body index, obstacle name, depth) of every penetration of the hand (posed as in
        ``penetration``) into the object, the table or the other hand."""
        ctx = self._plant_context
        self._hand.set_posture(ctx, posture)
        X_HW = X_WH.inverse()
        self.plant.SetFreeBodyPose(ctx, self.object_body, X_HW @ X_WO)
        self.plant.SetFreeBodyPose(ctx, self.table_body, X_HW @ RigidTransform([0.0, 0.0, self.table_top_z])
                                   @ self._X_TtopT)
        if self._other is not None:
            X_WH_other, posture_other = other if other is not None else (RigidTransform([0.0, 0.0, 1e3]) @ X_WH,
                                                                         np.zeros(6))
            self._other.set_posture(ctx, posture_other)
            self._other.set_base_pose(ctx, X_HW @ X_WH_other)
        query = self.scene_graph.get_query_output_port().Eval(self.scene_graph.GetMyContextFromRoot(self._context))
        inspector = query.inspector()
        # The table's top face (its upward normal and height) in this query's frame, the hand's.
        up_H = X_HW.rotation().multiply([0.0, 0.0, 1.0])
        top_H = float(up_H @ X_HW.multiply([0.0, 0.0, self.table_top_z]))
        out = []
        # The filter leaves only pairs of the hand with an obstacle.
        for pair in query.ComputePointPairPenetration():
            mine, theirs = (pair.id_B, pair.id_A) if pair.id_A in self._names else (pair.id_A, pair.id_B)
            if theirs in self._names:
                body = self.plant.GetBodyFromFrameId(inspector.GetFrameId(mine)).index()
                depth = float(pair.depth)
                if self._names[theirs] == "table":
                    # How far below the table's top the link reaches: Drake's (FCL's) depth of a cylinder
                    # deep in a box is no depth at all (a fingertip 3 cm in reported 490 mm, the table
                    # being 100 mm thick).
                    lowest = lowest_along(inspector.GetShape(mine), query.GetPoseInWorld(mine), up_H)
                    depth = depth if lowest is None else max(0.0, top_H - lowest)
                out.append((body, self._names[theirs], depth))
        return out

    def approach_penetration(self, candidate: GraspCandidate, X_WO: RigidTransform, posture,
                             samples: int = 6, other: Optional[tuple] = None) -> tuple:
        """The deepest ``penetration`` along the straight approach from the pregrasp to the grasp."""
        return self.path_penetration([candidate.X_WH_pregrasp, candidate.X_WH], X_WO, posture, samples, other)

    def path_penetration(self, poses: Sequence[RigidTransform], X_WO: RigidTransform, posture, samples: int = 6,
                         other: Optional[tuple] = None) -> tuple:
        """The deepest ``penetration`` along straight segments through ``poses`` (``samples`` per segment)."""
        worst = (0.0, "")
        for X_a, X_b in zip(poses[:-1], poses[1:]):
            for s in np.linspace(0.0, 1.0, samples):
                depth, what = self.penetration(interpolate_pose(X_a, X_b, float(s)), X_WO, posture, other)
                if depth > worst[0]:
                    worst = (depth, what)
        return worst

    def contact_posture(self, X_WH: RigidTransform, X_WO: RigidTransform, open_posture, closed_posture,
                        steps: int = 12) -> np.ndarray:
        """Where the hand at ``X_WH`` closing from ``open_posture`` towards ``closed_posture`` (the targets
        lie beyond contact) first goes more than ``tolerance_m`` into the object: the posture a step
        before that (``closed_posture`` when it never does). The hand in the simulator stops there, not
        at its targets; the fingers that have not touched yet close on, so this errs open."""
        open_posture, closed_posture = np.asarray(open_posture, float), np.asarray(closed_posture, float)
        previous = open_posture
        for share in np.linspace(0.0, 1.0, steps + 1)[1:]:
            posture = (1.0 - share) * open_posture + share * closed_posture
            depth, what = self.penetration(X_WH, X_WO, posture)
            if what == "object" and depth > self.tolerance_m:
                return previous
            previous = posture
        return closed_posture

    def closing_contacts(self, X_WH: RigidTransform, X_WO: RigidTransform, open_posture, closed_posture,
                         steps: int = 20) -> List[str]:
        """What each actuated joint's digit comes to rest on when the hand at ``X_WH`` closes from
        ``open_posture`` towards ``closed_posture``, each digit stopping at its own first contact as in
        the simulator (a finger that meets the table stays there): "object", "table", "none" (it closes
        fully touching neither) or "fixed" (a joint that does not move, the pinches' thumb rotator). A
        digit touches when one of its links goes ``DIGIT_CONTACT_M`` into the object, or that much
        deeper into the table than at the open posture (the open hand may rest on it)."""
        o, c = np.asarray(open_posture, float), np.asarray(closed_posture, float)
        outcome = ["fixed" if abs(c[k] - o[k]) < 1e-9 else "" for k in range(len(o))]
        share = np.zeros(len(o))

        def depths(shares):
            d = {}
            for body, what, depth in self._touches(X_WH, X_WO, o + shares * (c - o)):
                k = self._hand.digit_of.get(body)
                if k is not None:
                    d[k, what] = max(d.get((k, what), 0.0), depth)
            return d

        resting = depths(share)
        for step in range(1, steps + 1):
            moving = [k for k in range(len(o)) if outcome[k] == ""]
            if not moving:
                break
            trial = share.copy()
            trial[moving] = step / steps
            d = depths(trial)
            for k in moving:
                if d.get((k, "object"), 0.0) > DIGIT_CONTACT_M:
                    outcome[k], share[k] = "object", trial[k]
                elif d.get((k, "table"), 0.0) > resting.get((k, "table"), 0.0) + DIGIT_CONTACT_M:
                    outcome[k] = "table"          # stopped a step short of it
                else:
                    share[k] = trial[k]
        return [x or "none" for x in outcome]


class _HandJoints:
    """One hand's joints in a plant: its actuated joints (command order) with the coupled ones following,
    and its base body (free, for the other hand)."""

    def __init__(self, plant, instance, hand: HandDescription):
        self.plant, self.instance = plant, instance
        self.actuated = [plant.GetJointByName(n, instance) for n in hand.actuated_joints]
        self.coupled = [(plant.GetJointByName(c.joint, instance), plant.GetJointByName(c.driver, instance),
                         coupling_function(hand, c)) for c in hand.coupled_joints]
        # Which actuated joint (command order) moves each link: its own, or its coupled joint's driver.
        self.digit_of = {joint.child_body().index(): k for k, joint in enumerate(self.actuated)}
        driver_index = {joint.index(): k for k, joint in enumerate(self.actuated)}
        for joint, driver, _ in self.coupled:
            if driver.index() in driver_index:
                self.digit_of[joint.child_body().index()] = driver_index[driver.index()]
        base = plant.GetFrameByName(hand.base_frame, instance)
        self.base_body = base.body()
        self.X_HB = base.GetFixedPoseInBodyFrame().inverse()    # the base body in the hand base frame

    def set_posture(self, context, posture) -> None:
        for joint, value in zip(self.actuated, posture):
            joint.set_angle(context, float(value))
        for joint, driver, fn in self.coupled:
            joint.set_angle(context, float(fn(driver.get_angle(context))))

    def set_base_pose(self, context, X_WH: RigidTransform) -> None:
        self.plant.SetFreeBodyPose(context, self.base_body, X_WH @ self.X_HB)


def plan_grasps(candidates: List[GraspCandidate], X_WO: RigidTransform, params: GraspParams, ik: ArmIk,
                q_home: np.ndarray, checker: Optional[GraspChecker] = None,
                hold_standing: bool = False) -> List[GraspCandidate]:
    """``candidates`` checked in order (an edge pinch placed first, ``place_edge_pinch``; opening range,
    reach, IK, approach collisions; with ``hold_standing``, a closing hand that touches the object where
    it stands, without it one that touches the object or the table; ``rejected`` set on those ruled
    out), feasible ones first in rank order (``rank_key``), then the rejected ones. Without a
    ``checker`` collisions are not checked, and an edge pinch, placed by them, is rejected."""
    for c in candidates:
        c.rejected = _rejection(c, X_WO, params, ik, q_home, checker, hold_standing)
    feasible = [c for c in candidates if c.rejected is None]
    narrowest = {}
    for c in feasible:
        narrowest[c.family] = min(narrowest.get(c.family, np.inf), c.width_m)
    feasible.sort(key=lambda c: rank_key(c, narrowest))
    return feasible + [c for c in candidates if c.rejected is not None]


def _rejection(c: GraspCandidate, X_WO: RigidTransform, params: GraspParams, ik: ArmIk, q_home,
               checker: Optional[GraspChecker], hold_standing: bool = False) -> Optional[str]:
    low, high = OPENING_M[c.family]
    if c.family == "power_wrap":
        # A wrap closes round the whole section: a square prism's corners take its fingers wider than its sides.
        if c.section_m > high + 1e-6:
            return (f"the object is {1000 * c.section_m:.0f} mm across at its widest (horizontally), more than the "
                    f"power_wrap closes round ({1000 * high:.0f} mm)")
        taper = np.arctan2(c.upright_m, np.ptp(WRAP_BAND_M))
        if taper > WRAP_MAX_TAPER_RAD + 1e-9:
            return (f"the object's side leans {np.degrees(taper):.0f} degrees from upright where the power wrap holds "
                    f"it (at most {np.degrees(WRAP_MAX_TAPER_RAD):.0f}: its reach changes by {1000 * c.upright_m:.1f} "
                    f"mm over {1000 * np.ptp(WRAP_BAND_M):.0f} mm of height)")
    if not low - 1e-6 <= c.width_m <= high + 1e-6:      # a micrometre for the mesh's rounding
        return (f"the object's width across the pinch, {1000 * c.width_m:.0f} mm, is outside the {c.family}'s opening "
                f"({1000 * low:.0f}-{1000 * high:.0f} mm)")
    if c.family == "edge_pinch":
        unplaced = place_edge_pinch(c, X_WO, params, checker)
        if unplaced:
            return unplaced
    if c.family == "hole_pinch":
        if checker is None:
            return "the hole pinch is checked by where its closing fingers land, which needs the collision checker"
        rest = checker.closing_contacts(c.X_WH, X_WO, params.open_posture, params.closed_posture)
        if rest.count("object") < EDGE_MIN_DIGITS:
            return (f"fewer than {EDGE_MIN_DIGITS} of the closing fingers come to rest on the object's wall "
                    f"({', '.join(rest)})")
    out_of_reach = _reach_rejection(ik, ((c.X_WH, "grasp"), (c.X_WH_pregrasp, "pregrasp")))
    if out_of_reach:
        return out_of_reach
    # The wrap and the level side pinch hold the wrist level with the hand: IK keeps the wrist's links
    # above the table by this.
    level = c.family == "power_wrap" or (c.family == "side_pinch" and c.pitch_rad == 0.0)
    closing = None
    if level and c.X_WH.translation()[2] < ik.min_link_height_m:
        return (f"the object is too low for the {c.family.replace('_', ' ')}: the hand would ride "
                f"{100 * c.X_WH.translation()[2]:.1f} cm high, and the arm keeps its wrist "
                f"{100 * ik.min_link_height_m:.0f} cm above the table")
    if level and c.family == "side_pinch":
        if checker is None:
            return "the level side pinch is checked by where its closing thumb lands, which needs the collision checker"
        closing = checker.closing_contacts(c.X_WH, X_WO, params.open_posture, closed_posture_of(c, params))
        if closing[THUMB_FLEXOR] != "object":
            return (f"the closing thumb would not reach the object's near side ({closing[THUMB_FLEXOR]}): the "
                    "object is too thin across the approach for the level side pinch, whose thumb stands out in "
                    "front of the palm")
    try:
        c.q_grasp = ik.solve(c.X_WH, q_home)
        ik.solve(c.X_WH_pregrasp, c.q_grasp)
    except IkError as error:
        return f"no arm configuration reaches it: {error}"
    if checker is not None:
        depth, what = checker.approach_penetration(c, X_WO, params.open_posture)
        if depth > checker.tolerance_m:
            return f"the open hand would go {1000 * depth:.1f} mm into the {what} on its approach"
        if hold_standing and c.family not in ("edge_pinch", "hole_pinch"):   # those are placed so that it does
            if closing is None:       # a level side pinch's, from its thumb check: the same closing
                closing = checker.closing_contacts(c.X_WH, X_WO, params.open_posture, closed_posture_of(c, params))
            if "object" not in closing:
                return ("the closing fingers would stop on the table before any touches the object (a scoop: "
                        "caught only when the hand lifts)")
        elif c.family not in ("edge_pinch", "hole_pinch"):
            # A scoop may do for a pick (the lift catches the object), but not a hand that closes on air:
            # an L-shaped bracket's pinch, centred on its bounding box, closed in the L's empty corner.
            if closing is None:
                closing = checker.closing_contacts(c.X_WH, X_WO, params.open_posture, closed_posture_of(c, params))
            if not {"object", "table"} & set(closing):
                return ("the closing fingers would touch neither the object nor the table: the hand closes where "
                        "the object is not")
    return None


def place_edge_pinch(c: GraspCandidate, X_WO: RigidTransform, params: GraspParams,
                     checker: Optional[GraspChecker]) -> Optional[str]:
    """Move the edge pinch ``c`` (proposed at the tilted pinch's pose) back along its fingers by the first
    of ``EDGE_SHIFTS_M`` at which at least ``EDGE_MIN_DIGITS`` of its closing digits come to rest on the
    object rather than the table (``GraspChecker.closing_contacts``): the fingertips catch the object's far
    top edge and draw it to the thumb. Shifts that put the object's far side beyond the family's opening
    are not tried. Returns why it could not be placed, or None (``c`` moved, ``shift_m`` set)."""
    if checker is None:
        return "the edge pinch is placed by where its closing fingers land, which needs the collision checker"
    fingers_W = c.X_WH.rotation().matrix()[:, 2]
    high = OPENING_M[c.family][1]
    tried = [shift for shift in EDGE_SHIFTS_M if c.width_m + shift <= high + 1e-6]
    for shift in tried:
        X_WH = RigidTransform(c.X_WH.rotation(), c.X_WH.translation() - shift * fingers_W)
        rest = checker.closing_contacts(X_WH, X_WO, params.open_posture, params.closed_posture)
        if rest.count("object") >= EDGE_MIN_DIGITS:
            c.X_WH, c.X_WH_pregrasp, c.shift_m = X_WH, pregrasp_pose(X_WH, params), shift
            return None
    if not tried:
        return (f"no shift back fits the opening: the object is {1000 * c.width_m:.0f} mm across the pinch "
                f"(opening {1000 * high:.0f} mm)")
    return (f"moved back along the fingers by up to {1000 * tried[-1]:.0f} mm, fewer than {EDGE_MIN_DIGITS} of the "
            "closing fingers come to rest on the object before the table")


def _reach_rejection(ik: ArmIk, poses) -> Optional[str]:
    """Why the first of ``poses`` ((X_WH, name) pairs) that lies out of the arm's reach (``ArmIk.reach``)
    is rejected, or None when all are within it."""
    for X, what in poses:
        distance, reach = ik.reach(X.translation())
        if distance > reach + 1e-6:
            return (f"the {what} pose is out of the arm's reach ({distance:.2f} m from its shoulder, "
                    f"reach {reach:.2f} m)")
    return None


# The taker's grasp in a handover (vitadrake.sim.tasks): the top pinch turned palm up under the object.
TAKE_FAMILY = "under_pinch"


def propose_takes(X_WO: RigidTransform, vertices_O: np.ndarray, X_WH_giver: RigidTransform, base_p_W: np.ndarray,
                  params: GraspParams, below_m: float, stage_back_m: float) -> List[GraspCandidate]:
    """The taker's grasps of an object held at ``X_WO`` by the giver's hand at ``X_WH_giver``, in order of
    preference: palm up under the object (the grasp frame's z down, so the pinch's "top" is the object's
    bottom), its fingers across the giver's (the faces the giver's pinch leaves free), pointing away from
    the taker's base (``base_p_W``); then along the giver's fingers, both ways. Directions pointing back at
    the base (alignment <= -0.2) are left out. Each comes up ``below_m`` from below the grasp, after
    sliding in along its fingers from ``stage_back_m`` further back (so the joint-space move from home
    never sweeps the arm through the object). ``width_m``: the object's horizontal extent across the
    pinch (none is refused for it: ``plan_takes`` puts those the pinch spans first, and a wider one is
    held on the palm, ``take_closed_posture``)."""
    box_center_O, _ = object_box_O(vertices_O)
    c_W = X_WO.multiply(box_center_O)
    giver_fingers = X_WH_giver.rotation().matrix()[:, 2].copy()
    giver_fingers[2] = 0.0
    giver_fingers /= np.linalg.norm(giver_fingers)
    away = away_direction(RigidTransform(c_W), base_p_W)
    across = np.cross([0.0, 0.0, 1.0], giver_fingers)
    if np.dot(across, c_W - base_p_W) < 0:
        across = -across
    p_W = X_WO.multiply(vertices_O.T)
    z = np.array([0.0, 0.0, -1.0])
    out = []
    for y in (across, giver_fingers, -giver_fingers):
        if y is not across and y @ away <= -0.2:
            continue
        X_WG = RigidTransform(RotationMatrix(np.column_stack([np.cross(y, z), y, z])), c_W)
        X_take = grasp_pose(X_WG, object_extents_G(X_WO, vertices_O, X_WG), params)
        R = X_take.rotation().matrix()
        X_below = RigidTransform(X_take.rotation(), X_take.translation() - below_m * R[:, 1])   # palm normal: up
        X_stage = RigidTransform(X_take.rotation(), X_below.translation() - stage_back_m * R[:, 2])
        out.append(GraspCandidate(TAKE_FAMILY, y, 0.0, X_take, X_below, float(np.ptp(y @ p_W)), float(y @ away),
                                  X_WH_stage=X_stage))
    return out


def plan_takes(takes: List[GraspCandidate], X_WO: RigidTransform, open_posture, ik: ArmIk, q_home: np.ndarray,
               checker: Optional[GraspChecker] = None, giver: Optional[tuple] = None) -> List[GraspCandidate]:
    """``takes`` checked in order (reach and IK at the take, below and stage poses; the open hand's way in,
    stage to below to take, against the object and the giver's hand, ``giver`` = (X_WH, posture), with
    ``checker``, built with the giver's hand as its ``other_hand``); the feasible ones first, those within
    the top pinch's opening across the pinch before the wider ones (each in the proposal's order), then
    the rejected ones (``rejected`` says why)."""
    for t in takes:
        t.rejected = _take_rejection(t, X_WO, open_posture, ik, q_home, checker, giver)
    feasible = [t for t in takes if t.rejected is None]
    return ([t for t in feasible if _take_fits(t)] + [t for t in feasible if not _take_fits(t)]
            + [t for t in takes if t.rejected is not None])


def _take_fits(take: GraspCandidate) -> bool:
    return take.width_m <= OPENING_M["top_pinch"][1]


def take_closed_posture(take: GraspCandidate, closed_posture) -> np.ndarray:
    """The posture the taker closes to for ``take``: ``closed_posture``, but with the thumb's flexor at 0
    when the object is wider across the pinch than the top pinch's opening. No finger reaches the far
    side of such an object, so a flexed thumb only pushes it off the palm once the giver lets go."""
    posture = np.array(closed_posture, dtype=float)
    if not _take_fits(take):
        posture[THUMB_FLEXOR] = 0.0
    return posture


def _take_rejection(t: GraspCandidate, X_WO, open_posture, ik: ArmIk, q_home, checker, giver) -> Optional[str]:
    out_of_reach = _reach_rejection(ik, ((t.X_WH, "take"), (t.X_WH_pregrasp, "below"), (t.X_WH_stage, "stage")))
    if out_of_reach:
        return out_of_reach
    try:
        # As the task's chain is solved (vitadrake.sim.tasks._solve_chain): from its lowest pose, the stage.
        q = ik.solve(t.X_WH_stage, q_home)
        for X in (t.X_WH_pregrasp, t.X_WH):
            q = ik.solve(X, q)
        t.q_grasp = q
    except IkError as error:
        return f"no arm configuration reaches it: {error}"
    if checker is not None:
        depth, what = checker.path_penetration([t.X_WH_stage, t.X_WH_pregrasp, t.X_WH], X_WO, open_posture,
                                               other=giver)
        if depth > checker.tolerance_m:
            what = "giver's hand" if what == "other hand" else what
            return f"the open hand would go {1000 * depth:.1f} mm into the {what} on its way in"
    return None

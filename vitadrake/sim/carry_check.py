"""The object as the hand carries it, against the carrying robot's own arm.

A pick's carry runs sideways across the approach; carried towards the robot's base it can drive the
object into the arm's own upper arm or forearm, which knocks it out of the hand (``sim_pick_out_of_view``
at seed 2: the camera, carried 30 cm towards the base, hit the upper arm at the end of the carry and
fell). The grasp checker (vitadrake.sim.grasps.GraspChecker) knows only the open hand; this plant holds
the whole robot, arm and hand, as the simulator builds it (``add_robot``), and the object's convex
pieces on a free body, and measures the signed distance from the object to the arm's links along a
planned arm trajectory, the object riding rigidly with the hand. The hand's own bodies are left out:
they hold the object.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, Convex, GeometrySet, ProximityProperties
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.framework import DiagramBuilder

from vitadrake.geometry.descriptions import ArmDescription, HandDescription
from vitadrake.geometry.robot_model import add_robot

# How close the carried object may come to the arm's links, m: the arm's PD tracking lag and the object's
# slip in the hand (about a centimetre over a lift) are not in the plan.
CARRY_CLEARANCE_M = 0.01
# How often the trajectory is sampled, s: a carry at 0.2 m/s moves 1 cm between samples.
CARRY_CHECK_STEP_S = 0.05


class CarryChecker:
    """The robot (``hand`` on ``arm``, base at ``X_WB``, hand base at ``X_FH`` in the flange) and the object
    (``object_pieces``: its convex pieces, in O), for ``first_hit``."""

    def __init__(self, hand: HandDescription, arm: ArmDescription, X_WB: RigidTransform, X_FH: RigidTransform,
                 object_pieces: Sequence[Path], clearance_m: float = CARRY_CLEARANCE_M):
        self.clearance_m = float(clearance_m)
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        parser = Parser(self.plant)
        parser.SetAutoRenaming(True)
        self.hand_instance, self.arm_instance = add_robot(parser, hand, arm, X_WB, X_FH, "carry")
        self.object_body = self.plant.AddRigidBody("carried_object", self.plant.AddModelInstance("carried_object"),
                                                   SpatialInertia.SolidSphereWithMass(0.1, 0.05))
        props = ProximityProperties()
        object_ids = [self.plant.RegisterCollisionGeometry(self.object_body, RigidTransform(), Convex(str(p)),
                                                           f"object_{k}", props) for k, p in enumerate(object_pieces)]
        self.plant.Finalize()
        robot_ids = {instance: [gid for b in self.plant.GetBodyIndices(instance)
                                for gid in self.plant.GetCollisionGeometriesForBody(self.plant.get_body(b))]
                     for instance in (self.hand_instance, self.arm_instance)}
        # Only the object's pairs with the arm's links count: the robot's own pairs are the simulator's
        # business, and the hand holds the object.
        filters = self.scene_graph.collision_filter_manager()
        filters.Apply(CollisionFilterDeclaration().ExcludeWithin(
            GeometrySet(robot_ids[self.hand_instance] + robot_ids[self.arm_instance])))
        filters.Apply(CollisionFilterDeclaration().ExcludeBetween(GeometrySet(object_ids),
                                                                  GeometrySet(robot_ids[self.hand_instance])))
        self._object_ids = set(object_ids)
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self._plant_context = self.plant.GetMyMutableContextFromRoot(self._context)
        self._sg_context = self.scene_graph.GetMyContextFromRoot(self._context)
        self._arm_indices = np.array([self.plant.GetJointByName(name, self.arm_instance).position_start()
                                      for name in arm.joints])
        self._hand_frame = self.plant.GetFrameByName(hand.base_frame, self.hand_instance)

    def closest(self, q_arm, X_HO: RigidTransform) -> tuple:
        """(distance, link): the signed distance, m, from the object held at ``X_HO`` in the hand's base
        frame to the nearest of the arm's links with the arm at ``q_arm`` (the descriptor's joint order),
        and that link's name; (inf, "") when none is within ``clearance_m``."""
        q = self.plant.GetPositions(self._plant_context)
        q[self._arm_indices] = np.asarray(q_arm, dtype=float)
        self.plant.SetPositions(self._plant_context, q)
        X_WH = self._hand_frame.CalcPoseInWorld(self._plant_context)
        self.plant.SetFreeBodyPose(self._plant_context, self.object_body, X_WH @ X_HO)
        query = self.scene_graph.get_query_output_port().Eval(self._sg_context)
        inspector = query.inspector()
        nearest, link = np.inf, ""
        for pair in query.ComputeSignedDistancePairwiseClosestPoints(self.clearance_m):
            other = pair.id_B if pair.id_A in self._object_ids else pair.id_A
            if pair.distance < nearest:
                nearest = pair.distance
                link = self.plant.GetBodyFromFrameId(inspector.GetFrameId(other)).name()
        return float(nearest), link

    def first_hit(self, arm_q, X_HO: RigidTransform, t_start: float, t_end: float,
                  step_s: float = CARRY_CHECK_STEP_S) -> Optional[tuple]:
        """The first time in [``t_start``, ``t_end``] at which the object, held at ``X_HO``, comes within
        ``clearance_m`` of an arm link as the arm follows ``arm_q`` (a PiecewisePolynomial of the arm's
        joints): (t, distance, link), or None when it keeps clear throughout."""
        count = max(2, int(np.ceil((t_end - t_start) / step_s)) + 1)
        for t in np.linspace(t_start, t_end, count):
            distance, link = self.closest(arm_q.value(t).ravel(), X_HO)
            if distance < self.clearance_m:
                return float(t), distance, link
        return None

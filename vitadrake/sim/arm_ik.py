"""Inverse kinematics of one robot (arm + hand) for scripted end-effector waypoints.

``ArmIk`` holds a plant of one robot alone (built by the same ``add_robot`` as every other plant, so
joint names and limits agree with the simulator's) and solves, for a desired pose ``X_WH`` of the hand
base frame H, the arm's joint angles with Drake's ``InverseKinematics``: a position constraint and an
orientation constraint on H (tolerances ``position_tolerance_m`` / ``angle_tolerance_rad``) and a
quadratic cost pulling towards the seed (the previous waypoint), so consecutive waypoints get nearby
solutions and the arm never flips between IK branches mid-motion, and the origins of the arm's links
beyond the shoulder kept ``min_link_height_m`` above the table top (z = 0), so no solution folds the
wrist through the table. Hand joints are held where they are
(they are not the IK's to move). ``solve_path`` densifies a straight end-effector segment (translation
interpolated linearly, rotation by slerp) so that the arm follows the line, not a joint-space arc.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import Solve

from vitadrake.geometry.descriptions import ArmDescription, HandDescription
from vitadrake.geometry.robot_model import add_robot


class IkError(RuntimeError):
    """No joint angles reach the requested hand pose (out of reach, or against a joint limit)."""


def interpolate_pose(X_a: RigidTransform, X_b: RigidTransform, s: float) -> RigidTransform:
    """The pose a share ``s`` in [0, 1] of the way from ``X_a`` to ``X_b`` (lerp + slerp)."""
    q = X_a.rotation().ToQuaternion().slerp(s, X_b.rotation().ToQuaternion())
    from pydrake.math import RotationMatrix

    return RigidTransform(RotationMatrix(q), (1 - s) * X_a.translation() + s * X_b.translation())


class ArmIk:
    """IK of one arm carrying one hand; see the module docstring.

    hand, arm: the robot's descriptors; X_WB: arm base in W; X_FH: hand base in the arm flange.
    The arm's joints are returned in the descriptor's ``joints`` order."""

    def __init__(self, hand: HandDescription, arm: ArmDescription, X_WB: RigidTransform, X_FH: RigidTransform,
                 position_tolerance_m: float = 1e-4, angle_tolerance_rad: float = 1e-3,
                 min_link_height_m: float = 0.07):
        self.plant = MultibodyPlant(0.0)
        parser = Parser(self.plant)
        parser.SetAutoRenaming(True)
        self.hand_instance, self.arm_instance = add_robot(parser, hand, arm, X_WB, X_FH, "ik")
        self.plant.Finalize()
        self.context = self.plant.CreateDefaultContext()
        self.hand_frame = self.plant.GetFrameByName(hand.base_frame, self.hand_instance)
        self.arm_joints = [self.plant.GetJointByName(name, self.arm_instance) for name in arm.joints]
        self.arm_indices = np.array([j.position_start() for j in self.arm_joints])
        self.position_tolerance_m = float(position_tolerance_m)
        self.angle_tolerance_rad = float(angle_tolerance_rad)
        # The arm's links beyond the shoulder keep their origins this high above W's z = 0 (the table
        # top): the nearest IK solution may otherwise fold the wrist down through the table.
        self.min_link_height_m = float(min_link_height_m)
        bodies = [self.plant.get_body(b) for b in self.plant.GetBodyIndices(self.arm_instance)]
        self._low_frames = [b.body_frame() for b in bodies[2:]]
        self._reach = self._reach_bound()

    def _reach_bound(self) -> tuple:
        """(c, u, h, r, R): the first joint's origin c and unit axis u in W, the height h along u and
        radius r of the circle the second joint's origin turns on about that axis, and R, the sum of the fixed distances from the
        second joint's origin, joint by joint, to H's origin: no configuration puts H farther than R
        from that circle (the triangle inequality; joint limits only shrink it)."""
        context = self.plant.CreateDefaultContext()
        first = self.arm_joints[0]
        if not all(hasattr(j, "revolute_axis") for j in self.arm_joints):
            return np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.0, 0.0, np.inf   # a sliding joint: no fixed bound
        X_WF = first.frame_on_parent().CalcPoseInWorld(context)
        c = X_WF.translation()
        u = X_WF.rotation().multiply(np.asarray(first.revolute_axis(), dtype=float))
        u = u / np.linalg.norm(u)
        points = [j.frame_on_child().CalcPoseInWorld(context).translation() for j in self.arm_joints[1:]]
        points.append(self.hand_frame.CalcPoseInWorld(context).translation())
        offset = points[0] - c
        h = float(offset @ u)
        r = float(np.linalg.norm(offset - h * u))
        R = float(sum(np.linalg.norm(b - a) for a, b in zip(points[:-1], points[1:])))
        return c, u, h, r, R

    def reach(self, p_WH) -> tuple:
        """(distance, reach): how far the hand base position ``p_WH`` lies from the circle of the second
        joint's origin, and the most the arm can put between them (see ``_reach_bound``). A position with
        distance > reach is out of reach whatever the orientation."""
        c, u, h, r, R = self._reach
        d = np.asarray(p_WH, dtype=float) - c
        axial = float(d @ u)
        radial = float(np.linalg.norm(d - axial * u))
        return float(np.hypot(radial - r, axial - h)), R

    def hand_pose(self, q_arm) -> RigidTransform:
        """Forward kinematics: ``X_WH`` at the arm joint angles ``q_arm``."""
        q = self.plant.GetPositions(self.context)
        q[self.arm_indices] = q_arm
        self.plant.SetPositions(self.context, q)
        return self.hand_frame.CalcPoseInWorld(self.context)

    def solve(self, X_WH: RigidTransform, q_seed, restarts: int = 12) -> np.ndarray:
        """Arm joint angles placing the hand base at ``X_WH``, nearest ``q_seed``. The local solver
        starts from ``q_seed``; if that fails, from ``restarts`` seeded perturbations of it (wrist joints
        flipped by multiples of pi/2 first: the usual reason a nearby start fails). Raises IkError."""
        q_seed = np.asarray(q_seed, dtype=float)
        rng = np.random.default_rng(0)
        starts = [q_seed]
        for k in range(restarts):
            start = q_seed.copy()
            start[3:] += rng.choice([-np.pi / 2, 0.0, np.pi / 2], size=len(start) - 3)
            start[:3] += rng.normal(0.0, 0.3, size=3)
            starts.append(start)
        best, error = None, None
        for start in starts:
            try:
                q = self._solve_from(X_WH, q_seed, start)
            except IkError as e:
                error = e
                continue
            if best is None or np.linalg.norm(q - q_seed) < np.linalg.norm(best - q_seed):
                best = q
            if start is q_seed:
                break
        if best is None:
            raise error
        return best

    def _solve_from(self, X_WH: RigidTransform, q_seed, q_start) -> np.ndarray:
        ik = InverseKinematics(self.plant, with_joint_limits=True)
        q = ik.q()
        tol = self.position_tolerance_m
        p = X_WH.translation()
        ik.AddPositionConstraint(self.hand_frame, np.zeros(3), self.plant.world_frame(), p - tol, p + tol)
        ik.AddOrientationConstraint(self.plant.world_frame(), X_WH.rotation(), self.hand_frame,
                                    RigidTransform().rotation(), self.angle_tolerance_rad)
        for frame in self._low_frames:
            ik.AddPositionConstraint(frame, np.zeros(3), self.plant.world_frame(),
                                     np.array([-np.inf, -np.inf, self.min_link_height_m]), np.full(3, np.inf))
        full_seed = self.plant.GetPositions(self.context)
        full_seed[self.arm_indices] = q_start
        prog = ik.get_mutable_prog()
        # Hand joints stay put; the arm is pulled towards the seed.
        others = np.setdiff1d(np.arange(self.plant.num_positions()), self.arm_indices)
        for i in others:
            prog.AddBoundingBoxConstraint(full_seed[i], full_seed[i], q[i])
        prog.AddQuadraticErrorCost(np.eye(len(self.arm_indices)), np.asarray(q_seed, dtype=float), q[self.arm_indices])
        prog.SetInitialGuess(q, full_seed)
        result = Solve(prog)
        if not result.is_success():
            raise IkError(f"no arm configuration reaches the hand pose p_WH = {np.round(p, 4).tolist()} "
                          f"(rpy {np.round(X_WH.rotation().ToRollPitchYaw().vector(), 3).tolist()}) from seed "
                          f"{np.round(q_seed, 3).tolist()}: {result.get_solution_result()}")
        return np.asarray(result.GetSolution(q))[self.arm_indices]

    def nearest_equivalent(self, q_arm, q_reference) -> np.ndarray:
        """``q_arm`` with each joint moved by the multiple of 2 pi (within its limits) that brings it
        nearest ``q_reference``: the same hand pose, with the least winding left to reach the reference
        (a wrist parked near its +-2 pi limit can leave a later straight segment no room)."""
        q = np.array(q_arm, dtype=float)
        lower = np.array([j.position_lower_limits()[0] for j in self.arm_joints])
        upper = np.array([j.position_upper_limits()[0] for j in self.arm_joints])
        for i in range(len(q)):
            options = [q[i] + 2 * np.pi * k for k in (-2, -1, 0, 1, 2)]
            options = [v for v in options if lower[i] - 1e-9 <= v <= upper[i] + 1e-9]
            q[i] = min(options, key=lambda v: abs(v - q_reference[i]))
        return q

    def solve_path(self, X_a: RigidTransform, X_b: RigidTransform, q_seed, samples: int = 8) -> np.ndarray:
        """Joint angles at ``samples`` evenly spaced poses of the straight segment from ``X_a`` (excluded)
        to ``X_b`` (included): shape (samples, n_arm)."""
        out = []
        q = np.asarray(q_seed, dtype=float)
        for s in np.linspace(0.0, 1.0, samples + 1)[1:]:
            q = self.solve(interpolate_pose(X_a, X_b, float(s)), q)
            out.append(q)
        return np.array(out)

"""The robot model: a MultibodyPlant of every arm and hand, its point cloud P_R and its taxels at q.

No Systems here: the estimator's LeafSystems call these functions. The plant holds only the robots
(no object, no table), so ``num_positions()`` is the length of the estimator's ``robot_positions``
input and its order is the plant's position order.

The robot point cloud is sampled once per body from the body's collision geometry (primitives, convex
pieces or meshes), evened out with Drake's ``PointCloud.VoxelizedDownSample``, and moved rigidly with
the body's pose at q, so evaluating it costs one small matrix product per body.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Sequence

import numpy as np
import trimesh
from pydrake.geometry import Box, Capsule, Convex, Cylinder, Ellipsoid, Mesh, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import BodyIndex
from pydrake.perception import PointCloud
from pydrake.systems.framework import DiagramBuilder

from vitadrake.geometry.descriptions import (ArmDescription, HandDescription, load_arm_description,
                                             load_hand_description)
from vitadrake.geometry.taxel_layout import TaxelLayout, load_taxel_layout


@dataclasses.dataclass
class RobotSpec:
    """One arm (optional) carrying one hand. Without an arm the hand base is welded at ``X_WB``."""

    hand: HandDescription
    arm: ArmDescription | None = None
    X_WB: RigidTransform = dataclasses.field(default_factory=RigidTransform)   # arm base (or hand base) in W
    X_FH: RigidTransform = dataclasses.field(default_factory=RigidTransform)   # hand base in the arm flange
    name: str = ""

    @classmethod
    def from_files(cls, hand: str | Path | HandDescription, arm: str | Path | ArmDescription | None = None,
                   **kwargs) -> "RobotSpec":
        if not isinstance(hand, HandDescription):
            hand = load_hand_description(hand)
        if arm is not None and not isinstance(arm, ArmDescription):
            arm = load_arm_description(arm)
        return cls(hand=hand, arm=arm, **kwargs)


@dataclasses.dataclass
class _Taxels:
    body_index: np.ndarray   # (N,) index into RobotModel.bodies
    p_BT: np.ndarray         # (N, 3) taxel centres in their bodies
    n_B: np.ndarray          # (N, 3) normals in their bodies
    thresholds: np.ndarray   # (N,)
    names: list
    hand: np.ndarray         # (N,) which hand (index into RobotModel.specs) each taxel is on


class RobotModel:
    """Kinematics, point cloud and taxels of the robots in a scenario."""

    def __init__(self, specs: Sequence[RobotSpec], point_spacing: float = 0.005, seed: int = 0):
        if not specs:
            raise ValueError("RobotModel needs at least one RobotSpec (a hand, with or without an arm)")
        if not point_spacing > 0:
            raise ValueError(f"point_spacing must be positive, got {point_spacing}")
        self.specs = list(specs)
        builder = DiagramBuilder()
        # Discrete SAP so that the hands' <mimic> tags are honoured rather than warned about; only
        # kinematics is used here.
        self.plant, self.scene_graph = AddMultibodyPlant(
            MultibodyPlantConfig(time_step=0.001, discrete_contact_approximation="sap"), builder)
        parser = Parser(self.plant)
        parser.SetAutoRenaming(True)
        self.hand_instances = []
        self.arm_instances = []
        self.layouts: list[TaxelLayout] = []
        for k, spec in enumerate(self.specs):
            hand, arm = add_robot(parser, spec.hand, spec.arm, spec.X_WB, spec.X_FH, spec.name or f"robot{k}")
            self.arm_instances.append(arm)
            self.hand_instances.append(hand)
            self.layouts.append(load_taxel_layout(spec.hand.taxels_path()))
        self.plant.Finalize()
        self._diagram = builder.Build()
        self._diagram_context = self._diagram.CreateDefaultContext()
        self._context = self.plant.GetMyMutableContextFromRoot(self._diagram_context)
        # Every body but the world, in body-index order.
        self.bodies = [self.plant.get_body(BodyIndex(i)) for i in range(1, self.plant.num_bodies())]
        self._body_pos = {b.index(): i for i, b in enumerate(self.bodies)}
        self.taxels = self._resolve_taxels()
        self._palms = self._resolve_palms()
        self._couplings = self._resolve_couplings()
        self.point_spacing = point_spacing
        self._points_B, self._point_body = self._sample_points(point_spacing, seed)
        # Each body's points bounded by a sphere in its frame (centre, radius), for robot_points_near_W.
        self._body_spheres = self._bounding_spheres()

    # --- sizes and names -------------------------------------------------------------------------
    def num_positions(self) -> int:
        return self.plant.num_positions()

    def position_names(self) -> list[str]:
        return list(self.plant.GetPositionNames(add_model_instance_prefix=True))

    def num_taxels(self) -> int:
        return len(self.taxels.names)

    def default_positions(self) -> np.ndarray:
        return self.plant.GetPositions(self.plant.CreateDefaultContext())

    def check_positions(self, q, name: str = "robot_positions") -> np.ndarray:
        q = np.asarray(q, dtype=float).reshape(-1)
        if q.shape != (self.num_positions(),):
            raise ValueError(f"{name}: expected {self.num_positions()} joint positions "
                             f"(the plant's order: {self.position_names()}), got {q.size}")
        if not np.all(np.isfinite(q)):
            raise ValueError(f"{name}: joint positions must be finite, got NaN or inf at "
                             f"{[self.position_names()[i] for i in np.flatnonzero(~np.isfinite(q))]}")
        return q

    def apply_couplings(self, q) -> np.ndarray:
        """``q`` with every coupled joint (a hand's distal joints) set from its driver by the hand's
        coupling: ``ability_four_bar`` (the exact linkage, vitadrake.geometry.four_bar) or
        ``linear:<multiplier>[:<offset>]`` (a URDF mimic). Devices report only the driven joints;
        this fills in the rest so the robot cloud and taxels sit where the fingers really are."""
        q = self.check_positions(q).copy()
        for joint_index, driver_index, coupling in self._couplings:
            q[joint_index] = coupling(q[driver_index])
        return q

    def _resolve_couplings(self):
        couplings = []
        for spec, instance in zip(self.specs, self.hand_instances):
            for c in spec.hand.coupled_joints:
                for name in (c.joint, c.driver):
                    if not self.plant.HasJointNamed(name, instance):
                        raise ValueError(f"hand {spec.hand.name!r}: coupled joint {name!r} is not in its model")
                joint = self.plant.GetJointByName(c.joint, instance).position_start()
                driver = self.plant.GetJointByName(c.driver, instance).position_start()
                couplings.append((joint, driver, coupling_function(spec.hand, c)))
        return couplings

    # --- kinematics ------------------------------------------------------------------------------
    def body_poses(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (B, 3, 3) and translations (B, 3) of every robot body in W at q."""
        q = self.check_positions(q)
        # Setting the same positions again would discard the plant's cached kinematics: the tactile
        # sensor and the robot cloud of one step both ask for the same q.
        if not np.array_equal(q, self.plant.GetPositions(self._context)):
            self.plant.SetPositions(self._context, q)
        R = np.empty((len(self.bodies), 3, 3))
        p = np.empty((len(self.bodies), 3))
        for i, body in enumerate(self.bodies):
            X = self.plant.EvalBodyPoseInWorld(self._context, body)
            R[i] = X.rotation().matrix()
            p[i] = X.translation()
        return R, p

    def robot_points_W(self, q, poses=None) -> np.ndarray:
        """The robot point cloud P_R at q, in W, shape (M, 3)."""
        R, p = poses if poses is not None else self.body_poses(q)
        out = np.empty_like(self._points_B)
        for i, (start, stop) in enumerate(self._point_body):
            if stop > start:
                out[start:stop] = self._points_B[start:stop] @ R[i].T + p[i]
        return out

    def robot_points_near_W(self, q, center_W, radius: float, poses=None) -> np.ndarray:
        """The points of P_R (``robot_points_W``) within ``radius`` of ``center_W``, in W: only the
        bodies whose bounding sphere reaches that sphere are posed (an arm's links far from a held
        object are not), and of their points only those inside it are returned (a hand's near bodies
        hold tens of thousands, nearly all too far to touch the object). Body order, then point
        order, as in robot_points_W."""
        R, p = poses if poses is not None else self.body_poses(q)
        center_W = np.asarray(center_W, dtype=float)
        centers_B, radii = self._body_spheres
        near = np.linalg.norm(np.einsum("bij,bj->bi", R, centers_B) + p - center_W, axis=1) <= radius + radii
        # One matrix product per near body beats both a batched gather and a test in each body's frame
        # (measured: 0.96 ms against 4.4 and 1.5 ms for 12 bodies, 20814 points).
        chunks = [self._points_B[start:stop] @ R[i].T + p[i] for i, (start, stop) in enumerate(self._point_body)
                  if near[i] and stop > start]
        if not chunks:
            return np.zeros((0, 3))
        p_W = np.concatenate(chunks)
        offset = p_W - center_W
        return p_W[np.einsum("ij,ij->i", offset, offset) <= radius * radius]

    def _bounding_spheres(self) -> tuple[np.ndarray, np.ndarray]:
        centers, radii = np.zeros((len(self._point_body), 3)), np.full(len(self._point_body), -np.inf)
        for i, (start, stop) in enumerate(self._point_body):
            if stop > start:
                points = self._points_B[start:stop]
                centers[i] = 0.5 * (points.min(axis=0) + points.max(axis=0))
                radii[i] = np.max(np.linalg.norm(points - centers[i], axis=1))
        return centers, radii

    def palm_poses_W(self, q, poses=None) -> np.ndarray:
        """Each hand's palm in W at q, (H, 4, 4) homogeneous matrices, in spec order: the pose of the
        body every one of the hand's taxels hangs from (``palm_bodies``), which moves a held object
        while the fingers close and roll over it."""
        R, p = poses if poses is not None else self.body_poses(q)
        out = np.tile(np.eye(4), (len(self._palms), 1, 1))
        out[:, :3, :3], out[:, :3, 3] = R[self._palms], p[self._palms]
        return out

    def palm_bodies(self) -> list:
        """Each hand's palm: the nearest body that all its taxels' bodies descend from (the Ability
        Hand's base; a rigid sensor's one link), in spec order."""
        return [self.bodies[i] for i in self._palms]

    def _resolve_palms(self) -> np.ndarray:
        parent = {}
        for j in self.plant.GetJointIndices():
            joint = self.plant.get_joint(j)
            parent[joint.child_body().index()] = joint.parent_body().index()

        def chain(body_index):   # the body and its ancestors, nearest first
            out = [body_index]
            while out[-1] in parent:
                out.append(parent[out[-1]])
            return out

        palms = []
        for h, (spec, instance) in enumerate(zip(self.specs, self.hand_instances)):
            base = self.plant.GetFrameByName(spec.hand.base_frame, instance).body().index()
            # A hand without taxels: its base frame's body.
            bodies = {self.bodies[b].index() for b in self.taxels.body_index[self.taxels.hand == h]} or {base}
            chains = [chain(b) for b in sorted(bodies)]
            common = set(chains[0]).intersection(*chains[1:])
            palm = next(b for b in chains[0] if b in common)
            palms.append(self._body_pos.get(palm, self._body_pos[base]))   # the world itself: the base instead
        return np.array(palms, dtype=int)

    def taxels_W(self, q, poses=None) -> tuple[np.ndarray, np.ndarray]:
        """Positions p_WS and unit normals n_WS of every taxel at q, each (N, 3), in layout order."""
        R, p = poses if poses is not None else self.body_poses(q)
        Rb = R[self.taxels.body_index]
        p_WS = np.einsum("nij,nj->ni", Rb, self.taxels.p_BT) + p[self.taxels.body_index]
        n_WS = np.einsum("nij,nj->ni", Rb, self.taxels.n_B)
        return p_WS, n_WS

    # --- construction helpers --------------------------------------------------------------------
    def _resolve_taxels(self) -> _Taxels:
        body_index, p_BT, n_B, thresholds, names, hand = [], [], [], [], [], []
        for h, (spec, instance, layout) in enumerate(zip(self.specs, self.hand_instances, self.layouts)):
            for t in layout.taxels:
                if not self.plant.HasFrameNamed(t.frame, instance):
                    raise ValueError(f"taxel {t.name!r} of hand {spec.hand.name!r}: frame {t.frame!r} is not in the "
                                     f"hand model {str(spec.hand.model_path())!r}")
                frame = self.plant.GetFrameByName(t.frame, instance)
                X_BF = frame.GetFixedPoseInBodyFrame()
                body_index.append(self._body_pos[frame.body().index()])
                p_BT.append(X_BF @ np.asarray(t.position, dtype=float))
                n_B.append(X_BF.rotation() @ np.asarray(t.normal, dtype=float))
                thresholds.append(t.threshold)
                names.append(f"{spec.name or spec.hand.name}/{t.name}")
                hand.append(h)
        return _Taxels(np.array(body_index, dtype=int), np.array(p_BT), np.array(n_B), np.array(thresholds), names,
                       np.array(hand, dtype=int))

    def _sample_points(self, spacing: float, seed: int):
        inspector = self.scene_graph.model_inspector()
        rng = np.random.default_rng(seed)
        chunks, ranges, start = [], [], 0
        for body in self.bodies:
            pts = []
            for gid in self.plant.GetCollisionGeometriesForBody(body):
                mesh = _shape_to_trimesh(inspector.GetShape(gid))
                if mesh is None:
                    continue
                n = max(8, int(np.ceil(4.0 * mesh.area / spacing**2)))
                sample, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
                X_BG = inspector.GetPoseInFrame(gid)
                pts.append(np.asarray(sample) @ X_BG.rotation().matrix().T + X_BG.translation())
            if pts:
                cloud = PointCloud(sum(len(x) for x in pts))
                cloud.mutable_xyzs()[:] = np.concatenate(pts).T
                down = np.asarray(cloud.VoxelizedDownSample(spacing).xyzs()).T.copy()
            else:
                down = np.zeros((0, 3))
            chunks.append(down)
            ranges.append((start, start + len(down)))
            start += len(down)
        return np.concatenate(chunks) if chunks else np.zeros((0, 3)), ranges

    @property
    def num_points(self) -> int:
        return len(self._points_B)


def coupling_function(hand: HandDescription, coupled):
    """The function giving a coupled joint's angle from its driver's (``coupled``: one of
    ``hand.coupled_joints``): ``ability_four_bar`` (vitadrake.geometry.four_bar) or
    ``linear:<multiplier>[:<offset>]`` (a URDF mimic)."""
    from vitadrake.geometry import four_bar

    if coupled.coupling == "ability_four_bar":
        return four_bar.distal_angle
    if coupled.coupling.startswith("linear:"):
        parts = [float(v) for v in coupled.coupling.split(":")[1:]]
        multiplier, offset = parts[0], (parts[1] if len(parts) > 1 else 0.0)
        return lambda x, m=multiplier, o=offset: m * x + o  # noqa: E731
    raise ValueError(f"hand {hand.name!r}: coupling {coupled.coupling!r} of joint {coupled.joint!r} is "
                     "unknown; expected 'ability_four_bar' or 'linear:<multiplier>[:<offset>]'")


def add_robot(parser: Parser, hand: HandDescription, arm: "ArmDescription | None", X_WB: RigidTransform,
              X_FH: RigidTransform, name: str):
    """Add one hand (and its arm, if any) to ``parser``'s plant: instances ``<name>_hand`` and
    ``<name>_arm``, the arm base welded to the world at ``X_WB`` and the hand base to the arm flange at
    ``X_FH`` (without an arm the hand base is welded at ``X_WB``). Every plant of a scenario's robots
    (RobotModel's, the simulator's) is built by this one function, so they agree on names and order.
    Returns (hand instance, arm instance or None)."""
    plant = parser.plant()
    hand_instance = _add_model(parser, hand.model_path(), f"{name}_hand")
    hand_base = plant.GetFrameByName(hand.base_frame, hand_instance)
    if arm is None:
        plant.WeldFrames(plant.world_frame(), hand_base, X_WB)
        return hand_instance, None
    arm_instance = _add_model(parser, arm.model_path(), f"{name}_arm")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(arm.base_frame, arm_instance), X_WB)
    plant.WeldFrames(plant.GetFrameByName(arm.flange_frame, arm_instance), hand_base, X_FH)
    return hand_instance, arm_instance


def _add_model(parser: Parser, path: Path, instance_name: str):
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"robot model file {str(path)!r} does not exist")
    instances = parser.AddModels(str(path))
    if len(instances) != 1:
        raise ValueError(f"robot model {str(path)!r} holds {len(instances)} models; expected exactly one")
    parser.plant().RenameModelInstance(instances[0], instance_name)
    return instances[0]


def _shape_to_trimesh(shape) -> trimesh.Trimesh | None:
    if isinstance(shape, Box):
        return trimesh.creation.box(extents=[shape.width(), shape.depth(), shape.height()])
    if isinstance(shape, Sphere):
        return trimesh.creation.icosphere(subdivisions=2, radius=shape.radius())
    if isinstance(shape, Cylinder):
        return trimesh.creation.cylinder(radius=shape.radius(), height=shape.length(), sections=24)
    if isinstance(shape, Capsule):
        return trimesh.creation.capsule(height=shape.length(), radius=shape.radius(), count=[24, 12])
    if isinstance(shape, Ellipsoid):
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale([shape.a(), shape.b(), shape.c()])
        return m
    if isinstance(shape, Convex):
        hull = shape.GetConvexHull()  # Drake's own hull, already scaled
        vertices = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
        return trimesh.convex.convex_hull(vertices)
    if isinstance(shape, Mesh):
        if not shape.source().is_path():
            return None
        m = trimesh.load(str(shape.source().path()), force="mesh")
        m.apply_scale(shape.scale3())
        return m
    return None

"""The simulated plant of a scenario: table, robots (arm + hand) and free objects, ready to simulate.

``build_scene(scenario, builder)`` adds to a ``DiagramBuilder`` a ``MultibodyPlant`` + ``SceneGraph``
made from ``scenario.plant_config`` (discrete; SAP is required for the hands' mimic joints, which Drake
turns into coupler constraints only SAP honours) and returns a :class:`SimScene` with the handles a
station needs. No tasks, cameras or controllers here: those are built on top.

What goes into the plant:

- **Table**: an anchored box ``TABLE_SIZE_M`` (2 x 2 x 0.1 m) centred under the world origin, its top
  face at ``z = table_top_z`` (0 by default), friction ``DEFAULT_FRICTION``. The robots' bases (welded to
  the world) may sit on it.
- **Robots**: each scenario robot as ``vitadrake.geometry.robot_model.RobotModel`` builds it: the hand
  model is parsed first, then the arm; the arm base is welded to the world at ``X_WB``, the hand base to
  the arm's flange at ``X_FH`` (no arm: the hand base to the world at ``X_WB``). Model instances are
  named ``<robot.name>_hand`` and ``<robot.name>_arm``.
- **Actuators and gains**: the shipped URDFs declare transmissions (UR5e: 6 actuators; each Ability
  Hand: 6, in its command order). Any revolute or prismatic joint of an arm or hand that has no actuator
  gets one (``AddJointActuator``) before Finalize -- except a joint driven by another through a coupling
  (a URDF ``<mimic>`` or the hand descriptor's ``coupled_joints``): SAP's coupler constraint moves it,
  and a PD actuator on it would fight the constraint. After Finalize every actuator gets PD gains
  (``JointActuator.set_controller_gains``) scaled to its effort limit: ``kp = effort_limit /
  ARM_FULL_EFFORT_ERROR_RAD`` (0.01 rad, so a UR5e shoulder gets 15000 N m/rad, a wrist 2800) for arm
  joints, ``effort_limit / HAND_FULL_EFFORT_ERROR_RAD`` (0.02 rad) for hand joints, whose effort limit
  the scene first lowers from the model's (6 N m, the motors' stall torque) to
  ``HAND_GRIP_EFFORT_LIMIT_NM`` (0.4 N m: ~8 N at a fingertip, a firm grip): the fingers hold their
  posture stiffly in free space and squeeze a grasped object with a bounded force. At the full 6 N m
  the fingers sank 1-2 cm into objects, and a soft PD
  instead let unloaded fingers sag by 10 degrees; and ``kd = PD_DAMPING_TIME_S * kp`` (0.05 s: overdamped, settling in ~0.1 s). An actuator
  without an effort limit uses ``DEFAULT_EFFORT_LIMIT``. With PD gains, each model instance's
  ``plant.get_desired_state_input_port(instance)`` takes ``[q_d; v_d]`` of its actuated joints in
  actuator order (see :meth:`SimScene.hold_desired_state`); the actuation input adds feed-forward torque.
- **Collision filters**: every geometry of a robot (its hand and its arm together) is excluded from
  colliding with the rest of that robot (``CollisionFilterDeclaration().ExcludeWithin``): fully curled
  fingers reach the palm in these models. Different robots still collide with each other.
- **Objects**: each scenario object is a *free* body (never welded) in its own model instance named
  ``object.name``. Mass: the override ``mass`` or the descriptor's (a bare mesh with neither:
  ``DEFAULT_OBJECT_MASS_KG``). Inertia: the mesh's volume properties (trimesh, uniform density) scaled to
  that mass, about the centre of mass. Visual: the mesh as OBJ with normals (``drake_obj_path``).
  Collision: a convex decomposition of the mesh (:func:`convex_decomposition`, V-HACD through the
  ``vhacdx`` package, parameters :class:`DecompositionParams`), each piece a ``Convex`` with friction
  ``DEFAULT_FRICTION``. Point contact treats a non-convex ``Mesh`` as its convex hull (a mug's handle
  hole would be filled, its cavity solid), hence the decomposition. The pieces are cached as OBJ files
  in ``cache_dir()/"convex"/<key>/`` keyed by the mesh's vertex/face bytes and the parameters.
- **Contact** (with the plant's default ``hydroelastic_with_fallback``; ``point`` makes everything point
  contact). The table is rigid-hydroelastic. A convex object (one piece: its mesh's volume is at least
  ``CONVEX_VOLUME_RATIO`` of its hull's, and then the piece is that exact hull) is compliant-hydroelastic
  (``OBJECT_HYDROELASTIC_MODULUS_PA``): point contact gives a convex-on-box pair one contact point, and a
  box resting on one face then rocks forever (measured: 0.36 rad/s after 1 s). A decomposed object uses
  point contact: each resting piece contributes its own point, so it rests stably, and compliant
  hydroelastic pieces cost ~5x (the default mug alone: 0.9x real time hydroelastic, 4.8x point).
  ``build_scene(..., object_contact="point" | "hydroelastic")`` forces one or the other. The robots'
  primitives have no hydroelastic properties and always touch objects through point contact.
- **Initial poses**: ``X_WO_initial`` of each object is drawn once at build time, in the scenario's
  object order, with ``RandomGenerator(scenario.random_seed)`` (``vitadrake.scenario.drawn_object_poses``;
  a fixed pose is just its value), and set as the body's default pose, so ``CreateDefaultContext`` already has it;
  :meth:`SimScene.set_initial_object_poses` writes them into a context again.

Errors before any simulation (ValueError, or FileNotFoundError for a missing file; each names the
scenario field): a missing mesh or descriptor, a mesh with no volume (not closed, or zero volume), an
object of a size the hand cannot hold or whose grids cannot be baked (``scenario.check_object_size``), an
object whose lowest point lies below the table top at its initial pose, an object resting on the table
that would not stand there (its centre of mass past its footprint: ``resting.not_standing``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import List, Optional

import numpy as np
import trimesh
from pydrake.geometry import (AddCompliantHydroelasticProperties, AddContactMaterial,
                              AddRigidHydroelasticProperties, Box, CollisionFilterDeclaration, Convex, Mesh,
                              ProximityProperties)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import (JointActuatorIndex, JointIndex, ModelInstanceIndex, PdControllerGains,
                                    RotationalInertia, SpatialInertia)

from vitadrake.geometry.descriptions import (load_arm_description, load_hand_description,
                                             load_object_description)
from vitadrake.geometry.mesh_io import check_one_part, check_watertight, drake_obj_path, load_mesh, write_obj_with_normals
from vitadrake.geometry.robot_model import add_robot
from vitadrake.geometry.resting import not_standing
from vitadrake.paths import cache_dir
from vitadrake.scenario import (Scenario, check_fixed_pose, check_object_size, check_unique_names, drawn_object_poses,
                                resolve_path)

TABLE_SIZE_M = (2.0, 2.0, 0.1)
DEFAULT_FRICTION = CoulombFriction(static_friction=0.8, dynamic_friction=0.6)
DEFAULT_OBJECT_MASS_KG = 0.1
# How objects touch the rigid-hydroelastic table (see the module docstring, "Contact"): a compliant
# hydroelastic object gets this modulus (1 MPa: a hard rubber; 0.15 kg on a 12 x 8 cm face sinks ~1 um) and
# resolution hint (unused by Convex, which Drake tessellates from its own faces).
OBJECT_HYDROELASTIC_MODULUS_PA = 1.0e6
OBJECT_HYDROELASTIC_RESOLUTION_M = 0.01
OBJECT_CONTACT_MODES = ("auto", "point", "hydroelastic")
# A mesh whose volume is at least this share of its convex hull's is treated as convex: one piece.
CONVEX_VOLUME_RATIO = 0.98
# A convex collision piece keeps at most this many vertices (``thinned_hull``); the shipped objects' hulls
# have at most 1 248 (the tin), and are not thinned.
MAX_HULL_VERTICES = 2000
ARM_FULL_EFFORT_ERROR_RAD = 0.01
HAND_FULL_EFFORT_ERROR_RAD = 0.02
# The simulated hand's joints press with at most this torque: the grip force (see the module docstring).
HAND_GRIP_EFFORT_LIMIT_NM = 0.4
PD_DAMPING_TIME_S = 0.05
DEFAULT_EFFORT_LIMIT = 10.0
# An object's lowest point may sit this far below the table top (rounding of a pose written in mm).
TABLE_PENETRATION_TOLERANCE_M = 1e-4
# An object whose lowest point is within this of the table top rests on it, and must stand there: its
# centre of mass over its footprint (vitadrake.geometry.resting.not_standing).
RESTING_GAP_M = 0.005


@dataclasses.dataclass(frozen=True)
class DecompositionParams:
    """V-HACD (vhacdx) parameters of an object's convex decomposition.

    max_convex_hulls: at most this many pieces (16: enough to keep a mug's handle hole and cavity open
        while the step stays cheap; the shipped mug gets 16 pieces in ~3 s, a box 1).
    resolution: voxels of the volume V-HACD splits (100k: a 4 mm wall is still a few voxels thick).
    minimum_volume_percent_error: stop splitting a piece once its hull exceeds it by this % of volume.
    max_recursion_depth: depth of the split tree.
    max_vertices_per_hull: vertex budget of each piece (Drake's Convex cost grows with it).
    shrink_wrap: project the hull vertices onto the source surface.
    fill_mode: how the voxel interior is found ("flood", "surface", "raycast").
    """

    max_convex_hulls: int = 16
    resolution: int = 100_000
    minimum_volume_percent_error: float = 1.0
    max_recursion_depth: int = 10
    max_vertices_per_hull: int = 64
    shrink_wrap: bool = True
    fill_mode: str = "flood"

    def vhacd_kwargs(self) -> dict:
        return dict(maxConvexHulls=self.max_convex_hulls, resolution=self.resolution,
                    minimumVolumePercentErrorAllowed=self.minimum_volume_percent_error,
                    maxRecursionDepth=self.max_recursion_depth, shrinkWrap=self.shrink_wrap,
                    fillMode=self.fill_mode, maxNumVerticesPerCH=self.max_vertices_per_hull,
                    asyncACD=False, minEdgeLength=2, findBestPlane=False)


def convex_decomposition(mesh: trimesh.Trimesh, params: DecompositionParams = DecompositionParams()) -> List[Path]:
    """OBJ files (with normals, metres, the mesh's frame) of the convex pieces of ``mesh``.

    Cached in ``cache_dir()/"convex"/<key>/piece_NNN.obj``, ``key`` the SHA-256 of the mesh's vertex
    and face arrays and of ``params``; a folder is written under a temporary name and renamed into
    place, so a reader never sees half of one. A convex mesh yields one piece."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps(dataclasses.asdict(params), sort_keys=True).encode())
    if len(mesh.vertices) > MAX_HULL_VERTICES:   # only such a mesh's hull can be thinned (the key of others stands)
        h.update(f"hull of at most {MAX_HULL_VERTICES} vertices".encode())
    key = h.hexdigest()[:24]
    root = cache_dir() / "convex"
    folder = root / key
    manifest = folder / "pieces.json"
    if manifest.is_file():
        names = json.loads(manifest.read_text())["pieces"]
        paths = [folder / n for n in names]
        if all(p.is_file() for p in paths):
            return paths
    hull = mesh.convex_hull
    if mesh.volume >= CONVEX_VOLUME_RATIO * hull.volume:
        # (Nearly) convex already: its hull beats V-HACD's voxel-sized approximation.
        hulls = [thinned_hull(hull, MAX_HULL_VERTICES)]
    else:
        hulls = _vhacd_pieces(mesh, params)
    root.mkdir(parents=True, exist_ok=True)
    return _write_pieces(root, folder, key, hulls, params)


def _vhacd_pieces(mesh: trimesh.Trimesh, params: DecompositionParams) -> List[trimesh.Trimesh]:
    import vhacdx  # noqa: PLC0415 (a compiled dependency; imported only when a decomposition is made)

    faces = np.column_stack((np.full(len(mesh.faces), 3), mesh.faces)).ravel().astype(np.uint32)
    pieces = vhacdx.compute_vhacd(np.asarray(mesh.vertices, dtype=np.float64), faces, **params.vhacd_kwargs())
    hulls = []
    for vertices, _ in pieces:
        if len(vertices) < 4:
            continue
        try:
            hull = trimesh.Trimesh(vertices=np.asarray(vertices)).convex_hull
        except Exception:  # degenerate (flat) piece: qhull fails
            continue
        if hull.volume > 0:
            hulls.append(hull)
    if not hulls:  # V-HACD found nothing usable: fall back to the convex hull
        hulls = [thinned_hull(mesh.convex_hull, MAX_HULL_VERTICES)]
    return hulls


def thinned_hull(hull: trimesh.Trimesh, max_vertices: int) -> trimesh.Trimesh:
    """``hull`` (convex), or when it has more than ``max_vertices`` vertices the hull of that many of them,
    each the farthest from those taken before (spread over the surface: the thinned hull lies inside
    the original, within about the spacing's sagitta, a few tenths of a millimetre for a scanned 7 cm
    body). Contact with a hull of every vertex of a fine mesh is what slows the plant: an ellipsoid of
    81 920 faces ran at 0.01 of real time."""
    v = np.asarray(hull.vertices)
    if len(v) <= max_vertices:
        return hull
    chosen = [int(np.argmax(np.linalg.norm(v - v.mean(axis=0), axis=1)))]
    d = np.linalg.norm(v - v[chosen[0]], axis=1)
    for _ in range(max_vertices - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(v - v[i], axis=1))
    return trimesh.Trimesh(vertices=v[chosen]).convex_hull


def _write_pieces(root: Path, folder: Path, key: str, hulls, params: DecompositionParams) -> List[Path]:
    tmp = root / f"{key}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    names = [f"piece_{i:03d}.obj" for i in range(len(hulls))]
    for name, hull in zip(names, hulls):
        write_obj_with_normals(hull, tmp / name)
    (tmp / "pieces.json").write_text(json.dumps({"pieces": names, "params": dataclasses.asdict(params)}))
    try:
        if (folder / "pieces.json").is_file():
            # Another run wrote the same pieces meanwhile (the key is their content's), and may be reading
            # them: keep theirs rather than delete them under it.
            raise FileExistsError(folder)
        if folder.exists():      # a folder left incomplete
            shutil.rmtree(folder, ignore_errors=True)
        tmp.rename(folder)
    except OSError:  # another process put it there first: use theirs
        shutil.rmtree(tmp, ignore_errors=True)
    return [folder / n for n in names]


@dataclasses.dataclass
class SceneObject:
    """One object of the scene: its scenario name, model instance, free body and what it was made of."""

    name: str
    model_instance: ModelInstanceIndex
    body: object           # RigidBody
    mass: float
    mesh_path: Path        # the OBJ with normals used as visual geometry (metres)
    collision_pieces: List[Path]
    X_WO_initial: RigidTransform


@dataclasses.dataclass
class SceneRobot:
    name: str
    arm_instance: Optional[ModelInstanceIndex]
    hand_instance: ModelInstanceIndex


class SimScene:
    """Handles to the simulated plant built by :func:`build_scene`.

    plant, scene_graph: the systems (already added to the builder; the plant is finalized).
    robots: per scenario robot, its arm (None without one) and hand model instances.
    objects: per scenario object, a :class:`SceneObject` (free body, mass, initial pose).
    table_top_z: height of the table's top face in W, m.
    robot_position_indices / robot_velocity_indices: indices into the plant's full q / v of the robots'
        joints, in the order a ``RobotModel`` built from the same robots uses (its ``position_names()``),
        so ``q[scene.robot_position_indices]`` is the estimator's ``robot_positions``.
    """

    def __init__(self, plant: MultibodyPlant, scene_graph, robots: List[SceneRobot], objects: List[SceneObject],
                 table_top_z: float, robot_position_names: List[str]):
        self.plant = plant
        self.scene_graph = scene_graph
        self.robots = robots
        self.objects = objects
        self.table_top_z = table_top_z
        self.robot_position_names = list(robot_position_names)
        names = list(plant.GetPositionNames(add_model_instance_prefix=True))
        self.robot_position_indices = np.array([names.index(n) for n in self.robot_position_names], dtype=int)
        # Each robot joint has one position and one velocity: map positions to velocities through joints.
        joint_of_position = {}
        for i in range(plant.num_joints()):
            joint = plant.get_joint(JointIndex(i))
            for k in range(joint.num_positions()):
                joint_of_position[joint.position_start() + k] = joint
        self.robot_velocity_indices = np.array(
            [joint_of_position[int(i)].velocity_start() for i in self.robot_position_indices], dtype=int)

    @property
    def model_instances(self) -> dict:
        """Every model instance of the scene by name (``<robot>_arm``, ``<robot>_hand``, objects)."""
        out = {}
        for r in self.robots:
            if r.arm_instance is not None:
                out[self.plant.GetModelInstanceName(r.arm_instance)] = r.arm_instance
            out[self.plant.GetModelInstanceName(r.hand_instance)] = r.hand_instance
        for o in self.objects:
            out[o.name] = o.model_instance
        return out

    @property
    def object_bodies(self) -> list:
        return [o.body for o in self.objects]

    def robot_positions(self, plant_context) -> np.ndarray:
        """The robots' joint angles in RobotModel's order (the estimator's ``robot_positions``)."""
        return self.plant.GetPositions(plant_context)[self.robot_position_indices]

    def set_initial_object_poses(self, plant_context) -> None:
        """Puts every object at its ``X_WO_initial`` (drawn at build time with ``random_seed``), at rest."""
        for o in self.objects:
            self.plant.SetFreeBodyPose(plant_context, o.body, o.X_WO_initial)
            self.plant.SetFreeBodySpatialVelocity(plant_context, o.body, _zero_spatial_velocity())

    def robot_instances(self) -> list:
        """The robots' model instances (each robot's arm, if any, then its hand)."""
        out = []
        for r in self.robots:
            if r.arm_instance is not None:
                out.append(r.arm_instance)
            out.append(r.hand_instance)
        return out

    def hold_desired_state(self, plant_context, instance: ModelInstanceIndex) -> np.ndarray:
        """``[q; 0]`` of ``instance``'s actuated joints (actuator order) at the positions in
        ``plant_context``: the value of ``plant.get_desired_state_input_port(instance)`` that holds the
        current pose."""
        q = self.plant.GetPositions(plant_context)
        qd = []
        for index in self.plant.GetJointActuatorIndices(instance):
            joint = self.plant.get_joint_actuator(index).joint()
            qd.append(q[joint.position_start()])
        return np.concatenate([qd, np.zeros(len(qd))])


def prepare_object_files(scenario: Scenario, table_top_z: float = 0.0,
                         decomposition: DecompositionParams = DecompositionParams(), progress: bool = True) -> None:
    """Makes the cached files the simulator derives from the scenario's objects -- each mesh's convex
    pieces (``convex_decomposition``) and its object model's signed-distance grid -- as ``build_scene``
    and the front end would, so that the processes started after it (an evaluation's workers) find them
    instead of each making its own. Raises as ``build_scene`` does for an object it cannot read.
    ``progress``: show the progress of baking a signed-distance grid."""
    from vitadrake.geometry.object_model import load_object_model

    for i, (obj, X_WO) in enumerate(zip(scenario.objects, drawn_object_poses(scenario))):
        data = _read_object(scenario, i, obj, X_WO, table_top_z)
        convex_decomposition(data.mesh, decomposition)
        load_object_model(data.visual_path, progress=progress)


def _zero_spatial_velocity():
    from pydrake.multibody.math import SpatialVelocity

    return SpatialVelocity(np.zeros(3), np.zeros(3))


def build_scene(scenario: Scenario, builder, table_top_z: float = 0.0,
                decomposition: DecompositionParams = DecompositionParams(), object_contact: str = "auto") -> SimScene:
    """Adds the scenario's plant (table, robots, free objects) to ``builder``; see the module docstring.

    Raises ValueError / FileNotFoundError naming the scenario field for bad input, before anything is
    simulated. ``scenario.plant_config`` must be discrete (time_step > 0) and its contact model
    ``hydroelastic_with_fallback`` (the default) or ``point``: the shipped robots have no hydroelastic
    properties, which a strictly ``hydroelastic`` model would need.

    object_contact: how objects touch the table (see ``OBJECT_CONTACT_MODES``): "auto" (compliant
        hydroelastic for an object of one convex piece, point contact for a decomposed one), "point"
        or "hydroelastic" (all objects). Robots always touch objects through point contact."""
    config = scenario.plant_config
    if object_contact not in OBJECT_CONTACT_MODES:
        raise ValueError(f"object_contact: {object_contact!r} is not one of {OBJECT_CONTACT_MODES}")
    if config.contact_model not in ("hydroelastic_with_fallback", "point"):
        raise ValueError(f"scenario field 'plant_config.contact_model': {config.contact_model!r} is not supported "
                         "by the simulated scene; use 'hydroelastic_with_fallback' (default) or 'point' (the "
                         "shipped robot models have no hydroelastic properties)")
    config = scenario.plant_config
    if not config.time_step > 0:
        raise ValueError("scenario field 'plant_config.time_step': the simulated scene needs a discrete plant "
                         f"(time_step > 0) so that SAP honours the hands' mimic joints; got {config.time_step}")
    if not scenario.robots:
        raise ValueError("scenario field 'robots': the scenario has no robots")
    # Resolve every file and read every object mesh first: errors come before the plant is touched.
    check_unique_names([r.name for r in scenario.robots], "robots")
    check_unique_names([o.name for o in scenario.objects], "objects")
    robot_files = []
    for i, robot in enumerate(scenario.robots):
        hand = load_hand_description(resolve_path(scenario, robot.hand, f"robots[{i}].hand"))
        arm = load_arm_description(resolve_path(scenario, robot.arm, f"robots[{i}].arm")) if robot.arm else None
        check_fixed_pose(robot.X_WB, f"robots[{i}].X_WB")
        check_fixed_pose(robot.X_FH, f"robots[{i}].X_FH")
        robot_files.append((robot, hand, arm))
    object_data = [_read_object(scenario, i, obj, X_WO, table_top_z)
                   for i, (obj, X_WO) in enumerate(zip(scenario.objects, drawn_object_poses(scenario)))]

    plant, scene_graph = AddMultibodyPlant(config, builder)
    _add_table(plant, table_top_z)
    parser = Parser(plant)
    parser.SetAutoRenaming(True)
    robots: List[SceneRobot] = []
    hand_specs = []
    for robot, hand, arm in robot_files:
        hand_instance, arm_instance = add_robot(parser, hand, arm, robot.X_WB.GetDeterministicValue(),
                                                robot.X_FH.GetDeterministicValue(), robot.name)
        robots.append(SceneRobot(robot.name, arm_instance, hand_instance))
        hand_specs.append((hand_instance, _coupled_joint_names(hand)))
        if arm_instance is not None:
            _add_missing_actuators(plant, arm_instance, set())
    for hand_instance, coupled in hand_specs:
        _add_missing_actuators(plant, hand_instance, coupled)

    hand_instances = {instance for instance, _ in hand_specs}
    for k in range(plant.num_actuators()):
        actuator = plant.get_joint_actuator(JointActuatorIndex(k))
        if actuator.joint().model_instance() in hand_instances:
            actuator.set_effort_limit(HAND_GRIP_EFFORT_LIMIT_NM)

    objects = []
    for data in object_data:
        objects.append(_add_object(plant, data, decomposition, object_contact))
    plant.Finalize()

    arm_instances = {r.arm_instance for r in robots if r.arm_instance is not None}
    for k in range(plant.num_actuators()):
        actuator = plant.get_joint_actuator(JointActuatorIndex(k))
        effort = actuator.effort_limit()
        if not np.isfinite(effort) or effort <= 0:
            effort = DEFAULT_EFFORT_LIMIT
        error = ARM_FULL_EFFORT_ERROR_RAD if actuator.model_instance() in arm_instances else HAND_FULL_EFFORT_ERROR_RAD
        kp = effort / error
        actuator.set_controller_gains(PdControllerGains(p=kp, d=PD_DAMPING_TIME_S * kp))

    manager = scene_graph.collision_filter_manager()
    for robot in robots:
        bodies = []
        for instance in (robot.arm_instance, robot.hand_instance):
            if instance is not None:
                bodies += [plant.get_body(b) for b in plant.GetBodyIndices(instance)]
        geometries = plant.CollectRegisteredGeometries(bodies)
        manager.Apply(CollisionFilterDeclaration().ExcludeWithin(geometries))

    names = _robot_position_names(robot_files)
    return SimScene(plant, scene_graph, robots, objects, table_top_z, names)


# ---------------------------------------------------------------------------------------------------
# Helpers


@dataclasses.dataclass
class _ObjectData:
    name: str
    mass: float
    mesh: trimesh.Trimesh
    visual_path: Path
    pieces: List[Path]
    X_WO: RigidTransform


def _read_object(scenario: Scenario, i: int, obj, X_WO: RigidTransform, table_top_z: float) -> _ObjectData:
    field = f"objects[{i}]"
    if bool(obj.description) == bool(obj.mesh):
        raise ValueError(f"scenario field '{field}': give exactly one of 'description' and 'mesh'")
    if obj.description:
        desc = load_object_description(resolve_path(scenario, obj.description, f"{field}.description"))
        try:
            path = desc.mesh_path()
        except FileNotFoundError as error:
            raise FileNotFoundError(f"scenario field '{field}.description': {error}") from None
        scale, mass, mesh_field = desc.scale, desc.mass, f"{field}.description"
    else:
        path = resolve_path(scenario, obj.mesh, f"{field}.mesh")
        scale, mass, mesh_field = obj.mesh_scale, DEFAULT_OBJECT_MASS_KG, f"{field}.mesh"
    if obj.mass is not None:
        if not obj.mass > 0:
            raise ValueError(f"scenario field '{field}.mass': must be positive, got {obj.mass}")
        mass = obj.mass
    try:
        mesh = load_mesh(path, scale=scale)
    except (ValueError, FileNotFoundError) as error:
        raise type(error)(f"scenario field '{mesh_field}': {error}") from None
    try:
        # Here, naming the user's file: the object model is built from a converted copy in the cache.
        check_watertight(mesh, str(path))
        check_one_part(mesh, str(path))
    except ValueError as error:
        raise ValueError(f"scenario field '{mesh_field}': {error}") from None
    size_field = f"{field}.mesh_scale" if obj.mesh and scale != 1.0 else mesh_field
    # The first object is the one the task grasps (the static control grasps nothing).
    check_object_size(mesh.extents, size_field, path.name, grasped=i == 0 and scenario.task.name != "static")
    lowest = float(np.min(X_WO.multiply(mesh.vertices.T)[2]))
    if lowest < table_top_z - TABLE_PENETRATION_TOLERANCE_M:
        raise ValueError(f"scenario field '{field}.X_WO_initial': object {obj.name!r} reaches {lowest:.4f} m, below "
                         f"the table top at z = {table_top_z} m (inside the table); raise it by at least "
                         f"{table_top_z - lowest:.4f} m")
    if lowest < table_top_z + RESTING_GAP_M:
        # A body that would tip over as the simulation starts, before anything touches it, is in none of
        # the poses the task was planned for (a hull of random points, its centre of mass 22 mm past the
        # one vertex it stood on, turned 52 degrees and rolled 25 mm in 0.4 s).
        why = not_standing(X_WO.multiply(mesh.vertices.T).T, X_WO.multiply(np.asarray(mesh.center_mass, dtype=float)))
        if why:
            raise ValueError(f"scenario field '{field}.X_WO_initial': object {obj.name!r} would not stand on the "
                             f"table as placed: {why}; turn it onto a face it stands on (its rotation, or the mesh "
                             "file re-exported standing)")
    visual = drake_obj_path(path, scale=scale)
    return _ObjectData(obj.name, float(mass), mesh, visual, [], X_WO)


def _add_table(plant: MultibodyPlant, top_z: float) -> None:
    size = TABLE_SIZE_M
    X_WT = RigidTransform([0.0, 0.0, top_z - size[2] / 2])
    shape = Box(*size)
    world = plant.world_body()
    properties = ProximityProperties()
    AddContactMaterial(friction=DEFAULT_FRICTION, properties=properties)
    AddRigidHydroelasticProperties(properties=properties)
    plant.RegisterCollisionGeometry(world, X_WT, shape, "table", properties)
    plant.RegisterVisualGeometry(world, X_WT, shape, "table_visual", np.array([0.55, 0.42, 0.3, 1.0]))


def _object_proximity_properties(hydroelastic: bool) -> ProximityProperties:
    properties = ProximityProperties()
    AddContactMaterial(friction=DEFAULT_FRICTION, properties=properties)
    if hydroelastic:
        AddCompliantHydroelasticProperties(resolution_hint=OBJECT_HYDROELASTIC_RESOLUTION_M,
                                           hydroelastic_modulus=OBJECT_HYDROELASTIC_MODULUS_PA,
                                           properties=properties)
    return properties


def _add_object(plant: MultibodyPlant, data: _ObjectData, decomposition: DecompositionParams,
                object_contact: str) -> SceneObject:
    mesh = data.mesh
    instance = plant.AddModelInstance(data.name)
    p_OBcm = np.asarray(mesh.center_mass, dtype=float)
    # trimesh's moment_inertia: about the centre of mass, axes of the mesh frame, for mesh.density.
    I = np.asarray(mesh.moment_inertia, dtype=float) * (data.mass / float(mesh.mass))
    I = 0.5 * (I + I.T)
    inertia = SpatialInertia.MakeFromCentralInertia(
        data.mass, p_OBcm, RotationalInertia(I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]))
    body = plant.AddRigidBody(data.name, instance, inertia)
    plant.RegisterVisualGeometry(body, RigidTransform(), Mesh(str(data.visual_path)), f"{data.name}_visual",
                                 np.array([0.8, 0.8, 0.85, 1.0]))
    pieces = convex_decomposition(mesh, decomposition)
    hydroelastic = object_contact == "hydroelastic" or (object_contact == "auto" and len(pieces) == 1)
    for k, piece in enumerate(pieces):
        plant.RegisterCollisionGeometry(body, RigidTransform(), Convex(str(piece)), f"{data.name}_collision_{k}",
                                        _object_proximity_properties(hydroelastic))
    plant.SetDefaultFloatingBaseBodyPose(body, data.X_WO)
    return SceneObject(data.name, instance, body, data.mass, data.visual_path, pieces, data.X_WO)


def _coupled_joint_names(hand) -> set:
    """Joints moved by a coupling: the descriptor's coupled joints and the URDF's ``<mimic>`` joints."""
    names = {c.joint for c in hand.coupled_joints}
    path = hand.model_path()
    if path.suffix.lower() == ".urdf":
        for joint in ET.parse(str(path)).getroot().iter("joint"):
            if joint.find("mimic") is not None:
                names.add(joint.get("name"))
    return names


def _add_missing_actuators(plant: MultibodyPlant, instance: ModelInstanceIndex, coupled: set) -> None:
    # (Before Finalize, GetJointActuatorIndices(instance) is empty: look at every actuator.)
    actuated = {plant.get_joint_actuator(JointActuatorIndex(k)).joint().index() for k in range(plant.num_actuators())}
    for joint_index in plant.GetJointIndices(instance):
        joint = plant.get_joint(joint_index)
        if joint.num_velocities() != 1 or joint.index() in actuated or joint.name() in coupled:
            continue
        if joint.type_name() not in ("revolute", "prismatic"):
            continue
        plant.AddJointActuator(f"{joint.name()}_actuator", joint, DEFAULT_EFFORT_LIMIT)


def _robot_position_names(robot_files) -> List[str]:
    """The position names of a robots-only plant built as RobotModel builds it (its order)."""
    plant = MultibodyPlant(0.001)
    parser = Parser(plant)
    parser.SetAutoRenaming(True)
    for robot, hand, arm in robot_files:
        add_robot(parser, hand, arm, robot.X_WB.GetDeterministicValue(), robot.X_FH.GetDeterministicValue(),
                  robot.name)
    plant.Finalize()
    return list(plant.GetPositionNames(add_model_instance_prefix=True))

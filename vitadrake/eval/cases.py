"""Constructed grasp configurations with known ground truth, for tests and ``vitadrake bench``.

A case places fingertip-like capsules on the object's surface at its true pose: each finger's distal
phalanx touches the surface at a chosen contact point, a proximal phalanx leads away from the object,
and a palm block sits behind them, so the robot cloud has the density and extent of a real hand's.
Six taxels sit on each distal pad around the contact point (30 for five fingers, like the Ability
Hand); the ones within ``contact_tolerance_m`` of the surface read as active. Contact points are
chosen greedily so that the contacts constrain all six pose parameters (largest log-determinant of the
contact normals' 6x6 information matrix), which is what a real grasp does and what makes the true
pose the unique rest state of the energy. Every finger is checked not to penetrate the object at the
true pose.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from pydrake.math import RigidTransform, RotationMatrix

from vitadrake.estimation.tactile_sensor import TactileParams
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import perturb_about, rotation_exp, transform_points

# The tactile sensing of a case: its readings are made at the contacts, each active taxel touching the
# object, with no skin spreading a load onto the taxels around it (and ``write_case_robot`` puts every
# taxel on one link), so every taxel over its threshold is a peak of the readings.
CASE_TACTILE = TactileParams(spill_radius_m=0.0)


@dataclasses.dataclass
class GraspCase:
    X_WO_true: RigidTransform
    p_WS: np.ndarray          # (30, 3) every taxel position in W
    n_WS: np.ndarray          # (30, 3) taxel outward normals in W
    active: np.ndarray        # (30,) bool: taxels touching the object at the true pose
    taxel_values: np.ndarray  # (30,) raw 12-bit readings consistent with ``active``
    p_WR: np.ndarray          # (M, 3) robot point cloud in W
    threshold: float = 150.0
    capsules_W: list = dataclasses.field(default_factory=list)   # (a, b, radius) of each phalanx, in W
    palm_W: tuple = ()                                           # (X_W_palm, extents) of the palm block

    @property
    def active_indices(self) -> np.ndarray:
        return np.flatnonzero(self.active)


def _capsule_points(a: np.ndarray, b: np.ndarray, radius: float, spacing: float, rng) -> np.ndarray:
    length = float(np.linalg.norm(b - a))
    mesh = trimesh.creation.capsule(height=length, radius=radius, count=[16, 8])
    n = max(16, int(4 * mesh.area / spacing**2))
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
    pts = np.asarray(pts) + [0, 0, length / 2]  # capsule from z = 0 to z = length
    z = (b - a) / length
    R = _frame_with_z(z)
    return pts @ R.T + a


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _voxel_downsample(points: np.ndarray, spacing: float) -> np.ndarray:
    from pydrake.perception import PointCloud

    cloud = PointCloud(len(points))
    cloud.mutable_xyzs()[:] = points.T
    return np.asarray(cloud.VoxelizedDownSample(spacing).xyzs()).T.copy()


def _information(c: np.ndarray, n: np.ndarray) -> np.ndarray:
    w = np.concatenate([np.cross(c, n) / 0.05, n])  # rotation part in units of a 5 cm lever
    return np.outer(w, w)


def make_grasp_case(model: ObjectModel, seed: int = 0, max_active: int = 12, min_information: float = 0.1,
                    attempts: int = 30, **kwargs) -> GraspCase:
    """A seeded grasp of ``model`` (see the module docstring) whose active taxels determine the pose:
    at least three of them, and the smallest eigenvalue of their contact information matrix at least
    ``min_information`` (else the true pose is not the only rest state and no solver could find it).
    Grasps are drawn from the seed until one qualifies."""
    last_error = None
    for attempt in range(attempts):
        try:
            case = _make_grasp(model, np.random.default_rng([seed, attempt]), max_active=max_active, **kwargs)
        except ValueError as e:
            last_error = e
            continue
        if case.active.sum() >= 3 and (min_information <= 0 or case_information(case) >= min_information):
            return case
    raise ValueError(f"no grasp of {model.name!r} with seed {seed} determines the pose after {attempts} attempts"
                     + (f" (last: {last_error})" if last_error else ""))


def case_information(case: "GraspCase") -> float:
    """Smallest eigenvalue of the information matrix of the active taxels' contact normals (object
    frame, rotations in units of a 5 cm lever): zero when some motion leaves every contact in place."""
    R = case.X_WO_true.rotation().matrix()
    p_O = transform_points(case.X_WO_true.inverse(), case.p_WS[case.active])
    n_O = case.n_WS[case.active] @ R
    info = sum((_information(c, -n) for c, n in zip(p_O, n_O)), np.zeros((6, 6)))
    return float(np.linalg.eigvalsh(info)[0])


def _make_grasp(model: ObjectModel, rng, num_fingers: int = 5, finger_radius: float = 0.008,
                pad_length: float = 0.022, point_spacing: float = 0.004, contact_tolerance_m: float = 0.0008,
                conform_distance_m: float = 0.002, max_active: int = 12,
                X_WO_true: RigidTransform | None = None) -> GraspCase:
    if X_WO_true is None:
        w = rng.normal(size=3)
        X_WO_true = RigidTransform(RotationMatrix(rotation_exp(w / np.linalg.norm(w) * rng.uniform(0, np.pi))),
                                   rng.uniform(-0.05, 0.05, 3) + [0.0, 0.0, 0.3])
    candidates = rng.permutation(len(model.points_O))[:400]
    info = np.eye(6) * 1e-6
    fingers = []   # (contact point, normal, tangent) in O
    robot_O, taxels_O, normals_O, capsules_O = [], [], [], []
    for c_idx in _greedy_order(model, candidates, info):
        if len(fingers) == num_fingers:
            break
        c, n = model.points_O[c_idx], model.normals_O[c_idx]
        if any(np.linalg.norm(c - f[0]) < 2.5 * finger_radius for f in fingers):
            continue
        t1 = np.cross(n, rng.normal(size=3))
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        axis_centre = c + n * finger_radius
        a, b = axis_centre - t1 * pad_length / 2, axis_centre + t1 * pad_length / 2
        # Proximal phalanx: from the pad's far end, leaning away from the surface.
        lean = t1 + 1.2 * n
        c_end = b + lean / np.linalg.norm(lean) * 0.04
        pts = np.concatenate([_capsule_points(a, b, finger_radius, point_spacing, rng),
                              _capsule_points(b, c_end, finger_radius * 1.1, point_spacing, rng)])
        phi, _ = model.signed_distance(pts)
        if phi.min() < -0.0001:  # this finger would pass into the object somewhere: pick another
            continue
        # A pad rests on a face, not on an edge: just behind the contact the object must be solid,
        # just in front of it free.
        probe, _ = model.signed_distance(np.array([c - 0.0015 * n, c + 0.0015 * n]))
        if not (probe[0] < -0.0012 and probe[1] > 0.0012):
            continue
        offsets = [(-0.007, -1), (0.0, -1), (0.007, -1), (-0.007, 1), (0.0, 1), (0.007, 1)]
        for along, side in offsets:
            ang = side * 0.2  # radians around the pad's axis, either side of the contact line
            radial = -n * np.cos(ang) + t2 * np.sin(ang)
            taxels_O.append(axis_centre + t1 * along + radial * finger_radius)
            normals_O.append(radial)
        robot_O.append(pts)
        capsules_O.append((a, b, finger_radius))
        capsules_O.append((b, c_end, finger_radius * 1.1))
        fingers.append((c, n, t1))
        info = info + _information(c, n)
    if len(fingers) < num_fingers:
        raise ValueError(f"could not place {num_fingers} non-penetrating fingers on {model.name!r}")
    # A palm block behind the fingers' centroid, clear of the object.
    centre = np.mean([f[0] + f[1] * 0.05 for f in fingers], axis=0)
    out = centre / max(np.linalg.norm(centre), 1e-9)
    palm = trimesh.creation.box(extents=[0.08, 0.07, 0.02])
    palm_pts, _ = trimesh.sample.sample_surface(palm, 3000, seed=rng)
    X_O_palm = RigidTransform(RotationMatrix(_frame_with_z(out)), centre + out * (model.radius + 0.03))
    palm_pts = transform_points(X_O_palm, palm_pts)
    if model.signed_distance(palm_pts)[0].min() < 0.002:
        raise ValueError(f"the palm block of this grasp would touch {model.name!r}; try another seed")
    robot_O.append(palm_pts)
    p_OR = _voxel_downsample(np.concatenate(robot_O), point_spacing)
    taxels_O = np.array(taxels_O)
    normals_O = np.array(normals_O)
    # Fingertip pads are soft: a taxel within ``conform_distance_m`` of the surface is pressed onto it
    # and faces it, as a compliant pad conforms to a curved face.
    phi_taxel, grad = model.signed_distance(taxels_O)
    conform = np.abs(phi_taxel) < conform_distance_m
    taxels_O[conform] = model.closest_surface_points(taxels_O[conform])
    normals_O[conform] = -grad[conform] / np.linalg.norm(grad[conform], axis=1, keepdims=True)
    phi_taxel, _ = model.signed_distance(taxels_O)
    # A taxel reads when its pad presses on a face: touching, with the object solid just behind it and
    # free just in front, as on a face and not by an edge (a taxel over a rim presses on nothing).
    behind, _ = model.signed_distance(taxels_O + 0.0015 * normals_O)
    ahead, _ = model.signed_distance(taxels_O - 0.0015 * normals_O)
    flat = (np.abs(behind + 0.0015) < 0.0004) & (np.abs(ahead - 0.0015) < 0.0004)
    active = (np.abs(phi_taxel) < contact_tolerance_m) & flat
    if active.sum() > max_active:
        # Keep the ones that say most about the pose (greedy log-det), as a grasp spread over the
        # fingers would, rather than a cluster on one pad.
        keep = list(_greedy_order(model, np.flatnonzero(active), np.eye(6) * 1e-6,
                                  points=taxels_O, normals=-normals_O))[:max_active]
        active = np.zeros_like(active)
        active[keep] = True
    values = np.where(active, rng.integers(400, 3500, len(active)), rng.integers(0, 60, len(active))).astype(float)
    R = X_WO_true.rotation().matrix()
    capsules_W = [(X_WO_true @ a, X_WO_true @ b, r) for a, b, r in capsules_O]
    return GraspCase(X_WO_true, transform_points(X_WO_true, taxels_O), normals_O @ R.T, active, values,
                     transform_points(X_WO_true, p_OR), capsules_W=capsules_W,
                     palm_W=(X_WO_true @ X_O_palm, (0.08, 0.07, 0.02)))


def write_case_robot(case: GraspCase, folder):
    """Write the grasp's fingers and palm as a rigid robot (URDF, one link welded to the world, no
    joints) with its 30-taxel layout into ``folder``, so the whole estimator Diagram can run on the
    case. Returns the HandDescription to put in a RobotSpec."""
    from pathlib import Path

    from vitadrake.geometry.descriptions import HandDescription
    from vitadrake.geometry.taxel_layout import TaxelLayout, TaxelSpec, save_taxel_layout

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    geometry = []
    for k, (a, b, r) in enumerate(case.capsules_W):
        length = float(np.linalg.norm(b - a))
        X = RigidTransform(RotationMatrix(_frame_with_z(b - a)), (a + b) / 2)
        rpy = X.rotation().ToRollPitchYaw().vector()
        geometry.append(f'<collision name="phalanx{k}"><origin xyz="{_fmt(X.translation())}" rpy="{_fmt(rpy)}"/>'
                        f'<geometry><capsule radius="{r:.9g}" length="{length:.9g}"/></geometry></collision>')
    X_palm, extents = case.palm_W
    geometry.append(f'<collision name="palm"><origin xyz="{_fmt(X_palm.translation())}" '
                    f'rpy="{_fmt(X_palm.rotation().ToRollPitchYaw().vector())}"/>'
                    f'<geometry><box size="{_fmt(extents)}"/></geometry></collision>')
    urdf = ('<?xml version="1.0"?>\n<robot name="grasp_case">\n<link name="base">\n'
            '<inertial><mass value="0.5"/><inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/></inertial>\n'
            + "\n".join(geometry) + "\n</link>\n</robot>\n")
    (folder / "grasp_case.urdf").write_text(urdf)
    layout = TaxelLayout(sensor="grasp_case", units="raw_12bit", taxels=[
        TaxelSpec(name=f"taxel{i}", frame="base", position=[float(v) for v in p], normal=[float(v) for v in n],
                  threshold=case.threshold) for i, (p, n) in enumerate(zip(case.p_WS, case.n_WS))])
    save_taxel_layout(layout, folder / "grasp_case_taxels.yaml")
    return HandDescription(name="grasp_case", model="grasp_case.urdf", taxels="grasp_case_taxels.yaml",
                           base_frame="base", source_dir=str(folder))


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in v)


def _greedy_order(model: ObjectModel, candidates: np.ndarray, info: np.ndarray, points=None, normals=None):
    """Candidate contact indices, best first by the gain in log det of the information matrix (each
    pick is added to the matrix whether or not the caller can use it, which keeps picks spread).
    Contacts are the model's surface samples, or ``points``/``normals`` (outward) when given."""
    remaining = np.asarray(candidates)
    points = model.points_O if points is None else points
    normals = model.normals_O if normals is None else normals
    c, n = points[remaining], normals[remaining]
    w = np.concatenate([np.cross(c, n) / 0.05, n], axis=1)
    outer = w[:, :, None] * w[:, None, :]
    info = info.copy()
    while len(remaining):
        best = int(np.argmax(np.linalg.slogdet(info[None] + outer)[1]))
        info = info + outer[best]
        yield remaining[best]
        remaining, outer = np.delete(remaining, best), np.delete(outer, best, axis=0)


def perturb_pose(X: RigidTransform, rng, translation_m: float, rotation_rad: float,
                 center_O=(0.0, 0.0, 0.0)) -> RigidTransform:
    """X rotated by exactly ``rotation_rad`` about a random axis through the object point ``center_O``
    (pass the model's ``center_O`` so that the rotation moves the object evenly) and then moved by
    exactly ``translation_m`` in a random direction."""
    t = rng.normal(size=3)
    w = rng.normal(size=3)
    return perturb_about(X, np.asarray(center_O, dtype=float), w / np.linalg.norm(w) * rotation_rad,
                         t / np.linalg.norm(t) * translation_m)

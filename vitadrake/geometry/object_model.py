"""The object model: what the feasibility checker and the refiner know about the object.

Built from a mesh file (OBJ or STL, metres): surface points ``P_O`` with outward normals, a solid voxel
grid ``V_O``, and the signed distance to the surface (a grid baked from Drake's exact query; see
signed_distance.py). Everything is expressed in the object frame O, the mesh file's own frame.

The paper's ``V_O`` voxelizes the surface points; here the voxels fill the object's volume (a voxel
belongs to ``V_O`` when its centre is inside the mesh). A robot point then occupies a voxel only when it
is inside the object, so fingers resting on the surface never count as penetration, while a finger
pushed through a wall counts in proportion to the volume it sweeps.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from vitadrake.geometry.mesh_io import check_watertight, drake_obj_path, load_mesh
from vitadrake.geometry.signed_distance import ExactSignedDistance, SignedDistanceGrid, check_grid_size


@dataclass
class ObjectModel:
    name: str
    mesh: trimesh.Trimesh          # in O, metres
    obj_path: Path                 # OBJ with normals that Drake loads (same geometry as ``mesh``)
    points_O: np.ndarray           # (N, 3) surface samples P_O
    normals_O: np.ndarray          # (N, 3) outward unit normals at P_O
    voxel_size: float
    voxel_origin: np.ndarray       # (3,) corner of voxel index (0, 0, 0)
    voxel_occupancy: np.ndarray    # bool (nx, ny, nz): True where the voxel belongs to V_O
    sdf: SignedDistanceGrid
    # Derived in __post_init__: radius of the smallest origin-centred sphere around the mesh, the
    # centre of the mesh's bounding box in O, and the radius of a sphere about that centre holding the
    # mesh (radius + |center_O|: the sphere the refiner's cull and the tactile step's cloud test by).
    radius: float = dataclasses.field(init=False)
    center_O: np.ndarray = dataclasses.field(init=False)
    center_radius: float = dataclasses.field(init=False)

    @classmethod
    def from_mesh(cls, path: str | Path, *, name: str | None = None, scale: float = 1.0,
                  n_surface_points: int = 2048, voxel_size: float = 0.003, sdf_spacing: float = 0.002,
                  sdf_margin: float = 0.03, seed: int = 0, progress: bool = True) -> "ObjectModel":
        """Build the model of the mesh at ``path``.

        Raises FileNotFoundError for a missing file and ValueError for a mesh that is not a closed,
        consistently oriented surface (inside and outside must be defined for signed distance), or whose
        grids would exceed ``signed_distance.MAX_GRID_NODES`` (naming the mesh, its extents, the spacing).
        """
        path = Path(path)
        mesh = load_mesh(path, scale=scale)
        name = name or path.stem
        check_watertight(mesh, str(path))
        if not (0 < voxel_size and 0 < sdf_spacing and 0 <= sdf_margin):
            raise ValueError("voxel_size and sdf_spacing must be positive and sdf_margin non-negative, got "
                             f"{voxel_size}, {sdf_spacing}, {sdf_margin}")
        # Before anything is written or allocated: a mesh in the wrong units makes grids of terabytes.
        check_grid_size(path, mesh.bounds, sdf_spacing, sdf_margin)
        check_grid_size(path, mesh.bounds, voxel_size, voxel_size, what="voxel grid")
        obj_path = drake_obj_path(path, scale=scale)
        # Drake reads the OBJ; make sure our copy of the geometry is the one Drake sees.
        mesh = load_mesh(obj_path)
        rng = np.random.default_rng(seed)
        points, face_index = trimesh.sample.sample_surface_even(mesh, n_surface_points, seed=rng)
        if len(points) < n_surface_points // 2:  # even sampling can fall short on small meshes
            points, face_index = trimesh.sample.sample_surface(mesh, n_surface_points, seed=rng)
        normals = mesh.face_normals[face_index]
        sdf = SignedDistanceGrid.cached(obj_path, mesh.bounds, spacing=sdf_spacing, margin=sdf_margin,
                                        name=name, progress=progress)
        origin, occupancy = _solid_voxels(sdf, mesh.bounds, voxel_size)
        if not occupancy.any():
            raise ValueError(f"mesh {str(path)!r}: no voxel of size {voxel_size} m lies inside the object; "
                             "use a smaller voxel_size")
        return cls(name, mesh, obj_path, np.asarray(points), np.asarray(normals), voxel_size, origin,
                   occupancy, sdf)

    # --- queries (all vectorized, points in O) -------------------------------------------------
    def signed_distance(self, p_O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (negative inside) and outward gradient at points ``p_O`` (N, 3)."""
        return self.sdf(p_O)

    def exact_signed_distance(self, p_O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drake's exact SceneGraph signed distance (slow: one Python call per point)."""
        if not hasattr(self, "_exact"):
            self._exact = ExactSignedDistance(self.obj_path)  # built once, read-only afterwards
        return self._exact(p_O)

    def closest_surface_points(self, p_O: np.ndarray, phi_grad=None) -> np.ndarray:
        """Nearest surface point to each query point, from the signed distance and its gradient
        (``phi_grad``: their values at ``p_O`` when the caller already has them)."""
        phi, grad = self.sdf(p_O) if phi_grad is None else phi_grad
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        return np.asarray(p_O).reshape(-1, 3) - phi[:, None] * grad / np.maximum(norm, 1e-12)

    @property
    def _occupancy_flat(self) -> np.ndarray:
        return self.voxel_occupancy.reshape(-1)

    @property
    def num_voxels(self) -> int:
        return self._num_voxels

    def voxel_centers_O(self) -> np.ndarray:
        idx = np.argwhere(self.voxel_occupancy)
        return self.voxel_origin + (idx + 0.5) * self.voxel_size

    def occupied_voxels(self, p_O: np.ndarray) -> np.ndarray:
        """Flat indices of the distinct voxels of V_O that contain at least one of the points."""
        p = np.asarray(p_O, dtype=float).reshape(-1, 3)
        # Only points inside the voxel grid's box can occupy a voxel: test that first, cheaply.
        u = (p - self.voxel_origin) * (1.0 / self.voxel_size)
        shape = self.voxel_occupancy.shape
        in_box = (u[:, 0] >= 0) & (u[:, 1] >= 0) & (u[:, 2] >= 0) & \
                 (u[:, 0] < shape[0]) & (u[:, 1] < shape[1]) & (u[:, 2] < shape[2])
        idx = u[in_box].astype(np.intp)  # non-negative, so truncation is floor
        flat = (idx[:, 0] * shape[1] + idx[:, 1]) * shape[2] + idx[:, 2]
        flat = flat[self._occupancy_flat[flat]]
        return np.unique(flat)

    def penetration_ratio(self, p_O: np.ndarray) -> float:
        """card(V_O ∩ P_R) / card(V_O): the share of the object's voxels that robot points occupy."""
        return len(self.occupied_voxels(p_O)) / self.num_voxels

    def __post_init__(self):
        # Read on every refinement: computed once here (trimesh re-hashes the mesh on each access).
        self.radius = float(np.max(np.linalg.norm(self.mesh.vertices, axis=1)))
        self.center_O = self.mesh.bounds.mean(axis=0)
        self.center_O.setflags(write=False)
        self.center_radius = self.radius + float(np.linalg.norm(self.center_O))
        self.voxel_occupancy.setflags(write=False)   # card(V_O) below is computed once from it
        self._num_voxels = int(self.voxel_occupancy.sum())   # read on every penetration check

    @property
    def diameter(self) -> float:
        return float(np.linalg.norm(self.mesh.bounds[1] - self.mesh.bounds[0]))


def _solid_voxels(sdf: SignedDistanceGrid, bounds: np.ndarray, voxel_size: float):
    lo = np.asarray(bounds[0]) - voxel_size
    n = np.ceil((np.asarray(bounds[1]) + voxel_size - lo) / voxel_size).astype(int)
    axes = [lo[i] + voxel_size * (np.arange(n[i]) + 0.5) for i in range(3)]
    centers = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    phi, _ = sdf(centers)
    return lo, (phi <= 0).reshape(tuple(n))


def load_object_model(description_or_mesh: str | Path, **kwargs) -> ObjectModel:
    """Object model from an object descriptor YAML (see descriptions.py) or directly from a mesh."""
    path = Path(description_or_mesh)
    if path.suffix.lower() in (".yaml", ".yml"):
        from vitadrake.geometry.descriptions import load_object_description

        desc = load_object_description(path)
        kwargs.setdefault("name", desc.name)
        kwargs.setdefault("scale", desc.scale)
        return ObjectModel.from_mesh(desc.mesh_path(), **kwargs)
    return ObjectModel.from_mesh(path, **kwargs)

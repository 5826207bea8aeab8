"""Signed distance to a mesh: Drake's exact point query, and a baked grid for fast batched lookups.

Drake's ``QueryObject.ComputeSignedDistanceToPoint`` is exact for a non-convex ``Mesh`` but answers
one point per Python call (~40-70 us). The refiner needs values and gradients for hundreds of points
per iteration, so :class:`SignedDistanceGrid` bakes the exact query onto a regular grid once per mesh
(cached on disk, keyed by the mesh file's hash and the grid parameters) and answers by vectorized
trilinear interpolation. Within ``margin`` of the surface the grid agrees with the exact query to well
under a millimetre at 2 mm spacing (checked by the tests); outside the grid the value is extended by
the distance to the grid's box, which keeps gradients pointing back toward the object.

Sign convention (Drake's): negative inside the object, positive outside; the gradient is the
outward direction.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from pathlib import Path

import numpy as np

from vitadrake.paths import cache_dir

_BAKE_VERSION = 1
# The most nodes a baked grid may have: 8 M doubles are 64 MB and about five minutes of Drake's exact
# query on 2 cores (the shipped mug's ~400k nodes take ~14 s). A grid past it is almost always a mesh
# in the wrong units (a mug in millimetres read as metres: 95 m tall).
MAX_GRID_NODES = 8_000_000


def grid_shape(bounds, spacing: float, margin: float) -> np.ndarray:
    """Nodes per axis of a grid over ``bounds`` (2x3) plus ``margin`` at ``spacing`` (as ``bake`` lays it)."""
    lo = np.asarray(bounds[0], dtype=float) - margin
    hi = np.asarray(bounds[1], dtype=float) + margin
    return np.ceil((hi - lo) / spacing).astype(int) + 1


def check_grid_size(name, bounds, spacing: float, margin: float, what: str = "signed-distance grid") -> None:
    """ValueError naming the mesh ``name``, its extents and the spacing when a grid over ``bounds`` would
    be non-finite or have more than ``MAX_GRID_NODES`` nodes (checked before anything is allocated)."""
    bounds = np.asarray(bounds, dtype=float)
    extents = bounds[1] - bounds[0]
    size = " x ".join(f"{e:.4g}" for e in extents)
    if not np.all(np.isfinite(bounds)):
        raise ValueError(f"mesh {str(name)!r}: its bounds are not finite (extents {size} m); check its scale")
    with np.errstate(over="ignore", invalid="ignore"):
        nodes = float(np.prod((extents + 2 * margin) / spacing + 2.0))
    if not nodes <= MAX_GRID_NODES:
        raise ValueError(f"mesh {str(name)!r} is {size} m: its {what} at {1000 * spacing:.3g} mm spacing "
                         f"(+{100 * margin:.3g} cm margin) would have {nodes:.3g} nodes, more than the limit of "
                         f"{MAX_GRID_NODES:.3g} (MAX_GRID_NODES); is the mesh in other units than metres? "
                         "Scale it (mesh_scale, --object-scale) or raise the spacing")


class ExactSignedDistance:
    """Drake's exact signed distance to one mesh, through a standalone SceneGraph (no plant).

    The mesh is anchored at the identity in its own frame O; callers move query points into O.
    """

    def __init__(self, obj_path: str | Path):
        from pydrake.geometry import GeometryInstance, Mesh, ProximityProperties, SceneGraph
        from pydrake.math import RigidTransform

        self._path = str(obj_path)
        self._scene_graph = SceneGraph()
        source = self._scene_graph.RegisterSource("vitadrake_exact_sdf")
        try:
            geometry_id = self._scene_graph.RegisterAnchoredGeometry(
                source, GeometryInstance(RigidTransform(), Mesh(str(obj_path)), "object"))
            self._scene_graph.AssignRole(source, geometry_id, ProximityProperties())
        except RuntimeError as error:
            raise ValueError(f"mesh {self._path!r}: Drake cannot use it for signed distance: {error}") from None
        self._context = self._scene_graph.CreateDefaultContext()
        self._query = self._scene_graph.get_query_output_port().Eval(self._context)

    def __call__(self, p_O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (N,) and outward gradients (N, 3) of points ``p_O`` (N, 3)."""
        p_O = np.asarray(p_O, dtype=float).reshape(-1, 3)
        phi = np.empty(len(p_O))
        grad = np.empty((len(p_O), 3))
        for i, p in enumerate(p_O):
            try:
                result = self._query.ComputeSignedDistanceToPoint(p, np.inf)
            except RuntimeError as error:   # e.g. degenerate triangles ("FeatureNormalSet ... sharp edge")
                raise ValueError(f"mesh {self._path!r}: Drake's signed-distance query rejects it at "
                                 f"{np.round(p, 4).tolist()}: {error}") from None
            phi[i] = result[0].distance
            grad[i] = result[0].grad_W
        return phi, grad


def _leave_signals_to_the_parent() -> None:
    """A bake worker's initializer: Ctrl-C (sent to the whole process group) is the parent's to handle,
    and the SIGTERM with which the pool ends its workers ends them quietly. Forked, a worker would
    otherwise inherit ``vitadrake simulate``'s SIGTERM handler, which raises KeyboardInterrupt, and print
    its traceback when the pool closed after every bake."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _bake_chunk(args):
    obj_path, points = args
    return ExactSignedDistance(obj_path)(points)[0]


class SignedDistanceGrid:
    """Signed distance values on a regular grid in the object frame, with trilinear lookup."""

    def __init__(self, origin: np.ndarray, spacing: float, values: np.ndarray):
        self.origin = np.asarray(origin, dtype=float).reshape(3)
        self.spacing = float(spacing)
        self.values = np.ascontiguousarray(values, dtype=float)
        if self.values.ndim != 3 or min(self.values.shape) < 2:
            raise ValueError(f"grid values must be a 3-D array with at least 2 nodes per axis, got {self.values.shape}")
        self.shape = np.array(self.values.shape)
        self.upper = self.origin + (self.shape - 1) * self.spacing
        self._flat = self.values.ravel()
        nx, ny, nz = self.values.shape
        self._strides = np.array([ny * nz, nz, 1])

    @classmethod
    def bake(cls, obj_path: str | Path, bounds: np.ndarray, spacing: float = 0.002, margin: float = 0.03,
             name: str = "mesh", workers: int | None = None, progress: bool = True) -> "SignedDistanceGrid":
        """Bake Drake's exact signed distance on a grid covering ``bounds`` (2x3, object frame) plus
        ``margin``. Work is split over ``workers`` processes (default: all cores). Raises ValueError
        (``check_grid_size``) for a grid of more than ``MAX_GRID_NODES`` nodes, and naming the mesh when
        Drake's query rejects it."""
        check_grid_size(obj_path, bounds, spacing, margin)
        lo = np.asarray(bounds[0], dtype=float) - margin
        shape = grid_shape(bounds, spacing, margin)
        axes = [lo[i] + spacing * np.arange(shape[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        workers = workers or max(1, os.cpu_count() or 1)
        chunks = np.array_split(nodes, max(1, 8 * workers))
        start = time.perf_counter()
        values = []
        if workers > 1:
            import multiprocessing as mp

            pool = mp.get_context("fork").Pool(workers, initializer=_leave_signals_to_the_parent)
            try:
                for i, chunk_values in enumerate(pool.imap(_bake_chunk, [(str(obj_path), c) for c in chunks])):
                    values.append(chunk_values)
                    _report(progress, name, i + 1, len(chunks), start)
            except BaseException:
                pool.terminate()   # an error or Ctrl-C: stop the workers at once
                raise
            # Done: the workers are sent their end and exit by themselves. The pool's terminate() (what
            # `with Pool()` does) ends them with SIGTERM instead, and once in a clean-clone run a worker it
            # had locked out of the task queue was never ended, and the bake waited on it forever.
            pool.close()
            pool.join()
        else:
            exact = ExactSignedDistance(obj_path)
            for i, c in enumerate(chunks):
                values.append(exact(c)[0])
                _report(progress, name, i + 1, len(chunks), start)
        return cls(lo, spacing, np.concatenate(values).reshape(shape))

    @classmethod
    def cached(cls, obj_path: str | Path, bounds: np.ndarray, spacing: float = 0.002, margin: float = 0.03,
               name: str = "mesh", progress: bool = True) -> "SignedDistanceGrid":
        """Load the grid for this mesh and parameters from the cache, baking it on a miss."""
        from vitadrake.geometry.mesh_io import file_sha256

        key = hashlib.sha256(
            f"{_BAKE_VERSION}:{file_sha256(obj_path)}:{spacing!r}:{margin!r}:{np.round(bounds, 9).tolist()}".encode()
        ).hexdigest()[:20]
        path = cache_dir() / "sdf" / f"{Path(obj_path).stem}-{key}.npz"
        if path.exists():
            try:
                with np.load(path) as data:
                    return cls(data["origin"], float(data["spacing"]), data["values"])
            except Exception:  # a damaged cache entry is rebuilt, not fatal
                path.unlink(missing_ok=True)
        grid = cls.bake(obj_path, bounds, spacing, margin, name=name, progress=progress)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, origin=grid.origin, spacing=grid.spacing, values=grid.values)
        tmp.replace(path)
        return grid

    def __call__(self, p_O: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) and its gradient (N, 3) at points ``p_O`` (N, 3), vectorized."""
        p = np.asarray(p_O, dtype=float).reshape(-1, 3)
        u = (p - self.origin) * (1.0 / self.spacing)
        any_outside = len(p) > 0 and (u.min() < 0.0 or np.any(u > self.shape - 1))
        if any_outside:
            clamped = np.clip(p, self.origin, self.upper)
            outside = p - clamped
            out_dist = np.sqrt(np.einsum("ij,ij->i", outside, outside))
            u = (clamped - self.origin) * (1.0 / self.spacing)
        i0 = np.minimum(u.astype(np.intp), self.shape - 2)  # u >= 0 here, so truncation is floor
        f = u - i0
        base = i0 @ self._strides
        sx, sy, sz = self._strides
        v = self._flat
        c000 = v[base]; c001 = v[base + sz]; c010 = v[base + sy]; c011 = v[base + sy + sz]
        c100 = v[base + sx]; c101 = v[base + sx + sz]; c110 = v[base + sx + sy]; c111 = v[base + sx + sy + sz]
        fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
        c00 = c000 + (c100 - c000) * fx
        c01 = c001 + (c101 - c001) * fx
        c10 = c010 + (c110 - c010) * fx
        c11 = c011 + (c111 - c011) * fx
        c0 = c00 + (c10 - c00) * fy
        c1 = c01 + (c11 - c01) * fy
        phi = c0 + (c1 - c0) * fz
        gz = c1 - c0
        gy = (c10 - c00) + ((c11 - c01) - (c10 - c00)) * fz
        d_x0 = (c100 - c000) + ((c110 - c100) - (c010 - c000)) * fy
        d_x1 = (c101 - c001) + ((c111 - c101) - (c011 - c001)) * fy
        gx = d_x0 + (d_x1 - d_x0) * fz
        grad = np.stack([gx, gy, gz], axis=1) / self.spacing
        if any_outside and np.any(out_dist > 0):
            far = out_dist > 0
            phi = phi.copy()
            phi[far] += out_dist[far]
            # Beyond the grid the distance grows along the way out of the box.
            grad[far] = outside[far] / out_dist[far, None]
        return phi, grad

    @property
    def bounds(self) -> np.ndarray:
        return np.stack([self.origin, self.upper])


def _report(progress: bool, name: str, done: int, total: int, start: float) -> None:
    if not progress:
        return
    elapsed = time.perf_counter() - start
    eta = elapsed / done * (total - done)
    end = "\n" if done == total else ""
    print(f"\rbaking signed distance of {name}: {100 * done // total:3d}% ({elapsed:.0f} s, ~{eta:.0f} s left)",
          end=end, file=sys.stderr, flush=True)

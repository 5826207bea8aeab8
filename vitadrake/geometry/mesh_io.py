"""Mesh files in and out: loading with clear errors, and OBJ-with-normals for Drake.

Drake's VTK renderer rejects OBJ files without vertex normals and Drake skips STL visuals and rejects
STL collision meshes, so every mesh Drake sees goes through :func:`drake_obj_path`, which writes an OBJ
with normals into the cache folder keyed by the source file's content hash.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh

from vitadrake.paths import cache_dir

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_mesh(path: str | Path, scale: float = 1.0, require_watertight: bool = False) -> trimesh.Trimesh:
    """Load a triangle mesh (OBJ, STL, PLY, ...) as one ``trimesh.Trimesh`` in metres.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file for an unknown
    format, an empty mesh, or (with ``require_watertight``) a mesh that does not enclose a volume.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {str(path)!r} does not exist")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"mesh file {str(path)!r}: unsupported format {path.suffix!r}; expected one of {MESH_SUFFIXES}")
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"mesh scale must be a positive number, got {scale!r}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise ValueError(f"mesh file {str(path)!r} could not be read: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"mesh file {str(path)!r} holds no triangles")
    mesh = loaded
    if scale != 1.0:
        mesh = mesh.copy()
        mesh.apply_scale(scale)
    if require_watertight:
        check_watertight(mesh, str(path))
    return mesh


def check_watertight(mesh: trimesh.Trimesh, name: str) -> None:
    """Raise ValueError unless the mesh is a closed, consistently oriented surface with volume."""
    if not mesh.is_watertight:
        raise ValueError(
            f"mesh {name!r} is not watertight ({len(mesh.faces)} faces, open edges present); "
            "expected a closed surface so that inside and outside (signed distance) are defined"
        )
    if not mesh.is_winding_consistent:
        raise ValueError(f"mesh {name!r} has inconsistent face winding; expected outward-facing triangles")
    with np.errstate(invalid="ignore", divide="ignore"):   # trimesh divides by a zero volume
        volume = float(mesh.volume)
    if volume < 0:
        raise ValueError(f"mesh {name!r} has its triangles facing inwards (signed volume {volume:.3g} m^3); "
                         "expected outward-facing triangles: flip them (for instance trimesh's Trimesh.invert())")
    if not volume > 0:
        raise ValueError(f"mesh {name!r} encloses no positive volume (volume {volume:.3g} m^3); "
                         "expected outward-facing triangles around a solid")


def separate_parts(mesh: trimesh.Trimesh, touch_m: float = 1e-3, max_parts: int = 64) -> list:
    """The mesh's parts that neither touch nor overlap each other: a list of groups of its connected
    pieces (each group a ``trimesh.Trimesh``), one group when the mesh is one object. Pieces within
    ``touch_m`` of each other, or one inside another (a cavity, a shell a CAD export left overlapping its
    body), are one part. Past ``max_parts`` pieces (a soup of triangles) they are not sorted: one group."""
    pieces = mesh.split(only_watertight=False)
    if len(pieces) <= 1 or len(pieces) > max_parts:
        return [mesh]
    # Two pieces join when a point of one's surface lies within touch_m of the other or inside it
    # (trimesh's proximity query on its vertices, at most 256 evenly chosen, and 256 points sampled on
    # its faces: two bars crossing have no vertex inside each other).
    group = list(range(len(pieces)))

    def root(i):
        while group[i] != i:
            i = group[i]
        return i

    def probe(piece):
        v = np.asarray(piece.vertices)
        sampled, _ = trimesh.sample.sample_surface(piece, 256, seed=0)
        return np.concatenate([v[np.linspace(0, len(v) - 1, min(len(v), 256)).astype(int)], sampled])

    lo = np.array([piece.bounds[0] for piece in pieces]) - touch_m
    hi = np.array([piece.bounds[1] for piece in pieces]) + touch_m
    for i in range(len(pieces)):
        for j in range(i + 1, len(pieces)):
            if root(i) == root(j) or np.any(lo[i] > hi[j]) or np.any(lo[j] > hi[i]):
                continue
            for a, b in ((i, j), (j, i)):
                signed = trimesh.proximity.signed_distance(pieces[b], probe(pieces[a]))  # > 0 inside
                if np.any(signed > -touch_m):
                    group[root(a)] = root(b)
                    break
    roots = sorted({root(i) for i in range(len(pieces))})
    return [trimesh.util.concatenate([pieces[i] for i in range(len(pieces)) if root(i) == r]) for r in roots]


def check_one_part(mesh: trimesh.Trimesh, name: str) -> None:
    """Raise ValueError when the mesh holds parts that do not touch (``separate_parts``): one rigid body
    would hold them together across the gap, and a hand would lift them all by one."""
    parts = separate_parts(mesh)
    if len(parts) > 1:
        sizes = ", ".join("x".join(f"{1000 * e:.0f}" for e in part.extents) + " mm" for part in parts[:4])
        raise ValueError(f"mesh {name!r} holds {len(parts)} separate parts that do not touch ({sizes}"
                         f"{', ...' if len(parts) > 4 else ''}); expected one object: a rigid body would hold them "
                         "together across the gap. Give each part its own file, or join them")


def write_obj_with_normals(mesh: trimesh.Trimesh, path: str | Path) -> Path:
    """Write ``mesh`` as OBJ with vertex normals (what Drake's renderer needs), atomically: through a
    temporary file of this writer's own, so that writers of the same file at once (two runs converting
    one new mesh into the cache) each replace it whole."""
    import uuid

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = trimesh.exchange.obj.export_obj(mesh, include_normals=True, include_texture=False)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def drake_obj_path(path: str | Path, scale: float = 1.0) -> Path:
    """Return an OBJ-with-normals file equivalent to mesh ``path`` (scaled), converting it into the
    cache when needed. An OBJ that already has normals and scale 1 is returned as it is."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mesh file {str(path)!r} does not exist")
    if path.suffix.lower() == ".obj" and scale == 1.0 and _obj_has_normals(path):
        return path
    key = hashlib.sha256(f"{file_sha256(path)}:{scale!r}".encode()).hexdigest()[:16]
    out = cache_dir() / "obj" / f"{path.stem}-{key}.obj"
    if not out.exists():
        write_obj_with_normals(load_mesh(path, scale=scale), out)
    return out


def _obj_has_normals(path: Path) -> bool:
    with open(path, "r", errors="replace") as f:
        for line in f:
            if line.startswith("vn "):
                return True
    return False

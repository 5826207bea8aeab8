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

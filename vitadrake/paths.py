"""Where vitadrake finds its shipped model files and where it caches derived data."""

from __future__ import annotations

import os
from pathlib import Path

_REPO_ROOT = Path(__file__).resolve().parents[1]


def _package_data_dir(package: str, repo_folder: str) -> Path:
    # In a source checkout (plain or editable install) the folders sit beside the package; a wheel
    # install carries them as the data packages vitadrake._models / vitadrake._diagrams.
    in_repo = _REPO_ROOT / repo_folder
    if in_repo.is_dir() and (_REPO_ROOT / "pyproject.toml").is_file():
        return in_repo
    import importlib.resources

    return Path(str(importlib.resources.files(package)))


def models_dir() -> Path:
    """The folder of model files that ships with vitadrake (hands, arms, objects, taxel layouts)."""
    return _package_data_dir("vitadrake._models", "models")


def diagrams_dir() -> Path:
    """The folder of ready-made scenario YAML files."""
    return _package_data_dir("vitadrake._diagrams", "diagrams")


def model_path(relative: str) -> Path:
    """Path of a shipped model file, e.g. ``model_path("objects/mug/mug.obj")``."""
    path = models_dir() / relative
    if not path.exists():
        raise FileNotFoundError(f"model file {relative!r} is not among the shipped models in {models_dir()}")
    return path


def cache_dir() -> Path:
    """Cache for derived data (OBJ conversions, signed-distance grids): $VITADRAKE_CACHE or
    ~/.cache/vitadrake. Created on first use."""
    root = os.environ.get("VITADRAKE_CACHE")
    path = Path(root) if root else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "vitadrake"
    path.mkdir(parents=True, exist_ok=True)
    return path

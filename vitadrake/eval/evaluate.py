"""``vitadrake evaluate``: the paper's tables on vitadrake's simulated scenes, from one command.

A **suite** is data: a list of groups, each the cross product objects x tasks x backbones x seeds x
estimator variants (``SUITES``). Objects are shipped names or meshes of your own (``MeshObject``: a
path with a scale, named by its file stem; ``suite_object``). It expands into episodes (``EpisodeSpec``), each one simulated
episode (``vitadrake.eval.episode.run_episode``, no Meshcat) of a shipped scenario with YAML
overrides. Episodes are independent and deterministic given their seed, so they run anywhere:

- by default in a local pool of worker processes (``--workers N``, default the number of cores); each
  object's cached files (convex pieces, signed-distance grid) are made once before the pool starts, so
  the workers do not each bake a new mesh at once;
- with ``--ray ADDRESS`` (``auto``: the running cluster; ``local``: start one on this machine) as
  Ray tasks on a cluster (optional extra ``cluster``: ``pip install vitadrake[cluster]``); the nodes
  need vitadrake installed. The runner, the files and the tables are the same.

Each finished episode is written at once to ``OUTPUT/episodes/<id>.json`` (with its per-frame
trajectory in ``<id>.npz``), through a temporary name and a rename. The id covers the shipped scenario
file, the overrides, the object's files and vitadrake's source (``episode_id``). A rerun with the same output
reuses every episode that has a record (``--retry-failed`` reruns the failed ones), so an interrupted
sweep loses nothing and a finished result is never overwritten. An episode that raises, whose worker
dies, or that runs past ``--timeout`` is recorded as failed with its error, and the rest goes on. A
task that fails (the object slips out of the hand) is not a failed episode: it is a result, counted
in the task-success column.

Then the tables (``vitadrake.eval.tables``), the plots (``vitadrake.eval.plots``) and ``report.md``
are built from every record in the output that belongs to the suite.

Estimator variants (``VARIANTS``) are scenario overrides:

- ``ours``: the shipped estimator (``RefinerParams`` defaults: the converged solve);
- ``visual_only``: the backbone alone. The feasibility thresholds are set beyond reach and a lost
  backbone's pose is not held by touch (``hold_when_lost`` off), so no frame is ever refined and the
  backbone is never reseeded: its pose is what the backbone does by itself
  (the ``visual`` pose of an ``ours`` run is not, because the refined pose seeds the tracker);
  ``vitadrake simulate --compare`` runs it beside its episode (``with_variant``, ``visual_only_block``);
- ``no_attraction`` / ``no_repulsion`` / ``no_regularization``: one energy term off (Table II);
- ``icp``: point-to-point ICP of the object surface onto the contact points (Table III);
- ``paper_adam``: the paper's literal optimizer (Adam, lr 1e-3, 10 iterations; Table III, extra row);
- ``no_init``: no initialization from the taxels' mean motion (Table IV);
- ``carry_by_taxels``: a held pose carried by the active taxels' motion rather than the palm's
  (``RefinerParams.carry_by``; the bounds on the hold's repairs stay), for side-by-side comparison.

Timing: the estimator's stages and the backbone's time per frame ("pose tracking", Table V) come from
the episode's metrics (the station logs each frame's ``BackboneStatus.time_ms``).

Your own backbone: ``run_suite(..., backbones={"mine": BackboneFactory(fn, base="depth_tracker")})``
with ``fn(scenario, object_model, camera_info, object_label) -> System`` (a top-level function, so
that worker processes can import it); each worker registers it under its name
(vitadrake.backbones.registry) for its episodes; see ``examples/evaluate_your_backbone.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import hashlib
import json
import multiprocessing
import os
import signal
import socket
import sys
import tempfile
import time
import traceback
from multiprocessing.connection import wait as wait_connections
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from vitadrake.user_errors import INPUT_ERRORS, run_reporting_errors, terminating_as_interrupt

RECORD_VERSION = 1

# ---------------------------------------------------------------------------------------------------
# What a suite is made of

# Scenario overrides of each estimator variant (merged into the episode's scenario_text).
_UNREACHABLE = {"contact_threshold_m": 1000000.0, "penetration_threshold": 2.0, "kinematic_threshold_m": 1000000.0}
VARIANTS: Dict[str, dict] = {
    "ours": {},
    "visual_only": {"estimator": {"feasibility": dict(_UNREACHABLE), "refiner": {"hold_when_lost": False}}},
    "no_attraction": {"estimator": {"refiner": {"attraction": False}}},
    "no_repulsion": {"estimator": {"refiner": {"repulsion": False}}},
    "no_regularization": {"estimator": {"refiner": {"regularization": False}}},
    "icp": {"estimator": {"refiner": {"method": "icp"}}},
    "paper_adam": {"estimator": {"refiner": {"method": "paper"}}},
    "no_init": {"estimator": {"refiner": {"motion_initialization": False}}},
    # A held pose carried by the taxels' own motion instead of the palm's (RefinerParams.carry_by).
    "carry_by_taxels": {"estimator": {"refiner": {"carry_by": "taxels"}}},
}


def with_variant(scenario, variant: str):
    """A copy of a loaded ``scenario`` with the estimator variant's overrides (``VARIANTS``) applied on
    top, as an evaluation episode applies them to its scenario_text (``vitadrake simulate --compare``
    runs ``visual_only`` this way). ``scenario`` itself is left unchanged."""
    import copy

    from pydrake.common.yaml import yaml_dump, yaml_load_typed

    if variant not in VARIANTS:
        raise ValueError(f"unknown estimator variant {variant!r}; known: {', '.join(VARIANTS)}")
    out = (yaml_load_typed(schema=type(scenario), data=yaml_dump(VARIANTS[variant]), defaults=scenario)
           if VARIANTS[variant] else copy.deepcopy(scenario))
    out.source_file = scenario.source_file   # not a YAML field: the loader would drop it
    return out


def visual_only_block(metrics: dict) -> dict:
    """metrics.json's ``visual_only`` block (``vitadrake simulate --compare``) from the metrics of the
    ``visual_only`` run of the same episode: the backbone's own pose (its ``visual`` figures: ADD-S AUC,
    ADD AUC, mean PE), with the frame counts that show it was never refined, hence never reseeded."""
    return {**(metrics.get("visual") or {"add_s_auc": None, "add_auc": None, "pe_mean_m": None,
                                          "frames_with_pose": 0}),
            "backbone": metrics.get("backbone"), "frames": metrics.get("frames"),
            "refined_frames": metrics.get("refined_frames"), "pose_sources": metrics.get("pose_sources"),
            "task_success": (metrics.get("task_success") or {}).get("success"),
            "wall_time_s": metrics.get("wall_time_s"), "overrides": VARIANTS["visual_only"]}


VARIANT_LABELS = {
    "ours": "vitadrake (all losses, converged solve)",
    "visual_only": "backbone alone",
    "no_attraction": "without attractive loss",
    "no_repulsion": "without penetration loss",
    "no_regularization": "without L2 loss",
    "icp": "ICP refinement",
    "paper_adam": "paper optimizer (Adam, 10 iterations)",
    "no_init": "without initialization",
    "carry_by_taxels": "held pose carried by the taxels' motion",
}

# Shipped scenario of each task, and the shortest duration that keeps the task's success meaning
# (None: the scenario's own).
TASKS: Dict[str, dict] = {
    "pick": {"scenario": "sim_pick.yaml", "duration_s": 7.0},     # approach, close, settle, lift, carry
    "grasp": {"scenario": "sim_grasp.yaml", "duration_s": 4.0},   # approach, close, settle
    "handover": {"scenario": "sim_handover.yaml", "duration_s": None},  # two robots
    "static": {"scenario": "sim_static.yaml", "duration_s": 2.0},  # the control: nothing touches the object
    # Vision lost, pose kept: the camera loses the object while the hand carries it.
    "pick_occluded": {"scenario": "sim_pick_occluded.yaml", "duration_s": None},        # behind the hand and arm
    "pick_out_of_view": {"scenario": "sim_pick_out_of_view.yaml", "duration_s": None},  # out of the image and back
}

OBJECTS = ("camera", "spray_nozzle", "mug", "box", "eyedrop", "tape_roll", "tin", "bottle", "stapler", "can",
           "soap_bar", "block")
BACKBONES = ("depth_tracker", "synthetic", "onnx")
TABLE_VARIANTS = ("ours", "visual_only", "no_attraction", "no_repulsion", "no_regularization", "icp", "no_init")


@dataclasses.dataclass(frozen=True)
class MeshObject:
    """A suite object that is a mesh of the user's, not a shipped object: ``mesh`` (OBJ or STL), ``scale``
    (to metres), ``name`` (in episode ids and tables; default the file's stem). It stands where the
    task's scenario draws its object, like a shipped one (see ``with_mesh_object``)."""

    mesh: str
    scale: float = 1.0
    name: str = ""

    @property
    def label(self) -> str:
        """The name in ids, file names and tables (characters a file name may not hold become "_")."""
        import re

        return re.sub(r"[^A-Za-z0-9_.+-]", "_", self.name or Path(self.mesh).stem)


@dataclasses.dataclass(frozen=True)
class Group:
    """One cross product of a suite. ``objects``: shipped names (``OBJECTS``), mesh paths or
    ``MeshObject``s. ``duration_s`` overrides the tasks' durations (None: ``TASKS``)."""

    objects: Sequence[str]
    tasks: Sequence[str]
    backbones: Sequence[str]
    seeds: Sequence[int]
    variants: Sequence[str]
    duration_s: Optional[float] = None


@dataclasses.dataclass(frozen=True)
class Suite:
    name: str
    groups: Sequence[Group]
    timeout_s: float = 900.0
    description: str = ""
    # Named shipped backbones with parameters of their own (a suite file's ``backbones``), by name.
    backbones: Dict[str, "BackboneFactory"] = dataclasses.field(default_factory=dict)


SUITES: Dict[str, Suite] = {
    "quick": Suite(
        "quick",
        (
            # Every table on one pick of the camera with the DepthTracker.
            Group(("camera",), ("pick",), ("depth_tracker",), (0,), TABLE_VARIANTS),
            # A second object for Table I.
            Group(("spray_nozzle",), ("pick",), ("depth_tracker",), (0,), ("ours", "visual_only")),
            # The synthetic backbone (ground truth + noise, drift, occlusion loss) for Table I.
            Group(("camera",), ("pick",), ("synthetic",), (0,), ("ours", "visual_only")),
            # The static control.
            Group(("camera",), ("static",), ("depth_tracker", "synthetic"), (0,), ("ours",)),
            # Vision lost, pose kept: Table I on the occluded and the out-of-view pick.
            Group(("camera",), ("pick_occluded", "pick_out_of_view"), ("depth_tracker", "synthetic"), (0,),
                  ("ours", "visual_only")),
        ),
        timeout_s=400.0,
        description="21 episodes (one seed): every table on a pick of the camera with the DepthTracker, "
                    "Table I also on the spray nozzle and with the synthetic backbone, the static control, and "
                    "Table I on vision loss (the occluded and the out-of-view pick, DepthTracker and synthetic)",
    ),
    "paper": Suite(
        "paper",
        (
            Group(OBJECTS, ("pick", "grasp", "handover"), ("depth_tracker", "synthetic"), tuple(range(5)),
                  TABLE_VARIANTS + ("paper_adam",)),
            Group(OBJECTS, ("static",), ("depth_tracker", "synthetic"), tuple(range(5)), ("ours",)),
            Group(OBJECTS, ("pick_occluded", "pick_out_of_view"), ("depth_tracker", "synthetic"), tuple(range(5)),
                  ("ours", "visual_only")),
        ),
        timeout_s=1800.0,
        description="the full grid: the 12 shipped objects x (pick, grasp, handover) x (DepthTracker, synthetic) x 5 "
                    "seeds x 8 variants, plus the static control of every object, backbone and seed, and the "
                    "vision-loss picks (occluded, out of view) alone vs + vitadrake (3480 episodes)",
    ),
}


def _is_shipped(name: str) -> bool:
    from vitadrake.paths import models_dir

    return bool(name) and "/" not in name and (models_dir() / "objects" / name / f"{name}.yaml").is_file()


def suite_object(entry, field: str, base_dir: Optional[Path] = None, grasped: bool = True):
    """A suite's object entry as a shipped name (str) or a ``MeshObject`` with an absolute path.

    ``entry``: a shipped object's name; a mesh path (``.obj``/``.stl``; relative paths are relative to
    ``base_dir``, the suite file's folder, else the working folder); ``{mesh: PATH, scale: S, name: N}``;
    or a ``MeshObject``. The mesh must exist, be readable, have a size the hand can hold (``grasped``)
    and whose grids can be baked (``vitadrake.scenario.check_object_size``), and stand upright as its file
    has it (``vitadrake.geometry.resting.not_standing``). Raises ValueError (or
    FileNotFoundError) naming ``field``, e.g. ``groups[0].objects[1]``."""
    from vitadrake.scenario import MESH_SUFFIXES, check_object_size

    if isinstance(entry, str) and _is_shipped(entry):
        return entry
    if isinstance(entry, str):
        if Path(entry).suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"{field}: {entry!r} is neither a shipped object ({', '.join(OBJECTS)}) nor a mesh file "
                             f"({', '.join(MESH_SUFFIXES)})")
        entry = MeshObject(entry)
    elif isinstance(entry, dict):
        unknown = sorted(set(entry) - {"mesh", "scale", "name"})
        if "mesh" not in entry or unknown:
            raise ValueError(f"{field}: a mesh object is {{mesh: PATH, scale: S, name: N}} (scale and name optional); "
                             f"got keys {sorted(entry)}")
        try:
            scale = float(entry.get("scale", 1.0))
        except (TypeError, ValueError):
            raise ValueError(f"{field}.scale: expected a number, got {entry.get('scale')!r}") from None
        entry = MeshObject(str(entry["mesh"]), scale, str(entry.get("name") or ""))
    elif not isinstance(entry, MeshObject):
        raise ValueError(f"{field}: expected a shipped object's name, a mesh path or {{mesh: PATH, scale: S}}, got "
                         f"{type(entry).__name__} {entry!r}")
    if Path(entry.mesh).suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{field}.mesh: {entry.mesh!r} is not one of {MESH_SUFFIXES}")
    if not (np.isfinite(entry.scale) and entry.scale > 0):
        raise ValueError(f"{field}.scale: must be a positive number, got {entry.scale}")
    path = Path(entry.mesh).expanduser()
    if not path.is_absolute():
        path = (base_dir or Path.cwd()) / path
    if path.is_dir():
        raise ValueError(f"{field}: {str(path)!r} is a folder; expected a mesh file ({', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise FileNotFoundError(f"{field}: mesh file {str(path)!r} does not exist")
    from vitadrake.geometry.mesh_io import check_one_part, check_watertight, load_mesh

    try:
        mesh = load_mesh(path, scale=entry.scale)
    except (ValueError, OSError) as error:
        raise ValueError(f"{field}: {error}") from None
    try:
        check_watertight(mesh, str(path))   # what ObjectModel.from_mesh would refuse later
        check_one_part(mesh, str(path))
    except ValueError as error:
        raise ValueError(f"{field}: {error}") from None
    try:
        check_object_size(mesh.extents, field, path.name, grasped=grasped)
    except ValueError as error:
        raise ValueError(str(error).replace(f"scenario field '{field}'", field)) from None
    from vitadrake.geometry.resting import not_standing

    # Every task's scenario stands a suite mesh as its file has it, turned only about the vertical.
    why = not_standing(np.asarray(mesh.vertices), np.asarray(mesh.center_mass))
    if why:
        raise ValueError(f"{field}: {path.name!r} would not stand on the table upright as its file has it: {why}; "
                         "re-export it standing on a face")
    return MeshObject(str(path.resolve()), float(entry.scale), entry.name)


def _object_label(obj) -> str:
    return obj.label if isinstance(obj, MeshObject) else obj


def _check_object_names(groups) -> None:
    """ValueError when two different objects of a suite would share a name (ids and tables use it)."""
    seen = {}
    for i, group in enumerate(groups):
        for j, obj in enumerate(group.objects):
            label = _object_label(obj)
            if label in seen and seen[label][0] != obj:
                raise ValueError(f"groups[{i}].objects[{j}]: the name {label!r} is taken by {seen[label][1]} "
                                 f"({seen[label][0]}); give this one a name: {{mesh: ..., name: ...}}")
            seen.setdefault(label, (obj, f"groups[{i}].objects[{j}]"))


def load_suite(path) -> Suite:
    """A suite from a JSON or YAML file: ``{name, timeout_s, description, backbones, groups: [{objects,
    tasks, backbones, seeds, variants, duration_s}]}`` (every group field but ``duration_s`` required;
    the top-level ``backbones`` names shipped backbones with parameters, see ``suite_backbones``).
    ``objects`` may hold shipped names and meshes of your own (``suite_object``; paths relative to the
    suite file), e.g. ``[camera, mine.obj, {mesh: meshes/part.stl, scale: 0.001}]``."""
    path = Path(path)
    text = path.read_text()
    try:
        data = json.loads(text)
    except ValueError:
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise ValueError(f"{path}: not valid JSON or YAML: {' '.join(str(error).split())}") from None
    if not isinstance(data, dict) or not isinstance(data.get("groups"), list) or not data["groups"]:
        raise ValueError(f"{path}: a suite file needs a non-empty list 'groups'")
    groups = []
    for i, g in enumerate(data["groups"]):
        if not isinstance(g, dict):
            raise ValueError(f"{path}: groups[{i}]: a group is a mapping, not {type(g).__name__}")
        missing = [k for k in ("objects", "tasks", "backbones", "seeds", "variants") if k not in g]
        unknown = sorted(set(g) - {"objects", "tasks", "backbones", "seeds", "variants", "duration_s"})
        if missing or unknown:
            raise ValueError(f"{path}: groups[{i}]: missing {missing}, unknown {unknown}")
        for key in ("objects", "tasks", "backbones", "seeds", "variants"):
            if not isinstance(g[key], list) or not g[key]:
                raise ValueError(f"{path}: groups[{i}].{key}: a non-empty list is needed, got {g[key]!r}")
        for key in ("tasks", "backbones", "variants"):
            for j, value in enumerate(g[key]):
                if not isinstance(value, str):
                    raise ValueError(f"{path}: groups[{i}].{key}[{j}]: a name is needed, got {value!r}")
        for j, seed in enumerate(g["seeds"]):
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ValueError(f"{path}: groups[{i}].seeds[{j}]: a non-negative integer is needed, got {seed!r}")
        duration = g.get("duration_s")
        if duration is not None and (isinstance(duration, bool) or not isinstance(duration, (int, float))
                                     or not (np.isfinite(duration) and duration > 0)):
            raise ValueError(f"{path}: groups[{i}].duration_s: a positive number of seconds (or null), got {duration!r}")
        grasped = any(task != "static" for task in g["tasks"])
        try:
            objects = tuple(suite_object(entry, f"groups[{i}].objects[{j}]", path.parent, grasped)
                            for j, entry in enumerate(g["objects"]))
        except (ValueError, FileNotFoundError) as error:
            raise type(error)(f"{path}: {error}") from None
        groups.append(Group(objects, tuple(g["tasks"]), tuple(g["backbones"]),
                            tuple(int(x) for x in g["seeds"]), tuple(g["variants"]), g.get("duration_s")))
    try:
        _check_object_names(groups)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
    timeout = data.get("timeout_s", 900.0)
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0:
        raise ValueError(f"{path}: timeout_s: a positive number of seconds, got {timeout!r}")
    return Suite(str(data.get("name", path.stem)), tuple(groups), float(timeout), str(data.get("description", "")),
                 suite_backbones(data.get("backbones", {}), path))


def suite_backbones(entries, path) -> Dict[str, "BackboneFactory"]:
    """A suite file's ``backbones``: ``{name: {base: <a shipped backbone>, parameters: {...}}}``, each a
    shipped backbone run with those ``backbone.parameters`` under a name of its own (its own rows in
    the tables), e.g. ``{dt_excl: {base: depth_tracker, parameters: {exclude_robot: true}}}``."""
    from vitadrake.station import make_shipped_backbone

    if not isinstance(entries, dict):
        raise ValueError(f"{path}: backbones: a mapping of names to {{base, parameters}}, got {entries!r}")
    out = {}
    for name, entry in entries.items():
        where = f"{path}: backbones.{name}"
        if name in BACKBONES:
            raise ValueError(f"{where}: the name of a shipped backbone; give it a name of its own")
        if not isinstance(entry, dict) or set(entry) - {"base", "parameters"} or entry.get("base") not in BACKBONES:
            raise ValueError(f"{where}: needs base (one of {', '.join(BACKBONES)}) and, optionally, parameters; "
                             f"got {entry!r}")
        parameters = entry.get("parameters", {})
        if not isinstance(parameters, dict) or not all(isinstance(v, (bool, int, float, str))
                                                       for v in parameters.values()):
            raise ValueError(f"{where}.parameters: a mapping of names to numbers, true/false or strings, got "
                             f"{parameters!r}")
        _check_backbone_parameters(entry["base"], parameters, where)
        out[str(name)] = BackboneFactory(functools.partial(make_shipped_backbone, entry["base"]), entry["base"],
                                         tuple(sorted(parameters.items())), synthetic=entry["base"] == "synthetic")
    return out


def _check_backbone_parameters(base: str, parameters: dict, where: str) -> None:
    """Refuses, before any episode runs, parameters the backbone would refuse in every one of them (the
    onnx backbone's model paths resolve per scenario, so its parameters are checked by its episodes)."""
    from vitadrake.scenario import BackboneConfig
    from vitadrake.station import shipped_backbone_params

    try:
        shipped_backbone_params(BackboneConfig(name=base, parameters=dict(parameters)))
    except ValueError as error:
        raise ValueError(f"{where}.parameters: {error}") from None


def get_suite(name_or_file) -> Suite:
    """A shipped suite by name (``SUITES``) or a suite file (see ``load_suite``)."""
    if isinstance(name_or_file, Suite):
        return name_or_file
    if name_or_file in SUITES:
        return SUITES[name_or_file]
    if Path(str(name_or_file)).is_file():
        return load_suite(name_or_file)
    raise ValueError(f"unknown suite {name_or_file!r}: give one of {', '.join(SUITES)} or a suite file")


# ---------------------------------------------------------------------------------------------------
# Episodes


@dataclasses.dataclass(frozen=True)
class BackboneFactory:
    """A backbone that the station does not know by name.

    ``fn(scenario, object_model, camera_info, object_label) -> System`` builds it (the arguments of
    ``vitadrake.station.make_backbone``); it must be a top-level function (worker processes import it).
    ``base``: the shipped backbone whose name the scenario carries, so that it validates and the front
    end gives the images (``depth_tracker``: a camera-based backbone; ``synthetic``: one that reads
    ``X_WO_true``). ``parameters``: ``backbone.parameters`` of the scenario."""

    fn: Callable
    base: str = "depth_tracker"
    parameters: tuple = ()
    synthetic: bool = False


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One episode: everything needed to run it (JSON-able, apart from a custom backbone's factory)."""

    id: str
    object: str
    task: str
    backbone: str
    seed: int
    variant: str
    scenario_file: str
    scenario_text: str
    timeout_s: float
    factory: Optional[BackboneFactory] = None
    mesh: str = ""              # a user's mesh (absolute path; ``object`` is its name), "" for a shipped object
    mesh_scale: float = 1.0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("factory")
        d["custom_backbone"] = self.factory is not None
        return d


@functools.lru_cache(maxsize=None)
def _resting_height(name: str) -> float:
    """The height of the shipped object's frame when it stands on the table (z = 0): minus its lowest
    point, plus 0.1 mm."""
    import trimesh

    from vitadrake.geometry.descriptions import load_object_description
    from vitadrake.paths import models_dir

    desc = load_object_description(models_dir() / "objects" / name / f"{name}.yaml")
    mesh = trimesh.load(str(desc.mesh_path()), force="mesh")
    return round(float(-mesh.bounds[0][2] * desc.scale) + 0.0001, 5)


def with_shipped_object(scenario, name: str, resting_height: Optional[float] = None):
    """``scenario`` with its first object replaced by the shipped object ``name``, drawn where the
    scenario draws its object (the same x, y and rotation, fixed or random per seed), standing on the
    table (its frame ``resting_height`` above it; None: the shipped object's own)."""
    import copy

    from vitadrake.scenario import ObjectConfig, at_height

    if resting_height is None and scenario.objects and scenario.objects[0].name == name:
        return scenario
    out = copy.deepcopy(scenario)
    out.source_file = scenario.source_file
    z = _resting_height(name) if resting_height is None else float(resting_height)
    X = at_height(out.objects[0].X_WO_initial, z)
    out.objects[0] = ObjectConfig(name=name, description=f"models/objects/{name}/{name}.yaml", X_WO_initial=X)
    return out


def with_mesh_object(scenario, name: str, mesh_path, scale: float = 1.0):
    """``scenario`` with its first object replaced by the mesh at ``mesh_path`` (``scale`` to metres),
    named ``name``, drawn where the scenario draws its object (as ``with_shipped_object``): its centre of
    mass at the drawn x, y, turned by the drawn rotation about it, its bottom on the table. The object's
    frame is its centre of mass (``vitadrake.scenario.mesh_on_its_centre_of_mass``, as ``vitadrake
    simulate --object`` has it), so the trajectories' poses are of that frame: the file's own shifted to
    the centre of mass."""
    import copy

    from vitadrake.scenario import RESTING_HEIGHT_M, ObjectConfig, mesh_on_its_centre_of_mass

    path, scale, _, height = mesh_on_its_centre_of_mass(mesh_path, scale)
    out = with_shipped_object(scenario, name, resting_height=height + RESTING_HEIGHT_M)
    out.objects[0] = ObjectConfig(name=name, mesh=str(path), mesh_scale=float(scale),
                                  X_WO_initial=copy.deepcopy(out.objects[0].X_WO_initial))
    return out


def load_episode_scenario(spec: "EpisodeSpec"):
    """The Scenario of an episode: its task's shipped scenario, the overrides, its object."""
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    scenario = load_scenario(diagrams_dir() / spec.scenario_file, None, spec.scenario_text)
    if spec.mesh:
        return with_mesh_object(scenario, spec.object, spec.mesh, spec.mesh_scale)
    return with_shipped_object(scenario, spec.object)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for key, value in b.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def episode_overrides(obj: str, task: str, backbone: str, seed: int, variant: str,
                      duration_s: Optional[float] = None, backbone_parameters: Optional[dict] = None) -> dict:
    """The scenario overrides (a dict, written as YAML flow text) of one episode."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(TASKS)}")
    if variant not in VARIANTS:
        raise ValueError(f"unknown estimator variant {variant!r}; known: {', '.join(VARIANTS)}")
    overrides = {"random_seed": int(seed), "backbone": {"name": backbone}}
    duration = duration_s or TASKS[task]["duration_s"]
    if duration:
        overrides["duration_s"] = float(duration)
    if backbone_parameters:
        overrides["backbone"]["parameters"] = dict(backbone_parameters)
    return _merge(overrides, VARIANTS[variant])   # the object is swapped in by load_episode_scenario


def episode_id(obj: str, task: str, backbone: str, seed: int, variant: str, scenario_file: str, text: str,
               mesh_key: Optional[list] = None, scenario_key: Optional[str] = None,
               code_key: Optional[list] = None) -> str:
    """``mesh_key``: for a user's mesh, what tells it apart (its content hash and scale), so an edited
    mesh is a new episode. ``scenario_key``: the shipped scenario file's content hash, so an episode
    recorded before its scenario changed (sim_pick_out_of_view's return turned a quarter turn) is run
    again, not reused. ``code_key``: vitadrake's source and a shipped object's files (``source_digest``,
    ``object_digest``), so an episode recorded by other code or another model of the object is run again."""
    digest = hashlib.sha256(json.dumps([RECORD_VERSION, scenario_file, text, backbone, obj] + (mesh_key or [])
                                       + ([scenario_key] if scenario_key else []) + (code_key or []),
                                       sort_keys=True).encode())
    return f"{task}-{obj}-{backbone}-{variant}-s{seed}-{digest.hexdigest()[:8]}"


def _tree_digest(root: Path, pattern: str) -> str:
    """sha256 over the files under ``root`` matching ``pattern``, each by its relative path and content."""
    h = hashlib.sha256()
    for path in sorted(p for p in root.rglob(pattern) if p.is_file()):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()


def source_digest() -> str:
    """sha256 of vitadrake's Python source (every ``.py`` file of the package): a refiner that changed
    since an episode was recorded makes it another episode (a comment's edit, too: a rerun costs time,
    a stale record passed off as current costs the result)."""
    return _tree_digest(Path(__file__).resolve().parents[1], "*.py")


def object_digest(name: str) -> str:
    """sha256 of the shipped object ``name``'s files (``models/objects/<name>/``: its mesh, its
    description), or "" for a name that is not one."""
    from vitadrake.paths import models_dir

    folder = models_dir() / "objects" / name
    return _tree_digest(folder, "*") if folder.is_dir() else ""


def expand_suite(suite: Suite, backbones: Optional[Dict[str, BackboneFactory]] = None,
                 timeout_s: Optional[float] = None) -> List[EpisodeSpec]:
    """The suite's episodes, in order, without duplicates. ``backbones``: custom backbones by name."""
    from vitadrake.geometry.mesh_io import file_sha256
    from vitadrake.paths import diagrams_dir

    backbones = {**suite.backbones, **(backbones or {})}
    specs, seen = [], set()
    groups = [dataclasses.replace(g, objects=tuple(suite_object(o, f"groups[{i}].objects[{j}]",
                                                                grasped=any(t != "static" for t in g.tasks))
                                                   for j, o in enumerate(g.objects)))
              for i, g in enumerate(suite.groups)]
    _check_object_names(groups)
    hashes, scenario_hashes, object_hashes = {}, {}, {}
    source = source_digest()
    for group in groups:
        for entry in group.objects:
            obj = _object_label(entry)
            mesh = entry if isinstance(entry, MeshObject) else None
            if mesh is not None and mesh.mesh not in hashes:
                hashes[mesh.mesh] = file_sha256(mesh.mesh)
            mesh_key = [hashes[mesh.mesh], mesh.scale] if mesh is not None else None
            if mesh is None and obj not in object_hashes:
                object_hashes[obj] = object_digest(obj)
            code_key = [source] + ([object_hashes[obj]] if mesh is None else [])
            for task in group.tasks:
                for backbone in group.backbones:
                    factory = backbones.get(backbone)
                    if factory is None and backbone not in BACKBONES:
                        raise ValueError(f"unknown backbone {backbone!r}: known {', '.join(BACKBONES)}, or pass "
                                         f"a BackboneFactory for it")
                    for seed in group.seeds:
                        for variant in group.variants:
                            key = (obj, task, backbone, seed, variant, group.duration_s)
                            if key in seen:
                                continue
                            seen.add(key)
                            overrides = episode_overrides(
                                obj, task, factory.base if factory else backbone, seed, variant, group.duration_s,
                                dict(factory.parameters) if factory else None)
                            text = json.dumps(overrides, sort_keys=True)
                            scenario_file = TASKS[task]["scenario"]
                            if scenario_file not in scenario_hashes:
                                scenario_hashes[scenario_file] = file_sha256(diagrams_dir() / scenario_file)
                            specs.append(EpisodeSpec(
                                episode_id(obj, task, backbone, seed, variant, scenario_file, text, mesh_key,
                                           scenario_hashes[scenario_file], code_key), obj,
                                task, backbone, int(seed), variant, scenario_file, text,
                                float(timeout_s or suite.timeout_s), factory,
                                mesh.mesh if mesh else "", mesh.scale if mesh else 1.0))
    return specs


def _json_safe(value):
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if np.isfinite(v) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def execute_episode(spec: EpisodeSpec) -> dict:
    """Runs one episode; returns its record (never raises for an episode's own failure). The record's
    ``trajectory_npz`` holds the bytes of the episode's trajectory.npz (None when it failed)."""
    started = time.time()
    record = {"version": RECORD_VERSION, "id": spec.id, "spec": spec.to_dict(), "status": "ok", "error": None,
              "traceback": None, "metrics": None, "backbone_timing_ms": None, "host": socket.gethostname(),
              "pid": os.getpid(), "started_unix": started, "trajectory_npz": None}
    try:
        from vitadrake.eval.episode import run_episode

        from vitadrake.backbones.registry import backbone_registered

        scenario = load_episode_scenario(spec)
        registration = contextlib.nullcontext()
        if spec.factory is not None:
            # The custom backbone is registered in this (worker) process under its own name.
            scenario.backbone = dataclasses.replace(scenario.backbone, name=spec.backbone)
            registration = backbone_registered(spec.backbone, spec.factory.fn, images=spec.factory.base != "synthetic",
                                               synthetic=spec.factory.synthetic)
        with tempfile.TemporaryDirectory(prefix="vitadrake-episode-") as tmp, registration:
            metrics = run_episode(scenario, output_dir=tmp, progress=False, record=False)
            record["trajectory_npz"] = (Path(tmp) / "trajectory.npz").read_bytes()
        if spec.factory is not None:
            metrics["backbone_synthetic"] = bool(spec.factory.synthetic)
        record["metrics"] = _json_safe(metrics)
        # The backbone's time per frame is logged by the station with every frame (BackboneStatus.time_ms).
        record["backbone_timing_ms"] = (metrics.get("timing_ms") or {}).get("backbone")
    except BaseException as error:  # noqa: BLE001 - every failure of an episode is recorded, none stops the suite
        if isinstance(error, KeyboardInterrupt):
            raise
        record.update(status="failed", error=f"{type(error).__name__}: {error}", traceback=traceback.format_exc())
    record["wall_s"] = time.time() - started
    return record


def _failure(spec: EpisodeSpec, status: str, error: str, wall_s: float) -> dict:
    return {"version": RECORD_VERSION, "id": spec.id, "spec": spec.to_dict(), "status": status, "error": error,
            "traceback": None, "metrics": None, "backbone_timing_ms": None, "host": socket.gethostname(),
            "pid": None, "started_unix": time.time() - wall_s, "wall_s": wall_s, "trajectory_npz": None}


# ---------------------------------------------------------------------------------------------------
# Records on disk


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class EpisodeStore:
    """``OUTPUT/episodes``: one JSON record (and one .npz trajectory) per episode, never overwritten
    unless ``replace`` says so (a failed record being retried)."""

    def __init__(self, output: Path):
        self.dir = Path(output) / "episodes"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, episode_id: str) -> Path:
        return self.dir / f"{episode_id}.json"

    def trajectory_path(self, episode_id: str) -> Path:
        return self.dir / f"{episode_id}.npz"

    def load(self, episode_id: str) -> Optional[dict]:
        path = self.path(episode_id)
        if not path.exists():
            return None
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None   # unreadable: treated as not run (the atomic write makes this rare)

    def save(self, record: dict, replace: bool = False) -> bool:
        """Writes ``record`` (and its trajectory); False (nothing written) if a record exists and
        ``replace`` is False or the existing one succeeded."""
        record = dict(record)
        npz = record.pop("trajectory_npz", None)
        existing = self.load(record["id"])
        if existing is not None and (not replace or existing.get("status") == "ok"):
            return False
        if npz is not None:
            _write_atomic(self.trajectory_path(record["id"]), npz)
            record["trajectory"] = self.trajectory_path(record["id"]).name
        _write_atomic(self.path(record["id"]), (json.dumps(_json_safe(record), indent=1) + "\n").encode())
        return True


# ---------------------------------------------------------------------------------------------------
# Progress


class Progress:
    """A progress bar on stderr (a live line on a terminal, one line per episode in a log)."""

    def __init__(self, total: int, enabled: bool = True, stream=None):
        self.total, self.done, self.failed, self.enabled = total, 0, 0, enabled
        self.stream = stream or sys.stderr
        self.started = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, record: dict) -> None:
        self.done += 1
        self.failed += record.get("status") != "ok"
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.started
        eta = elapsed / self.done * (self.total - self.done) if self.done else 0.0
        bar = "#" * int(30 * self.done / max(1, self.total))
        line = (f"evaluate [{bar:<30}] {self.done}/{self.total} episodes, {self.failed} failed, "
                f"{elapsed:5.0f} s elapsed, ~{eta:4.0f} s left")
        if self.tty:
            self.stream.write("\r" + line + ("\n" if self.done == self.total else ""))
        else:
            status = record.get("status")
            self.stream.write(f"{line}  [{status}] {record['id']}" + (f": {record.get('error')}" if status != "ok" else "")
                              + "\n")
        self.stream.flush()


# ---------------------------------------------------------------------------------------------------
# Runners: a local process pool, or Ray


def _worker_main(conn) -> None:
    os.environ.setdefault("PYTHONHASHSEED", "0")
    # Ctrl-C reaches the whole process group; the parent stops the workers (run_pool's finally), so a
    # worker leaves it to the parent instead of printing its own KeyboardInterrupt traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            spec = conn.recv()
        except EOFError:
            return
        if spec is None:
            return
        conn.send(execute_episode(spec))


class _Worker:
    def __init__(self, ctx):
        self.conn, child = ctx.Pipe()
        # Not daemonic: an episode may start processes of its own (mesh decomposition, baking).
        self.process = ctx.Process(target=_worker_main, args=(child,), daemon=False)
        self.process.start()
        child.close()
        self.spec: Optional[EpisodeSpec] = None
        self.started = 0.0

    def submit(self, spec: EpisodeSpec) -> None:
        self.spec, self.started = spec, time.perf_counter()
        self.conn.send(spec)

    def kill(self) -> None:
        self.process.kill()
        self.process.join(5)
        self.conn.close()

    def stop(self) -> None:
        try:
            self.conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self.process.join(5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5)


def run_pool(specs: Sequence[EpisodeSpec], workers: int, on_done: Callable[[dict], None]) -> None:
    """Runs ``specs`` in ``workers`` spawned processes; ``on_done(record)`` for each as it finishes. A
    worker that dies or passes its episode's timeout is replaced and the episode recorded as failed."""
    ctx = multiprocessing.get_context("spawn")
    queue = list(specs)
    pool: List[_Worker] = []
    try:
        while queue or any(w.spec is not None for w in pool):
            while queue and (len(pool) < workers or any(w.spec is None for w in pool)):
                idle = next((w for w in pool if w.spec is None), None)
                if idle is None:
                    idle = _Worker(ctx)
                    pool.append(idle)
                idle.submit(queue.pop(0))
            busy = [w for w in pool if w.spec is not None]
            handles = {}
            for w in busy:
                handles[w.conn] = w
                handles[w.process.sentinel] = w
            ready = wait_connections(list(handles), timeout=0.5)
            finished = set()
            for handle in ready:
                w = handles[handle]
                if w in finished:
                    continue
                spec, wall = w.spec, time.perf_counter() - w.started
                record = None
                if handle is w.conn or w.conn.poll():
                    try:
                        record = w.conn.recv()
                    except (EOFError, OSError):
                        record = None
                if record is None:
                    w.process.join(5)
                    record = _failure(spec, "failed", f"worker process died (exit code {w.process.exitcode}) "
                                                      f"while running the episode", wall)
                    pool.remove(w)
                    w.kill()
                else:
                    w.spec = None
                finished.add(w)
                on_done(record)
            now = time.perf_counter()
            for w in list(pool):
                if w.spec is not None and w not in finished and now - w.started > w.spec.timeout_s:
                    spec = w.spec
                    pool.remove(w)
                    w.kill()
                    on_done(_failure(spec, "timeout", f"timed out after {spec.timeout_s:.0f} s (worker killed)",
                                     now - w.started))
    finally:
        for w in pool:
            if w.spec is not None:
                w.kill()
            else:
                w.stop()


def run_ray(specs: Sequence[EpisodeSpec], address: str, on_done: Callable[[dict], None],
            max_in_flight: Optional[int] = None) -> None:
    """Runs ``specs`` as Ray tasks (``address``: a cluster address, ``auto`` for the running cluster,
    ``local`` to start one here; a Ray already initialized in this process is used as it is). At most
    ``max_in_flight`` (default: the cluster's CPUs) are submitted at once, so that an episode's timeout
    counts from about when it starts; a timed-out task is cancelled (force) and recorded as failed."""
    try:
        import ray
    except ImportError as error:
        raise RuntimeError("--ray needs the optional extra 'cluster': pip install 'vitadrake[cluster]' "
                           "(or pip install 'ray>=2.9')") from error
    if not ray.is_initialized():
        env = {k: os.environ[k] for k in ("VITADRAKE_CACHE",) if k in os.environ}
        kwargs = {"runtime_env": {"env_vars": env}} if env else {}
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=False, **kwargs)
    remote = ray.remote(num_cpus=1, max_retries=0)(execute_episode)
    capacity = max_in_flight or max(1, int(ray.cluster_resources().get("CPU", 1)))
    queue = list(specs)
    pending: Dict[object, tuple] = {}
    while queue or pending:
        while queue and len(pending) < capacity:
            spec = queue.pop(0)
            pending[remote.remote(spec)] = (spec, time.perf_counter())
        done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
        for ref in done:
            spec, started = pending.pop(ref)
            try:
                record = ray.get(ref)
            except Exception as error:  # noqa: BLE001 - a dead worker or a lost node
                record = _failure(spec, "failed", f"Ray task failed: {type(error).__name__}: {error}",
                                  time.perf_counter() - started)
            on_done(record)
        now = time.perf_counter()
        for ref, (spec, started) in list(pending.items()):
            if now - started > spec.timeout_s:
                ray.cancel(ref, force=True)
                pending.pop(ref)
                on_done(_failure(spec, "timeout", f"timed out after {spec.timeout_s:.0f} s (Ray task cancelled)",
                                 now - started))


def run_inline(specs: Sequence[EpisodeSpec], on_done: Callable[[dict], None]) -> None:
    """Runs ``specs`` one after another in this process (``--workers 0``; no timeout)."""
    for spec in specs:
        on_done(execute_episode(spec))


# ---------------------------------------------------------------------------------------------------
# The suite


def _prepare_objects(specs: Sequence[EpisodeSpec], progress: bool = True) -> None:
    """Bakes each distinct object's cached files (convex pieces, signed-distance grid) once, here, before
    the pool starts: otherwise every worker that meets an object first bakes it too, at once. An object
    that cannot be read is left to its episodes, which record the error."""
    from vitadrake.sim.scene import prepare_object_files

    seen = set()
    for spec in specs:
        key = (spec.object, spec.mesh, spec.mesh_scale)
        if key in seen:
            continue
        seen.add(key)
        try:
            prepare_object_files(load_episode_scenario(spec), progress=progress)
        except Exception:   # noqa: BLE001 -- the episode reports it, with its traceback
            continue


def run_suite(suite: Suite | str, output, workers: Optional[int] = None, ray_address: Optional[str] = None,
              timeout_s: Optional[float] = None, retry_failed: bool = False, progress: bool = True,
              backbones: Optional[Dict[str, BackboneFactory]] = None, report: bool = True) -> dict:
    """Runs the suite's episodes that have no record in ``output`` yet, then writes the tables, plots
    and report from all of its records. Returns {"records": [...], "ran": n, "reused": n, "results": ...}."""
    suite = get_suite(suite)
    output = Path(output)
    store = EpisodeStore(output)
    specs = expand_suite(suite, backbones, timeout_s)
    todo, reused = [], 0
    for spec in specs:
        existing = store.load(spec.id)
        if existing is None or (retry_failed and existing.get("status") != "ok"):
            todo.append(spec)
        else:
            reused += 1
    bar = Progress(len(todo), enabled=progress)
    if progress:
        where = f"Ray ({ray_address})" if ray_address else (
            "this process" if workers == 0 else f"{workers or os.cpu_count()} worker processes")
        sys.stderr.write(f"vitadrake evaluate: suite {suite.name}, {len(specs)} episodes ({reused} already in "
                         f"{store.dir}, {len(todo)} to run) on {where}\n")

    def on_done(record):
        store.save(record, replace=retry_failed)
        bar.update(record)

    started = time.perf_counter()
    if todo and workers != 0 and not ray_address:
        _prepare_objects(todo, progress)
    if todo:
        if ray_address:
            run_ray(todo, ray_address, on_done)
        elif workers == 0:
            run_inline(todo, on_done)
        else:
            run_pool(todo, workers or os.cpu_count() or 1, on_done)
    wall = time.perf_counter() - started
    records = [r for r in (store.load(s.id) for s in specs) if r is not None]
    summary = {"suite": suite.name, "description": suite.description, "episodes": len(specs), "ran": len(todo),
               "reused": reused, "wall_time_s": wall, "records": records}
    if report:
        from vitadrake.eval.report import write_results

        summary["results"] = write_results(records, output, suite_name=suite.name, progress=progress,
                                           run_info={"episodes": len(specs), "ran": len(todo), "reused": reused,
                                                     "wall_time_s": wall,
                                                     "runner": f"ray {ray_address}" if ray_address else
                                                     f"pool of {workers if workers is not None else os.cpu_count()}"})
    return summary


def _print_episode_ids(suite) -> int:
    for spec in expand_suite(get_suite(suite)):
        print(spec.id)
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="vitadrake evaluate",
                                     description="run an evaluation suite and write the paper's tables, plots and "
                                                 "report.md")
    parser.add_argument("--suite", default="quick",
                        help="quick: a few episodes, under 10 minutes on 2 cores; paper: the full grid; or a suite "
                             "file (JSON/YAML, see vitadrake.eval.evaluate.load_suite), whose objects may be shipped "
                             "names or your own meshes (PATH or {mesh: PATH, scale: S})")
    parser.add_argument("--output", default="vitadrake_evaluation", help="output folder (default ./vitadrake_evaluation)")
    parser.add_argument("--workers", type=int, default=None,
                        help="local worker processes (default: the number of cores; 0: run in this process)")
    parser.add_argument("--ray", metavar="ADDRESS", default=None,
                        help="run the episodes on a Ray cluster: its address, 'auto' or 'local' (extra 'cluster')")
    parser.add_argument("--timeout", type=float, default=None, help="per-episode timeout, s (default: the suite's)")
    parser.add_argument("--retry-failed", action="store_true", help="rerun episodes recorded as failed")
    parser.add_argument("--list", action="store_true", help="print the suite's episodes and exit")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if args.workers is not None and args.workers < 0:
        parser.error("--workers must be >= 0")
    if args.list:
        return run_reporting_errors("vitadrake evaluate", lambda: _print_episode_ids(args.suite))
    outcome = {}

    def run():
        outcome["summary"] = run_suite(args.suite, args.output, workers=args.workers, ray_address=args.ray,
                                       timeout_s=args.timeout, retry_failed=args.retry_failed,
                                       progress=not args.quiet)
        return 0

    # RuntimeError too: a Ray cluster that cannot be reached or is not installed is the user's setting.
    # Ctrl-C or SIGTERM stops the workers; each finished episode is already in the output folder, and the
    # same command goes on from them.
    with terminating_as_interrupt():
        code = run_reporting_errors("vitadrake evaluate", run, INPUT_ERRORS + (RuntimeError,),
                                    interrupted_note=f"the finished episodes are kept in "
                                                     f"{Path(args.output) / 'episodes'}; the same command goes on "
                                                     "from them")
    if code:
        return code
    summary = outcome["summary"]
    failed = sum(r["status"] != "ok" for r in summary["records"])
    out = Path(args.output)
    print(f"vitadrake evaluate: {summary['episodes']} episodes ({summary['ran']} run, {summary['reused']} reused, "
          f"{failed} failed) in {summary['wall_time_s']:.0f} s; wrote {out / 'report.md'}, {out / 'results.json'}, "
          f"{out / 'tables'}/, {out / 'plots'}/")
    table1 = out / "tables" / "table1_backbones.md"
    if table1.exists():
        print(table1.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

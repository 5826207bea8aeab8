"""Scenario: everything a vitadrake Diagram is built from, as YAML loaded into dataclasses.

This follows Drake's ``examples/hardware_sim``: a ``Scenario`` dataclass is read with
``pydrake.common.yaml.yaml_load_typed``, so a misspelt field or a value of the wrong type is an error
that names the field, never a silent default. A file may hold one scenario (its top-level keys are the
fields below) or several named ones (its top-level keys are the names)::

    grasp_mug:
      random_seed: 1
      robots:
        - name: right
          arm: models/arms/ur5e.yaml
          hand: models/hands/ability_hand_right.yaml
          X_WB: {translation: [0, 0, 0]}
          X_FH: {rotation: !Rpy {deg: [0, 0, 90]}}
      objects:
        - name: mug
          description: models/objects/mug/mug.yaml
          X_WO_initial: {translation: [0.5, 0, 0.045]}
      task: {name: pick, parameters: {lift_height_m: 0.1}}
      cameras:
        - {name: camera0, fps: 30, width: 320, height: 240, depth: true,
           X_PB: {translation: [1.0, 0, 0.5], rotation: !Rpy {deg: [-120, 0, 90]}}}
      estimator: {refiner: {method: paper}}

``load_scenario(filename, scenario_name, scenario_text)`` reads it; ``scenario_text`` is YAML applied
on top, e.g. ``"{random_seed: 3, estimator: {feasibility: {contact_threshold_m: 0.02}}}"`` (a list in
the overrides replaces the whole list, a mapping is merged key by key, as in Drake).
``validate_scenario`` adds the checks YAML types cannot express (known task and backbone names, at least
one robot and one object, positive duration and camera rates, the task's parameters: known to the task,
numbers, durations > 0). ``resolve_path`` turns a path written in a scenario into a file: first
relative to the scenario file's folder, then to the shipped ``models/`` and ``diagrams/`` folders.

Units: metres, seconds, kilograms, radians (YAML rotations may be written in degrees with Drake's
``!Rpy {deg: [...]}``), unless a field's name or docstring says otherwise.
"""

import dataclasses
import typing
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np
from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_dump, yaml_load, yaml_load_typed
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.sensors import CameraConfig

from vitadrake.backbones.registry import SHIPPED_BACKBONES
from vitadrake.estimation.estimator import EstimatorParams
from vitadrake.hardware.config import HardwareConfig
from vitadrake.paths import diagrams_dir, models_dir
from vitadrake.sim.task_vocabulary import check_families, task_parameters

KNOWN_TASKS = ("grasp", "pick", "handover", "static")
KNOWN_BACKBONES = SHIPPED_BACKBONES   # plus any registered with vitadrake.backbones.registry
MESH_SUFFIXES = (".obj", ".stl")
# What the hand can hold, m: an object to grasp needs a side no wider than the shipped Ability Hand opens
# (its thumb pad to its fingertips, fully open: 15-17 cm) and must be at least 1 cm across somewhere (the
# fingertip pads are ~1 cm wide, and the object model's 3 mm voxels need a few inside it).
GRASPABLE_SIZE_M = (0.01, 0.15)


class ScenarioError(ValueError):
    """A scenario file or override that cannot be read: bad YAML, an unknown or mistyped field, or an
    unknown scenario name. The message names the file (or ``scenario_text``) and the field."""


@dataclasses.dataclass
class RobotConfig:
    """One robot: an arm (optional) carrying a hand.

    name: the robot's name; its model instances are named ``{name}_arm`` / ``{name}_hand`` by the
        station, and it must be unique in the scenario.
    arm: path of an arm descriptor YAML (see ``vitadrake.geometry.descriptions``), or "" for no arm:
        the hand is then welded to the world.
    hand: path of a hand descriptor YAML (the hand carries the taxels the estimator reads).
    X_WB: pose of the arm's base frame B in the world W (m; rotation as Drake's schema allows, e.g.
        ``!Rpy {deg: [0, 0, 90]}``). With no arm, B stands in for the flange. Must be fixed (not random).
    X_FH: pose of the hand's base frame H in the arm's flange frame F (m). Must be fixed.
    """

    name: str = "robot"
    arm: str = "models/arms/ur5e.yaml"
    hand: str = "models/hands/ability_hand_right.yaml"
    X_WB: Transform = dataclasses.field(default_factory=Transform)
    X_FH: Transform = dataclasses.field(default_factory=Transform)


@dataclasses.dataclass
class ObjectConfig:
    """One manipulated object, given either as a descriptor or as a bare mesh (exactly one of them).

    name: the object's name (model instance name; unique in the scenario).
    description: path of an object descriptor YAML (e.g. ``models/objects/mug/mug.yaml``), which names
        the mesh, its mass and scale.
    mesh: instead of a descriptor, a path to any OBJ or STL mesh in its own units, times ``mesh_scale``
        = metres; its origin is the object frame O.
    mesh_scale: scale applied to ``mesh`` (e.g. 0.001 for a mesh in millimetres). Ignored for a
        descriptor, which has its own scale.
    mass: mass in kg; None keeps the descriptor's mass (a bare mesh without a mass gets the station's
        default).
    X_WO_initial: the object's pose in the world at t = 0 (m). It may be random (Drake's schema
        distributions, e.g. ``translation: !UniformVector {min: [...], max: [...]}``); the station
        draws it with ``random_seed``.
    """

    name: str = "object"
    description: str = ""
    mesh: str = ""
    mesh_scale: float = 1.0
    mass: Optional[float] = None
    X_WO_initial: Transform = dataclasses.field(default_factory=Transform)


@dataclasses.dataclass
class TaskConfig:
    """The scripted manipulation the simulation runs.

    name: one of ``KNOWN_TASKS``: "grasp" (close the hand on the object), "pick" (grasp and lift),
        "handover" (pass the object between two hands), "static" (hold still; the object stays where
        it is put).
    parameters: task-specific numbers by name (e.g. ``lift_height_m``); each task documents its own
        names and units and rejects names it does not know.
    grasp: the grasp family the first hand uses (vitadrake.sim.grasps.GRASP_FAMILIES: "top_pinch",
        "tilted_pinch", "edge_pinch", "power_wrap", "hole_pinch", "side_pinch"), or "auto": the best
        feasible grasp of any family, chosen from the mesh.
    """

    name: str = "grasp"
    parameters: Dict[str, float] = dataclasses.field(default_factory=dict)
    grasp: str = "auto"


@dataclasses.dataclass
class BackboneConfig:
    """The visual pose backbone that produces ``X_WO_visual``.

    name: one of ``KNOWN_BACKBONES`` or a name registered with
        ``vitadrake.backbones.registry.register_backbone``: "synthetic" (ground truth plus noise, simulation only),
        "depth_tracker" (ICP of the depth image against the object model), "onnx" (a network run
        with onnxruntime: FoundationPose's refine/score networks, see vitadrake.backbones.onnx_pose).
    parameters: backbone-specific settings by name, numbers, true/false or strings (e.g. ``refine_model:
        refine_model.onnx``, ``translation_noise_m: 0.01``, ``exclude_robot: true``); each backbone
        documents its own names. Read numbers with
        ``number()``: PyYAML (YAML 1.1) reads an exponent without a dot, ``1e-3``, as the string
        "1e-3", and this mixed-type mapping keeps it a string (write ``1.0e-3``, or use ``number()``).
    """

    name: str = "synthetic"
    parameters: Dict[str, Union[bool, int, float, str]] = dataclasses.field(default_factory=dict)

    def number(self, key: str, default: Optional[float] = None) -> float:
        """``parameters[key]`` as a float (``default`` if absent; ValueError naming the field if it is
        absent without a default or is not a number)."""
        if key not in self.parameters:
            if default is None:
                raise ValueError(f"scenario field 'backbone.parameters.{key}': the {self.name} backbone needs it")
            return float(default)
        value = self.parameters[key]
        try:
            if isinstance(value, bool):   # true/false is a switch, never the number 1 or 0
                raise ValueError
            return float(value)
        except ValueError:
            raise ValueError(f"scenario field 'backbone.parameters.{key}': expected a number, got "
                             f"{value!r}") from None

    def text(self, key: str, default: Optional[str] = None) -> str:
        """``parameters[key]`` as a string (``default`` if absent; ValueError naming the field if it is
        absent without a default)."""
        if key not in self.parameters:
            if default is None:
                raise ValueError(f"scenario field 'backbone.parameters.{key}': the {self.name} backbone needs it")
            return default
        value = self.parameters[key]
        return value if isinstance(value, str) else repr(value)


@dataclasses.dataclass
class DepthNoiseConfig:
    """Noise of simulated depth images (Drake renders exact depth): the model of
    ``vitadrake.sim.depth_noise.DepthNoise``, whose parameters these are, with the same names and
    defaults (its seed and frame period come from ``random_seed`` and the camera rate).

    enabled: add the noise at all (False: the rendered depth passes through unchanged).
    base_sigma_m: standard deviation of the Gaussian depth noise at zero depth, m.
    quadratic_sigma_per_m: growth of that standard deviation with depth z, 1/m:
        sigma(z) = base_sigma_m + quadratic_sigma_per_m * z^2 (defaults: 1.5 mm at 0.5 m, 3 mm at 1 m).
    edge_jump_m: a pixel whose 3x3 neighbourhood spans more than this depth range is on an edge and
        has no data (0), as stereo matching fails at silhouettes, m (.inf keeps edges).
    dropout_fraction: share of the remaining valid pixels randomly set to no data, in [0, 1].
    quantum_m: depth resolution: depths are rounded to multiples of it, m (0: no rounding).
    """

    enabled: bool = True
    base_sigma_m: float = 0.001
    quadratic_sigma_per_m: float = 0.002
    edge_jump_m: float = 0.03
    dropout_fraction: float = 0.005
    quantum_m: float = 0.001


@dataclasses.dataclass
class TaxelNoiseConfig:
    """The simulated taxels' reading model and noise (their seed and frame period come from
    ``random_seed`` and ``estimator.period_s``).

    enabled: add the noise at all (False: exact noise-free readings).
    noise_counts: standard deviation of the Gaussian noise on every reading, counts.
    model: "force" (vitadrake.sim.contact_force_taxels.ContactForceTaxels, the default: each contact's
        normal force on a fingertip shared among that fingertip's taxels) or "penetration"
        (vitadrake.sim.simulated_taxels.SimulatedTaxels: skin compression at each taxel point, times
        skin_stiffness_n_per_m). Either way a taxel's force becomes a reading through the inverse of
        PSYONIC's FSR conversion (round(clip(counts(force) + noise, 0, 4095)), see
        vitadrake.hardware.ability_hand_protocol.fsr_counts_from_contact_force), so a threshold in
        counts is the same force in simulation and on the hand.
    spread_m: the force model's load-spreading length of the skin, m.
    reach_m: the farthest a contact may be from its fingertip's taxels and still register, m.
    skin_stiffness_n_per_m: the penetration model's contact force per metre of skin compression.
    pad_compliance_m: the penetration model's skin thickness outside the rigid pad surface, m.
    """

    enabled: bool = True
    noise_counts: float = 15.0
    model: str = "force"
    spread_m: float = 0.004
    reach_m: float = 0.012
    skin_stiffness_n_per_m: float = 2000.0
    pad_compliance_m: float = 0.0015


@dataclasses.dataclass
class NoiseConfig:
    """Sensor noise of the simulated front end (ignored on hardware and replay)."""

    depth: DepthNoiseConfig = dataclasses.field(default_factory=DepthNoiseConfig)
    taxels: TaxelNoiseConfig = dataclasses.field(default_factory=TaxelNoiseConfig)


def _default_plant_config() -> MultibodyPlantConfig:
    # Drake 1.51's default discrete contact approximation is "lagged"; the project uses SAP. SAP softens
    # contacts it deems "near rigid" (its default threshold 1.0): with the light finger links that let a
    # grasped object sink ~2 mm into the fingertips; at 0.1 it stays under 1 mm (measured on sim_pick).
    return MultibodyPlantConfig(time_step=0.001, discrete_contact_approximation="sap", sap_near_rigid_threshold=0.1)


def _default_robots() -> List[RobotConfig]:
    return [RobotConfig()]


def _default_objects() -> List[ObjectConfig]:
    # The shipped mug (origin on its axis, half-way up; 9.5 cm tall) standing on the table (top at z = 0)
    # in front of the default arm.
    return [ObjectConfig(name="mug", description="models/objects/mug/mug.yaml",
                         X_WO_initial=Transform(translation=[0.5, 0.2, 0.0476]))]


@dataclasses.dataclass
class Scenario:
    """Everything the station builds a Diagram from.

    plant_config: Drake's MultibodyPlantConfig (time_step in s; default 1 ms, SAP contact).
    robots: the robots (arm + hand), at least one.
    objects: the objects in the scene, at least one; the estimator tracks the first.
    task: the scripted manipulation (simulation).
    cameras: Drake CameraConfigs (name, pose X_PB of the camera body in its parent frame, intrinsics,
        width/height in pixels, fps in Hz, which images to render); may be empty for a backbone that
        needs no images.
    backbone: the visual pose backbone.
    estimator: the ViTa-Zero estimator's parameters (frame period, feasibility thresholds, refiner).
    noise: sensor noise of the simulated front end.
    random_seed: seed of every random draw (noise, randomized poses, backbone noise).
    duration_s: how long to run, s of simulated (or recorded) time.
    meshcat: show the run in Meshcat.
    hardware: the devices of the hardware station (``vitadrake run``; vitadrake.hardware.config).

    ``load_scenario`` remembers the file it read in ``source_file`` (not a YAML field); relative paths
    resolve against its folder first (see ``resolve_path``).
    """

    plant_config: MultibodyPlantConfig = dataclasses.field(default_factory=_default_plant_config)
    robots: List[RobotConfig] = dataclasses.field(default_factory=_default_robots)
    objects: List[ObjectConfig] = dataclasses.field(default_factory=_default_objects)
    task: TaskConfig = dataclasses.field(default_factory=TaskConfig)
    cameras: List[CameraConfig] = dataclasses.field(default_factory=list)
    backbone: BackboneConfig = dataclasses.field(default_factory=BackboneConfig)
    estimator: EstimatorParams = dataclasses.field(default_factory=EstimatorParams)
    noise: NoiseConfig = dataclasses.field(default_factory=NoiseConfig)
    random_seed: int = 0
    duration_s: float = 10.0
    meshcat: bool = False
    hardware: HardwareConfig = dataclasses.field(default_factory=HardwareConfig)

    # The file the scenario was read from (a plain attribute, not a dataclass field: YAML cannot set it).
    source_file = None


# ---------------------------------------------------------------------------------------------------
# Loading


def _field_types(schema) -> Optional[Dict[str, type]]:
    """The fields of a dataclass or a Drake-bound config class, or None for anything else."""
    if isinstance(schema, type) and dataclasses.is_dataclass(schema):
        return typing.get_type_hints(schema)
    fields = getattr(schema, "__fields__", None)
    if fields is not None and isinstance(schema, type):
        return {f.name: f.type for f in fields}
    return None


def _unwrap_optional(schema):
    args = typing.get_args(schema)
    if typing.get_origin(schema) is Union and len(args) == 2 and type(None) in args:
        return args[0] if args[1] is type(None) else args[1]
    return schema


def _locate_in_value(schema, value, path: str) -> str:
    """The deepest field path under ``path`` whose value does not load into ``schema``."""
    schema = _unwrap_optional(schema)
    origin = typing.get_origin(schema)
    if origin in (list, List) and isinstance(value, list):
        (element,) = typing.get_args(schema)
        if _field_types(element) is not None:
            for i, item in enumerate(value):
                if not isinstance(item, dict):
                    return f"{path}[{i}]"
                found = _locate_in_mapping(element, item, f"{path}[{i}]")
                if found:
                    return found
        return path
    if origin in (dict, typing.Mapping) and isinstance(value, dict):
        _, element = typing.get_args(schema)
        probe = dataclasses.make_dataclass("_Probe", [("v", Optional[element], None)])
        for key, item in value.items():
            try:
                yaml_load_typed(schema=probe, data=yaml_dump({"v": item}))
            except Exception:
                return f"{path}.{key}"
        return path
    if _field_types(schema) is not None and isinstance(value, dict) and "_tag" not in value:
        return _locate_in_mapping(schema, value, path) or path
    return path


def _locate_in_mapping(schema, data: dict, prefix: str = "") -> Optional[str]:
    """The path (e.g. ``objects[1].mass``) of the first field of ``data`` that does not load into
    ``schema``, or None if each field loads on its own. Drake's own messages name only the innermost
    field (or, for a number that does not parse, nothing), so the loader adds this."""
    types = _field_types(schema)
    for key, value in data.items():
        if key == "_tag":
            continue
        path = f"{prefix}.{key}" if prefix else str(key)
        if key not in types:
            return path
        try:
            yaml_load_typed(schema=schema, data=yaml_dump({key: value}), defaults=schema())
        except Exception:
            return _locate_in_value(types[key], value, path)
    return None


def _merge(scenario: Scenario, data: dict, where: str) -> Scenario:
    try:
        return yaml_load_typed(schema=Scenario, data=yaml_dump(data), defaults=scenario)
    except Exception as error:
        try:
            path = _locate_in_mapping(Scenario, data)
        except Exception:  # the locator is a courtesy; never hide Drake's message behind its failure
            path = None
        field = f" field '{path}'" if path else ""
        if path and "were unknown to the schema" in str(error):
            raise ScenarioError(f"{where}: field '{path}' is not a scenario field{_did_you_mean(path)}") from error
        kind = _expected_kind(path) if path and isinstance(error, (AssertionError, TypeError)) else None
        if kind:   # Drake's loader says only "5" or "'int' object is not iterable" for a scalar given here
            raise ScenarioError(f"{where}: field '{path}': expected {kind}, got {_value_at(data, path)!r}") from error
        # Drake's message, without the Python exception's class name (e.g. "invalid literal for int()").
        raise ScenarioError(f"{where}:{field}: {error}") from error


def _segments(path: str):
    """``hardware.arms[0].host`` as (name, index or None) pairs."""
    for part in path.split("."):
        name, _, rest = part.partition("[")
        yield name, (int(rest.rstrip("]")) if rest else None)


def _expected_kind(path: str) -> Optional[str]:
    """'a mapping (...)' or 'a list' for the field at ``path`` when that is what it holds, else None."""
    schema = Scenario
    for name, index in _segments(path):
        types = _field_types(_unwrap_optional(schema)) or {}
        if name not in types:
            return None
        schema = _unwrap_optional(types[name])
        if index is not None and typing.get_origin(schema) in (list, List):
            (schema,) = typing.get_args(schema)
    schema = _unwrap_optional(schema)
    if typing.get_origin(schema) in (list, List):
        return "a list"
    fields = _field_types(schema)
    return f"a mapping of its fields ({', '.join(fields)})" if fields else None


def _value_at(data, path: str):
    try:
        for name, index in _segments(path):
            data = data[name] if index is None else data[name][index]
        return data
    except (KeyError, IndexError, TypeError):
        return None


def _did_you_mean(path: str) -> str:
    """'; did you mean ...?' for a misspelt top-level scenario field (e.g. random_sed), else ''."""
    import difflib

    if "." in path or "[" in path:
        return ""
    close = difflib.get_close_matches(path, list(_field_types(Scenario) or {}), n=1)
    return f"; did you mean '{close[0]}'?" if close else ""


def _parse(where: str, *, data=None, filename=None):
    try:
        return yaml_load(data=data, filename=filename)
    except Exception as error:
        raise ScenarioError(f"{where}: not valid YAML: {error}") from error


def _scenario_names(document: dict) -> List[str]:
    return [str(key) for key in document]


def load_scenario(filename=None, scenario_name: Optional[str] = None, scenario_text: str = "{}") -> Scenario:
    """Reads a Scenario, the way Drake's hardware_sim ``LoadScenario`` does.

    filename: a YAML file, or None to start from the defaults. It holds either one scenario (top-level
        keys are Scenario fields) or several, each under its name.
    scenario_name: which named scenario of the file to read. None reads the whole file as one scenario,
        or its only named scenario if it holds just one.
    scenario_text: YAML applied on top (overrides), e.g. ``"{random_seed: 3}"``.

    Raises FileNotFoundError for a missing file (naming it), ScenarioError (a ValueError) for bad YAML,
    an unknown or mistyped field (naming the file and the field) or an unknown scenario name (listing
    the names the file has). Semantic checks are in ``validate_scenario``.
    """
    scenario = Scenario()
    source = None
    if filename is not None:
        source = Path(filename)
        if not source.is_file():
            raise FileNotFoundError(f"scenario file {str(source)!r} does not exist")
        where = str(source)
        document = _parse(where, filename=str(source))
        if document is None:
            document = {}
        if not isinstance(document, dict):
            raise ScenarioError(f"{where}: the top level must be a mapping, not {type(document).__name__}")
        field_names = {f.name for f in dataclasses.fields(Scenario)}
        if scenario_name is not None:
            if any(key in field_names for key in document):
                raise ScenarioError(f"{where}: no scenario named {scenario_name!r}: the file is one scenario, not "
                                    "several named ones; leave out the scenario name")
            if scenario_name not in document:
                raise ScenarioError(f"{where}: no scenario named {scenario_name!r}; the file has "
                                    f"{_scenario_names(document)}")
            data = document[scenario_name]
            where = f"{where} [{scenario_name}]"
        elif not document or any(key in field_names for key in document):
            data = document
        elif len(document) == 1 and isinstance(next(iter(document.values())), dict):
            scenario_name, data = next(iter(document.items()))
            where = f"{where} [{scenario_name}]"
        else:
            raise ScenarioError(f"{where} holds several scenarios {_scenario_names(document)}; "
                                f"say which with scenario_name")
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ScenarioError(f"{where}: a scenario must be a mapping, not {type(data).__name__}")
        scenario = _merge(scenario, data, where)
    overrides = _parse("scenario_text", data=scenario_text or "{}")
    if overrides is None:
        overrides = {}
    if not isinstance(overrides, dict):
        raise ScenarioError(f"scenario_text: must be a mapping, not {type(overrides).__name__}")
    if overrides:
        scenario = _merge(scenario, overrides, "scenario_text")
    scenario.source_file = str(source.resolve()) if source is not None else None
    return scenario


# ---------------------------------------------------------------------------------------------------
# Paths


def resolve_path(scenario: Scenario, relative, field: str = "path") -> Path:
    """The file a path written in ``scenario`` refers to.

    An absolute path is used as it is. A relative one is looked for, in order: beside the scenario file
    (``scenario.source_file``); in the shipped files, where a leading ``models/`` or ``diagrams/``
    names ``models_dir()`` / ``diagrams_dir()`` (the repository root in a checkout, the installed data
    in a wheel); then inside ``models_dir()`` and ``diagrams_dir()`` themselves (``objects/mug/mug.yaml``).
    ``field`` names the scenario field in the error (e.g. ``objects[0].description``).

    Raises ValueError for an empty path and FileNotFoundError naming the field, the path and the places
    looked in when there is no such file.
    """
    text = str(relative)
    if not text:
        raise ValueError(f"scenario field '{field}': no path given")
    path = Path(text)
    if path.is_absolute():
        if path.exists():
            return path
        raise FileNotFoundError(f"scenario field '{field}': {text!r} does not exist")
    candidates = []
    if scenario.source_file:
        candidates.append(Path(scenario.source_file).parent / path)
    parts = path.parts
    if parts[0] == "models" and len(parts) > 1:
        candidates.append(models_dir().joinpath(*parts[1:]))
    elif parts[0] == "diagrams" and len(parts) > 1:
        candidates.append(diagrams_dir().joinpath(*parts[1:]))
    candidates += [models_dir() / path, diagrams_dir() / path]
    for candidate in candidates:
        if candidate.exists():
            return candidate
    looked = ", ".join(str(c) for c in dict.fromkeys(candidates))
    raise FileNotFoundError(f"scenario field '{field}': {text!r} not found (looked for {looked})")


# ---------------------------------------------------------------------------------------------------
# Semantic checks


def check_fixed_pose(transform: Transform, field: str) -> None:
    """ValueError naming ``field`` unless ``transform`` is a fixed pose. Call it before
    ``GetDeterministicValue()``, which on a random Transform aborts the process instead of raising."""
    if not transform.IsDeterministic():
        raise ValueError(f"scenario field '{field}': must be a fixed pose, not a random one")


def check_unique_names(names: List[str], field: str) -> None:
    """ValueError naming ``field[i].name`` for an empty or repeated name."""
    seen = set()
    for i, name in enumerate(names):
        if not name:
            raise ValueError(f"scenario field '{field}[{i}].name': is empty")
        if name in seen:
            raise ValueError(f"scenario field '{field}[{i}].name': {name!r} is used twice")
        seen.add(name)


def validate_scenario(scenario: Scenario, check_files: bool = True) -> Scenario:
    """Checks what the YAML types cannot: known task and backbone names, at least one robot and one
    object, unique names, the task's parameters, a non-negative seed, positive duration, camera rates,
    focal lengths and clipping ranges, estimator period, probabilities in [0, 1], and (``check_files``)
    that every file the scenario names exists. Returns the scenario; raises
    ValueError naming the field (FileNotFoundError for a missing file)."""
    s = scenario
    if s.task.name not in KNOWN_TASKS:
        raise ValueError(f"scenario field 'task.name': {s.task.name!r} is unknown; known tasks: "
                         f"{', '.join(KNOWN_TASKS)}")
    if s.task.grasp != "auto":
        check_families([s.task.grasp])
    task_parameters(s.task)   # unknown names, non-numbers, durations <= 0
    from vitadrake.backbones.registry import backbone_names  # noqa: PLC0415 (registrations made after import count)

    if s.backbone.name not in backbone_names():
        raise ValueError(f"scenario field 'backbone.name': {s.backbone.name!r} is unknown; known backbones: "
                         f"{', '.join(backbone_names())} (add your own with "
                         "vitadrake.backbones.registry.register_backbone)")
    if not s.robots:
        raise ValueError("scenario field 'robots': the scenario has no robots; it needs at least one")
    if not s.objects:
        raise ValueError("scenario field 'objects': the scenario has no objects; it needs at least one")
    if s.random_seed < 0:
        raise ValueError(f"scenario field 'random_seed': must be a non-negative integer, got {s.random_seed}")
    if not (s.duration_s > 0 and np.isfinite(s.duration_s)):
        raise ValueError(f"scenario field 'duration_s': must be a positive number of seconds, got {s.duration_s}")
    if not s.plant_config.time_step >= 0:
        raise ValueError(f"scenario field 'plant_config.time_step': must be >= 0, got "
                         f"{s.plant_config.time_step}")
    if not s.estimator.period_s > 0:
        raise ValueError(f"scenario field 'estimator.period_s': must be positive, got {s.estimator.period_s}")
    for name in ("contact_threshold_m", "penetration_threshold", "kinematic_threshold_m"):
        if not getattr(s.estimator.feasibility, name) > 0:
            raise ValueError(f"scenario field 'estimator.feasibility.{name}': must be positive, got "
                             f"{getattr(s.estimator.feasibility, name)}")
    s.estimator.validate_tactile_period()
    s.estimator.tactile.validate()
    try:
        s.estimator.refiner.validate()
    except ValueError as error:
        raise ValueError(f"scenario field 'estimator.refiner': {error}") from error

    check_unique_names([r.name for r in s.robots], "robots")
    for i, robot in enumerate(s.robots):
        if not robot.hand:
            raise ValueError(f"scenario field 'robots[{i}].hand': every robot needs a hand descriptor")
        check_fixed_pose(robot.X_WB, f"robots[{i}].X_WB")
        check_fixed_pose(robot.X_FH, f"robots[{i}].X_FH")
        if check_files:
            if robot.arm:
                resolve_path(s, robot.arm, f"robots[{i}].arm")
            resolve_path(s, robot.hand, f"robots[{i}].hand")

    check_unique_names([o.name for o in s.objects], "objects")
    for i, obj in enumerate(s.objects):
        field = f"objects[{i}]"
        if bool(obj.description) == bool(obj.mesh):
            raise ValueError(f"scenario field '{field}': give exactly one of 'description' and 'mesh'")
        if obj.mesh and Path(obj.mesh).suffix.lower() not in MESH_SUFFIXES:
            raise ValueError(f"scenario field '{field}.mesh': {obj.mesh!r} is not one of {MESH_SUFFIXES}")
        if not (obj.mesh_scale > 0 and np.isfinite(obj.mesh_scale)):
            raise ValueError(f"scenario field '{field}.mesh_scale': must be a positive number, got {obj.mesh_scale}")
        if obj.mass is not None and not obj.mass > 0:
            raise ValueError(f"scenario field '{field}.mass': must be positive, got {obj.mass}")
        if check_files:
            if obj.description:
                resolve_path(s, obj.description, f"{field}.description")
            else:
                resolve_path(s, obj.mesh, f"{field}.mesh")

    check_unique_names([c.name for c in s.cameras], "cameras")
    for i, camera in enumerate(s.cameras):
        if not camera.fps > 0:
            raise ValueError(f"scenario field 'cameras[{i}].fps': the camera rate must be positive, got "
                             f"{camera.fps} Hz")
        if camera.width <= 0 or camera.height <= 0:
            raise ValueError(f"scenario field 'cameras[{i}]': width and height must be positive, got "
                             f"{camera.width} x {camera.height}")
        # What Drake's CameraConfig checks only when the cameras are built, named here by field.
        focal = (camera.focal_x(), camera.focal_y())
        if not all(np.isfinite(f) and f > 0 for f in focal):
            raise ValueError(f"scenario field 'cameras[{i}].focal': the focal lengths must be positive and finite, "
                             f"got {focal[0]} x {focal[1]} px")
        for near, far in (("clipping_near", "clipping_far"), ("z_near", "z_far")):
            lo, hi = getattr(camera, near), getattr(camera, far)
            if not (0 < lo < hi and np.isfinite(hi)):
                raise ValueError(f"scenario field 'cameras[{i}].{near}', '{far}': need 0 < {near} < {far} "
                                 f"(finite, m), got {lo} and {hi}")

    depth, taxels = s.noise.depth, s.noise.taxels
    if not 0.0 <= depth.dropout_fraction <= 1.0:
        raise ValueError(f"scenario field 'noise.depth.dropout_fraction': a fraction in [0, 1], got "
                         f"{depth.dropout_fraction}")
    for name in ("base_sigma_m", "quadratic_sigma_per_m", "quantum_m"):
        if not getattr(depth, name) >= 0:
            raise ValueError(f"scenario field 'noise.depth.{name}': must be >= 0, got {getattr(depth, name)}")
    if not depth.edge_jump_m > 0:
        raise ValueError(f"scenario field 'noise.depth.edge_jump_m': must be positive (.inf keeps edges), "
                         f"got {depth.edge_jump_m}")
    if taxels.model not in ("force", "penetration"):
        raise ValueError(f"scenario field 'noise.taxels.model': {taxels.model!r} is not 'force' or 'penetration'")
    for name in ("spread_m", "reach_m"):
        if not getattr(taxels, name) > 0:
            raise ValueError(f"scenario field 'noise.taxels.{name}': must be positive, got {getattr(taxels, name)}")
    for name in ("noise_counts", "pad_compliance_m"):
        if not getattr(taxels, name) >= 0:
            raise ValueError(f"scenario field 'noise.taxels.{name}': must be >= 0, got {getattr(taxels, name)}")
    if not taxels.skin_stiffness_n_per_m > 0:
        raise ValueError(f"scenario field 'noise.taxels.skin_stiffness_n_per_m': must be positive, got "
                         f"{taxels.skin_stiffness_n_per_m}")
    return scenario


def check_object_size(extents, field: str, name: str, grasped: bool = True) -> None:
    """ValueError naming ``field`` when an object of bounding-box ``extents`` (m, its three sides)
    cannot be simulated: non-finite, too big or too small for the hand (``GRASPABLE_SIZE_M``, only when
    ``grasped``), or so large that its object model's grids cannot be baked
    (``signed_distance.MAX_GRID_NODES`` at the default spacings)."""
    from vitadrake.geometry.signed_distance import check_grid_size

    extents = np.asarray(extents, dtype=float)
    in_m = extents.max() >= 1.0 if np.all(np.isfinite(extents)) else True
    size = " x ".join(f"{e:.4g}" if in_m else f"{100 * e:.3g}" for e in extents) + (" m" if in_m else " cm")
    narrowest = f"{extents.min():.4g} m" if in_m else f"{100 * extents.min():.3g} cm"
    if not np.all(np.isfinite(extents)):
        raise ValueError(f"scenario field '{field}': {name!r} has non-finite extents ({size})")
    low, high = GRASPABLE_SIZE_M
    hint = "; is the mesh in millimetres (scale 0.001)?" if extents.min() > 10 * high else ""
    if grasped and extents.min() > high:
        raise ValueError(f"scenario field '{field}': {name!r} is {size}, too big for the hand: it holds objects "
                         f"with a side from {100 * low:.3g} to {100 * high:.3g} cm across, and the narrowest side "
                         f"here is {narrowest}{hint}")
    if grasped and extents.max() < low:
        raise ValueError(f"scenario field '{field}': {name!r} is {size}, too small for the hand: it holds objects "
                         f"at least {100 * low:.3g} cm across somewhere; is the mesh in other units than metres?")
    try:
        check_grid_size(name, np.stack([np.zeros(3), extents]), 0.002, 0.03)   # ObjectModel's defaults
    except ValueError as error:
        raise ValueError(f"scenario field '{field}': {error}") from None


# How far above the table top ``with_object`` and ``vitadrake evaluate``'s suite meshes put their lowest
# point: a tenth of a millimetre, so that they start touching nothing.
RESTING_HEIGHT_M = 0.0001
# Where ``with_object`` stands a mesh in a scenario without objects: where the shipped ones draw theirs.
DEFAULT_OBJECT_XY = (0.5, 0.2)


def at_height(X: Transform, z: float) -> Transform:
    """A copy of ``X`` (fixed, or drawn: ``UniformVector`` / ``GaussianVector`` translation) whose
    translation's z is ``z`` whatever is drawn; its x, y and rotation are drawn as before."""
    import copy

    X = copy.deepcopy(X)
    translation = X.translation
    if isinstance(translation, (list, tuple, np.ndarray)):
        translation = np.array(translation, dtype=float)
        translation[2] = z
    elif hasattr(translation, "min") and hasattr(translation, "max"):   # UniformVector
        lo, hi = np.array(translation.min, dtype=float), np.array(translation.max, dtype=float)
        lo[2] = hi[2] = z
        translation.min, translation.max = lo, hi
    elif hasattr(translation, "mean") and hasattr(translation, "stddev"):   # GaussianVector
        mean = np.array(translation.mean, dtype=float)
        mean[2] = z
        translation.mean = mean
    else:
        raise ValueError(f"scenario field 'objects[0].X_WO_initial.translation': expected a vector or a "
                         f"UniformVector or GaussianVector, got {type(translation).__name__}")
    X.translation = translation
    return X


def mesh_on_its_centre_of_mass(mesh_path, mesh_scale: float = 1.0, mesh=None) -> tuple:
    """(path, scale, p_MO, height_m): ``mesh_path`` (``mesh_scale`` to metres) as a mesh in metres whose
    frame O is its centre of mass (of the solid, uniformly dense), where that lies in the file's own
    frame M (its axes, in metres), and O's height above the table when the mesh stands as its file has it
    (above its lowest vertex). A mesh already so is returned as it is; any other is written once, scaled
    and moved, to the cache (``cache_dir()/"suite_objects"``, by the file's content and the scale). Poses
    of the object are then poses of O: wherever a file puts its origin (a CAD export's corner, metres
    away), the object's pose, its position error and the task's checks are taken on the object itself;
    and a symmetric object's turns that its shape cannot tell keep O where it is (every symmetry of a
    solid keeps its centre of mass), so they do not count in its position error. The bounding box's
    centre, the frame before, is not kept by a five-pointed star prism's fifth of a turn: a tracker's
    turn of two points counted 7.1-7.2 mm of PE (1.7 mm at its centre of mass). ``mesh``: the file
    already loaded (``load_mesh(mesh_path, scale=mesh_scale)``), not to load it again."""
    import hashlib

    from vitadrake.geometry.mesh_io import file_sha256, load_mesh, write_obj_with_normals
    from vitadrake.paths import cache_dir

    path = Path(mesh_path)
    mesh = load_mesh(path, scale=mesh_scale) if mesh is None else mesh
    p_MO = np.asarray(mesh.center_mass, dtype=float)
    height = float(p_MO[2] - mesh.bounds[0][2])
    if mesh_scale == 1.0 and not np.any(np.abs(p_MO) > 1e-9):
        return path, 1.0, p_MO, height
    key = hashlib.sha256(f"centre of mass:{file_sha256(path)}:{mesh_scale!r}".encode()).hexdigest()[:16]
    target = cache_dir() / "suite_objects" / key / f"{path.stem}.obj"
    if not target.is_file():
        # Atomic for each writer: evaluation workers may write the same copy at once.
        write_obj_with_normals(mesh.copy().apply_translation(-p_MO), target)
    return target, 1.0, p_MO, height


def with_object(scenario: Scenario, mesh_path, mesh_scale: float = 1.0) -> Scenario:
    """``with_object_in_frame``'s scenario."""
    return with_object_in_frame(scenario, mesh_path, mesh_scale)[0]


def with_object_in_frame(scenario: Scenario, mesh_path, mesh_scale: float = 1.0) -> tuple:
    """``scenario`` with its first (tracked) object replaced by the mesh at ``mesh_path`` (OBJ or STL,
    ``mesh_scale`` to metres), drawn where the scenario draws its object, as ``vitadrake evaluate`` does a
    suite's mesh: its centre of mass at the drawn x, y (each ``random_seed`` its own, in the shipped
    scenarios), turned by the drawn rotation about it, its bottom on the table. Its frame is its centre of
    mass (``mesh_on_its_centre_of_mass``; the object's poses are of that frame). The
    task's grasp adapts to the new object's size. A scenario without objects gets the mesh at
    ``DEFAULT_OBJECT_XY``. Returns (the scenario, p_MO: where that frame lies in the file, in metres).
    Raises FileNotFoundError / ValueError naming ``--object`` or ``--object-scale`` (a size the hand
    cannot hold or whose grids cannot be baked: ``check_object_size``)."""
    import copy

    path = Path(mesh_path)
    if path.is_dir():
        raise ValueError(f"--object: {str(path)!r} is a folder; expected a mesh file ({', '.join(MESH_SUFFIXES)})")
    if not path.is_file():
        raise FileNotFoundError(f"--object: {str(path)!r} does not exist")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"--object: {str(path)!r} is not one of {MESH_SUFFIXES}")
    if not (np.isfinite(mesh_scale) and mesh_scale > 0):
        raise ValueError(f"--object-scale: must be a positive number, got {mesh_scale}")
    from vitadrake.geometry.mesh_io import check_one_part, check_watertight, load_mesh

    try:
        mesh = load_mesh(path, scale=mesh_scale)
        # Here, naming the user's file: later checks see the recentred copy in the cache.
        check_watertight(mesh, str(path))
        check_one_part(mesh, str(path))
    except ValueError as error:
        raise ValueError(f"--object: {error}") from None
    lo, hi = np.asarray(mesh.bounds)
    try:
        check_object_size(hi - lo, "objects[0]", path.name, grasped=scenario.task.name != "static")
    except ValueError as error:
        where = "--object-scale" if mesh_scale != 1.0 else "--object"
        raise ValueError(f"{where}: {str(error).split(': ', 1)[1]}") from None
    # Once the size is known to be sound.
    centred, scale, p_MO, height = mesh_on_its_centre_of_mass(path, mesh_scale, mesh)
    out = copy.deepcopy(scenario)
    out.source_file = scenario.source_file
    X = (out.objects[0].X_WO_initial if out.objects
         else Transform(translation=[DEFAULT_OBJECT_XY[0], DEFAULT_OBJECT_XY[1], 0.0]))
    config = ObjectConfig(name=path.stem or "object", mesh=str(Path(centred).resolve()), mesh_scale=float(scale),
                          X_WO_initial=at_height(X, height + RESTING_HEIGHT_M))
    if out.objects:
        out.objects[0] = config
    else:
        out.objects = [config]
    return out, p_MO


def drawn_object_poses(scenario: Scenario) -> list:
    """Each object's initial pose ``X_WO`` (RigidTransform) as the simulator draws it: one
    ``RandomGenerator(random_seed)`` sampled in object order (a fixed pose is its value). Every part of
    vitadrake that needs where an object starts uses this, so they agree."""
    from pydrake.common import RandomGenerator

    generator = RandomGenerator(scenario.random_seed)
    return [o.X_WO_initial.Sample(generator) for o in scenario.objects]

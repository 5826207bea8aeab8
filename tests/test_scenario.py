"""Scenario YAML: defaults, named scenarios, overrides, errors that name the field, path resolution."""

import dataclasses
import textwrap

import numpy as np
import pytest
from pydrake.common.yaml import yaml_dump_typed

from vitadrake.estimation.estimator import EstimatorParams
from vitadrake.estimation.feasibility import FeasibilityParams
from vitadrake.estimation.refinement import RefinerParams
from vitadrake.paths import models_dir
from vitadrake.scenario import (KNOWN_BACKBONES, KNOWN_TASKS, Scenario, ScenarioError, load_scenario,
                                resolve_path, validate_scenario)

TWO_SCENARIOS = """\
grasp_mug:
  random_seed: 1
  duration_s: 2.5
  task: {name: grasp, parameters: {close_time_s: 0.5}}
  objects:
    - name: mug
      description: models/objects/mug/mug.yaml
      X_WO_initial: {translation: [0.5, 0.0, 0.045], rotation: !Rpy {deg: [0, 0, 90]}}
  cameras:
    - {name: camera0, fps: 30, width: 320, height: 240, depth: true}
pick_box:
  task: {name: pick}
  backbone: {name: onnx, parameters: {model: net.onnx, score_threshold: 0.5}}
  robots:
    - {name: left, hand: models/hands/ability_hand_left.yaml, X_WB: {translation: [0, 0.5, 0]}}
    - {name: right, arm: ""}
  objects:
    - {name: box, mesh: box.obj, mesh_scale: 0.001, mass: 0.2}
"""


def dumped(value):
    # Drake's bound config classes (MultibodyPlantConfig, Transform, CameraConfig) have no __eq__:
    # compare what they dump to.
    return yaml_dump_typed(value)


def write(tmp_path, text, name="scenarios.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_defaults_round_trip_and_validate():
    s = load_scenario()
    assert dumped(s) == dumped(Scenario())
    assert s.plant_config.time_step == 0.001
    assert s.plant_config.discrete_contact_approximation == "sap"   # not Drake 1.51's "lagged"
    assert s.estimator == EstimatorParams()
    assert s.source_file is None
    validate_scenario(s)  # the default robot (UR5e + right Ability Hand) and mug are shipped
    # Dumping every field and reading it back gives the same scenario.
    again = load_scenario(scenario_text=dumped(s))
    assert dumped(again) == dumped(s)


def test_two_named_scenarios(tmp_path):
    path = write(tmp_path, TWO_SCENARIOS)
    a = load_scenario(path, "grasp_mug")
    assert (a.random_seed, a.duration_s, a.task.name) == (1, 2.5, "grasp")
    assert a.task.parameters == {"close_time_s": 0.5}
    assert a.cameras[0].name == "camera0" and a.cameras[0].fps == 30.0 and a.cameras[0].depth
    assert (a.cameras[0].width, a.cameras[0].height) == (320, 240)
    X = a.objects[0].X_WO_initial.GetDeterministicValue()
    np.testing.assert_allclose(X.translation(), [0.5, 0.0, 0.045])
    np.testing.assert_allclose(X.rotation().matrix() @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert [dumped(r) for r in a.robots] == [dumped(r) for r in Scenario().robots]   # not given: defaults
    assert a.source_file == str(path.resolve())

    b = load_scenario(path, "pick_box")
    assert b.task.name == "pick" and b.random_seed == 0
    assert b.backbone.name == "onnx"
    assert b.backbone.parameters == {"model": "net.onnx", "score_threshold": 0.5}
    assert [r.name for r in b.robots] == ["left", "right"] and b.robots[1].arm == ""
    assert b.robots[0].arm == "models/arms/ur5e.yaml"   # per-item defaults
    assert b.objects[0].mass == 0.2 and b.objects[0].mesh_scale == 0.001

    with pytest.raises(ScenarioError, match=r"no scenario named 'pick_mug'.*grasp_mug.*pick_box"):
        load_scenario(path, "pick_mug")
    with pytest.raises(ScenarioError, match=r"several scenarios.*grasp_mug.*pick_box"):
        load_scenario(path)


def test_single_scenario_files(tmp_path):
    flat = write(tmp_path, "random_seed: 4\ntask: {name: static}\n", "flat.yaml")
    assert load_scenario(flat).random_seed == 4
    named = write(tmp_path, "only:\n  random_seed: 5\n", "named.yaml")
    assert load_scenario(named).random_seed == 5
    assert load_scenario(named, "only").random_seed == 5
    empty = write(tmp_path, "", "empty.yaml")
    assert dumped(load_scenario(empty)) == dumped(Scenario())


def test_overrides_via_scenario_text(tmp_path):
    path = write(tmp_path, TWO_SCENARIOS)
    s = load_scenario(path, "grasp_mug", "{random_seed: 3, task: {parameters: {lift_height_m: 0.1}}}")
    assert s.random_seed == 3
    assert s.duration_s == 2.5                                                   # kept from the file
    assert s.task.name == "grasp"
    assert s.task.parameters == {"close_time_s": 0.5, "lift_height_m": 0.1}      # mappings merge
    s = load_scenario(path, "grasp_mug", "{cameras: []}")                         # lists replace
    assert s.cameras == []
    s = load_scenario(scenario_text="{plant_config: {time_step: 0.002}, meshcat: true}")
    assert s.plant_config.time_step == 0.002
    assert s.plant_config.discrete_contact_approximation == "sap"
    assert s.meshcat


def test_estimator_overrides_reach_the_nested_dataclasses():
    s = load_scenario(scenario_text="""
        estimator:
          period_s: 0.05
          refiner: {method: paper, adam_iterations: 20}
          feasibility: {contact_threshold_m: 0.02}
    """)
    assert isinstance(s.estimator.refiner, RefinerParams)
    assert isinstance(s.estimator.feasibility, FeasibilityParams)
    assert s.estimator.period_s == 0.05
    assert s.estimator.refiner.method == "paper" and s.estimator.refiner.adam_iterations == 20
    assert s.estimator.feasibility.contact_threshold_m == 0.02
    # The fields not given keep their defaults.
    assert s.estimator.feasibility.kinematic_threshold_m == FeasibilityParams().kinematic_threshold_m
    assert s.estimator.refiner.solver == RefinerParams().solver
    validate_scenario(s)
    with pytest.raises(ValueError, match=r"estimator.refiner.*'lbfgs'.*converged"):
        validate_scenario(load_scenario(scenario_text="{estimator: {refiner: {method: lbfgs}}}"))


@pytest.mark.parametrize("text, field", [
    ("{random_sed: 3}", "random_sed"),
    ("{estimator: {refiner: {methd: paper}}}", "estimator.refiner.methd"),
    ("{estimator: {feasibility: {contact_threshold: 0.1}}}", "estimator.feasibility.contact_threshold"),
    ("{plant_config: {time_stp: 0.002}}", "plant_config.time_stp"),
    ("{robots: [{name: a, X_WB: {translaton: [0, 0, 1]}}]}", "robots[0].X_WB.translaton"),
    ("{cameras: [{name: c, fsp: 30}]}", "cameras[0].fsp"),
    ("{noise: {depth: {base_m: 0.001}}}", "noise.depth.base_m"),
])
def test_typo_is_an_error_naming_the_field(text, field):
    with pytest.raises(ScenarioError) as info:
        load_scenario(scenario_text=text)
    message = str(info.value)
    assert f"field '{field}' is not a scenario field" in message and "Error" not in message, message
    # A misspelt top-level field is named with the one meant.
    if field == "random_sed":
        assert message.endswith("did you mean 'random_seed'?"), message


def test_a_value_that_does_not_parse_is_named_without_pythons_exception_name():
    with pytest.raises(ScenarioError) as info:
        load_scenario(scenario_text="{random_seed: abc}")
    assert str(info.value) == "scenario_text: field 'random_seed': invalid literal for int() with base 10: 'abc'"


@pytest.mark.parametrize("text, field", [
    ("{random_seed: 1.5}", "random_seed"),
    ("{duration_s: ten}", "duration_s"),       # Drake's own message names no field here
    ("{meshcat: 1}", "meshcat"),
    ("{objects: [{name: a}, {name: b, mass: heavy}]}", "objects[1].mass"),
    ("{task: {parameters: {lift_height_m: high}}}", "task.parameters.lift_height_m"),
    ("{estimator: {refiner: {num_starts: 2.5}}}", "estimator.refiner.num_starts"),
    ("{robots: 3}", "robots"),
    ("{cameras: [{fps: [30]}]}", "cameras[0].fps"),
])
def test_wrong_type_is_an_error_naming_the_field(text, field):
    with pytest.raises(ScenarioError) as info:
        load_scenario(scenario_text=text)
    assert f"field '{field}'" in str(info.value), str(info.value)


def test_file_errors_name_the_file(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_scenario(missing)
    bad = write(tmp_path, "a: [1, 2\n", "bad.yaml")
    with pytest.raises(ScenarioError, match=r"bad.yaml: not valid YAML"):
        load_scenario(bad)
    typo = write(tmp_path, "s:\n  task: {nmae: grasp}\n", "typo.yaml")
    with pytest.raises(ScenarioError, match=r"typo.yaml \[s\]: field 'task.nmae'"):
        load_scenario(typo, "s")
    with pytest.raises(ScenarioError, match=r"scenario_text: not valid YAML"):
        load_scenario(scenario_text="{a: : b}")


def test_unknown_task_and_backbone_list_the_known_ones():
    with pytest.raises(ValueError, match="task.name") as info:
        validate_scenario(load_scenario(scenario_text="{task: {name: juggle}}"))
    assert all(name in str(info.value) for name in KNOWN_TASKS)
    with pytest.raises(ValueError, match="backbone.name") as info:
        validate_scenario(load_scenario(scenario_text="{backbone: {name: foundationpose}}"))
    assert all(name in str(info.value) for name in KNOWN_BACKBONES)


@pytest.mark.parametrize("text, field", [
    ("{robots: []}", "robots"),
    ("{objects: []}", "objects"),
    ("{duration_s: 0}", "duration_s"),
    ("{duration_s: -1}", "duration_s"),
    ("{cameras: [{name: c0, fps: 0}]}", r"cameras\[0\].fps"),
    ("{cameras: [{name: c0}, {name: c0}]}", r"cameras\[1\].name"),
    ("{robots: [{name: a}, {name: a}]}", r"robots\[1\].name"),
    ("{objects: [{name: m, description: mug.yaml, mesh: mug.obj}]}", r"objects\[0\]"),
    ("{objects: [{name: m}]}", r"objects\[0\]"),
    ("{objects: [{name: m, mesh: mug.ply}]}", r"objects\[0\].mesh"),
    ("{objects: [{name: m, description: models/objects/mug/mug.yaml, mass: 0}]}", r"objects\[0\].mass"),
    ("{noise: {depth: {dropout_fraction: 1.5}}}", "noise.depth.dropout_fraction"),
    ("{noise: {taxels: {skin_stiffness_n_per_m: 0}}}", "noise.taxels.skin_stiffness_n_per_m"),
    ("{estimator: {period_s: 0}}", "estimator.period_s"),
    ("{robots: [{X_FH: {translation: !UniformVector {min: [0, 0, 0], max: [1, 1, 1]}}}]}",
     r"robots\[0\].X_FH"),
    ("{random_seed: -3}", "random_seed"),
    ("{cameras: [{name: c0, fps: 30, focal: {y: .nan}}]}", r"cameras\[0\].focal"),
    ("{cameras: [{name: c0, fps: 30, focal: {x: -5, y: 200}}]}", r"cameras\[0\].focal"),
    ("{cameras: [{name: c0, fps: 30, clipping_near: 2, clipping_far: 1}]}", r"cameras\[0\].clipping_near"),
    ("{cameras: [{name: c0, fps: 30, z_near: 0}]}", r"cameras\[0\].z_near"),
    ("{task: {name: pick, parameters: {lift_s: -1}}}", "task.parameters.lift_s"),
    ("{task: {name: pick, parameters: {carry_s: .nan}}}", "task.parameters.carry_s"),
    ("{task: {name: pick, parameters: {return_s: -0.5}}}", "task.parameters.return_s"),
    ("{task: {name: pick, parameters: {return_turn_deg: 180}}}", "task.parameters.return_turn_deg"),
    ("{task: {name: pick, parameters: {return_turn_deg: -270}}}", "task.parameters.return_turn_deg"),
    ("{task: {name: handover, parameters: {release_s: 0}}}", "task.parameters.release_s"),
    ("{task: {name: pick, parameters: {lift_height_m: -0.1}}}", "task.parameters.lift_height_m"),
    ("{task: {name: grasp, parameters: {lift_s: 1}}}", "task.parameters.lift_s"),   # not the grasp's
])
def test_semantic_checks_name_the_field(text, field):
    with pytest.raises(ValueError, match=f"'{field}'"):
        validate_scenario(load_scenario(scenario_text=text))


def test_path_resolution(tmp_path):
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "thing.obj").write_text("v 0 0 0\n")
    path = write(tmp_path, "objects: [{name: thing, mesh: meshes/thing.obj}]\n")
    s = load_scenario(path)
    # Relative to the scenario file's folder ...
    assert resolve_path(s, s.objects[0].mesh) == tmp_path / "meshes" / "thing.obj"
    # ... then to the shipped models, with or without the models/ prefix.
    mug = models_dir() / "objects" / "mug" / "mug.yaml"
    assert mug.is_file()
    assert resolve_path(s, "models/objects/mug/mug.yaml") == mug
    assert resolve_path(s, "objects/mug/mug.yaml") == mug
    assert resolve_path(Scenario(), "models/arms/ur5e.yaml") == models_dir() / "arms" / "ur5e.yaml"
    # A file beside the scenario wins over a shipped one of the same name.
    (tmp_path / "models" / "objects" / "mug").mkdir(parents=True)
    (tmp_path / "models" / "objects" / "mug" / "mug.yaml").write_text("name: local\n")
    assert resolve_path(s, "models/objects/mug/mug.yaml") == tmp_path / "models/objects/mug/mug.yaml"
    assert resolve_path(s, str(mug)) == mug                       # absolute: as it is
    validate_scenario(s)

    with pytest.raises(FileNotFoundError, match=r"'objects\[0\].mesh'.*'meshes/missing.obj'"):
        resolve_path(s, "meshes/missing.obj", "objects[0].mesh")
    broken = load_scenario(path, scenario_text="{robots: [{name: r, hand: hands/no_such_hand.yaml}]}")
    with pytest.raises(FileNotFoundError, match=r"'robots\[0\].hand'.*no_such_hand.yaml"):
        validate_scenario(broken)
    validate_scenario(broken, check_files=False)
    with pytest.raises(ValueError, match="no path"):
        resolve_path(s, "")


def test_every_field_is_documented():
    from vitadrake import scenario as module
    for cls in (module.Scenario, module.RobotConfig, module.ObjectConfig, module.TaskConfig,
                module.BackboneConfig, module.DepthNoiseConfig, module.TaxelNoiseConfig):
        for field in dataclasses.fields(cls):
            assert f"{field.name}:" in cls.__doc__, (cls.__name__, field.name)


def test_yaml_anchors_share_settings_between_scenarios(tmp_path):
    # Top-level keys starting with "_" are not scenarios (Drake's yaml_load drops them); they can hold
    # anchors that the scenarios merge in.
    path = write(tmp_path, """\
        _common: &common
          random_seed: 7
          task: {name: pick}
        a:
          <<: *common
          duration_s: 3
        b:
          <<: *common
        """)
    a = load_scenario(path, "a")
    assert (a.random_seed, a.task.name, a.duration_s) == (7, "pick", 3.0)
    with pytest.raises(ScenarioError, match=r"\['a', 'b'\]"):
        load_scenario(path)


def test_module_docstring_example_loads(tmp_path):
    from vitadrake import scenario as module
    example = module.__doc__.split("::\n\n", 1)[1].split("\n\n", 1)[0]
    s = load_scenario(write(tmp_path, example), "grasp_mug")
    validate_scenario(s)
    assert s.estimator.refiner.method == "paper" and s.cameras[0].depth


def test_backbone_parameters_numbers_and_strings():
    s = load_scenario(scenario_text="{backbone: {parameters: {model: net.onnx, a: 0.5, b: 3, c: 1e-3, d: x}}}")
    p = s.backbone
    assert p.parameters["model"] == "net.onnx" and p.parameters["a"] == 0.5 and p.parameters["b"] == 3.0
    assert p.parameters["c"] == "1e-3"            # PyYAML's YAML 1.1 reading; number() copes
    assert p.number("c") == 1e-3 and p.number("a") == 0.5 and p.number("missing", 2.0) == 2.0
    assert p.text("model") == "net.onnx" and p.text("missing", "m") == "m"
    with pytest.raises(ValueError, match=r"'backbone.parameters.d'.*number"):
        p.number("d")
    with pytest.raises(ValueError, match=r"'backbone.parameters.missing'"):
        p.number("missing")
    # true/false and integers as YAML writes them (a switch such as the DepthTracker's exclude_robot).
    s = load_scenario(scenario_text="{backbone: {name: depth_tracker, parameters: {exclude_robot: true, "
                                    "icp_iterations: 12, use_label_image: false}}}")
    assert s.backbone.parameters == {"exclude_robot": True, "icp_iterations": 12, "use_label_image": False}
    assert s.backbone.number("icp_iterations") == 12.0
    with pytest.raises(ValueError, match=r"'backbone.parameters.exclude_robot'.*expected a number, got True"):
        s.backbone.number("exclude_robot")


@pytest.mark.parametrize("config, module, params, own", [
    ("TaxelNoiseConfig", "vitadrake.sim.simulated_taxels", "SimulatedTaxelParams",
     {"model", "spread_m", "reach_m"}),
    ("TaxelNoiseConfig", "vitadrake.sim.contact_force_taxels", "ContactForceTaxelParams",
     {"model", "skin_stiffness_n_per_m", "pad_compliance_m"}),
    ("DepthNoiseConfig", "vitadrake.sim.depth_noise", "DepthNoiseParams", set()),
])
def test_noise_configs_match_the_simulated_sensors(config, module, params, own):
    # The noise sections carry the simulated sensors' parameters under the same names and defaults
    # (all but seed and period_s, which the station derives), so the station can pass them on 1:1. The
    # taxel section serves two reading models: each model's fields, plus the choice between them.
    from vitadrake import scenario as scenario_module
    params = getattr(pytest.importorskip(module), params)()
    ours = getattr(scenario_module, config)()
    for field in dataclasses.fields(ours):
        if field.name not in own:
            assert getattr(params, field.name) == getattr(ours, field.name), field.name
    assert {f.name for f in dataclasses.fields(params)} - {f.name for f in dataclasses.fields(ours)} \
        == {"seed", "period_s"}
    assert own == {f.name for f in dataclasses.fields(ours)} - {f.name for f in dataclasses.fields(params)}

"""Bad input gets an error naming the input and what was expected."""

import numpy as np
import pytest
from pydrake.math import RigidTransform

from vitadrake.estimation.feasibility import check_feasibility
from vitadrake.estimation.refinement import refine_pose
from vitadrake.geometry.descriptions import HandDescription, load_hand_description, load_object_description
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.robot_model import RobotModel, RobotSpec
from vitadrake.geometry.taxel_layout import TaxelLayout, TaxelSpec, load_taxel_layout, save_taxel_layout

NAN_POSE = RigidTransform()
NAN_POSE.set_translation([np.nan, 0.0, 0.0])


def test_nan_pose_is_named(box_model):
    with pytest.raises(ValueError, match=r"X_WO.*non-finite"):
        check_feasibility(box_model, NAN_POSE, np.zeros((0, 3)), [], np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"X_WO \(visual pose\).*non-finite"):
        refine_pose(box_model, NAN_POSE, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))


def test_wrong_point_arrays_are_named(box_model):
    with pytest.raises(ValueError, match=r"p_WS .*N x 3.*\(4,\)"):
        refine_pose(box_model, RigidTransform(), np.zeros(4), np.zeros(4), np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"n_WS .*one normal per taxel"):
        refine_pose(box_model, RigidTransform(), np.zeros((2, 3)), np.zeros((1, 3)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match=r"p_WR .*finite"):
        refine_pose(box_model, RigidTransform(), np.zeros((0, 3)), np.zeros((0, 3)), np.full((2, 3), np.inf))
    with pytest.raises(ValueError, match=r"active_indices.*one index per active taxel"):
        check_feasibility(box_model, RigidTransform(), np.zeros((2, 3)), [0], np.zeros((0, 3)))


def test_missing_files_are_named(tmp_path):
    for loader in (load_hand_description, load_object_description, load_taxel_layout):
        with pytest.raises(FileNotFoundError, match="nowhere.yaml"):
            loader(tmp_path / "nowhere.yaml")
    with pytest.raises(FileNotFoundError, match="nowhere.obj"):
        ObjectModel.from_mesh(tmp_path / "nowhere.obj")


def test_empty_or_mistyped_layouts_are_named(tmp_path):
    path = tmp_path / "empty.yaml"
    path.write_text("sensor: x\ntaxels: []\n")
    with pytest.raises(ValueError, match=r"empty.yaml.*'taxels' is empty"):
        load_taxel_layout(path)
    path.write_text("sensor: x\ntaxels:\n- {name: a, frame: f, normall: [0, 0, 1]}\n")
    with pytest.raises(RuntimeError, match="normall"):
        load_taxel_layout(path)
    path.write_text("taxels:\n- {name: a, frame: f, normal: [0, 0, 2]}\n")
    with pytest.raises(ValueError, match=r"taxel 'a' 'normal' must be a unit 3-vector"):
        load_taxel_layout(path)


def test_unknown_taxel_frame_is_named(tmp_path):
    urdf = tmp_path / "hand.urdf"
    urdf.write_text('<?xml version="1.0"?><robot name="pad"><link name="base">'
                    '<collision><geometry><box size="0.02 0.02 0.02"/></geometry></collision></link></robot>')
    layout = tmp_path / "taxels.yaml"
    save_taxel_layout(TaxelLayout(sensor="x", taxels=[TaxelSpec(name="t0", frame="fingertip")]), layout)
    hand = HandDescription(name="pad", model="hand.urdf", taxels="taxels.yaml", base_frame="base",
                           source_dir=str(tmp_path))
    with pytest.raises(ValueError, match=r"taxel 't0' of hand 'pad': frame 'fingertip' is not in the hand model"):
        RobotModel([RobotSpec(hand=hand)])
    with pytest.raises(FileNotFoundError, match="missing.urdf"):
        RobotModel([RobotSpec(hand=HandDescription(name="pad", model="missing.urdf", taxels="taxels.yaml",
                                                   source_dir=str(tmp_path)))])


# --- hard input: sizes, grids, empty lists (issue 12) -----------------------------------------------


def test_a_grid_too_large_to_allocate_is_refused_naming_the_mesh(tmp_path):
    """A mesh in millimetres read as metres (a 150 m mug) would have made numpy ask for hundreds of TiB."""
    import trimesh

    from vitadrake.geometry.signed_distance import MAX_GRID_NODES, SignedDistanceGrid

    path = tmp_path / "huge.stl"
    trimesh.creation.box(extents=(150.0, 80.0, 95.0)).export(path)
    with pytest.raises(ValueError, match=r"huge\.stl.*150 x 80 x 95 m.*2 mm spacing.*MAX_GRID_NODES") as info:
        ObjectModel.from_mesh(path, progress=False)
    assert f"{MAX_GRID_NODES:.3g}" in str(info.value)
    with pytest.raises(ValueError, match="MAX_GRID_NODES"):
        SignedDistanceGrid.bake(path, np.array([[0, 0, 0], [150.0, 80.0, 95.0]]), progress=False)


@pytest.mark.parametrize("extents, grasped, match", [
    ((0.2, 0.3, 0.25), True, r"objects\[0\]\.mesh.*too big for the hand.*1 to 15 cm.*narrowest side here is 20 cm"),
    ((120.0, 80.0, 95.0), True, r"too big for the hand.*millimetres"),
    ((0.005, 0.004, 0.008), True, r"too small for the hand.*at least 1 cm"),
    ((120.0, 80.0, 95.0), False, r"objects\[0\]\.mesh.*MAX_GRID_NODES"),
    ((np.nan, 0.05, 0.05), True, r"non-finite"),
])
def test_object_sizes_the_hand_or_the_grids_cannot_take_are_named(extents, grasped, match):
    from vitadrake.scenario import check_object_size

    with pytest.raises(ValueError, match=match):
        check_object_size(extents, "objects[0].mesh", "thing.obj", grasped=grasped)
    check_object_size((0.04, 0.11, 0.015), "objects[0].mesh", "washer.obj")   # a washer is not refused
    check_object_size((0.3, 0.3, 0.3), "objects[0].mesh", "big.obj", grasped=False)   # nor a big object no hand takes


def _simulate(capsys, *args):
    from vitadrake.cli import main
    from vitadrake.paths import diagrams_dir

    code = main(["simulate", "--scenario", str(diagrams_dir() / "sim_grasp.yaml"), "--quiet", *args])
    return code, capsys.readouterr().err


def test_the_two_tracebacks_of_issue_12_are_one_line_errors(tmp_path, capsys):
    from vitadrake.paths import models_dir

    code, err = _simulate(capsys, "--scenario-text", "{objects: []}", "--output", str(tmp_path))
    assert code == 2 and "'objects'" in err and "at least one" in err and "Traceback" not in err
    mug = str(models_dir() / "objects" / "mug" / "mug.obj")
    code, err = _simulate(capsys, "--object", mug, "--object-scale", "1000", "--output", str(tmp_path))
    assert code == 2 and err.strip().splitlines()[-1].startswith("vitadrake simulate: --object-scale: 'mug.obj' is 119.5 x 80 x 95 m")
    assert "too big for the hand" in err and "Traceback" not in err
    assert not list(tmp_path.iterdir())   # refused before anything was written


@pytest.mark.parametrize("flaw", ["one face turned", "every face turned"])
def test_simulate_object_wound_the_wrong_way_names_the_users_file(tmp_path, capsys, flaw):
    # One face turned was refused naming the converted copy in the cache ('.../cache/obj/flip-<hash>.obj').
    import trimesh

    box = trimesh.creation.box(extents=(0.05, 0.05, 0.06))
    faces = box.faces[:, ::-1] if flaw == "every face turned" else np.vstack([box.faces[:1, ::-1], box.faces[1:]])
    path = tmp_path / "flip.obj"
    trimesh.Trimesh(box.vertices, faces, process=False).export(path)
    code, err = _simulate(capsys, "--object", str(path), "--output", str(tmp_path / "run"))
    said = "has inconsistent face winding" if flaw == "one face turned" else "has its triangles facing inwards"
    assert code == 2, err
    assert err.strip().splitlines()[-1].startswith(f"vitadrake simulate: --object: mesh '{path}' {said}"), err
    assert not (tmp_path / "run").exists()


def _two_parts(path, gap_m):
    import trimesh

    a = trimesh.creation.box(extents=(0.03, 0.03, 0.05))
    b = a.copy()
    b.apply_translation((0.03 + gap_m, 0.0, 0.0))
    trimesh.util.concatenate([a, b]).export(path)
    return path


def test_a_mesh_of_two_parts_apart_is_refused_at_each_door_naming_the_users_file(tmp_path, capsys):
    # Two boxes 2 cm apart in one file were simulated as one rigid body, held together across the gap.
    from vitadrake.eval.evaluate import suite_object

    path = _two_parts(tmp_path / "two.obj", 0.02)
    said = f"mesh '{path}' holds 2 separate parts that do not touch (30x30x50 mm, 30x30x50 mm); expected one object"
    code, err = _simulate(capsys, "--object", str(path), "--output", str(tmp_path / "run"))
    assert code == 2 and err.strip().splitlines()[-1].startswith(f"vitadrake simulate: --object: {said}"), err
    assert not (tmp_path / "run").exists()
    code, err = _simulate(capsys, "--scenario-text", f"{{objects: [{{name: two, mesh: '{path}'}}]}}",
                          "--output", str(tmp_path / "run"))
    assert code == 2 and f"scenario field 'objects[0].mesh': {said}" in err, err
    with pytest.raises(ValueError, match=r"groups\[0\]\.objects\[1\]: mesh '.*two\.obj' holds 2 separate parts"):
        suite_object(str(path), "groups[0].objects[1]")


def test_parts_that_touch_overlap_or_cross_are_one_object(tmp_path):
    import trimesh

    from vitadrake.geometry.mesh_io import check_one_part, separate_parts

    check_one_part(trimesh.load(_two_parts(tmp_path / "touching.obj", 0.0005), force="mesh"), "touching")
    check_one_part(trimesh.load(_two_parts(tmp_path / "overlapping.obj", -0.01), force="mesh"), "overlapping")
    # Two bars crossing: no vertex of one lies inside the other.
    cross = trimesh.util.concatenate([trimesh.creation.box(extents=(0.08, 0.01, 0.01)),
                                      trimesh.creation.box(extents=(0.01, 0.08, 0.01))])
    assert len(cross.split(only_watertight=False)) == 2 and len(separate_parts(cross)) == 1
    assert len(separate_parts(trimesh.load(_two_parts(tmp_path / "apart.obj", 0.002), force="mesh"))) == 2


@pytest.mark.parametrize("args, match", [
    (("--object-scale", "nan"), r"--object-scale: must be a positive number, got nan"),
    (("--object-scale", "inf"), r"--object-scale: must be a positive number, got inf"),
    (("--object-scale", "0.01"), r"--object-scale: 'mug.obj' is .* too small for the hand"),
    (("--scenario-text", "{duration_s: .inf}"), r"'duration_s': must be a positive number"),
    (("--scenario-text", "{duration_s: .nan}"), r"'duration_s': must be a positive number"),
    (("--scenario-text", "{objects: [{name: m, mesh: mug.obj, mesh_scale: .nan}]}"), r"'objects\[0\]\.mesh_scale'"),
    (("--scenario-text", "{robots: []}"), r"'robots'"),
    (("--scenario-text", "{cameras: [{name: c, fps: -30}]}"), r"'cameras\[0\]\.fps'"),
    (("--scenario-text", "{duration_s: soon}"), r"duration_s"),
    (("--scenario-text", "[1, 2]"), r"scenario_text: must be a mapping"),
    (("--scenario-text", "{objects: [{name: camera, description: models/objects/camera/camera.yaml, "
                         "X_WO_initial: {translation: [0.95, 0.95, 0.0379]}}]}"),
     r"'objects\[0\]\.X_WO_initial': out of reach: robot 'right'.*arm reaches at most 1\.15 m"),
    # these three were an "internal error", a silently failed task, and an internal error
    (("--scenario-text", "{cameras: [{name: c, fps: 30, focal: {y: .nan}}]}"), r"'cameras\[0\]\.focal'"),
    (("--scenario-text", "{task: {name: grasp, parameters: {close_s: -1}}}"),
     r"'task\.parameters\.close_s': a duration must be > 0 s, got -1\.0"),
    (("--scenario-text", "{random_seed: -3}"), r"'random_seed': must be a non-negative integer"),
    (("--scenario-text", "{task: {name: grasp, parameters: {close_s: fast}}}"), r"task\.parameters\.close_s"),
])
def test_malformed_simulate_input_is_one_line_naming_the_field(tmp_path, capsys, args, match):
    import re

    from vitadrake.paths import models_dir

    extra = ("--object", str(models_dir() / "objects" / "mug" / "mug.obj")) if args[0] == "--object-scale" else ()
    code, err = _simulate(capsys, *extra, *args, "--output", str(tmp_path / "out"))
    last = err.strip().splitlines()[-1]
    assert code == 2 and re.search(match, last), err
    assert "Traceback" not in err and not (tmp_path / "out").exists()


def test_object_option_on_a_scenario_without_objects_gives_it_one(tmp_path):
    """``--scenario-text '{objects: []}' --object mine.stl``: the mesh is the scenario's object (where the
    default scenario puts its mug), not an IndexError."""
    import trimesh

    from vitadrake.scenario import load_scenario, validate_scenario, with_object

    path = tmp_path / "mine.stl"
    trimesh.creation.box(extents=(0.05, 0.05, 0.08)).export(path)
    scenario = with_object(load_scenario(scenario_text="{objects: []}"), path)
    (obj,) = validate_scenario(scenario, check_files=False).objects
    assert obj.name == "mine" and obj.mesh == str(path.resolve())     # its frame its centre of mass already
    np.testing.assert_allclose(obj.X_WO_initial.GetDeterministicValue().translation(), [0.5, 0.2, 0.0401])

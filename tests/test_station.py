"""The simulated station end to end: the shipped task scenarios, their success checks, the estimator
against the depth tracker, and bad input rejected before anything is simulated.

The pick and static scenarios are run once per module; the tests read their metrics and trajectory.npz.
The grasp, handover and occluded-pick episodes are in test_station_tasks.py, a file of their own so that
the suite's two workers (pytest-xdist, one file each) share the long episodes.
"""

import json
import re

import numpy as np
import pytest
import trimesh
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraConfig

from conftest import assert_not_blank, coloured_share, run_shipped_scenario, screenshot_of
from vitadrake.eval.episode import MAX_PENETRATION_M, run_episode
from vitadrake.paths import diagrams_dir
from vitadrake.scenario import RESTING_HEIGHT_M, ObjectConfig, Scenario, drawn_object_poses, load_scenario, with_object
from vitadrake.station import build_station


@pytest.fixture(scope="module")
def pick(tmp_path_factory):
    return run_shipped_scenario("pick", tmp_path_factory)


@pytest.fixture(scope="module")
def static(tmp_path_factory):
    return run_shipped_scenario("static", tmp_path_factory)


def test_pick_lifts_and_carries_the_object_through_contact(pick):
    metrics, trajectory, _ = pick
    task = metrics["task_success"]
    assert task["success"], task
    assert task["checks"] == {"held": True, "lifted": True}
    assert task["lift_m"] >= 0.15
    # The ground-truth contacts are physical at every sampled step (every 5 ms).
    assert task["max_penetration_m"] < MAX_PENETRATION_M, task
    # The object really moved with the hand: up, then sideways.
    p = trajectory["X_true"][:, :3, 3]
    assert p[-1, 2] - p[0, 2] > 0.15
    assert np.linalg.norm(p[-1, :2] - p[0, :2]) > 0.1


def test_pick_taxels_feel_the_object_while_it_is_held(pick):
    _, trajectory, _ = pick
    t, active = trajectory["time"], trajectory["active_taxels"]
    assert np.all(active[t < 2.0] == 0)                 # approaching: nothing touches the fingertips
    held = (t > 5.0) & (t < 7.9)                        # lifted and carried
    assert np.mean(active[held] >= 3) > 0.9, active[held]


def test_pick_refined_pose_is_no_worse_than_the_depth_tracker(pick):
    """No harm (issue 11): the refiner checks every frame and repairs only where the touch says the
    visual pose is wrong. On this pick the DepthTracker's pose, a frame behind the carried object, is
    carried to its frame by the palm (visual_latency.py) and then needs no repair: the output is better
    than the tracker's (measured: PE 1.57 -> 0.32 mm, ADD AUC 97.82 -> 99.01; before the carry a frame
    or two were repaired and the output was within 0.3 of the tracker)."""
    metrics, trajectory, _ = pick
    assert metrics["backbone"] == "depth_tracker" and not metrics["backbone_synthetic"]
    assert metrics["visual_carried_frames"] > 60, metrics["visual_carried_frames"]
    assert metrics["refined"]["add_s_auc"] >= metrics["visual"]["add_s_auc"] - 0.3
    assert metrics["refined"]["add_auc"] >= metrics["visual"]["add_auc"] - 0.3
    assert metrics["refined"]["pe_mean_m"] < 0.5 * metrics["visual"]["pe_mean_m"], (metrics["refined"], metrics["visual"])
    assert metrics["frames"] == len(trajectory["time"]) == 239


def test_static_control_refinement_changes_nothing(static):
    metrics, trajectory, _ = static
    assert metrics["task_success"]["success"] and metrics["task_success"]["checks"] == {"object_still": True}
    assert np.all(trajectory["active_taxels"] == 0)
    assert metrics["refined_frames"] == 0
    np.testing.assert_array_equal(trajectory["X_refined"], trajectory["X_visual"])
    # The depth tracker tracks well when it can see the object.
    assert metrics["visual"]["add_s_auc"] >= 90.0
    assert metrics["refined"] == metrics["visual"]


def test_metrics_json_has_the_documented_keys(static):
    metrics, _, out = static
    written = json.loads((out / "metrics.json").read_text())
    assert written == json.loads(json.dumps(metrics))
    for side in ("visual", "refined"):
        assert set(written[side]) >= {"add_s_auc", "add_auc", "pe_mean_m"}
    assert {"backbone", "frames", "task_success", "timing_ms"} <= set(written)
    assert set(written["timing_ms"]) >= {"tactile", "feasibility", "refinement"}


def test_simulate_command_writes_its_files_and_the_recording_renders(tmp_path):
    from vitadrake.cli import main

    out = tmp_path / "run"
    assert main(["simulate", "--scenario", str(diagrams_dir() / "sim_static.yaml"), "--scenario-text",
                 "{duration_s: 1.0}", "--output", str(out), "--quiet"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["frames"] == 29 and metrics["backbone"] == "depth_tracker"
    trajectory = np.load(out / "trajectory.npz")
    assert trajectory["X_true"].shape == (29, 4, 4) and trajectory["feasible"].dtype == bool
    html = (out / "recording.html").read_text()
    assert "meshcat" in html.lower() and len(html) > 10_000
    # The recording opens framed on the workspace: at 800 x 600 the object (its orange body, the estimate
    # drawn over it, the pose-source marker beside it) covers a visible share, not a few pixels of a floor.
    pixels = screenshot_of(out / "recording.html", tmp_path, size=(800, 600))
    assert_not_blank(pixels)
    assert coloured_share(pixels) > 0.03, coloured_share(pixels)


def test_simulate_quiet_bakes_a_new_mesh_without_printing_its_progress(tmp_path, capfd):
    # `--quiet` promises no progress bar; the bake of a new object's signed-distance grid printed its own.
    # The box's size is drawn for this run, so no cache holds its grid and it is baked here.
    from vitadrake.cli import main
    from vitadrake.geometry.mesh_io import write_obj_with_normals
    from vitadrake.paths import cache_dir

    size = 0.04 + 0.01 * np.random.default_rng().random()
    write_obj_with_normals(trimesh.creation.box(extents=(size, 0.04, 0.06)), tmp_path / "quiet_box.obj")
    baked_before = set((cache_dir() / "sdf").glob("*.npz"))
    capfd.readouterr()
    assert main(["simulate", "--scenario", str(diagrams_dir() / "sim_static.yaml"), "--object",
                 str(tmp_path / "quiet_box.obj"), "--scenario-text", "{duration_s: 0.2}",
                 "--output", str(tmp_path / "run"), "--quiet"]) == 0
    assert set((cache_dir() / "sdf").glob("*.npz")) - baked_before, "the new mesh's grid was not baked"
    err = capfd.readouterr().err
    assert "baking" not in err, err


# --- the grasp adapts to the object ------------------------------------------------------------------


def _box_stl(path, extents):
    trimesh.creation.box(extents=extents).export(path)
    return path


def test_any_mesh_replaces_the_object_and_the_grasp_adapts_to_its_size(tmp_path):
    base = load_scenario(diagrams_dir() / "sim_grasp.yaml")
    heights = {}
    for name, extents in (("short", (0.05, 0.05, 0.075)), ("tall", (0.05, 0.05, 0.105))):
        scenario = with_object(base, _box_stl(tmp_path / f"{name}.stl", extents))
        obj = scenario.objects[0]
        # Its frame is its centre of mass, as the file has it already.
        assert obj.name == name and obj.mesh.endswith(f"{name}.stl")
        X = drawn_object_poses(scenario)[0]
        assert X.translation()[2] == pytest.approx(extents[2] / 2 + RESTING_HEIGHT_M)     # standing on the table
        station = build_station(scenario)
        grasp = station.plan.waypoints[2]                                # the hand at the grasp
        heights[name] = grasp.X_WH["right"].translation()[2]
        assert station.plan.grasp.family == "top_pinch"
    # The palm comes down onto the object's top: 3 cm taller, 3 cm higher.
    assert heights["tall"] - heights["short"] == pytest.approx(0.03, abs=1e-4)


def test_object_scale_turns_a_millimetre_mesh_into_metres(tmp_path):
    scenario = with_object(load_scenario(diagrams_dir() / "sim_grasp.yaml"),
                           _box_stl(tmp_path / "mm.stl", (50.0, 50.0, 70.0)), mesh_scale=0.001)
    obj = scenario.objects[0]
    assert obj.mesh_scale == 1.0
    assert trimesh.load(obj.mesh).bounds == pytest.approx(np.array([[-0.025, -0.025, -0.035], [0.025, 0.025, 0.035]]))
    assert drawn_object_poses(scenario)[0].translation()[2] == pytest.approx(0.035 + RESTING_HEIGHT_M)


def test_an_object_option_mesh_stands_where_each_seed_draws_the_object(tmp_path):
    # `simulate --object` stood every mesh at (0.5, 0.2), unturned, whatever the seed: seeds 0 and 4 were
    # the same scene but for the depth noise, against the README's "each random_seed draws where the
    # object stands", and not the scene `vitadrake evaluate` draws for that mesh and seed.
    from vitadrake.eval.evaluate import with_mesh_object

    mesh = _box_stl(tmp_path / "prism.stl", (0.05, 0.04, 0.08))
    drawn = []
    for seed in (0, 4):
        base = load_scenario(diagrams_dir() / "sim_pick.yaml", scenario_text=f"{{random_seed: {seed}}}")
        X = drawn_object_poses(with_object(base, mesh))[0]
        X_evaluate = drawn_object_poses(with_mesh_object(base, "prism", mesh))[0]
        X_shipped = drawn_object_poses(base)[0]
        assert X.IsExactlyEqualTo(X_evaluate)
        # The shipped camera's place and turn, on the mesh's centre of mass.
        assert X.translation()[:2] == pytest.approx(X_shipped.translation()[:2])
        assert X.rotation().matrix() == pytest.approx(X_shipped.rotation().matrix(), abs=1e-12)
        drawn.append(X)
    assert np.linalg.norm(drawn[0].translation() - drawn[1].translation()) > 1e-3


def star_prism(points=5, outer=0.035, inner=0.015, height=0.03):
    """A star prism of ``points`` points, its file's origin at the centre of its foot."""
    angles = np.arange(2 * points) * np.pi / points + np.pi / 2
    radii = np.where(np.arange(2 * points) % 2 == 0, outer, inner)
    outline = np.column_stack([radii * np.cos(angles), radii * np.sin(angles)])
    n = len(outline)
    vertices = np.vstack([[0, 0, 0], [0, 0, height], np.column_stack([outline, np.zeros(n)]),
                          np.column_stack([outline, np.full(n, height)])])
    faces = []
    for i in range(n):
        j = (i + 1) % n
        faces += [[0, 2 + j, 2 + i], [1, 2 + n + i, 2 + n + j], [2 + i, 2 + j, 2 + n + j], [2 + i, 2 + n + j, 2 + n + i]]
    return trimesh.Trimesh(vertices, faces)


def test_a_five_pointed_stars_turn_it_cannot_show_keeps_its_frame(tmp_path):
    # The frame was the bounding box's centre, 3.3 mm off a five-pointed star's axis: the DepthTracker's
    # pose turned two points round (-144 degrees, which the shape cannot show) counted 6.1 mm of PE. Its
    # centre of mass is on the axis, where every turn the shape cannot show leaves it.
    star = star_prism()
    assert star.is_watertight and star.volume > 0
    star.export(tmp_path / "star.obj")
    scenario = with_object(load_scenario(diagrams_dir() / "sim_pick.yaml"), tmp_path / "star.obj")
    recentred = trimesh.load(scenario.objects[0].mesh, force="mesh")
    assert np.linalg.norm(recentred.bounds.mean(axis=0)[:2]) > 0.003          # the box's centre is off the axis
    turned = recentred.vertices @ RotationMatrix.MakeZRotation(np.radians(-144)).matrix().T
    # The turned star is the star, about its frame: every turned vertex is one of its vertices.
    gaps = np.min(np.linalg.norm(turned[:, None] - recentred.vertices[None], axis=2), axis=1)
    assert gaps.max() < 1e-6, gaps.max()     # the OBJ file's digits
    # Standing on its foot, where the scenario draws its object.
    X = drawn_object_poses(scenario)[0]
    assert X.translation()[2] == pytest.approx(-recentred.bounds[0, 2] + RESTING_HEIGHT_M)


def test_a_mesh_whose_origin_is_metres_away_is_picked_and_judged_on_itself(tmp_path):
    # A hexagonal prism whose file puts it 10 m from its origin. Its pick was reported failed ("it rose
    # -9.5 cm ... it fell off the table", PE 12 m) while the body itself was lifted and carried: a turn of
    # a fraction of a degree moves an origin 10 m away by centimetres. Its poses are now of its centre of mass.
    prism = trimesh.creation.cylinder(radius=0.025, height=0.10, sections=6)
    prism.apply_translation([10.0, -7.0, 3.0])
    prism.export(tmp_path / "far.obj")
    scenario = with_object(load_scenario(diagrams_dir() / "sim_pick.yaml",
                                         scenario_text="{cameras: [], backbone: {name: synthetic}}"),
                           tmp_path / "far.obj")
    # Its frame is its centre of mass, which the prism's turns onto itself (turned over, or a sixth of a
    # turn about its axis) leave in place: a tracker's pose so turned is no position error (at its bottom
    # centre a turned-over prism counted its height, 99 mm).
    assert trimesh.load(scenario.objects[0].mesh).center_mass == pytest.approx(np.zeros(3), abs=1e-9)
    metrics = run_episode(scenario, None, progress=False, record=False)
    outcome = metrics["task_success"]
    assert outcome["success"], outcome["reason"]
    assert 0.15 <= outcome["lift_m"] < 0.25 and metrics["visual"]["pe_mean_m"] < 0.02


# --- bad input: a clear error before simulation ------------------------------------------------------


def _build(text):
    return build_station(load_scenario(diagrams_dir() / "sim_grasp.yaml", scenario_text=text))


CAMERA = ("{{cameras: [{{name: away, width: 320, height: 240, fps: 30.0, depth: true, label: true, z_near: 0.1, "
          "z_far: 3.0, X_PB: {{translation: [0.2, 0.6, 0.5], rotation: !Rpy {{deg: [{rpy}]}}}}}}]}}")


@pytest.mark.parametrize("text, error, match", [
    ("{task: {name: juggle}}", ValueError, r"task\.name.*juggle"),
    ("{task: {name: grasp, parameters: {grip_strength: 2.0}}}", ValueError, r"task\.parameters\.grip_strength"),
    ("{duration_s: 2.0}", ValueError, r"duration_s.*at least"),
    ("{backbone: {name: magic}}", ValueError, r"backbone\.name.*magic"),
    ("{objects: [{name: camera, description: models/objects/camera/camera.yaml, "
     "X_WO_initial: {translation: [0.5, 0.2, 0.0]}}]}", ValueError, r"X_WO_initial.*inside the table|below the table"),
    ("{objects: [{name: camera, description: models/objects/camera/camera.yaml, "
     "X_WO_initial: {translation: [0.95, 0.95, 0.0379]}}]}", ValueError,
     r"objects\[0\]\.X_WO_initial.*out of reach.*reaches at most"),
    (CAMERA.format(rpy="50.0, 0.0, 0.0"), ValueError, r"cameras\[0\]\.X_PB.*sees"),
    (CAMERA.format(rpy="-127.23, 0.0, -143.13").replace("fps: 30.0", "fps: 15.0"), ValueError,
     r"cameras\[0\]\.fps.*estimator"),
    ("{robots: [{name: right, arm: models/arms/ur5e.yaml, hand: models/hands/ability_hand_right.yaml}], "
     "task: {name: handover}, duration_s: 15.0}", ValueError, r"handover task needs two robots"),
    ("{objects: [{name: ghost, mesh: /no/such/ghost.obj}]}", FileNotFoundError, r"objects\[0\]\.mesh"),
])
def test_bad_scenarios_fail_before_simulating(text, error, match):
    with pytest.raises(error, match=match):
        _build(text)


def test_the_out_of_view_camera_takes_every_shipped_object_the_paper_suite_runs_under_it():
    """Judged by the mesh's vertices, which crowd at its rounded bottom (below that narrow camera's
    image), the mug at seed 1 was refused at 33% and the box at 38%, so `evaluate --suite paper`'s
    out-of-view picks of both failed; judged by the surface that faces the camera, they are at 75-76%."""
    from vitadrake.eval.evaluate import with_shipped_object

    for name in ("mug", "box"):
        base = load_scenario(diagrams_dir() / "sim_pick_out_of_view.yaml", scenario_text="{random_seed: 1}")
        assert build_station(with_shipped_object(base, name)).diagram is not None


def test_the_camera_check_counts_the_surface_facing_the_camera_not_vertices_or_the_back():
    """A 6 cm cube 60 cm in front of a level camera whose image ends 1 cm above the cube's bottom: of the
    surface facing the camera (its front) 5/6 is in view, so it passes; the same camera 8 cm to the
    side sees none of the front nor of the side now facing it, and fails, naming the field."""
    from pydrake.systems.sensors import CameraInfo
    from vitadrake.sim.front_end import _check_camera_sees

    cube = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    points, faces = trimesh.sample.sample_surface_even(cube, 4000, seed=0)
    normals = cube.face_normals[faces]
    # Camera at z = 0.02 m looking along +y (C: x right, y down, z forward), 0.6 m from the cube's front.
    R_WC = RotationMatrix(np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]))
    f = 600.0
    # The image's bottom edge at z = -0.02 at the front face (y = -0.03): 0.04 m below the axis over 0.6 m.
    info = CameraInfo(width=64, height=80, focal_x=f, focal_y=f, center_x=31.5, center_y=39.5)
    scenario = Scenario(cameras=[CameraConfig(name="level")], objects=[ObjectConfig(name="cube")])
    X_WC = RigidTransform(R_WC, [0.0, -0.63, 0.02])
    _check_camera_sees(scenario, 0, X_WC, info, points, normals)
    with pytest.raises(ValueError, match=r"cameras\[0\]\.X_PB.*'level' sees \d+% of the surface of object 'cube' "
                                         r"that faces it"):
        _check_camera_sees(scenario, 0, RigidTransform(R_WC, [0.08, -0.63, 0.02]), info, points, normals)


def test_a_mesh_without_volume_is_refused(tmp_path):
    sheet = trimesh.Trimesh(vertices=[[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0]], faces=[[0, 1, 2]])
    sheet.export(tmp_path / "sheet.stl")
    # Refused up front, naming the user's file (not a recentred copy in the cache).
    with pytest.raises(ValueError, match=r"--object: mesh '.*sheet\.stl' is not watertight"):
        with_object(load_scenario(diagrams_dir() / "sim_grasp.yaml"), tmp_path / "sheet.stl")


def test_a_mesh_that_would_tip_over_where_it_stands_is_refused_before_simulating(tmp_path):
    # A box standing on one edge, turned 60 degrees: it would fall onto a face as the simulation starts,
    # and the task was planned for it standing (a hull of random points so tipped 52 degrees and rolled
    # 25 mm within 0.4 s; its static scene then failed, "moved 26.0 mm").
    leaning = trimesh.creation.box(extents=(0.05, 0.05, 0.08))
    leaning.apply_transform(trimesh.transformations.rotation_matrix(np.radians(60), [1, 0, 0]))
    leaning.export(tmp_path / "leaning.stl")
    with pytest.raises(ValueError, match=r"objects\[0\]\.X_WO_initial.*'leaning' would not stand on the table"
                                         r".*centre of mass lies 22\.1 mm outside"):
        build_station(with_object(load_scenario(diagrams_dir() / "sim_static.yaml"), tmp_path / "leaning.stl"))
    # Upright, it stands.
    trimesh.creation.box(extents=(0.05, 0.05, 0.08)).export(tmp_path / "upright.stl")
    build_station(with_object(load_scenario(diagrams_dir() / "sim_static.yaml"), tmp_path / "upright.stl"))


def test_object_option_names_a_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="--object"):
        with_object(load_scenario(diagrams_dir() / "sim_grasp.yaml"), tmp_path / "missing.obj")
    # A folder is not said not to exist.
    with pytest.raises(ValueError, match=r"--object: '.*' is a folder; expected a mesh file \(\.obj, \.stl\)"):
        with_object(load_scenario(diagrams_dir() / "sim_grasp.yaml"), tmp_path)


def test_the_onnx_backbone_runs_in_the_station_and_is_reported(tmp_path):
    # FoundationPose-signature graphs whose refiner changes nothing and whose scorer prefers the
    # hypothesis whose rendering matches the depth (tests/test_onnx_backbone.py builds them). With a
    # refiner that cannot refine, the best of the registration grid agrees with a third of the depth:
    # the lost threshold is lowered to accept it (registration quality is tested in that file).
    pytest.importorskip("onnx")
    from test_onnx_backbone import refine_graph, score_graph

    refine, score = refine_graph(tmp_path / "refine.onnx"), score_graph(tmp_path / "score.onnx")
    text = (f"{{duration_s: 0.2, backbone: {{name: onnx, parameters: {{refine_model: {refine}, score_model: {score}, "
            "refine_iterations: 1, lost_agreement: 0.2}}}")
    scenario = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text=text)
    metrics = run_episode(scenario, str(tmp_path / "out"), progress=False, record=False)
    assert metrics["backbone"] == "onnx" and not metrics["backbone_synthetic"]
    # 0.2 s at 30 Hz; registered on the first frame, seen by the estimator one frame later.
    assert metrics["frames"] == 6 and metrics["visual"]["frames_with_pose"] >= 5
    # A do-nothing refiner leaves the registered pose within a few centimetres of the truth.
    assert metrics["visual"]["pe_mean_m"] < 0.05


# --- hard objects: a failed task with its reason, every file written (issue 12) ----------------------

# A short grasp: approach 0.5 s, close 0.2 s, settle 0.5 s.
SHORT_GRASP = "{duration_s: 1.2, task: {name: grasp, parameters: {approach_s: 0.5, close_s: 0.2}}, backbone: {name: synthetic}}"


def washer_mesh(outer=0.055, inner=0.03, height=0.015) -> trimesh.Trimesh:
    """A flat ring, 11 cm wide and 1.5 cm tall, standing on its bottom face (frame: bottom centre)."""
    ring = trimesh.boolean.difference([trimesh.creation.cylinder(radius=outer, height=height, sections=64),
                                       trimesh.creation.cylinder(radius=inner, height=2 * height, sections=64)],
                                      engine="manifold")
    ring.apply_translation([0.0, 0.0, height / 2])
    return ring


def _write_obj(mesh, path):
    from vitadrake.geometry.mesh_io import write_obj_with_normals

    return write_obj_with_normals(mesh, path)


def test_an_unplannable_object_is_a_failed_task_with_every_file_written(tmp_path, capsys):
    """The wide washer (11 cm across, 1.5 cm tall) is wider than any pinch opens: no grasp is feasible.
    ``simulate`` still runs (robots home, the object standing), exits 0 and writes every file;
    task_success says why."""
    from vitadrake.cli import main

    ring = washer_mesh()
    ring.apply_translation([0.01, -0.02, 0.005])     # its file's origin off its box centre (now 0.0125 up)
    washer = _write_obj(ring, tmp_path / "washer.obj")
    out = tmp_path / "out"
    assert main(["simulate", "--scenario", str(diagrams_dir() / "sim_grasp.yaml"), "--object", str(washer),
                 "--scenario-text", SHORT_GRASP, "--output", str(out), "--quiet"]) == 0
    printed = capsys.readouterr()
    assert "Traceback" not in printed.err, printed.err
    assert "why: no arm motion could be planned" in printed.out
    metrics = json.loads((out / "metrics.json").read_text())
    task = metrics["task_success"]
    # Printed, each rejected grasp is on a line of its own, as the reason lists them.
    printed_items = [line[4:] for line in printed.out.split("no feasible grasp:", 1)[1].splitlines()
                     if line.startswith("  - ")]
    assert len(printed_items) >= 2 and printed_items == task["reason"].split("no feasible grasp: ", 1)[1].split("; ")
    assert task["success"] is False and task["checks"]["planned"] is False
    assert task["reason"].startswith("no arm motion could be planned for the grasp task")
    assert "no feasible grasp: " in task["reason"] and "outside the tilted_pinch's opening (15-90 mm)" in task["reason"]
    assert abs(task["lift_m"]) < 0.002 and task["motion_m"] < 0.002         # left standing
    # The poses are of the washer's centre of mass; metrics.json says where that is in its file.
    frame = metrics["object_frame"]
    assert frame["mesh"] == str(washer.resolve()) and frame["mesh_scale"] == 1.0
    assert frame["p_MO_m"] == pytest.approx([0.01, -0.02, 0.0125], abs=1e-9)
    assert "the object's poses are of its centre of mass, at [0.01, -0.02, 0.0125] m" in printed.err
    trajectory = np.load(out / "trajectory.npz")
    assert len(trajectory["time"]) == metrics["frames"] == 36
    assert "meshcat" in (out / "recording.html").read_text().lower()


def failing_backbone(scenario, object_model, camera_info, object_label):
    """The synthetic backbone, raising from its frame update after 0.25 s of simulated time."""
    from vitadrake.backbones.synthetic import SyntheticBackbone

    class Failing(SyntheticBackbone):
        def frame_update(self, context, state):
            if context.get_time() > 0.25:
                raise RuntimeError("the tracker lost its mind")
            return super().frame_update(context, state)

    return Failing(period_s=scenario.estimator.period_s)


def test_a_system_that_raises_mid_run_ends_the_episode_as_a_failed_task(tmp_path):
    from vitadrake.backbones.registry import backbone_registered

    scenario = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text="{duration_s: 0.6, backbone: {name: failing}}")
    with backbone_registered("failing", failing_backbone, images=False, synthetic=True):
        metrics = run_episode(scenario, str(tmp_path), progress=False, record=True)
    task = metrics["task_success"]
    assert task["success"] is False and task["checks"]["simulated"] is False
    assert task["reason"].startswith("the simulation stopped at t = 0.2") and "the tracker lost its mind" in task["reason"]
    assert 0.2 < metrics["sim_time_s"] < 0.3 and metrics["frames"] >= 6
    for name in ("metrics.json", "trajectory.npz", "recording.html"):
        assert (tmp_path / name).stat().st_size > 0
    assert len(np.load(tmp_path / "trajectory.npz")["time"]) == metrics["frames"]


def test_failed_checks_are_given_in_words():
    from types import SimpleNamespace

    from vitadrake.eval.episode import _failure_reason

    station = SimpleNamespace(plan=SimpleNamespace(failure=None))
    expectation = {"task": "pick", "robot": "right", "min_lift_m": 0.15}
    reason = _failure_reason(station, {"held": False, "lifted": False}, expectation, None, 0.0, 0.001, np.inf)
    assert reason == ("not held: the object ended more than 5 mm from the hand of robot 'right' (held: within 5 mm); "
                      "not lifted: it rose 0.0 cm, the task needs 15.0 cm")
    # Ending far below where it stood: the object fell off the table (the world has no floor).
    fell = _failure_reason(station, {"held": False, "lifted": False}, expectation, None, -2.504, 0.3, np.inf)
    assert fell.endswith("not lifted: it rose -250.4 cm, the task needs 15.0 cm; it fell off the table")
    dropped = _failure_reason(station, {"lifted": False}, expectation, None, -0.007, 0.2, np.inf)
    assert dropped == "not lifted: it rose -0.7 cm, the task needs 15.0 cm"
    moved = _failure_reason(station, {"object_still": False}, {"task": "static", "robot": "right",
                                                               "max_motion_m": 0.005}, None, 0.0, 0.012, np.inf)
    assert moved == "moved: it moved 12.0 mm, at most 5.0 mm allowed"
    # Started 5 cm above the table and fell onto it: not off the table.
    onto = _failure_reason(station, {"lifted": False}, expectation, None, -0.05, 0.05, np.inf, None, False)
    assert onto == "not lifted: it rose -5.0 cm, the task needs 15.0 cm"
    assert _failure_reason(station, {"lifted": False}, expectation, None, -0.05, 0.05, np.inf, None, True).endswith(
        "; it fell off the table")
    # A few tenths of a millimetre down is 0.0 cm, not "-0.0".
    assert "it rose 0.0 cm" in _failure_reason(station, {"lifted": False}, expectation, None, -0.0004, 0.001, np.inf)


def test_a_raised_object_that_fell_says_so_not_that_it_never_rose():
    # A torus was lifted 17.5 cm and dropped during the carry; its reason said only "it rose -0.0 cm".
    from types import SimpleNamespace

    from vitadrake.eval.episode import FIELD, _failure_reason, fall
    from vitadrake.station import EpisodeMonitor

    times = np.arange(1, 101) * 0.1
    z = np.interp(times, [0.0, 3.0, 5.0, 6.9, 7.1, 10.0], [0.04, 0.04, 0.215, 0.215, 0.04, 0.04])
    rows = np.zeros((len(times), len(EpisodeMonitor.FIELDS)))
    rows[:, FIELD["X_true_0"] + 11] = z
    phases = [("approach", 0.0, 2.5), ("close", 2.5, 3.0), ("lift", 3.0, 5.0), ("carry", 5.0, 8.0)]
    fell = fall(rows, times, 0.04, phases)
    assert fell["highest_m"] == pytest.approx(0.175) and fell["phase"] == "carry"
    assert 6.9 < fell["fell_t_s"] <= 7.1
    station = SimpleNamespace(plan=SimpleNamespace(failure=None))
    reason = _failure_reason(station, {"held": False, "lifted": False}, {"task": "pick", "robot": "right",
                                                                         "min_lift_m": 0.15}, None, 0.0, 0.15,
                             np.inf, fell)
    assert reason.endswith(f"it was raised 17.5 cm (t = {fell['highest_t_s']:.2f} s) and fell at "
                           f"t = {fell['fell_t_s']:.2f} s, in the carry phase")
    # Held up, or never raised: nothing fell.
    held = rows.copy()
    held[:, FIELD["X_true_0"] + 11] = np.maximum(z, np.where(times > 5.0, 0.215, 0.0))
    assert fall(held, times, 0.04, phases) is None
    assert fall(np.zeros((0, rows.shape[1])), times[:0], 0.04, phases) is None
    rows[:, FIELD["X_true_0"] + 11] = 0.04 + 0.02 * (times > 4.0)
    assert fall(rows, times, 0.04, phases) is None


def test_pick_metrics_say_where_the_wall_time_went(pick):
    """metrics.json's ``profile``: every bucket non-negative, together no more than the loop's wall time
    (``plant_step`` is the remainder), the camera path and the estimator present; ``--profile``'s table."""
    import io

    from vitadrake.eval.episode import PROFILE_BUCKETS, print_profile

    metrics, _, out = pick
    profile = json.loads((out / "metrics.json").read_text())["profile"]
    buckets = profile["buckets"]
    assert {"plant_step", "render", "depth_noise", "backbone", "estimator", "episode_log"} <= set(buckets)
    assert all(b["s"] >= 0 and 0 <= b["share"] <= 1 for b in buckets.values())
    assert sum(b["s"] for b in buckets.values()) <= profile["loop_wall_s"] * (1 + 1e-9)
    assert abs(sum(b["share"] for b in buckets.values()) - 1.0) < 1e-6
    assert buckets["backbone"]["calls"] == buckets["estimator"]["calls"] == metrics["frames"] + 1   # t = 0 too
    assert profile["plant_steps"] >= 8000 and abs(profile["sim_time_s"] - metrics["sim_time_s"]) < 1e-6
    assert abs(profile["real_time_factor"] - metrics["real_time_factor"]) < 1e-9
    table = io.StringIO()
    print_profile(metrics, table)
    assert all(name in table.getvalue() for name in PROFILE_BUCKETS if name in buckets)


# --- the first registration finds the object -------------------------------------------------------

# Symmetric objects (the box and the bar of soap up to their half turns; the eye-drop bottle, the bottle,
# the can about their axes; the tin and the tape roll also turned over, but for their lid's millimetre)
# are judged by ADD-S; the others by their rotation.
_SYMMETRIC = {"box", "eyedrop", "bottle", "can", "tin", "tape_roll", "soap_bar"}


@pytest.mark.parametrize("seed", [1, 3])
def test_the_mask_recall_turns_the_mugs_handle_back_into_view(seed, tmp_path):
    # The mug's mesh standing at the scenario's nominal place, unturned, whatever the seed (as
    # `simulate --object` stood every mesh until it drew the place per seed): the seeds here change only
    # the depth noise. There the mug was registered 68 and 128 degrees off, its handle turned behind the
    # cup (ADD-S 3.5 mm, coverage and fitness both a little higher than at the truth) before mask_recall.
    from pydrake.common.schema import Transform

    from vitadrake.paths import model_path

    base = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text=f"{{random_seed: {seed}, duration_s: 0.1}}")
    base.objects[0].X_WO_initial = Transform(translation=[0.5, 0.2, 0.0])
    scenario = with_object(base, model_path("objects/mug/mug.obj"))
    report = run_episode(scenario, str(tmp_path), progress=False, record=False)["first_registration"]
    assert report is not None and report["frame"] <= 1
    assert report["translation_error_m"] < 0.01 and report["add_s_m"] < 0.005
    # Seed 3 was turned 74 degrees until the registration's fitness left out the model points on mask
    # pixels without depth (the handle's, lost at its edges) and the recall's disks shrank to one point
    # spacing (DepthTracker.register_from_mask).
    assert report["rotation_error_deg"] < 10.0, report


# Where the shipped mug stands at seed 3 of sim_static, its handle is all but missing from the depth
# image (at the truth 5 of 28 camera-facing, unoccluded handle points have a depth point within the
# inlier distance): it was registered 58 degrees off, its handle turned out of sight, until the
# registration stopped counting model points on the mask's pixels without depth as unmatched and the
# mask recall's disks shrank to one point spacing (each change alone: 30 and 58 degrees). Now 0.4.
# The toy block's only asymmetry is its stud, 10 mm across and 4 mm proud: about 3 pixels of the 320 x
# 240 depth image. Its body (36 x 32 x 34 mm) is all but symmetric under quarter turns, and the
# registration's score cannot see the stud: it landed turned a half turn at seeds 1, 3 and 4 until the
# best pose's turns competed by the closest fit (DepthTracker.best_turn; registration_turns: false
# turns it off, and seeds 1 and 3 fail). At seed 4 one depth pixel shows the stud: the truth fits
# closer than the half turn by 0.6 standard errors of the points' differences, short of the 2 a turn
# must clear, and the half turn stays.
_STUD_UNSEEN = {("block", 4)}
@pytest.mark.parametrize("name,seed", [("mug", 0), ("mug", 1), ("mug", 2), ("mug", 3), ("mug", 4), ("camera", 3),
                                       ("spray_nozzle", 3), ("box", 3), ("eyedrop", 3), ("stapler", 3), ("tin", 3),
                                       ("tape_roll", 3), ("bottle", 3), ("can", 3), ("soap_bar", 3),
                                       ("block", 1), ("block", 3), ("block", 4)])
def test_the_depth_trackers_first_registration_finds_each_shipped_object(name, seed, tmp_path):
    # Each object where `vitadrake evaluate` puts it: the seed draws its place and turn on the table.
    from vitadrake.eval.evaluate import with_shipped_object

    base = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text=f"{{random_seed: {seed}, duration_s: 0.1}}")
    report = run_episode(with_shipped_object(base, name), str(tmp_path), progress=False, record=False)
    report = report["first_registration"]
    assert report is not None and report["frame"] <= 1
    assert report["translation_error_m"] < 0.01
    if name in _SYMMETRIC:
        assert report["add_s_m"] < 0.01
    elif (name, seed) in _STUD_UNSEEN and report["rotation_error_deg"] >= 10.0:
        assert report["add_s_m"] < 0.01
        pytest.xfail(f"one depth pixel of the block's stud: {report['rotation_error_deg']:.0f} degrees")
    else:
        assert report["rotation_error_deg"] < 10.0, report


@pytest.mark.parametrize("seed", [0, 3])
def test_a_mug_seen_from_straight_above_is_registered_standing_on_the_table(seed, tmp_path):
    # sim_pick_occluded's camera, 80 cm above the table, straight over the mug. An upside-down mug whose
    # closed bottom lies on the depth of its inside bottom explains the depth as well as the truth,
    # its body under the table: the registration was 89 mm and 180 degrees off at seeds 0-4 until it
    # scored hypotheses down by their share behind the table round the mask
    # (registration_support_tolerance_m; 0 turns it off, and this test fails).
    from vitadrake.eval.evaluate import with_shipped_object

    base = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text=f"{{random_seed: {seed}, duration_s: 0.1}}")
    base.cameras = load_scenario(diagrams_dir() / "sim_pick_occluded.yaml").cameras
    assert base.cameras[0].X_PB.GetDeterministicValue().translation()[2] == pytest.approx(0.8)
    report = run_episode(with_shipped_object(base, "mug"), str(tmp_path), progress=False, record=False)
    report = report["first_registration"]
    assert report is not None and report["frame"] <= 1
    assert report["translation_error_m"] < 0.01 and report["add_s_m"] < 0.005, report


def test_exclude_robot_keeps_the_depth_tracker_on_the_mug_as_the_hand_closes(tmp_path):
    # The mug's pick at seed 2, the DepthTracker alone (never reseeded), with its default parameters:
    # the closing hand's fingers lie in the mug's segmentation, and without exclude_robot ICP walks the
    # pose onto them (measured with exclude_robot: false: PE 61.5 mm over the episode, this test's
    # assertion fails). With it (the default) the simulated front end gives the tracker the robot's
    # pixels (its bodies in the camera's label image) and they are left out: PE 3.1 mm, and the pick
    # still holds.
    from vitadrake.eval.evaluate import episode_overrides, with_shipped_object

    overrides = episode_overrides("mug", "pick", "depth_tracker", 2, "visual_only")
    scenario = with_shipped_object(load_scenario(diagrams_dir() / "sim_pick.yaml", None, json.dumps(overrides)), "mug")
    metrics = run_episode(scenario, str(tmp_path), progress=False, record=False)
    assert metrics["task_success"]["success"] and metrics["refined_frames"] == 0
    assert metrics["refined"]["pe_mean_m"] < 0.01, metrics["refined"]


def test_a_front_end_without_a_robot_mask_is_refused_naming_the_field():
    """exclude_robot is on by default: a front end that gives the DepthTracker no robot mask is refused,
    naming the field and the way out, rather than a tracker that silently takes the hand for the object."""
    from pydrake.systems.framework import DiagramBuilder

    from vitadrake.sim.front_end import add_sim_front_end
    from vitadrake.station import add_estimation, robot_model_of

    for text, refused in (("{}", True), ("{backbone: {name: depth_tracker, parameters: {exclude_robot: false}}}", False)):
        scenario = load_scenario(diagrams_dir() / "sim_static.yaml", None, text)
        builder = DiagramBuilder()
        robot_model = robot_model_of(scenario)
        sim = add_sim_front_end(builder, scenario, robot_model)
        sim.ports.robot_mask = None   # a front end of one's own, without the robots' pixels
        if refused:
            with pytest.raises(ValueError, match=re.escape("'backbone.parameters.exclude_robot'") + ".*exclude_robot: false"):
                add_estimation(builder, scenario, sim.ports, sim.object_models[0], robot_model)
        else:
            add_estimation(builder, scenario, sim.ports, sim.object_models[0], robot_model)
            builder.Build()


def test_the_refiner_is_told_the_simulated_tables_height_unless_the_scenario_sets_one():
    """The sim front end offers the scene's table top; the estimator's refiner keeps its poses above it
    (RefinerParams.support_plane_z_m). A scenario's own height wins; hardware and replay offer none."""
    from vitadrake.front_end_ports import FrontEndPorts
    from vitadrake.station import estimator_params

    station = build_station(load_scenario(diagrams_dir() / "sim_static.yaml"), progress=False)
    assert station.estimator.params.refiner.support_plane_z_m == station.scene.table_top_z == 0.0
    ports = FrontEndPorts(robot_positions=None, taxel_values=None, support_plane_z_m=0.25)
    own = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text="{estimator: {refiner: {support_plane_z_m: -0.1}}}")
    assert estimator_params(own, ports).refiner.support_plane_z_m == -0.1
    plain = Scenario()
    assert estimator_params(plain, ports).refiner.support_plane_z_m == 0.25
    assert estimator_params(plain, FrontEndPorts(None, None)).refiner.support_plane_z_m is None
    assert plain.estimator.refiner.support_plane_z_m is None       # the scenario itself is left as it was

"""The simulated station's other shipped tasks end to end: the grasp, the handover and the occluded pick
(the pick and static scenarios, the command line and bad input are in test_station.py). Each episode
is run once; its own file lets pytest-xdist run these long episodes beside test_station.py's."""

import numpy as np

from conftest import make_l_bracket_mesh, run_shipped_scenario
from vitadrake.backbones.contract import BACKBONE_STATES
from vitadrake.estimation.types import POSE_SOURCES
from vitadrake.eval.episode import MAX_PENETRATION_M


# The occluded pick, its script shortened (the camera above loses the object from the grasp on).
OCCLUDED = ("{duration_s: 5.8, task: {name: pick, parameters: {approach_s: 2.0, close_s: 0.8, lift_s: 1.0, "
            "carry_s: 1.5}}}")


def test_occluded_pick_the_pose_is_held_by_touch_while_the_tracker_is_lost(tmp_path_factory):
    metrics, trajectory, _ = run_shipped_scenario("pick_occluded", tmp_path_factory, OCCLUDED)
    assert metrics["task_success"]["success"], metrics["task_success"]
    t, state = trajectory["time"], trajectory["backbone_state"]
    names = list(trajectory["pose_source_names"])
    assert names == list(POSE_SOURCES)
    source = np.array(names)[trajectory["pose_source"]]
    carry = (t > 4.3) & (t < 5.8)                       # lift ends at 4.3 s, the carry at 5.8 s
    # The camera sees the object at the start; behind the hand the DepthTracker says lost.
    start = (t > 0.1) & (t < 0.8)
    assert np.all(source[start] == "vision") and np.all(state[start] == BACKBONE_STATES.index("tracking"))
    # Reseeded by the poses touch holds, the tracker follows the object for some frames of the carry
    # and loses it again behind the hand; it is lost for most of the carry (measured: 30 of the 44 carry
    # frames; 35 before the visual pose and the reseed were carried to their frames by the palm,
    # visual_latency.py, and 39 before the refiner knew the table).
    assert np.mean(state[carry] == BACKBONE_STATES.index("lost")) > 0.6, state[carry]
    # A row's backbone state is the one its estimate was selected with: never lost beside vision.
    lost = state == BACKBONE_STATES.index("lost")
    assert not np.any(lost & (source == "vision")), np.flatnonzero(lost & (source == "vision"))
    # Touch holds the pose through the carry, and says how well it determines it: every frame in which
    # the tracker has said lost for two frames running is held by touch (the frames around a loss can be
    # a repair of the tracker's last pose instead; measured: 26 of the 44 carry frames lost two running).
    settled = carry & (state == BACKBONE_STATES.index("lost")) & (np.roll(state, 1) == BACKBONE_STATES.index("lost"))
    assert settled.sum() > 0.5 * carry.sum() and np.all(source[settled] == "held_by_touch"), source[carry]
    # The grasp's contacts pin at least five directions of every pose touch holds (a vision frame between
    # losses, 11 mm off, had four at its pose, measured).
    assert np.all(trajectory["constrained_directions"][settled] >= 5)
    pe_refined = np.linalg.norm(trajectory["X_refined"][carry, :3, 3] - trajectory["X_true"][carry, :3, 3], axis=1)
    # The object rides 15 cm away while the camera cannot see it: the pose is kept within 1 cm on average
    # (measured: 3.8 mm; 6.1 mm before the latency was made up).
    assert np.mean(pe_refined) < 0.01, np.mean(pe_refined)
    assert metrics["pose_sources"]["held_by_touch"] == int(np.sum(source == "held_by_touch"))
    assert sum(metrics["pose_sources"].values()) == metrics["frames"]


def test_grasp_holds_the_object_on_the_table(tmp_path_factory):
    metrics, trajectory, _ = run_shipped_scenario("grasp", tmp_path_factory)
    task = metrics["task_success"]
    assert task["success"] and task["checks"] == {"held": True}, task
    assert task["max_penetration_m"] < MAX_PENETRATION_M
    assert abs(task["lift_m"]) < 0.01                   # held, not lifted
    assert trajectory["active_taxels"][-1] >= 3


def test_handover_passes_the_object_from_the_right_hand_to_the_left(tmp_path_factory):
    metrics, trajectory, _ = run_shipped_scenario("handover", tmp_path_factory)
    task = metrics["task_success"]
    assert task["success"], task
    assert task["checks"] == {"held": True, "released": True, "off_table": True}
    assert task["max_penetration_m"] < MAX_PENETRATION_M
    # The taker's grasp, planned clear of the giver's hand: under the camera, along the giver's pinch,
    # whose 68 mm the taker's pinch spans (across it, 110 mm, is feasible too and comes second).
    assert task["take"].startswith("under_pinch") and "(width 68 mm)" in task["take"], task["take"]
    # Both hands' taxels felt it: the right hand's (0-29) while it carried it, the left's (30-59) at the end.
    assert trajectory["active_taxels"].max() >= 3


def test_the_box_is_handed_over_on_the_takers_palm(tmp_path):
    # The shipped box is taken across its 120 mm, wider than the taker's pinch opens: its thumb, flexed,
    # pushed the box off the palm when the giver let go (0 of 5 seeds); not flexed, the box stays.
    import json

    from vitadrake.eval.episode import run_episode
    from vitadrake.eval.evaluate import TASKS, with_shipped_object
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    text = json.dumps({"cameras": [], "backbone": {"name": "synthetic"}, "random_seed": 0})
    scenario = with_shipped_object(load_scenario(diagrams_dir() / TASKS["handover"]["scenario"], scenario_text=text),
                                   "box")
    task = run_episode(scenario, str(tmp_path), progress=False, record=False)["task_success"]
    assert "(width 120 mm)" in task["take"], task["take"]
    assert task["success"], task


def test_the_out_of_view_pick_at_seed_2_keeps_the_camera_clear_of_the_arm_and_holds_it(tmp_path_factory):
    """Carried 30 cm towards the robot's base, the camera hit the upper arm at the end of the carry and fell
    (the task failed, lift -0.7 cm). The plan now cuts that carry short of the arm (the other way is out of
    the arm's reach), and the pick succeeds. No camera: only the task is under test."""
    metrics, _, _ = run_shipped_scenario("pick_out_of_view", tmp_path_factory,
                                         "{random_seed: 2, cameras: [], backbone: {name: synthetic}}")
    task = metrics["task_success"]
    assert task["success"], task
    assert "cut short from 30 cm" in task["carry"] and "upper_arm_link" in task["carry"], task["carry"]


def test_out_of_view_the_pose_is_held_by_touch_within_a_centimetre_and_the_tracker_takes_it_back(tmp_path_factory):
    """sim_pick_out_of_view at seed 3: the carry takes the camera out of the image and back, turned. The tracker
    says lost for over a second once less than half of the object is in the image (before, it slid 25 mm
    along the image's edge while still tracking, and the pose held by touch kept that: 32 mm off); the
    pose is held by touch within a centimetre at every lost frame, and the tracker tracks again, reseeded
    from it, once the object is back."""
    metrics, trajectory, _ = run_shipped_scenario("pick_out_of_view", tmp_path_factory, "{random_seed: 3}")
    assert metrics["task_success"]["success"], metrics["task_success"]
    t, state = trajectory["time"], trajectory["backbone_state"]
    source = np.array(trajectory["pose_source_names"])[trajectory["pose_source"]]
    lost = state == BACKBONE_STATES.index("lost")
    assert lost[t > 5.5].sum() / 30.0 > 1.0, lost.sum()            # the carry starts at 5.5 s
    # Held by touch from the third frame the tracker says lost (the first two, as in the occluded pick,
    # can still be the tracker's last pose, checked or repaired).
    lost_run = lost & np.roll(lost, 1) & np.roll(lost, 2)
    assert np.all(source[lost_run & (t > 5.5)] == "held_by_touch"), source[lost]
    pe = np.linalg.norm(trajectory["X_refined"][:, :3, 3] - trajectory["X_true"][:, :3, 3], axis=1)
    assert pe[lost & (t > 5.5)].max() < 0.01, pe[lost].max()
    back = t > 8.7                                                   # back at the lifted pose from 8.5 s
    assert np.all(state[back] == BACKBONE_STATES.index("tracking")), state[back]
    assert pe[back].max() < 0.01, pe[back].max()


def test_out_of_view_the_tracker_alone_does_not_take_the_object_back(tmp_path_factory):
    """The same episode with the backbone alone (never refined nor reseeded, as ``--compare`` runs it): the
    object comes back a quarter turn round, away from where the lost tracker froze, and the tracker never
    finds it again (64.7 mm off at the end, measured), where, reseeded by touch, it tracks it within 1 mm."""
    from vitadrake.eval.episode import run_episode
    from vitadrake.eval.evaluate import with_variant
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    out = tmp_path_factory.mktemp("out_of_view_alone")
    scenario = load_scenario(diagrams_dir() / "sim_pick_out_of_view.yaml", scenario_text="{random_seed: 3}")
    metrics = run_episode(with_variant(scenario, "visual_only"), str(out), progress=False, record=False)
    assert metrics["task_success"]["success"], metrics["task_success"]
    trajectory = np.load(out / "trajectory.npz")
    t, state = trajectory["time"], trajectory["backbone_state"]
    assert metrics["refined_frames"] == 0 and metrics["pose_sources"]["held_by_touch"] == 0, metrics["pose_sources"]
    pe = np.linalg.norm(trajectory["X_visual"][:, :3, 3] - trajectory["X_true"][:, :3, 3], axis=1)
    assert pe[(t > 5.5) & (state == BACKBONE_STATES.index("lost"))].max() > 0.05    # lost: over 5 cm off
    back = t > 8.7
    assert pe[back].min() > 0.05, pe[back].min()


def test_a_correct_pose_of_a_bracket_grasped_by_its_edge_is_left_as_vision_saw_it(tmp_path):
    """An L-shaped bracket (8 x 4 x 6 cm, made for checking, never tuned on), grasped at seed 1 with the
    DepthTracker, which tracks it within 0.3-2 mm. The index fingertip presses the bracket into the table
    (46 N): its taxel beside the saturated one read the spread load, 12 mm from the object, and the
    springs to it 'repaired' 43 frames 5-9 mm off (ADD AUC 98.63 -> 96.90, PE 0.63 -> 2.16 mm)."""
    from vitadrake.eval.episode import run_episode
    from vitadrake.geometry.mesh_io import write_obj_with_normals
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario, with_object

    write_obj_with_normals(make_l_bracket_mesh(), tmp_path / "l_bracket.obj")
    scenario = with_object(load_scenario(diagrams_dir() / "sim_grasp.yaml", scenario_text="{random_seed: 1, duration_s: 4.0}"),
                           tmp_path / "l_bracket.obj")
    metrics = run_episode(scenario, str(tmp_path / "run"), progress=False, record=False)
    assert metrics["task_success"]["success"], metrics["task_success"]
    visual, refined = metrics["visual"], metrics["refined"]
    assert refined["add_auc"] >= visual["add_auc"] - 0.3 and refined["add_s_auc"] >= visual["add_s_auc"] - 0.3, metrics
    assert refined["pe_mean_m"] <= visual["pe_mean_m"] + 0.0003, metrics


def test_a_pose_held_while_the_fingers_close_on_the_table_stays_out_of_the_table(tmp_path):
    """The stapler's out-of-view pick with the synthetic backbone at seed 2. The backbone lost the stapler behind the approaching hand; the closing fingers push it, and
    the touch-only hold at their first contacts turned the pose 39 degrees, its lowest point 58 mm into
    the table (measured before the refiner knew the table). With the table as a support plane the held
    poses stay within a few millimetres of its top (measured: 3.7 mm in at most)."""
    import json

    import trimesh

    from vitadrake.eval.episode import run_episode
    from vitadrake.eval.evaluate import episode_overrides, with_shipped_object
    from vitadrake.paths import diagrams_dir, models_dir
    from vitadrake.scenario import load_scenario

    overrides = episode_overrides("stapler", "pick_out_of_view", "synthetic", 2, "ours")
    scenario = with_shipped_object(load_scenario(diagrams_dir() / "sim_pick_out_of_view.yaml",
                                                 scenario_text=json.dumps(overrides)), "stapler")
    run_episode(scenario, str(tmp_path), progress=False, record=False)
    trajectory = np.load(tmp_path / "trajectory.npz")
    source = np.array(trajectory["pose_source_names"])[trajectory["pose_source"]]
    held = source == "held_by_touch"
    assert held.sum() >= 2, source
    vertices = np.asarray(trimesh.load(models_dir() / "objects" / "stapler" / "stapler.obj", force="mesh").vertices)
    X = trajectory["X_refined"][held]
    lowest = np.min(np.einsum("kij,vj->kvi", X[:, :3, :3], vertices)[..., 2] + X[:, None, :3, 3][..., 2], axis=1)
    assert lowest.min() > -0.006, lowest


def test_a_vision_pose_a_frame_behind_is_carried_to_its_frame_by_the_hand_that_holds_the_object(tmp_path_factory):
    """The pick with a perfect synthetic backbone (no noise, no drift, never lost): its pose is the truth of
    the frame before, so while the hand carries the object it is a frame's motion behind. The estimator
    carries it to the frame by the palm's motion (visual_latency.py): the output of those frames is
    within a millimetre of the truth where the backbone's pose is several off."""
    perfect = ("{backbone: {name: synthetic, parameters: {translation_sigma_m: 0.0, rotation_sigma_rad: 0.0, "
               "drift_translation_sigma_m: 0.0, drift_rotation_sigma_rad: 0.0, loss_probability_full_occlusion: 0.0}}}")
    metrics, trajectory, _ = run_shipped_scenario("pick", tmp_path_factory, perfect)
    assert metrics["task_success"]["success"], metrics["task_success"]
    t, X_true = trajectory["time"], trajectory["X_true"]
    source = np.array(trajectory["pose_source_names"])[trajectory["pose_source"]]
    speed = np.r_[0.0, np.linalg.norm(np.diff(X_true[:, :3, 3], axis=0), axis=1) / np.diff(t)]
    moving = (speed > 0.05) & (source == "vision")
    assert moving.sum() >= 20, moving.sum()
    behind = np.linalg.norm(trajectory["X_visual"][moving, :3, 3] - X_true[moving, :3, 3], axis=1)
    previous = np.linalg.norm(trajectory["X_visual"][moving, :3, 3] - X_true[np.flatnonzero(moving) - 1, :3, 3], axis=1)
    output = np.linalg.norm(trajectory["X_refined"][moving, :3, 3] - X_true[moving, :3, 3], axis=1)
    # The backbone's pose is the previous frame's truth, a frame's motion off this one's.
    assert np.median(previous) < 1e-4 and np.median(behind) > 2e-3, (np.median(previous), np.median(behind))
    assert np.median(output) < 1e-3 and np.median(output) < 0.2 * np.median(behind), (np.median(output), np.median(behind))
    # Each frame says whether its visual pose was carried; before the grasp nothing holds the object.
    carried = trajectory["visual_carried"]
    assert carried[moving].mean() > 0.8 and not carried[trajectory["active_taxels"] == 0].any()
    assert metrics["visual_carried_frames"] == int(carried.sum())

"""vitadrake.profiling: exclusive wall time per section, and nothing recorded without an active profile."""

import time

from vitadrake.profiling import Profile, section


def _busy(seconds):
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def test_sections_are_exclusive_and_add_up_to_no_more_than_the_wall_time():
    profile = Profile()
    start = time.perf_counter()
    with profile.active():
        with section("outer"):
            _busy(0.01)
            with section("inner"):
                _busy(0.02)
            with section("inner"):
                _busy(0.01)
    wall = time.perf_counter() - start
    report = profile.report(wall, remainder_name="rest")
    assert set(report) == {"outer", "inner", "rest"}
    assert report["inner"]["calls"] == 2 and report["outer"]["calls"] == 1 and report["rest"]["calls"] is None
    assert report["inner"]["s"] >= 0.03 and 0.01 <= report["outer"]["s"] < 0.03   # outer without inner
    assert all(b["s"] >= 0 for b in report.values())
    assert abs(sum(b["s"] for b in report.values()) - wall) < 1e-6
    assert abs(sum(b["share"] for b in report.values()) - 1.0) < 1e-6


def test_nothing_is_recorded_without_an_active_profile():
    profile = Profile()
    with section("anything"):
        pass
    with profile.active():
        pass
    with section("after"):
        pass
    assert dict(profile.totals) == {}


def test_a_section_inside_one_of_the_same_name_is_the_same_call():
    # The depth tracker's "render" encloses DepthNoise's "render": one image, one call.
    profile = Profile()
    with profile.active():
        for _ in range(3):
            with section("render"):
                with section("render"):
                    with section("depth_noise"):
                        pass
    assert profile.counts["render"] == 3 and profile.counts["depth_noise"] == 3


def test_a_short_episode_renders_and_reads_every_sensor_once_per_camera_frame():
    # The invariant behind the render and Python-system costs: one depth render per frame, and the
    # label image once a frame for the DepthTracker's robot mask (exclude_robot, on by default; the
    # first frame's object mask reads the same image) or, with the option off, on the first frame only;
    # depth noise and ground truth once per frame, and no Python system evaluated on every 1 ms plant
    # step (the taxels and the penetration samples at most every 5).
    from vitadrake.eval.episode import run_episode
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    off = "backbone: {name: depth_tracker, parameters: {exclude_robot: false}}"
    scenario = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text=f"{{duration_s: 0.2, {off}}}")
    render_calls = run_episode(scenario, progress=False, record=False)["profile"]["buckets"]["render"]["calls"]
    scenario = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text="{duration_s: 0.2}")
    profile = run_episode(scenario, progress=False, record=False)["profile"]
    buckets, steps = profile["buckets"], profile["plant_steps"]
    frames = buckets["backbone"]["calls"]
    assert frames == 6 and steps == 200                # frames at t = 0, 1/30, ..., 5/30 s
    # Timed sections: the depth image a frame, the robot mask a frame and the first frame's object mask
    # (each mask's section holds its label render).
    assert buckets["render"]["calls"] == 2 * frames + 1
    assert render_calls == frames + 1                  # option off: the label image once
    assert buckets["depth_noise"]["calls"] == frames
    assert buckets["ground_truth"]["calls"] <= frames
    assert buckets["sim_taxels"]["calls"] <= steps // 5
    assert buckets["episode_log"]["calls"] <= frames + steps // 5

"""The ``vitadrake`` command line. ``bench`` runs end to end and writes the figures it prints; its
timings are not asserted (speed is what the command measures, not what a test checks)."""

import json

from conftest import stderr_until
from vitadrake.cli import main


def test_bench_writes_its_report(tmp_path, capsys):
    out = tmp_path / "bench" / "figures.json"
    assert main(["bench", "--cases", "3", "--starts", "4", "--output", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["stages"]) == {"feasibility", "refinement", "refinement_on_a_table", "depth_noise_320x240",
                                     "depth_tracker_320x240",
                                     "depth_tracker_exclude_robot_320x240", "depth_tracker_plane_kept_320x240",
                                     "depth_tracker_registration_320x240", "robot_mask_render_320x240"}
    # The robots' mask rendered from the joints: the arms and hands fill part of the image, not all of it.
    assert report["stages"]["robot_mask_render_320x240"]["n"] == report["robot_mask"]["frames"] == 60
    assert 0.02 < report["robot_mask"]["mean_image_share"] < 0.8
    # The tracker stage tracks a moving object: it stays within a few millimetres of it.
    assert report["stages"]["depth_tracker_320x240"]["n"] == report["depth_tracker"]["frames"] == 60
    assert report["depth_tracker"]["median_position_error_m"] < 0.005
    # A registration from the mask every 12th frame, each finding the mug upside down on its table.
    assert report["stages"]["depth_tracker_registration_320x240"]["n"] == report["depth_tracker"]["registrations"] == 5
    assert report["depth_tracker"]["registration_median_add_s_m"] < 0.005
    for stage in report["stages"].values():
        assert stage["median_ms"] > 0 and stage["p90_ms"] >= stage["median_ms"] and stage["n"] > 0
    assert report["stages"]["refinement"]["n"] == report["stages"]["refinement_on_a_table"]["n"] == 3
    assert report["robustness"]["starts"] == 4 and 0.0 <= report["robustness"]["success_rate"] <= 1.0
    assert report["cases"]["object_triangles"] >= 2000 and report["cases"]["robot_points"] >= 1000
    assert all(3 <= n <= 12 for n in report["cases"]["active_taxels"])
    assert report["machine"]["cores"] >= 1 and report["machine"]["cpu"]
    # The whole estimator per camera frame, its stages' shares adding up to 1, and the tactile-rate step.
    frame = report["estimator_frame"]
    assert frame["frames"] == 3 and frame["total"]["n"] == 3 and frame["total"]["median_ms"] > 0
    assert set(frame["frame_share"]) == {"tactile", "feasibility", "refinement", "other"}
    assert abs(sum(frame["frame_share"].values()) - 1.0) < 1e-9
    shares = frame["share"]
    assert set(shares) == {"tactile", "feasibility", "refinement", "other", "tactile_rate_step"}
    assert all(v >= 0 for v in shares.values()) and abs(sum(shares.values()) - 1.0) < 1e-9
    # Every 5 ms between 30 Hz frames: 6 steps a case before the next frame, each timed.
    step = frame["tactile_rate_step"]
    assert step["period_s"] == 0.005 and step["n"] == 3 * 6 and abs(step["steps_per_frame"] - 20 / 3) < 1e-9
    assert 0 < step["median_ms"] <= step["p90_ms"] and 0 < step["cpu_median_ms"] <= step["cpu_p90_ms"]
    assert 0 <= step["refined"] <= step["n"] and isinstance(step["p90_within_half_period"], bool)
    assert 0 < shares["tactile_rate_step"] < 1
    printed = capsys.readouterr().out
    assert "refinement" in printed and "robustness" in printed and "machine" in printed
    assert "estimator_frame" in printed and "tactile_rate_step" in printed


def test_bench_json_prints_the_report(capsys, monkeypatch):
    from vitadrake.eval import bench

    # The camera stages and the robustness starts are timed by the test above; here only the JSON.
    monkeypatch.setattr(bench, "_time_depth_noise", lambda seed: [1.0, 2.0])
    monkeypatch.setattr(bench, "_time_depth_tracker",
                        lambda model, seed: ([1.0, 2.0], [0.001, 0.002], [1.0, 1.5], [0.9, 1.4], [700.0], [0.002]))
    monkeypatch.setattr(bench, "_time_robot_mask", lambda seed: ([3.0, 4.0], 0.1))
    monkeypatch.setattr(bench, "robustness", lambda *a, **k: {"success_rate": 1.0, "starts": 2})
    assert main(["bench", "--cases", "2", "--starts", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert abs(sum(report["estimator_frame"]["share"].values()) - 1.0) < 1e-9
    assert report["estimator_frame"]["tactile_rate_step"]["n"] == 2 * 6
    assert report["stages"]["refinement"]["n"] == 2


def test_bench_rejects_bad_counts(capsys):
    assert main(["bench", "--cases", "0"]) == 2
    assert "--cases" in capsys.readouterr().err


def test_virtual_hand_command_prints_its_port_first():
    """``vitadrake virtual-hand`` serves a hand and prints the pty path on its first line."""
    import os
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "vitadrake.cli", "virtual-hand", "--duration", "0.3"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    first = proc.stdout.splitlines()[0]
    assert first.startswith("/dev/") and "virtual Ability Hand" in proc.stderr
    assert not os.path.exists(first) or os.path.realpath(first).startswith("/dev/")


def test_simulate_reports_an_unexpected_error_in_one_line(monkeypatch, capsys):
    """Not bad input but a bug: exit code 1 and one line, no traceback (VITADRAKE_TRACEBACK=1 shows it)."""
    import pytest

    from vitadrake import cli

    def broken(args):
        raise KeyError("something the code did not expect")

    monkeypatch.setattr(cli, "_simulate", broken)
    monkeypatch.delenv("VITADRAKE_TRACEBACK", raising=False)
    assert main(["simulate", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error" in err and "KeyError" in err and "Traceback" not in err
    monkeypatch.setattr(cli, "_simulate", lambda args: (_ for _ in ()).throw(ValueError("bad\ninput")))
    assert main(["simulate", "--quiet"]) == 2
    assert capsys.readouterr().err == "vitadrake simulate: bad input\n"
    monkeypatch.setenv("VITADRAKE_TRACEBACK", "1")
    monkeypatch.setattr(cli, "_simulate", broken)
    with pytest.raises(KeyError):
        main(["simulate", "--quiet"])


def test_a_ctrl_c_outside_the_simulation_is_one_line_and_exit_code_130(monkeypatch, capsys):
    from vitadrake import cli

    monkeypatch.setattr(cli, "_simulate", lambda args: (_ for _ in ()).throw(KeyboardInterrupt()))
    assert main(["simulate", "--quiet"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "vitadrake simulate: interrupted" and "Traceback" not in err


def test_an_interrupted_episode_keeps_what_was_simulated_only_when_asked(tmp_path, monkeypatch):
    # Ctrl-C arrives between (or inside) the simulator's steps as a KeyboardInterrupt: here from the
    # progress report after 0.3 s.
    import numpy as np
    import pytest

    from vitadrake.eval import episode
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    def interrupt_after(t, duration, started):
        if t >= 0.3 - 1e-9:
            raise KeyboardInterrupt

    monkeypatch.setattr(episode, "print_progress", interrupt_after)
    scenario = load_scenario(diagrams_dir() / "sim_static.yaml", scenario_text="{duration_s: 2.0}")
    kept = tmp_path / "kept"
    metrics = episode.run_episode(scenario, str(kept), progress=True, record=False, keep_on_interrupt=True)
    assert metrics["interrupted"] is True and metrics["sim_time_s"] == pytest.approx(0.3, abs=1e-6)
    outcome = metrics["task_success"]
    assert not outcome["success"] and not outcome["checks"]["simulated"]
    assert "interrupted (Ctrl-C) at t = 0.30 s of 2 s" in outcome["reason"]
    written = json.loads((kept / "metrics.json").read_text())
    assert written["interrupted"] is True and written["frames"] == metrics["frames"] > 0
    assert len(np.load(kept / "trajectory.npz")["X_true"]) == metrics["frames"]
    # Not asked (an evaluation's episodes): the interrupt propagates and nothing is written.
    dropped = tmp_path / "dropped"
    with pytest.raises(KeyboardInterrupt):
        episode.run_episode(scenario, str(dropped), progress=True, record=False)
    assert not (dropped / "metrics.json").exists()


def test_simulate_stopped_by_sigterm_writes_what_was_simulated_and_exits_0(tmp_path):
    """A real signal to a real process (as `timeout` sends it), while the simulator runs."""
    import signal
    import subprocess
    import sys

    from vitadrake.paths import diagrams_dir

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "vitadrake.cli", "simulate", "--scenario",
                             str(diagrams_dir() / "sim_static.yaml"), "--scenario-text", "{duration_s: 60.0}",
                             "--output", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err = b""
    try:
        err = stderr_until(proc, b" 0.50/", 240)
        assert b" 0.50/" in err, err[-2000:]           # the progress bar: half a second simulated
        proc.send_signal(signal.SIGTERM)
        stdout, rest = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    err += rest
    assert proc.returncode == 0, err[-3000:]
    assert b"Traceback" not in err and b"interrupted at t = " in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["interrupted"] is True and 0.5 <= metrics["sim_time_s"] < 60.0
    assert "the simulation was interrupted (SIGTERM) at t = " in metrics["task_success"]["reason"]
    assert (out / "trajectory.npz").is_file() and (out / "recording.html").is_file()


def test_simulate_compare_adds_the_backbone_alone_never_refined(tmp_path, capsys):
    """``simulate --compare``: the same short grasp (synthetic backbone) again as evaluate's visual_only
    variant. metrics.json keeps ``visual`` and ``refined`` and gains ``visual_only``, whose frames were
    never refined (so the backbone was never reseeded) although the estimator's own run refined some."""
    from test_station import SHORT_GRASP   # the cheapest episode with contact (the estimator refines)

    from vitadrake.paths import diagrams_dir

    out = tmp_path / "run"
    assert main(["simulate", "--scenario", str(diagrams_dir() / "sim_grasp.yaml"), "--scenario-text", SHORT_GRASP,
                 "--output", str(out), "--compare"]) == 0
    printed = capsys.readouterr()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["refined_frames"] > 0 and metrics["visual"]["add_s_auc"] > 0 and metrics["refined"]["add_auc"] > 0
    alone = metrics["visual_only"]
    assert alone["refined_frames"] == 0 and alone["frames"] == metrics["frames"]
    assert set(alone["pose_sources"]) == set(metrics["pose_sources"])
    assert alone["pose_sources"]["repaired_by_touch"] == alone["pose_sources"]["held_by_touch"] == 0
    assert alone["overrides"] == {"estimator": {"feasibility": {"contact_threshold_m": 1e6, "penetration_threshold": 2.0,
                                                                "kinematic_threshold_m": 1e6},
                                                "refiner": {"hold_when_lost": False}}}
    assert 0 < alone["add_s_auc"] <= 100 and alone["pe_mean_m"] > 0 and alone["frames_with_pose"] > 0
    # The table: the backbone alone next to visual and refined; progress for both episodes.
    lines = printed.out.splitlines()
    alone_line = next(line for line in lines if line.startswith("backbone alone: synthetic"))
    assert f"{alone['add_s_auc']:.1f}" in alone_line and f"{1000 * alone['pe_mean_m']:.1f}" in alone_line
    assert lines.index(alone_line) + 1 < len(lines) and lines[lines.index(alone_line) + 1].startswith("visual: ")
    assert printed.err.count("1.20/1.20 s sim") == 2 and "backbone alone" in printed.err


def test_with_variant_applies_evaluates_overrides_to_a_loaded_scenario():
    """``with_variant`` (simulate --compare) gives the scenario an evaluation episode of that variant
    gets from its scenario_text, and leaves the scenario it was given as it was."""
    import pytest
    from pydrake.common.yaml import yaml_dump_typed

    from vitadrake.eval.evaluate import VARIANTS, with_variant
    from vitadrake.paths import diagrams_dir
    from vitadrake.scenario import load_scenario

    path = diagrams_dir() / "sim_grasp.yaml"
    base = load_scenario(path, None, "{random_seed: 3}")
    before = yaml_dump_typed(base)
    variant = with_variant(base, "visual_only")
    expected = load_scenario(path, None, json.dumps({"random_seed": 3, **VARIANTS["visual_only"]}))
    assert yaml_dump_typed(variant) == yaml_dump_typed(expected) != before
    assert variant.estimator.refiner.hold_when_lost is False and variant.source_file == base.source_file
    assert yaml_dump_typed(base) == before
    assert yaml_dump_typed(with_variant(base, "ours")) == before
    with pytest.raises(ValueError, match="unknown estimator variant 'nope'"):
        with_variant(base, "nope")

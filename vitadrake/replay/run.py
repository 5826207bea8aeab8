"""``vitadrake replay LOG [--output DIR]``: the estimator run again on a recorded session.

The scenario comes from the log (the one ``vitadrake run`` recorded). The Diagram is the station's
estimation half (``vitadrake.station.add_estimation``: the scenario's backbone, the ViTa-Zero
estimator, the episode log, the Meshcat view) behind the replay front end (a LogPlayer,
vitadrake.replay.front_end), wired as the live station wires it. The Simulator runs as fast as it can
(no real-time pacing) to the last recorded frame, then handles the events due at that instant
(``AdvancePendingEvents``), so the estimator sees every frame once, at its recorded time. Everything in
that Diagram is a deterministic function of the log, so two replays give identical outputs, and a replay
gives the live run's poses.

Writes the outputs ``vitadrake simulate`` writes -- ``metrics.json`` (accuracy None: a hardware session has
no ground truth), ``trajectory.npz``, ``recording.html`` -- and prints the summary and the replay speed
(recorded seconds per wall-clock second).
"""

import argparse
import sys
import time
import warnings
from pathlib import Path

from vitadrake.replay.front_end import (
    add_replay_front_end,
    connect_initial_pose,
    scenario_from_log,
    tracked_object_model,
)
from vitadrake.replay.log_reader import SessionLog, TruncatedLogWarning
from vitadrake.viz.recording import finish_recording, frame_where_the_object_starts, start_recording


def replay_session(log_path, output_dir=None, html: bool = True, stream=sys.stderr) -> dict:
    """Replays the session log at ``log_path``; writes the episode outputs into ``output_dir`` (when given)
    and returns the metrics."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from vitadrake.eval.episode import estimate_metrics, frame_rows, write_episode_files
    from vitadrake.hardware.config import RealSenseConfig
    from vitadrake.station import add_estimation, robot_model_of

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", TruncatedLogWarning)
        log = SessionLog(log_path)
    for w in caught:
        print(f"vitadrake replay: {w.message}", file=stream)
    if len(log) == 0:
        raise ValueError(f"session log {log.path} has no complete frame to replay")
    scenario = scenario_from_log(log)
    robot_model = robot_model_of(scenario)
    if tuple(robot_model.position_names()) != tuple(log.joint_names):
        raise ValueError(f"session log {log.path}: its joints {list(log.joint_names)} are not the recorded scenario's "
                         f"robots' {robot_model.position_names()}")
    object_model = tracked_object_model(scenario)
    meshcat = None
    if html:
        from vitadrake.hardware.run import start_meshcat

        meshcat = start_meshcat(scenario)
    builder = DiagramBuilder()
    # The live station's margin: the recorded scenario's camera section (a virtual session's is filled in
    # at run time, so it has none: the default).
    hardware = getattr(scenario, "hardware", None)
    camera = hardware.camera if hardware is not None and hardware.camera is not None else RealSenseConfig()
    margin = camera.robot_mask_margin_px
    ports, player = add_replay_front_end(builder, log, robot_model, margin)
    estimation = add_estimation(builder, scenario, ports, object_model, robot_model, meshcat)
    connect_initial_pose(builder, scenario, estimation.backbone)
    diagram = builder.Build()
    diagram.set_name("vitadrake_replay")
    simulator = Simulator(diagram)   # target real-time rate 0: as fast as possible
    context = simulator.get_mutable_context()
    period = scenario.estimator.period_s
    if abs(period - player.period_s) > 1e-12:
        raise ValueError(f"session log {log.path}: recorded every {player.period_s} s, but its scenario's "
                         f"estimator.period_s is {period} s")
    if meshcat is not None:
        frame_where_the_object_starts(meshcat, scenario, object_model)
        start_recording(meshcat, period)
    started = time.perf_counter()
    simulator.Initialize()
    simulator.AdvanceTo(player.end_time_s)
    simulator.AdvancePendingEvents()
    wall = time.perf_counter() - started
    rows, times = frame_rows(estimation, context, period)
    metrics = {
        "scenario": scenario.source_file,
        "front_end": "replay",
        "session_log": str(log.path),
        "log_truncated": bool(log.truncated),
        "object": scenario.objects[0].name,
        **estimate_metrics(rows, object_model, estimation.backbone_name),
        "duration_s": float(player.end_time_s),
        "wall_time_s": wall,
        "real_time_factor": float(player.end_time_s) / wall if wall > 0 else None,
    }
    recording = None
    if meshcat is not None:
        recording = finish_recording(meshcat)
    if output_dir is not None:
        write_episode_files(output_dir, metrics, rows, times, recording)
    return metrics


def main(argv=None) -> int:
    from vitadrake.eval.episode import print_summary

    parser = argparse.ArgumentParser(prog="vitadrake replay", description=__doc__.splitlines()[0])
    parser.add_argument("log", help="a session log (session.mcap) written by vitadrake run")
    parser.add_argument("--output", default=None, help="output folder (default: replay/ beside the log)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    output = Path(args.output) if args.output else Path(args.log).resolve().parent / "replay"
    try:
        metrics = replay_session(args.log, output)
    except (ValueError, FileNotFoundError) as error:
        print(f"vitadrake replay: {error}", file=sys.stderr)
        return 2
    print_summary(metrics, sys.stdout)
    print(f"replayed {metrics['duration_s']:.2f} s of session in {metrics['wall_time_s']:.2f} s "
          f"(x{metrics['real_time_factor']:.1f} real time)")
    print(f"wrote {output / 'metrics.json'}, {output / 'trajectory.npz'}, {output / 'recording.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

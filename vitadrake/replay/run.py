"""``vitadrake replay LOG [--output DIR]``: the estimator run again on a recorded session.

The scenario comes from the log (the one ``vitadrake run`` recorded). The Diagram is the station's
estimation half (``vitadrake.station.add_estimation``: the scenario's backbone, the ViTa-Zero
estimator, the episode log, the Meshcat view) behind the replay front end (a LogPlayer,
vitadrake.replay.front_end), wired as the live station wires it. The Simulator runs as fast as it can
(no real-time pacing) to one period after the last recorded frame (``LogPlayer.replay_end_time_s``), so
the estimator sees every frame once, at its recorded time, and the episode log samples each frame's
result, as the live run's did: a replay has one row per recorded frame. Everything in that Diagram is a
deterministic function of the log, so two replays give identical outputs, and a replay gives the live
run's poses, frame for frame.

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
    object_model_change,
    scenario_from_log,
    tracked_object_model,
)
from vitadrake.replay.log_reader import SessionLog, SessionLogWarning
from vitadrake.user_errors import run_reporting_errors, terminating_as_interrupt
from vitadrake.viz.recording import finish_recording, frame_where_the_object_starts, start_recording

# How much session time the replay advances between progress lines, s.
PROGRESS_STEP_S = 0.5


def check_output(output: Path) -> bool:
    """Refuses an ``--output`` that is a file, that cannot be made, or that holds a recorded session or
    another run's outputs (a replay there would replace that run's metrics.json, whose device status no
    replay can give back) -- before the replay, not after it. Makes the folder; returns whether it was
    made here (so that a failed replay can remove it again)."""
    import json

    if output.exists() and not output.is_dir():
        raise ValueError(f"--output: {output} is a file; expected a folder for the replay's outputs")
    if (output / "session.mcap").exists():
        raise ValueError(f"--output: {output} holds a recorded session (session.mcap); a replay there would replace "
                         "its metrics.json, trajectory.npz and recording.html: choose another folder (the default "
                         "is replay/ beside the log)")
    metrics = output / "metrics.json"
    if metrics.is_file():
        try:
            front_end = json.loads(metrics.read_text()).get("front_end")
        except (OSError, ValueError, AttributeError):
            front_end = None
        if front_end != "replay":
            raise ValueError(f"--output: {output} holds another run's outputs ({metrics} is not a replay's); "
                             "choose another folder")
    made = not output.exists()
    try:
        output.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OSError(f"--output: cannot make the folder {output}: {error.strerror or error}") from error
    return made


def replay_session(log_path, output_dir=None, html: bool = True, stream=None, progress: bool = False) -> dict:
    """Replays the session log at ``log_path``; writes the episode outputs into ``output_dir`` (when given)
    and returns the metrics. ``progress``: a progress line on ``stream`` as the replay goes."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from vitadrake.eval.episode import estimate_metrics, frame_rows, print_progress, write_episode_files
    from vitadrake.hardware.config import RealSenseConfig
    from vitadrake.station import add_estimation, robot_model_of

    stream = sys.stderr if stream is None else stream   # looked up now: a default would pin import time's
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SessionLogWarning)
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
    changed = object_model_change(log, scenario)
    if changed:
        print(f"vitadrake replay: the tracked object's model changed since the recording ({changed}): the poses "
              "will differ from the live run's", file=stream)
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
    end = float(player.replay_end_time_s)
    t = 0.0
    # In steps, for the progress line; events fall at the recorded frame times whatever the steps.
    while t < end:
        t = min(end, t + PROGRESS_STEP_S)
        simulator.AdvanceTo(t)
        if progress:
            print_progress(t, end, started, stream, doing="replaying", of="s of session")
    if progress:
        stream.write("\n")
    wall = time.perf_counter() - started
    rows, times = frame_rows(estimation, context, period)
    metrics = {
        "scenario": scenario.source_file,
        "front_end": "replay",
        "session_log": str(log.path),
        "log_truncated": bool(log.truncated),
        "log_corrupt_chunks": list(log.corrupt_chunks),
        "object_model_changed": bool(changed),
        "object": scenario.objects[0].name,
        **estimate_metrics(rows, object_model, estimation.backbone_name),
        "duration_s": end,   # as the live run's: the session time its last frame's result came out
        "wall_time_s": wall,
        "real_time_factor": end / wall if wall > 0 else None,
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
    parser.add_argument("--output", default=None, help="output folder (default: replay/ beside the log); not a "
                                                           "recorded session's folder")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    output = Path(args.output) if args.output else Path(args.log).resolve().parent / "replay"
    made = []

    def run() -> int:
        if not Path(args.log).is_file():   # before the output folder is made for it
            raise FileNotFoundError(f"session log {args.log} does not exist")
        made.append(check_output(output))
        metrics = replay_session(args.log, output, progress=not args.quiet)
        made.clear()   # written: kept
        print_summary(metrics, sys.stdout)
        print(f"replayed {metrics['duration_s']:.2f} s of session in {metrics['wall_time_s']:.2f} s "
              f"(x{metrics['real_time_factor']:.1f} real time)")
        print(f"wrote {output / 'metrics.json'}, {output / 'trajectory.npz'}, {output / 'recording.html'}")
        return 0

    # SIGTERM ends a replay as Ctrl-C does. The outputs are written only at the end: an interrupted
    # replay writes none (the log is only read, so nothing of the session is lost).
    with terminating_as_interrupt():
        code = run_reporting_errors("vitadrake replay", run,
                                    interrupted_note=f"nothing written to {output}/ (the log is unchanged)")
    if made and made[0]:
        try:
            output.rmdir()   # made for a replay that did not finish, and empty
        except OSError:
            pass
    return code


if __name__ == "__main__":
    sys.exit(main())

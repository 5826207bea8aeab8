"""``vitadrake run``: the hardware station in real time, recorded, with the devices' status shown.

    vitadrake run --scenario diagrams/hardware.yaml [--duration SECONDS] [--output DIR]

Builds one Diagram: the hardware front end (vitadrake.hardware.front_end: UR arms over ur_rtde, Ability
Hands over pyserial, the RealSense camera, and the FrameSampler that hands the estimator one consistent
frame per camera period), the scenario's backbone and the ViTa-Zero estimator behind the station's seam
(``vitadrake.station.add_estimation``), and a SessionRecorder that writes every estimator input
(images, joint angles, taxel values, times, calibration, the scenario) and each frame's estimate (the
pose, its source, how well touch determines it) to ``OUTPUT/session.mcap``. The
Simulator is paced at real time (``set_target_realtime_rate(1.0)``): the camera drives the backbone at
``estimator.period_s``, the arm receivers and hand drivers run at their own periods.

Before the first frame every device is read until it has given a sample (read-only traffic only), so
that the first frame is a measurement; a device that gives none within ``hardware.first_sample_timeout_s``
is an error naming its scenario field, and the empty log is removed again.

Every ``hardware.status_period_s`` a status line shows frames, dropped and late camera frames, and per
arm and hand its samples, faults and reconnects. The run advances to frame instants only (the period's
multiples: there every earlier tick has been recorded with its estimate and sampled into the episode
log, and the next has not begun), so session.mcap and trajectory.npz hold the same frames: the whole
frames up to the first frame instant at or after the duration, or, after Ctrl-C or SIGTERM, up to the
next frame instant (the signal only asks; a second one stops at once). Then the log is closed
in a ``finally`` -- an interrupted run keeps every frame up to the interruption -- and the episode
outputs are written as ``vitadrake simulate`` writes them (metrics.json without accuracy figures: there
is no ground truth; trajectory.npz; recording.html, the Meshcat recording of the estimate), with the
devices' final status in metrics.json.

With ``hardware.virtual: true`` (``diagrams/hardware_virtual.yaml``) the virtual devices
(vitadrake.hardware.virtual.devices) are started first and the station runs against them, through the
same ur_rtde and pyserial code paths.

Nothing here moves a robot unless the scenario sets ``hardware.allow_motion: true`` (see
vitadrake.hardware.front_end).
"""

import argparse
import contextlib
import copy
import dataclasses
import math
import sys
import time
from pathlib import Path

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource

from vitadrake.hardware.config import validate_hardware
from vitadrake.hardware.front_end import HardwareHandles, add_hardware_front_end
from vitadrake.replay.front_end import connect_initial_pose, object_model_fingerprint, tracked_object_model
from vitadrake.user_errors import (
    INPUT_ERRORS,
    SIGTERM_INTERRUPT,
    run_all,
    run_reporting_errors,
    stopping_at_a_boundary,
    terminating_as_interrupt,
)
from vitadrake.viz.recording import finish_recording, frame_where_the_object_starts, start_recording

LOG_NAME = "session.mcap"


def start_meshcat(scenario):
    """A Meshcat bound to ``hardware.meshcat_host`` (localhost unless the scenario says otherwise)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    return Meshcat(MeshcatParams(host=scenario.hardware.meshcat_host))


def scenario_yaml(scenario) -> str:
    from pydrake.common.yaml import yaml_dump_typed

    return yaml_dump_typed(scenario)


@dataclasses.dataclass
class HardwareStation:
    """What ``build_hardware_station`` made."""

    diagram: object
    scenario: object
    handles: HardwareHandles
    estimation: object
    object_model: object
    robot_model: object
    recorder: object = None
    meshcat: object = None

    def close(self) -> None:
        """Closes the log first (so it is complete whatever the devices do), then the devices (even when
        closing the log failed)."""
        run_all(*([self.recorder.close] if self.recorder is not None else []), self.handles.close)


@contextlib.contextmanager
def naming_the_file(path):
    """An OSError raised without a file name (a write on a full disk: "[Errno 28] No space left on
    device") re-raised naming ``path``, so the user knows which output failed."""
    try:
        yield
    except OSError as error:
        if error.filename is not None:
            raise
        raise OSError(error.errno, f"{error.strerror or error}: {path}") from error


def build_hardware_station(scenario, output_dir=None, camera_source=None, meshcat=None, serial_opener=None,
                           log_scenario=None) -> HardwareStation:
    """The hardware station of ``scenario`` (its ``hardware`` section resolved: real or virtual device
    addresses). With ``output_dir`` and ``hardware.log.enabled`` it records into ``output_dir/session.mcap``
    (an existing log there is an error, never overwritten); ``log_scenario`` is the scenario written
    into the log (default ``scenario``)."""
    from vitadrake.replay.log_recorder import SessionRecorder
    from vitadrake.replay.log_writer import SessionLogWriter
    from vitadrake.scenario import validate_scenario
    from vitadrake.station import add_estimation, robot_model_of

    validate_scenario(scenario)
    hw = validate_hardware(scenario)
    record = output_dir is not None and hw.log.enabled
    if hw.camera is None and scenario.backbone.name != "synthetic":
        raise ValueError(f"scenario field 'hardware.camera': the {scenario.backbone.name} backbone needs the camera's "
                         "images; the hardware section has no camera")
    if record and hw.camera is None:
        raise ValueError("scenario field 'hardware.camera': a recorded session needs the camera (the log holds "
                         "its images); set hardware.log.enabled: false to run without one")
    robot_model = robot_model_of(scenario)
    object_model = tracked_object_model(scenario)
    builder = DiagramBuilder()
    ports, handles = add_hardware_front_end(builder, scenario, robot_model, camera_source, serial_opener)
    recorder = None
    try:
        estimation = add_estimation(builder, scenario, ports, object_model, robot_model, meshcat)
        connect_initial_pose(builder, scenario, estimation.backbone)
        if record:
            out = Path(output_dir)
            out.mkdir(parents=True, exist_ok=True)
            writer = SessionLogWriter(out / LOG_NAME, chunk_size_bytes=hw.log.chunk_size_bytes,
                                      flush_interval_s=hw.log.flush_interval_s, compression=hw.log.compression,
                                      fsync=hw.log.fsync)
            source = (log_scenario or scenario).source_file
            recorder = builder.AddSystem(SessionRecorder(
                writer, scenario.estimator.period_s, ports.camera_info, robot_model.position_names(),
                robot_model.num_taxels(), scenario_yaml(log_scenario or scenario),
                metadata={"front_end": "hardware", "virtual": bool(hw.virtual), "scenario_file": source or "",
                          # replay warns when the model it tracks is not this one (its poses then differ)
                          "object_model": object_model_fingerprint(scenario)},
                estimate=True))
            for name in ("color_image", "depth_image", "robot_positions", "taxel_values"):
                builder.Connect(getattr(ports, name), recorder.GetInputPort(name))
            # Each frame's estimate too (pose, pose source, how well touch determines it).
            builder.Connect(estimation.estimator.GetOutputPort("frame_result"), recorder.GetInputPort("frame_result"))
            x_wc = builder.AddNamedSystem("recorded_X_WC", ConstantValueSource(AbstractValue.Make(ports.X_WC)))
            builder.Connect(x_wc.get_output_port(), recorder.GetInputPort("X_WC"))
        diagram = builder.Build()
    except BaseException:
        if recorder is not None:
            recorder.close()
        handles.close()
        raise
    diagram.set_name("vitadrake_hardware_station")
    return HardwareStation(diagram, scenario, handles, estimation, object_model, robot_model, recorder, meshcat)


def run_session(scenario, output_dir, duration_s: float | None = None, devices=None, stream=sys.stdout,
                on_status=None, html: bool = True) -> dict:
    """Runs the hardware station of ``scenario`` in real time for ``duration_s`` (default
    ``scenario.duration_s``), recording into ``output_dir`` and writing the episode outputs there; returns
    the metrics. ``devices``: running VirtualDevices to use (default: started here when
    ``hardware.virtual``). ``on_status(t, station, context)`` is called with every status line.
    KeyboardInterrupt ends the run early; the outputs up to then are kept and written."""
    from pydrake.systems.analysis import Simulator

    from vitadrake.eval.episode import estimate_metrics, frame_rows, write_episode_files

    hw = validate_hardware(scenario)
    duration = float(scenario.duration_s if duration_s is None else duration_s)
    if not (duration > 0 and duration < float("inf")):
        raise ValueError(f"--duration: expected a positive number of seconds, got {duration}")
    log_path = Path(output_dir) / LOG_NAME
    if hw.log.enabled and log_path.exists():   # before any device starts; a recorded session is never replaced
        raise FileExistsError(f"--output: {log_path} already exists (a recorded session is never overwritten); "
                              "choose another output folder")
    own_devices = devices is None and hw.virtual
    live = scenario
    station = None
    started_devices = None   # the VirtualDevices to close here (started here)
    try:
        if own_devices:
            from vitadrake.hardware.virtual.devices import VirtualDevices

            print("starting the virtual devices (simulating the scenario's task first when it is not cached)",
                  file=sys.stderr, flush=True)
            devices = started_devices = VirtualDevices(scenario, progress=True)
            devices.start()
        if devices is not None:
            live = copy.deepcopy(scenario)
            live.source_file = scenario.source_file
            live.hardware = devices.hardware
            for arm in live.hardware.arms:
                print(f"virtual UR5e of robot {arm.robot} on {arm.host}", file=stream)
            for hand in live.hardware.hands:
                print(f"virtual Ability Hand of robot {hand.robot} on {hand.serial_port} -> "
                      f"{devices.hands[hand.robot].port_path}", file=stream)
        meshcat = start_meshcat(scenario) if (html or scenario.meshcat) else None
        if meshcat is not None and scenario.meshcat:
            print(f"Meshcat: {meshcat.web_url()}", file=sys.stderr)
        station = build_hardware_station(live, output_dir, devices.camera_source if devices else None, meshcat,
                                         log_scenario=scenario)
        simulator = Simulator(station.diagram)
        simulator.set_target_realtime_rate(1.0)
        context = simulator.get_mutable_context()
        period = scenario.estimator.period_s
        if meshcat is not None:
            frame_where_the_object_starts(meshcat, scenario, station.object_model)
            start_recording(meshcat, period)
        # Every device's first sample before the first frame (the one latched at initialization), so that
        # frame 0 is a measurement; a device that gives none is an error naming it (nothing moves here).
        station.handles.wait_for_first_samples(context, station.scenario.hardware, hw.first_sample_timeout_s)
        simulator.Initialize()
        if devices is not None:
            devices.start_clock()
        interrupted = False
        started = time.perf_counter()
        # The loop stops only at frame instants (multiples of the period, as Drake computes its periodic
        # event times): there every tick before has run and been published -- its row sampled, its frame
        # recorded -- and the one due then has not started, so the log and trajectory.npz hold the same
        # frames. The session runs whole frames, to the first frame instant at or after the duration.
        ticks = max(1, math.ceil(duration / period - 1e-9))
        per_step = max(1, math.floor(min(0.1, hw.status_period_s) / period + 1e-9))   # frames a step: <= 0.1 s
        k, next_status = 0, hw.status_period_s
        seen = None   # the devices' status at the last status line
        with stopping_at_a_boundary() as stop:
            try:
                while k < ticks and stop.requested is None:
                    k = min(ticks, k + per_step)
                    t = k * period
                    simulator.AdvanceTo(t)
                    if t + 1e-9 >= next_status or k == ticks:
                        while next_status <= t + 1e-9:
                            next_status += hw.status_period_s
                        now = station.handles.status(context)
                        for line in station.handles.events(seen, now):
                            print(f"t {t:6.2f} s | {line}", file=stream, flush=True)
                        seen = now
                        print(f"t {t:6.2f} s | {station.handles.status_line(context)}", file=stream, flush=True)
                        if on_status is not None:
                            on_status(t, station, context)
            except KeyboardInterrupt as error:   # a second Ctrl-C or SIGTERM: at once, wherever the run is
                interrupted = "SIGTERM" if error.args == SIGTERM_INTERRUPT else "SIGINT"
            # The first Ctrl-C or SIGTERM (under terminating_as_interrupt) stops the loop at its next frame
            # instant, within a step (0.1 s of session time).
            interrupted = interrupted or stop.requested or False
        if interrupted:
            what = "terminated (SIGTERM)" if interrupted == "SIGTERM" else "interrupted"
            print(f"{what} at t = {context.get_time():.2f} s; closing the log", file=stream, flush=True)
        wall = time.perf_counter() - started
        frames = station.recorder.writer.frames_written if station.recorder is not None else 0
        if station.recorder is not None:
            with naming_the_file(log_path):
                station.recorder.close()   # before anything else can fail: the log is complete
        rows, times = frame_rows(station.estimation, context, period)
        reached = float(context.get_time())
        metrics = {
            "scenario": scenario.source_file,
            "front_end": "hardware",
            "virtual": bool(hw.virtual),
            "object": scenario.objects[0].name,
            **estimate_metrics(rows, station.object_model, station.estimation.backbone_name),
            "duration_s": reached,
            "wall_time_s": wall,
            "real_time_factor": reached / wall if wall > 0 else None,
            "interrupted": bool(interrupted),
            "interrupted_by": interrupted or None,
            "session_log": str(log_path) if station.recorder is not None else None,
            "frames_recorded": frames,
            "devices": station.handles.status(context),
        }
        recording = None
        if meshcat is not None:
            recording = finish_recording(meshcat)
        with naming_the_file(output_dir):
            write_episode_files(output_dir, metrics, rows, times, recording)
    except BaseException:
        # The error that stopped the run is the one reported; cleanup still runs to its end (a second
        # Ctrl-C in it stops one step, not the rest).
        with contextlib.suppress(BaseException):
            _close(station, started_devices)
        with contextlib.suppress(BaseException):
            _remove_if_no_frame(station, log_path)
        raise
    _close(station, started_devices)
    return metrics


def _remove_if_no_frame(station, log_path: Path) -> None:
    """Removes the log this run made when it holds no frame (the run stopped before its first: a device
    that gave no sample, an interruption while waiting), so that the output folder can be used again."""
    recorder = station.recorder if station is not None else None
    if recorder is not None and recorder.writer.closed and recorder.writer.frames_written == 0:
        log_path.unlink(missing_ok=True)


def _close(station, devices) -> None:
    """The log, then the devices, then the virtual devices and their temporary folder: each even when
    an earlier one raised."""
    run_all(*([station.close] if station is not None else []), *([devices.close] if devices is not None else []))


def main(argv=None) -> int:
    from vitadrake.eval.episode import print_summary
    from vitadrake.scenario import load_scenario

    parser = argparse.ArgumentParser(prog="vitadrake run", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", required=True, help="scenario YAML with a hardware section "
                                                          "(e.g. diagrams/hardware.yaml, diagrams/hardware_virtual.yaml)")
    parser.add_argument("--scenario-name", help="which scenario of a file that holds several")
    parser.add_argument("--scenario-text", default="{}", help="YAML overrides applied on top")
    parser.add_argument("--duration", type=float, default=None, help="seconds to run (default: the scenario's duration_s)")
    parser.add_argument("--output", default=None,
                        help="output folder (default ./vitadrake_session_<date>-<time>); session.mcap must not exist in it")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    output = Path(args.output or time.strftime("vitadrake_session_%Y%m%d-%H%M%S"))

    def run() -> int:
        scenario = load_scenario(args.scenario, args.scenario_name, args.scenario_text)
        hw = validate_hardware(scenario)
        print(f"vitadrake run: {args.scenario} ({len(hw.arms)} arms, {len(hw.hands)} hands, "
              f"{'a virtual camera' if hw.virtual else 'a camera' if hw.camera else 'no camera'}, allow_motion={hw.allow_motion}, "
              f"virtual={hw.virtual}) -> {output}/", file=sys.stderr)
        metrics = run_session(scenario, output, args.duration)
        print_summary(metrics, sys.stdout)
        print(f"{metrics['duration_s']:.2f} s in {metrics['wall_time_s']:.2f} s wall (x{metrics['real_time_factor']:.2f} "
              f"real time){', interrupted' if metrics['interrupted'] else ''}; {metrics['frames_recorded']} frames recorded")
        written = ([metrics["session_log"]] if metrics["session_log"] else []) + [
            str(output / name) for name in ("metrics.json", "trajectory.npz", "recording.html")]
        print(f"wrote {', '.join(written)}")
        return 0

    def kept() -> str:
        # An interruption outside the station's loop (while the virtual devices' task is simulated, or a
        # second Ctrl-C while the run shuts down): the devices are closed by then.
        log = output / LOG_NAME
        return (f"the session log up to the interruption is kept in {log}" if log.is_file()
                else "nothing was recorded")

    # A device that cannot be reached (ur_rtde's, librealsense's RuntimeError, raised as OSError naming
    # the scenario field) and a missing pyrealsense2 (ImportError) are the user's setting, not a bug.
    # SIGTERM (a scheduler's, `timeout`'s) ends the run as Ctrl-C does: the log closed, the outputs written.
    with terminating_as_interrupt():
        return run_reporting_errors("vitadrake run", run, INPUT_ERRORS + (ImportError,), interrupted_note=kept)


if __name__ == "__main__":
    sys.exit(main())

"""The hardware station against the virtual devices of diagrams/hardware_virtual.yaml, through the real
ur_rtde (RTDE receive / control) and pyserial clients:

* values: every joint angle and FSR value at the estimator's ports and in the session log is exactly
  one the virtual devices emitted (arm samples bit for bit; hand joints after the wire's int16
  quantization, with the four-bar distal joints); a replay of the log reproduces the live run's poses;
* motion: the default configuration builds no commander and sends the arms no script and the hands no
  motion command; allow_motion builds the commanders (so that check can fail);
* faults: garbage, truncated frames and bad checksums on a hand's stream, a hand that disconnects and
  comes back, an RTDE server that stops and comes back: the station keeps running, counts each
  fault, reconnects, and the log holds every frame before and after;
* an interrupted ``vitadrake run`` (SIGINT) keeps a complete log of everything up to the interruption;
* the DepthTracker's exclude_robot reads the robots' mask rendered from the measured joints, and it lies
  on the robot's pixels in the camera's depth image.

The arms serve on 127.0.0.21-.24 and .41-.42 (other test files use .1, .2, .5, .9). No timing is asserted.
"""

import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import sigint_default
from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.hardware.ability_hand_driver import joint_positions_from_actuated
from vitadrake.hardware.config import validate_hardware
from vitadrake.hardware.frame_sampler import position_map
from vitadrake.hardware.run import build_hardware_station, run_session
from vitadrake.hardware.serial_link import ReconnectingSerial
from vitadrake.hardware.virtual.ability_hand import JOINT_LIMITS
from vitadrake.hardware.virtual.devices import VirtualDevices
from vitadrake.paths import diagrams_dir
from vitadrake.replay import SessionLog
from vitadrake.scenario import load_scenario
from vitadrake.station import robot_model_of

SCENARIO = diagrams_dir() / "hardware_virtual.yaml"


def virtual_scenario(hosts=("127.0.0.21", "127.0.0.22"), extra=""):
    arms = ", ".join(f"{{robot: {r}, host: {h}}}" for r, h in zip(("right", "left"), hosts))
    return load_scenario(SCENARIO, None, f"{{hardware: {{arms: [{arms}]{extra}}}}}")


def wire_hand_joints(actuated) -> np.ndarray:
    """The ten joint angles the driver reports for actuated angles the virtual hand holds."""
    clamped = [min(max(float(q), lo), hi) for q, (lo, hi) in zip(actuated, JOINT_LIMITS)]
    return joint_positions_from_actuated([ahp.counts_to_rad(ahp.rad_to_counts(q)) for q in clamped])


class Emitted:
    """The sets of values the virtual devices can emit, per robot, as exact tuples."""

    def __init__(self, drive, scenario):
        self.arm = {r: {tuple(row) for row in q} for r, q in drive.arm_q.items()}
        self.hand = {r: {tuple(wire_hand_joints(row)) for row in q} for r, q in drive.hand_q.items()}
        self.fsr = {r: {tuple(float(v) for v in row) for row in f} for r, f in drive.fsr.items()}
        self.arm_idx, self.hand_idx = (dict(m) for m in position_map(robot_model_of(scenario), scenario.robots))
        self.names = [r.name for r in scenario.robots]

    def check(self, q, taxels, seen=None):
        """Asserts every value is one emitted; records which (for counting distinct values)."""
        for k, r in enumerate(self.names):
            arm = tuple(np.asarray(q)[self.arm_idx[r]])
            hand = tuple(np.asarray(q)[self.hand_idx[r]])
            fsr = tuple(float(v) for v in np.asarray(taxels)[30 * k:30 * k + 30])
            assert arm in self.arm[r], f"arm {r}: {arm} is no sample the virtual UR emitted"
            assert hand in self.hand[r], f"hand {r}: {hand} is not what the virtual hand emitted"
            assert fsr in self.fsr[r], f"FSR {r}: {fsr} is not what the virtual hand emitted"
            if seen is not None:
                seen.setdefault(r, set()).add((arm, hand, fsr))


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A 3 s session of the station against the virtual devices, the estimator's inputs read at each
    status line, and the devices' state afterwards."""
    scenario = virtual_scenario()
    out = tmp_path_factory.mktemp("live")
    at_estimator = []

    def on_status(t, station, context):
        est = station.estimation.estimator
        c = est.GetMyContextFromRoot(context)
        at_estimator.append((np.array(est.GetInputPort("robot_positions").Eval(c)),
                             np.array(est.GetInputPort("taxel_values").Eval(c))))

    with VirtualDevices(scenario) as devices:
        metrics = run_session(scenario, out, duration_s=3.0, devices=devices, on_status=on_status,
                              stream=io.StringIO())
        ur = {r: devices.ur_state(r) for r in devices.arms}
        hands = {r: (h.commands_received, h.refused_motion_commands) for r, h in devices.hands.items()}
        emitted = Emitted(devices.drive, scenario)
    return {"scenario": scenario, "out": out, "metrics": metrics, "at_estimator": at_estimator, "ur": ur,
            "hands": hands, "emitted": emitted}


def test_values_arrive_unchanged_at_the_estimator_and_in_the_log(live_run):
    emitted = live_run["emitted"]
    assert len(live_run["at_estimator"]) == 3
    for q, taxels in live_run["at_estimator"]:
        emitted.check(q, taxels)
    log = SessionLog(live_run["out"] / "session.mcap")
    assert not log.truncated and len(log) == live_run["metrics"]["frames_recorded"] >= 80
    seen = {}
    for frame in log:   # frame 0 too: the station waits for every device's first sample before it
        emitted.check(frame.robot_positions, frame.taxel_values, seen)
    # The devices played the task: the grasping arm's joints changed from frame to frame. (How many
    # distinct states arrive depends on the CPU the controller's process gets: 10-12 of ~90 frames with
    # the suite's other worker running a simulation beside it, over 20 alone.)
    assert len({arm for arm, _, _ in seen["right"]}) >= 8
    s = live_run["metrics"]["devices"]
    assert all(a["samples"] > 100 and a["disconnects"] == 0 for a in s["arms"].values())
    assert all(h["replies"] > 100 and h["bad_frames"] == 0 for h in s["hands"].values())
    assert s["camera"]["frames"] > 30


def test_the_log_carries_each_frames_estimate(live_run):
    """session.mcap and trajectory.npz hold the same frames: frame k records the estimator's output
    computed from frame k's inputs -- the pose source, constrained directions, touch singular values and
    pose of row k of trajectory.npz (sampled one period after the frame, when the result came out)."""
    log = SessionLog(live_run["out"] / "session.mcap")
    live = np.load(live_run["out"] / "trajectory.npz")
    assert log.has_estimate and len(log) == len(live["time"]) == live_run["metrics"]["frames"]
    assert np.allclose(live["time"], log.frame_times_s + log.period_s, rtol=0, atol=1e-12)
    estimates = log.estimates
    names = [str(n) for n in live["pose_source_names"]]
    assert [names.index(e.pose_source) for e in estimates] == live["pose_source"].tolist()
    assert [e.constrained_directions for e in estimates] == live["constrained_directions"].tolist()
    assert [e.pose_valid for e in estimates] == live["pose_valid"].tolist()
    assert np.array_equal([e.touch_singular_values[-1] for e in estimates], live["touch_sigma_min"])
    for e, X in zip(estimates, live["X_refined"]):
        if e.pose_valid:
            assert np.array_equal(e.X_WO.GetAsMatrix4(), X)
    assert sum(e.pose_valid for e in estimates) > 0.5 * len(estimates)


def test_default_configuration_sends_no_motion(live_run):
    for robot, state in live_run["ur"].items():
        counters = state["counters"]
        assert counters["scripts_received"] == 0 and counters["control_scripts"] == 0, robot
        assert counters["commands"] == 0 and state["following_trajectory"], robot
        assert counters["rtde_connections"] >= 1
    for robot, (commands, refused) in live_run["hands"].items():
        assert commands > 100 and refused == 0, robot


def test_replay_reproduces_the_live_run(live_run, tmp_path):
    from vitadrake.replay.run import replay_session

    metrics = replay_session(live_run["out"] / "session.mcap", tmp_path, html=False)
    live = np.load(live_run["out"] / "trajectory.npz")
    replay = np.load(tmp_path / "trajectory.npz")
    assert np.array_equal(live["time"], replay["time"]) and len(live["time"]) >= 80
    assert np.array_equal(live["X_refined"], replay["X_refined"], equal_nan=True)
    assert np.array_equal(live["X_visual"], replay["X_visual"], equal_nan=True)
    for key in ("backbone_state", "active_taxels", "feasible", "refined"):
        assert np.array_equal(live[key], replay[key]), key
    assert np.isfinite(live["X_refined"][:, 0, 0]).sum() > 0.5 * len(live["time"])   # the tracker had a pose
    assert metrics["frames"] == live_run["metrics"]["frames"]


def test_motion_only_with_allow_motion(monkeypatch):
    import vitadrake.hardware.ur_rtde_commander as commander_module

    scenario = virtual_scenario(extra=", allow_motion: true")
    with VirtualDevices(scenario) as devices:
        live = load_scenario(SCENARIO, None, "{}")
        live.hardware = devices.hardware
        live.hardware.allow_motion = False

        class Refuse:
            def __init__(self, *args, **kwargs):
                raise AssertionError("a commander was built without allow_motion")

        with monkeypatch.context() as m:
            m.setattr(commander_module, "UrRtdeCommander", Refuse)
            station = build_hardware_station(live, camera_source=devices.camera_source)
            assert station.handles.commanders == {}
            assert all(not d.allow_motion for d in station.handles.drivers.values())
            station.close()
        live.hardware.allow_motion = True
        station = build_hardware_station(live, camera_source=devices.camera_source)
        try:
            assert set(station.handles.commanders) == {"right", "left"}
            assert all(d.allow_motion for d in station.handles.drivers.values())
            assert all(devices.ur_state(r)["counters"]["control_scripts"] == 1 for r in ("right", "left"))
        finally:
            station.close()


def test_faults_are_counted_and_recovered(tmp_path):
    scenario = virtual_scenario()
    marks = {}

    def on_status(t, station, context):
        if abs(t - 1.0) < 1e-6:
            marks["before"] = station.handles.status(context)
            devices.stop_rtde("right")
            devices.inject_hand_faults("left", ["garbage", "truncated", "bad_checksum", "garbage"])
            devices.restart_hand("right", down_s=0.3)
        elif abs(t - 2.0) < 1e-6:
            marks["during"] = station.handles.status(context)
            devices.start_rtde("right")

    with VirtualDevices(scenario) as devices:
        metrics = run_session(scenario, tmp_path, duration_s=5.0, devices=devices, on_status=on_status,
                              stream=io.StringIO(), html=False)
        faults_sent = dict(devices.hands["left"].faults_sent)
        emitted = Emitted(devices.drive, scenario)
    end = metrics["devices"]
    assert metrics["duration_s"] == pytest.approx(5.0) and not metrics["interrupted"]
    arm = end["arms"]["right"]
    assert arm["disconnects"] >= 1 and arm["reconnects"] >= 1 and arm["connected"]
    assert arm["samples"] > marks["during"]["arms"]["right"]["samples"]          # data flows again
    assert end["arms"]["left"]["disconnects"] == 0
    left = end["hands"]["left"]
    assert faults_sent == {"garbage": 2, "truncated": 1, "bad_checksum": 1}
    assert left["frame_errors"].get("garbage", 0) >= 2
    assert left["frame_errors"].get("bad_length", 0) >= 1                        # the truncated frame
    assert left["frame_errors"].get("bad_checksum", 0) >= 1
    right = end["hands"]["right"]
    assert right["disconnects"] >= 1 and right["reconnects"] >= 1 and right["connected"]
    assert right["replies"] > marks["during"]["hands"]["right"]["replies"]       # replies after the reconnect
    log = SessionLog(tmp_path / "session.mcap")
    times = np.array([f.time_s for f in log])
    period = scenario.estimator.period_s
    assert np.allclose(np.diff(times), period) and times[-1] == pytest.approx(5.0, abs=period)
    # While the right arm's RTDE server was down (1 s, longer than the sampler's unmeasured_after_s),
    # its joints are NaN, never its last sample passed off as a measurement; every other value was emitted.
    right = emitted.arm_idx["right"]
    # (Not frame 0: the station waits for every device's first sample before it.)
    unmeasured = [f for f in log if np.isnan(f.robot_positions[right]).all()]
    # Until the receiver's next attempt after the restart at 2 s: one per reconnect_interval_s (1 s) of
    # host time, which a loaded machine stretched past 3 s of session time once in a clean-clone run.
    interval = next(a.reconnect_interval_s for a in scenario.hardware.arms if a.robot == "right")
    assert len(unmeasured) > 1 and all(1.0 < f.time_s < 2.0 + 2 * interval for f in unmeasured), \
        [f.time_s for f in unmeasured[-3:]]
    assert len(unmeasured) == end["frames"]["unmeasured_arm_frames"]["right"]
    skipped = {f.index for f in unmeasured}
    for frame in log:
        if frame.index not in skipped:
            emitted.check(frame.robot_positions, frame.taxel_values)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_interrupted_run_keeps_its_log(tmp_path, sig):
    """Ctrl-C, and SIGTERM (a scheduler's, `timeout`'s) the same way: the log closed, the outputs
    written, the devices' status kept, the virtual devices' temporary folder removed."""
    out = tmp_path / "session"
    text = "{hardware: {arms: [{robot: right, host: 127.0.0.41}, {robot: left, host: 127.0.0.42}]}}"
    proc = subprocess.Popen([sys.executable, "-m", "vitadrake.cli", "run", "--scenario", str(SCENARIO),
                             "--scenario-text", text, "--duration", "60", "--output", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
    lines = []
    try:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("t   2.00 s"):
                proc.send_signal(sig)   # to the station only
                break
        rest, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err[-3000:]
    assert ("interrupted at t =" if sig == signal.SIGINT else "terminated (SIGTERM) at t =") in rest
    assert "Traceback" not in err
    log = SessionLog(out / "session.mcap")      # closed in the finally: a complete MCAP
    metrics = json.loads((out / "metrics.json").read_text())
    assert not log.truncated and metrics["interrupted"] and metrics["interrupted_by"] == sig.name
    assert set(metrics["devices"]["hands"]) == {"right", "left"}
    workdir = re.search(r" on (\S+)/hand_right ->", "".join(lines)).group(1)
    assert not os.path.exists(workdir)
    # Stopped at a frame instant at or after the 2 s status line: the last frame is the tick before it.
    assert len(log) == metrics["frames_recorded"] == metrics["frames"] and metrics["duration_s"] >= 2.0 - 1e-9
    assert log.end_time_s == pytest.approx(metrics["duration_s"] - log.period_s)
    times = np.array([f.time_s for f in log])
    assert np.allclose(np.diff(times), log.period_s)   # every frame up to the interruption
    assert (out / "trajectory.npz").is_file()


def test_reconnecting_serial_reopens_the_same_path():
    class Port:
        def __init__(self):
            self.fail = False

        @property
        def in_waiting(self):
            return 0

        def write(self, data):
            if self.fail:
                raise OSError(5, "Input/output error")
            return len(data)

        def read(self, n):
            return b""

        def close(self):
            pass

    ports, available = [], [True]

    def opener(path, baud):
        if not available[0]:
            raise FileNotFoundError(2, "No such file", path)
        ports.append(Port())
        return ports[-1]

    link = ReconnectingSerial("/dev/hand", 460800, reopen_interval_s=0.01, opener=opener)
    assert link.write(b"x") == 1
    ports[-1].fail, available[0] = True, False
    assert link.write(b"x") == 0 and not link.connected and link.disconnects == 1
    time.sleep(0.02)
    assert link.read(1) == b"" and link.failed_opens == 1
    available[0] = True
    time.sleep(0.02)
    assert link.write(b"x") == 1 and link.connected and link.reconnects == 1 and len(ports) == 2
    with pytest.raises(OSError, match="/dev/missing"):
        ReconnectingSerial("/dev/missing", 460800, opener=lambda p, b: (_ for _ in ()).throw(OSError("gone")))


@pytest.mark.parametrize("text, field", [
    ("{hardware: {arms: [{robot: nobody, host: 127.0.0.2}]}}", "hardware.arms[0].robot"),
    ("{hardware: {hands: [{robot: right}]}}", "hardware.hands"),
    ("{hardware: {arms: [{robot: right, host: 10.0.0.2}, {robot: left, host: 127.0.0.3}]}}", "hardware.arms[0].host"),
    ("{hardware: {hands: [{robot: right, period_s: 0.5}, {robot: left}]}}", "hardware.hands[0].period_s"),
    ("{hardware: {camera: {robot_mask_margin_px: -1}}}", "hardware.camera.robot_mask_margin_px"),
])
def test_hardware_section_errors_name_the_field(text, field):
    scenario = load_scenario(SCENARIO, None, text)
    with pytest.raises(ValueError, match=re.escape(f"'{field}")):
        validate_hardware(scenario)


def test_meshcat_binds_to_localhost_unless_the_scenario_asks_otherwise():
    from vitadrake.hardware.run import start_meshcat

    assert start_meshcat(virtual_scenario()).web_url().startswith("http://localhost:")
    other = virtual_scenario(extra=", meshcat_host: 127.0.0.1")
    assert start_meshcat(other).web_url().startswith("http://127.0.0.1:")


def test_a_missing_serial_port_is_an_error_naming_the_field():
    scenario = load_scenario(diagrams_dir() / "hardware.yaml", None,
                             "{hardware: {hands: [{robot: right, serial_port: /dev/vitadrake-no-such-port}, "
                             "{robot: left, serial_port: /dev/vitadrake-no-such-port-either}]}}")
    with pytest.raises(OSError, match=re.escape("'hardware.hands[0].serial_port'") + ".*vitadrake-no-such-port"):
        build_hardware_station(scenario)


def test_a_station_without_camera_is_an_error_naming_the_field():
    scenario = load_scenario(diagrams_dir() / "hardware.yaml", None, "{hardware: {camera: null}}")
    with pytest.raises(ValueError, match=re.escape("'hardware.camera'")):
        build_hardware_station(scenario)


def test_exclude_robot_on_hardware_masks_the_robots_pixels_from_the_measured_joints(tmp_path):
    """With the DepthTracker's exclude_robot on, the hardware front end renders the robots' mask from
    the measured joints at the calibrated X_WC: the tracker reads it, and on its pixels the robot
    model's depth is the depth the (virtual) RealSense measured, so the mask lies on the robot's real
    pixels. A replay renders the same mask from the recorded joints and reproduces the live run."""
    from vitadrake.replay.run import replay_session

    scenario = load_scenario(SCENARIO, None, "{hardware: {arms: [{robot: right, host: 127.0.0.23}, "
                             "{robot: left, host: 127.0.0.24}]}, "
                             "backbone: {name: depth_tracker, parameters: {exclude_robot: true}}}")
    seen = []

    def on_status(t, station, context):
        backbone = station.estimation.backbone
        c = backbone.GetMyContextFromRoot(context)
        mask = backbone.GetInputPort("robot_mask").Eval(c).data[:, :, 0] > 0
        measured = np.array(backbone.GetInputPort("depth_image").Eval(c).data[:, :, 0], dtype=float)
        model_camera = station.diagram.GetSubsystemByName("robot_mask_camera")
        model = np.array(model_camera.depth_image_32F_output_port().Eval(
            model_camera.GetMyContextFromRoot(context)).data[:, :, 0], dtype=float)
        seen.append((t, mask, measured, model))

    with VirtualDevices(scenario) as devices:
        run_session(scenario, tmp_path, duration_s=3.0, devices=devices, on_status=on_status, stream=io.StringIO())
    assert len(seen) == 3
    t, mask, measured, model = seen[-1]
    assert mask.sum() > 5000, f"{mask.sum()} robot pixels at t = {t} s"   # the arm fills a quarter of the image
    on = mask & np.isfinite(model) & np.isfinite(measured) & (measured > 0)
    close = np.abs(measured[on] - model[on]) < 0.01
    # The few that differ: where the object hides the hand, and the depth camera's noise.
    assert on.sum() > 5000 and close.mean() > 0.95, (on.sum(), close.mean())   # measured: 16004, 0.998
    off = ~mask & np.isfinite(model)
    assert off.sum() == 0   # the model renders nowhere the mask does not cover

    live = np.load(tmp_path / "trajectory.npz")
    replay_session(tmp_path / "session.mcap", tmp_path / "replay", html=False)
    replay = np.load(tmp_path / "replay" / "trajectory.npz")
    assert np.array_equal(live["X_visual"], replay["X_visual"], equal_nan=True)
    assert np.isfinite(live["X_visual"][:, 0, 0]).sum() > 0.5 * len(live["time"])

"""``vitadrake run``'s session on fake devices, in-process and fast: diagrams/hardware.yaml with ur_rtde's
receive interface, the hands' serial ports and the RealSense replaced by fakes that answer at once
(the real UrRtdeReceiver, AbilityHandDriver and RealSenseCamera code runs on them).

* the first frame is a measurement: the station reads every device until each has given a sample
  before the frame it latches at t = 0, with read-only traffic only (even with allow_motion and a
  position command connected); a device that never answers is an error naming its field and address,
  within hardware.first_sample_timeout_s, and leaves no log behind;
* session.mcap, trajectory.npz and the replay's trajectory hold the same frames, frame k's estimate
  being row k, also when SIGTERM or Ctrl-C comes in the middle of writing a frame (the session stops at
  its next frame instant, that frame written).

The object is diagrams/hardware.yaml's mug: its baked grids come from $VITADRAKE_CACHE (a first bake
takes ~25 s).
"""

import io
import threading
import time

import numpy as np
import pytest

from vitadrake.hardware import ability_hand_protocol as ahp
from vitadrake.hardware import front_end, serial_link, ur_rtde_receiver
from vitadrake.hardware.realsense_camera import RawFrame, StreamInfo
from vitadrake.hardware.run import build_hardware_station, run_session
from vitadrake.paths import diagrams_dir
from vitadrake.replay import SessionLog
from vitadrake.scenario import load_scenario

HARDWARE = diagrams_dir() / "hardware.yaml"
ARM_Q = {"192.168.1.101": [0.1, -1.2, 1.3, -1.6, -1.5, 0.2], "192.168.1.102": [-0.1, -1.4, 1.5, -1.7, -1.6, 0.0]}
HAND_Q = [0.3, 0.4, 0.5, 0.6, 0.7, -0.8]   # index, middle, ring, pinky, thumb flexor, thumb rotator (rad)
FSR = list(range(100, 130))
W, H = 64, 48


class FakeRtde:
    """ur_rtde's RTDEReceiveInterface: connected at once, a new sample every 2 ms (500 Hz)."""

    def __init__(self, host, frequency, variables):
        self.q = ARM_Q[host]
        self.t0 = time.monotonic()

    def isConnected(self):
        return True

    def getTimestamp(self):
        return round((time.monotonic() - self.t0) // 0.002 * 0.002, 6)

    def getActualQ(self):
        return list(self.q)

    def getActualQd(self):
        return [0.0] * 6

    def getActualTCPPose(self):
        return [0.4, 0.1, 0.3, 0.0, 3.1, 0.0]

    def getRobotMode(self):
        return 7

    def getSafetyMode(self):
        return 1

    def disconnect(self):
        pass


class FakeHandPort:
    """A hand's serial port: every command frame written gets a variant-1 reply at once (``silent``:
    none). ``commands`` keeps the kind of every command written."""

    def __init__(self, silent=False):
        self.silent = silent
        self.commands = []
        self._decoder = ahp.FrameDecoder("command")
        self._out = bytearray()
        self._lock = threading.Lock()

    @property
    def in_waiting(self):
        return len(self._out)

    def write(self, data):
        for payload in self._decoder.feed(bytes(data)):
            command = ahp.decode_command(payload)
            self.commands.append(command.kind)
            if not self.silent:
                with self._lock:
                    self._out += ahp.frame(ahp.encode_reply(command.header, HAND_Q, fsr=FSR))
        return len(data)

    def read(self, n=1):
        with self._lock:
            data, self._out[:] = bytes(self._out[:n]), self._out[n:]
        return data

    def close(self):
        pass


class FakeCamera:
    """A RealSense: a new 64 x 48 frame every 1/30 s from its first poll, depth 1 m."""

    def __init__(self, *args, **kwargs):
        self.t0 = None

    def start(self):
        return StreamInfo(W, H, 60.0, 60.0, W / 2, H / 2, 0.001, 30.0, "rgb8")

    def poll(self):
        if self.t0 is None:
            self.t0 = time.monotonic()
        n = int((time.monotonic() - self.t0) * 30.0) + 1
        color = np.full((H, W, 3), n % 256, np.uint8)
        return RawFrame(color, np.full((H, W), 1000, np.uint16), n, 1000.0 * n / 30.0)

    def stop(self):
        pass


class FakeDevices:
    """What the fakes saw: the hand ports by path as they were opened; ``silent``: the paths whose hand
    never replies."""

    def __init__(self):
        self.ports, self.silent = {}, set()

    def open(self, path, baud):
        self.ports[path] = FakeHandPort(silent=path in self.silent)
        return self.ports[path]


@pytest.fixture
def fake_devices(monkeypatch):
    """Every device of diagrams/hardware.yaml faked (see the module docstring)."""
    devices = FakeDevices()
    monkeypatch.setattr(serial_link, "_open_pyserial", devices.open)
    monkeypatch.setattr(ur_rtde_receiver, "probe_rtde", lambda *args, **kwargs: "")
    monkeypatch.setattr(ur_rtde_receiver, "_default_factory", FakeRtde)
    monkeypatch.setattr(front_end, "RealSenseFrameSource", FakeCamera)
    return devices


def fake_scenario(text=""):
    """diagrams/hardware.yaml, its log flushed every 0.2 s, the DepthTracker without the robots' mask
    (the fake camera sees no robot)."""
    return load_scenario(HARDWARE, None, "{hardware: {log: {flush_interval_s: 0.2}" + text + "}, "
                         "backbone: {name: depth_tracker, parameters: {exclude_robot: false}}}")


def test_the_first_frame_is_a_measurement(fake_devices, tmp_path):
    """Frame 0 (latched at initialization) holds what the devices sent, like every later frame: no NaN
    joints or FSR values, the camera's image; no device is ever counted unmeasured; and every command
    the hands were sent was read-only."""
    metrics = run_session(fake_scenario(), tmp_path, duration_s=0.3, stream=io.StringIO(), html=False)
    log = SessionLog(tmp_path / "session.mcap")
    first, second = log.frame(0), log.frame(1)
    assert first.time_s == 0.0
    assert np.all(np.isfinite(first.robot_positions)) and np.all(np.isfinite(first.taxel_values))
    assert np.array_equal(first.robot_positions, second.robot_positions)       # the devices' values
    assert sorted(first.taxel_values) == sorted(FSR + FSR)
    assert first.depth.max() == np.float32(1.0)                                  # a camera frame, not zeros
    frames = metrics["devices"]["frames"]
    assert frames["unmeasured_arm_frames"] == {} and frames["unmeasured_hand_frames"] == {}
    assert {kind for port in fake_devices.ports.values() for kind in port.commands} == {"read_only"}


def test_waiting_for_the_first_samples_never_moves_a_robot(fake_devices, monkeypatch):
    """With allow_motion and a position command at a hand driver's input, the wait before the first frame
    still sends only read-only commands (the periodic exchange would send the command: shown last) and
    never touches the arms' commanders."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import LeafSystem

    from vitadrake.hardware import ur_rtde_commander

    class Commander(LeafSystem):   # a UrRtdeCommander that connects nowhere and says when it is used
        used = []

        def __init__(self, host, allow_motion, frequency):
            super().__init__()
            self.DeclareVectorInputPort("q_command", 6)
            self.DeclareForcedPublishEvent(lambda context: Commander.used.append(host))

        def close(self):
            pass

    monkeypatch.setattr(ur_rtde_commander, "UrRtdeCommander", Commander)
    station = build_hardware_station(fake_scenario(", allow_motion: true"))
    try:
        simulator = Simulator(station.diagram)
        context = simulator.get_mutable_context()
        for driver in station.handles.drivers.values():
            driver.GetInputPort("position_command").FixValue(driver.GetMyMutableContextFromRoot(context), np.full(6, 0.5))
        waited = station.handles.wait_for_first_samples(context, station.scenario.hardware, 2.0)
        assert 0 <= waited < 2.0
        kinds = {path: list(port.commands) for path, port in fake_devices.ports.items()}
        assert all(k and set(k) == {"read_only"} for k in kinds.values()), kinds
        assert Commander.used == []
        simulator.AdvanceTo(0.0)   # the drivers' first periodic exchange: the position command goes out
        assert all(port.commands[-1] == "position" for port in fake_devices.ports.values())
    finally:
        station.close()


def test_a_device_that_never_answers_is_an_error_naming_it_and_nothing_is_recorded(fake_devices, tmp_path, capsys):
    from vitadrake.cli import main as cli_main

    scenario = fake_scenario()
    left = scenario.hardware.hands[1].serial_port
    fake_devices.silent.add(left)
    out = tmp_path / "out"
    text = ("{hardware: {first_sample_timeout_s: 0.3, log: {flush_interval_s: 0.2}}, "
            "backbone: {name: depth_tracker, parameters: {exclude_robot: false}}}")
    started = time.monotonic()
    code = cli_main(["run", "--scenario", str(HARDWARE), "--scenario-text", text, "--duration", "1", "--output", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    line = [line for line in err.splitlines() if line.startswith("vitadrake run:")][-1]
    assert f"scenario field 'hardware.hands[1].serial_port': hand left on {left} (no reply)" in line, line
    assert "no sample within 0.3 s" in line and "hardware.first_sample_timeout_s" in line and "Traceback" not in err
    assert "hands[0]" not in line and "arms[" not in line                     # the others answered
    assert not (out / "session.mcap").exists()                                # the folder can be used again
    assert time.monotonic() - started < 30


def replayed(tmp_path, log_path):
    """The replay of ``log_path``: its metrics and trajectory."""
    from vitadrake.replay.run import replay_session

    metrics = replay_session(log_path, tmp_path / "replay", html=False)
    return metrics, dict(np.load(tmp_path / "replay" / "trajectory.npz"))


def assert_same_frames(log, live, replay, period):
    """The log, the live trajectory and the replay's hold the same frames: frame k's estimate is row k of
    both (sampled one period after the frame, when its tick's result came out), and the replay's rows
    are the live rows."""
    assert len(log) == len(live["time"]) == len(replay["time"]) > 0
    assert np.allclose(live["time"], np.array(log.frame_times_s) + period, rtol=0, atol=1e-12)
    names = [str(n) for n in live["pose_source_names"]]
    for k, e in enumerate(log.estimates):
        assert (names.index(e.pose_source), e.pose_valid, e.constrained_directions) == (
            live["pose_source"][k], live["pose_valid"][k], live["constrained_directions"][k]), k
        if e.pose_valid:
            assert np.array_equal(e.X_WO.GetAsMatrix4(), live["X_refined"][k])
    for key, values in live.items():
        assert np.array_equal(values, replay[key], equal_nan=values.dtype.kind == "f"), key


def test_the_log_the_trajectory_and_the_replay_hold_the_same_frames(fake_devices, tmp_path):
    """A 1 s session at 30 Hz: 30 frames recorded, 30 rows, 30 replayed, frame for frame."""
    metrics = run_session(fake_scenario(), tmp_path, duration_s=1.0, stream=io.StringIO(), html=False)
    log = SessionLog(tmp_path / "session.mcap")
    live = dict(np.load(tmp_path / "trajectory.npz"))
    replay_metrics, replay = replayed(tmp_path, tmp_path / "session.mcap")
    assert metrics["frames_recorded"] == len(log) == metrics["frames"] == replay_metrics["frames"] == 30
    assert replay_metrics["duration_s"] == metrics["duration_s"] == 30 * log.period_s
    assert_same_frames(log, live, replay, log.period_s)


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_stops_the_session_at_a_frame_instant(fake_devices, tmp_path, monkeypatch, sig):
    """SIGTERM (as ``vitadrake run`` takes it) or Ctrl-C arriving while a frame is being written: that
    frame is written whole, the session stops at its next frame instant, and the log, the trajectory and
    the replay hold the same frames, the one being written included."""
    import os
    import signal

    from vitadrake.replay.log_writer import SessionLogWriter
    from vitadrake.user_errors import terminating_as_interrupt

    write_frame = SessionLogWriter.write_frame

    def signalled_at_frame_10(self, *args, **kwargs):
        if self.frames_written == 10:
            os.kill(os.getpid(), getattr(signal, sig))   # Python runs its handler right here
        return write_frame(self, *args, **kwargs)

    monkeypatch.setattr(SessionLogWriter, "write_frame", signalled_at_frame_10)
    stream = io.StringIO()
    ctrl_c = signal.signal(signal.SIGINT, signal.default_int_handler)   # as in a terminal (not a background job)
    try:
        with terminating_as_interrupt():
            metrics = run_session(fake_scenario(), tmp_path, duration_s=5.0, stream=stream, html=False)
    finally:
        signal.signal(signal.SIGINT, ctrl_c)
    assert metrics["interrupted_by"] == sig and metrics["duration_s"] < 1.0
    assert ("terminated (SIGTERM) at t = " if sig == "SIGTERM" else "interrupted at t = ") in stream.getvalue()
    log = SessionLog(tmp_path / "session.mcap")
    live = dict(np.load(tmp_path / "trajectory.npz"))
    assert not log.truncated and metrics["frames_recorded"] == len(log) == metrics["frames"]
    assert len(log) > 10   # the frame being written when the signal came (frame 10) too
    assert metrics["duration_s"] == pytest.approx(len(log) * log.period_s)   # stopped at a frame instant
    _, replay = replayed(tmp_path, tmp_path / "session.mcap")
    assert_same_frames(log, live, replay, log.period_s)

"""``vitadrake run`` on bad settings and interruptions, in-process and fast (no device is reached):

* a device that cannot be started (no RealSense, a recording librealsense cannot read, an arm that
  refuses the motion interface, a virtual UR whose ports are taken) is one line naming the scenario
  field, exit code 2, never a traceback;
* Ctrl-C or SIGTERM before the station runs (while the virtual devices' task is simulated) is one line,
  exit code 130 / 143;
* cleanup runs to its end whatever fails in it (a second Ctrl-C, a full disk), and a disk-full error
  names the file;
* the hardware section's fields are checked before anything starts, each error naming its field.
"""

import errno
import os
import re
import signal
import types

import pytest

from vitadrake.cli import main as cli_main
from vitadrake.hardware import front_end, realsense_camera, serial_link, ur_rtde_commander
from vitadrake.hardware.config import validate_hardware
from vitadrake.hardware.front_end import HardwareHandles
from vitadrake.hardware.run import _close, naming_the_file
from vitadrake.hardware.virtual import devices as virtual_devices
from vitadrake.paths import diagrams_dir
from vitadrake.scenario import load_scenario

HARDWARE = str(diagrams_dir() / "hardware.yaml")
VIRTUAL = str(diagrams_dir() / "hardware_virtual.yaml")


class FakePort:
    in_waiting = 0

    def write(self, data):
        return len(data)

    def read(self, n):
        return b""

    def close(self):
        pass


@pytest.fixture
def fake_serial(monkeypatch):
    monkeypatch.setattr(serial_link, "_open_pyserial", lambda path, baud: FakePort())


def run_cli(tmp_path, *args, text="{}", scenario=HARDWARE):
    return cli_main(["run", "--scenario", scenario, "--scenario-text", text, "--duration", "1",
                     "--output", str(tmp_path / "out"), *args])


def one_line_error(capsys, *needles):
    err = capsys.readouterr().err
    last = [line for line in err.splitlines() if line.startswith("vitadrake run:")][-1]
    assert "Traceback" not in err, err
    for needle in needles:
        assert needle in last, last
    return last


def test_no_realsense_is_one_line_naming_the_camera(tmp_path, capsys, fake_serial, monkeypatch):
    def no_device(self):
        raise RuntimeError("RealSenseCamera: cannot start the stream (any device): No device connected")

    monkeypatch.setattr(realsense_camera.RealSenseFrameSource, "start", no_device)
    assert run_cli(tmp_path) == 2
    one_line_error(capsys, "'hardware.camera.serial_number'", "No device connected")
    assert not (tmp_path / "out" / "session.mcap").exists()


def test_a_missing_or_unreadable_recording_is_one_line_naming_the_field(tmp_path, capsys, fake_serial, monkeypatch):
    assert run_cli(tmp_path, text="{hardware: {camera: {playback_file: /no/such/rec.bag}}}") == 2
    one_line_error(capsys, "'hardware.camera.playback_file'", "/no/such/rec.bag")

    def unreadable(self):
        raise RuntimeError("Failed to create ros reader: Error reading version line")

    monkeypatch.setattr(realsense_camera.RealSenseFrameSource, "start", unreadable)
    notes = tmp_path / "notes.bag"
    notes.write_text("not a recording")
    assert run_cli(tmp_path, text=f"{{hardware: {{camera: {{playback_file: {notes}}}}}}}") == 2
    one_line_error(capsys, "'hardware.camera.playback_file'", "ros reader")


def test_an_arm_that_refuses_motion_is_one_line_naming_its_host(tmp_path, capsys, fake_serial, monkeypatch):
    def refused(host, frequency):
        raise RuntimeError(f"Error: Could not connect to: {host} at 30004, verify the IP")

    monkeypatch.setattr(ur_rtde_commander, "_default_factory", refused)
    assert run_cli(tmp_path, text="{hardware: {allow_motion: true}}") == 2
    one_line_error(capsys, "'hardware.arms[0].host'", "192.168.1.101", "Could not connect")


def fake_drive(monkeypatch, record=None):
    drive = types.SimpleNamespace(arm_q={"right": None, "left": None})
    monkeypatch.setattr(virtual_devices, "record_drive", record or (lambda scenario, progress=False: (drive, "drive.npz")))
    monkeypatch.setattr(virtual_devices, "SampledArmTrajectory", lambda *a: None)


def test_a_virtual_ur_whose_port_is_taken_is_one_line_naming_the_host(tmp_path, capsys, monkeypatch):
    fake_drive(monkeypatch)
    workdirs = []
    real_mkdtemp = virtual_devices.tempfile.mkdtemp
    monkeypatch.setattr(virtual_devices.tempfile, "mkdtemp", lambda **kw: workdirs.append(real_mkdtemp(**kw)) or workdirs[-1])

    def taken(self):
        raise RuntimeError(f"virtual UR on {self.host} did not start: [Errno 98] Address already in use")

    monkeypatch.setattr(virtual_devices.VirtualUrProcess, "start", taken)
    assert run_cli(tmp_path, scenario=VIRTUAL) == 2
    one_line_error(capsys, "'hardware.arms[0].host'", "Address already in use")
    assert workdirs and not os.path.exists(workdirs[0])   # the temporary folder is removed


@pytest.mark.parametrize("how, code, said", [("SIGINT", 130, "interrupted"), ("SIGTERM", 143, "terminated (SIGTERM)")])
def test_an_interruption_while_the_task_is_simulated_is_one_line(tmp_path, capsys, monkeypatch, how, code, said):
    def interrupted(scenario, progress=False):
        if how == "SIGINT":
            raise KeyboardInterrupt
        os.kill(os.getpid(), signal.SIGTERM)   # as `timeout` sends it
        raise AssertionError("SIGTERM did not interrupt")

    fake_drive(monkeypatch, interrupted)
    before = signal.getsignal(signal.SIGTERM)     # pytest-xdist's worker has one of its own
    assert run_cli(tmp_path, scenario=VIRTUAL) == code
    one_line_error(capsys, said, "nothing was recorded")
    assert signal.getsignal(signal.SIGTERM) is before   # the handler is put back


def test_cleanup_runs_to_its_end_whatever_fails_in_it(monkeypatch):
    closed = []

    class Device:
        def __init__(self, name, error=None):
            self.name, self.error = name, error

        def close(self):
            closed.append(self.name)
            if self.error is not None:
                raise self.error

    # A second Ctrl-C while an arm's connection closes: the other devices are still closed.
    handles = HardwareHandles({"right": Device("arm right", KeyboardInterrupt()), "left": Device("arm left")},
                              {}, {"right": Device("hand right")}, Device("camera"), None)
    with pytest.raises(KeyboardInterrupt):
        handles.close()
    assert closed == ["arm right", "arm left", "hand right", "camera"]
    # A full disk while the log closes: the virtual devices are still closed, and the error is the disk's.
    closed.clear()
    station = Device("station", OSError(errno.ENOSPC, "No space left on device"))
    with pytest.raises(OSError, match="No space"):
        _close(station, Device("virtual devices"))
    assert closed == ["station", "virtual devices"]


def test_a_first_signal_asks_the_session_to_stop_and_a_second_stops_it_at_once():
    """Within stopping_at_a_boundary the first SIGTERM (under terminating_as_interrupt) only asks: the
    session's loop stops at its next frame instant; a second raises as before; the handler is put back."""
    from vitadrake.user_errors import stopping_at_a_boundary, terminating_as_interrupt

    with terminating_as_interrupt():
        handler = signal.getsignal(signal.SIGTERM)
        with stopping_at_a_boundary() as stop:
            assert stop.requested is None
            os.kill(os.getpid(), signal.SIGTERM)
            assert stop.requested == "SIGTERM"
            with pytest.raises(KeyboardInterrupt) as second:
                os.kill(os.getpid(), signal.SIGTERM)
            assert second.value.args == ("SIGTERM",)
        assert signal.getsignal(signal.SIGTERM) is handler
    outside = signal.getsignal(signal.SIGTERM)
    with stopping_at_a_boundary():   # a SIGTERM nobody turned into an interrupt is left alone
        assert signal.getsignal(signal.SIGTERM) is outside


def test_virtual_devices_close_removes_their_folder_after_a_second_ctrl_c(tmp_path, monkeypatch):
    fake_drive(monkeypatch)
    scenario = load_scenario(VIRTUAL)
    devices = virtual_devices.VirtualDevices(scenario)

    class Arm:
        def close(self):
            raise KeyboardInterrupt

    stopped = []
    devices.arms = {"right": Arm()}
    devices.hands = {"right": types.SimpleNamespace(stop=lambda: stopped.append("right"))}
    (devices.workdir / "hand_right").write_text("")
    with pytest.raises(KeyboardInterrupt):
        devices.close()
    assert stopped == ["right"] and not devices.workdir.exists()


def test_a_full_disk_names_the_file(tmp_path):
    with pytest.raises(OSError, match=re.escape(f"No space left on device: {tmp_path / 'session.mcap'}")):
        with naming_the_file(tmp_path / "session.mcap"):
            raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("text, field", [
    ("{hardware: {log: {chunk_size_bytes: -1}}}", "hardware.log.chunk_size_bytes"),
    ("{hardware: {log: {flush_interval_s: .nan}}}", "hardware.log.flush_interval_s"),
    ("{hardware: {log: {flush_interval_s: -1}}}", "hardware.log.flush_interval_s"),
    ("{hardware: {arms: [{robot: right, host: a, reconnect_interval_s: .nan}, {robot: left, host: b}]}}",
     "hardware.arms[0].reconnect_interval_s"),
    ("{hardware: {hands: [{robot: right, serial_port: a}, {robot: left, serial_port: b, reopen_interval_s: -1}]}}",
     "hardware.hands[1].reopen_interval_s"),
    ("{hardware: {status_period_s: 1.0e-6}}", "hardware.status_period_s"),
    ("{hardware: {camera: {fps: .inf}}}", "hardware.camera.fps"),
    ("{hardware: {unmeasured_after_s: -0.5}}", "hardware.unmeasured_after_s"),
    ("{hardware: {unmeasured_after_s: 0}}", "hardware.unmeasured_after_s"),
    ("{hardware: {unmeasured_after_s: .nan}}", "hardware.unmeasured_after_s"),
    ("{hardware: {unmeasured_after_s: .inf}}", "hardware.unmeasured_after_s"),
    ("{hardware: {first_sample_timeout_s: 0}}", "hardware.first_sample_timeout_s"),
    ("{hardware: {first_sample_timeout_s: .nan}}", "hardware.first_sample_timeout_s"),
])
def test_hardware_fields_are_checked_before_anything_starts(tmp_path, capsys, text, field):
    with pytest.raises(ValueError, match=re.escape(f"scenario field '{field}': expected")):
        validate_hardware(load_scenario(HARDWARE, None, text))
    assert run_cli(tmp_path, text=text) == 2   # no device is opened: the serial ports do not exist
    one_line_error(capsys, f"'{field}'")
    assert not (tmp_path / "out").exists()


def test_unmeasured_after_s_must_outlast_every_devices_period(tmp_path, capsys):
    """A threshold shorter than a device's period would mark a healthy device unmeasured between two of
    its samples; a text value is refused when the scenario loads, naming the field."""
    text = ("{hardware: {unmeasured_after_s: 0.05, hands: [{robot: right, serial_port: a, period_s: 0.1}, "
            "{robot: left, serial_port: b}]}}")
    with pytest.raises(ValueError, match=re.escape("scenario field 'hardware.unmeasured_after_s': must be longer "
                                                   "than every device's period") + r".*hardware\.hands\[0\]\.period_s is 0\.1 s"):
        validate_hardware(load_scenario(HARDWARE, None, text))
    assert run_cli(tmp_path, text=text) == 2
    one_line_error(capsys, "'hardware.unmeasured_after_s'")
    assert run_cli(tmp_path, text="{hardware: {unmeasured_after_s: soon}}") == 2
    one_line_error(capsys, "field 'hardware.unmeasured_after_s'")
    assert validate_hardware(load_scenario(HARDWARE)).unmeasured_after_s == 0.5   # the default


def test_unmeasured_after_s_reaches_the_frame_sampler(fake_serial):
    """The scenario's hardware.unmeasured_after_s is the sampler's threshold: a hand whose last reply is
    0.3 s old is measured with the default 0.5 s and unmeasured (NaN) with 0.2 s."""
    import time

    import numpy as np
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder

    from vitadrake.hardware.ability_hand_driver import HandStatus
    from vitadrake.hardware.front_end import add_hardware_front_end
    from vitadrake.hardware.ur_rtde_receiver import UrRtdeStatus
    from vitadrake.station import robot_model_of

    def latched(text):
        scenario = load_scenario(HARDWARE, None, f"{{hardware: {{camera: null{text}}}}}")
        _, handles = add_hardware_front_end(DiagramBuilder(), scenario, robot_model_of(scenario))
        handles.close()
        sampler = handles.sampler
        context = sampler.CreateDefaultContext()
        for name in ("right", "left"):
            sampler.GetInputPort(f"{name}_arm_q").FixValue(context, np.zeros(6))
            sampler.GetInputPort(f"{name}_arm_status").FixValue(
                context, UrRtdeStatus(last_sample_host_time_s=time.monotonic()))
            sampler.GetInputPort(f"{name}_hand_q").FixValue(context, np.zeros(10))
            sampler.GetInputPort(f"{name}_fsr").FixValue(context, np.zeros(30))
            sampler.GetInputPort(f"{name}_hand_status").FixValue(
                context, HandStatus(last_reply_host_time_s=time.time() - 0.3))
        Simulator(sampler, context).Initialize()   # the initialization latch
        taxels = np.array(sampler.GetOutputPort("taxel_values").Eval(context))
        return sampler.unmeasured_after_s, bool(np.isnan(taxels).all())

    assert latched("") == (0.5, False)
    assert latched(", unmeasured_after_s: 0.2") == (0.2, True)


def test_a_scalar_hardware_section_says_what_was_expected(tmp_path, capsys):
    assert run_cli(tmp_path, text="{hardware: 5}") == 2
    one_line_error(capsys, "field 'hardware': expected a mapping", "got 5")


def test_an_existing_session_is_refused_before_any_device_starts(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "session.mcap").write_bytes(b"recorded")
    assert run_cli(tmp_path) == 2
    line = one_line_error(capsys, "--output", "session.mcap already exists", "another output folder")
    assert "overwrite=True" not in line


def test_a_scenario_name_on_a_one_scenario_file_says_so(tmp_path, capsys):
    assert run_cli(tmp_path, "--scenario-name", "foo") == 2
    line = one_line_error(capsys, "no scenario named 'foo'", "one scenario")
    assert "robots" not in line   # not the file's top-level keys listed as if they were names


def test_a_device_that_never_measured_or_dropped_gives_nan_not_zeros():
    """An arm whose controller never answered and a hand that stopped replying: their joints (and the
    hand's FSR values) are NaN in the sampled frame, so the estimator's taxel input is invalid (no
    touch-based pose) and the log marks the frame; a device measured just now passes unchanged."""
    import time

    import numpy as np
    from pydrake.systems.analysis import Simulator

    from vitadrake.estimation.tactile_sensor import active_taxels
    from vitadrake.hardware.ability_hand_driver import HandStatus
    from vitadrake.hardware.frame_sampler import FrameSampler, position_map
    from vitadrake.hardware.ur_rtde_receiver import UrRtdeStatus
    from vitadrake.station import robot_model_of

    scenario = load_scenario(HARDWARE)
    robot_model = robot_model_of(scenario)
    sampler = FrameSampler(robot_model, scenario.robots, 0.1)
    arms, hands = (dict(m) for m in position_map(robot_model, scenario.robots))

    def latch(right_arm_time, left_hand_time):
        context = sampler.CreateDefaultContext()
        for name in ("right", "left"):
            sampler.GetInputPort(f"{name}_arm_q").FixValue(context, np.full(6, 0.5))
            sampler.GetInputPort(f"{name}_hand_q").FixValue(context, np.full(10, 0.25))
            sampler.GetInputPort(f"{name}_fsr").FixValue(context, np.full(30, 100.0))
            arm_time = right_arm_time if name == "right" else time.monotonic()
            sampler.GetInputPort(f"{name}_arm_status").FixValue(context, UrRtdeStatus(last_sample_host_time_s=arm_time))
            hand_time = left_hand_time if name == "left" else time.time()
            sampler.GetInputPort(f"{name}_hand_status").FixValue(context, HandStatus(last_reply_host_time_s=hand_time))
        Simulator(sampler, context).Initialize()   # the initialization latch
        status = sampler.GetOutputPort("status").Eval(context)
        return (np.array(sampler.GetOutputPort("robot_positions").Eval(context)),
                np.array(sampler.GetOutputPort("taxel_values").Eval(context)), status)

    q, taxels, status = latch(float("nan"), time.time() - 5.0)   # never sampled; dropped 5 s ago
    assert np.all(np.isnan(q[arms["right"]])) and np.all(np.isnan(q[hands["left"]]))
    assert np.all(q[arms["left"]] == 0.5) and np.all(q[hands["right"]] == 0.25)
    assert np.isnan(taxels).sum() == 30 and np.all(taxels[~np.isnan(taxels)] == 100.0)
    assert status.unmeasured_arm_frames == {"right": 1} and status.unmeasured_hand_frames == {"left": 1}
    assert not active_taxels(robot_model, taxels, q).valid   # the estimator's bad-input path
    q, taxels, status = latch(time.monotonic(), time.time())
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(taxels)) and not status.unmeasured_arm_frames


def test_a_device_that_drops_or_comes_back_is_named_on_the_console():
    # At the first status every device has given a sample (wait_for_first_samples): nothing to say yet.
    arm = {"host": "127.0.0.5", "connections": 1, "disconnects": 0, "last_error": ""}
    hand = {"port": "/dev/hand", "replies": 10, "disconnects": 0, "reconnects": 0, "last_error": ""}
    first = {"arms": {"right": arm}, "hands": {"right": hand}}
    assert HardwareHandles.events(None, first) == []
    assert HardwareHandles.events(first, first) == []
    dropped = {"arms": {"right": dict(arm, disconnects=1, last_error="ConnectionResetError: reset")},
               "hands": {"right": dict(hand, disconnects=1, last_error="OSError: [Errno 5] Input/output error")}}
    lines = HardwareHandles.events(first, dropped)
    assert lines[0].startswith("arm right: lost 127.0.0.5:30004: ConnectionResetError: reset"), lines
    assert lines[1].startswith("hand right: /dev/hand disconnected: OSError: [Errno 5]"), lines
    back = {"arms": {"right": dict(dropped["arms"]["right"], connections=2)},
            "hands": {"right": dict(dropped["hands"]["right"], reconnects=1)}}
    assert HardwareHandles.events(dropped, back) == ["arm right: reconnected to 127.0.0.5:30004",
                                                     "hand right: /dev/hand reopened"]


def test_a_recordings_own_size_and_rate_are_said_to_replace_the_configured_ones(tmp_path, capsys, fake_serial):
    from pydrake.systems.framework import DiagramBuilder

    from vitadrake.hardware.front_end import add_hardware_front_end
    from vitadrake.hardware.realsense_camera import StreamInfo
    from vitadrake.station import robot_model_of

    class Recording:
        def start(self):
            return StreamInfo(80, 60, 70.0, 70.0, 40.0, 30.0, fps=10.0)

        def poll(self):
            return None

        def stop(self):
            pass

    rec = tmp_path / "rec.db3"
    rec.write_bytes(b"")
    scenario = load_scenario(HARDWARE, None, f"{{hardware: {{camera: {{playback_file: {rec}}}}}}}")
    _, handles = add_hardware_front_end(DiagramBuilder(), scenario, robot_model_of(scenario), Recording())
    handles.close()
    err = capsys.readouterr().err
    assert "width, height and fps (640 x 480 at 30 Hz) do not apply to a playback_file" in err
    assert f"{rec} plays 80 x 60 at 10 Hz" in err

"""UrRtdeReceiver and UrRtdeCommander in Drake Diagrams, against the virtual UR through the real ur_rtde.

The controllers here serve on 127.0.0.2 (the virtual UR tests use 127.0.0.1), so the two files can run at
the same time.
"""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from vitadrake.hardware.ur_rtde_commander import (
    MotionNotAllowedError,
    UrRtdeCommander,
    validate_joint_command,
)
from vitadrake.hardware.ur_rtde_receiver import (
    UrRtdeReceiver,
    X_BT_from_pose_vector,
    probe_rtde,
)
from vitadrake.hardware.virtual.ur import (
    SinusoidTrajectory,
    VirtualUrProcess,
    tcp_pose_vector,
)

pytest.importorskip("rtde_receive")
pytest.importorskip("rtde_control")

HOST = "127.0.0.2"
TRAJECTORY = SinusoidTrajectory(home=(-0.2, -1.7, 1.4, -1.3, -1.6, 0.4), amplitude=(0.25, 0.15, 0.2, 0.3, 0.1, 0.6),
                                period_s=3.0, phase=(0.5, 1.5, 2.5, 3.5, 4.5, 5.5))


@pytest.fixture
def ur():
    with VirtualUrProcess(HOST, joint_trajectory=TRAJECTORY) as process:
        yield process


def _receiver_diagram(**kwargs):
    builder = DiagramBuilder()
    receiver = builder.AddSystem(UrRtdeReceiver(HOST, **kwargs))
    simulator = Simulator(builder.Build())
    simulator.set_target_realtime_rate(1.0)   # a device runs in real time
    simulator.Initialize()
    return receiver, simulator, receiver.GetMyContextFromRoot(simulator.get_context())


def _outputs(receiver, context):
    names = ("joint_positions", "joint_velocities", "X_BT", "tcp_pose_vector", "controller_time", "robot_mode",
             "safety_mode", "status")
    return {n: receiver.GetOutputPort(n).Eval(context) for n in names}


def _assert_unchanged(out):
    """The outputs are the controller's sample at its timestamp, bit for bit where no conversion happens."""
    t = out["controller_time"][0]
    np.testing.assert_allclose(out["joint_positions"], TRAJECTORY(t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["joint_velocities"], TRAJECTORY.velocity(t), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["tcp_pose_vector"], tcp_pose_vector(out["joint_positions"]), rtol=0, atol=1e-12)
    assert out["X_BT"].IsNearlyEqualTo(X_BT_from_pose_vector(out["tcp_pose_vector"]), 1e-12)
    assert out["robot_mode"][0] == 7 and out["safety_mode"][0] == 1


def test_pose_vector_to_X_BT():
    X = X_BT_from_pose_vector([0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2])
    assert X.IsNearlyEqualTo(RigidTransform(RollPitchYaw(0, 0, math.pi / 2), [0.1, 0.2, 0.3]), 1e-12)
    assert X_BT_from_pose_vector([0, 0, 0, 0, 0, 0]).IsExactlyIdentity()


def test_receiver_outputs_the_controllers_values_unchanged(ur):
    receiver, simulator, context = _receiver_diagram()
    try:
        times = []
        for k in range(1, 6):
            simulator.AdvanceTo(0.1 * k)
            out = _outputs(receiver, context)
            _assert_unchanged(out)
            times.append(out["controller_time"][0])
        status = out["status"]
        assert status.connected and not status.stale and status.samples >= 5
        assert status.connections == 1 and status.reconnects == 0 and status.disconnects == 0
        assert times == sorted(times) and len(set(times)) == len(times)
    finally:
        receiver.close()


def test_server_stops_mid_run_and_comes_back(ur):
    receiver, simulator, context = _receiver_diagram(reconnect_interval_s=0.2)
    try:
        simulator.AdvanceTo(0.3)
        before = _outputs(receiver, context)
        assert before["status"].connected and not before["status"].stale

        ur.stop_rtde()
        t = simulator.get_context().get_time()
        simulator.AdvanceTo(t + 0.3)   # the Diagram keeps running
        held = _outputs(receiver, context)
        simulator.AdvanceTo(t + 0.6)
        still = _outputs(receiver, context)
        for out in (held, still):
            status = out["status"]
            assert not status.connected and status.stale and status.disconnects == 1
        assert still["status"].failed_attempts >= 1   # reconnect attempts against the dead server failed
        # the last values are held, and they are the last sample the controller sent
        assert still["controller_time"][0] == held["controller_time"][0] >= before["controller_time"][0]
        np.testing.assert_array_equal(still["joint_positions"], held["joint_positions"])
        _assert_unchanged(still)

        ur.start_rtde()
        for _ in range(100):   # a bounded wait for the next attempt (reconnect_interval_s = 0.2 s)
            simulator.AdvanceTo(simulator.get_context().get_time() + 0.05)
            if receiver.GetOutputPort("status").Eval(context).connected:
                break
        simulator.AdvanceTo(simulator.get_context().get_time() + 0.1)
        after = _outputs(receiver, context)
        status = after["status"]
        assert status.connected and not status.stale
        assert status.reconnects == 1 and status.connections == 2 and status.disconnects == 1
        assert after["controller_time"][0] > still["controller_time"][0]   # values resume ...
        _assert_unchanged(after)                                           # ... and are right
    finally:
        receiver.close()


def test_an_unreachable_controller_is_reported_not_waited_for():
    host = "127.0.0.9"   # nothing listens there
    assert probe_rtde(host, timeout_s=0.2)
    builder = DiagramBuilder()
    receiver = builder.AddSystem(UrRtdeReceiver(host, reconnect_interval_s=60.0))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(0.5)
    context = receiver.GetMyContextFromRoot(simulator.get_context())
    status = receiver.GetOutputPort("status").Eval(context)
    assert not status.connected and status.stale and status.samples == 0
    assert status.connect_attempts == 1 and status.failed_attempts == 1   # one attempt per interval
    assert status.last_error
    assert receiver.GetOutputPort("robot_mode").Eval(context)[0] == -1   # no sample yet


def test_receiver_parameters_are_checked():
    with pytest.raises(ValueError, match="500 Hz"):
        UrRtdeReceiver(HOST, frequency=1000.0)
    with pytest.raises(ValueError, match="period_s"):
        UrRtdeReceiver(HOST, period_s=0.0)


# -- the commander -------------------------------------------------------------------------------------------

def _must_not_connect(*args):
    raise AssertionError("the commander connected although motion was not allowed")


def test_commander_refuses_to_build_without_allow_motion():
    for kwargs in ({}, {"allow_motion": False}, {"allow_motion": 1}):
        with pytest.raises(MotionNotAllowedError, match="motion was not allowed"):
            UrRtdeCommander(HOST, interface_factory=_must_not_connect, **kwargs)


def test_commander_checks_its_limits_and_names_the_input():
    with pytest.raises(ValueError, match="180 deg/s"):
        UrRtdeCommander(HOST, allow_motion=True, speed=3.2, interface_factory=_must_not_connect)
    with pytest.raises(ValueError, match="input 'q_command': expected 6"):
        validate_joint_command([0.0] * 5)
    with pytest.raises(ValueError, match=r"input 'q_command': joint\(s\) \[2\] are not finite"):
        validate_joint_command([0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"input 'q_command': joint\(s\) \[1\] outside the joint limits \(\+-2 pi"):
        validate_joint_command([0.0, 7.0, 0.0, 0.0, 0.0, 0.0])
    # The elbow folds the forearm into the upper arm beyond +-pi: refused there, the others not.
    with pytest.raises(ValueError, match=r"joint\(s\) \[2\] outside .*the elbow, joint 2, \+-pi"):
        validate_joint_command([0.0, 0.0, 3.3, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(validate_joint_command([6.0, -6.0, -3.1, 6.0, -6.0, 6.0]), [6.0, -6.0, -3.1, 6.0, -6.0, 6.0])

    class Recorder:
        def __init__(self):
            self.calls = []

        def moveJ(self, *args):
            self.calls.append(args)
            return True

    recorder = Recorder()
    commander = UrRtdeCommander(HOST, allow_motion=True, interface_factory=lambda *a: recorder)
    simulator = Simulator(commander)
    context = commander.GetMyContextFromRoot(simulator.get_mutable_context())
    commander.get_input_port().FixValue(context, [0.0, 0.0, float("nan"), 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="input 'q_command'"):
        simulator.AdvanceTo(0.1)
    assert recorder.calls == []   # a bad command is never sent


def test_commander_moves_the_virtual_arm_to_its_target(ur):
    q0 = np.array(ur.state()["q"])
    target = q0 + np.array([0.3, -0.2, 0.2, 0.25, -0.3, 0.3])
    builder = DiagramBuilder()
    commander = builder.AddSystem(UrRtdeCommander(HOST, allow_motion=True, speed=1.0))
    receiver = builder.AddSystem(UrRtdeReceiver(HOST))
    source = builder.AddSystem(ConstantVectorSource(target))
    builder.Connect(source.get_output_port(), commander.GetInputPort("q_command"))
    simulator = Simulator(builder.Build())
    simulator.set_target_realtime_rate(1.0)
    try:
        simulator.AdvanceTo(0.05)
        early = np.array(ur.state()["q"])
        for _ in range(60):   # the arm needs 0.3 s at 1 rad/s; a bounded wait
            simulator.AdvanceTo(simulator.get_context().get_time() + 0.05)
            if np.allclose(ur.state()["q"], target, atol=1e-9):
                break
        np.testing.assert_allclose(ur.state()["q"], target, atol=1e-9)
        assert np.abs(early - target).max() > 0.01   # it travelled, it did not jump
        simulator.AdvanceTo(simulator.get_context().get_time() + 0.05)
        context = receiver.GetMyContextFromRoot(simulator.get_context())
        np.testing.assert_allclose(receiver.GetOutputPort("joint_positions").Eval(context), target, atol=1e-9)
        status = commander.GetOutputPort("status").Eval(commander.GetMyContextFromRoot(simulator.get_context()))
        assert status.commands_sent == 1   # one moveJ for a constant target
        np.testing.assert_array_equal(status.last_target, target)
    finally:
        commander.close()
        receiver.close()
    assert not ur.state()["program_running"]   # close() stopped the control script


def test_a_stalled_controller_is_flagged_stale_and_never_hangs_the_diagram(ur):
    receiver, simulator, context = _receiver_diagram(reconnect_interval_s=0.5)
    try:
        simulator.AdvanceTo(0.3)
        assert _outputs(receiver, context)["status"].connected

        ur.hold_data()   # no more data, connections stay open
        simulator.AdvanceTo(0.6)
        status = receiver.GetOutputPort("status").Eval(context)
        assert status.stale and status.connected   # flagged before ur_rtde's own 2.5 s deadline drops the link
        repeated = status.repeated_samples
        assert repeated >= 1
        for _ in range(100):   # ur_rtde drops the link after 2.5 s of silence; a bounded wait for that
            simulator.AdvanceTo(simulator.get_context().get_time() + 0.1)
            status = receiver.GetOutputPort("status").Eval(context)
            if status.failed_attempts:
                break
        # the reconnect attempt reached the server (its probe is answered) but no data came: ur_rtde's
        # constructor gave up at its deadline instead of waiting forever
        assert not status.connected and status.stale and status.disconnects == 1
        assert status.failed_attempts >= 1 and "no data" in status.last_error

        ur.release_data()
        for _ in range(100):
            simulator.AdvanceTo(simulator.get_context().get_time() + 0.1)
            if receiver.GetOutputPort("status").Eval(context).connected:
                break
        simulator.AdvanceTo(simulator.get_context().get_time() + 0.1)
        out = _outputs(receiver, context)
        assert out["status"].connected and not out["status"].stale and out["status"].reconnects == 1
        _assert_unchanged(out)
    finally:
        receiver.close()

"""The virtual UR5e controller, driven through the real ur_rtde clients and through a plain socket client.

ur_rtde's clients have fixed ports, so each test's controller owns the standard ports of a loopback
address; the tests of this file use 127.0.0.1 (and 127.0.0.5 for the command-line test).
"""

import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from vitadrake.hardware import rtde_protocol as rp
from vitadrake.hardware.virtual.ur import (
    TICK_S,
    SinusoidTrajectory,
    VirtualUrProcess,
    forward_kinematics,
    rotation_vector,
    tcp_pose_vector,
)

rtde_receive = pytest.importorskip("rtde_receive")
rtde_control = pytest.importorskip("rtde_control")
dashboard_client = pytest.importorskip("dashboard_client")

HOST = "127.0.0.1"
TRAJECTORY = SinusoidTrajectory(home=(0.1, -1.4, 1.5, -1.6, -1.5, 0.2), amplitude=(0.3, 0.2, 0.25, 0.1, 0.4, 0.5),
                                period_s=2.0, phase=(0.0, 1.0, 2.0, 3.0, 4.0, 5.0))


@pytest.fixture
def ur():
    with VirtualUrProcess(HOST, joint_trajectory=TRAJECTORY) as process:
        yield process


def _consistent_sample(r):
    """(timestamp, q, qd, tcp pose) from one data package: the timestamp is the same before and after."""
    while True:
        t = r.getTimestamp()
        q, qd, pose = r.getActualQ(), r.getActualQd(), r.getActualTCPPose()
        if r.getTimestamp() == t:
            return t, np.array(q), np.array(qd), np.array(pose)


class RawClient:
    """A minimal RTDE client on a socket, speaking through vitadrake's codec (not ur_rtde)."""

    def __init__(self, host=HOST, port=rp.PORT):
        self.sock = socket.create_connection((host, port), timeout=2.0)
        self.reader = rp.PacketReader()
        self.queue = []

    def request(self, data, expect):
        self.sock.sendall(data)
        return self.next(expect)

    def next(self, expect, timeout=2.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            while self.queue:
                ptype, payload = self.queue.pop(0)
                if ptype == expect:
                    return payload
            self.queue += self.reader.feed(self.sock.recv(65536))
        raise AssertionError(f"no packet {chr(expect)} within {timeout} s")

    def close(self):
        self.sock.close()


def test_forward_kinematics_of_the_zero_pose():
    # at q = 0 the UR5e lies stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    X = forward_kinematics([0.0] * 6)
    np.testing.assert_allclose(X[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    np.testing.assert_allclose(rotation_vector(np.diag([1.0, -1.0, -1.0])), [math.pi, 0, 0], atol=1e-12)
    R = forward_kinematics([0.3, -1.0, 1.2, 0.4, -0.7, 2.0])[:3, :3]
    w = rotation_vector(R)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / np.linalg.norm(w)
    a = np.linalg.norm(w)
    np.testing.assert_allclose(np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K, R, atol=1e-12)


def test_ur_rtde_receive_reads_what_the_controller_emits(ur):
    # default arguments: ur_rtde asks for its full default variable list at 500 Hz; a single NOT_FOUND
    # would make this constructor throw
    r = rtde_receive.RTDEReceiveInterface(HOST)
    try:
        assert r.isConnected()
        samples = []
        while len(samples) < 20:
            sample = _consistent_sample(r)
            if not samples or sample[0] != samples[-1][0]:
                samples.append(sample)
            time.sleep(0.005)
        for t, q, qd, pose in samples:
            assert abs(t / TICK_S - round(t / TICK_S)) < 1e-6   # controller time: whole 2 ms ticks
            np.testing.assert_allclose(q, TRAJECTORY(t), rtol=0, atol=1e-12)
            np.testing.assert_allclose(qd, TRAJECTORY.velocity(t), rtol=0, atol=1e-12)
            np.testing.assert_allclose(pose, tcp_pose_vector(q), rtol=0, atol=1e-12)
        times = [s[0] for s in samples]
        assert times == sorted(times) and len(set(times)) == len(times)
        assert not np.allclose(samples[0][1], samples[-1][1])   # the arm really follows the trajectory
        assert r.getRobotMode() == 7 and r.getSafetyMode() == 1
        assert r.getRuntimeState() == 1 and r.getRobotStatus() == 1   # powered on, no program
        assert len(r.getPayloadCog()) == 3 and len(r.getFtRawWrench()) == 6
    finally:
        r.disconnect()


def test_a_plain_socket_client_gets_types_data_and_not_found(ur):
    c = RawClient()
    try:
        assert rp.decode_accepted_reply(c.request(rp.encode_protocol_version_request(2), ord("V")))
        version = rp.decode_controller_version_reply(c.request(rp.encode_controller_version_request(), ord("v")))
        assert version[:3] == (5, 11, 1)
        # every variable of the table is answered with its type ...
        names = list(rp.OUTPUT_TYPES)
        recipe_id, types = rp.decode_setup_reply(c.request(rp.encode_setup_outputs_request(names, 50.0), ord("O")))
        assert recipe_id == 1 and types == [rp.OUTPUT_TYPES[n] for n in names]
        # ... and only a name that does not exist is NOT_FOUND (and fails the recipe)
        recipe_id, types = rp.decode_setup_reply(
            c.request(rp.encode_setup_outputs_request(["timestamp", "actual_qqq"], 50.0), ord("O")))
        assert recipe_id == 0 and types == ["DOUBLE", "NOT_FOUND"]
        recipe_id, types = rp.decode_setup_reply(
            c.request(rp.encode_setup_inputs_request(["input_int_register_5", "no_such_input"]), ord("I")))
        assert recipe_id == 0 and types == ["INT32", "NOT_FOUND"]
        recipe_id, types = rp.decode_setup_reply(
            c.request(rp.encode_setup_inputs_request(["input_int_register_5", "input_double_register_5"]), ord("I")))
        assert recipe_id == 1 and types == ["INT32", "DOUBLE"]
        # another connection cannot take those inputs
        other = RawClient()
        _, types = rp.decode_setup_reply(other.request(rp.encode_setup_inputs_request(["input_int_register_5"]),
                                                       ord("I")))
        assert types == ["IN_USE"]
        other.close()

        assert rp.decode_accepted_reply(c.request(rp.encode_start_request(), ord("S")))
        out = rp.Recipe.from_table(1, names, rp.OUTPUT_TYPES)
        first = [out.unpack(c.next(ord("U"))) for _ in range(10)]
        steps = np.diff([d["timestamp"] for d in first])
        assert np.median(steps) == pytest.approx(0.02, abs=1e-9)   # the requested 50 Hz
        for d in first:
            np.testing.assert_allclose(d["actual_q"], TRAJECTORY(d["timestamp"]), rtol=0, atol=1e-12)
        # inputs written by the client come back in the output registers of the same name
        inputs = rp.Recipe.from_table(1, ["input_int_register_5", "input_double_register_5"], rp.INPUT_TYPES)
        c.sock.sendall(inputs.pack([-42, 2.5]))
        for _ in range(100):
            d = out.unpack(c.next(ord("U")))
            if d["input_int_register_5"] == -42:
                break
        assert d["input_int_register_5"] == -42 and d["input_double_register_5"] == 2.5
        assert rp.decode_accepted_reply(c.request(rp.encode_pause_request(), ord("P")))
        assert ur.state()["counters"]["input_packages"] == 1
    finally:
        c.close()


def test_dashboard_answers_ur_rtdes_client(ur):
    db = dashboard_client.DashboardClient(HOST)
    db.connect()
    try:
        assert db.isConnected()
        assert db.polyscopeVersion() == "5.11.1.108318"
        assert db.isInRemoteControl()
        assert db.getSerialNumber().isdigit()
        assert "RUNNING" in db.robotmode() and "NORMAL" in db.safetystatus()
        assert db.programState().startswith("STOPPED") and not db.running()
        db.loadURP("scripted.urp")
        assert "scripted.urp" in db.getLoadedProgram()
        with pytest.raises(RuntimeError):   # loaded programs are not interpreted: play says so
            db.play()
        db.stop()
        db.powerOn()
        db.brakeRelease()
        db.unlockProtectiveStop()
    finally:
        db.disconnect()


def test_ur_rtde_control_script_handshake_moves_the_arm(ur):
    c = rtde_control.RTDEControlInterface(HOST)
    try:
        state = ur.state()
        assert state["program_running"] and c.isProgramRunning() and state["counters"]["control_scripts"] == 1
        assert state["last_script"].startswith("def rtde_control():")   # ur_rtde's own script was uploaded
        q0 = np.array(state["q"])
        target = q0 + np.array([0.3, -0.2, 0.25, 0.1, -0.3, 0.2])
        assert c.moveJ(target.tolist(), 1.0, 1.4)   # synchronous: returns when the arm is there
        np.testing.assert_allclose(ur.state()["q"], target, atol=1e-9)

        # asynchronous: the arm travels at no more than the commanded speed (by the controller's clock)
        back = q0.tolist()
        assert c.moveJ(back, 0.5, 1.4, True)
        a = ur.state()
        time.sleep(0.1)
        b = ur.state()
        moved = np.abs(np.array(b["q"]) - np.array(a["q"])).max()
        assert 0 < moved <= 0.5 * (b["time"] - a["time"]) + 1e-9
        for _ in range(300):
            if np.allclose(ur.state()["q"], back, atol=1e-9):
                break
            time.sleep(0.01)
        np.testing.assert_allclose(ur.state()["q"], back, atol=1e-9)

        # servoJ streams set points
        for i in range(1, 26):
            t0 = c.initPeriod()
            assert c.servoJ((np.array(back) + 0.002 * i).tolist(), 0.5, 0.5, 0.008, 0.1, 300)
            c.waitPeriod(t0)
        c.servoStop()
        assert np.abs(np.array(ur.state()["q"]) - back).max() > 0.01

        # a command the virtual controller does not emulate ends the program instead of being faked
        assert not c.moveL([0.3, -0.2, 0.4, 0.0, 3.14, 0.0], 0.1, 0.5)
        state = ur.state()
        assert not state["program_running"] and state["counters"]["unsupported_commands"] == 1
        assert state["last_unsupported_command"] == 3
    finally:
        c.disconnect()


def test_stop_script_ends_the_program(ur):
    c = rtde_control.RTDEControlInterface(HOST)
    try:
        assert ur.state()["program_running"]
        c.stopScript()
        assert not ur.state()["program_running"] and not c.isProgramRunning()
    finally:
        c.disconnect()


def test_rtde_server_stops_and_restarts(ur):
    c = RawClient()
    c.close()
    ur.stop_rtde()
    with pytest.raises(OSError):
        socket.create_connection((HOST, rp.PORT), timeout=1.0).close()
    assert ur.state()["rtde_running"] is False
    ur.start_rtde()
    c = RawClient()
    assert rp.decode_accepted_reply(c.request(rp.encode_protocol_version_request(2), ord("V")))
    c.close()
    assert ur.state()["counters"]["rtde_restarts"] == 1


def test_main_prints_the_address_on_its_first_line():
    host = "127.0.0.5"
    proc = subprocess.Popen([sys.executable, "-m", "vitadrake.hardware.virtual.ur", "--host", host],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == host
        c = RawClient(host)   # serving once the address is printed
        assert rp.decode_accepted_reply(c.request(rp.encode_protocol_version_request(2), ord("V")))
        c.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.parametrize("argv, said", [
    (["--port-offset", "70000"], "--port-offset: expected -29998 to 35531"),
    (["--port-offset", "-40000"], "--port-offset: expected"),
    (["--duration", "nan"], "--duration: expected a positive number"),
    (["--duration", "-1"], "--duration: expected a positive number"),
])
def test_the_command_refuses_bad_values_in_one_line(argv, said, capsys):
    from vitadrake.hardware.virtual.ur import main

    assert main(["--host", "127.0.0.1", *argv]) == 2   # before anything is served
    err = capsys.readouterr().err
    assert err.startswith(f"vitadrake virtual-ur: {said}") and err.count("\n") == 1

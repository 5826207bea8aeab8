"""A virtual Universal Robots UR5e controller: RTDE, dashboard and script servers on a loopback address.

It speaks the wire protocols as the real controller does (software 5.11.1), so that any client works
against it -- the tests use ur_rtde's own ``RTDEReceiveInterface``, ``RTDEControlInterface`` and
``DashboardClient``.  ur_rtde's clients take a host name only (their ports are fixed), so a virtual UR
owns the standard ports of its address; several can run side by side on different loopback addresses
(``127.0.0.2``, ...).  ``port_offset`` shifts every port, for clients that can be told a port.

**It runs in its own process** (:class:`VirtualUrProcess`, a subprocess): ur_rtde's
pybind constructors do not release the GIL, so a server thread inside the client's process would starve
while the client's constructor waits for it.  ``python -m vitadrake.hardware.virtual.ur`` (``main``) runs
one in the foreground and prints its address on the first line.

What is emulated:

* **RTDE (port 30004)**, protocol versions 1 and 2 (:mod:`vitadrake.hardware.rtde_protocol`): version
  negotiation, controller version (5.11.1.108318), output setup answering the type of every standard output
  variable (``NOT_FOUND`` only for names that do not exist; frequency 0 < f <= 500 Hz), input setup
  (``IN_USE`` for inputs another connection holds), start / pause, data packages at each recipe's frequency
  from a 500 Hz controller tick, input data packages written to the controller's inputs (registers).
  ``timestamp`` is the tick count x 2 ms since the controller started.
* **The arm**: until a control program runs, the joints follow ``joint_trajectory(t) -> 6 angles`` (rad,
  default :class:`SinusoidTrajectory`: a gentle sinusoid around a home pose); ``actual_qd`` is its
  ``velocity(t)`` if it has one, else a backward difference over one tick.  The TCP pose ``actual_TCP_pose``
  (x, y, z, rotation vector; base frame) comes from the UR5e DH parameters with no tool offset, its speed
  from differences over one tick.  Targets equal actuals (a perfect servo); robot mode RUNNING (7), safety
  mode NORMAL (1), power on.
* **Script ports (30001, 30002, 30003)**: a program is read up to its closing top-level ``end``.  ur_rtde's
  control script (recognised by its register protocol, ``rtde_cmd`` / ``signal_ready``) is *emulated*, not
  interpreted: the register offset is read from the uploaded script (ur_rtde injects it), and the controller reads
  ``input_int_register_<offset+0>`` every tick and answers on
  ``output_int_register_<offset+0>`` (1 ready, 2 done) as the script does, for the commands moveJ (1,
  synchronous or asynchronous), speedJ (9), servoJ (11), speedStop (15), servoStop (16), stopJ (34) and
  stop script (255).  The joints then move toward the commanded target at no more than the commanded speed
  (moveJ, all joints arriving together) or 180 deg/s (servoJ), never beyond +-2 pi; accelerations are not
  modelled.  Any other command ends the program, as a script error would (``unsupported_commands``), so
  the client is told it failed instead of being told it succeeded.  Other programs are recorded, not run,
  and stop a running control program (a new program replaces the running one on a real controller).
  Once a control program has run, the arm holds or moves as commanded and no longer follows the
  trajectory.
* **Dashboard (29999)**: a welcome line, then one answer line per request for the commands ur_rtde's
  DashboardClient sends (PolyscopeVersion, robotmode, safetymode, safetystatus, programState, running,
  is in remote control, get serial number, get robot model, load, play, stop, pause, power on/off, brake
  release, unlock protective stop, popups, addToLog, quit, ...).  ``stop`` ends a running program; ``play``
  answers ``Failed to execute: play`` (loaded .urp programs are not interpreted).
* **Faults** for tests: :meth:`VirtualUrController.stop_rtde` / ``start_rtde`` close and reopen the RTDE
  server (clients see the connection closed); ``hold_data`` / ``release_data`` stop and resume the data
  packages with the connections left open (a stall, which ur_rtde notices only by its 2.5 s deadline).

Not emulated: dynamics, currents, forces, I/O (inputs are stored, not acted on), Cartesian motions
(moveL, servoL, speedL), force mode, the primary/secondary state streams on 30001/30002, protective
stops, URScript interpretation.
"""

from __future__ import annotations

import argparse
import base64
import dataclasses
import json
import math
import os
import pickle
import re
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from vitadrake.hardware import rtde_protocol as rp

TICK_S = 0.002  # the e-Series controller's 500 Hz cycle
MAX_FREQUENCY = 500.0
CONTROLLER_VERSION = (5, 11, 1, 108318)
POLYSCOPE_VERSION = "URSoftware 5.11.1.108318 (Jun 08 2021)"
SERIAL_NUMBER = "20215500001"
ROBOT_MODEL = "UR5"  # what the dashboard of a UR5e answers
MAX_JOINT_SPEED = math.pi  # rad/s, 180 deg/s
JOINT_LIMIT = 2.0 * math.pi
HOME_Q = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)

PORTS = {"rtde": rp.PORT, "dashboard": 29999, "primary": 30001, "secondary": 30002, "realtime": 30003}
SCRIPT_PORTS = ("primary", "secondary", "realtime")

# UR5e DH parameters (DESIGN.md).
DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)

ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
JOINT_MODE_RUNNING = 253
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
STATUS_POWER_ON, STATUS_PROGRAM_RUNNING = 1, 2

# ur_rtde control script commands (its RobotCommand::Type numbers).
CMD_NONE, CMD_MOVEJ, CMD_SPEEDJ, CMD_SERVOJ = 0, 1, 9, 11
CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_STOPJ, CMD_STOP_SCRIPT = 15, 16, 34, 255
_REALTIME_COMMANDS = {CMD_SPEEDJ, CMD_SERVOJ}  # processed every tick, answered "ready" at once
CONTROL_READY, CONTROL_DONE = 1, 2


# -- the trajectory and the kinematics --------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class SinusoidTrajectory:
    """``q_i(t) = home_i + amplitude_i sin(2 pi t / period_s + phase_i)`` (rad).  Picklable, so it can be
    handed to the controller's process."""

    home: tuple = HOME_Q
    amplitude: tuple = (0.2, 0.1, 0.15, 0.1, 0.2, 0.3)
    period_s: float = 8.0
    phase: tuple = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)

    def __call__(self, t: float) -> list[float]:
        w = 2.0 * math.pi / self.period_s
        return [h + a * math.sin(w * t + p) for h, a, p in zip(self.home, self.amplitude, self.phase)]

    def velocity(self, t: float) -> list[float]:
        w = 2.0 * math.pi / self.period_s
        return [a * w * math.cos(w * t + p) for a, p in zip(self.amplitude, self.phase)]


def forward_kinematics(q: Sequence[float]) -> np.ndarray:
    """X_BT (4x4) of the UR5e flange (no tool offset) in its base frame, from the DH parameters."""
    X = np.eye(4)
    for theta, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        X = X @ np.array([[ct, -st * ca, st * sa, a * ct],
                          [st, ct * ca, -ct * sa, a * st],
                          [0.0, sa, ca, d],
                          [0.0, 0.0, 0.0, 1.0]])
    return X


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """Axis x angle (angle in [0, pi]) of a rotation matrix, through a unit quaternion (stable near pi)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    if w < 0:
        w, x, y, z = -w, -x, -y, -z
    v = np.array([x, y, z])
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return np.zeros(3)
    return v / n * (2.0 * math.atan2(n, w))


def tcp_pose_vector(q: Sequence[float]) -> list[float]:
    """``actual_TCP_pose`` as the controller reports it: x, y, z (m), rotation vector (rad)."""
    return pose_vector(forward_kinematics(q))


def pose_vector(X: np.ndarray) -> list[float]:
    """A 4x4 pose as UR writes it: position, then rotation vector."""
    return [float(v) for v in X[:3, 3]] + [float(v) for v in rotation_vector(X[:3, :3])]


def _default_value(type_name: str):
    if type_name == "BOOL":
        return False
    if type_name in rp.VECTOR_TYPES:
        n = 3 if type_name == "VECTOR3D" else 6
        return (0.0,) * n if type_name.endswith("D") else (0,) * n
    return 0.0 if type_name == "DOUBLE" else 0


# -- the controller ---------------------------------------------------------------------------------------

class _RtdeSession:
    """One RTDE client connection: its recipes, its start/pause state, a send lock."""

    def __init__(self, sock: socket.socket, peer):
        self.sock = sock
        self.peer = peer
        self.send_lock = threading.Lock()
        self.protocol_version = 1
        self.outputs: list[tuple[rp.Recipe, float]] = []
        self.inputs: dict[int, rp.Recipe] = {}
        self.started = False
        self.next_send: list[float] = []
        self.alive = True

    def send(self, data: bytes) -> bool:
        try:
            with self.send_lock:
                self.sock.sendall(data)
            return True
        except OSError:
            self.alive = False
            return False

    def close(self) -> None:
        self.alive = False
        for f in (lambda: self.sock.shutdown(socket.SHUT_RDWR), self.sock.close):
            try:
                f()
            except OSError:
                pass


class VirtualUrController:
    """The servers and the 500 Hz controller tick, in the current process (threads).  Use it from a
    process of its own (:class:`VirtualUrProcess`, :func:`main`) when the client is ur_rtde."""

    def __init__(self, host: str = "127.0.0.1", port_offset: int = 0,
                 joint_trajectory: Callable[[float], Sequence[float]] | None = None):
        self.host = host
        self.ports = {k: v + int(port_offset) for k, v in PORTS.items()}
        self.joint_trajectory = joint_trajectory or SinusoidTrajectory()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._listeners: dict[str, socket.socket] = {}
        self._rtde_stop = threading.Event()
        self._rtde_thread: threading.Thread | None = None
        self._rtde_served = False
        self._data_held = False
        self._sessions: list[_RtdeSession] = []
        self._input_owner: dict[str, _RtdeSession] = {}
        self._values = {name: _default_value(t) for name, t in rp.OUTPUT_TYPES.items()}
        self._t = 0.0
        self._tick = 0
        q0 = [float(v) for v in self.joint_trajectory(0.0)]
        self._q = q0
        self._qd = [0.0] * 6
        self._pose = tcp_pose_vector(q0)
        self._X_BT = forward_kinematics(q0)
        # _commanded: a control program has run, so the arm no longer follows the trajectory;
        # _motion: what the arm is doing under commands (None: holding still)
        self._commanded = False
        self._motion: dict | None = None
        self._program_running = False
        self._program_name = ""
        self._loaded_program = ""
        self._reg_offset_int = 0
        self._reg_offset_float = 0
        self._executing_cmd = False
        self._pending_done = False
        self._async_op_id = 0
        self.counters = {"rtde_connections": 0, "data_packages_sent": 0, "input_packages": 0,
                         "bad_packets": 0, "scripts_received": 0, "control_scripts": 0,
                         "other_programs": 0, "commands": 0, "unsupported_commands": 0,
                         "dashboard_requests": 0, "rtde_restarts": 0}
        self.scripts: list[str] = []
        self.last_unsupported_command: int | None = None

    # -- lifecycle -----------------------------------------------------------------------------------------

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # rebind at once after a stop
        s.bind((self.host, port))
        s.listen(8)
        s.settimeout(0.1)
        return s

    def start(self) -> VirtualUrController:
        try:
            self._listeners["dashboard"] = self._listen(self.ports["dashboard"])
            for name in SCRIPT_PORTS:
                self._listeners[name] = self._listen(self.ports[name])
        except OSError:
            self._close_listeners()
            raise
        self._start_thread(self._accept_loop, "dashboard", self._listeners["dashboard"], self._serve_dashboard,
                           self._stop)
        for name in SCRIPT_PORTS:
            self._start_thread(self._accept_loop, name, self._listeners[name], self._serve_script, self._stop)
        self.start_rtde()
        self._start_thread(self._tick_loop, "tick")
        return self

    def _start_thread(self, target, name, *args) -> threading.Thread:
        th = threading.Thread(target=target, args=args, name=f"virtual-ur-{name}", daemon=True)
        th.start()
        self._threads.append(th)
        return th

    def _close_listeners(self) -> None:
        for s in self._listeners.values():
            try:
                s.close()
            except OSError:
                pass
        self._listeners.clear()

    def stop(self) -> None:
        self._stop.set()
        self.stop_rtde()
        self._close_listeners()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads.clear()

    def start_rtde(self) -> None:
        """(Re)open the RTDE server; the rest of the controller keeps running."""
        with self._lock:
            if self._rtde_thread is not None:
                return
            listener = self._listen(self.ports["rtde"])
            self._rtde_stop = threading.Event()
            self._rtde_thread = self._start_thread(self._accept_loop, "rtde", listener, self._serve_rtde,
                                                   self._rtde_stop)
            self._listeners["rtde"] = listener
            if self._rtde_served:
                self.counters["rtde_restarts"] += 1
            self._rtde_served = True

    def stop_rtde(self) -> None:
        """Close the RTDE server and drop its clients (what a client sees when the controller goes away)."""
        with self._lock:
            thread, self._rtde_thread = self._rtde_thread, None
            if thread is None:
                return
            self._rtde_stop.set()
            listener = self._listeners.pop("rtde", None)
            sessions, self._sessions = self._sessions, []
            self._input_owner.clear()
        if listener is not None:
            listener.close()
        for s in sessions:
            s.close()
        thread.join(timeout=2.0)

    def hold_data(self) -> None:
        """Stop sending data packages but keep every connection open (a stalled network or controller:
        ur_rtde notices only by its 2.5 s read deadline).  The controller keeps running."""
        self._data_held = True

    def release_data(self) -> None:
        self._data_held = False

    @property
    def rtde_running(self) -> bool:
        return self._rtde_thread is not None

    def _accept_loop(self, listener: socket.socket, handler, stop: threading.Event) -> None:
        while not stop.is_set() and not self._stop.is_set():
            try:
                conn, peer = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=handler, args=(conn, peer, stop), daemon=True,
                             name=f"virtual-ur-client-{peer[1]}").start()

    # -- snapshot ------------------------------------------------------------------------------------------

    def snapshot(self) -> dict:
        """The controller's state now (for tests and logs)."""
        with self._lock:
            return {"time": self._t, "q": list(self._q), "qd": list(self._qd), "tcp_pose": list(self._pose),
                    "following_trajectory": not self._commanded, "program_running": self._program_running,
                    "program_name": self._program_name, "motion": None if self._motion is None
                    else {k: (list(v) if isinstance(v, list) else v) for k, v in self._motion.items()},
                    "rtde_running": self.rtde_running, "rtde_clients": len(self._sessions),
                    "data_held": self._data_held,
                    "counters": dict(self.counters), "last_unsupported_command": self.last_unsupported_command,
                    "last_script": self.scripts[-1][:200] if self.scripts else "",
                    "input_registers": {k: v for k, v in self._values.items()
                                        if k.startswith("input_") and k.endswith(("_register_0", "_register_1"))}}

    # -- the controller tick -------------------------------------------------------------------------------

    def _tick_loop(self) -> None:
        t0 = time.monotonic()
        tick = 0
        while not self._stop.is_set():
            tick += 1
            delay = t0 + tick * TICK_S - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late = int(-delay / TICK_S)
                tick += late  # a late controller skips cycles and only sends the newest data
            with self._lock:
                self._step(tick)
                sessions = [] if self._data_held else [s for s in self._sessions if s.started and s.alive]
                t = self._t
                packets = []
                for s in sessions:
                    for k, (recipe, freq) in enumerate(s.outputs):
                        if t + 1e-9 >= s.next_send[k]:
                            s.next_send[k] = max(s.next_send[k] + 1.0 / freq, t + 0.5 / freq)
                            packets.append((s, recipe.pack(self._values)))
            for s, data in packets:  # outside the lock: a slow client must not stall the controller
                if s.send(data):
                    self.counters["data_packages_sent"] += 1
                else:
                    self._drop_session(s)

    def _step(self, tick: int) -> None:
        prev_t, prev_q, prev_pose = self._t, self._q, self._pose
        self._tick, self._t = tick, tick * TICK_S
        dt = self._t - prev_t
        if self._program_running:
            self._control_script_cycle()
        if not self._commanded:
            q = [float(v) for v in self.joint_trajectory(self._t)]
            if len(q) != 6 or not all(math.isfinite(v) for v in q):
                q = list(prev_q)  # a broken trajectory holds the arm rather than killing the tick
            vel = getattr(self.joint_trajectory, "velocity", None)
            qd = [float(v) for v in vel(self._t)] if vel else [(a - b) / dt for a, b in zip(q, prev_q)]
        else:
            q = self._move(prev_q, dt)
            qd = [(a - b) / dt for a, b in zip(q, prev_q)]
        X_prev, X_now = self._X_BT, forward_kinematics(q)
        pose = pose_vector(X_now)
        w = rotation_vector(X_now[:3, :3] @ X_prev[:3, :3].T) / dt
        self._X_BT = X_now
        tcp_speed = [(a - b) / dt for a, b in zip(pose[:3], prev_pose[:3])] + [float(v) for v in w]
        self._q, self._qd, self._pose = q, qd, pose
        v = self._values
        v["timestamp"] = self._t
        v["actual_q"] = v["target_q"] = tuple(q)
        v["actual_qd"] = v["target_qd"] = tuple(qd)
        v["actual_TCP_pose"] = v["target_TCP_pose"] = tuple(pose)
        v["actual_TCP_speed"] = v["target_TCP_speed"] = tuple(tcp_speed)
        v["robot_mode"] = ROBOT_MODE_RUNNING
        v["safety_mode"] = v["safety_status"] = SAFETY_MODE_NORMAL
        v["joint_mode"] = (JOINT_MODE_RUNNING,) * 6
        v["safety_status_bits"] = 1  # normal mode
        v["robot_status_bits"] = STATUS_POWER_ON | (STATUS_PROGRAM_RUNNING if self._program_running else 0)
        v["runtime_state"] = RUNTIME_PLAYING if self._program_running else RUNTIME_STOPPED
        v["speed_scaling"] = v["target_speed_fraction"] = 1.0
        v["actual_main_voltage"] = v["actual_robot_voltage"] = 48.0
        v["actual_joint_voltage"] = (48.0,) * 6
        v["joint_temperatures"] = (30.0,) * 6
        v["actual_execution_time"] = 0.1
        v["tool_temperature"] = 30.0

    def _move(self, q: list[float], dt: float) -> list[float]:
        m = self._motion
        if m is None:
            return list(q)
        if m["kind"] in ("movej", "servoj"):
            err = [t - a for t, a in zip(m["target"], q)]
            if m["kind"] == "movej":  # all joints arrive together, the farthest at the commanded speed
                far = max(abs(e) for e in err)
                f = 1.0 if far <= m["speed"] * dt else m["speed"] * dt / far
                new = [a + f * e for a, e in zip(q, err)]
            else:
                lim = MAX_JOINT_SPEED * dt
                new = [a + max(-lim, min(lim, e)) for a, e in zip(q, err)]
            if all(abs(t - a) < 1e-12 for t, a in zip(m["target"], new)):
                new = list(m["target"])
                m["arrived"] = True
        else:  # speedj
            new = [a + max(-MAX_JOINT_SPEED, min(MAX_JOINT_SPEED, v)) * dt for a, v in zip(q, m["velocity"])]
        return [max(-JOINT_LIMIT, min(JOINT_LIMIT, a)) for a in new]

    # -- the emulated ur_rtde control script --------------------------------------------------------------

    def _in_int(self, i: int) -> int:
        return int(self._values[f"input_int_register_{i + self._reg_offset_int}"])

    def _in_double(self, i: int) -> float:
        return float(self._values[f"input_double_register_{i + self._reg_offset_float}"])

    def _out_int(self, i: int, value: int) -> None:
        self._values[f"output_int_register_{i + self._reg_offset_int}"] = int(value)

    def _start_control_script(self, script: str) -> None:
        m_i = re.search(r"reg_offset_int\s*=\s*(\d+)", script)
        m_f = re.search(r"reg_offset_float\s*=\s*(\d+)", script)
        self._reg_offset_int = int(m_i.group(1)) if m_i else 0
        self._reg_offset_float = int(m_f.group(1)) if m_f else 0
        self._commanded = True  # from now on the arm holds or moves as commanded, not along the trajectory
        self._motion = None
        self._program_running = True
        self._program_name = "rtde_control"
        self._executing_cmd = False
        self._pending_done = False
        self._out_int(0, CONTROL_READY)  # signal_ready()

    def _stop_program(self) -> None:
        self._program_running = False
        self._executing_cmd = False
        self._pending_done = False
        self._motion = None  # a stopped program leaves the arm where it is

    def _control_script_cycle(self) -> None:
        cmd = self._in_int(0)
        if cmd in _REALTIME_COMMANDS:
            self._process(cmd)
            self._out_int(0, CONTROL_READY)
        elif cmd == CMD_NONE:
            self._executing_cmd = False
            if not self._pending_done:
                self._out_int(0, CONTROL_READY)
        elif not self._executing_cmd:
            self._executing_cmd = True
            self.counters["commands"] += 1
            if self._process(cmd) and not self._pending_done:
                self._out_int(0, CONTROL_DONE)
        if self._pending_done and self._motion is not None and self._motion.get("arrived"):
            self._pending_done = False
            self._out_int(0, CONTROL_DONE)
        m = self._motion
        if m is not None and m.get("async"):  # async progress register: bit 15 = running, op id in bits 24..30
            running = 0 if m.get("arrived") else 1 << 15
            self._out_int(2, (self._async_op_id & 0x7F) << 24 | running)

    def _process(self, cmd: int) -> bool:
        """Run one command; False if the program ended."""
        q_now = list(self._q)
        if cmd == CMD_MOVEJ:
            target = [max(-JOINT_LIMIT, min(JOINT_LIMIT, self._in_double(i))) for i in range(6)]
            speed = max(1e-6, min(MAX_JOINT_SPEED, self._in_double(6)))
            asynchronous = self._in_int(1) == 1
            self._motion = {"kind": "movej", "target": target, "speed": speed, "async": asynchronous,
                            "arrived": False}
            if asynchronous:
                self._async_op_id += 1
            else:
                self._pending_done = True
        elif cmd == CMD_SERVOJ:
            target = [max(-JOINT_LIMIT, min(JOINT_LIMIT, self._in_double(i))) for i in range(6)]
            self._motion = {"kind": "servoj", "target": target, "arrived": False}
        elif cmd == CMD_SPEEDJ:
            self._motion = {"kind": "speedj", "velocity": [self._in_double(i) for i in range(6)]}
        elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_STOPJ):
            self._motion = {"kind": "movej", "target": q_now, "speed": MAX_JOINT_SPEED, "arrived": True}
        elif cmd == CMD_STOP_SCRIPT:
            self._stop_program()
            return False
        else:  # the real script would run it; we do not pretend to
            self.counters["unsupported_commands"] += 1
            self.last_unsupported_command = cmd
            self._stop_program()
            return False
        return True

    # -- RTDE ----------------------------------------------------------------------------------------------

    def _drop_session(self, s: _RtdeSession) -> None:
        s.close()
        with self._lock:
            if s in self._sessions:
                self._sessions.remove(s)
            for name in [n for n, owner in self._input_owner.items() if owner is s]:
                del self._input_owner[name]

    def _serve_rtde(self, conn: socket.socket, peer, stop: threading.Event) -> None:
        s = _RtdeSession(conn, peer)
        with self._lock:
            if stop.is_set():
                s.close()
                return
            self._sessions.append(s)
            self.counters["rtde_connections"] += 1
        reader = rp.PacketReader()
        conn.settimeout(0.2)
        try:
            while s.alive and not stop.is_set() and not self._stop.is_set():
                try:
                    data = conn.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    break
                if not data:
                    break
                try:
                    packets = reader.feed(data)
                except rp.RtdeProtocolError:
                    self.counters["bad_packets"] += 1
                    continue
                for ptype, payload in packets:
                    try:
                        self._handle_rtde(s, ptype, payload)
                    except rp.RtdeProtocolError as exc:
                        self.counters["bad_packets"] += 1
                        s.send(rp.encode_text_message(str(exc), "virtual-ur", rp.ERROR_MESSAGE))
        finally:
            self._drop_session(s)

    def _handle_rtde(self, s: _RtdeSession, ptype: int, payload: bytes) -> None:
        if ptype == rp.REQUEST_PROTOCOL_VERSION:
            version = rp.decode_protocol_version_request(payload)
            accepted = version in (1, 2)
            if accepted:
                s.protocol_version = version
            s.send(rp.encode_accepted_reply(ptype, accepted))
        elif ptype == rp.GET_URCONTROL_VERSION:
            s.send(rp.encode_controller_version_reply(*CONTROLLER_VERSION))
        elif ptype == rp.CONTROL_PACKAGE_SETUP_OUTPUTS:
            frequency, names = rp.decode_setup_outputs_request(payload, s.protocol_version)
            if frequency is None:
                frequency = 125.0  # protocol v1 has no frequency field: the CB3 rate
            types = [rp.OUTPUT_TYPES.get(n, rp.NOT_FOUND) for n in names]
            ok = bool(names) and rp.NOT_FOUND not in types and 0 < frequency <= MAX_FREQUENCY
            recipe_id = 0
            if ok:
                with self._lock:
                    recipe_id = len(s.outputs) + 1
                    s.outputs.append((rp.Recipe(recipe_id, tuple(names), tuple(types)), float(frequency)))
                    s.next_send.append(self._t)
            s.send(rp.encode_setup_reply(ptype, recipe_id, types))
        elif ptype == rp.CONTROL_PACKAGE_SETUP_INPUTS:
            names = rp.decode_setup_inputs_request(payload)
            with self._lock:
                types = []
                for n in names:
                    owner = self._input_owner.get(n)
                    if n not in rp.INPUT_TYPES:
                        types.append(rp.NOT_FOUND)
                    elif owner is not None and owner is not s and owner.alive:
                        types.append(rp.IN_USE)
                    else:
                        types.append(rp.INPUT_TYPES[n])
                recipe_id = 0
                if names and all(t in rp.TYPE_FORMATS for t in types):
                    recipe_id = len(s.inputs) + 1
                    s.inputs[recipe_id] = rp.Recipe(recipe_id, tuple(names), tuple(types))
                    for n in names:
                        self._input_owner[n] = s
            s.send(rp.encode_setup_reply(ptype, recipe_id, types))
        elif ptype == rp.CONTROL_PACKAGE_START:
            with self._lock:
                s.started = bool(s.outputs) or bool(s.inputs)
                s.next_send = [self._t] * len(s.outputs)
            s.send(rp.encode_accepted_reply(ptype, s.started))
        elif ptype == rp.CONTROL_PACKAGE_PAUSE:
            s.started = False
            s.send(rp.encode_accepted_reply(ptype, True))
        elif ptype == rp.DATA_PACKAGE:
            recipe = s.inputs.get(payload[0] if payload else -1)
            if recipe is None:
                raise rp.RtdeProtocolError(f"data package for unknown input recipe {payload[:1].hex()}")
            values = recipe.unpack(payload)
            with self._lock:
                self._values.update(values)
            self.counters["input_packages"] += 1
        else:
            raise rp.RtdeProtocolError(f"unknown RTDE packet type {ptype}")

    # -- script ports ------------------------------------------------------------------------------------

    def _serve_script(self, conn: socket.socket, peer, stop: threading.Event) -> None:
        conn.settimeout(0.2)
        buffer = ""
        while not stop.is_set():
            try:
                data = conn.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            buffer += data.decode("utf-8", errors="replace")
            buffer = self._consume_programs(buffer)
        conn.close()

    def _consume_programs(self, buffer: str) -> str:
        """Take every complete program (``def name():`` ... top-level ``end``) or top-level statement off
        the front of ``buffer``; return the rest."""
        while True:
            stripped = buffer.lstrip()
            if not stripped:
                return ""
            if stripped.startswith(("def ", "sec ")):
                m = re.search(r"^end[ \t]*(\r?\n|$)", stripped, flags=re.MULTILINE)
                if m is None or (m.end() == len(stripped) and not m.group(1)):
                    return buffer  # not complete yet
                program, buffer = stripped[:m.end()], stripped[m.end():]
                self._run_program(program)
            else:
                if "\n" not in stripped:
                    return buffer
                line, buffer = stripped.split("\n", 1)
                self._run_program(line + "\n")

    def _run_program(self, program: str) -> None:
        with self._lock:
            self.counters["scripts_received"] += 1
            self.scripts.append(program)
            del self.scripts[:-5]  # keep the last few for inspection
            if "rtde_cmd" in program and "signal_ready" in program:
                self.counters["control_scripts"] += 1
                self._start_control_script(program)
            else:  # a new program replaces the running one on a real controller; we do not run it
                self.counters["other_programs"] += 1
                if self._program_running:
                    self._stop_program()

    # -- dashboard ---------------------------------------------------------------------------------------

    def _serve_dashboard(self, conn: socket.socket, peer, stop: threading.Event) -> None:
        conn.settimeout(0.2)
        try:
            conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
            buffer = b""
            while not stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    break
                buffer += data
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    request = line.decode("utf-8", errors="replace").strip()
                    reply, close = self._dashboard_reply(request)
                    conn.sendall(reply.encode("utf-8") + b"\n")
                    if close:
                        return
        except OSError:
            pass
        finally:
            conn.close()

    def _dashboard_reply(self, request: str) -> tuple[str, bool]:
        self.counters["dashboard_requests"] += 1
        low = request.lower()
        with self._lock:
            running = self._program_running
            if low == "polyscopeversion":
                return POLYSCOPE_VERSION, False
            if low == "get serial number":
                return SERIAL_NUMBER, False
            if low == "get robot model":
                return ROBOT_MODEL, False
            if low == "robotmode":
                return "Robotmode: RUNNING", False
            if low == "safetymode":
                return "Safetymode: NORMAL", False
            if low == "safetystatus":
                return "Safetystatus: NORMAL", False
            if low == "is in remote control":
                return "true", False
            if low == "running":
                return f"Program running: {'true' if running else 'false'}", False
            if low == "programstate":
                name = self._program_name or self._loaded_program or "<unnamed>"
                return f"{'PLAYING' if running else 'STOPPED'} {name}", False
            if low.startswith("load "):
                self._loaded_program = request[5:].strip()
                return f"Loading program: {self._loaded_program}", False
            if low == "get loaded program":
                return (f"Loaded program: {self._loaded_program}" if self._loaded_program
                        else "No program loaded"), False
            if low == "play":
                # loaded .urp programs are not interpreted: refuse rather than pretend
                return "Failed to execute: play", False
            if low == "stop":
                self._stop_program()
                return "Stopped", False
            if low == "pause":
                return "Pausing program", False
            if low == "power on":
                return "Powering on", False
            if low == "power off":
                return "Powering off", False
            if low == "brake release":
                return "Brake releasing", False
            if low == "unlock protective stop":
                return "Protective stop releasing", False
            if low == "close safety popup":
                return "closing safety popup", False
            if low == "close popup":
                return "closing popup", False
            if low.startswith("popup "):
                return "showing popup", False
            if low.startswith("addtolog "):
                return "Added log message", False
            if low == "isprogramsaved":
                return f"true {self._loaded_program or '<unnamed>'}", False
            if low == "restart safety":
                return "Restarting safety", False
            if low.startswith("setuserrole "):
                return f"Setting user role: {request[12:].strip()}", False
            if low == "shutdown":
                return "Shutting down", True
            if low == "quit":
                return "Disconnected", True
        return f"could not understand: '{request}'", False


# -- in a process of its own ------------------------------------------------------------------------------

_CONTROL_OPS = {"stop_rtde", "start_rtde", "hold_data", "release_data", "snapshot"}


def _serve_control(controller: VirtualUrController, stdin, stdout) -> None:
    """The ``--control`` loop: one JSON request per line on stdin (``{"op": "stop_rtde"}``), one JSON
    answer per line on stdout; ``quit`` or end of input (the parent is gone) ends it."""
    for line in stdin:
        try:
            op = json.loads(line)["op"]
        except (ValueError, KeyError, TypeError):
            op = None
        if op == "quit":
            print(json.dumps({"ok": True, "result": None}), file=stdout, flush=True)
            return
        if op not in _CONTROL_OPS:
            print(json.dumps({"ok": False, "error": f"unknown request {line.strip()!r}"}), file=stdout, flush=True)
            continue
        try:
            result = getattr(controller, op)()
            print(json.dumps({"ok": True, "result": result}), file=stdout, flush=True)
        except Exception as exc:  # noqa: BLE001 -- report it to the parent, keep serving
            print(json.dumps({"ok": False, "error": f"{type(exc).__name__}: {exc}"}), file=stdout, flush=True)


class VirtualUrProcess:
    """A :class:`VirtualUrController` in a process of its own: a subprocess running
    ``python -m vitadrake.hardware.virtual.ur --control`` (a subprocess rather than multiprocessing, so that
    the caller's script needs no ``if __name__ == "__main__"`` guard)::

        with VirtualUrProcess(host="127.0.0.1") as ur:
            rtde_receive.RTDEReceiveInterface(ur.host)
            ur.stop_rtde(); ur.start_rtde()   # the RTDE server goes away and comes back
            ur.hold_data(); ur.release_data() # data stops, connections stay open (a stall)
            ur.state()["q"]

    ``joint_trajectory`` must be picklable (a module-level function, or e.g. :class:`SinusoidTrajectory`);
    the child gets the caller's ``sys.path`` so that it can import it.
    """

    def __init__(self, host: str = "127.0.0.1", port_offset: int = 0,
                 joint_trajectory: Callable[[float], Sequence[float]] | None = None, start_timeout_s: float = 30.0):
        self.host = host
        self.port_offset = int(port_offset)
        self.joint_trajectory = joint_trajectory or SinusoidTrajectory()
        self.start_timeout_s = start_timeout_s
        self.ports = {k: v + self.port_offset for k, v in PORTS.items()}
        self._proc: subprocess.Popen | None = None
        self._call_lock = threading.Lock()

    def start(self) -> VirtualUrProcess:
        if self._proc is not None:
            raise RuntimeError("start: the virtual UR is already running")
        trajectory = base64.b64encode(pickle.dumps(self.joint_trajectory)).decode("ascii")
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "vitadrake.hardware.virtual.ur", "--host", self.host,
             "--port-offset", str(self.port_offset), "--control", "--trajectory-pickle", trajectory],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        first = self._readline(self.start_timeout_s)
        if first is None or first.strip() != self.host:
            err = ""
            try:
                self._proc.wait(timeout=2.0)  # it exits after a failed start: collect why
                err = self._proc.stderr.read()
            except subprocess.TimeoutExpired:
                pass
            self.close()
            raise RuntimeError(f"virtual UR on {self.host} did not start: {(first or '').strip()} {err.strip()}")
        return self

    def _readline(self, timeout: float) -> str | None:
        ready, _, _ = select.select([self._proc.stdout], [], [], timeout)
        if not ready:
            return None
        line = self._proc.stdout.readline()
        return line or None

    def _call(self, op: str, timeout: float = 10.0):
        if self._proc is None or self._proc.poll() is not None:
            raise RuntimeError(f"{op}: the virtual UR is not running")
        with self._call_lock:
            self._proc.stdin.write(json.dumps({"op": op}) + "\n")
            self._proc.stdin.flush()
            line = self._readline(timeout)
        if line is None:
            raise RuntimeError(f"{op}: the virtual UR did not answer within {timeout} s")
        reply = json.loads(line)
        if not reply["ok"]:
            raise RuntimeError(f"{op}: {reply['error']}")
        return reply["result"]

    def stop_rtde(self) -> None:
        """Close the RTDE server (port 30004) and drop its clients; dashboard and script ports stay up."""
        self._call("stop_rtde")

    def start_rtde(self) -> None:
        self._call("start_rtde")

    def hold_data(self) -> None:
        """Stop sending RTDE data packages, connections left open (see VirtualUrController.hold_data)."""
        self._call("hold_data")

    def release_data(self) -> None:
        self._call("release_data")

    def state(self) -> dict:
        """:meth:`VirtualUrController.snapshot` of the controller."""
        return self._call("snapshot")

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            if self._proc.poll() is None:
                self._proc.stdin.write(json.dumps({"op": "quit"}) + "\n")
                self._proc.stdin.flush()
                self._proc.wait(timeout=5.0)
        except (OSError, ValueError, subprocess.TimeoutExpired):
            pass
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        for f in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
            try:
                f.close()
            except OSError:
                pass
        self._proc = None

    def __enter__(self) -> VirtualUrProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: Sequence[str] | None = None) -> int:
    """Serve a virtual UR5e controller; print its address on the first line; serve until interrupted."""
    parser = argparse.ArgumentParser(prog="vitadrake virtual-ur", description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1",
                        help="loopback address to serve on (default 127.0.0.1; use 127.0.0.2, ... for more arms)")
    parser.add_argument("--port-offset", type=int, default=0,
                        help="add this to every port (ur_rtde clients need 0: their ports are fixed)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: serve until interrupted)")
    parser.add_argument("--control", action="store_true",
                        help="take JSON requests on stdin, one a line (used by VirtualUrProcess); stop at end of input")
    parser.add_argument("--trajectory-pickle", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(list(argv) if argv is not None else None)
    lo, hi = 1 - min(PORTS.values()), 65535 - max(PORTS.values())
    if not lo <= args.port_offset <= hi:   # socket.bind raises OverflowError beyond 65535
        print(f"vitadrake virtual-ur: --port-offset: expected {lo} to {hi} (every port, {min(PORTS.values())} to "
              f"{max(PORTS.values())}, must stay in 1..65535), got {args.port_offset}", file=sys.stderr)
        return 2
    if args.duration is not None and not (args.duration > 0 and math.isfinite(args.duration)):
        print(f"vitadrake virtual-ur: --duration: expected a positive number of seconds, got {args.duration}",
              file=sys.stderr)
        return 2
    trajectory = None
    if args.trajectory_pickle:
        trajectory = pickle.loads(base64.b64decode(args.trajectory_pickle))  # from our own parent process
    try:
        controller = VirtualUrController(args.host, args.port_offset, trajectory).start()
    except OSError as exc:
        print(f"virtual UR: cannot serve on {args.host}: {exc}", file=sys.stderr, flush=True)
        return 1
    print(controller.host, flush=True)
    print("virtual UR5e: " + ", ".join(f"{k} {v}" for k, v in controller.ports.items())
          + f"; controller {'.'.join(map(str, CONTROLLER_VERSION))}; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        if args.control:
            _serve_control(controller, sys.stdin, sys.stdout)
        else:
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    finally:
        controller.stop()
        c = controller.counters
        print(f"served {c['rtde_connections']} RTDE connections, {c['data_packages_sent']} data packages, "
              f"{c['scripts_received']} scripts", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

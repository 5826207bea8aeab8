"""UrRtdeReceiver: one UR arm's measured state over RTDE (ur_rtde's ``RTDEReceiveInterface``) as a LeafSystem.

Read-only: it never sends a command (motion lives in :mod:`vitadrake.hardware.ur_rtde_commander`).

Every ``period_s`` (default 10 ms; the controller streams at ``frequency``, default 500 Hz) a periodic
unrestricted update copies ur_rtde's latest sample into the Context's abstract state, unchanged, and the
outputs are computed from that state (the same update runs at initialization and as a forced event, which
the station triggers before its first frame until a first sample arrives):

* ``joint_positions`` (6, rad) and ``joint_velocities`` (6, rad/s): ``actual_q`` / ``actual_qd``;
* ``X_BT`` (RigidTransform): the TCP pose in the robot's base frame, from ``actual_TCP_pose`` (x, y, z and
  a rotation vector); ``tcp_pose_vector`` (6) is that vector as the controller sent it;
* ``controller_time`` (1, s): the controller's ``timestamp`` of the sample;
* ``robot_mode``, ``safety_mode`` (1 each; UR's codes, e.g. 7 RUNNING, 1 NORMAL; -1 before a first sample);
* ``status`` (:class:`UrRtdeStatus`): connected, stale, samples, repeated and missed samples, disconnects,
  reconnects, connection attempts, the last error.

Connection faults never stop the Diagram.  When the link drops (ur_rtde marks it disconnected when the
server closes it, or after 2.5 s without data) the outputs hold the last sample, ``status.stale`` is set,
and the receiver tries to reconnect at most once per ``reconnect_interval_s`` (host time).  A sample is
also flagged stale when the controller timestamp has not advanced for ``stale_after_s`` of host time.

Blocking, measured with ur_rtde 1.6.5 and documented because a dead server must not hang the Diagram:

* connected: getters of cached values only (microseconds);
* disconnected: at most one attempt per ``reconnect_interval_s``.  An attempt first probes the server with
  a plain socket (TCP connect + an RTDE protocol-version request, each bounded by ``probe_timeout_s``), so
  an unreachable host or a closed port costs at most ``2 * probe_timeout_s``.  Only when the probe is
  answered is a new ``RTDEReceiveInterface`` built; its constructor waits for the first data package but
  gives up after ur_rtde's 2.5 s deadline.  Worst case per attempt: ``2 * probe_timeout_s + 2.5 s`` (plus
  the handshake round trips).  ur_rtde's own ``reconnect()`` is *not* used: with a server that answers the
  handshake and then sends no data it waits for the first package forever.  (A server that accepts the
  probe and then stops answering in the middle of ur_rtde's handshake would still block inside ur_rtde,
  whose handshake reads have no deadline; that cannot be bounded from Python in this process.)
* a dropped ``RTDEReceiveInterface`` is not destroyed at once (its destructor sleeps 0.5 s): up to
  ``_MAX_RETIRED`` are kept and destroyed in :meth:`close`.

LeafSystem rule: everything that changes during a run (the sample, the counters, the time of the last
attempt) lives in the Context's abstract state.  The one exception is the connection object itself, an
I/O resource held by the system like a file handle; it is shared by every Context of this system.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import time

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import LeafSystem

from vitadrake.hardware import rtde_protocol as rp

NUM_JOINTS = 6
VARIABLES = ("timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "robot_mode", "safety_mode")
_MAX_RETIRED = 8


@dataclasses.dataclass
class UrReading:
    """One sample as the controller sent it."""

    valid: bool = False
    timestamp: float = float("nan")   # controller time, s
    q: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(NUM_JOINTS))
    v: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(NUM_JOINTS))
    tcp_pose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(6))  # x, y, z, rotation vector
    robot_mode: int = -1
    safety_mode: int = -1
    host_time_s: float = float("nan")  # time.monotonic() when it was read


@dataclasses.dataclass
class UrRtdeStatus:
    connected: bool = False
    stale: bool = True               # the outputs are not a fresh sample
    samples: int = 0                 # new samples (controller timestamp advanced)
    repeated_samples: int = 0        # updates that found no new sample (a stale packet)
    late_samples: int = 0            # new samples older than usual (see UrRtdeReceiver, late_after_s)
    min_clock_offset_s: float = math.inf  # smallest host time - controller time seen: the usual latency
    connections: int = 0             # successful connections, the first one included
    disconnects: int = 0             # connected -> disconnected transitions
    reconnects: int = 0              # successful connections after the first one
    connect_attempts: int = 0
    failed_attempts: int = 0
    last_attempt_host_time_s: float = -math.inf
    last_sample_host_time_s: float = float("nan")
    last_error: str = ""


def probe_rtde(host: str, port: int = rp.PORT, timeout_s: float = 0.2) -> str:
    """'' if an RTDE server at ``host:port`` answers a protocol-version request within ``timeout_s`` (for
    the connect and again for the reply), else why not."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            s.sendall(rp.encode_protocol_version_request(rp.PROTOCOL_VERSION))
            reader = rp.PacketReader()
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                data = s.recv(64)
                if not data:
                    return "the server closed the connection"
                for ptype, _ in reader.feed(data):
                    if ptype == rp.REQUEST_PROTOCOL_VERSION:
                        return ""
            return "no answer to the protocol version request"
    except (OSError, rp.RtdeProtocolError) as exc:
        return f"{type(exc).__name__}: {exc}"


def X_BT_from_pose_vector(pose) -> RigidTransform:
    """UR's (x, y, z, rx, ry, rz) -- position and rotation vector -- as a RigidTransform."""
    p = np.asarray(pose, dtype=float).reshape(6)
    angle = float(np.linalg.norm(p[3:]))
    R = RotationMatrix() if angle < 1e-15 else RotationMatrix(AngleAxis(angle, p[3:] / angle))
    return RigidTransform(R, p[:3])


def _default_factory(host: str, frequency: float, variables: list[str]):
    import rtde_receive  # ur_rtde; imported here so that the module loads without it

    return rtde_receive.RTDEReceiveInterface(host, frequency, variables)


class UrRtdeReceiver(LeafSystem):
    def __init__(self, host: str, frequency: float = 500.0, period_s: float = 0.01,
                 reconnect_interval_s: float = 1.0, probe_timeout_s: float = 0.2, stale_after_s: float = 0.1,
                 late_after_s: float = 0.05, interface_factory=None):
        """``host``: the arm's controller (the station takes it from the scenario).  A new sample is *late*
        when its host-minus-controller time exceeds the smallest one seen by more than ``late_after_s``.
        ``interface_factory(host, frequency, variables)`` builds the connection (default: ur_rtde's
        RTDEReceiveInterface)."""
        super().__init__()
        for name, value in (("frequency", frequency), ("period_s", period_s),
                            ("reconnect_interval_s", reconnect_interval_s), ("probe_timeout_s", probe_timeout_s),
                            ("stale_after_s", stale_after_s), ("late_after_s", late_after_s)):
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"UrRtdeReceiver: {name} must be a positive number, got {value!r}")
        if frequency > 500:
            raise ValueError(f"UrRtdeReceiver: frequency {frequency} Hz is above the controller's 500 Hz")
        self._host = host
        self._frequency = float(frequency)
        self._reconnect_interval_s = float(reconnect_interval_s)
        self._probe_timeout_s = float(probe_timeout_s)
        self._stale_after_s = float(stale_after_s)
        self._late_after_s = float(late_after_s)
        self._factory = interface_factory or _default_factory
        self._interface = None   # the I/O resource (see the module docstring); not state
        self._retired = []       # dropped interfaces, destroyed in close()
        self._reading_index = self.DeclareAbstractState(AbstractValue.Make(UrReading()))
        self._status_index = self.DeclareAbstractState(AbstractValue.Make(UrRtdeStatus()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        # The same read, on demand (``ExecuteForcedEvents``): the station reads every device until each
        # has given a first sample before its first frame (HardwareHandles.wait_for_first_samples).
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)
        state = {self.all_state_ticket()}
        self.DeclareVectorOutputPort("joint_positions", NUM_JOINTS,
                                     lambda c, o: o.SetFromVector(self._reading(c).q), prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("joint_velocities", NUM_JOINTS,
                                     lambda c, o: o.SetFromVector(self._reading(c).v), prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort("X_BT", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(X_BT_from_pose_vector(self._reading(c).tcp_pose)),
                                       prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("tcp_pose_vector", 6,
                                     lambda c, o: o.SetFromVector(self._reading(c).tcp_pose),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("controller_time", 1,
                                     lambda c, o: o.SetFromVector([self._reading(c).timestamp]),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("robot_mode", 1,
                                     lambda c, o: o.SetFromVector([self._reading(c).robot_mode]),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("safety_mode", 1,
                                     lambda c, o: o.SetFromVector([self._reading(c).safety_mode]),
                                     prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(UrRtdeStatus()),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._status_index).get_value()),
                                       prerequisites_of_calc=state)

    @property
    def host(self) -> str:
        return self._host

    def _reading(self, context) -> UrReading:
        return context.get_abstract_state(self._reading_index).get_value()

    # -- the update ----------------------------------------------------------------------------------------

    def _connected(self) -> bool:
        try:
            return self._interface is not None and bool(self._interface.isConnected())
        except RuntimeError:
            return False

    def _try_connect(self, status: UrRtdeStatus, now: float) -> None:
        status.last_attempt_host_time_s = now
        status.connect_attempts += 1
        why = probe_rtde(self._host, rp.PORT, self._probe_timeout_s)
        if not why:
            if self._interface is not None:  # never reuse it: ur_rtde's reconnect() can wait forever
                self._retire(self._interface)
                self._interface = None
            try:
                self._interface = self._factory(self._host, self._frequency, list(VARIABLES))
            except RuntimeError as exc:
                why = str(exc) or type(exc).__name__
            else:
                if not self._connected():
                    why = "connected, but no data within ur_rtde's 2.5 s deadline"
        if why:
            status.failed_attempts += 1
            status.last_error = why
            return
        if status.connections:
            status.reconnects += 1
        status.connections += 1
        status.connected = True
        status.min_clock_offset_s = math.inf  # a restarted controller has a new clock
        status.last_error = ""

    def _retire(self, interface) -> None:
        self._retired.append(interface)
        while len(self._retired) > _MAX_RETIRED:
            self._retired.pop(0)  # destroying it costs ur_rtde's 0.5 s disconnect sleep

    def _sample(self) -> UrReading | None:
        """The latest sample, read consistently (the timestamp is the same before and after)."""
        i = self._interface
        for _ in range(3):
            t0 = i.getTimestamp()
            q, v, pose = i.getActualQ(), i.getActualQd(), i.getActualTCPPose()
            robot_mode, safety_mode = i.getRobotMode(), i.getSafetyMode()
            if i.getTimestamp() == t0:
                return UrReading(True, float(t0), np.asarray(q, dtype=float), np.asarray(v, dtype=float),
                                 np.asarray(pose, dtype=float), int(robot_mode), int(safety_mode), time.monotonic())
        return None

    def _update(self, context, state) -> None:
        status = dataclasses.replace(context.get_abstract_state(self._status_index).get_value())
        reading = self._reading(context)
        now = time.monotonic()
        if not self._connected():
            if status.connected:
                status.connected = False
                status.disconnects += 1
            if now - status.last_attempt_host_time_s >= self._reconnect_interval_s:
                self._try_connect(status, now)
        if status.connected and self._connected():
            try:
                sample = self._sample()
            except RuntimeError as exc:  # ur_rtde has no sample yet / lost it: treat as no new data
                sample, status.last_error = None, str(exc)
            if sample is not None and sample.timestamp != reading.timestamp:
                offset = sample.host_time_s - sample.timestamp  # latency + a constant clock difference
                if offset > status.min_clock_offset_s + self._late_after_s:
                    status.late_samples += 1
                status.min_clock_offset_s = min(status.min_clock_offset_s, offset)
                reading = sample
                status.samples += 1
                status.last_sample_host_time_s = sample.host_time_s
            else:
                status.repeated_samples += 1
        else:
            status.connected = False
        fresh = status.connected and reading.valid and now - reading.host_time_s <= self._stale_after_s
        status.stale = not fresh
        state.get_mutable_abstract_state(self._reading_index).set_value(reading)
        state.get_mutable_abstract_state(self._status_index).set_value(status)

    def close(self) -> None:
        """Drop the connection (each ur_rtde interface takes 0.5 s to destroy)."""
        interfaces = self._retired + ([self._interface] if self._interface is not None else [])
        self._interface, self._retired = None, []
        for i in interfaces:
            try:
                i.disconnect()
            except RuntimeError:
                pass
        del interfaces

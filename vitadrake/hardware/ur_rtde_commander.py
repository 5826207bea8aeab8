"""UrRtdeCommander: scripted joint motions of one UR arm over ur_rtde's ``RTDEControlInterface``.

This system exists only for scripted motions, and **it can be built only with** ``allow_motion=True``;
otherwise its constructor raises :class:`MotionNotAllowedError`.  By default nothing in vitadrake moves an
arm (the receiver, :mod:`vitadrake.hardware.ur_rtde_receiver`, is read-only).

Building it connects at once (ur_rtde's constructor talks to the dashboard, uploads its control script to
the script port and starts RTDE), and fails loudly when the controller cannot be reached: a motion that
was asked for should not silently not happen.

Input ``q_command`` (6, rad).  Every ``period_s`` it is checked -- six finite values within the joint
limits, +-2 pi and the elbow's +-pi (beyond it the forearm folds into the upper arm: the controller's
software limits allow it, the arm's construction does not), else a ``ValueError`` naming the input --
and then, by ``mode``:

* ``"moveJ"`` (default): when the command differs from the last target sent by more than
  ``target_tolerance`` (rad), an asynchronous ``moveJ(q, speed, acceleration)`` is sent (asynchronous so
  the Diagram is not blocked while the arm travels; a new target replaces the old one);
* ``"servoJ"``: ``servoJ(q, speed, acceleration, period_s, lookahead_time, gain)`` every period, for
  streamed set points.

``speed`` (rad/s) must be in (0, pi] (180 deg/s, the UR5e's joint speed limit) and ``acceleration``
(rad/s^2) in (0, 40].  A command the controller refuses raises ``RuntimeError``.  The ``status`` output
(:class:`CommanderStatus`) counts commands sent and keeps the last target.  :meth:`close` stops the motion
and the control script.  Context state: the last target and the counters; the connection is the one
resource held by the system.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

NUM_JOINTS = 6
JOINT_LIMIT = 2.0 * math.pi
ELBOW = 2                     # the elbow's index in ur_rtde's joint order
JOINT_LIMITS = tuple(math.pi if j == ELBOW else JOINT_LIMIT for j in range(6))
MAX_SPEED = math.pi           # rad/s (180 deg/s)
MAX_ACCELERATION = 40.0       # rad/s^2, ur_rtde's joint acceleration bound
MODES = ("moveJ", "servoJ")


class MotionNotAllowedError(RuntimeError):
    """A system that moves a robot was built without ``allow_motion=True``."""


@dataclasses.dataclass
class CommanderStatus:
    commands_sent: int = 0
    last_target: np.ndarray | None = None


def validate_joint_command(q, name: str = "q_command") -> np.ndarray:
    """The command as six floats, or a ValueError that names the input and what is wrong with it."""
    try:
        arr = np.asarray(q, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"input '{name}': not a vector of numbers ({exc})") from None
    if arr.size != NUM_JOINTS:
        raise ValueError(f"input '{name}': expected {NUM_JOINTS} joint positions, got {arr.size}")
    bad = [j for j in range(NUM_JOINTS) if not math.isfinite(arr[j])]
    if bad:
        raise ValueError(f"input '{name}': joint(s) {bad} are not finite: {arr.tolist()}")
    out = [j for j in range(NUM_JOINTS) if abs(arr[j]) > JOINT_LIMITS[j]]
    if out:
        raise ValueError(f"input '{name}': joint(s) {out} outside the joint limits (+-2 pi; the elbow, joint {ELBOW}, "
                         f"+-pi): {arr.tolist()}")
    return arr


def _default_factory(host: str, frequency: float):
    import rtde_control  # ur_rtde; imported here so that the module loads without it

    return rtde_control.RTDEControlInterface(host, frequency)


class UrRtdeCommander(LeafSystem):
    def __init__(self, host: str, *, allow_motion: bool = False, mode: str = "moveJ", speed: float = 0.5,
                 acceleration: float = 1.0, period_s: float = 0.02, lookahead_time: float = 0.1,
                 gain: float = 300.0, target_tolerance: float = 1e-4, frequency: float = 500.0,
                 interface_factory=None):
        """``interface_factory(host, frequency)`` builds the connection (default: ur_rtde's
        RTDEControlInterface)."""
        if allow_motion is not True:
            raise MotionNotAllowedError(
                f"UrRtdeCommander({host!r}): motion was not allowed; build it with allow_motion=True "
                "only for a scripted motion you mean to run")
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"UrRtdeCommander: mode must be one of {MODES}, got {mode!r}")
        if not (0 < speed <= MAX_SPEED):
            raise ValueError(f"UrRtdeCommander: speed {speed!r} rad/s is outside (0, pi] (180 deg/s)")
        if not (0 < acceleration <= MAX_ACCELERATION):
            raise ValueError(f"UrRtdeCommander: acceleration {acceleration!r} rad/s^2 is outside (0, 40]")
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"UrRtdeCommander: period_s must be a positive number, got {period_s!r}")
        self._host = host
        self._mode = mode
        self._speed, self._acceleration = float(speed), float(acceleration)
        self._period_s = float(period_s)
        self._lookahead_time, self._gain = float(lookahead_time), float(gain)
        self._tolerance = float(target_tolerance)
        self._interface = (interface_factory or _default_factory)(host, frequency)  # the resource, not state
        self._command = self.DeclareVectorInputPort("q_command", NUM_JOINTS)
        self._status_index = self.DeclareAbstractState(AbstractValue.Make(CommanderStatus()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(CommanderStatus()),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._status_index).get_value()),
                                       prerequisites_of_calc={self.all_state_ticket()})

    @property
    def host(self) -> str:
        return self._host

    def _update(self, context, state) -> None:
        if not self._command.HasValue(context):
            return  # nothing commanded: nothing sent
        q = validate_joint_command(self._command.Eval(context), self._command.get_name())
        status = dataclasses.replace(context.get_abstract_state(self._status_index).get_value())
        if self._mode == "moveJ":
            if status.last_target is not None and np.max(np.abs(q - status.last_target)) <= self._tolerance:
                return
            ok = self._interface.moveJ(q.tolist(), self._speed, self._acceleration, True)
        else:
            ok = self._interface.servoJ(q.tolist(), self._speed, self._acceleration, self._period_s,
                                        self._lookahead_time, self._gain)
        if not ok:
            raise RuntimeError(f"UrRtdeCommander({self._host!r}): the controller refused {self._mode} to "
                               f"{q.tolist()} (input '{self._command.get_name()}')")
        status.commands_sent += 1
        status.last_target = q
        state.get_mutable_abstract_state(self._status_index).set_value(status)

    def close(self) -> None:
        """Stop the motion and the control script, and disconnect."""
        i, self._interface = self._interface, None
        if i is None:
            return
        try:
            if self._mode == "servoJ":
                i.servoStop()
            else:
                i.stopJ(2.0, False)
            i.stopScript()
        finally:
            i.disconnect()

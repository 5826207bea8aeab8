"""AbilityHandDriver: a PSYONIC Ability Hand over its UART (pyserial) as a Drake LeafSystem.

Every ``period_s`` (default 10 ms, well inside the hand's 300 ms API timeout) the driver sends one
command and reads the reply, both in reply variant 1 (positions, currents and FSR): a read-only command
(header 0xA0, no data: ``[0x50, 0xA0, checksum]``) unless the driver was built with
``allow_motion=True`` and its ``position_command`` input is connected, in which case it sends that
input as a position command (header 0x10). Nothing moves the hand unless motion was allowed explicitly.
A forced event (``ExecuteForcedEvents``, which the station triggers before its first frame until the
hand has replied) makes one exchange with a read-only command, whatever ``allow_motion`` says.

The latest good reply is kept in the Context's state (abstract state, updated by a periodic
unrestricted update), so outputs are what the hand last said:

* ``actuated_positions`` (6, rad): index, middle, ring, pinky, thumb flexor, thumb rotator;
* ``joint_positions`` (10, rad) in the order of the Ability Hand models' joints, ``JOINT_ORDER``
  (index_q1, index_q2, ..., thumb_q1 (rotator), thumb_q2 (flexor)); each finger's distal q2 comes from
  the exact four-bar coupling (vitadrake.geometry.four_bar);
* ``actuated_currents`` (6, A) in the same order;
* ``fsr`` (30 raw 12-bit counts, FSR order): what the estimator's taxel thresholds are stated in;
* ``fsr_force`` (30, N): the same readings through PSYONIC's conversion
  (vitadrake.hardware.ability_hand_protocol.fsr_force_n: 0 for 0 counts, else 0.88 .. 6.96 N);
* ``status`` (HandStatus: replies received, bad frames and why, missed replies, time of the last reply,
  the last signed collision byte and how many replies reported a collision).

A bad frame or a missing reply is counted and reported, never raised: the outputs keep the last good
reading. The serial port is an I/O resource held by the system (like a file), not state.
"""

import dataclasses
import time
from collections import Counter

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from vitadrake.geometry import four_bar
from vitadrake.hardware import ability_hand_protocol as ahp

JOINT_ORDER = ("index_q1", "index_q2", "middle_q1", "middle_q2", "ring_q1", "ring_q2", "pinky_q1", "pinky_q2",
               "thumb_q1", "thumb_q2")


@dataclasses.dataclass
class HandReading:
    valid: bool = False
    positions: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(ahp.NUM_JOINTS))
    currents: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(ahp.NUM_JOINTS))
    fsr: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(ahp.NUM_FSR))
    host_time_s: float = float("nan")   # time.time() when the reply arrived


@dataclasses.dataclass
class HandStatus:
    replies: int = 0
    missed_replies: int = 0
    bad_frames: int = 0
    frame_errors: dict = dataclasses.field(default_factory=dict)
    last_reply_host_time_s: float = float("nan")
    hot_cold: int = 0              # the last reply's signed collision byte (0: none)
    collision_replies: int = 0     # replies whose collision byte was not 0


def joint_positions_from_actuated(actuated: np.ndarray) -> np.ndarray:
    """The hand model's ten joint angles (``JOINT_ORDER``) from the six actuated ones."""
    a = np.asarray(actuated, dtype=float).reshape(ahp.NUM_JOINTS)
    fingers = np.clip(a[:4], 0.0, None)  # the linkage is defined from the open finger on
    distal = np.asarray(four_bar.distal_angle(fingers), dtype=float)
    q = np.empty(len(JOINT_ORDER))
    q[0:8:2], q[1:8:2] = a[:4], distal
    q[8], q[9] = a[5], a[4]  # thumb_q1 is the rotator, thumb_q2 the flexor
    return q


class AbilityHandDriver(LeafSystem):
    def __init__(self, port, period_s: float = 0.01, allow_motion: bool = False, reply_timeout_s: float = 0.02):
        """``port``: a serial device path (opened at 460800 baud) or an open pyserial-like object."""
        super().__init__()
        if not 0 < period_s < ahp.API_TIMEOUT_S:
            raise ValueError(f"period_s must be positive and below the hand's {ahp.API_TIMEOUT_S} s API "
                             f"timeout, got {period_s}")
        if isinstance(port, str):
            import serial

            port = serial.Serial(port, ahp.BAUD_RATE, timeout=0)
        self._serial = port
        self._allow_motion = bool(allow_motion)
        self._reply_timeout_s = reply_timeout_s
        self._decoder = ahp.FrameDecoder("reply")
        self._command = self.DeclareVectorInputPort("position_command", ahp.NUM_JOINTS)
        self._reading_index = self.DeclareAbstractState(AbstractValue.Make(HandReading()))
        self._status_index = self.DeclareAbstractState(AbstractValue.Make(HandStatus()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._exchange)
        # One exchange on demand (``ExecuteForcedEvents``), always read-only: the station reads every
        # device until each has given a first sample before its first frame, and that never moves a hand.
        self.DeclareForcedUnrestrictedUpdateEvent(lambda context, state: self._exchange(context, state, read_only=True))
        state = {self.all_state_ticket()}
        self.DeclareVectorOutputPort("actuated_positions", ahp.NUM_JOINTS,
                                     lambda c, o: o.SetFromVector(self._reading(c).positions),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("joint_positions", len(JOINT_ORDER),
                                     lambda c, o: o.SetFromVector(joint_positions_from_actuated(self._reading(c).positions)),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("actuated_currents", ahp.NUM_JOINTS,
                                     lambda c, o: o.SetFromVector(self._reading(c).currents),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("fsr", ahp.NUM_FSR, lambda c, o: o.SetFromVector(self._reading(c).fsr),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("fsr_force", ahp.NUM_FSR,
                                     lambda c, o: o.SetFromVector(ahp.fsr_force_n(self._reading(c).fsr)),
                                     prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(HandStatus()),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._status_index).get_value()),
                                       prerequisites_of_calc=state)

    @property
    def allow_motion(self) -> bool:
        return self._allow_motion

    def _reading(self, context) -> HandReading:
        return context.get_abstract_state(self._reading_index).get_value()

    def _request(self, context, read_only: bool = False) -> bytes:
        if not read_only and self._allow_motion and self._command.HasValue(context):
            return ahp.encode_command("position", self._command.Eval(context), variant=1)
        return ahp.encode_command("read_only", variant=1)

    def _exchange(self, context, state, read_only: bool = False):
        status = dataclasses.replace(context.get_abstract_state(self._status_index).get_value())
        reading = self._reading(context)
        self._serial.write(ahp.frame(self._request(context, read_only)))
        reply = None
        deadline = time.monotonic() + self._reply_timeout_s
        while reply is None and time.monotonic() < deadline:
            chunk = self._serial.read(self._serial.in_waiting or 1)
            for payload in self._decoder.feed(chunk):
                try:
                    decoded = ahp.decode_reply(payload)
                except ValueError:
                    continue  # counted by the decoder already when malformed
                if decoded.fsr is not None:
                    reply = decoded
            if not chunk:
                time.sleep(0.0005)
        status.bad_frames = self._decoder.bad_frames
        status.frame_errors = dict(Counter(self._decoder.errors))
        if reply is None:
            status.missed_replies += 1
        else:
            now = time.time()
            reading = HandReading(True, np.asarray(reply.positions, dtype=float),
                                  np.asarray(reply.currents, dtype=float), np.asarray(reply.fsr, dtype=float), now)
            status.replies += 1
            status.last_reply_host_time_s = now
            status.hot_cold = reply.status
            status.collision_replies += reply.status != 0
        state.get_mutable_abstract_state(self._reading_index).set_value(reading)
        state.get_mutable_abstract_state(self._status_index).set_value(status)

    def close(self) -> None:
        self._serial.close()

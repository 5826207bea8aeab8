"""FrameSampler: one consistent frame of every device, taken just before each estimator tick.

The devices update at their own rates (RTDE receivers and hand drivers every 10 ms, the camera twice
per frame period). The estimator, the backbone and the session recorder must all see *the same*
frame, and a replay must see what the live run saw. In Drake, every update event at one instant reads
the state from before that instant's updates, and an instant's publish events come before its updates;
devices read directly would hand each reader whatever their own updates last left, at their own rates.
So this system latches everything once per frame period ``period_s``, ``lead_s`` before the
estimator's tick (offset ``period_s - lead_s``; also at initialization), and the estimator, the backbone
and the recorder (which latches the same inputs at the tick and writes them with the tick's estimate one
period later: vitadrake.replay.log_recorder) all read the latch, which does not change at their instant. (``vitadrake run``
reads every device until each has given a sample before it initializes the Diagram, so the latch at
initialization, the session's first frame, is a measurement: HardwareHandles.wait_for_first_samples.)

Inputs (named per robot ``r``): ``{r}_arm_q`` (6, ur_rtde order) and ``{r}_arm_status`` (UrRtdeStatus)
for robots with an arm; ``{r}_hand_q`` (10, AbilityHandDriver.JOINT_ORDER), ``{r}_fsr`` (30) and
``{r}_hand_status`` (HandStatus) for every robot; with a camera ``color_image``, ``depth_image`` and
``camera_frame_number`` (1).

Outputs: ``robot_positions`` (the RobotModel's position order: each device's joints placed by joint
name), ``taxel_values`` (the hands' FSR values, hands in scenario order, each in its taxel layout's
order), ``color_image``, ``depth_image``, and ``status`` (:class:`SamplerStatus`: frames latched and,
per device, frames in which its reading was stale -- the camera's frame number did not advance, an
arm's sample was stale, a hand's last reply is older than ``hand_stale_after_s``). State: the latched
frame and the counters (abstract state).

A device that has never given a sample (an arm whose controller cannot be reached, a hand that never
replied) or whose last one is older than ``unmeasured_after_s`` (it dropped; the scenario's
``hardware.unmeasured_after_s``, 0.5 s by default) has no measured joint
angles: the device's outputs hold zeros or an old reading, which the estimator would take as the
robot's pose and from which it would place the taxels. So its joints in ``robot_positions`` (and a
hand's FSR values in ``taxel_values``) are NaN in that frame -- the estimator's bad-input path
(``ActiveTaxels.valid`` false, the feasibility report invalid: no touch-based pose), an empty robot mask,
and NaN in the session log, which marks the frame -- and ``status`` counts the frames
(``unmeasured_arm_frames``, ``unmeasured_hand_frames``). A shorter outage holds the last reading.
"""

import dataclasses
import math
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageDepth32F, ImageRgba8U

from vitadrake.hardware.ability_hand_driver import JOINT_ORDER, HandStatus
from vitadrake.hardware.ur_rtde_receiver import UrRtdeStatus

NUM_FSR = 30


@dataclasses.dataclass
class SampledFrame:
    robot_positions: np.ndarray
    taxel_values: np.ndarray
    color: np.ndarray | None = None     # ImageRgba8U pixels (H, W, 4): Drake images cannot be Python state
    depth: np.ndarray | None = None     # ImageDepth32F pixels (H, W, 1)
    camera_frame_number: int = 0


@dataclasses.dataclass
class SamplerStatus:
    frames: int = 0
    late_camera_frames: int = 0                      # the camera had no new frame since the last latch
    stale_arm_frames: dict[str, int] = dataclasses.field(default_factory=dict)
    stale_hand_frames: dict[str, int] = dataclasses.field(default_factory=dict)
    # frames in which the device's joints (and a hand's FSR values) were NaN: never measured, or dropped
    unmeasured_arm_frames: dict[str, int] = dataclasses.field(default_factory=dict)
    unmeasured_hand_frames: dict[str, int] = dataclasses.field(default_factory=dict)


def position_map(robot_model, robots) -> tuple:
    """([(robot, [positions of its 6 arm joints])], [(robot, [positions of its 10 hand joints])]) in
    RobotModel order, from the plant's joints by name; ValueError naming a joint the devices do not
    cover."""
    plant = robot_model.plant
    arms, hands, covered = [], [], set()
    for k, robot in enumerate(robots):
        spec = robot_model.specs[k]
        if spec.arm is not None:
            idx = [plant.GetJointByName(j, robot_model.arm_instances[k]).position_start() for j in spec.arm.joints]
            arms.append((robot.name, idx))
            covered.update(idx)
        hand_instance = robot_model.hand_instances[k]
        idx = []
        for j in JOINT_ORDER:
            if not plant.HasJointNamed(j, hand_instance):
                raise ValueError(f"scenario field 'robots[{k}].hand': the hand model has no joint {j!r}, which the "
                                 f"Ability Hand driver reports (it reports {JOINT_ORDER})")
            idx.append(plant.GetJointByName(j, hand_instance).position_start())
        hands.append((robot.name, idx))
        covered.update(idx)
    missing = [n for i, n in enumerate(robot_model.position_names()) if i not in covered]
    if missing:
        raise ValueError(f"robot_positions: no device reports the joints {missing}")
    return arms, hands


def taxel_permutation(robot_model, robots) -> np.ndarray:
    """For each RobotModel taxel, its index in the concatenated FSR vectors (hands in scenario order,
    30 values each in FSR order), from the layouts' taxel names ``fsr0``..``fsr29``."""
    perm = []
    for k, robot in enumerate(robots):
        names = [t.name for t in robot_model.layouts[k].taxels]
        if len(names) != NUM_FSR:
            raise ValueError(f"scenario field 'robots[{k}].hand': its taxel layout has {len(names)} taxels; the Ability "
                             f"Hand reports {NUM_FSR} FSR values")
        for name in names:
            if not (name.startswith("fsr") and name[3:].isdigit() and int(name[3:]) < NUM_FSR):
                raise ValueError(f"scenario field 'robots[{k}].hand': taxel {name!r} is not an Ability Hand FSR "
                                 "(fsr0..fsr29)")
            perm.append(NUM_FSR * k + int(name[3:]))
    return np.array(perm, dtype=int)


class FrameSampler(LeafSystem):
    def __init__(self, robot_model, robots, period_s: float, camera_info: CameraInfo | None = None,
                 lead_s: float | None = None, hand_stale_after_s: float = 0.05, unmeasured_after_s: float = 0.5):
        super().__init__()
        if not period_s > 0:
            raise ValueError(f"FrameSampler: period_s must be positive, got {period_s}")
        lead = min(0.003, 0.25 * period_s) if lead_s is None else float(lead_s)
        if not 0 < lead < period_s:
            raise ValueError(f"FrameSampler: lead_s must be in (0, period_s), got {lead}")
        self._arms, self._hands = position_map(robot_model, robots)
        self._perm = taxel_permutation(robot_model, robots)
        self._nq = robot_model.num_positions()
        if not (unmeasured_after_s > 0 and math.isfinite(unmeasured_after_s)):
            raise ValueError(f"FrameSampler: unmeasured_after_s must be a positive number of seconds, got "
                             f"{unmeasured_after_s!r}")
        self._hand_stale_after_s = float(hand_stale_after_s)
        self.unmeasured_after_s = float(unmeasured_after_s)
        self._inputs = {}
        for name, _ in self._arms:
            self._inputs[f"{name}_arm_q"] = self.DeclareVectorInputPort(f"{name}_arm_q", 6)
            self._inputs[f"{name}_arm_status"] = self.DeclareAbstractInputPort(f"{name}_arm_status",
                                                                               AbstractValue.Make(UrRtdeStatus()))
        for name, _ in self._hands:
            self._inputs[f"{name}_hand_q"] = self.DeclareVectorInputPort(f"{name}_hand_q", len(JOINT_ORDER))
            self._inputs[f"{name}_fsr"] = self.DeclareVectorInputPort(f"{name}_fsr", NUM_FSR)
            self._inputs[f"{name}_hand_status"] = self.DeclareAbstractInputPort(f"{name}_hand_status",
                                                                                AbstractValue.Make(HandStatus()))
        self._camera = camera_info is not None
        initial = SampledFrame(np.zeros(self._nq), np.zeros(len(self._perm)))
        state = {self.all_state_ticket()}
        if self._camera:
            w, h = camera_info.width(), camera_info.height()
            initial.color, initial.depth = np.zeros((h, w, 4), np.uint8), np.zeros((h, w, 1), np.float32)
            self._color = self.DeclareAbstractInputPort("color_image", AbstractValue.Make(ImageRgba8U(w, h)))
            self._depth = self.DeclareAbstractInputPort("depth_image", AbstractValue.Make(ImageDepth32F(w, h)))
            self._frame_number = self.DeclareVectorInputPort("camera_frame_number", 1)
            self.DeclareAbstractOutputPort("color_image", lambda: AbstractValue.Make(ImageRgba8U(w, h)),
                                           lambda c, o: _fill(o, self._sample(c).color), prerequisites_of_calc=state)
            self.DeclareAbstractOutputPort("depth_image", lambda: AbstractValue.Make(ImageDepth32F(w, h)),
                                           lambda c, o: _fill(o, self._sample(c).depth), prerequisites_of_calc=state)
        self._sample_index = self.DeclareAbstractState(AbstractValue.Make(initial))
        self._status_index = self.DeclareAbstractState(AbstractValue.Make(SamplerStatus()))
        self.DeclareVectorOutputPort("robot_positions", self._nq,
                                     lambda c, o: o.SetFromVector(self._sample(c).robot_positions),
                                     prerequisites_of_calc=state)
        self.DeclareVectorOutputPort("taxel_values", len(self._perm),
                                     lambda c, o: o.SetFromVector(self._sample(c).taxel_values),
                                     prerequisites_of_calc=state)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(SamplerStatus()),
                                       lambda c, o: o.set_value(c.get_abstract_state(self._status_index).get_value()),
                                       prerequisites_of_calc=state)
        self.period_s, self.lead_s = float(period_s), lead
        self.DeclareInitializationUnrestrictedUpdateEvent(self._latch)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, period_s - lead, self._latch)

    def _sample(self, context) -> SampledFrame:
        return context.get_abstract_state(self._sample_index).get_value()

    def _latch(self, context, state) -> None:
        previous = self._sample(context)
        status = copy_status(context.get_abstract_state(self._status_index).get_value())
        q = np.zeros(self._nq)
        monotonic = time.monotonic()   # the receivers' sample times
        for name, idx in self._arms:
            arm = self._inputs[f"{name}_arm_status"].Eval(context)
            q[idx] = self._inputs[f"{name}_arm_q"].Eval(context)
            if arm.stale:
                status.stale_arm_frames[name] = status.stale_arm_frames.get(name, 0) + 1
            if not monotonic - arm.last_sample_host_time_s <= self.unmeasured_after_s:   # NaN: never sampled
                q[idx] = np.nan
                status.unmeasured_arm_frames[name] = status.unmeasured_arm_frames.get(name, 0) + 1
        fsr: list[np.ndarray] = []
        now = time.time()   # the drivers' reply times
        for name, idx in self._hands:
            q[idx] = self._inputs[f"{name}_hand_q"].Eval(context)
            values = np.array(self._inputs[f"{name}_fsr"].Eval(context), dtype=float)
            last = self._inputs[f"{name}_hand_status"].Eval(context).last_reply_host_time_s
            if not (math.isfinite(last) and now - last <= self._hand_stale_after_s):
                status.stale_hand_frames[name] = status.stale_hand_frames.get(name, 0) + 1
            if not now - last <= self.unmeasured_after_s:   # NaN: never replied
                q[idx] = np.nan
                values[:] = np.nan
                status.unmeasured_hand_frames[name] = status.unmeasured_hand_frames.get(name, 0) + 1
            fsr.append(values)
        taxels = np.concatenate(fsr)[self._perm] if fsr else np.zeros(0)
        frame = SampledFrame(q, taxels)
        if self._camera:
            frame.color = np.array(self._color.Eval(context).data)
            frame.depth = np.array(self._depth.Eval(context).data)
            frame.camera_frame_number = int(self._frame_number.Eval(context)[0])
            if frame.camera_frame_number == previous.camera_frame_number:
                status.late_camera_frames += 1
        status.frames += 1
        state.get_mutable_abstract_state(self._sample_index).set_value(frame)
        state.get_mutable_abstract_state(self._status_index).set_value(status)


def _fill(output, pixels: np.ndarray) -> None:
    output.get_mutable_value().mutable_data[:] = pixels


def copy_status(status: SamplerStatus) -> SamplerStatus:
    return dataclasses.replace(status, stale_arm_frames=dict(status.stale_arm_frames),
                               stale_hand_frames=dict(status.stale_hand_frames),
                               unmeasured_arm_frames=dict(status.unmeasured_arm_frames),
                               unmeasured_hand_frames=dict(status.unmeasured_hand_frames))

"""TactileRateStep: the object pose at the tactile rate, between camera frames.

With ``EstimatorParams.tactile_period_s`` set, the estimator runs this step every tactile period:
the tactile sensor and the robot point cloud are evaluated at that instant, the last pose is carried
with the hand that holds the object (``carried_pose``: its palm's motion since the pose was made),
checked against touch and the robot's geometry (contact, penetration, kinematic, as a visual pose is)
and, when infeasible, repaired by touch alone (``hold_by_touch``, the refiner the estimator uses when
the backbone is lost), at most once a camera frame (the refiner costs several tactile periods, and a
step later, on nearly the same taxels, it would give the same answer). When a camera frame has been
latched by FrameMemory since the last step, its pose enters instead: the step starts
from the camera frame's output pose and that frame's taxels (a vision pose is the backbone's of the
frame before, so it is carried from that frame's taxels, see ``carried_pose``).

State (abstract, in the Context): a :class:`TactileTick`, the last step's pose, the FrameMemory that
carries it (its taxels and contact patch, for the next step's carry and kinematic check) and the
camera frame it has consumed. Output ``X_WO_refined`` is the newer of the camera frame's output pose
(latched since the last step) and the last step's pose, so the pose a consumer reads is never older
than the camera's; ``tactile_tick`` is the last step's :class:`TactileTick` (pose, where it came from,
its wall time). Outputs depend on state and on FrameMemory's state-only outputs: no algebraic loop.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.feasibility import FeasibilityParams, check_feasibility
from vitadrake.estimation.refinement import RefinerParams
from vitadrake.estimation.tactile_refiner import Refinement, carried_pose, carried_result, hold_by_touch
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, FrameResult, RobotCloud
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.robot_model import RobotModel
from vitadrake.profiling import section

# The step's robot cloud: the points within this much of the object's bounding sphere (about the pose
# it starts from), m: more than the refiner's cull distance (2 cm) plus what the object moves in a
# camera frame, so neither the check nor a repair sees a difference. The hand's near bodies hold tens
# of thousands of points (36771 in the fast carry), nearly all too far to touch or penetrate it.
CLOUD_MARGIN_M = 0.05

# Where a step's pose came from (TactileTick.source):
#   carried  the last pose carried with the hand (feasible, or already repaired this frame)
#   refined  the carried pose was infeasible and touch repaired it (the refiner, as when the backbone
#            is lost; at most once a camera frame: later steps carry the repaired pose, checked)
#   held     no taxel usable (nothing touches, bad input) or the step failed (``problems`` says why):
#            the last pose, unchanged
#   none     no pose yet (no camera frame has given one)
TICK_SOURCES = ("carried", "refined", "held", "none")


@dataclasses.dataclass
class TactileTick:
    """One tactile-rate step: its pose and what it remembers for the next step."""

    X_WO: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    pose_valid: bool = False
    source: str = "none"                     # one of TICK_SOURCES
    from_camera: bool = False                # the step started from a newly latched camera frame
    camera_frame: int = 0                    # FrameMemory.frame of the last camera frame consumed
    memory: FrameMemory = dataclasses.field(default_factory=FrameMemory)   # carries X_WO to the next step
    active_taxels: int = 0
    # The step's cost (tactile sensor, robot cloud, carry, check, repair; not the reading of the raw
    # inputs, which is the front end's): wall time, and this thread's CPU time (what other processes
    # on a loaded machine do not inflate).
    time_ms: float = 0.0
    cpu_ms: float = 0.0
    t: float = 0.0                           # the step's time in the simulation
    problems: list = dataclasses.field(default_factory=list)   # why a step held the pose, if it failed
    repaired_since_camera: bool = False      # a step has repaired the pose since the last camera frame


def step_cloud_W(robot: RobotModel, model: ObjectModel, q, X_WO: RigidTransform, poses=None) -> np.ndarray:
    """A step's robot cloud at joint angles ``q``: the points of ``robot`` within ``CLOUD_MARGIN_M`` of
    the object's bounding sphere about ``center_O`` at ``X_WO`` (the sphere the refiner culls by)."""
    return robot.robot_points_near_W(q, X_WO @ model.center_O, model.center_radius + CLOUD_MARGIN_M, poses=poses)


def carry_and_check(model: ObjectModel, taxels: ActiveTaxels, cloud: RobotCloud, memory: FrameMemory,
                    params: RefinerParams, feasibility_params: FeasibilityParams) -> Refinement:
    """``hold_by_touch`` without the repair: the pose carried with the hand and its check, as a
    Refinement whose result is the carried pose (``chosen_start`` "held: carried", feasible or not)."""
    if not (taxels.valid and cloud.valid) or len(taxels) == 0:
        return Refinement()
    X = carried_pose(memory, taxels, params.carry_by)
    X = memory.X_WO if X is None else X
    report = check_feasibility(model, X, taxels.p_WS, taxels.indices, cloud.p_WR, memory.contact_indices,
                               memory.contact_points_O, feasibility_params)
    return Refinement(carried_result(X, report), report)


def start_memory(camera: FrameMemory, last: TactileTick) -> tuple[FrameMemory, bool]:
    """Where a step starts: (the memory of the pose it carries, whether that is a newly latched camera
    frame's) — the camera frame's when FrameMemory has latched one since ``last``, else the last step's."""
    from_camera = camera.frame != last.camera_frame
    return (camera if from_camera else last.memory), from_camera


def tactile_step(model: ObjectModel, taxels: ActiveTaxels, cloud: RobotCloud, camera: FrameMemory,
                 last: TactileTick, params: RefinerParams, feasibility_params: FeasibilityParams) -> TactileTick:
    """The next :class:`TactileTick` from the last one, the active taxels and robot cloud now, and
    ``camera`` (FrameMemory's memory: the last camera frame's pose, taxels and contact patch). A camera
    frame newer than ``last`` is where the step starts; otherwise the last step's pose is."""
    base, from_camera = start_memory(camera, last)
    tick = TactileTick(camera_frame=camera.frame, from_camera=from_camera, active_taxels=len(taxels))
    if not base.has_pose:
        tick.memory = copy.copy(base)
        return tick
    # One repair a camera frame: a repaired pose that is still infeasible stays so when carried a step
    # on, and the refiner, given nearly the same taxels, would give the same answer at every step.
    tick.repaired_since_camera = (not from_camera) and last.repaired_since_camera
    try:
        if tick.repaired_since_camera:
            refinement = carry_and_check(model, taxels, cloud, base, params, feasibility_params)
        else:
            refinement = hold_by_touch(model, taxels, cloud, base, params, feasibility_params)
    except Exception as e:  # noqa: BLE001 - one bad step must not stop a running Diagram: hold the pose
        refinement = Refinement(error=f"tactile-rate step failed: {type(e).__name__}: {e}")
        tick.problems.append(refinement.error)
    if refinement.result is None:
        # Nothing to carry it by: the pose stays; the memory keeps the last taxels and contact patch.
        tick.X_WO, tick.pose_valid, tick.source = RigidTransform(base.X_WO), True, "held"
        tick.memory = copy.copy(base)   # a copy: ``base`` may be FrameMemory's latched state
        return tick
    carried = refinement.result.chosen_start == "held: carried"
    tick.X_WO, tick.pose_valid = RigidTransform(refinement.result.X_WO), True
    tick.source = "carried" if carried else "refined"
    tick.repaired_since_camera = tick.repaired_since_camera or not carried
    # What FrameMemory's ``remember`` keeps of a frame, with the contact patch the check has just found
    # at this pose (the same closest surface points, not computed twice).
    tick.memory = FrameMemory(has_pose=True, X_WO=tick.X_WO, refined=not carried, pose_source="held_by_touch",
                              frame=base.frame, taxel_indices=taxels.indices.copy(), p_WS=taxels.p_WS.copy(),
                              contact_indices=taxels.indices.copy(),
                              contact_points_O=np.asarray(refinement.feasibility.contact_points_O).copy(),
                              previous_taxel_indices=base.taxel_indices, previous_p_WS=base.p_WS,
                              X_WH=taxels.X_WH.copy(), previous_X_WH=base.X_WH)
    return tick


class TactileRateStep(LeafSystem):
    """Inputs ``active_taxels`` (TactileSensor), ``memory`` and ``frame_result`` (FrameMemory's,
    latched at the camera rate), and the raw ``taxel_values`` and ``robot_positions`` (evaluated first,
    so that the step's time excludes the front end's work of producing them). The robot cloud is the
    step's own: ``RobotModel.robot_points_near_W`` around the pose it carries (the points within
    ``CLOUD_MARGIN_M`` of the object's bounding sphere; the rest, an arm's links and most of the hand,
    could neither touch nor penetrate it). A periodic unrestricted update every
    ``tactile_period_s`` (:func:`tactile_step`); outputs ``X_WO_refined`` (RigidTransform, see the
    module docstring) and ``tactile_tick`` (:class:`TactileTick`)."""

    def __init__(self, model: ObjectModel, robot: RobotModel, tactile_period_s: float,
                 params: RefinerParams = RefinerParams(), feasibility_params: FeasibilityParams = FeasibilityParams()):
        super().__init__()
        if not (np.isfinite(tactile_period_s) and tactile_period_s > 0):
            raise ValueError(f"estimator.tactile_period_s must be a positive number of seconds, got "
                             f"{tactile_period_s}")
        self._model = model
        self._robot = robot
        self._params = params
        self._feasibility_params = feasibility_params
        self._taxels = self.DeclareAbstractInputPort("active_taxels", AbstractValue.Make(ActiveTaxels()))
        self._memory = self.DeclareAbstractInputPort("memory", AbstractValue.Make(FrameMemory()))
        self._frame = self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
        self._raw = (self.DeclareVectorInputPort("taxel_values", robot.num_taxels()),
                     self.DeclareVectorInputPort("robot_positions", robot.num_positions()))
        self._tick_index = self.DeclareAbstractState(AbstractValue.Make(TactileTick()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(tactile_period_s, 0.0, self._update)
        # The camera side's ports are FrameMemory's state-only outputs; the taxels are never read here.
        needs = {self.all_state_ticket(), self._memory.ticket(), self._frame.ticket()}
        self.DeclareAbstractOutputPort("X_WO_refined", lambda: AbstractValue.Make(RigidTransform()),
                                       self._calc_pose, prerequisites_of_calc=needs)
        self.DeclareAbstractOutputPort("tactile_tick", lambda: AbstractValue.Make(TactileTick()),
                                       lambda c, o: o.set_value(self._tick(c)),
                                       prerequisites_of_calc={self.all_state_ticket()})

    def _cloud_near(self, q, camera: FrameMemory, last: TactileTick) -> RobotCloud:
        base, _ = start_memory(camera, last)
        if not base.has_pose:
            return RobotCloud(p_WR=np.zeros((0, 3)))
        try:
            return RobotCloud(p_WR=step_cloud_W(self._robot, self._model, q, base.X_WO))
        except ValueError as e:   # wrong-sized or non-finite positions: the step holds the pose
            return RobotCloud(p_WR=np.zeros((0, 3)), valid=False, problems=[str(e)])

    def _tick(self, context) -> TactileTick:
        return context.get_abstract_state(self._tick_index).get_value()

    def _calc_pose(self, context, output):
        tick = self._tick(context)
        camera: FrameMemory = self._memory.Eval(context)
        if camera.frame != tick.camera_frame or not tick.pose_valid:
            # A camera frame latched since the last step (or no step pose yet): the camera's pose is newer.
            output.set_value(RigidTransform(self._frame.Eval(context).X_WO_refined))
        else:
            output.set_value(RigidTransform(tick.X_WO))

    def _update(self, context, state):
        with section("estimator"):
            _, q = (port.Eval(context) for port in self._raw)   # the front end's readings now
            start, start_cpu = time.perf_counter(), time.thread_time()
            camera, last = self._memory.Eval(context), self._tick(context)
            tick = tactile_step(self._model, self._taxels.Eval(context), self._cloud_near(q, camera, last), camera,
                                last, self._params, self._feasibility_params)
            tick.time_ms = (time.perf_counter() - start) * 1e3
            tick.cpu_ms = (time.thread_time() - start_cpu) * 1e3
            tick.t = float(context.get_time())
        state.get_mutable_abstract_state(self._tick_index).set_value(tick)


__all__ = ["CLOUD_MARGIN_M", "TICK_SOURCES", "TactileRateStep", "TactileTick", "start_memory", "step_cloud_W",
           "tactile_step"]

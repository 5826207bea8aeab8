"""FrameMemory: latches each frame's result at the camera rate and remembers it for the next frame.

Its state (in the Context) is the last FrameResult and the FrameMemory derived from it: the last good
pose, the contact patch on the object (for the kinematic constraint), the active taxels (for the
motion initialization) and whether the frame was refined (to reseed the backbone). Outputs depend on
state only, so feeding ``memory`` back to the checker and refiner makes no algebraic loop, and the
estimator's published outputs hold each frame's result until the next frame.
"""

import copy

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.feasibility import FeasibilityReport
from vitadrake.estimation.types import FrameMemory, FrameResult, Reseed
from vitadrake.estimation.visual_latency import reseed_pose_ahead
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import transform_points
from vitadrake.profiling import section


def remember(model: ObjectModel, result: FrameResult, memory: FrameMemory) -> FrameMemory:
    taxels = result.active_taxels
    new = FrameMemory(frame=memory.frame + 1, previous_taxel_indices=memory.taxel_indices,
                      previous_p_WS=memory.p_WS, previous_X_WH=memory.X_WH,
                      previous_taxels_frame=memory.taxels_frame)
    new.X_WO_backbone = result.X_WO_visual
    if not result.pose_valid:
        return new
    new.has_pose, new.X_WO, new.refined = True, result.X_WO_refined, result.refined and result.reseed
    new.pose_source = result.pose_source
    new.pose_behind = result.pose_source == "vision" and not result.visual_carried
    if taxels.valid and len(taxels):
        new.taxel_indices, new.p_WS, new.X_WH = taxels.indices.copy(), taxels.p_WS.copy(), taxels.X_WH.copy()
        new.hands, new.taxels_frame = taxels.hands.copy(), new.frame
        new.contact_indices = taxels.indices.copy()
        new.contact_points_O = model.closest_surface_points(transform_points(result.X_WO_refined.inverse(), taxels.p_WS))
    elif not (result.feasibility is not None and result.feasibility.valid):
        # An unusable frame keeps the previous contact patch rather than forgetting it.
        new.contact_indices, new.contact_points_O = memory.contact_indices, memory.contact_points_O
        new.taxel_indices, new.p_WS, new.X_WH = memory.taxel_indices, memory.p_WS, memory.X_WH
        new.hands, new.taxels_frame = memory.hands, memory.taxels_frame
    return new


class FrameMemorySystem(LeafSystem):
    """Input ``frame_result``; periodic update every ``period_s``; outputs ``memory``, ``frame_result``
    (latched), ``X_WO_refined``, ``X_WO_visual``, ``feasibility``, ``active_taxels_W`` (N x 3 array),
    ``reseed_pose`` (:class:`Reseed`, carried a frame ahead by the holding hand unless ``reseed_ahead``
    is False: visual_latency.reseed_pose_ahead) and ``timings_ms`` (dict of stage times)."""

    def __init__(self, model: ObjectModel, period_s: float, offset_s: float = 0.0, reseed_ahead: bool = True):
        super().__init__()
        self._reseed_ahead = bool(reseed_ahead)
        if not period_s > 0:
            raise ValueError(f"estimator period_s must be positive, got {period_s}")
        self._model = model
        self.DeclareAbstractInputPort("frame_result", AbstractValue.Make(FrameResult()))
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(FrameMemory()))
        self._result_index = self.DeclareAbstractState(AbstractValue.Make(FrameResult()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, offset_s, self._update)
        state_only = {self.all_state_ticket()}
        self.DeclareAbstractOutputPort("memory", lambda: AbstractValue.Make(FrameMemory()),
                                       lambda c, o: o.set_value(self._memory(c)), prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("frame_result", lambda: AbstractValue.Make(FrameResult()),
                                       lambda c, o: o.set_value(self._result(c)), prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("X_WO_refined", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._result(c).X_WO_refined),
                                       prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("X_WO_visual", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._result(c).X_WO_visual),
                                       prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("feasibility", lambda: AbstractValue.Make(FeasibilityReport()),
                                       lambda c, o: o.set_value(self._result(c).feasibility or FeasibilityReport()),
                                       prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("active_taxels_W", lambda: AbstractValue.Make(np.zeros((0, 3))),
                                       lambda c, o: o.set_value(self._result(c).active_taxels.p_WS),
                                       prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("reseed_pose", lambda: AbstractValue.Make(Reseed()), self._calc_reseed,
                                       prerequisites_of_calc=state_only)
        self.DeclareAbstractOutputPort("timings_ms", lambda: AbstractValue.Make(dict()),
                                       lambda c, o: o.set_value(dict(self._result(c).timings_ms)),
                                       prerequisites_of_calc=state_only)

    def _memory(self, context) -> FrameMemory:
        return context.get_abstract_state(self._memory_index).get_value()

    def _result(self, context) -> FrameResult:
        return context.get_abstract_state(self._result_index).get_value()

    def _update(self, context, state):
        with section("estimator"):   # the whole estimator chain runs here, pulled by this Eval
            result = copy.copy(self.get_input_port(0).Eval(context))
            memory = remember(self._model, result, self._memory(context))
        state.get_mutable_abstract_state(self._memory_index).set_value(memory)
        state.get_mutable_abstract_state(self._result_index).set_value(result)

    def _calc_reseed(self, context, output):
        memory = self._memory(context)
        # The backbone takes the pose on its next frame, as the object's pose then: carried a frame
        # ahead with the hand that holds it (visual_latency.py).
        X_WO = reseed_pose_ahead(memory) if self._reseed_ahead else memory.X_WO
        output.set_value(Reseed(valid=memory.has_pose and memory.refined, X_WO=RigidTransform(X_WO)))

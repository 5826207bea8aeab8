"""FeasibilityChecker: tests a pose against contact, penetration and kinematic constraints."""

import time

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.feasibility import FeasibilityParams, FeasibilityReport, check_feasibility
from vitadrake.estimation.types import ActiveTaxels, FrameMemory, RobotCloud
from vitadrake.geometry.object_model import ObjectModel
from vitadrake.geometry.pose import is_valid_pose


def check_frame(model: ObjectModel, X_WO, taxels: ActiveTaxels, cloud: RobotCloud, memory: FrameMemory,
                params: FeasibilityParams) -> FeasibilityReport:
    """The feasibility of ``X_WO`` on one frame; invalid inputs give an invalid report naming them."""
    start = time.perf_counter()
    problems = []
    if not isinstance(X_WO, RigidTransform) or not is_valid_pose(X_WO):
        problems.append("X_WO_visual: not a finite rigid transform (NaN, inf or non-orthonormal rotation)")
    problems += taxels.problems + cloud.problems
    if problems or not taxels.valid or not cloud.valid:
        report = FeasibilityReport.invalid(problems)
    else:
        prev_idx = memory.contact_indices if memory.has_pose else None
        prev_pts = memory.contact_points_O if memory.has_pose else None
        report = check_feasibility(model, X_WO, taxels.p_WS, taxels.indices, cloud.p_WR, prev_idx, prev_pts, params)
    report.time_ms = (time.perf_counter() - start) * 1e3
    return report


class FeasibilityChecker(LeafSystem):
    """Inputs ``X_WO`` (RigidTransform), ``active_taxels``, ``robot_points_W`` and ``memory`` (the
    previous frame, from FrameMemory); output ``feasibility`` (:class:`FeasibilityReport`)."""

    def __init__(self, model: ObjectModel, params: FeasibilityParams = FeasibilityParams()):
        super().__init__()
        self._model = model
        self._params = params
        self.DeclareAbstractInputPort("X_WO", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractInputPort("active_taxels", AbstractValue.Make(ActiveTaxels()))
        self.DeclareAbstractInputPort("robot_points_W", AbstractValue.Make(RobotCloud()))
        self.DeclareAbstractInputPort("memory", AbstractValue.Make(FrameMemory()))
        self.DeclareAbstractOutputPort("feasibility", lambda: AbstractValue.Make(FeasibilityReport()), self._calc)

    def _calc(self, context, output):
        output.set_value(check_frame(self._model, *(self.get_input_port(i).Eval(context) for i in range(4)),
                                     self._params))

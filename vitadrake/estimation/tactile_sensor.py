"""TactileSensor: raw taxel readings + joint angles -> active taxel points p_WS and normals."""

import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.types import ActiveTaxels
from vitadrake.geometry.robot_model import RobotModel


def active_taxels(robot: RobotModel, taxel_values: np.ndarray, q: np.ndarray) -> ActiveTaxels:
    """Threshold the readings (per-taxel thresholds from the layouts) and place the active taxels in W
    by forward kinematics. Bad input gives ``valid=False`` with the problem named, never an exception."""
    values = np.asarray(taxel_values, dtype=float).reshape(-1)
    problems = []
    if values.shape != (robot.num_taxels(),):
        problems.append(f"taxel_values: expected {robot.num_taxels()} readings (the hands' layouts in order), "
                        f"got {values.size}")
    elif not np.all(np.isfinite(values)):
        problems.append(f"taxel_values: non-finite readings at taxels {np.flatnonzero(~np.isfinite(values)).tolist()}")
    try:
        q = robot.check_positions(q)
    except ValueError as e:
        problems.append(str(e))
    if problems:
        return ActiveTaxels(valid=False, problems=problems)
    idx = np.flatnonzero(values > robot.taxels.thresholds)
    poses = robot.body_poses(q)
    p_WS, n_WS = robot.taxels_W(q, poses)
    return ActiveTaxels(indices=idx, p_WS=p_WS[idx], n_WS=n_WS[idx], hands=robot.taxels.hand[idx],
                        X_WH=robot.palm_poses_W(q, poses))


class TactileSensor(LeafSystem):
    """Inputs ``taxel_values`` (one raw reading per taxel, hands in scenario order, each hand in its
    layout's order) and ``robot_positions`` (the robot plant's positions); output ``active_taxels``
    (:class:`ActiveTaxels`). Works for any number of hands: the RobotModel concatenates their layouts."""

    def __init__(self, robot: RobotModel):
        super().__init__()
        self._robot = robot
        self.DeclareVectorInputPort("taxel_values", robot.num_taxels())
        self.DeclareVectorInputPort("robot_positions", robot.num_positions())
        self.DeclareAbstractOutputPort("active_taxels", lambda: AbstractValue.Make(ActiveTaxels()), self._calc)

    def _calc(self, context, output):
        start = time.perf_counter()
        result = active_taxels(self._robot, self.get_input_port(0).Eval(context),
                               self.get_input_port(1).Eval(context))
        result.time_ms = (time.perf_counter() - start) * 1e3
        output.set_value(result)

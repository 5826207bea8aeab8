"""RobotPointCloud: joint angles -> the robot point cloud P_R in W (proprioception)."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.types import RobotCloud
from vitadrake.geometry.robot_model import RobotModel


class RobotPointCloud(LeafSystem):
    """Input ``robot_positions``; output ``robot_points_W`` (:class:`RobotCloud`)."""

    def __init__(self, robot: RobotModel):
        super().__init__()
        self._robot = robot
        self.DeclareVectorInputPort("robot_positions", robot.num_positions())
        self.DeclareAbstractOutputPort("robot_points_W", lambda: AbstractValue.Make(RobotCloud()), self._calc)

    def _calc(self, context, output):
        q = self.get_input_port(0).Eval(context)
        try:
            output.set_value(RobotCloud(p_WR=self._robot.robot_points_W(q)))
        except ValueError as e:
            output.set_value(RobotCloud(p_WR=np.zeros((0, 3)), valid=False, problems=[str(e)]))

"""TactileSensor: raw taxel readings + joint angles -> active taxel points p_WS and normals.

A taxel is active when its reading is over its threshold and, by default, the strongest on its link
(``TactileParams.spill_share`` of it: 1). Why the second test: a fingertip's skin spreads a contact's
load over the link's other taxels, so a firm contact makes taxels a centimetre and more away read over
their thresholds too, and such a taxel says nothing about where the object is near it; the strongest
is the one nearest the contact, whatever the spreading. Measured at the ground-truth pose over four
grasps and picks (the camera, the mug, the stapler and an L-shaped bracket nobody tuned on; 3353 active
taxel readings): of the taxels that are not their link's strongest, 8-33% (by their share of it) have
no point of their pad (``taxel_patch_radius_m``) within 3 mm of the object, against none of the
strongest. On the bracket a taxel 12.8 mm from a 46 N contact read 1256 counts beside the saturated
4095 of the one 8.9 mm from it, and the springs to it pulled a correct pose 5-9 mm off.
"""

import dataclasses
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from vitadrake.estimation.types import ActiveTaxels
from vitadrake.geometry.robot_model import RobotModel


@dataclasses.dataclass
class TactileParams:
    # A taxel over its threshold that reads less than this share of the strongest reading on the same
    # link is that contact's load spread through the skin, not a contact of its own (see the module
    # docstring): 1 keeps the strongest of each link (and any reading as much), 0 every taxel over its
    # threshold (the paper's model).
    spill_share: float = 1.0

    def validate(self) -> None:
        if not (isinstance(self.spill_share, (int, float)) and 0.0 <= self.spill_share <= 1.0):
            raise ValueError("scenario field 'estimator.tactile.spill_share': expected a share of the strongest "
                             f"reading on a link, from 0 (off) to 1, got {self.spill_share!r}")


def strongest_on_their_links(values: np.ndarray, body_index: np.ndarray, indices: np.ndarray,
                             share: float) -> np.ndarray:
    """The ``indices`` (taxels over their thresholds) whose reading ``values`` is at least ``share`` of
    the strongest reading on the same link (``body_index``: each taxel's link)."""
    if share <= 0 or len(indices) == 0:
        return indices
    strongest = np.zeros(int(body_index.max()) + 1)
    np.maximum.at(strongest, body_index[indices], values[indices])
    return indices[values[indices] >= share * strongest[body_index[indices]]]


def active_taxels(robot: RobotModel, taxel_values: np.ndarray, q: np.ndarray,
                  params: TactileParams = TactileParams()) -> ActiveTaxels:
    """Threshold the readings (per-taxel thresholds from the layouts, and ``params.spill_share`` of the
    strongest on each link) and place the active taxels in W by forward kinematics. Bad input gives
    ``valid=False`` with the problem named, never an exception."""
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
    idx = strongest_on_their_links(values, robot.taxels.body_index, np.flatnonzero(values > robot.taxels.thresholds),
                                   params.spill_share)
    poses = robot.body_poses(q)
    p_WS, n_WS = robot.taxels_W(q, poses)
    return ActiveTaxels(indices=idx, p_WS=p_WS[idx], n_WS=n_WS[idx], hands=robot.taxels.hand[idx],
                        X_WH=robot.palm_poses_W(q, poses))


class TactileSensor(LeafSystem):
    """Inputs ``taxel_values`` (one raw reading per taxel, hands in scenario order, each hand in its
    layout's order) and ``robot_positions`` (the robot plant's positions); output ``active_taxels``
    (:class:`ActiveTaxels`). Works for any number of hands: the RobotModel concatenates their layouts."""

    def __init__(self, robot: RobotModel, params: TactileParams = TactileParams()):
        super().__init__()
        params.validate()
        self._robot = robot
        self._params = params
        self.DeclareVectorInputPort("taxel_values", robot.num_taxels())
        self.DeclareVectorInputPort("robot_positions", robot.num_positions())
        self.DeclareAbstractOutputPort("active_taxels", lambda: AbstractValue.Make(ActiveTaxels()), self._calc)

    def _calc(self, context, output):
        start = time.perf_counter()
        result = active_taxels(self._robot, self.get_input_port(0).Eval(context),
                               self.get_input_port(1).Eval(context), self._params)
        result.time_ms = (time.perf_counter() - start) * 1e3
        output.set_value(result)

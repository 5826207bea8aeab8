"""TactileSensor: raw taxel readings + joint angles -> active taxel points p_WS and normals.

A taxel is active when its reading is over its threshold. Each active taxel is also marked whether it
is a peak of the readings (``ActiveTaxels.peak``): no taxel of the same link within
``TactileParams.spill_radius_m`` (25 mm) of it reads more. Why: a fingertip's skin spreads a contact's
load over the link's other taxels, so a firm contact makes taxels a centimetre and more away read over
their thresholds too, and such a taxel is less sure of where the object is near it; the strongest is
the one nearest the contact, whatever the spreading. Measured at the ground-truth pose over four grasps
and picks (the camera, the mug, the stapler and an L-shaped bracket nobody tuned on; 3353 active taxel
readings): of the taxels that are not their fingertip's strongest, 8-33% (by their share of it) have no
point of their pad (``taxel_patch_radius_m``) within 3 mm of the object, against none of the strongest.
On the bracket a taxel 12.8 mm from a 46 N contact read 1256 counts beside the saturated 4095 of the
one 8.9 mm from it. A repair of the visual pose must explain the peaks' touch better to replace it
(tactile_refiner.sure_touch). On an Ability Hand fingertip (taxels 9.5 to 27 mm apart) the radius
leaves its strongest taxel a peak, or one at each end; on a link with a wider array (a palm, a rigid
gripper's pad) contacts farther apart than the radius are separate peaks.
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
    # A taxel over its threshold with a taxel of the same link within this distance that reads more is
    # not a peak: it may be reading that one's contact, its load spread through the skin (see the module
    # docstring), m; 0 makes every taxel a peak (the paper's model).
    spill_radius_m: float = 0.025

    def validate(self) -> None:
        r = self.spill_radius_m
        if not (isinstance(r, (int, float)) and np.isfinite(r) and r >= 0):
            raise ValueError("scenario field 'estimator.tactile.spill_radius_m': expected a distance in metres, "
                             f"0 (off) or more, e.g. 0.025; got {r!r}")


def reading_peaks(values: np.ndarray, body_index: np.ndarray, p_BT: np.ndarray, indices: np.ndarray,
                  radius: float) -> np.ndarray:
    """The peaks of the readings ``values`` among ``indices`` (taxels over their thresholds), strongest
    first: a taxel is kept unless a kept taxel of the same link (``body_index``) within ``radius`` of it
    (``p_BT``: the taxels in their links) reads more. So a taxel reading a spill of a spill is not
    dropped for it, and equal readings (two saturated taxels) are both kept. In ``indices``' order."""
    if radius <= 0 or len(indices) < 2:
        return indices
    v, b, p = values[indices], body_index[indices], p_BT[indices]
    near = (b[:, None] == b[None, :]) & (np.linalg.norm(p[:, None] - p[None, :], axis=2) <= radius)
    kept = np.zeros(len(indices), dtype=bool)
    for k in np.argsort(-v, kind="stable"):     # a few dozen active taxels at most
        kept[k] = not np.any(kept & near[k] & (v > v[k]))
    return indices[kept]


def active_taxels(robot: RobotModel, taxel_values: np.ndarray, q: np.ndarray,
                  params: TactileParams = TactileParams()) -> ActiveTaxels:
    """Threshold the readings (per-taxel thresholds from the layouts), mark the peaks among them
    (``reading_peaks`` within ``params.spill_radius_m`` on each link) and place the active taxels in W by
    forward kinematics. Bad input gives ``valid=False`` with the problem named, never an exception."""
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
    peak = np.isin(idx, reading_peaks(values, robot.taxels.body_index, robot.taxels.p_BT, idx, params.spill_radius_m))
    poses = robot.body_poses(q)
    p_WS, n_WS = robot.taxels_W(q, poses)
    return ActiveTaxels(indices=idx, p_WS=p_WS[idx], n_WS=n_WS[idx], hands=robot.taxels.hand[idx],
                        X_WH=robot.palm_poses_W(q, poses), peak=peak)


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

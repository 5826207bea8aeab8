"""PoseSource: replays given poses as a visual backbone would emit them (for tests and logs)."""

from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem


class PoseSource(LeafSystem):
    """Output ``X_WO``: ``poses[k]`` for ``times[k] <= t < times[k+1]`` (the last pose after the end).
    Poses may be invalid (NaN) on purpose, to exercise the estimator's handling of bad frames."""

    def __init__(self, times: Sequence[float], poses: Sequence[RigidTransform]):
        super().__init__()
        times = np.asarray(times, dtype=float)
        if len(times) == 0 or len(times) != len(poses):
            raise ValueError(f"PoseSource needs one time per pose and at least one pose, got {len(times)} times "
                             f"and {len(poses)} poses")
        if np.any(np.diff(times) <= 0):
            raise ValueError("PoseSource times must be strictly increasing")
        self._times = times
        self._poses = list(poses)
        self.DeclareAbstractOutputPort("X_WO", lambda: AbstractValue.Make(RigidTransform()), self._calc,
                                       prerequisites_of_calc={self.time_ticket()})

    def _calc(self, context, output):
        k = max(0, int(np.searchsorted(self._times, context.get_time() + 1e-9, side="right")) - 1)
        output.set_value(self._poses[k])

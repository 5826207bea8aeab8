"""Pose-error metrics as the field computes them (../shared/DESIGN.md, "Metrics").

* ADD: mean over model points of ``|(R p + t) - (R_gt p + t_gt)|``.
* ADD-S: mean over ground-truth-posed points of the distance to the nearest estimated-posed point
  (for symmetric objects; nearest neighbours by a KD-tree).
* PE: ``|t - t_gt|``, metres.
* AUC (FoundationPose / YCB-Video style): thresholds 0 to ``max_threshold`` in 1 mm steps; accuracy at a
  threshold is the share of *all* frames whose error is at most it (errors above the range stay in the
  denominator); the trapezoid area under accuracy-vs-threshold divided by ``max_threshold``, in percent.

Poses are RigidTransforms or 4x4 arrays. A pose with NaN or inf entries is a failed estimate: its
error is infinite (it counts as a miss in the AUC), never an exception.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from vitadrake.geometry.pose import as_matrix


def _pose(X, name: str):
    try:
        M = as_matrix(X)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    if not np.all(np.isfinite(M)):
        return None
    return M[:3, :3], M[:3, 3]


def _points(model_points) -> np.ndarray:
    p = np.asarray(model_points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"model_points: expected a non-empty N x 3 array, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("model_points: points must be finite")
    return p


def add_error(model_points, X_est, X_gt) -> float:
    """ADD in metres (infinite when either pose is not finite)."""
    p = _points(model_points)
    est, gt = _pose(X_est, "X_est"), _pose(X_gt, "X_gt")
    if est is None or gt is None:
        return float("inf")
    return float(np.mean(np.linalg.norm(p @ est[0].T + est[1] - (p @ gt[0].T + gt[1]), axis=1)))


def adds_error(model_points, X_est, X_gt) -> float:
    """ADD-S in metres (infinite when either pose is not finite)."""
    return float(adds_errors(model_points, [X_est], [X_gt])[0])


def adds_errors(model_points, estimates, truths) -> np.ndarray:
    """ADD-S in metres of each (estimate, truth) pair (infinite where either pose is not finite).

    Distances are unchanged by a rigid motion, so each frame's ground-truth-posed points are taken into
    the estimate's object frame, ``R_est^T (R_gt p + t_gt - t_est)``, and every frame queries one KD-tree
    of the model points: one tree for an episode instead of one a frame."""
    p = _points(model_points)
    if len(estimates) != len(truths):
        raise ValueError(f"estimates, truths: expected as many of each, got {len(estimates)} and {len(truths)}")
    errors = np.full(len(estimates), np.inf)
    pairs = [(k, _pose(X, "X_est"), _pose(T, "X_gt")) for k, (X, T) in enumerate(zip(estimates, truths))]
    pairs = [(k, est, gt) for k, est, gt in pairs if est is not None and gt is not None]
    if not pairs:
        return errors
    tree = cKDTree(p)
    per_query = max(1, _ADDS_QUERY_POINTS // len(p))   # frames a query: bounded memory on long episodes
    for start in range(0, len(pairs), per_query):
        chunk = pairs[start:start + per_query]
        queries = np.concatenate([(p @ gt[0].T + (gt[1] - est[1])) @ est[0] for _, est, gt in chunk])
        distances, _ = tree.query(queries, k=1)
        errors[[k for k, _, _ in chunk]] = distances.reshape(len(chunk), len(p)).mean(axis=1)
    return errors


_ADDS_QUERY_POINTS = 500_000


def position_error(X_est, X_gt) -> float:
    """PE in metres (infinite when either pose is not finite)."""
    est, gt = _pose(X_est, "X_est"), _pose(X_gt, "X_gt")
    if est is None or gt is None:
        return float("inf")
    return float(np.linalg.norm(est[1] - gt[1]))


def auc(errors_m, max_threshold: float = 0.1) -> float:
    """Area under the accuracy-threshold curve, percent (0-100), FoundationPose's way."""
    errors = np.asarray(errors_m, dtype=float).reshape(-1)
    if len(errors) == 0:
        raise ValueError("errors_m: expected at least one error")
    if not max_threshold > 0:
        raise ValueError(f"max_threshold must be positive, got {max_threshold}")
    errors = np.where(np.isnan(errors), np.inf, errors)
    thresholds = np.linspace(0.0, max_threshold, int(round(max_threshold / 0.001)) + 1)
    accuracy = (errors[None, :] <= thresholds[:, None]).mean(axis=1)
    area = np.sum(0.5 * (accuracy[1:] + accuracy[:-1]) * np.diff(thresholds))  # trapezoid rule
    return float(area / max_threshold * 100.0)

"""Scores of a front-end on labelled pairs: place recognition, pose before and after ICP.

Shared by `gpc train` (validation metrics in the checkpoint) and `gpc bench frontend`.
Definitions, stated once:
- place recognition: a pair is predicted "overlapping" when its descriptor score passes the
  threshold; precision and recall against the labels of `training_data.sample_pairs`;
- pose errors: |t_hat - t| in metres and |wrap(theta_hat - theta)| in degrees of T_a_b, on the
  overlapping pairs, before ICP;
- ICP success: ICP (graph.scan_matching, the `refine` hook) seeded with the estimate is accepted
  and lands within `ICP_OK_M` and `ICP_OK_DEG` of the truth.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ICP_OK_M = 0.25
ICP_OK_DEG = 2.0

# (points_a (P, 3), points_b (Q, 3), T_init (3,)) -> (T_a_b (3,), cov (3, 3)) or None
RefineFn = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray] | None]


def wrap(theta: np.ndarray) -> np.ndarray:
    return (np.asarray(theta) + np.pi) % (2 * np.pi) - np.pi


def pose_errors(T_hat: np.ndarray, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) estimates and truths -> ((P,) translation errors in m, (P,) yaw errors in deg)."""
    trans = np.linalg.norm(np.asarray(T_hat)[:, :2] - np.asarray(T_true)[:, :2], axis=1)
    yaw = np.degrees(np.abs(wrap(np.asarray(T_hat)[:, 2] - np.asarray(T_true)[:, 2])))
    return trans, yaw


@dataclass(frozen=True)
class PoseScores:
    yaw_err_median_deg: float
    yaw_err_p95_deg: float
    trans_err_median_m: float
    icp_success_frac: float
    pairs: int

    def to_json(self) -> dict[str, float | int | None]:
        return {k: _finite(v) for k, v in self.__dict__.items()}


def score_poses(
    T_hat: np.ndarray, T_true: np.ndarray, T_icp: list[np.ndarray | None] | None = None
) -> PoseScores:
    """Medians and p95 of the errors; ICP success over `T_icp` (None = ICP rejected)."""
    if len(T_hat) == 0:
        return PoseScores(math.nan, math.nan, math.nan, math.nan, 0)
    trans, yaw = pose_errors(np.asarray(T_hat), np.asarray(T_true))
    success = math.nan
    if T_icp is not None:
        ok = []
        for est, truth in zip(T_icp, T_true, strict=True):
            if est is None:
                ok.append(False)
                continue
            t_err, y_err = pose_errors(est[None], truth[None])
            ok.append(bool(t_err[0] <= ICP_OK_M and y_err[0] <= ICP_OK_DEG))
        success = float(np.mean(ok))
    return PoseScores(
        yaw_err_median_deg=float(np.median(yaw)),
        yaw_err_p95_deg=float(np.percentile(yaw, 95)),
        trans_err_median_m=float(np.median(trans)),
        icp_success_frac=success,
        pairs=len(T_hat),
    )


def precision_recall(
    scores: np.ndarray, labels: np.ndarray, threshold: float
) -> tuple[float, float]:
    """Precision and recall of `scores >= threshold` against boolean labels."""
    pred = np.asarray(scores) >= threshold
    labels = np.asarray(labels, bool)
    tp = float((pred & labels).sum())
    precision = tp / pred.sum() if pred.any() else 1.0
    recall = tp / labels.sum() if labels.any() else 1.0
    return float(precision), float(recall)


def best_f1_threshold(scores: np.ndarray, labels: np.ndarray) -> float:
    """The score threshold with the best F1 on a labelled set (calibrated on training seeds)."""
    best, best_t = -1.0, float(np.max(scores))
    for t in np.unique(scores):
        p, r = precision_recall(scores, labels, float(t))
        f1 = 2 * p * r / max(p + r, 1e-12)
        if f1 > best:
            best, best_t = f1, float(t)
    return best_t


def _finite(v: float | int) -> float | int | None:
    return None if isinstance(v, float) and not math.isfinite(v) else v

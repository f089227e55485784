"""Named builders of GTSAM noise models; every sigma is written out at the call site."""

from __future__ import annotations

import functools

import gtsam
import numpy as np

from graph.config import RobustKernel


def pose_sigmas(*, sigma_xy_m: float, sigma_theta_rad: float) -> gtsam.noiseModel.Base:
    """Diagonal Pose2 noise, ordering (x, y, theta) as GTSAM's Pose2 tangent."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_xy_m, sigma_xy_m, sigma_theta_rad]))


def pose_covariance(cov_xyt: np.ndarray) -> gtsam.noiseModel.Base:
    """Full 3x3 Pose2 noise from a body-frame (tangent) covariance, ordering (x, y, theta)."""
    cov = np.asarray(cov_xyt, dtype=float).reshape(3, 3)
    return gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))


def scalar_sigma(*, sigma: float) -> gtsam.noiseModel.Base:
    """One-dimensional noise (a range in metres, an RSSI in dB).

    Cached per sigma: noise models are immutable in GTSAM, and factors may share one.
    """
    return _scalar_sigma(float(sigma))


@functools.lru_cache(maxsize=256)
def _scalar_sigma(sigma: float) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Isotropic.Sigma(1, sigma)


def range_bearing_sigmas(
    *, sigma_range_m: float, sigma_bearing_rad: float
) -> gtsam.noiseModel.Base:
    """Diagonal noise of a (range, bearing) measurement, in that order."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_range_m, sigma_bearing_rad]))


def bearing_range_sigmas(
    *, sigma_bearing_rad: float, sigma_range_m: float
) -> gtsam.noiseModel.Base:
    """Diagonal noise of a (bearing, range) measurement, in that order (gtsam's BearingRange)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_bearing_rad, sigma_range_m]))


def robust(
    base: gtsam.noiseModel.Base, *, kernel: RobustKernel, width: float
) -> gtsam.noiseModel.Base:
    """Wrap `base` in a Huber or Cauchy M-estimator of `width` whitened sigmas ('none': as is)."""
    if kernel == "none":
        return base
    estimator: gtsam.noiseModel.mEstimator.Base = (
        gtsam.noiseModel.mEstimator.Huber.Create(width)
        if kernel == "huber"
        else gtsam.noiseModel.mEstimator.Cauchy.Create(width)
    )
    return gtsam.noiseModel.Robust.Create(estimator, base)

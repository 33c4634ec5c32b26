"""Noise models of the odometry chain: one for every step, or one per step."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from gom_graph.errors import InputError
from gom_graph.factors.priors import as_pose_noise


def is_per_step(noise: Any) -> bool:
    """Whether ``noise`` is a sequence with one entry per step (not one model for all)."""
    return isinstance(noise, (list, tuple)) and len(noise) > 0 and not np.isscalar(noise[0])


def step_noise_model(noise: Any) -> gtsam.noiseModel.Base:
    """One step's model: a gtsam model, 6 sigmas [rot x3 (rad), trans x3 (m)],
    (sigma_rot, sigma_trans), or a 6 x 6 covariance in GTSAM's Pose3 tangent order [rot, trans]."""
    if not isinstance(noise, gtsam.noiseModel.Base):
        cov = np.asarray(noise, dtype=np.float64)
        if cov.shape == (6, 6):
            if not (np.all(np.isfinite(cov)) and np.allclose(cov, cov.T, rtol=1e-6, atol=1e-15)
                    and np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() > 0):
                raise InputError("an odometry step covariance must be finite, symmetric and "
                                 "positive definite")
            return gtsam.noiseModel.Gaussian.Covariance(0.5 * (cov + cov.T))
    return as_pose_noise(noise)


def step_noise_models(noise: Any, n_steps: int) -> list[gtsam.noiseModel.Base]:
    """One model per odometry step: ``noise`` is one model for every step (any form of
    ``step_noise_model``) or a list of ``n_steps`` of them."""
    if is_per_step(noise):
        if len(noise) != n_steps:
            raise InputError(f"{len(noise)} odometry step noises for {n_steps} steps")
        return [step_noise_model(n) for n in noise]
    model = step_noise_model(noise)
    return [model] * n_steps


def robust_odometry(noise: gtsam.noiseModel.Base, k: float | None) -> gtsam.noiseModel.Base:
    """``noise`` wrapped in a Huber kernel at ``k`` (Mahalanobis distance of the whole step, so
    one failed step is down-weighted as a whole); ``None`` or 0 leaves it Gaussian."""
    if not k:
        return noise
    if k < 0:
        raise InputError(f"odometry robust threshold must be positive, got {k}")
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), noise)


def noise_covariance(noise: gtsam.noiseModel.Base) -> np.ndarray | None:
    """The 6 x 6 covariance of a Gaussian step model; None for one without (a robust model)."""
    if not hasattr(noise, "covariance"):
        return None
    return np.asarray(noise.covariance(), dtype=np.float64)

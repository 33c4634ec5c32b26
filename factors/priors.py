"""Odometry, weak object priors and the up-axis prior.

Pose3 tangents follow GTSAM: ``[omega, v]`` (rotation first), right perturbation.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import hat


def _pose3(T: np.ndarray | gtsam.Pose3) -> gtsam.Pose3:
    return T if isinstance(T, gtsam.Pose3) else gtsam.Pose3(np.asarray(T, dtype=np.float64))


def pose_noise(sigma_rot: float, sigma_trans: float) -> gtsam.noiseModel.Diagonal:
    """Diagonal Pose3 noise with sigmas [rad x3, m x3] (GTSAM order: rotation first)."""
    if sigma_rot <= 0 or sigma_trans <= 0:
        raise InputError(f"pose sigmas must be positive, got {sigma_rot}, {sigma_trans}")
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_rot] * 3 + [sigma_trans] * 3))


def as_pose_noise(noise: gtsam.noiseModel.Base | np.ndarray | tuple[float, float]) -> gtsam.noiseModel.Base:
    """Accept a gtsam noise model, 6 sigmas [rot x3, trans x3] or (sigma_rot, sigma_trans)."""
    if isinstance(noise, gtsam.noiseModel.Base):
        return noise
    sigmas = np.asarray(noise, dtype=np.float64).reshape(-1)
    if sigmas.size == 2:
        return pose_noise(float(sigmas[0]), float(sigmas[1]))
    if sigmas.size != 6 or np.any(sigmas <= 0):
        raise InputError(f"odometry noise must be a noise model, 6 or 2 positive sigmas; got {noise}")
    return gtsam.noiseModel.Diagonal.Sigmas(sigmas)


def odometry_factor(key_i: int, key_j: int, T_world_i: np.ndarray, T_world_j: np.ndarray,
                    noise: gtsam.noiseModel.Base | np.ndarray | tuple[float, float]) -> gtsam.BetweenFactorPose3:
    """BetweenFactor for the measured relative pose ``T_i_j = T_world_i^-1 T_world_j``."""
    T_i_j = _pose3(T_world_i).between(_pose3(T_world_j))
    return gtsam.BetweenFactorPose3(key_i, key_j, T_i_j, as_pose_noise(noise))


def pose_prior(key: int, T_world: np.ndarray | gtsam.Pose3, sigma_rot: float,
               sigma_trans: float) -> gtsam.PriorFactorPose3:
    """Prior on a Pose3 (camera gauge, or a weak object prior)."""
    return gtsam.PriorFactorPose3(key, _pose3(T_world), pose_noise(sigma_rot, sigma_trans))


def log_scale_prior(key: int, log_scale: np.ndarray, sigma: float) -> gtsam.PriorFactorVector:
    """Weak prior on an object's log-scale (keeps a barely observed size from running off)."""
    if sigma <= 0:
        raise InputError(f"log-scale sigma must be positive, got {sigma}")
    return gtsam.PriorFactorVector(key, np.asarray(log_scale, dtype=np.float64).reshape(3),
                                   gtsam.noiseModel.Isotropic.Sigma(3, sigma))


def up_axis_error(up_world: np.ndarray, axis_obj: int, this: gtsam.CustomFactor,
                  values: gtsam.Values, H: list | None) -> np.ndarray:
    """Residual: the two components of the object's ``axis_obj`` axis (in world) that are
    orthogonal to ``up_world``; zero when the axes align.

    With ``a = R e`` and a right perturbation ``R exp(w)``, ``da = R (w x e) = -R [e]x w``.
    """
    R = values.atPose3(this.keys()[0]).rotation().matrix()
    basis = _orthogonal_basis(up_world)
    e = np.eye(3)[axis_obj]
    r = basis @ (R @ e)
    if H is not None:
        J = np.zeros((2, 6))
        J[:, :3] = basis @ (-R @ hat(e))
        assert J.shape == (2, 6)
        H[0] = J
    return r


def _orthogonal_basis(up: np.ndarray) -> np.ndarray:
    """(2, 3) orthonormal rows spanning the plane orthogonal to ``up``."""
    up = up / np.linalg.norm(up)
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(up, helper)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(up, a)])


def up_axis_factor(key: int, sigma: float, up_world: np.ndarray = np.array([0.0, 0.0, 1.0]),
                   axis_obj: int = 2) -> gtsam.CustomFactor:
    """Prior that the object's z axis (``axis_obj``) points along world ``up_world``: for objects
    that stand upright, and whose yaw may be unobservable (it leaves yaw free)."""
    if sigma <= 0:
        raise InputError(f"up-axis sigma must be positive, got {sigma}")
    up = np.asarray(up_world, dtype=np.float64).reshape(3)
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(2, sigma), [key],
                              partial(up_axis_error, up, axis_obj))


def yaw_prior_factor(key: int, yaw: float, sigma: float) -> gtsam.CustomFactor:
    """Weak prior on an object's yaw about world z (for near-symmetric objects whose yaw the
    rendering factors cannot pin down). Residual: the angle between the object's x axis
    projected on the floor and the direction ``yaw``."""
    if sigma <= 0:
        raise InputError(f"yaw sigma must be positive, got {sigma}")
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [key],
                              partial(_yaw_error, float(yaw)))


def _yaw_error(yaw: float, this: gtsam.CustomFactor, values: gtsam.Values,
               H: list | None) -> np.ndarray:
    R = values.atPose3(this.keys()[0]).rotation().matrix()
    x = R[:, 0]
    angle = np.arctan2(x[1], x[0]) - yaw
    r = np.array([(angle + np.pi) % (2 * np.pi) - np.pi])
    if H is not None:
        # d x = -R [e_x]x w ; d atan2(y, x) = (x dy - y dx) / (x^2 + y^2)
        dx = -R @ hat(np.array([1.0, 0.0, 0.0]))
        n2 = max(x[0] ** 2 + x[1] ** 2, 1e-12)
        J = np.zeros((1, 6))
        J[0, :3] = (x[0] * dx[1] - x[1] * dx[0]) / n2
        H[0] = J
    return r

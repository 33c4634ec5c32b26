"""Rigid-body and camera geometry, in numpy (data side) and torch (differentiable side).

The bottom of the package with ``errors``: it imports no other gom_graph module. The pinhole
camera model ``CameraIntrinsics`` lives here; ``gom_graph.types`` builds its frames on it.

Rotation vectors follow GTSAM: ``Pose3.retract(xi) = pose.compose(Pose3.Expmap(xi))`` with
``xi = [omega, v]`` (rotation first, right perturbation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gom_graph.errors import InputError


# ----------------------------------------------------------------------------- numpy SO(3)
def hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3) + hat(w)
    K = hat(w / theta)
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of the rotation matrix ``R``."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: np.ndarray) -> float:
    """Yaw (radians) about world z of a rotation, the inverse of ``rot_z`` on upright ones: the
    heading of its x axis on the floor."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block replaced by the nearest rotation (SVD projection): chained
    registrations drift off SO(3) by rounding, and ``invert_T`` (the transpose) amplifies it."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T[:3, :3] = U @ D @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def check_rigid(T: np.ndarray, what: str = "pose", tol: float = 1e-3) -> np.ndarray:
    """Return ``T`` as float64 4x4 after checking it is a finite rigid transform.

    Slightly non-orthonormal rotations (within ``tol``, e.g. from text files with few digits)
    are re-orthonormalised; anything worse raises InputError.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise InputError(f"{what}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{what}: the pose has non-finite values (NaN or inf)")
    R = T[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
        raise InputError(f"{what}: rotation is not orthonormal (|R^T R - I| = {err:.2e})")
    U, _, Vt = np.linalg.svd(R)
    T = T.copy()
    T[:3, :3] = U @ Vt
    return T


# ----------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an undistorted image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0:
            raise InputError(f"invalid camera intrinsics {self}")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"invalid image size {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> "CameraIntrinsics":
        """Intrinsics of the same camera with the image resized by ``factor``."""
        return CameraIntrinsics(
            self.fx * factor, self.fy * factor, self.cx * factor, self.cy * factor,
            int(round(self.width * factor)), int(round(self.height * factor)),
        )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @staticmethod
    def from_dict(d: dict) -> "CameraIntrinsics":
        try:
            return CameraIntrinsics(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
                                    int(d["width"]), int(d["height"]))
        except KeyError as missing:
            raise InputError(f"camera intrinsics lack the field {missing}") from None


def pixel_grid(intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (u + 0.5, v + 0.5), each H x W."""
    u = np.arange(intr.width) + 0.5
    v = np.arange(intr.height) + 0.5
    return np.meshgrid(u, v)


def backproject(depth: np.ndarray, intr: CameraIntrinsics,
                mask: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points (N x 3) of the valid depth pixels, optionally inside ``mask``."""
    uu, vv = pixel_grid(intr)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask.astype(bool)
    z = depth[valid].astype(np.float64)
    x = (uu[valid] - intr.cx) / intr.fx * z
    y = (vv[valid] - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=1)


def pixel_rays_cam(us: np.ndarray, vs: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    """Ray directions in the camera frame with unit z, for pixel indices (u, v).

    Along ``p = t * d`` the parameter ``t`` equals camera z-depth.
    """
    x = (us + 0.5 - intr.cx) / intr.fx
    y = (vs + 0.5 - intr.cy) / intr.fy
    return np.stack([x, y, np.ones_like(x)], axis=-1)


# ----------------------------------------------------------------------------- torch SO(3)
def hat_t(w: torch.Tensor) -> torch.Tensor:
    """Skew matrices of (..., 3) vectors."""
    zero = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([zero, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], zero, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], zero], -1),
    ], -2)


def so3_exp_t(w: torch.Tensor) -> torch.Tensor:
    """Differentiable Rodrigues formula, smooth at w = 0 (Taylor terms near zero)."""
    theta2 = (w * w).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    K = hat_t(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def pose9_to_matrix_t(t: torch.Tensor, rotvec: torch.Tensor, log_scale: torch.Tensor) -> torch.Tensor:
    """4x4 ``T_world_obj = [exp(phi^) t; 0 1] diag(exp(log_s), 1)`` from its 9 parameters."""
    R = so3_exp_t(rotvec) * torch.exp(log_scale)[..., None, :]
    top = torch.cat([R, t[..., :, None]], -1)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=t.dtype).expand(*t.shape[:-1], 1, 4)
    return torch.cat([top, bottom], -2)


def world_to_object_rays_t(rays_o_world: torch.Tensor, rays_d_world: torch.Tensor,
                           R_world_obj: torch.Tensor, t_world_obj: torch.Tensor,
                           scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Map world rays into the canonical frame. The map is affine, so the ray parameter ``t``
    keeps its meaning (camera z-depth when ``rays_d_world`` came from unit-z camera rays)."""
    o = ((rays_o_world - t_world_obj) @ R_world_obj) / scale
    d = (rays_d_world @ R_world_obj) / scale
    return o, d

"""Camera trajectories around a synthetic scene, as T_world_cam in OpenCV axes.

- ``one-sided``: a hand-held walk along an arc on one side of the scene (ScanNet-like): the
  camera covers 50-110 degrees of azimuth while its distance drifts, so objects are seen from one
  side only and occlude each other.
- ``orbit``: a full 360-degree circle around the scene (CO3D-like).

Both look at the scene centre (with a small jitter), from 1.2-1.6 m height with a slight bob.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from gom_graph.errors import InputError
from gom_graph.geometry import make_T


@dataclass(frozen=True)
class TrajectoryConfig:
    """Shape of the synthetic camera paths."""

    height_m: tuple[float, float] = (1.2, 1.6)
    """Range of the camera height above the floor."""
    standoff_m: tuple[float, float] = (0.9, 1.6)
    """Range of the distance kept between the camera and the object cluster's bounding circle."""
    arc_deg: tuple[float, float] = (50.0, 110.0)
    """Azimuth range covered by a one-sided walk."""
    bob_m: float = 0.04
    """Amplitude of the vertical bob of a walking camera."""
    look_jitter_m: float = 0.08
    """Standard deviation of the look-at point's wander."""


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """T_world_cam of an OpenCV camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise InputError("look_at: the camera and the target coincide")
    forward = forward / norm
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:
        raise InputError("look_at: the viewing direction is parallel to the up vector")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return make_T(np.stack([right, down, forward], axis=1), eye)


def _poses(eyes: np.ndarray, targets: np.ndarray) -> np.ndarray:
    return np.stack([look_at(e, t) for e, t in zip(eyes, targets)])


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, scale: float) -> np.ndarray:
    """Slowly varying noise: a random walk smoothed with a moving average, ``scale`` std."""
    raw = np.cumsum(rng.normal(size=(n + 8, dims)), axis=0)
    kernel = np.ones(9) / 9
    smooth = np.stack([np.convolve(raw[:, d], kernel, mode="valid") for d in range(dims)], 1)[:n]
    smooth -= smooth.mean(axis=0)
    std = smooth.std(axis=0)
    return smooth / np.where(std > 1e-9, std, 1.0) * scale


def one_sided(n_frames: int, centre: np.ndarray, cluster_radius: float, rng: np.random.Generator,
              config: TrajectoryConfig) -> np.ndarray:
    span = np.deg2rad(rng.uniform(*config.arc_deg))
    start = rng.uniform(-np.pi, np.pi)
    azimuth = start + np.linspace(0.0, span, n_frames)
    r0, r1 = (cluster_radius + rng.uniform(*config.standoff_m) for _ in range(2))
    radius = np.linspace(r0, r1, n_frames)
    height = rng.uniform(*config.height_m)
    bob = config.bob_m * np.sin(np.linspace(0, rng.uniform(2, 5) * np.pi, n_frames))
    eyes = np.stack([centre[0] + radius * np.cos(azimuth), centre[1] + radius * np.sin(azimuth),
                     np.full(n_frames, height) + bob], axis=1)
    targets = centre + _smooth_noise(rng, n_frames, 3, config.look_jitter_m)
    return _poses(eyes, targets)


def orbit(n_frames: int, centre: np.ndarray, cluster_radius: float, rng: np.random.Generator,
          config: TrajectoryConfig) -> np.ndarray:
    start = rng.uniform(-np.pi, np.pi)
    azimuth = start + np.linspace(0.0, 2 * np.pi, n_frames, endpoint=False)
    radius = cluster_radius + rng.uniform(*config.standoff_m)
    height = rng.uniform(*config.height_m) + config.bob_m * np.sin(2 * azimuth)
    eyes = np.stack([centre[0] + radius * np.cos(azimuth), centre[1] + radius * np.sin(azimuth),
                     height], axis=1)
    targets = centre + _smooth_noise(rng, n_frames, 3, config.look_jitter_m)
    return _poses(eyes, targets)


TRAJECTORIES: dict[str, Callable[..., np.ndarray]] = {"one-sided": one_sided, "orbit": orbit}
"""Trajectory generators by name."""


def make_trajectory(kind: str, n_frames: int, centre: np.ndarray, cluster_radius: float,
                    rng: np.random.Generator, config: TrajectoryConfig | None = None) -> np.ndarray:
    """(n_frames, 4, 4) camera-to-world poses of a ``kind`` path around ``centre``."""
    if kind not in TRAJECTORIES:
        raise InputError(f"unknown trajectory '{kind}'; known: {', '.join(TRAJECTORIES)}")
    if int(n_frames) != n_frames or n_frames < 1:
        raise InputError(f"a trajectory needs at least one frame, got {n_frames!r}")
    return TRAJECTORIES[kind](int(n_frames), np.asarray(centre, float), float(cluster_radius), rng,
                              config or TrajectoryConfig())

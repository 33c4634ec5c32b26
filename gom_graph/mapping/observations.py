"""One object's observations, and the ray / point pools the mapper samples from.

The mapper never looks at whole images. ``prepare_observations`` turns each observation (an
RGB-D frame with a known camera pose and this object's mask) into flat pools, once:

- a *ray pool*: the world ray of every mask pixel and of every pixel in a band around the mask,
  with the observed depth, colour and what the silhouette there should be;
- a *point pool*: the masked depth pixels back-projected to world points, outlier-filtered.

Each iteration then draws a fixed number of rays and points from these pools, across all frames
at once, so an iteration costs the same whatever the number of views.

Band pixels are evidence of free space only where the depth there lies behind the object's
nearest observed depth (or is missing): a band pixel whose depth is in front of the object is an
occluder, and the object may well continue behind it, so it takes no silhouette loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from scipy import ndimage

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, pixel_rays_cam, transform_points
from gom_graph.observation_model import ObservationModel, frame_regions, ray_shares
from gom_graph.types import RGBDFrame


@dataclass
class ObjectObservation:
    """One view of one object."""

    frame: RGBDFrame
    """The RGB-D frame; ``frame.T_world_cam`` must be set."""
    mask: np.ndarray
    """H x W bool, this object's pixels in the frame."""

    def __post_init__(self) -> None:
        h, w = self.frame.intrinsics.height, self.frame.intrinsics.width
        self.mask = np.asarray(self.mask).astype(bool)
        if self.mask.shape != (h, w):
            raise InputError(f"frame {self.frame.index}: object mask is {self.mask.shape}, "
                             f"expected {(h, w)}")
        if self.frame.T_world_cam is None:
            raise InputError(f"frame {self.frame.index}: observation needs T_world_cam")

    @staticmethod
    def from_instance(frame: RGBDFrame, instance_id: int) -> "ObjectObservation":
        """The observation of instance ``instance_id`` in ``frame.instance_mask``."""
        if frame.instance_mask is None:
            raise InputError(f"frame {frame.index} has no instance mask")
        return ObjectObservation(frame, frame.instance_mask == instance_id)


@dataclass
class ObservationConfig:
    """How observations become ray and point pools."""

    band_pixels: int = 4
    """Width in pixels of the band around the mask whose rays should miss the object."""
    occluder_margin: float = 0.05
    """A band pixel counts as free space if its depth is beyond the object's nearest observed
    depth minus this margin (metres), or missing."""
    point_mask_erosion: int = 1
    """Mask erosion (pixels) before back-projecting points: mask borders carry mixed depths."""
    max_points: int = 4000
    """Cap on the point pool (random subset; seeded)."""
    outlier_neighbours: int = 16
    """Neighbours of the statistical outlier filter (0 disables it)."""
    outlier_std_ratio: float = 2.0
    """Points whose mean neighbour distance is this many std above the mean are dropped."""
    seed: int = 0
    """Seed of the point-pool subsampling."""


@dataclass
class ObservationBatch:
    """Flat, torch-ready pools over all the views of one object (world frame)."""

    rays_o: torch.Tensor
    """(N, 3) world ray origins (camera centres)."""
    rays_d: torch.Tensor
    """(N, 3) world ray directions, unit camera z, so the ray parameter is z-depth."""
    depth: torch.Tensor
    """(N,) observed z-depth, 0 where missing."""
    depth_valid: torch.Tensor
    """(N,) bool: a depth measurement exists (only mask rays use it)."""
    colour: torch.Tensor
    """(N, 3) observed colour in [0, 1]."""
    in_mask: torch.Tensor
    """(N,) bool: the pixel is in the object mask (else it is a band pixel)."""
    silhouette_valid: torch.Tensor
    """(N,) bool: the silhouette target (1 in the mask, 0 in the band) is trustworthy."""
    points_world: np.ndarray
    """(P, 3) outlier-filtered back-projected masked depth points."""
    points_depth: np.ndarray
    """(P,) the observed z-depth of each of ``points_world`` in its view (metres)."""
    frame_indices: list[int]
    """Frame index of each view."""
    T_world_cam: list[np.ndarray]
    """Camera pose of each view (for free-space checks)."""
    depth_images: list[np.ndarray]
    """Depth image of each view for free-space checks, conservative at depth edges: the
    minimum over each pixel's 3 x 3 neighbourhood, 0 where any of it is missing."""
    intrinsics: list
    """CameraIntrinsics of each view."""

    @property
    def mask_indices(self) -> torch.Tensor:
        return torch.nonzero(self.in_mask, as_tuple=False)[:, 0]

    @property
    def band_indices(self) -> torch.Tensor:
        return torch.nonzero(~self.in_mask & self.silhouette_valid, as_tuple=False)[:, 0]

    @property
    def camera_centres(self) -> np.ndarray:
        return np.stack([T[:3, 3] for T in self.T_world_cam])


def _frame_rays(obs: ObjectObservation, config: ObservationConfig) -> dict[str, np.ndarray]:
    frame, mask = obs.frame, obs.mask
    depth = np.nan_to_num(frame.depth, nan=0.0)
    regions = frame_regions(depth, mask, ObservationModel(band_pixels=config.band_pixels,
                                                          occluder_margin=config.occluder_margin))
    valid, free_band = regions.depth_valid, regions.band
    band = ndimage.binary_dilation(mask, iterations=config.band_pixels) & ~mask
    pixels = mask | band
    vs, us = np.nonzero(pixels)
    d_cam = pixel_rays_cam(us.astype(np.float64), vs.astype(np.float64), frame.intrinsics)
    T = frame.T_world_cam
    return {
        "rays_o": np.broadcast_to(T[:3, 3], d_cam.shape).copy(),
        "rays_d": d_cam @ T[:3, :3].T,
        "depth": depth[vs, us],
        "depth_valid": valid[vs, us],
        "colour": frame.colour[vs, us].astype(np.float64) / 255.0,
        "in_mask": mask[vs, us],
        "silhouette_valid": mask[vs, us] | free_band[vs, us],
    }


def _frame_points(obs: ObjectObservation, config: ObservationConfig) -> np.ndarray:
    """(P, 4): world x, y, z of the view's masked depth points, and each one's z-depth."""
    mask = obs.mask
    if config.point_mask_erosion > 0:
        eroded = ndimage.binary_erosion(mask, iterations=config.point_mask_erosion)
        if (eroded & obs.frame.valid_depth).sum() >= 10:
            mask = eroded
    points_cam = backproject(obs.frame.depth, obs.frame.intrinsics, mask)
    return np.concatenate([transform_points(obs.frame.T_world_cam, points_cam),
                           points_cam[:, 2:3]], 1)


def conservative_depth(depth: np.ndarray) -> np.ndarray:
    """3 x 3 minimum filter of the depth with missing pixels as 0: a point in front of this
    depth is in front of every depth around its pixel, so silhouette-edge pixels and
    quantised projections do not count as free-space violations."""
    return ndimage.minimum_filter(np.nan_to_num(depth, nan=0.0), size=3, mode="nearest")


def filter_outliers(points: np.ndarray, neighbours: int, std_ratio: float) -> np.ndarray:
    """Statistical outlier removal (open3d) on the first three columns (x, y, z); returns the
    inlier rows, every column kept."""
    if neighbours <= 0 or len(points) <= neighbours:
        return points
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.ascontiguousarray(points[:, :3], dtype=np.float64)))
    _, keep = cloud.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return points[np.asarray(keep, dtype=int)]


def prepare_observations(observations: Sequence[ObjectObservation],
                         config: ObservationConfig = ObservationConfig()) -> ObservationBatch:
    """Build the ray and point pools; InputError when there is nothing to map."""
    if len(observations) == 0:
        raise InputError("an object needs at least one observation")
    for obs in observations:
        if not isinstance(obs, ObjectObservation):
            raise InputError(f"expected ObjectObservation, got {type(obs).__name__}")
    if not any(obs.mask.any() for obs in observations):
        raise InputError("the object's masks are empty in every observation")
    per_frame = [_frame_rays(obs, config) for obs in observations if obs.mask.any()]
    pools = {k: np.concatenate([f[k] for f in per_frame]) for k in per_frame[0]}
    points = np.concatenate([_frame_points(obs, config) for obs in observations])
    if len(points) < 3:
        raise InputError("the object has no valid depth inside its masks "
                         f"({len(points)} points from {len(observations)} views)")
    points = filter_outliers(points, config.outlier_neighbours, config.outlier_std_ratio)
    if len(points) > config.max_points:
        rng = np.random.default_rng(config.seed)
        points = points[rng.choice(len(points), config.max_points, replace=False)]
    f32 = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float32)  # noqa: E731
    used = [obs for obs in observations if obs.mask.any()]
    return ObservationBatch(
        rays_o=f32(pools["rays_o"]), rays_d=f32(pools["rays_d"]), depth=f32(pools["depth"]),
        depth_valid=torch.as_tensor(pools["depth_valid"]), colour=f32(pools["colour"]),
        in_mask=torch.as_tensor(pools["in_mask"]),
        silhouette_valid=torch.as_tensor(pools["silhouette_valid"]),
        points_world=np.ascontiguousarray(points[:, :3]),
        points_depth=np.ascontiguousarray(points[:, 3]),
        frame_indices=[obs.frame.index for obs in used],
        T_world_cam=[obs.frame.T_world_cam for obs in used],
        depth_images=[conservative_depth(obs.frame.depth) for obs in used],
        intrinsics=[obs.frame.intrinsics for obs in used],
    )


def sample_rays(batch: ObservationBatch, n_rays: int, mask_fraction: float,
                generator: torch.Generator) -> torch.Tensor:
    """Indices of ``n_rays`` rays: ``mask_fraction`` of them from mask pixels, the rest from
    the free-space band (all from the mask when the band is empty), uniformly over all views."""
    mask_idx, band_idx = batch.mask_indices, batch.band_indices
    n_mask, n_band = ray_shares(n_rays, len(band_idx), ObservationModel(mask_fraction=mask_fraction))
    pick = lambda idx, n: idx[torch.randint(len(idx), (n,), generator=generator)]  # noqa: E731
    return torch.cat([pick(mask_idx, n_mask), pick(band_idx, n_band)])

"""Real-data benchmark: the TUM RGB-D ``freiburg3_cabinet`` subset.

There are no masks and no object ground truth, so both are made from the data:

- reference shape: a TSDF fusion (open3d) of all frames with the ground-truth poses, cut above
  the floor plane, largest cluster;
- reference box: yaw from the minimum-area rectangle of the reference's footprint, z from the
  floor to the top;
- per-frame masks: the library's geometric mask source (``gom_graph.masks.geometric``) over
  the mapped frames, its largest instance.

The object is then mapped from 1, 3 and 10 frames of one side of the loop (known cameras) and
scored against the reference (CD in metres, IoU of world boxes).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull

from gom_graph.geometry import backproject, rot_z, transform_points
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.errors import GomGraphError
from gom_graph.masks.config import MaskConfig
from gom_graph.masks.geometric import GeometricMaskConfig, geometric_masks
from gom_graph.prior.base import ShapePrior
from gom_graph.types import CameraIntrinsics, ObjectPose, RGBDFrame
from gom_graph_bench.mapping import Scores, score

log = logging.getLogger(__name__)


@dataclass
class CabinetConfig:
    """Segmentation and fusion settings for the cabinet sequence."""

    max_depth: float = 4.0
    """Depth beyond this (metres) is ignored."""
    min_height: float = 0.03
    """Reference points less than this above the floor plane are floor."""
    cluster_eps: float = 0.05
    """DBSCAN neighbourhood radius of the reference's clustering, metres."""
    tsdf_voxel: float = 0.01
    """TSDF voxel size, metres."""
    downscale: int = 2
    """Frames are mapped at 1/downscale resolution."""


def floor_plane(points_world: np.ndarray) -> np.ndarray:
    """The dominant plane (a, b, c, d) with a*x + b*y + c*z + d = 0, normal pointing up."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_world))
    plane, _ = cloud.segment_plane(distance_threshold=0.015, ransac_n=3, num_iterations=500)
    plane = np.asarray(plane, dtype=np.float64)
    return plane if plane[2] > 0 else -plane


def heights(points_world: np.ndarray, plane: np.ndarray) -> np.ndarray:
    return points_world @ plane[:3] + plane[3]


def largest_cluster(points: np.ndarray, eps: float, min_points: int = 10) -> np.ndarray:
    """Boolean mask of the largest DBSCAN cluster of ``points``."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(cloud.cluster_dbscan(eps=eps, min_points=min_points))
    if labels.max(initial=-1) < 0:
        return np.zeros(len(points), bool)
    best = np.bincount(labels[labels >= 0]).argmax()
    return labels == best


def frame_points_world(frame: RGBDFrame, max_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """World points of the frame's valid pixels (within ``max_depth``) and their pixel mask."""
    valid = frame.valid_depth & (np.nan_to_num(frame.depth) < max_depth)
    points_cam = backproject(frame.depth, frame.intrinsics, valid)
    return transform_points(frame.T_world_cam, points_cam), valid


def cabinet_masks(frames: list[RGBDFrame], config: GeometricMaskConfig = GeometricMaskConfig()
                  ) -> list[np.ndarray]:
    """H x W masks of the cabinet in each frame: the library's geometric mask source over the
    frames (world-frame clusters, support planes removed), its instance with the most pixels."""
    masked = geometric_masks(frames, MaskConfig(geometric=config))
    counts: dict[int, int] = {}
    for frame in masked:
        ids, n = np.unique(frame.instance_mask[frame.instance_mask > 0], return_counts=True)
        for i, c in zip(ids.tolist(), n.tolist()):
            counts[i] = counts.get(i, 0) + c
    if not counts:
        return [np.zeros(f.depth.shape, bool) for f in frames]
    best = max(counts, key=counts.get)
    return [frame.instance_mask == best for frame in masked]


def object_mask(frame: RGBDFrame, plane: np.ndarray | None = None,
                config: CabinetConfig | None = None, rng: np.random.Generator | None = None
                ) -> np.ndarray:
    """H x W mask of the largest object seen in this frame alone (``cabinet_masks`` of the one
    frame; ``plane`` and ``rng`` are not needed by the library segmenter and are ignored)."""
    return cabinet_masks([frame], GeometricMaskConfig(
        max_depth=(config or CabinetConfig()).max_depth))[0]


def fuse_reference(frames: list[RGBDFrame], plane: np.ndarray,
                   config: CabinetConfig) -> np.ndarray:
    """Reference surface points of the object: TSDF fusion of all frames (open3d's tensor
    VoxelBlockGrid), cut above the floor plane, largest cluster."""
    import open3d.core as o3c

    grid = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)), voxel_size=config.tsdf_voxel, block_resolution=16,
        block_count=50000, device=o3c.Device("CPU:0"))
    for frame in frames:
        K = o3c.Tensor(frame.intrinsics.K, o3c.float64)
        extrinsic = o3c.Tensor(np.linalg.inv(frame.T_world_cam), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(
            np.ascontiguousarray(np.nan_to_num(frame.depth).astype(np.float32))))
        blocks = grid.compute_unique_block_coordinates(depth, K, extrinsic, 1.0, config.max_depth)
        grid.integrate(blocks, depth, K, extrinsic, 1.0, config.max_depth)
    points = grid.extract_point_cloud().point.positions.numpy().astype(np.float64)
    points = points[heights(points, plane) > config.min_height]
    return points[largest_cluster(points, config.cluster_eps)]


def reference_box(points_world: np.ndarray, plane: np.ndarray) -> ObjectPose:
    """Upright box of the reference points: min-area footprint rectangle, floor to top."""
    xy = points_world[:, :2]
    hull = xy[ConvexHull(xy).vertices]
    best = None
    for i in range(len(hull)):
        edge = hull[(i + 1) % len(hull)] - hull[i]
        yaw = np.arctan2(edge[1], edge[0])
        local = xy @ rot_z(yaw)[:2, :2]
        lo, hi = local.min(0), local.max(0)
        area = np.prod(hi - lo)
        if best is None or area < best[0]:
            best = (area, yaw, lo, hi)
    _, yaw, lo, hi = best
    centre_xy = rot_z(yaw)[:2, :2] @ ((lo + hi) / 2)
    z_floor = -plane[3] / plane[2]
    z_top = points_world[:, 2].max()
    t = np.array([centre_xy[0], centre_xy[1], (z_floor + z_top) / 2])
    scale = np.array([(hi - lo)[0] / 2, (hi - lo)[1] / 2, (z_top - z_floor) / 2])
    return ObjectPose(rot_z(yaw), t, scale)


def downscale_frame(frame: RGBDFrame, factor: int, mask: np.ndarray) -> tuple[RGBDFrame, np.ndarray]:
    """Frame and mask at 1/factor resolution (depth and mask by nearest sampling: no mixed
    depths at edges; colour by block averaging)."""
    if factor == 1:
        return frame, mask
    h, w = frame.depth.shape
    h2, w2 = h // factor, w // factor
    colour = frame.colour[:h2 * factor, :w2 * factor].reshape(h2, factor, w2, factor, 3)
    colour = colour.mean((1, 3)).round().astype(np.uint8)
    o = factor // 2
    intr = frame.intrinsics
    small = CameraIntrinsics(intr.fx / factor, intr.fy / factor, intr.cx / factor, intr.cy / factor,
                             w2, h2)
    new = RGBDFrame(index=frame.index, timestamp=frame.timestamp, colour=colour,
                    depth=frame.depth[o::factor, o::factor][:h2, :w2].copy(), intrinsics=small,
                    T_world_cam=frame.T_world_cam)
    return new, mask[o::factor, o::factor][:h2, :w2].copy()


@dataclass
class CabinetTrial(Scores):
    views: int
    mode: str
    frames: list[int]


def one_sided_views(n_views: int, side_frames: int = 10) -> list[int]:
    """``n_views`` frames evenly spread over the first ``side_frames`` frames (one side of the
    loop, about 60-90 degrees of it); a single view is the middle one."""
    if n_views == 1:
        return [side_frames // 2]
    return sorted({int(round(x)) for x in np.linspace(0, side_frames - 1, n_views)})


def run_cabinet(sequence, prior: ShapePrior, mapper_config: MapperConfig,
                views: tuple[int, ...] = (1, 3, 10),
                modes: tuple[str, ...] = ("joint", "no-prior", "prior-icp"), prompt: str = "a cabinet",
                config: CabinetConfig = CabinetConfig(),
                use_floor: bool = False) -> tuple[list[CabinetTrial], ObjectPose]:
    """Map the cabinet from one-sided views in each mode and score against the TSDF reference.
    ``use_floor`` gives the ICP initialisation the fitted floor plane's height (objects rest on
    it), as the synthetic benchmark does."""
    frames = [sequence[i] for i in range(len(sequence))]
    sample = np.concatenate([frame_points_world(f, config.max_depth)[0][::97] for f in frames])
    plane = floor_plane(sample)
    reference = fuse_reference(frames, plane, config)
    ref_box = reference_box(reference, plane)
    if use_floor:
        floor_z = float(-plane[3] / plane[2])
        mapper_config = replace(mapper_config, icp=replace(mapper_config.icp, floor_z=floor_z))
    mapper = ObjectMapper(prior, mapper_config)
    trials = []
    for n_views in views:
        picks = one_sided_views(n_views)
        masks = cabinet_masks([frames[i] for i in picks], GeometricMaskConfig(max_depth=config.max_depth))
        observations = [ObjectObservation(*downscale_frame(frames[i], config.downscale, mask))
                        for i, mask in zip(picks, masks)]
        for mode in modes:
            trial = CabinetTrial(n_views, mode, picks)
            trials.append(trial)
            start = time.perf_counter()
            try:
                mapped = mapper.map_object(observations, prompt, mode=mode, category="cabinet")
            except GomGraphError as err:
                trial.error = str(err)
                continue
            trial.seconds = time.perf_counter() - start
            for key, value in score(mapped, ref_box, reference).items():
                setattr(trial, key, value)
    return trials, ref_box

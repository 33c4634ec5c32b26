"""The ``geometric`` mask source: class-agnostic instances from depth and camera poses alone.

1. The keyframes' depth points are accumulated in one world-frame voxel map.
2. Support planes are removed (RANSAC, open3d): room structure (planes larger than any object
   along both in-plane axes: floor, walls, ceiling), everything at or below the floor, and
   horizontal planes that hold something inside their footprint (table tops with objects).
3. The remaining voxels are clustered by 26-connectivity; clusters too small, too flat or too
   large to be objects are dropped. A cluster is split where only sparsely seen voxels join
   its parts (mixed depth between two objects), and cut where its footprint is two boxes with
   seen floor between them (two objects touching at a corner). A cluster is one instance in
   every keyframe.
4. Each keyframe's mask: a pixel takes the instance of the voxel its own depth point falls in,
   so a cluster only claims the pixels where it is the visible surface (depth-tested).
5. Instances that are in fewer than ``min_keyframes`` keyframes' masks are dropped (fewer than
   ``min_keyframes_cropped`` when the image border cuts them in every one).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, transform_points
from gom_graph.masks.base import UNLABELLED, with_masks, without_instances
from gom_graph.registry import MASK_SOURCES
from gom_graph.threads import open3d_threads
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)
_BITS = 21
_OFFSET = 1 << (_BITS - 1)


@dataclass(frozen=True)
class GeometricMaskConfig:
    """The class-agnostic segmenter: support planes out, world-frame voxel clusters in."""

    voxel_size: float = 0.03
    """Edge of the world voxels the keyframes' points are accumulated in, metres."""
    max_depth: float = 6.0
    """Depth beyond this (metres) is ignored."""
    max_points_per_frame: int = 80_000
    """Pixels of a keyframe accumulated into the voxel map: every k-th pixel along both axes,
    k the smallest step giving at most this many (k = 2 at 640 x 480, 1 at 320 x 240)."""
    min_voxel_points: int = 1
    """Voxels with fewer points (over all keyframes) are left out."""
    link_min_points: int = 3
    """Voxels with fewer points (over all keyframes) do not link clusters: they join the
    cluster of a neighbouring voxel afterwards. Mixed depth at the edge of a surface in front
    of another (a bookshelf beside a table) leaves chains of such voxels between them."""
    link_max_weak_share: float | None = 0.55
    """A cluster with more than this share of its voxels under ``link_min_points`` is not split
    at its weak links: it is seen sparsely all over (far, low, behind another), so its weak
    voxels mark where the views thin out, not links (a far bathtub fell apart into its three
    walls). Over the 100 scenes of 25 generated seeds, the weak-link splits between two objects
    had weak shares of 0.19-0.51, those through one object 0.33-0.69 (benchmarks/RESULTS.md).
    None: split whatever the share."""
    plane_distance: float = 0.025
    """RANSAC inlier distance of a plane, metres."""
    plane_iterations: int = 300
    """RANSAC iterations per plane."""
    max_planes: int = 10
    """Most planes extracted (support or not)."""
    min_plane_voxels: int = 300
    """Planes with fewer inlier voxels end the plane search."""
    horizontal_deg: float = 15.0
    """A plane whose normal is this close to world z is horizontal (floor, table top)."""
    floor_margin: float = 0.03
    """Voxels less than this above the floor plane (or below it) are floor."""
    floor_band: float = 0.12
    """Horizontal plane pieces this close (metres) to the floor's height are floor too (a
    real floor is not quite flat in the depth: distortion at range, pose errors)."""
    support_min_side: float = 1.5
    """A plane spanning at least this (metres) along its shorter in-plane axis and
    ``support_min_length`` along the longer one is room structure (floor, ceiling, wall)."""
    support_min_length: float = 2.2
    """See ``support_min_side``; larger than any object (a bed is about 2 m long)."""
    holding_height: float = 0.3
    """A horizontal plane above the floor holds objects when at least ``min_cluster_voxels``
    voxels lie up to this far above its own footprint (a table top)."""
    side_gap: float = 0.2
    side_depth: float = 0.15
    """A table top's rim has free space from ``side_gap`` to ``side_gap + side_depth`` below
    it (an apron may hang higher); a solid body's top face has its sides there."""
    max_side_fraction: float = 0.3
    """A horizontal plane whose rim has sides below it for more than this fraction is the top
    of a solid body (a mattress, a cabinet), which holds nothing."""
    min_held_height: float = 0.08
    """What a plane holds rises at least this far above it (a thinner layer is the plane's
    own depth noise)."""
    holding_min_voxels: int = 30
    """Voxels above a table top's footprint that make it a support."""
    rejoin_contact: float | None = 0.04
    """Parts of a weak-link split (``link_min_points``) are joined again when at least this
    fraction of the smaller part's voxels lie next to the other part (a broad seam: the pieces
    of a sparsely seen, occluded object), not along a thin line (mixed depth between two
    objects). None: never rejoined."""
    rejoin_overlap: float | None = 0.5
    """Parts of a weak-link split that meet are joined again, whatever their seam, when the
    floor footprint of their boxes overlap by at least this fraction of the smaller one's: the
    pieces of a concave or occluded object (a bathtub's rim and its floor, seen through a gap)
    lie within one box, two objects side by side do not. None: footprints are not compared."""
    rejoin_top: float | None = 0.03
    """Parts of a weak-link split that meet are joined again when their tops (98th percentile
    of height) agree within this (metres) and their median colours within ``rejoin_colour``:
    one object seen through a gap (a bookshelf past something in front of its middle) keeps
    its height and its paint on both sides, two objects side by side rarely do both. Over the
    23 weak-link splits of 28 generated seeds, the 20 between objects had tops 0.06-1.2 m
    apart, the two through one object of one colour tops 0 m and colours 3 and 10 apart
    (benchmarks/RESULTS.md). None: not compared."""
    rejoin_colour: float = 30.0
    """See ``rejoin_top``: the largest distance of the parts' median RGB colours (0-255)."""
    split_footprint: float | None = 0.7
    """A cluster is cut in two by a vertical plane when the floor boxes of its two sides cover
    at most this fraction of the smallest floor box of the whole (two objects touching at a
    corner, an L; one object fills its box, seen from above) and the floor is seen in at
    least ``split_seen_floor`` of what the cut leaves out of the box. None: never cut."""
    split_max_seam: float | None = 0.1
    """A footprint cut is not made when its two sides meet along a seam of at least this
    fraction of the smaller side's voxels (``broad_seam``): an arm or a headboard meets its own
    body along a face, two objects touching at a corner meet along a line. None: cuts are made
    whatever their seam."""
    split_seen_floor: float = 0.5
    """See ``split_footprint``: what the cut leaves out must be seen empty, down to the floor
    (the hidden inside of a box seen at a corner, two faces in an L, is not)."""
    split_angles: int = 36
    """Directions of the cutting plane tried, evenly over 180 degrees."""
    stack_gap: float = 0.2
    """Clusters stacked closer than this (metres), one's footprint within the other's, are one
    object (a table top over its legs)."""
    min_cluster_voxels: int = 120
    """Clusters with fewer voxels are dropped."""
    min_extent: float = 0.15
    """Clusters whose largest extent is below this (metres) are dropped."""
    min_thickness: float = 0.05
    """Clusters thinner than this along their least principal axis or in height (metres) are
    flat (posters, rugs, wall or floor remnants) and dropped."""
    max_extent: float = 3.0
    """Clusters larger than this along any axis (metres) are room structure and dropped, but
    for their weak-link parts that are objects by themselves (objects linked by mixed depth)."""
    wall_ratio: float = 0.2
    """A vertical cluster longer than ``support_min_length`` whose thickness is below this
    fraction of its width is a piece of wall and dropped."""
    structure_band: float = 0.15
    """Clusters with 90% of their voxels this close (metres) to a room-structure plane (floor,
    wall), next to its voxels, are what the plane fit left of it and dropped (0: kept)."""
    wall_min_voxels: int = 500
    """Fewest vertical-surface voxels for a wall direction (``wall_yaw``)."""
    wall_min_agreement: float = 0.3
    """Least agreement (0-1) of the vertical surfaces' directions, modulo 90 degrees, for a
    wall direction."""
    structure_reach: float = 0.3
    """"Next to": the median distance (metres) from a cluster's voxels to the plane's own."""
    min_keyframes: int = 5
    """Instances whose masks have ``keyframe_pixels`` pixels in fewer keyframes than this (or
    than all of them, in a shorter sequence) are dropped: too little evidence for a
    class-agnostic object (a passer-by's feet, a far piece at the edge of two views, a
    fragment of a larger object). 1 (with ``min_keyframes_cropped`` 1): every instance is
    kept."""
    min_keyframes_cropped: int = 10
    """The same for an instance cut by the image border in every keyframe it is in (never seen
    whole: a piece of room structure or of a far object at the edge of the views)."""
    keyframe_pixels: int = 50
    """Pixels an instance needs in a keyframe for that keyframe to count towards
    ``min_keyframes`` (the input filter's ``input.min_mask_pixels`` by default)."""
    cropped_max_depth: float | None = 4.0
    """An instance never seen whole is dropped too when no keyframe (with ``keyframe_pixels``
    of its pixels) sees it nearer than this, metres (the median depth of its pixels): a piece
    of a far wall at the edge of the views, whose depth is too noisy at that range for the
    plane fit to take it as the wall. None: kept."""

    def __post_init__(self) -> None:
        for name in ("rejoin_overlap", "split_footprint", "split_max_seam", "link_max_weak_share"):
            value = getattr(self, name)
            if value is not None and not 0 < value <= 1:
                raise InputError(f"masks.geometric.{name} must be in (0, 1] or null, got {value}")
        if self.rejoin_top is not None and not self.rejoin_top >= 0:
            raise InputError(f"masks.geometric.rejoin_top must be >= 0 or null, got "
                             f"{self.rejoin_top}")
        if not self.rejoin_colour >= 0:
            raise InputError(f"masks.geometric.rejoin_colour must be >= 0, got "
                             f"{self.rejoin_colour}")
        if not 0 <= self.split_seen_floor <= 1:
            raise InputError(f"masks.geometric.split_seen_floor must be in [0, 1], got "
                             f"{self.split_seen_floor}")
        if self.split_angles < 1:
            raise InputError(f"masks.geometric.split_angles must be >= 1, got {self.split_angles}")
        for name in ("min_keyframes", "min_keyframes_cropped", "keyframe_pixels"):
            if getattr(self, name) < 1:
                raise InputError(f"masks.geometric.{name} must be >= 1, got {getattr(self, name)}")
        if self.cropped_max_depth is not None and not self.cropped_max_depth > 0:
            raise InputError(f"masks.geometric.cropped_max_depth must be > 0 or null, got "
                             f"{self.cropped_max_depth}")

@dataclass
class VoxelMap:
    """Occupied world voxels of the keyframes, sorted by code."""

    codes: np.ndarray
    """(V,) sorted unique int64 voxel codes."""
    centres: np.ndarray
    """(V, 3) voxel centres, metres."""
    size: float
    counts: np.ndarray | None = None
    """(V,) points of all keyframes in each voxel."""
    colours: np.ndarray | None = None
    """(V, 3) mean RGB colour (0-255) of each voxel's points."""


def encode(points: np.ndarray, size: float) -> np.ndarray:
    """int64 code of the voxel of each point (21 bits per axis)."""
    ijk = np.clip(np.floor(points / size).astype(np.int64) + _OFFSET, 0, (1 << _BITS) - 1)
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def lookup(sorted_codes: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each of ``codes`` sits in ``sorted_codes`` (clipped to its range), and whether it
    is there."""
    pos = np.minimum(np.searchsorted(sorted_codes, codes), max(len(sorted_codes) - 1, 0))
    hit = sorted_codes[pos] == codes if len(sorted_codes) else np.zeros(len(codes), bool)
    return pos, hit


def decode_centres(codes: np.ndarray, size: float) -> np.ndarray:
    mask = (1 << _BITS) - 1
    ijk = np.stack([(codes >> (2 * _BITS)) & mask, (codes >> _BITS) & mask, codes & mask], 1)
    return (ijk - _OFFSET + 0.5) * size


def frame_points(frame: RGBDFrame, max_depth: float, step: int = 1
                 ) -> tuple[np.ndarray, np.ndarray]:
    """World points of every ``step``-th valid pixel within ``max_depth``, and their flat pixel
    indices."""
    if frame.T_world_cam is None:
        raise InputError(f"frame {frame.index}: geometric masks need a camera pose")
    valid = frame.valid_depth & (np.nan_to_num(frame.depth) < max_depth)
    if step > 1:
        grid = np.zeros_like(valid)
        grid[::step, ::step] = True
        valid &= grid
    return transform_points(frame.T_world_cam, backproject(frame.depth, frame.intrinsics, valid)), \
        np.flatnonzero(valid.ravel())


def pixel_step(frame: RGBDFrame, config: GeometricMaskConfig) -> int:
    """The smallest pixel step giving at most ``max_points_per_frame`` pixels."""
    pixels = frame.intrinsics.width * frame.intrinsics.height
    return max(1, int(np.ceil(np.sqrt(pixels / max(config.max_points_per_frame, 1)))))


def build_voxel_map(frames: list[RGBDFrame], config: GeometricMaskConfig) -> VoxelMap:
    """The voxels holding at least ``min_voxel_points`` points of all keyframes, with their
    point counts and the mean colour of their points."""
    codes, colours = [], []
    for f in frames:
        points, pixels = frame_points(f, config.max_depth, pixel_step(f, config))
        codes.append(encode(points, config.voxel_size))
        colours.append(f.colour.reshape(-1, 3)[pixels])
    codes, colours = np.concatenate(codes), np.concatenate(colours).astype(np.float64)
    unique, index, counts = np.unique(codes, return_inverse=True, return_counts=True)
    mean = np.stack([np.bincount(index, colours[:, c], len(unique)) for c in range(3)], 1)
    mean /= np.maximum(counts, 1)[:, None]
    keep = counts >= config.min_voxel_points
    return VoxelMap(unique[keep], decode_centres(unique[keep], config.voxel_size),
                    config.voxel_size, counts[keep], mean[keep].astype(np.float32))


# ----------------------------------------------------------------------------- support planes
@dataclass
class Plane:
    """A RANSAC plane of the voxel map."""

    coefficients: np.ndarray
    """(a, b, c, d) with a unit normal, a*x + b*y + c*z + d = 0, normal's z >= 0."""
    inliers: np.ndarray
    """Indices of its inlier voxels."""


def fit_planes(centres: np.ndarray, config: GeometricMaskConfig) -> list[Plane]:
    """Up to ``max_planes`` planes, largest first; each plane's inliers leave the pool."""
    import open3d as o3d

    # open3d's RANSAC draws its samples from one shared generator on all its threads (it does
    # not follow OMP_NUM_THREADS): on several threads the draws depend on the scheduling, and
    # a loaded machine gives other planes. One thread, seeded, gives the same planes every run.
    with open3d_threads(1):
        o3d.utility.random.seed(0)
        return _ransac_planes(o3d, centres, config)


def _ransac_planes(o3d, centres: np.ndarray, config: GeometricMaskConfig) -> list[Plane]:
    remaining, planes = np.arange(len(centres)), []
    for _ in range(config.max_planes):
        if len(remaining) < config.min_plane_voxels:
            break
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres[remaining]))
        coefficients, inliers = cloud.segment_plane(config.plane_distance, 3,
                                                    config.plane_iterations)
        inliers = np.asarray(inliers, dtype=np.int64)
        if len(inliers) < config.min_plane_voxels:
            break
        coefficients = np.asarray(coefficients, dtype=np.float64)
        coefficients /= np.linalg.norm(coefficients[:3])
        planes.append(Plane(coefficients if coefficients[2] >= 0 else -coefficients,
                            remaining[inliers]))
        remaining = np.delete(remaining, inliers)
    return planes


def principal_extents(points: np.ndarray) -> np.ndarray:
    """Extents (2nd to 98th percentile) along the principal axes, largest first."""
    return principal_axes(points)[0]


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``principal_extents`` and the (3, 3) principal axes (rows, largest extent first)."""
    centred = points - points.mean(0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    projected = centred @ axes.T
    return np.percentile(projected, 98, axis=0) - np.percentile(projected, 2, axis=0), axes


def is_horizontal(plane: Plane, config: GeometricMaskConfig) -> bool:
    return abs(plane.coefficients[2]) >= np.cos(np.deg2rad(config.horizontal_deg))


def is_room_structure(plane: Plane, centres: np.ndarray, config: GeometricMaskConfig) -> bool:
    """Larger than any object along both in-plane axes (floor, wall, ceiling)."""
    extents = principal_extents(centres[plane.inliers])
    return extents[1] >= config.support_min_side and extents[0] >= config.support_min_length


def holds_objects(plane: Plane, centres: np.ndarray, free: np.ndarray,
                  config: GeometricMaskConfig) -> bool:
    """Whether something stands on the horizontal ``plane``: a connected part of the voxels
    ``free`` (the plane's own left out) that lies wholly above the plane, inside its footprint
    (holes filled, where the held objects hide the top) and away from its rim. Parts that also
    reach below the plane, or rise from its rim, belong to the plane's own object: a chair's
    back, a sofa's backrest, a headboard with its pillows."""
    size = config.voxel_size
    top = centres[plane.inliers]
    height = float(np.median(top[:, 2]))
    lo = top[:, :2].min(0)
    cells = np.floor((top[:, :2] - lo) / size).astype(int)
    footprint = np.zeros(cells.max(0) + 1, bool)
    footprint[cells[:, 0], cells[:, 1]] = True
    footprint = ndimage.binary_fill_holes(ndimage.binary_closing(footprint, iterations=2))
    interior = ndimage.binary_erosion(footprint, iterations=3)
    if not is_thin_top(footprint, interior, lo, height, centres[free], config):
        return False
    others = centres[free]
    near = np.all((others[:, :2] >= lo - 0.3) & (others[:, :2] <= top[:, :2].max(0) + 0.3), axis=1)
    others = others[near]
    labels = connected_clusters(others, size)
    for label in np.unique(labels):
        part = others[labels == label]
        if (len(part) < config.holding_min_voxels or part[:, 2].min() < height - config.plane_distance
                or part[:, 2].min() > height + config.holding_height
                or part[:, 2].max() < height + config.min_held_height):
            continue
        cells = np.floor((part[:, :2] - lo) / size).astype(int)
        inside = np.all((cells >= 0) & (cells < footprint.shape), axis=1)
        if inside.mean() > 0.8 and interior[cells[inside, 0], cells[inside, 1]].mean() > 0.8:
            return True
    return False


def is_thin_top(footprint: np.ndarray, interior: np.ndarray, lo: np.ndarray, height: float,
                others: np.ndarray, config: GeometricMaskConfig) -> bool:
    """Whether a horizontal plane is a slab with free space beneath its rim (a table top), not
    the top face of a solid body (a mattress, a cabinet), whose sides go down from the rim."""
    size = config.voxel_size
    below = others[(others[:, 2] < height - config.side_gap)
                   & (others[:, 2] > height - config.side_gap - config.side_depth)]
    cells = np.floor((below[:, :2] - lo) / size).astype(int)
    inside = np.all((cells >= 0) & (cells < footprint.shape), axis=1)
    sides = np.zeros(footprint.shape, bool)
    sides[cells[inside, 0], cells[inside, 1]] = True
    rim = footprint & ~interior
    if not rim.any():
        return False
    return float(ndimage.binary_dilation(sides, iterations=1)[rim].mean()) < config.max_side_fraction


def plane_pieces(planes: list[Plane], centres: np.ndarray, size: float) -> list[Plane]:
    """Each plane split into its connected pieces (coplanar tops of separate objects are
    separate pieces), pieces with fewer than 10 voxels left out."""
    pieces = []
    for plane in planes:
        labels = connected_clusters(centres[plane.inliers], 2.0 * size)
        for label in np.unique(labels):
            members = plane.inliers[labels == label]
            if len(members) >= 10:
                pieces.append(Plane(plane.coefficients, members))
    return pieces


def plane_height(plane: Plane, centres: np.ndarray) -> float:
    """Median world height of a plane's inlier voxels, metres."""
    return float(np.median(centres[plane.inliers, 2]))


def floor_plane(planes: list[Plane], centres: np.ndarray, config: GeometricMaskConfig
                ) -> Plane | None:
    """The floor among ``planes``: the horizontal room-structure plane with the lowest median
    inlier height (None when there is none)."""
    return min((p for p in planes if is_horizontal(p, config)
                and is_room_structure(p, centres, config)),
               key=lambda p: plane_height(p, centres), default=None)


@dataclass(frozen=True)
class RoomLayout:
    """What the keyframes show of the room: the floor's height and the walls' yaw."""

    floor_z: float | None
    """World height (metres) of the floor (``floor_height``); None: no floor found."""
    wall_yaw: float | None
    """Yaw (radians, in [0, pi/2)) of the room's dominant horizontal direction (``wall_yaw``);
    None: none clear."""


def wall_yaw(centres: np.ndarray, config: GeometricMaskConfig) -> float | None:
    """The room's dominant horizontal direction, modulo 90 degrees (a Manhattan frame): the
    circular mean of 4 x the yaw of the normals of the vertical surfaces of the voxel map
    (walls, and the faces of furniture standing square to them). None when fewer than
    ``wall_min_voxels`` voxels are vertical surface or their directions agree less than
    ``wall_min_agreement`` (the length of that mean, 0 to 1)."""
    import open3d as o3d

    if len(centres) < config.wall_min_voxels:
        return None
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(centres))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(3.0 * config.voxel_size, 30))
    normals = np.asarray(cloud.normals)
    vertical = np.abs(normals[:, 2]) < np.sin(np.deg2rad(config.horizontal_deg))
    if vertical.sum() < config.wall_min_voxels:
        return None
    theta = np.arctan2(normals[vertical, 1], normals[vertical, 0])
    mean = np.mean(np.exp(4j * theta))
    if abs(mean) < config.wall_min_agreement:
        return None
    return float(np.mod(np.angle(mean) / 4.0, np.pi / 2))


def room_layout(frames: list[RGBDFrame], config: GeometricMaskConfig, walls: bool = True
                ) -> RoomLayout:
    """Floor height and (``walls``, else None) wall yaw of the keyframes' voxel map, from one
    voxel map."""
    if not frames:
        return RoomLayout(None, None)
    centres = build_voxel_map(frames, config).centres
    floor_z = _floor_height(frames, fit_planes(centres, config), centres, config)
    return RoomLayout(floor_z, wall_yaw(centres, config) if walls else None)


def floor_height(frames: list[RGBDFrame], config: GeometricMaskConfig) -> float | None:
    """World height (metres) of the floor under the keyframes: the lowest horizontal plane of
    their voxel map that is room structure (larger than any object along both in-plane
    axes), or None when no such plane is found (no floor in view, or the world is not z up).
    The height is the median of the keyframes' own points within one voxel of that plane, not
    of the voxel centres (which are quantised to the voxel size)."""
    return room_layout(frames, config, walls=False).floor_z


def _floor_height(frames: list[RGBDFrame], planes: list[Plane], centres: np.ndarray,
                  config: GeometricMaskConfig) -> float | None:
    floor = floor_plane(plane_pieces(planes, centres, config.voxel_size), centres, config)
    if floor is None:
        return None
    near = []
    for frame in frames:
        points = frame_points(frame, config.max_depth, pixel_step(frame, config))[0]
        near.append(points[np.abs(points @ floor.coefficients[:3] + floor.coefficients[3])
                           < config.voxel_size, 2])
    near = np.concatenate(near)
    return float(np.median(near)) if len(near) else plane_height(floor, centres)


def support_mask(centres: np.ndarray, config: GeometricMaskConfig) -> np.ndarray:
    """(V,) True for the voxels of support planes, and of everything at or below the floor."""
    return support_and_structure(centres, config)[0]


def support_and_structure(centres: np.ndarray, config: GeometricMaskConfig
                          ) -> tuple[np.ndarray, list[Plane]]:
    """``support_mask`` and the room-structure plane pieces (floor, walls, ceiling)."""
    planes = plane_pieces(fit_planes(centres, config), centres, config.voxel_size)
    support = np.zeros(len(centres), bool)
    structure = []
    for plane in planes:
        if is_room_structure(plane, centres, config):
            support[plane.inliers] = True
            structure.append(plane)
    floor = floor_plane(structure, centres, config)
    if floor is not None:
        support |= centres @ floor.coefficients[:3] + floor.coefficients[3] < config.floor_margin
        floor_z = plane_height(floor, centres)
        for plane in planes:  # floor pieces of a not quite flat floor (depth distortion at range)
            if is_horizontal(plane, config) and \
                    abs(plane_height(plane, centres) - floor_z) < config.floor_band:
                support[plane.inliers] = True
    for plane in planes:
        if (len(plane.inliers) >= config.holding_min_voxels and is_horizontal(plane, config)
                and not support[plane.inliers].all()):
            others = np.setdiff1d(np.flatnonzero(~support), plane.inliers)
            if holds_objects(plane, centres, others, config):
                support[plane.inliers] = True
    return support, structure


# ----------------------------------------------------------------------------- clusters
@dataclass
class VoxelInstances:
    """The instance id of each kept voxel."""

    codes: np.ndarray
    """(K,) sorted voxel codes."""
    ids: np.ndarray
    """(K,) instance ids (1, 2, ... by decreasing cluster size)."""


def connected_clusters(centres: np.ndarray, size: float) -> np.ndarray:
    """Component label of each voxel under 26-connectivity."""
    if len(centres) == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(centres).query_pairs(1.75 * size, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(centres), len(centres)))
    return connected_components(graph, directed=False)[1]


def stacked_clusters(centres: np.ndarray, config: GeometricMaskConfig) -> np.ndarray:
    """Cluster label of each voxel: 26-connected components, stacked ones joined
    (``merge_stacked``)."""
    labels = connected_clusters(centres, config.voxel_size)
    return merge_stacked(centres, labels, config) if len(labels) else labels


def weak_share(counts: np.ndarray, config: GeometricMaskConfig) -> float:
    """Share of a cluster's voxels with fewer than ``link_min_points`` points (weak voxels)."""
    return float(np.mean(counts < config.link_min_points)) if len(counts) else 0.0


def split_weak_links(points: np.ndarray, counts: np.ndarray, config: GeometricMaskConfig,
                     colours: np.ndarray | None = None) -> list[np.ndarray]:
    """An accepted cluster split where only voxels with fewer than ``link_min_points`` points
    join its parts: when its other voxels fall into two or more parts that are objects by
    themselves (``rejection``), each voxel goes to the part of its nearest such voxel.
    A cluster seen sparsely all over (``link_max_weak_share``) is not split; parts are joined
    again by ``rejoin_seams`` (``colours``: the voxels' mean RGB, for ``rejoin_top``).
    Returns index arrays into ``points``, one per instance (the whole cluster when unsplit)."""
    strong = np.flatnonzero(counts >= config.link_min_points)
    whole = [np.arange(len(points))]
    if len(strong) == len(points) or len(strong) < 2 * config.min_cluster_voxels:
        return whole
    share = config.link_max_weak_share
    if share is not None and weak_share(counts, config) > share:
        return whole
    labels = stacked_clusters(points[strong], config)
    parts = [strong[labels == k] for k in np.unique(labels)]
    parts = [part for part in parts if rejection(points[part], config) is None]
    if len(parts) < 2:
        return whole
    seeds = np.concatenate(parts)
    owner = np.concatenate([np.full(len(part), k) for k, part in enumerate(parts)])
    nearest = owner[cKDTree(points[seeds]).query(points, k=1)[1]]
    nearest = rejoin_seams(points, nearest, config, colours)
    return [np.flatnonzero(nearest == k) for k in np.unique(nearest)]


def top_and_colour_gaps(points: np.ndarray, colours: np.ndarray, a: np.ndarray, b: np.ndarray
                        ) -> tuple[float, float]:
    """How far apart the tops (98th percentile of height, metres) and the median colours (RGB)
    of two parts are (``a``, ``b``: their voxels, boolean masks or indices)."""
    top = abs(np.percentile(points[a, 2], 98) - np.percentile(points[b, 2], 98))
    colour = np.linalg.norm(np.median(colours[a], axis=0) - np.median(colours[b], axis=0))
    return float(top), float(colour)


def same_top_and_colour(points: np.ndarray, colours: np.ndarray | None, index: np.ndarray,
                        k: int, l: int, config: GeometricMaskConfig) -> bool:
    """Whether parts ``k`` and ``l`` (``index``: the part of each voxel) have tops within
    ``rejoin_top`` and median colours within ``rejoin_colour`` (False without colours)."""
    if config.rejoin_top is None or colours is None:
        return False
    top, colour = top_and_colour_gaps(points, colours, index == k, index == l)
    return top <= config.rejoin_top and colour <= config.rejoin_colour


def rejoin_seams(points: np.ndarray, owner: np.ndarray, config: GeometricMaskConfig,
                 colours: np.ndarray | None = None) -> np.ndarray:
    """``owner`` (the part of each voxel) with parts that meet joined again where they meet
    along a broad seam (at least ``rejoin_contact`` of the smaller part's voxels lie next to
    the other part), lie within one floor box (``rejoin_overlap``), or share their top and
    colour (``rejoin_top``, with the voxels' ``colours``). Mixed depth between two
    objects links them along a thin line, side by side; the pieces of a sparsely seen object
    (behind another, with few points per voxel everywhere) meet all along their cut, the
    pieces of a concave one (a tub's rim and its floor) share their footprint, and the two
    sides of one object seen through a gap keep its height and paint."""
    compare_tops = config.rejoin_top is not None and colours is not None
    if (config.rejoin_contact is None and config.rejoin_overlap is None and not compare_tops) \
            or len(np.unique(owner)) < 2:
        return owner
    overlap = np.inf if config.rejoin_overlap is None else config.rejoin_overlap
    contact_fraction = np.inf if config.rejoin_contact is None else config.rejoin_contact
    pairs = cKDTree(points).query_pairs(1.75 * config.voxel_size, output_type="ndarray")
    pairs = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    ids, index = np.unique(owner, return_inverse=True)
    sizes = np.bincount(index)
    contact: dict[tuple[int, int], set[int]] = {}
    for a, b in pairs:
        key = (int(min(index[a], index[b])), int(max(index[a], index[b])))
        contact.setdefault(key, set()).update((int(a), int(b)))
    lo, hi = part_boxes(points[:, :2], index, len(ids))
    links = [(k, l) for (k, l), voxels in contact.items()
             if len(voxels) >= contact_fraction * min(sizes[k], sizes[l])
             or footprint_overlap(lo[[k, l]], hi[[k, l]], config.voxel_size) >= overlap
             or same_top_and_colour(points, colours, index, k, l, config)]
    return ids[joined(len(ids), links)][index]


def footprint_overlap(lo: np.ndarray, hi: np.ndarray, size: float) -> float:
    """Overlap of two floor boxes (rows of ``lo``, ``hi``: their x-y corners) as a fraction of
    the smaller box's area (sides at least one voxel ``size``)."""
    side = np.maximum(hi - lo, size)
    overlap = np.clip(np.minimum(hi[0], hi[1]) - np.maximum(lo[0], lo[1]), 0, None)
    return float(np.prod(overlap) / np.prod(side, axis=1).min())


def merge_stacked(centres: np.ndarray, labels: np.ndarray, config: GeometricMaskConfig) -> np.ndarray:
    """Labels with vertically stacked clusters joined: a cluster whose floor footprint lies
    mostly within another's and whose height range meets it within ``stack_gap`` (a table top
    over its legs, whose joint the views do not see). Clusters larger than ``max_extent``
    (room structure) are not stacked with anything."""
    ids, index = np.unique(labels, return_inverse=True)
    lo, hi = part_boxes(centres, index, len(ids))
    links = []
    big = np.flatnonzero((np.bincount(index) >= config.holding_min_voxels)
                         & np.all(hi - lo <= config.max_extent, axis=1))  # room structure holds none
    for a in big:
        for b in big:
            gap = max(lo[a, 2] - hi[b, 2], lo[b, 2] - hi[a, 2])
            if a != b and gap < config.stack_gap and \
                    footprint_overlap(lo[[a, b], :2], hi[[a, b], :2], config.voxel_size) > 0.8:
                links.append((a, b))
    return joined(len(ids), links)[index]


def part_boxes(points: np.ndarray, index: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, D) lower and upper corners of the axis-aligned box of each part ``0..n-1`` of
    ``points`` (``index``: the part of each point)."""
    lo = np.full((n, points.shape[1]), np.inf)
    hi = np.full((n, points.shape[1]), -np.inf)
    np.minimum.at(lo, index, points)
    np.maximum.at(hi, index, points)
    return lo, hi


def joined(n: int, links: list[tuple[int, int]]) -> np.ndarray:
    """(n,) the root of each of ``n`` items after joining every pair of ``links`` (the first
    item of a pair becomes the root of the second's group)."""
    parent = np.arange(n)

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for a, b in links:
        parent[root(b)] = root(a)
    return np.array([root(i) for i in range(n)])


def rejection(points: np.ndarray, config: GeometricMaskConfig) -> str | None:
    """Why a cluster is not an object (None when it may be one)."""
    if len(points) < config.min_cluster_voxels:
        return "too small"
    extents = principal_extents(points)
    if extents[0] < config.min_extent:
        return "too small"
    if extents[0] > config.max_extent:
        return "too large"
    height = np.percentile(points[:, 2], 98) - np.percentile(points[:, 2], 2)
    if min(extents[2], height) < config.min_thickness:
        return "too flat"
    if is_wall_like(points, config):
        return "a piece of wall"
    return None


def is_wall_like(points: np.ndarray, config: GeometricMaskConfig) -> bool:
    """A vertical slab longer than any object (``support_min_length``) and thinner than
    ``wall_ratio`` of its width: a wall the plane fit missed (noisy at range)."""
    extents, axes = principal_axes(points)
    vertical = abs(axes[2, 2]) < np.sin(np.deg2rad(config.horizontal_deg))
    return bool(vertical and extents[0] >= config.support_min_length
                and extents[2] < config.wall_ratio * extents[1])


def hugs_structure(points: np.ndarray, structure: list[tuple[Plane, cKDTree]],
                   config: GeometricMaskConfig) -> bool:
    """Whether a cluster lies within ``structure_band`` of a room-structure plane, next to
    that plane's own voxels: what the plane fit left of a wall or floor (depth noise at range,
    a skirting board, a bump of the floor), not an object standing there."""
    if config.structure_band <= 0:
        return False
    for plane, tree in structure:
        distance = np.abs(points @ plane.coefficients[:3] + plane.coefficients[3])
        if np.percentile(distance, 90) < config.structure_band and \
                float(np.median(tree.query(points, k=1)[0])) < config.structure_reach:
            return True
    return False


def object_clusters(vmap: VoxelMap, free: np.ndarray, structure: list[tuple[Plane, cKDTree]],
                    config: GeometricMaskConfig, floor: np.ndarray | None = None) -> list[np.ndarray]:
    """The clusters of the voxels ``free`` that may be objects (voxel indices), each split at
    its weak links (``split_weak_links``), then where its footprint is two boxes with seen
    floor between them (``split_footprints``; ``floor``: the seen floor, ``floor_cells``;
    None: not cut). A cluster larger than any object (``max_extent``) is split the same way
    and its parts that may be objects by themselves are kept (objects linked by mixed depth)."""
    labels = stacked_clusters(vmap.centres[free], config)
    out = []
    for cluster in np.unique(labels):
        members = free[labels == cluster]
        why = object_reason(vmap.centres[members], config, structure)
        if why is None:
            out += weak_link_parts(vmap, members, config, floor)
            continue
        if why == "too large":  # objects linked by mixed depth: its parts may be objects
            parts = [part for part in weak_link_parts(vmap, members, config, floor)
                     if object_reason(vmap.centres[part], config, structure) is None]
            if parts:
                out += parts
                continue
        log.debug("geometric masks: dropped a cluster of %d voxels (%s)", len(members), why)
    return out


def weak_link_parts(vmap: VoxelMap, members: np.ndarray, config: GeometricMaskConfig,
                    floor: np.ndarray | None) -> list[np.ndarray]:
    """A cluster's voxels (``members``) split at its weak links, then at its footprints."""
    counts = vmap.counts[members] if vmap.counts is not None else np.full(len(members), 1 << 30)
    colours = vmap.colours[members] if vmap.colours is not None else None
    return [members[part][cut]
            for part in split_weak_links(vmap.centres[members], counts, config, colours)
            for cut in split_footprints(vmap.centres[members[part]], floor, config)]


def object_reason(points: np.ndarray, config: GeometricMaskConfig,
                  structure: list[tuple[Plane, cKDTree]]) -> str | None:
    """Why a cluster is not an object: ``rejection``, or a remnant of room structure
    (``hugs_structure``); None when it may be one."""
    why = rejection(points, config)
    if why is None and hugs_structure(points, structure, config):
        why = "remnant of room structure"
    return why


def floor_cells(centres: np.ndarray, support: np.ndarray, structure: list[Plane],
                config: GeometricMaskConfig) -> np.ndarray | None:
    """Sorted codes (``cell_codes``) of the floor cells the keyframes see: support voxels
    within ``floor_band`` of the floor's height. None when there is no floor."""
    floor = floor_plane(structure, centres, config)
    if floor is None:
        return None
    seen = support & (np.abs(centres[:, 2] - plane_height(floor, centres)) < config.floor_band)
    return np.unique(cell_codes(centres[seen, :2], config.voxel_size))


def cell_codes(xy: np.ndarray, size: float) -> np.ndarray:
    """int64 code of the floor cell (``size`` metres square) of each x-y point."""
    ij = np.clip(np.floor(xy / size).astype(np.int64) + _OFFSET, 0, (1 << _BITS) - 1)
    return (ij[:, 0] << _BITS) | ij[:, 1]


def rotation_2d(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def best_footprint_cut(xy: np.ndarray, min_side: int, angles: int
                       ) -> tuple[float, np.ndarray, float] | None:
    """The vertical cut of the points ``xy`` whose two sides' floor boxes (in the cut's
    frame) have the least total area: (that area over the smallest box of all points, the
    mask of one side, the cut frame's angle), each side at least ``min_side`` points. None
    when there are too few points."""
    if len(xy) < 2 * min_side:
        return None
    best, whole = (np.inf, None), np.inf
    for angle in np.arange(angles) * np.pi / angles:
        uv = xy @ rotation_2d(angle)
        whole = min(whole, float(np.prod(uv.max(0) - uv.min(0))))
        for axis in (0, 1):
            order = np.argsort(uv[:, axis], kind="stable")
            u, v = uv[order, axis], uv[order, 1 - axis]
            k = np.arange(min_side, len(xy) - min_side + 1)      # the first side: order[:k]
            head = (np.maximum.accumulate(v) - np.minimum.accumulate(v))[k - 1]
            tail = (np.maximum.accumulate(v[::-1]) - np.minimum.accumulate(v[::-1]))[::-1][k]
            area = (u[k - 1] - u[0]) * head + (u[-1] - u[k]) * tail
            i = int(np.argmin(area))
            if area[i] < best[0]:
                best = (float(area[i]), (angle, order[:k[i]]))
    angle, first = best[1]
    side = np.zeros(len(xy), bool)
    side[first] = True
    return best[0] / max(whole, 1e-12), side, angle


def seen_floor_between(xy: np.ndarray, side: np.ndarray, angle: float, floor: np.ndarray,
                       size: float) -> float:
    """Share of the cells of the whole floor box (frame ``angle``) outside both sides' boxes
    where the floor is seen (``floor``: sorted cell codes); 0 when there are none."""
    uv = xy @ rotation_2d(angle)
    lo, hi = uv.min(0), uv.max(0)
    grid = np.stack(np.meshgrid(np.arange(lo[0], hi[0], size) + size / 2,
                                np.arange(lo[1], hi[1], size) + size / 2, indexing="ij"), -1)
    grid = grid.reshape(-1, 2)
    inside = np.zeros(len(grid), bool)
    for part in (uv[side], uv[~side]):
        inside |= np.all((grid >= part.min(0)) & (grid <= part.max(0)), 1)
    left = grid[~inside] @ rotation_2d(angle).T
    if len(left) == 0:
        return 0.0
    return float(np.mean(lookup(floor, cell_codes(left, size))[1]))


def broad_seam(points: np.ndarray, side: np.ndarray, config: GeometricMaskConfig) -> bool:
    """Whether the two sides of a cut (``side``: the mask of one) meet along a broad seam: at
    least ``split_max_seam`` of the smaller side's voxels, counting the voxels of both sides
    next to the other (as ``rejoin_seams`` does)."""
    if config.split_max_seam is None:
        return False
    reach = 1.75 * config.voxel_size
    a, b = points[side], points[~side]
    seam = int((cKDTree(b).query(a, k=1, distance_upper_bound=reach)[0] <= reach).sum()
               + (cKDTree(a).query(b, k=1, distance_upper_bound=reach)[0] <= reach).sum())
    return seam >= config.split_max_seam * min(len(a), len(b))


def split_footprints(points: np.ndarray, floor: np.ndarray | None, config: GeometricMaskConfig,
                     depth: int = 2) -> list[np.ndarray]:
    """Index arrays into ``points``: the cluster cut (``split_footprint``) where its footprint
    is two boxes with seen floor between them, each side is an object by itself
    (``rejection``) and the sides do not meet along a broad seam (``broad_seam``), each side
    cut again while ``depth`` allows (2: up to 4 parts); the whole cluster otherwise."""
    whole = [np.arange(len(points))]
    if config.split_footprint is None or floor is None or depth <= 0:
        return whole
    cut = best_footprint_cut(points[:, :2], config.min_cluster_voxels, config.split_angles)
    if cut is None or cut[0] > config.split_footprint:
        return whole
    _, side, angle = cut
    parts = [np.flatnonzero(side), np.flatnonzero(~side)]
    if any(rejection(points[p], config) is not None for p in parts) or \
            seen_floor_between(points[:, :2], side, angle, floor, config.voxel_size) \
            < config.split_seen_floor or broad_seam(points, side, config):
        return whole
    return [p[q] for p in parts for q in split_footprints(points[p], floor, config, depth - 1)]


def segment(frames: list[RGBDFrame], config: GeometricMaskConfig) -> VoxelInstances:
    """World-frame instances of the keyframes: voxel map, support planes out, clusters."""
    vmap = build_voxel_map(frames, config)
    support, planes = support_and_structure(vmap.centres, config)
    structure = [(plane, cKDTree(vmap.centres[plane.inliers])) for plane in planes]
    floor = floor_cells(vmap.centres, support, planes, config)
    clusters = object_clusters(vmap, np.flatnonzero(~support), structure, config, floor)
    clusters.sort(key=len, reverse=True)
    if not clusters:
        return VoxelInstances(np.zeros(0, np.int64), np.zeros(0, np.int32))
    codes = np.concatenate([vmap.codes[c] for c in clusters])
    ids = np.concatenate([np.full(len(c), k + 1, np.int32) for k, c in enumerate(clusters)])
    order = np.argsort(codes)
    return VoxelInstances(codes[order], ids[order])


def project(frame: RGBDFrame, instances: VoxelInstances, config: GeometricMaskConfig) -> np.ndarray:
    """H x W instance ids: each pixel takes the instance of the voxel of its own depth point."""
    mask = np.zeros(frame.depth.shape, np.int32)
    if len(instances.codes) == 0:
        return mask
    points, pixels = frame_points(frame, config.max_depth)
    pos, hit = lookup(instances.codes, encode(points, config.voxel_size))
    mask.ravel()[pixels[hit]] = instances.ids[pos[hit]]
    return mask


@MASK_SOURCES.register("geometric", config=GeometricMaskConfig)
def geometric_masks(frames: list[RGBDFrame], config: Any) -> list[RGBDFrame]:
    """Frames with class-agnostic instance masks (their own masks are replaced); ``config``
    is the ``masks`` section (its ``geometric`` settings)."""
    if not frames:
        return frames
    instances = segment(frames, config.geometric)
    masks = [project(f, instances, config.geometric) for f in frames]
    rare = rarely_seen(masks, config.geometric, nearest_depths(frames, masks, config.geometric))
    if rare:
        masks = [without_instances(m, rare) for m in masks]
    labels = {int(i): UNLABELLED for i in np.unique(instances.ids) if int(i) not in rare}
    log.info("geometric masks: %d instance(s) from %d keyframes", len(labels), len(frames))
    return [with_masks(f, m, labels) for f, m in zip(frames, masks)]


def keyframes_seen(masks: list[np.ndarray], min_pixels: int) -> dict[int, tuple[int, int]]:
    """Instance id -> (masks with at least ``min_pixels`` of its pixels, those of them where it
    does not touch the image border); (0, 0) for an instance never seen with that many."""
    seen: dict[int, tuple[int, int]] = {}
    for mask in masks:
        counts = np.bincount(mask.ravel())
        border = set(np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]]).tolist())
        for instance in np.flatnonzero(counts).tolist():
            if instance:
                n, whole = seen.get(instance, (0, 0))
                counted = bool(counts[instance] >= min_pixels)
                seen[instance] = (n + counted, whole + (counted and instance not in border))
    return seen


def nearest_depths(frames: list[RGBDFrame], masks: list[np.ndarray], config: GeometricMaskConfig
                   ) -> dict[int, float]:
    """Instance id -> the least median depth of its pixels over the keyframes with at least
    ``keyframe_pixels`` of them (how near the views came to it), metres."""
    nearest: dict[int, float] = {}
    for frame, mask in zip(frames, masks):
        ok = (mask > 0) & frame.valid_depth
        ids, inverse, counts = np.unique(mask[ok], return_inverse=True, return_counts=True)
        depth = frame.depth[ok]
        for k in np.flatnonzero(counts >= config.keyframe_pixels):
            median = float(np.median(depth[inverse == k]))
            nearest[int(ids[k])] = min(nearest.get(int(ids[k]), np.inf), median)
    return nearest


def rarely_seen(masks: list[np.ndarray], config: GeometricMaskConfig,
                nearest: dict[int, float] | None = None) -> list[int]:
    """The instances of ``masks`` seen in fewer than ``min_keyframes`` keyframes, or, when
    never seen whole, in fewer than ``min_keyframes_cropped`` (each at most all of them) or
    never nearer than ``cropped_max_depth`` (``nearest``: ``nearest_depths``; None: not
    tested); each is logged."""
    need = min(config.min_keyframes, len(masks))
    need_cropped = min(config.min_keyframes_cropped, len(masks))
    far = None if nearest is None else config.cropped_max_depth
    if max(need, need_cropped) <= 1:  # 1 and 1: every instance counts as seen often enough
        need = need_cropped = 0
    rare = []
    for instance, (n, whole) in sorted(keyframes_seen(masks, config.keyframe_pixels).items()):
        name, least = (("min_keyframes", need) if whole else
                       ("min_keyframes_cropped (never seen whole)", need_cropped))
        if n < least:
            rare.append(instance)
            log.info("geometric masks: instance %d is seen (>= %d pixels) in %d of %d keyframes "
                     "(< masks.geometric.%s = %d); dropped", instance, config.keyframe_pixels, n,
                     len(masks), name, least)
        elif not whole and far is not None and nearest.get(instance, np.inf) >= far:
            rare.append(instance)
            log.info("geometric masks: instance %d is never seen whole nor nearer than %.1f m "
                     "(masks.geometric.cropped_max_depth = %.1f m); dropped", instance,
                     nearest.get(instance, np.inf), far)
    return rare

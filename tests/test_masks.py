"""The mask stage: each source on generated scenes with the masks withheld, touching objects,
the folder layout, the auto choice, the category choice and the empty-map exit code."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from fakes_io import FakePrior, fake_components, make_frame
from gom_graph import cli, pipeline
from gom_graph.data.generate import GenerationConfig, generate_dataset, render_frames, synthetic_intrinsics
from gom_graph.data.procedural import TEST_SEED_OFFSET, make_shape
from gom_graph.data.scene import Scene, SceneConfig, _object_mesh, _room
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.data.trajectory import make_trajectory
from gom_graph.errors import InputError
from gom_graph.geometry import CameraIntrinsics, rot_z
from gom_graph.types import RGBDFrame
from gom_graph.mapping.initialisation import PoseInitConfig
from gom_graph.masks import geometric, run_mask_stage
from gom_graph.masks.auto import auto_choice
from gom_graph.masks.base import UNLABELLED
from gom_graph.masks.categorise import CandidateScore, CategoriseConfig, choose_category
from gom_graph.masks.config import MaskConfig
from gom_graph.masks.geometric import GeometricMaskConfig
from gom_graph.registry import MASK_SOURCES
from gom_graph.types import GroundTruthObject, ObjectPose

MIN_PIXELS = 150
"""Objects with fewer visible pixels (within max_depth, over all frames) are not checked."""


def withheld(frames):
    """The frames without their instance masks (the ground truth stays with the test)."""
    return [dataclasses.replace(f, instance_mask=None, instance_labels={}) for f in frames]


def coverage(truth_frames, masked_frames, max_depth: float) -> dict[int, dict[int, float]]:
    """Ground-truth id -> {instance id: fraction of its visible pixels (depth < max_depth)}."""
    out: dict[int, dict[int, float]] = {}
    ids = sorted({i for f in truth_frames for i in f.instance_labels})
    for gt in ids:
        values = []
        for truth, masked in zip(truth_frames, masked_frames):
            near = truth.valid_depth & (np.nan_to_num(truth.depth) < max_depth)
            values.append(masked.instance_mask[(truth.instance_mask == gt) & near])
        values = np.concatenate(values)
        if len(values) >= MIN_PIXELS:
            found, counts = np.unique(values, return_counts=True)
            out[gt] = dict(zip(found.tolist(), (counts / counts.sum()).tolist()))
    return out


def dominant(shares: dict[int, float]) -> tuple[int, float]:
    """The instance (not background) covering most of an object, and its share."""
    objects = {k: v for k, v in shares.items() if k != 0}
    if not objects:
        return 0, 0.0
    best = max(objects, key=objects.get)
    return best, objects[best]


@pytest.fixture(scope="module")
def scene_frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    path = generate_dataset(root, n_scenes=1, split="test", seed=0, n_frames=8, width=160,
                            height=120)[0]
    sequence = SyntheticSequence(path)
    return [sequence[i] for i in range(len(sequence))]


def two_chairs_at_a_table(gap: float = 0.0) -> Scene:
    """A table with a chair against each long side, their boxes ``gap`` apart (0: touching)."""
    table, chair = make_shape("table", TEST_SEED_OFFSET + 1), make_shape("chair", TEST_SEED_OFFSET + 2)
    ht, hc = table.half_extents_m, chair.half_extents_m
    poses = [ObjectPose(np.eye(3), [0.0, 0.0, ht[2]], ht)]
    for side in (-1, 1):  # each chair's front (+x) faces the table
        poses.append(ObjectPose(rot_z(np.pi if side > 0 else 0.0),
                                [side * (ht[0] + hc[0] + gap), 0.0, hc[2]], hc))
    shapes = [table, chair, chair]
    objects = [GroundTruthObject(i + 1, s.category, p, _object_mesh(s, p))
               for i, (s, p) in enumerate(zip(shapes, poses))]
    half = np.array([3.5, 3.5])
    return Scene(0, objects, {o.object_id: s for o, s in zip(objects, shapes)},
                 _room(np.random.default_rng(0), half, SceneConfig()), half, 1.3,
                 np.array([0.0, 0.0, 0.5]))


# ----------------------------------------------------------------------------- geometric
def test_geometric_masks_find_the_generated_objects(scene_frames):
    config = MaskConfig()
    masked = MASK_SOURCES.get("geometric")(withheld(scene_frames), config)
    shares = coverage(scene_frames, masked, config.geometric.max_depth)
    assert len(shares) >= 2
    winners = [dominant(s) for s in shares.values()]
    assert all(share >= 0.5 for _, share in winners), shares
    assert len({k for k, _ in winners}) == len(winners), "two objects share one instance"
    # one id per object in every frame: an instance's pixels belong to one object
    for instance in {k for k, _ in winners}:
        owners = np.concatenate([t.instance_mask[m.instance_mask == instance]
                                 for t, m in zip(scene_frames, masked)])
        assert np.mean(owners == np.bincount(owners).argmax()) > 0.9
    assert all(set(f.instance_labels.values()) <= {UNLABELLED} for f in masked)


def test_floor_height_is_the_generated_floor_and_none_without_one(scene_frames):
    config = GeometricMaskConfig()
    assert geometric.floor_height(scene_frames, config) == pytest.approx(0.0, abs=0.01)
    # the floor alone lifted out of view: what stays above 0.3 m has no room-sized plane
    lifted = []
    for f in scene_frames:
        points, pixels = geometric.frame_points(f, np.inf)
        depth = np.full(f.depth.shape, np.nan, np.float32)
        keep = pixels[points[:, 2] > 0.3]
        depth.ravel()[keep] = f.depth.ravel()[keep]
        lifted.append(dataclasses.replace(f, depth=depth))
    assert geometric.floor_height(lifted, config) is None
    assert geometric.floor_height([], config) is None


def test_the_floor_stage_sets_the_mappers_floor_unless_given(scene_frames):
    from gom_graph.config import GomConfig, load_config
    from gom_graph.stages.floor import apply_floor

    config = apply_floor(scene_frames, GomConfig())
    assert config.mapper.icp.floor_z == pytest.approx(0.0, abs=0.01)
    assert config.mapper.icp.floor_contact == config.floor.contact
    given = load_config(overrides=["mapper.icp.floor_z=0.25"])
    assert apply_floor(scene_frames, given).mapper.icp.floor_z == 0.25
    off = load_config(overrides=["floor.estimate=false"])
    assert apply_floor(scene_frames, off).mapper.icp.floor_z is None


def test_the_floor_stage_gives_the_walls_yaw_when_asked(scene_frames):
    from gom_graph.config import GomConfig, load_config
    from gom_graph.stages.floor import apply_floor

    assert apply_floor(scene_frames, GomConfig()).mapper.icp.room_yaw is None   # off by default
    walls = load_config(overrides=["floor.walls=true"])
    yaw = apply_floor(scene_frames, walls).mapper.icp.room_yaw
    assert yaw is not None
    # the generated room's walls are axis-aligned: 0 or 90 degrees, modulo 90
    assert min(np.degrees(yaw), 90.0 - np.degrees(yaw)) < 5.0
    given = load_config(overrides=["floor.walls=true", "mapper.icp.room_yaw=0.3"])
    assert apply_floor(scene_frames, given).mapper.icp.room_yaw == 0.3
    off = load_config(overrides=["floor.walls=true", "floor.estimate=false"])
    assert apply_floor(scene_frames, off).mapper.icp.room_yaw is None


def test_wall_yaw_is_the_rooms_direction_modulo_90_degrees():
    config = GeometricMaskConfig()
    v = config.voxel_size
    room = np.concatenate([box_surface([-2.0, -1.5, 0.0], [2.0, 1.5, 2.4], v),
                           box_surface([0.2, 0.1, 0.0], [0.8, 0.5, 0.7], v)])   # a cabinet
    for degrees in (20.0, 75.0):
        a = np.radians(degrees)
        R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        yaw = geometric.wall_yaw(room @ R.T, config)
        assert np.degrees(yaw) == pytest.approx(degrees, abs=2.0)
    assert geometric.wall_yaw(room[:100], config) is None
    assert geometric.wall_yaw(floor(2.0, v), config) is None   # no vertical surface


def test_a_run_gives_the_floor_to_the_mapping_not_to_the_category_fits(scene_frames, tmp_path):
    from fakes_io import fake_map_sequence
    from gom_graph.config import load_config
    from gom_graph.stages.masks import run_masks

    seen = {}

    def make_masks(frames, prior, mapper_config, config):
        seen["masks"] = mapper_config.icp.floor_z
        return run_masks(frames, prior, mapper_config, config)

    def map_sequence(frames, poses, noise, prior, config, sink):
        seen["map"] = config.mapper.icp.floor_z
        return fake_map_sequence(frames, poses, noise, prior, config, sink)

    components = fake_components(scene_frames, make_masks=make_masks, map_sequence=map_sequence)
    config = load_config(overrides=["output.recording=false"])
    pipeline.run_map(tmp_path / "seq", tmp_path / "out", config, components=components,
                     show_progress=False)
    assert seen["masks"] is None  # the category fits do better without it (RESULTS.md)
    assert seen["map"] == pytest.approx(0.0, abs=0.01)


def test_geometric_masks_separate_touching_chairs_at_a_table():
    scene = two_chairs_at_a_table(gap=0.0)
    rng = np.random.default_rng(0)
    poses = make_trajectory("orbit", 8, scene.centre, scene.cluster_radius_m, rng)
    frames = list(render_frames(scene, poses, synthetic_intrinsics(160, 120), rng,
                                GenerationConfig()))
    config = MaskConfig()
    masked = MASK_SOURCES.get("geometric")(withheld(frames), config)
    shares = coverage(frames, masked, config.geometric.max_depth)
    assert sorted(shares) == [1, 2, 3]
    winners = [dominant(shares[k]) for k in (1, 2, 3)]
    assert len({k for k, _ in winners}) == 3, shares
    assert all(share >= 0.5 for _, share in winners), shares


def box_surface(lo, hi, step: float) -> np.ndarray:
    """Points on the surface of the box [lo, hi] at spacing ``step``."""
    axes = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    on_face = np.any(np.isclose(grid, lo, atol=step / 2) | np.isclose(grid, hi, atol=step / 2), 1)
    return grid[on_face]


def floor(size: float, step: float) -> np.ndarray:
    xs = np.arange(-size, size, step) + step / 2
    return np.stack(np.meshgrid(xs, xs, [0.0], indexing="ij"), -1).reshape(-1, 3)


def test_support_planes_are_the_floor_and_loaded_table_tops_only():
    config = GeometricMaskConfig()
    v = config.voxel_size
    cabinet = box_surface([-1.5 + v / 2, -0.3 + v / 2, v / 2], [-0.9, 0.3, 0.9], v)
    top = np.stack(np.meshgrid(np.arange(0.4, 1.6, v) + v / 2, np.arange(-0.4, 0.4, v) + v / 2,
                               [0.7 + v / 2], indexing="ij"), -1).reshape(-1, 3)
    legs = np.concatenate([np.stack([np.full(20, x), np.full(20, y), np.arange(20) * v + v / 2], 1)
                           for x in (0.45, 1.5) for y in (-0.35, 0.35)])
    held = box_surface([0.9 + v / 2, -0.1 + v / 2, 0.73 + v], [1.2, 0.1, 0.95], v)
    parts = [floor(3.0, v), cabinet, top, legs, held]
    centres = np.concatenate(parts)
    support = geometric.support_mask(centres, config)
    sizes = np.cumsum([0] + [len(p) for p in parts])
    share = [support[a:b].mean() for a, b in zip(sizes[:-1], sizes[1:])]
    assert share[0] > 0.99          # the floor
    assert share[1] < 0.2           # a solid cabinet's top is not a support
    assert share[2] > 0.9           # a table top holding a box is
    assert share[4] < 0.1           # the box it holds stays


def test_flat_and_small_clusters_are_rejected():
    config = GeometricMaskConfig()
    v = config.voxel_size
    poster = np.stack(np.meshgrid(np.arange(0, 1.0, v), [0.0], np.arange(0, 0.8, v),
                                  indexing="ij"), -1).reshape(-1, 3)
    assert geometric.rejection(poster, config) == "too flat"
    assert geometric.rejection(poster[:20], config) == "too small"
    assert geometric.rejection(box_surface([0, 0, 0], [0.5, 0.4, 0.6], v), config) is None


def test_a_piece_of_wall_is_rejected_and_a_low_bed_is_not():
    config = GeometricMaskConfig()
    v = config.voxel_size
    wall = box_surface([0, 0, 0], [2.4, 0.1, 2.0], v)
    bed = box_surface([0, 0, 0], [2.1, 1.6, 0.35], v)
    assert geometric.rejection(wall, config) == "a piece of wall"
    assert geometric.rejection(bed, config) is None


def bridge_along_x(x0: float, x1: float, y: float, z: float, step: float) -> np.ndarray:
    """A line of voxel centres from just past ``x0`` to just before ``x1`` at (``y``, ``z``):
    mixed-depth voxels between two surfaces."""
    xs = np.arange(x0 + step, x1 - step / 2, step)
    return np.stack([xs, np.full(len(xs), y), np.full(len(xs), z)], 1)


def weakly_joined(first: np.ndarray, second: np.ndarray, bridge: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Two well-seen parts (10 points per voxel) and a bridge of 1-point voxels between them."""
    points = np.concatenate([first, second, bridge])
    return points, np.concatenate([np.full(len(first) + len(second), 10), np.ones(len(bridge), int)])


def test_weak_links_split_two_objects_but_not_one():
    config = GeometricMaskConfig()
    v = config.voxel_size
    table = box_surface([0, 0, 0], [0.9, 0.6, 0.75], v)
    shelf = box_surface([1.2, 0, 0], [1.5, 0.6, 1.0], v)
    points, counts = weakly_joined(table, shelf, bridge_along_x(0.9, 1.2, 0.3, 0.6, v))
    assert len(np.unique(geometric.connected_clusters(points, v))) == 1  # one cluster by contact
    parts = geometric.split_weak_links(points, counts, config)
    assert len(parts) == 2 and sum(len(p) for p in parts) == len(points)
    in_table = [np.isin(np.arange(len(table)), p).sum() for p in parts]
    in_shelf = [np.isin(np.arange(len(table), len(table) + len(shelf)), p).sum() for p in parts]
    assert sorted(in_table) == [0, len(table)] and sorted(in_shelf) == [0, len(shelf)]
    weak_spots = np.where(np.arange(len(table)) % 7 == 0, 1, 10)
    assert len(geometric.split_weak_links(table, weak_spots, config)) == 1


def test_objects_joined_beyond_the_largest_object_are_split_not_dropped():
    # two beds end to end, 15 cm apart, linked by mixed depth: the cluster is longer than any
    # object (max_extent), but each of its weak-link parts is an object by itself
    config = GeometricMaskConfig()
    v = config.voxel_size
    first = box_surface([0, 0, 0], [1.9, 1.6, 0.6], v)
    second = box_surface([2.05, 0, 0], [3.95, 1.6, 0.6], v)
    points, counts = weakly_joined(first, second, bridge_along_x(1.9, 2.05, 0.8, 0.3, v))
    assert geometric.rejection(points, config) == "too large"
    order = np.argsort(geometric.encode(points, v))
    vmap = geometric.VoxelMap(geometric.encode(points, v)[order], points[order], v, counts[order])
    clusters = geometric.object_clusters(vmap, np.arange(len(points)), [], config)
    assert len(clusters) == 2
    centres = sorted(float(vmap.centres[c, 0].mean()) for c in clusters)
    assert centres[0] < 1.9 < 2.05 < centres[1]
    # one surface larger than any object, with no weak link, stays dropped
    wall = box_surface([0, 0, 0], [3.95, 1.6, 0.6], v)
    order = np.argsort(geometric.encode(wall, v))
    vmap = geometric.VoxelMap(geometric.encode(wall, v)[order], wall[order], v,
                              np.full(len(wall), 10))
    assert geometric.object_clusters(vmap, np.arange(len(wall)), [], config) == []


def test_a_sparsely_seen_object_cut_by_weak_voxels_is_joined_again():
    # a sofa behind a bed: few points per voxel everywhere, and a band of voxels with fewer
    # still cuts it into two parts that would each pass as an object
    config = GeometricMaskConfig()
    v = config.voxel_size
    sofa = box_surface([0, 0, 0], [1.8, 0.8, 0.8], v)
    counts = np.full(len(sofa), 4)
    counts[np.abs(sofa[:, 0] - 0.9) < 1.2 * v] = 1   # the cut, right across the object
    strong = counts >= config.link_min_points
    labels = geometric.connected_clusters(sofa[strong], v)
    assert len(np.unique(labels)) == 2                  # the strong voxels alone: two pieces
    assert len(geometric.split_weak_links(sofa, counts, config)) == 1
    unjoined = dataclasses.replace(config, rejoin_contact=None)
    assert len(geometric.split_weak_links(sofa, counts, unjoined)) == 2


def test_a_cluster_seen_sparsely_all_over_is_not_split_at_its_weak_links():
    # a far bathtub seen over its near wall: its walls meet in one thin end wall and most of
    # its voxels hold one or two points, so the strong voxels are two bands, one per long wall,
    # whose parts meet along a line and share no floor box
    config = GeometricMaskConfig()
    v = config.voxel_size
    front = box_surface([0.0, 0.0, 0.0], [1.59, 0.09, 0.48], v)
    far = box_surface([0.0, 0.81, 0.0], [1.59, 0.9, 0.48], v)
    end = box_surface([0.0, 0.12, 0.30], [0.09, 0.78, 0.48], v)
    points = np.unique(np.round(np.concatenate([front, far, end]) / v) * v, axis=0)
    counts = np.ones(len(points), int)
    counts[(points[:, 0] > 0.6) & (points[:, 0] < 1.2)] = 4
    assert np.mean(counts < config.link_min_points) > config.link_max_weak_share
    assert len(np.unique(geometric.connected_clusters(points, v))) == 1
    assert len(np.unique(geometric.connected_clusters(points[counts >= config.link_min_points], v))) == 2
    assert len(geometric.split_weak_links(points, counts, config)) == 1
    any_share = dataclasses.replace(config, link_max_weak_share=None)
    assert len(geometric.split_weak_links(points, counts, any_share)) == 2
    with pytest.raises(InputError, match="link_max_weak_share"):
        GeometricMaskConfig(link_max_weak_share=1.5)


def test_the_two_sides_of_one_object_seen_through_a_gap_are_joined_by_their_top_and_colour():
    # a bookshelf's two bays, seen past something in front of its middle: they meet only along
    # a line of mixed-depth voxels and share no floor box, but keep one height and one paint;
    # a cabinet of another colour or a lower table beside it stays apart
    config = GeometricMaskConfig()
    v = config.voxel_size
    left = box_surface([0, 0, 0], [0.42, 0.3, 1.2], v)
    right = box_surface([0.57, 0, 0], [0.99, 0.3, 1.2], v)
    bridge = bridge_along_x(0.42, 0.57, 0.15, 0.6, v)
    points, counts = weakly_joined(left, right, bridge)
    wood = np.tile([[140.0, 100.0, 60.0]], (len(points), 1))
    assert len(geometric.split_weak_links(points, counts, config)) == 2  # no colours: not compared
    assert len(geometric.split_weak_links(points, counts, config, wood)) == 1
    untouched = dataclasses.replace(config, rejoin_top=None)
    assert len(geometric.split_weak_links(points, counts, untouched, wood)) == 2
    painted = wood.copy()
    painted[len(left):len(left) + len(right)] = [200.0, 200.0, 190.0]
    assert len(geometric.split_weak_links(points, counts, config, painted)) == 2
    lower = right[right[:, 2] <= 0.75 + 1e-9]          # a table of the same wood, 0.45 m lower
    points, counts = weakly_joined(left, lower, bridge)
    assert len(geometric.split_weak_links(points, counts, config, wood[:len(points)])) == 2
    with pytest.raises(InputError, match="rejoin_top"):
        GeometricMaskConfig(rejoin_top=-0.1)
    with pytest.raises(InputError, match="rejoin_colour"):
        GeometricMaskConfig(rejoin_colour=-1.0)


def test_the_voxel_map_holds_the_mean_colour_of_its_points():
    pose = np.eye(4)
    pose[:3, 3] = [5.0, 5.0, 0.0]                      # every point in the voxel at the origin
    frame = RGBDFrame(index=0, timestamp=0.0, colour=np.zeros((4, 4, 3), np.uint8),
                      depth=np.full((4, 4), 1.0, np.float32),
                      intrinsics=CameraIntrinsics(2.0, 2.0, 2.0, 2.0, 4, 4), T_world_cam=pose)
    frame.colour[:, :2] = [200, 100, 0]
    vmap = geometric.build_voxel_map([frame], GeometricMaskConfig(voxel_size=10.0))
    assert len(vmap.codes) == 1 and vmap.counts[0] == 16
    np.testing.assert_allclose(vmap.colours[0], [100.0, 50.0, 0.0])


def test_the_pieces_of_a_concave_object_are_joined_again_within_one_footprint():
    # a bathtub seen over its rim: the rim and what is seen of its inside meet only along a
    # line of mixed-depth voxels, yet most of the inside lies within the rim's floor box (70%:
    # not the 80% of a stack, ``merge_stacked``)
    config = GeometricMaskConfig()
    v = config.voxel_size
    rim = box_surface([0, 0, 0.3], [1.59, 0.9, 0.54], v)
    inside = box_surface([0.3, 0.21, 0.0], [1.29, 1.2, 0.21], v)
    zs = np.arange(0.21 + v, 0.3 - v / 2, v)             # mixed-depth voxels between them
    points, counts = weakly_joined(rim, inside, np.stack([np.full(len(zs), 0.8),
                                                          np.full(len(zs), 0.45), zs], 1))
    assert len(np.unique(geometric.connected_clusters(points, v))) == 1
    assert len(geometric.split_weak_links(points, counts, config)) == 1
    side_by_side = dataclasses.replace(config, rejoin_overlap=None)
    assert len(geometric.split_weak_links(points, counts, side_by_side)) == 2
    lo, hi = np.array([[0.0, 0.0], [0.3, 0.2]]), np.array([[1.6, 0.9], [1.3, 0.7]])
    assert geometric.footprint_overlap(lo, hi, v) == pytest.approx(1.0)
    lo, hi = np.array([[0.0, 0.0], [1.2, 0.0]]), np.array([[0.9, 0.6], [1.5, 0.6]])
    assert geometric.footprint_overlap(lo, hi, v) == 0.0


def seen_floor_around(points: np.ndarray, v: float, hidden=None) -> np.ndarray:
    """The cell codes of a floor seen everywhere within 1 m of ``points`` but under them and
    ``hidden`` ((lo, hi) x-y boxes)."""
    lo, hi = points[:, :2].min(0) - 1.0, points[:, :2].max(0) + 1.0
    xy = np.stack(np.meshgrid(np.arange(lo[0], hi[0], v), np.arange(lo[1], hi[1], v),
                              indexing="ij"), -1).reshape(-1, 2)
    under = geometric.cKDTree(points[:, :2]).query(xy, k=1)[0] < v
    for box_lo, box_hi in hidden or []:
        under |= np.all((xy >= box_lo) & (xy <= box_hi), 1)
    return np.unique(geometric.cell_codes(xy[~under], v))


def test_two_objects_touching_at_a_corner_are_cut_where_the_floor_between_is_seen():
    config = GeometricMaskConfig()
    v = config.voxel_size
    bathtub = box_surface([0, 0, 0], [1.59, 0.81, 0.54], v)
    chair = box_surface([1.62, 0.81, 0], [2.13, 1.32, 0.9], v)  # at the tub's corner
    points = np.concatenate([bathtub, chair])
    assert len(np.unique(geometric.connected_clusters(points, v))) == 1
    parts = geometric.split_footprints(points, seen_floor_around(points, v), config)
    assert len(parts) == 2
    in_chair = [np.isin(np.arange(len(bathtub), len(points)), p).mean() for p in parts]
    assert max(in_chair) > 0.95 and min(in_chair) < 0.05
    # the same L seen as two faces of one box at its corner: the box's inside is not seen
    hidden = [(np.array([0.0, 0.0]), np.array([2.13, 1.32]))]
    assert len(geometric.split_footprints(points, seen_floor_around(points, v, hidden), config)) == 1
    assert len(geometric.split_footprints(bathtub, seen_floor_around(bathtub, v), config)) == 1
    off = dataclasses.replace(config, split_footprint=None)
    assert len(geometric.split_footprints(points, seen_floor_around(points, v), off)) == 1
    with pytest.raises(InputError, match="split_footprint"):
        GeometricMaskConfig(split_footprint=1.5)
    with pytest.raises(InputError, match="split_angles"):
        GeometricMaskConfig(split_angles=0)


def test_a_part_joined_to_its_body_along_a_face_is_not_cut_off():
    """A sofa seen from behind: its backrest and an arm along the whole of the backrest's end
    make an L in plan with seen floor in its corner, but they meet along a face, not a line."""
    config = GeometricMaskConfig()
    v = config.voxel_size
    back = box_surface([0, 0, 0], [1.5, 0.21, 0.81], v)
    arm = box_surface([-0.12, 0.0, 0], [-0.03, 0.6, 0.81], v)  # flush with the back's end face
    points = np.concatenate([back, arm])
    assert len(np.unique(geometric.connected_clusters(points, v))) == 1
    floor = seen_floor_around(points, v)
    cut = geometric.best_footprint_cut(points[:, :2], config.min_cluster_voxels, config.split_angles)
    assert cut is not None and cut[0] <= config.split_footprint  # an L by its footprint alone
    assert geometric.broad_seam(points, cut[1], config)
    assert len(geometric.split_footprints(points, floor, config)) == 1
    seamless = dataclasses.replace(config, split_max_seam=None)
    assert len(geometric.split_footprints(points, floor, seamless)) == 2
    with pytest.raises(InputError, match="split_max_seam"):
        GeometricMaskConfig(split_max_seam=0.0)


def test_room_structure_is_not_stacked_with_the_objects_in_its_footprint():
    config = GeometricMaskConfig()
    v = config.voxel_size
    ceiling = np.stack(np.meshgrid(np.arange(-2, 2, v), np.arange(-2, 2, v), [0.9], indexing="ij"),
                       -1).reshape(-1, 3)
    table = box_surface([0, 0, 0], [0.9, 0.6, 0.75], v)
    centres = np.concatenate([ceiling, table])
    labels = np.r_[np.zeros(len(ceiling), int), np.ones(len(table), int)]
    assert len(np.unique(geometric.merge_stacked(centres, labels, config))) == 2
    small = dataclasses.replace(config, max_extent=10.0)  # as if it were an object: stacked
    assert len(np.unique(geometric.merge_stacked(centres, labels, small))) == 1


def test_instances_seen_in_too_few_keyframes_are_dropped(caplog):
    config = GeometricMaskConfig()  # min_keyframes 5, min_keyframes_cropped 10, 50 pixels
    masks = [np.zeros((40, 40), np.int32) for _ in range(12)]
    for k, mask in enumerate(masks):
        mask[2:12, 2:12] = 1  # whole, in every keyframe
        if k < 4:
            mask[20:30, 20:30] = 2  # whole, in 4 of 12
        if k < 6:
            mask[14:16, 2:12] = 3  # 20 pixels: too few to count for a keyframe
        if k < 8:
            mask[30:, 30:] = 4  # cut by the border, in 8 of 12
        mask[30:, :10] = 5  # cut by the border, in every keyframe
    caplog.set_level("INFO", logger="gom_graph.masks.geometric")
    assert geometric.keyframes_seen(masks, config.keyframe_pixels) == {
        1: (12, 12), 2: (4, 4), 3: (0, 0), 4: (8, 0), 5: (12, 0)}
    assert geometric.rarely_seen(masks, config) == [2, 3, 4]
    assert "instance 2 is seen (>= 50 pixels) in 4 of 12 keyframes" in caplog.text
    assert "min_keyframes_cropped (never seen whole) = 10" in caplog.text
    # a shorter run needs every keyframe, at most; 1 and 1 keep everything
    assert geometric.rarely_seen(masks[:4], config) == [3]
    keep = dataclasses.replace(config, min_keyframes=1, min_keyframes_cropped=1)
    assert geometric.rarely_seen(masks, keep) == []
    # never seen whole and never nearer than cropped_max_depth (4 m): dropped too
    depths = {1: 6.0, 2: 1.0, 4: 5.0, 5: 4.5}
    assert geometric.rarely_seen(masks, config, depths) == [2, 3, 4, 5]
    assert "instance 5 is never seen whole nor nearer than 4.5 m" in caplog.text
    # (3 never has enough pixels in a keyframe for a depth: not seen near either)
    assert geometric.rarely_seen(masks, keep, depths) == [3, 4, 5]
    assert geometric.rarely_seen(masks, keep, {**depths, 5: 3.9}) == [3, 4]
    assert geometric.rarely_seen(masks, dataclasses.replace(keep, cropped_max_depth=None),
                                 depths) == []
    with pytest.raises(InputError, match="min_keyframes"):
        GeometricMaskConfig(min_keyframes=0)
    with pytest.raises(InputError, match="min_keyframes_cropped"):
        GeometricMaskConfig(min_keyframes_cropped=0)
    with pytest.raises(InputError, match="cropped_max_depth"):
        GeometricMaskConfig(cropped_max_depth=0.0)


def test_nearest_depths_are_the_least_median_depth_over_keyframes():
    config = GeometricMaskConfig(keyframe_pixels=50)
    frames = [make_frame(i, {1: "object", 2: "object"}, depth_value=d)
              for i, d in enumerate([5.0, 3.0, 4.0])]
    masks = [f.instance_mask.copy() for f in frames]
    frames[1].depth[masks[1] == 2] = np.nan  # no depth: instance 2 is not measured there
    masks[2][masks[2] == 1] = 0
    masks[2][4:8, 2:12] = 1  # 40 pixels: too few to count
    assert geometric.nearest_depths(frames, masks, config) == {1: 3.0, 2: 4.0}


def test_remnants_next_to_the_floor_are_room_structure():
    config = GeometricMaskConfig()
    v = config.voxel_size
    plane = geometric.Plane(np.array([0.0, 0.0, 1.0, 0.0]), np.arange(len(floor(3.0, v))))
    structure = [(plane, geometric.cKDTree(floor(3.0, v)))]
    bump = box_surface([0.5, 0.5, v], [1.1, 0.9, 0.11], v)       # a floor bump, 11 cm high
    chair = box_surface([0.5, 0.5, v], [1.0, 1.0, 0.8], v)
    assert geometric.hugs_structure(bump, structure, config)
    assert not geometric.hugs_structure(chair, structure, config)
    assert not geometric.hugs_structure(bump, structure, GeometricMaskConfig(structure_band=0.0))


# ----------------------------------------------------------------------------- folder, dataset, auto
def write_mask_folder(folder: Path, frames, labels: dict) -> None:
    folder.mkdir()
    (folder / "labels.json").write_text(json.dumps(labels))
    for frame in frames:
        Image.fromarray(frame.instance_mask.astype(np.uint16)).save(folder / f"{frame.index:06d}.png")


def test_folder_source_reads_the_documented_layout(tmp_path):
    frames = [make_frame(i, {1: "chair", 2: "table"}) for i in range(3)]
    write_mask_folder(tmp_path / "masks", frames[:2], {"1": "chair"})
    config = MaskConfig(source="folder", folder=tmp_path / "masks")
    out = MASK_SOURCES.get("folder")(withheld(frames), config)
    assert np.array_equal(out[0].instance_mask, frames[0].instance_mask)
    assert out[0].instance_labels == {1: "chair", 2: UNLABELLED}  # 2 is not in labels.json
    assert out[2].instance_labels == {} and not out[2].instance_mask.any()  # no PNG: no instances


def test_folder_and_auto_sources_on_a_generated_scene(scene_frames, tmp_path):
    labels = {str(k): v for f in scene_frames for k, v in f.instance_labels.items()}
    write_mask_folder(tmp_path / "masks", scene_frames, labels)
    stage = run_mask_stage(withheld(scene_frames), FakePrior(), None,
                           MaskConfig(source="folder", folder=tmp_path / "masks"))
    assert stage.source == "folder"
    for truth, out in zip(scene_frames, stage.frames):
        assert np.array_equal(out.instance_mask, truth.instance_mask)
        assert out.instance_labels == truth.instance_labels
    stage = run_mask_stage(scene_frames, FakePrior(), None, MaskConfig())  # auto: dataset masks
    assert stage.source == "dataset" and stage.frames == scene_frames


def test_folder_source_errors_name_the_problem(tmp_path):
    frames = [make_frame(i) for i in range(2)]
    with pytest.raises(InputError, match="does not exist"):
        MASK_SOURCES.get("folder")(frames, MaskConfig(source="folder", folder=tmp_path / "none"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="000000.png"):
        MASK_SOURCES.get("folder")(frames, MaskConfig(source="folder", folder=tmp_path / "empty"))


def test_dataset_source_needs_masks_and_auto_falls_back_to_geometric():
    with_masks = [make_frame(i) for i in range(2)]
    assert MASK_SOURCES.get("dataset")(with_masks, MaskConfig()) is with_masks
    with pytest.raises(InputError, match="no frame of the sequence has instance masks"):
        MASK_SOURCES.get("dataset")(withheld(with_masks), MaskConfig())
    assert auto_choice(with_masks) == "dataset"
    assert auto_choice(withheld(with_masks)) == "geometric"


def test_one_prompt_labels_every_unlabelled_object(tmp_path):
    frames = [make_frame(i, {1: "chair", 2: "table"}) for i in range(2)]
    write_mask_folder(tmp_path / "masks", frames, {})
    config = MaskConfig(source="folder", folder=tmp_path / "masks", prompt="table")
    stage = run_mask_stage(withheld(frames), FakePrior(), None, config)
    assert stage.frames[0].instance_labels == {1: "table", 2: "table"}
    assert stage.prompts == {"table": "table"}


# ----------------------------------------------------------------------------- prompt auto
class ScoringMapper:
    """A mapper whose fits leave a per-category loss; the prior's energy prefers ``liked``."""

    def __init__(self, losses: dict[str, float], liked: str) -> None:
        import torch

        self.losses, self.torch = losses, torch
        outer = self

        class Prior:
            categories = list(losses)

            def encode_prompt(self, prompt):
                return prompt

            def energy(self, z, cond, **kwargs):
                assert kwargs["seed"] == 0 and z == cond  # the same noise for every candidate
                return torch.tensor(0.0 if cond == liked else 1.0)

        self.prior = Prior()
        outer.fitted = []

    def prepare(self, observations):
        return type("Batch", (), {"points_world": np.zeros((4, 3))})()

    def initialise(self, batch, prompt):
        return SimpleNamespace(z=prompt, category=prompt)

    def refine(self, state, batch, prompt, iterations, optimise_pose, mode):
        self.fitted.append((state.category, iterations, mode))
        return state, [1.0]

    def observation_losses(self, state, batch, points, generator):
        return {"total": self.torch.tensor(self.losses[state.category])}

    def total_loss(self, terms):
        return terms["total"]


def test_prompt_auto_picks_the_lowest_posterior_score():
    mapper = ScoringMapper({"chair": 0.5, "table": 0.9, "sofa": 0.6}, liked="table")
    best, scores = choose_category(mapper, [object()], CategoriseConfig(iterations=7,
                                                                        energy_weight=1.0))
    assert [s.category for s in scores] == ["chair", "table", "sofa"]
    assert best == "table"  # 0.9 + 0 beats 0.5 + 1 and 0.6 + 1
    assert {(c, i, m) for c, i, m in mapper.fitted} == {(c, 7, "joint") for c in mapper.losses}
    best, _ = choose_category(mapper, [object()], CategoriseConfig(energy_weight=0.1))
    assert best == "chair"  # with a weak prior term the observation loss decides
    assert isinstance(scores[0], CandidateScore) and scores[0].score == pytest.approx(1.5)



def test_size_nll_counts_only_the_seen_axes_and_the_spread():
    from gom_graph.masks.categorise import size_nll
    from gom_graph.prior.sizes import SizeDistribution

    sizes = SizeDistribution((1.0, 0.5, 0.4), tuple(np.log([1.0, 0.5, 0.4])), (0.1, 0.1, 0.1))
    assert size_nll(None, np.ones(3), [False] * 3) == 0.0
    at_mean = size_nll(sizes, np.array([1.0, 0.5, 0.4]), [False] * 3)
    assert at_mean == pytest.approx(np.log(0.1))
    # a wrong depth that the views did not see does not count; a wrong height does
    assert size_nll(sizes, np.array([3.0, 0.5, 0.4]), [True, False, False]) == pytest.approx(at_mean)
    assert size_nll(sizes, np.array([1.0, 0.5, 1.2]), [True, False, False]) > at_mean + 10
    wide = SizeDistribution((1.0, 0.5, 0.4), tuple(np.log([1.0, 0.5, 0.4])), (0.5, 0.5, 0.5))
    assert size_nll(wide, np.array([1.0, 0.5, 0.4]), [False] * 3) > at_mean  # broader, less likely


def test_size_lower_bound_charges_boxes_larger_than_the_category_only():
    from gom_graph.masks.categorise import SIZE_TERMS, size_lower_bound_nll
    from gom_graph.prior.sizes import SizeDistribution

    sizes = SizeDistribution((0.25, 0.25, 0.45), tuple(np.log([0.25, 0.25, 0.45])), (0.1, 0.1, 0.1))
    seen = [False] * 3
    assert size_lower_bound_nll(None, np.ones(3), seen) == 0.0
    at_mean = size_lower_bound_nll(sizes, np.array([0.25, 0.25, 0.45]), seen)
    assert at_mean == pytest.approx(np.log(2.0))  # half the category is at least this large
    small = size_lower_bound_nll(sizes, np.array([0.05, 0.05, 0.1]), seen)
    large = size_lower_bound_nll(sizes, np.array([1.0, 1.0, 1.0]), seen)
    assert small < 1e-3 < at_mean < large  # an occluded glimpse costs nothing, a bed-sized box does
    assert set(SIZE_TERMS) == {"two-sided", "lower-bound"}
    with pytest.raises(InputError, match="size_term"):
        CategoriseConfig(size_term="both")

def test_prompt_auto_size_vote_picks_the_category_of_the_seen_size():
    from gom_graph.prior.sizes import SizeDistribution
    from gom_graph.types import ObjectPose

    mapper = ScoringMapper({"chair": 0.5, "table": 0.5}, liked="none")
    sizes = {"chair": SizeDistribution((0.25, 0.25, 0.45), tuple(np.log([0.25, 0.25, 0.45])),
                                       (0.1, 0.1, 0.1)),
             "table": SizeDistribution((0.5, 0.8, 0.37), tuple(np.log([0.5, 0.8, 0.37])),
                                       (0.1, 0.1, 0.1))}
    mapper.prior.size_distribution = lambda prompt: sizes[prompt]
    mapper.config = SimpleNamespace(icp=PoseInitConfig())
    table_pose = ObjectPose(np.eye(3), np.array([0.0, 0.0, 0.37]), np.array([0.5, 0.8, 0.37]))
    mapper.initialise = lambda batch, prompt: SimpleNamespace(z=prompt, category=prompt,
                                                              pose=lambda: table_pose)
    mapper.prepare = lambda observations: SimpleNamespace(
        points_world=np.zeros((4, 3)), camera_centres=np.array([[3.0, 0.5, 1.5], [3.0, -0.5, 1.5]]))
    best, scores = choose_category(mapper, [object()], CategoriseConfig(size_weight=0.0))
    assert all(s.size_nll != 0 for s in scores) and best == "chair"  # a tie: the first
    config = CategoriseConfig(size_weight=0.1)
    best, scores = choose_category(mapper, [object()], config)
    assert best == "table"
    by = {s.category: s for s in scores}
    assert by["chair"].score == pytest.approx(by["chair"].observation_loss
                                              + config.energy_weight * by["chair"].energy
                                              + 0.1 * by["chair"].size_nll)

# ----------------------------------------------------------------------------- CLI
def test_a_map_without_objects_says_why_and_exits_2(tmp_path, monkeypatch):
    frames = [make_frame(i, {}) for i in range(3)]  # no masks; a flat wall for geometric
    monkeypatch.setattr(pipeline, "default_components", lambda: fake_components(frames))
    runner = CliRunner()
    result = runner.invoke(cli.app, ["map", str(tmp_path), "-o", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    last = [line for line in result.stderr.splitlines() if line.strip()][-1]
    assert last.startswith("error: no object was mapped") and "geometric masks have 0" in last
    result = runner.invoke(cli.app, ["map", str(tmp_path), "-o", str(tmp_path / "out2"),
                                     "--allow-empty"])
    assert result.exit_code == 0, result.output


def test_cli_mask_options_become_config_overrides(tmp_path):
    assert cli.mask_overrides("geometric", None) == ["masks.source=geometric"]
    assert cli.mask_overrides(str(tmp_path), "a chair") == [
        "masks.source=folder", f'masks.folder="{tmp_path}"', 'masks.prompt="a chair"']
    with pytest.raises(InputError, match="neither a source"):
        cli.mask_overrides(str(tmp_path / "missing"), None)


# ----------------------------------------------------------------------------- real data
def test_geometric_masks_find_the_tum_cabinet(shared_data):
    from gom_graph.data.tum import TUMSequence

    path = shared_data / "tum_fr3_cabinet"
    if not path.is_dir():
        pytest.skip(f"the TUM cabinet subset is not at {path}")
    sequence = TUMSequence(path)
    frames = [sequence[i] for i in range(0, 10, 3)]  # one side of the loop
    masked = MASK_SOURCES.get("geometric")(frames, MaskConfig())
    largest = max({i for f in masked for i in f.instance_labels},
                  key=lambda i: sum(int((f.instance_mask == i).sum()) for f in masked))
    assert all(largest in f.instance_labels for f in masked)
    points = np.concatenate([geometric.frame_points(f, 4.0)[0][(f.instance_mask.ravel()[
        geometric.frame_points(f, 4.0)[1]] == largest)] for f in masked])
    extents = np.percentile(points, 98, 0) - np.percentile(points, 2, 0)
    assert 0.3 < extents[2] < 1.5 and extents[:2].max() < 2.0  # cabinet-sized, not the room


def test_the_masks_section_is_built_from_the_registry():
    """Mask sources are registered in MASK_SOURCES; a source with a config type (geometric) gets
    its own sub-section of ``masks``, and the CLI's ``--masks NAME`` knows every source."""
    import dataclasses

    assert set(MASK_SOURCES.names()) == {"auto", "dataset", "folder", "geometric"}
    assert MASK_SOURCES.configs() == {"geometric": GeometricMaskConfig}
    fields = [f.name for f in dataclasses.fields(MaskConfig)]
    assert fields == ["source", "folder", "prompt", "geometric", "categorise"]
    assert MaskConfig(geometric=GeometricMaskConfig(voxel_size=0.05)).geometric.voxel_size == 0.05
    assert cli.mask_source_names() == ["auto", "dataset", "geometric"]
    assert cli.mask_overrides("geometric", None) == ["masks.source=geometric"]

"""Synthetic benchmark: scenes, trajectories, rendering, noise, the sequence format, generation."""

import hashlib
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from gom_graph.data.generate import generate_dataset, scene_seeds, synthetic_intrinsics
from gom_graph.data.procedural import TEST_SEED_OFFSET
from gom_graph.data.render import (DepthNoiseConfig, SceneRenderer, add_depth_noise,
                                   depth_noise_sigma)
from gom_graph.data.scene import _footprint, footprints_overlap, make_scene
from gom_graph.data.synthetic import SyntheticSequence, write_sequence
from gom_graph.data.trajectory import look_at, make_trajectory
from gom_graph.errors import InputError
from gom_graph.geometry import backproject, transform_points
from gom_graph.registry import DATASETS
from gom_graph.types import CameraIntrinsics, GroundTruthObject, ObjectPose, RGBDFrame

SMALL = dict(n_frames=3, width=64, height=48)


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return generate_dataset(tmp_path_factory.mktemp("synthetic") / "a", 1, "test", 0, **SMALL)


# ----------------------------------------------------------------------------- scenes
def test_scenes_place_objects_on_the_floor_without_overlap() -> None:
    counts = set()
    for seed in (0, 1, 2, TEST_SEED_OFFSET + 3):
        scene = make_scene(seed)
        assert 3 <= len(scene.objects) <= 8
        assert [o.object_id for o in scene.objects] == list(range(1, len(scene.objects) + 1))
        footprints = [_footprint(o.pose) for o in scene.objects]
        for i in range(len(footprints)):
            for j in range(i + 1, len(footprints)):
                assert not footprints_overlap(footprints[i], footprints[j])
        for obj in scene.objects:
            assert abs(obj.mesh_world.bounds[0, 2]) < 1e-9, "objects stand on the floor"
            np.testing.assert_allclose(obj.pose.R_world_obj[2], [0, 0, 1], atol=1e-12)  # yaw only
            np.testing.assert_allclose(obj.pose.scale, scene.shapes[obj.object_id].half_extents_m)
            corners = obj.pose.box_corners()
            np.testing.assert_allclose(obj.mesh_world.bounds[1, 2], corners[:, 2].max(), atol=1e-9)
            assert np.all(np.abs(corners[:, :2]) < scene.room_half_size_m), "objects inside the room"
        counts.add(len(scene.objects))
    assert len(counts) > 1


def test_split_isolation_of_scene_shapes() -> None:
    train = make_scene(5)
    test = make_scene(TEST_SEED_OFFSET + 5)
    assert all(s.seed < TEST_SEED_OFFSET for s in train.shapes.values())
    assert all(s.seed >= TEST_SEED_OFFSET for s in test.shapes.values())
    assert all(s >= TEST_SEED_OFFSET for s in scene_seeds("test", 20, 3))
    assert all(s < TEST_SEED_OFFSET for s in scene_seeds("train", 20, 3))


def test_footprint_overlap_test() -> None:
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    assert footprints_overlap(square, square + [1.5, 0.0])
    assert not footprints_overlap(square, square + [2.1, 0.0])
    assert footprints_overlap(square, square + [2.1, 0.0], margin=0.1)
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    diamond = square @ np.array([[c, -s], [s, c]]).T
    assert not footprints_overlap(square, diamond + [2.3, 2.3])  # corners close, sides apart


# ----------------------------------------------------------------------------- trajectories
def test_look_at_points_the_optical_axis_at_the_target() -> None:
    eye, target = np.array([3.0, 1.0, 1.5]), np.array([0.0, 0.0, 0.5])
    T = look_at(eye, target)
    target_cam = transform_points(np.linalg.inv(T), target[None])[0]
    np.testing.assert_allclose(target_cam[:2], 0.0, atol=1e-12)
    assert target_cam[2] > 0
    assert T[:3, 1] @ np.array([0.0, 0.0, 1.0]) < 0, "image y points down in the world"


@pytest.mark.parametrize("kind,max_span", [("one-sided", 115.0), ("orbit", 360.0)])
def test_trajectories_circle_the_scene_at_head_height(kind: str, max_span: float) -> None:
    rng = np.random.default_rng(0)
    poses = make_trajectory(kind, 24, np.array([0.0, 0.0, 0.5]), 2.0, rng)
    assert poses.shape == (24, 4, 4)
    eyes = poses[:, :3, 3]
    assert np.all((eyes[:, 2] > 1.1) & (eyes[:, 2] < 1.7))
    assert np.all(np.linalg.norm(eyes[:, :2], axis=1) > 2.5)
    azimuth = np.unwrap(np.arctan2(eyes[:, 1], eyes[:, 0]))
    span = np.rad2deg(azimuth.max() - azimuth.min())
    assert span <= max_span and (span > 300 if kind == "orbit" else span > 45)
    with pytest.raises(InputError, match="unknown trajectory"):
        make_trajectory("spiral", 3, np.zeros(3), 1.0, rng)


# ----------------------------------------------------------------------------- rendering
def _box_scene(distance: float) -> tuple[SceneRenderer, np.ndarray, CameraIntrinsics]:
    """A wall facing the camera at ``distance`` and a box (id 7) in front of it, off to the right."""
    wall = trimesh.creation.box(extents=(0.1, 20.0, 20.0))
    wall.apply_translation((distance + 0.05, 0.0, 0.0))
    wall.visual.face_colors = [200, 200, 200, 255]
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation((distance - 0.5, -0.3, 0.0))  # world -y is image right here
    box.visual.face_colors = [255, 0, 0, 255]
    T_world_cam = look_at(np.zeros(3), np.array([1.0, 0.0, 0.0]))
    intr = CameraIntrinsics(60.0, 60.0, 32.0, 24.0, 64, 48)
    return SceneRenderer([(wall, 0), (box, 7)]), T_world_cam, intr


def test_render_gives_z_depth_masks_and_image_orientation() -> None:
    renderer, T_world_cam, intr = _box_scene(2.0)
    view = renderer.render(T_world_cam, intr)
    wall = view.instance_mask == 0
    np.testing.assert_allclose(view.depth[wall], 2.0, atol=1e-5)  # z-depth, not ray length
    ys, xs = np.nonzero(view.instance_mask == 7)
    assert len(xs) > 20 and xs.mean() > 32 and abs(ys.mean() - 24) < 2, "box is right of centre"
    box_depth = view.depth[view.instance_mask == 7]
    assert np.median(box_depth) == pytest.approx(1.4, abs=1e-5)  # the front face
    assert np.all((box_depth > 1.4 - 1e-5) & (box_depth < 1.6 + 1e-5))  # and one side face
    assert np.all(view.colour[ys, xs, 0] > 2 * view.colour[ys, xs, 1].astype(int))
    # Back-projected box pixels land on the box's surface.
    points = transform_points(T_world_cam, backproject(view.depth, intr, view.instance_mask == 7))
    centre, half = np.array([1.5, -0.3, 0.0]), 0.1
    distance = np.abs(points - centre).max(axis=1)
    np.testing.assert_allclose(distance, half, atol=1e-5)


def test_kinect_noise_statistics() -> None:
    renderer, T_world_cam, intr = _box_scene(2.0)
    view = renderer.render(T_world_cam, intr)
    config = DepthNoiseConfig(dropout_prob=0.05)
    samples = np.stack([add_depth_noise(view, np.random.default_rng(i), config) for i in range(30)])
    wall = (view.instance_mask == 0)[None] & (samples > 0)
    expected = depth_noise_sigma(np.array(2.0), config)
    assert abs(samples[wall].std() - expected) / expected < 0.15
    assert np.allclose(samples * 1000, np.round(samples * 1000), atol=1e-3), "1 mm quantisation"
    holes = (samples == 0)[:, view.instance_mask == 0]
    assert 0.03 < holes.mean() < 0.08, "dropout rate"
    edges = np.zeros_like(view.depth, bool)
    mask = view.instance_mask == 7
    interior = mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    edges[1:-1, 1:-1] = mask[1:-1, 1:-1] & ~interior
    assert (samples[:, edges] == 0).mean() > 0.5, "holes along depth edges"
    same = add_depth_noise(view, np.random.default_rng(3), config)
    np.testing.assert_array_equal(same, samples[3])


# ----------------------------------------------------------------------------- format
def _frame(index: int, rng: np.random.Generator, intr: CameraIntrinsics) -> RGBDFrame:
    depth = rng.uniform(0.5, 6.0, size=(intr.height, intr.width)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0
    T = look_at(np.array([3.0, index * 0.1, 1.4]), np.array([0.0, 0.0, 0.5]))
    return RGBDFrame(index, index / 30.0, rng.integers(0, 256, (intr.height, intr.width, 3), dtype=np.uint8),
                     depth, intr, T, rng.integers(0, 3, (intr.height, intr.width)).astype(np.int32))


def _objects() -> list[GroundTruthObject]:
    pose = ObjectPose(np.eye(3), np.array([0.0, 0.0, 0.4]), np.array([0.3, 0.2, 0.4]))
    mesh = trimesh.creation.box(extents=(0.6, 0.4, 0.8))
    mesh.apply_translation((0.0, 0.0, 0.4))
    return [GroundTruthObject(1, "chair", pose, mesh), GroundTruthObject(2, "table", pose, mesh.copy())]


def test_write_read_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    intr = CameraIntrinsics(50.0, 50.0, 16.0, 12.0, 32, 24)
    frames = [_frame(i, rng, intr) for i in range(3)]
    root = write_sequence(tmp_path / "seq", intr, iter(frames), _objects(), {"note": "x"})
    sequence = DATASETS.create("synthetic", root)
    assert isinstance(sequence, SyntheticSequence) and len(sequence) == 3
    assert sequence.intrinsics == intr
    for original, loaded in zip(frames, sequence):
        np.testing.assert_array_equal(loaded.colour, original.colour)
        np.testing.assert_array_equal(loaded.instance_mask, original.instance_mask)
        assert np.all((loaded.depth == 0) == (original.depth == 0))
        assert np.abs(loaded.depth - original.depth).max() <= 0.0005 + 1e-6
        np.testing.assert_allclose(loaded.T_world_cam, original.T_world_cam, atol=1e-8)
        assert loaded.timestamp == pytest.approx(original.timestamp, abs=1e-6)
        assert loaded.instance_labels == {1: "chair", 2: "table"}
    objects = sequence.ground_truth()
    assert [o.category for o in objects] == ["chair", "table"]
    np.testing.assert_allclose(objects[0].pose.scale, [0.3, 0.2, 0.4])
    np.testing.assert_allclose(objects[0].mesh_world.bounds, [[-0.3, -0.2, 0.0], [0.3, 0.2, 0.8]])
    entries = sequence.object_entries()
    np.testing.assert_allclose(entries[1]["box_corners_world"], _objects()[1].pose.box_corners())


def test_failed_write_leaves_no_partial_sequence(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    intr = CameraIntrinsics(50.0, 50.0, 16.0, 12.0, 32, 24)

    def frames():
        yield _frame(0, rng, intr)
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError):
        write_sequence(tmp_path / "seq", intr, frames(), _objects())
    assert list(tmp_path.iterdir()) == []


def test_generation_is_deterministic_and_reads_back(dataset: list[Path], tmp_path: Path) -> None:
    again = generate_dataset(tmp_path / "b", 1, "test", 0, **SMALL)
    assert _tree_digest(dataset[0]) == _tree_digest(again[0])
    other = generate_dataset(tmp_path / "c", 1, "test", 1, **SMALL)
    assert _tree_digest(dataset[0]) != _tree_digest(other[0])
    sequence = SyntheticSequence(dataset[0])
    meta = json.loads((dataset[0] / "meta.json").read_text())
    assert meta["generator"]["split"] == "test" and meta["generator"]["scene_seed"] >= TEST_SEED_OFFSET
    assert len(sequence) == 3 and sequence.intrinsics == synthetic_intrinsics(64, 48)
    frame = sequence[2]
    assert frame.valid_depth.mean() > 0.5 and frame.instance_labels
    # Ground-truth meshes agree with the rendered depth: back-projected object pixels lie near
    # their object's mesh (sensor noise only).
    objects = {o.object_id: o for o in sequence.ground_truth()}
    object_id = max(frame.instance_labels, key=lambda i: (frame.instance_mask == i).sum())
    points = transform_points(frame.T_world_cam, backproject(frame.depth, frame.intrinsics,
                                                             frame.instance_mask == object_id))
    mesh = objects[object_id].mesh_world
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    distance = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    assert np.median(distance) < 0.03


def test_generation_rejects_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown split"):
        generate_dataset(tmp_path, 1, "validation", 0, **SMALL)
    with pytest.raises(InputError, match="unknown trajectory"):
        generate_dataset(tmp_path, 1, "test", 0, trajectory="spiral")
    with pytest.raises(InputError):
        generate_dataset(tmp_path, 1, "test", 0, n_frames=0)


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_missing_and_corrupt_files_raise_input_error(dataset: list[Path], tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        SyntheticSequence(tmp_path / "nowhere")
    broken = _copy(dataset[0], tmp_path / "missing_depth")
    (broken / "depth" / "000001.png").unlink()
    sequence = SyntheticSequence(broken)
    sequence[0]  # other frames still load
    with pytest.raises(InputError, match="missing image"):
        sequence[1]
    corrupt = _copy(dataset[0], tmp_path / "corrupt")
    (corrupt / "colour" / "000000.png").write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    with pytest.raises(InputError, match="corrupt"):
        SyntheticSequence(corrupt)[0]
    no_meta = _copy(dataset[0], tmp_path / "no_meta")
    (no_meta / "meta.json").unlink()
    with pytest.raises(InputError, match="missing file"):
        SyntheticSequence(no_meta)
    bad_poses = _copy(dataset[0], tmp_path / "bad_poses")
    lines = (bad_poses / "poses.txt").read_text().splitlines()
    (bad_poses / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(InputError, match="poses.txt has 2 frames"):
        SyntheticSequence(bad_poses)
    bad_json = _copy(dataset[0], tmp_path / "bad_json")
    (bad_json / "intrinsics.json").write_text("{not json")
    with pytest.raises(InputError, match="corrupt JSON"):
        SyntheticSequence(bad_json)
    bad_intrinsics = _copy(dataset[0], tmp_path / "bad_intrinsics")
    (bad_intrinsics / "intrinsics.json").write_text('{"fx": "wide", "fy": 1, "cx": 1, "cy": 1}')
    with pytest.raises(InputError, match="intrinsics"):
        SyntheticSequence(bad_intrinsics)
    bad_labels = _copy(dataset[0], tmp_path / "bad_labels")
    (bad_labels / "labels.json").write_text('{"one": "chair"}')
    with pytest.raises(InputError, match="integer instance ids"):
        SyntheticSequence(bad_labels)
    no_mesh = _copy(dataset[0], tmp_path / "no_mesh")
    (no_mesh / "gt" / "meshes" / "object_001.ply").unlink()
    with pytest.raises(InputError, match="missing ground-truth mesh"):
        SyntheticSequence(no_mesh).ground_truth()

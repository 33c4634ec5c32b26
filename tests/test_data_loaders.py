"""TUM and ScanNet loaders: round trips through tiny fake folders, error cases, real data."""

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from gom_graph.data.scannet import ScanNetScene
from gom_graph.data.tum import TUMSequence
from gom_graph.errors import InputError
from gom_graph.registry import DATASETS

W, H = 32, 24


def _colour(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8)


def _depth_m(seed: int) -> np.ndarray:
    depth = np.random.default_rng(seed).uniform(0.5, 3.0, (H, W))
    depth[0, :5] = 0.0
    return depth


def _save_depth(path: Path, depth_m: np.ndarray, scale: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.round(depth_m * scale).astype(np.uint16)).save(path)


def _save_rgb(path: Path, colour: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(colour).save(path)


def _pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1 * i, 0.2, -0.05 * i]).as_matrix()
    T[:3, 3] = [0.1 * i, -0.2, 1.0 + 0.01 * i]
    return T


def _tum_line(stamp: float, T: np.ndarray) -> str:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return f"{stamp:.4f} " + " ".join(f"{v:.7f}" for v in (*T[:3, 3], *q))


def _camera_json(path: Path, depth_scale: float = 5000.0) -> None:
    path.write_text(json.dumps({"width": W, "height": H, "fx": 30.0, "fy": 31.0, "cx": 16.0,
                                "cy": 12.0, "depth_scale": depth_scale}))


def make_tum_benchmark(root: Path, n: int = 4) -> None:
    rgb, depth, gt = ["# colour"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"]
    for i in range(n):
        t = 100.0 + i * 0.5
        _save_rgb(root / "rgb" / f"{t:.6f}.png", _colour(i))
        _save_depth(root / "depth" / f"{t + 0.01:.6f}.png", _depth_m(i), 5000.0)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t + 0.01:.6f} depth/{t + 0.01:.6f}.png")
        gt.append(_tum_line(t - 0.005, _pose(i)))
    rgb.append(f"{200.0:.6f} rgb/{100.0:.6f}.png")  # no depth near t = 200: skipped
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (root / name).write_text("\n".join(lines) + "\n")
    _camera_json(root / "camera.json")


def make_tum_numbered(root: Path, n: int = 3, depth_scale: float = 5000.0) -> None:
    for i in range(n):
        _save_rgb(root / "rgb" / f"{i:04d}.jpg", _colour(i))
        _save_depth(root / "depth" / f"{i:04d}.png", _depth_m(i), depth_scale)
    (root / "groundtruth.txt").write_text(
        "\n".join(_tum_line(10.0 + i, _pose(i)) for i in range(n)) + "\n")
    _camera_json(root / "camera.json")


def test_tum_benchmark_layout_round_trip(tmp_path):
    make_tum_benchmark(tmp_path)
    seq = DATASETS.create("tum", tmp_path)
    assert len(seq) == 4
    for i, frame in enumerate(seq):
        np.testing.assert_array_equal(frame.colour, _colour(i))
        np.testing.assert_allclose(frame.depth, _depth_m(i), atol=1e-4)
        assert frame.depth[0, 0] == 0 and not frame.valid_depth[0, 0]
        np.testing.assert_allclose(frame.T_world_cam, _pose(i), atol=1e-6)
        assert frame.timestamp == pytest.approx(100.0 + 0.5 * i)
        assert frame.instance_mask is None
    assert seq.intrinsics.fx == 30.0


def test_tum_association_respects_max_time_diff(tmp_path):
    make_tum_benchmark(tmp_path)  # depth 10 ms after colour, pose 5 ms before
    with pytest.raises(InputError, match="no frames"):
        TUMSequence(tmp_path, max_time_diff=0.001)
    assert len(TUMSequence(tmp_path, max_time_diff=0.012)) == 4
    gt = tmp_path / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    gt.write_text("\n".join(lines[:1] + lines[2:]) + "\n")  # frame 0 has no pose nearby
    poses = TUMSequence(tmp_path).poses()
    assert poses[0] is None and all(p is not None for p in poses[1:])


def test_tum_numbered_layout_round_trip(tmp_path):
    make_tum_numbered(tmp_path)
    seq = TUMSequence(tmp_path)
    assert len(seq) == 3
    frame = seq[2]
    assert frame.colour.shape == (H, W, 3)  # JPEG: lossy, compare loosely
    assert np.abs(frame.colour.astype(int) - _colour(2)).mean() < 60
    np.testing.assert_allclose(frame.depth, _depth_m(2), atol=1e-4)
    np.testing.assert_allclose(frame.T_world_cam, _pose(2), atol=1e-6)
    assert frame.timestamp == 12.0


def test_tum_missing_files_name_the_path(tmp_path):
    make_tum_numbered(tmp_path)
    missing = tmp_path / "depth" / "0001.png"
    missing.unlink()
    with pytest.raises(InputError, match=str(missing)):
        TUMSequence(tmp_path)
    bench = tmp_path / "bench"
    make_tum_benchmark(bench)
    first_depth = bench / (bench / "depth.txt").read_text().splitlines()[1].split()[1]
    first_depth.unlink()
    seq = TUMSequence(bench)
    with pytest.raises(InputError, match=str(first_depth)):
        seq[0]
    (bench / "rgb.txt").unlink()
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="not a TUM sequence"):
        TUMSequence(tmp_path / "empty")


def test_tum_corrupt_image_and_wrong_depth_scale(tmp_path):
    make_tum_numbered(tmp_path, depth_scale=1000.0)  # stored in mm, read as 1/5000 m
    seq = TUMSequence(tmp_path, depth_scale=1.0)
    with pytest.raises(InputError, match="depth scale"):
        seq[0]
    (tmp_path / "rgb" / "0000.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="corrupt"):
        TUMSequence(tmp_path, depth_scale=1000.0)[0]
    assert TUMSequence(tmp_path, depth_scale=1000.0)[1].depth.max() < 3.01


def test_tum_bad_groundtruth_count(tmp_path):
    make_tum_numbered(tmp_path)
    gt = tmp_path / "groundtruth.txt"
    gt.write_text("\n".join(gt.read_text().splitlines()[:2]) + "\n")
    with pytest.raises(InputError, match="2 poses for 3 images"):
        TUMSequence(tmp_path)


# ----------------------------------------------------------------------------- ScanNet
def make_scannet(root: Path, n: int = 3) -> None:
    K = np.array([[30.0, 0, 16.0, 0], [0, 31.0, 12.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    (root / "intrinsic").mkdir(parents=True)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K)
    (root / "pose").mkdir()
    for i in range(n):
        colour_big = np.repeat(np.repeat(_colour(i), 2, 0), 2, 1)  # 2x the depth resolution
        _save_rgb(root / "color" / f"{i * 10}.jpg", colour_big)
        _save_depth(root / "depth" / f"{i * 10}.png", _depth_m(i), 1000.0)
        mask = np.zeros((2 * H, 2 * W), np.uint16)
        mask[:H, :W] = 3
        mask[H:, W:] = 1
        (root / "instance-filt").mkdir(exist_ok=True)
        Image.fromarray(mask.astype(np.uint8)).save(root / "instance-filt" / f"{i * 10}.png")
        np.savetxt(root / "pose" / f"{i * 10}.txt", _pose(i))
    np.savetxt(root / "pose" / "10.txt", np.full((4, 4), -np.inf))  # ScanNet's lost tracking
    (root / "scene0000_00.aggregation.json").write_text(json.dumps({"segGroups": [
        {"id": 0, "objectId": 0, "label": "chair", "segments": []},
        {"id": 2, "objectId": 2, "label": "table", "segments": []}]}))


def test_scannet_round_trip_skips_invalid_pose(tmp_path, caplog):
    make_scannet(tmp_path)
    with caplog.at_level(logging.WARNING):
        scene = DATASETS.create("scannet", tmp_path)
    assert "invalid pose" in caplog.text
    assert scene.frame_ids == [0, 20] and len(scene) == 2
    frame = scene[1]
    assert frame.colour.shape == (H, W, 3) and frame.intrinsics.width == W
    np.testing.assert_allclose(frame.depth, _depth_m(2), atol=6e-4)
    np.testing.assert_allclose(frame.T_world_cam, _pose(2), atol=1e-6)
    assert frame.instance_mask.shape == (H, W)
    assert frame.instance_mask[0, 0] == 3 and frame.instance_mask[-1, -1] == 1
    assert frame.instance_labels == {1: "chair", 3: "table"}
    assert frame.intrinsics.fy == 31.0 and frame.timestamp == pytest.approx(20 / 30)


def test_scannet_missing_files(tmp_path):
    make_scannet(tmp_path)
    intr = tmp_path / "intrinsic" / "intrinsic_depth.txt"
    intr.unlink()
    with pytest.raises(InputError, match=str(intr)):
        ScanNetScene(tmp_path)
    make_scannet(tmp_path / "b")
    depth = tmp_path / "b" / "depth" / "20.png"
    depth.unlink()
    scene = ScanNetScene(tmp_path / "b")
    with pytest.raises(InputError, match=str(depth)):
        scene[1]
    with pytest.raises(InputError, match="lacks the folder"):
        ScanNetScene(tmp_path / "nothing")


def test_scannet_wrong_depth_scale(tmp_path):
    make_scannet(tmp_path)
    with pytest.raises(InputError, match="depth scale"):
        ScanNetScene(tmp_path, depth_scale=10.0)[0]


@pytest.mark.data
def test_real_tum_cabinet_loads(shared_data):
    seq = TUMSequence(shared_data / "tum_fr3_cabinet")
    assert len(seq) == 58
    frame = seq[0]
    assert frame.colour.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
    assert 0.5 < np.median(frame.depth[frame.valid_depth]) < 4.0
    assert frame.valid_depth.mean() > 0.5
    poses = np.array(seq.poses())
    path_length = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    assert 6.0 < path_length < 10.0  # README: about 8 m of camera path


# ----------------------------------------------------------------------------- the Dataset base
def test_loaders_share_the_dataset_base(tmp_path):
    """Every loader is a ``Dataset``: indexing (negative from the end, IndexError past it),
    iteration and one way to get ground truth (``ground_truth()``, empty for TUM)."""
    from gom_graph import plugins  # noqa: F401  (fills DATASETS)
    from gom_graph.data.dataset import Dataset
    from gom_graph.data.synthetic import SyntheticSequence
    from gom_graph.data.scannet import ScanNetScene

    assert {"synthetic", "tum", "scannet"} <= set(DATASETS.names())
    for cls in (SyntheticSequence, TUMSequence, ScanNetScene):
        assert issubclass(cls, Dataset)
    make_tum_benchmark(tmp_path)
    seq = DATASETS.create("tum", tmp_path)
    assert isinstance(seq, Dataset)
    np.testing.assert_array_equal(seq[-1].colour, seq[len(seq) - 1].colour)
    assert seq[-1].index == len(seq) - 1
    with pytest.raises(IndexError, match="frame 4 of a 4-frame sequence"):
        seq[4]
    assert [f.index for f in seq] == list(range(len(seq)))
    assert seq.ground_truth() == []


def test_a_new_loader_needs_only_the_frame_reader():
    """A loader gives ``__len__``, ``read_frame`` and ``poses``; the base does the rest."""
    from gom_graph.data.dataset import Dataset

    class Tiny(Dataset):
        def __len__(self) -> int:
            return 2

        def read_frame(self, index: int):
            return ("frame", index)

        def poses(self):
            return [None, None]

    tiny = Tiny()
    assert list(tiny) == [("frame", 0), ("frame", 1)] and tiny[-2] == ("frame", 0)
    assert tiny.ground_truth() == []
    with pytest.raises(IndexError):
        tiny[2]

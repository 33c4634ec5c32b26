"""TUM RGB-D sequences, read lazily one frame at a time.

Two layouts are recognised (see docs/formats.md):

- the TUM benchmark layout: ``rgb.txt`` and ``depth.txt`` (``timestamp path`` lines),
  ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world). Each colour image is
  paired with the depth image and the pose nearest in time, if within ``max_time_diff``;
- the numbered layout of ``../shared/data/tum_fr3_cabinet``: ``rgb/NNNN.jpg``,
  ``depth/NNNN.png``, ``camera.json`` (intrinsics and ``depth_scale``) and a ``groundtruth.txt``
  with one line per frame, in frame order.

Depth PNGs hold ``metres * 5000``. TUM has no instance masks: ``instance_mask`` is None.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gom_graph.data.image_io import (check_depth_scale, check_depth_scale_value, read_colour,
                                     read_depth_png, read_text_rows)
from gom_graph.errors import InputError
from gom_graph.geometry import make_T
from gom_graph.data.dataset import Dataset
from gom_graph.registry import DATASETS
from gom_graph.types import CameraIntrinsics, RGBDFrame

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 5000.0
"""Raw depth units per metre in TUM depth PNGs."""

TUM_INTRINSICS = {
    "freiburg1": CameraIntrinsics(517.3, 516.5, 318.6, 255.3, 640, 480),
    "freiburg2": CameraIntrinsics(520.9, 521.0, 325.1, 249.7, 640, 480),
    "freiburg3": CameraIntrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}
"""Published per-camera intrinsics, chosen by the sequence folder name (freiburg3 otherwise)."""


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame's files are, found when the sequence is indexed."""

    timestamp: float
    colour_path: Path
    depth_path: Path
    T_world_cam: np.ndarray | None


QUATERNION_NORM_TOL = 0.01
"""Quaternions whose norm is within 1% of 1 are normalised (rounding in text files); farther
off they are refused: the file was not written as unit quaternions."""


def unit_quaternion(q: np.ndarray, what: str) -> np.ndarray:
    """``q`` (x y z w) normalised; InputError when its norm is more than 1% away from 1."""
    norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) <= QUATERNION_NORM_TOL:
        raise InputError(f"{what}: the quaternion has norm {norm:.4g}, not 1 (tolerance "
                         f"{QUATERNION_NORM_TOL:.0%}); write unit quaternions qx qy qz qw")
    return np.asarray(q, dtype=np.float64) / norm


def tum_pose_to_matrix(fields: list[str]) -> np.ndarray:
    """4 x 4 camera-to-world from ``tx ty tz qx qy qz qw`` strings."""
    values = np.array([float(f) for f in fields[:7]])
    if not np.all(np.isfinite(values)) or np.linalg.norm(values[3:]) < 1e-6:
        raise InputError(f"invalid TUM pose {' '.join(fields[:7])}")
    q = unit_quaternion(values[3:], f"TUM pose {' '.join(fields[:7])}")
    return make_T(Rotation.from_quat(q).as_matrix(), values[:3])


def _float(text: str, path: Path) -> float:
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{path}: '{text}' is not a number") from None


def read_timed_paths(path: Path) -> tuple[np.ndarray, list[Path]]:
    """Timestamps and resolved file paths of an ``rgb.txt`` / ``depth.txt`` list."""
    rows = read_text_rows(path, min_columns=2)
    stamps = np.array([_float(r[0], path) for r in rows])
    return stamps, [path.parent / r[1] for r in rows]


def read_trajectory(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Timestamps and 4 x 4 camera-to-world poses of a TUM ``groundtruth.txt``."""
    rows = read_text_rows(path, min_columns=8)
    try:
        poses = [tum_pose_to_matrix(r[1:8]) for r in rows]
    except (InputError, ValueError) as err:
        raise InputError(f"{path}: {err}") from None
    return np.array([_float(r[0], path) for r in rows]), poses


def nearest_within(stamps: np.ndarray, query: float, max_diff: float) -> int | None:
    """Index of the timestamp nearest to ``query`` if it is within ``max_diff`` seconds."""
    if len(stamps) == 0:
        return None
    i = int(np.argmin(np.abs(stamps - query)))
    return i if abs(stamps[i] - query) <= max_diff else None


def index_benchmark_layout(root: Path, max_time_diff: float) -> list[FrameRecord]:
    """Associate colour, depth and ground truth of the TUM benchmark layout by timestamp."""
    rgb_stamps, rgb_paths = read_timed_paths(root / "rgb.txt")
    depth_stamps, depth_paths = read_timed_paths(root / "depth.txt")
    gt_path = root / "groundtruth.txt"
    gt_stamps, gt_poses = read_trajectory(gt_path) if gt_path.is_file() else (np.zeros(0), [])
    records = []
    for stamp, colour_path in zip(rgb_stamps, rgb_paths):
        j = nearest_within(depth_stamps, stamp, max_time_diff)
        if j is None:
            continue
        k = nearest_within(gt_stamps, stamp, max_time_diff)
        records.append(FrameRecord(float(stamp), colour_path, depth_paths[j],
                                   None if k is None else gt_poses[k]))
    skipped = len(rgb_paths) - len(records)
    if skipped:
        log.warning("%s: %d colour images have no depth within %.3f s; skipped",
                    root, skipped, max_time_diff)
    return records


def index_numbered_layout(root: Path) -> list[FrameRecord]:
    """Frames ``rgb/NNNN.*`` + ``depth/NNNN.png``, poses one line per frame in order."""
    colour_paths = sorted(p for p in (root / "rgb").iterdir() if p.suffix in {".jpg", ".png"})
    gt_path = root / "groundtruth.txt"
    stamps, poses = read_trajectory(gt_path) if gt_path.is_file() else (None, None)
    if poses is not None and len(poses) != len(colour_paths):
        raise InputError(f"{gt_path} has {len(poses)} poses for {len(colour_paths)} images")
    records = []
    for i, colour_path in enumerate(colour_paths):
        depth_path = root / "depth" / f"{colour_path.stem}.png"
        if not depth_path.is_file():
            raise InputError(f"missing depth image {depth_path} for {colour_path}")
        stamp = float(stamps[i]) if stamps is not None else float(i)
        records.append(FrameRecord(stamp, colour_path, depth_path,
                                   None if poses is None else poses[i]))
    return records


def read_camera_json(path: Path) -> tuple[CameraIntrinsics, float]:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read camera file {path}: {err}") from None
    if not isinstance(data, dict):
        raise InputError(f"camera file {path} must hold an object, got {type(data).__name__}")
    try:
        intrinsics = CameraIntrinsics.from_dict(data)
    except (TypeError, ValueError) as err:
        raise InputError(f"camera file {path}: non-numeric intrinsics ({err})") from None
    return intrinsics, check_depth_scale_value(data.get("depth_scale", TUM_DEPTH_SCALE), str(path))


def default_intrinsics(root: Path) -> CameraIntrinsics:
    camera = next((k for k in TUM_INTRINSICS if k in root.resolve().name), "freiburg3")
    return TUM_INTRINSICS[camera]


class TUMSequence(Dataset):
    """A TUM RGB-D sequence; frames are read from disk only when asked for.

    Args:
        root: the sequence folder.
        intrinsics: overrides ``camera.json`` and the published per-camera defaults.
        depth_scale: raw depth units per metre; overrides ``camera.json`` (default 5000).
        max_time_diff: largest colour-depth / colour-pose time gap accepted, seconds.
        check_depth: raise InputError when a frame's median depth is implausible.
    """

    def __init__(self, root: str | Path, intrinsics: CameraIntrinsics | None = None,
                 depth_scale: float | None = None, max_time_diff: float = 0.02,
                 check_depth: bool = True) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"TUM sequence folder {self.root} does not exist")
        camera_path = self.root / "camera.json"
        file_intr, file_scale = (read_camera_json(camera_path) if camera_path.is_file()
                                 else (default_intrinsics(self.root), TUM_DEPTH_SCALE))
        self.intrinsics = intrinsics or file_intr
        self.depth_scale = (file_scale if depth_scale is None
                            else check_depth_scale_value(depth_scale, "dataset.options"))
        self.check_depth = check_depth
        self.records = self._index(max_time_diff)
        if not self.records:
            raise InputError(f"TUM sequence {self.root} has no frames")

    def _index(self, max_time_diff: float) -> list[FrameRecord]:
        if (self.root / "rgb.txt").is_file():
            return index_benchmark_layout(self.root, max_time_diff)
        if (self.root / "rgb").is_dir():
            return index_numbered_layout(self.root)
        raise InputError(f"{self.root} is not a TUM sequence: no rgb.txt and no rgb/ folder")

    def __len__(self) -> int:
        return len(self.records)

    def read_frame(self, index: int) -> RGBDFrame:
        record = self.records[index]
        size = (self.intrinsics.width, self.intrinsics.height)
        colour = read_colour(record.colour_path)
        if colour.shape[1::-1] != size:
            raise InputError(f"{record.colour_path} is {colour.shape[1]}x{colour.shape[0]}, "
                             f"the intrinsics say {size[0]}x{size[1]}")
        depth = read_depth_png(record.depth_path, self.depth_scale)
        if depth.shape[::-1] != size:
            raise InputError(f"{record.depth_path} is {depth.shape[1]}x{depth.shape[0]}, "
                             f"the intrinsics say {size[0]}x{size[1]}")
        if self.check_depth:
            check_depth_scale(depth, self.depth_scale, record.depth_path)
        return RGBDFrame(index=index, timestamp=record.timestamp, colour=colour, depth=depth,
                         intrinsics=self.intrinsics, T_world_cam=record.T_world_cam)

    def poses(self) -> list[np.ndarray | None]:
        """Ground-truth camera-to-world poses of all frames, without reading any image."""
        return [r.T_world_cam for r in self.records]


@DATASETS.register("tum")
def load_tum(root: str | Path, **kwargs) -> TUMSequence:
    """Registry factory: ``DATASETS.create("tum", root, **TUMSequence kwargs)``."""
    return TUMSequence(root, **kwargs)

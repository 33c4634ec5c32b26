"""ScanNet scenes exported as posed images (the ScanNet ``SensReader`` export), read lazily.

Layout of a scene folder (see docs/formats.md)::

    color/N.jpg               colour, any resolution (1296x968 in ScanNet); resized to depth
    depth/N.png               uint16 depth in millimetres, 0 = missing (640x480)
    pose/N.txt                4x4 camera-to-world; ScanNet marks lost tracking with inf / nan
    intrinsic/intrinsic_depth.txt   4x4 (or 3x3) camera matrix of the depth camera
    instance-filt/N.png       optional instance ids, 0 = none (resized, nearest, to depth)
    *.aggregation.json        optional: segGroups[i] = {objectId, label}; instance id = objectId + 1

Frames whose pose is not a finite rigid transform are skipped with a logged warning.
ScanNet streams at 30 Hz: the frame number divided by 30 is used as the timestamp.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from gom_graph.data.image_io import (check_depth_scale, check_depth_scale_value, read_colour,
                                     read_depth_png, read_label_png)
from gom_graph.errors import InputError
from gom_graph.geometry import check_rigid
from gom_graph.data.dataset import Dataset
from gom_graph.registry import DATASETS
from gom_graph.types import CameraIntrinsics, RGBDFrame

log = logging.getLogger(__name__)

SCANNET_DEPTH_SCALE = 1000.0
"""Raw depth units per metre (millimetres)."""
SCANNET_FPS = 30.0


def read_matrix(path: Path) -> np.ndarray:
    """A whitespace-separated numeric matrix from a text file (inf / nan are kept)."""
    if not path.is_file():
        raise InputError(f"missing file {path}")
    try:
        return np.array([[float(v) for v in line.split()]
                         for line in path.read_text().splitlines() if line.strip()])
    except ValueError as err:
        raise InputError(f"{path} is not a numeric matrix: {err}") from None


def read_intrinsic_matrix(path: Path, width: int, height: int) -> CameraIntrinsics:
    K = read_matrix(path)
    if K.ndim != 2 or K.shape[0] < 3 or K.shape[1] < 3:
        raise InputError(f"{path}: expected a 3x3 or 4x4 camera matrix, got shape {K.shape}")
    return CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)


def read_instance_labels(path: Path) -> dict[int, str]:
    """Instance id -> category from a ScanNet aggregation file (instance id = objectId + 1)."""
    try:
        groups = json.loads(path.read_text())["segGroups"]
        return {int(g["objectId"]) + 1: str(g["label"]) for g in groups}
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise InputError(f"cannot read ScanNet aggregation file {path}: {err}") from None


def find_aggregation_file(root: Path) -> Path | None:
    candidates = sorted(root.glob("*aggregation.json"))
    return candidates[0] if candidates else None


def read_pose(path: Path) -> np.ndarray | None:
    """4x4 camera-to-world, or None when ScanNet marked the pose invalid (inf / nan / not rigid)."""
    T = read_matrix(path)
    try:
        return check_rigid(T, what=str(path))
    except InputError as err:
        log.warning("skipping frame with invalid pose: %s", err)
        return None


class ScanNetScene(Dataset):
    """One exported ScanNet scene; frames are read from disk only when asked for.

    Args:
        root: the scene folder (holding ``color/``, ``depth/``, ``pose/``, ``intrinsic/``).
        label_file: aggregation json; found as ``root/*aggregation.json`` when None.
        stride: keep every ``stride``-th frame (ScanNet records 30 Hz).
        depth_scale: raw depth units per metre (1000 in ScanNet).
        check_depth: raise InputError when a frame's median depth is implausible.
    """

    def __init__(self, root: str | Path, label_file: str | Path | None = None, stride: int = 1,
                 depth_scale: float = SCANNET_DEPTH_SCALE, check_depth: bool = True) -> None:
        self.root = Path(root)
        for sub in ("color", "depth", "pose"):
            if not (self.root / sub).is_dir():
                raise InputError(f"ScanNet scene {self.root} lacks the folder {self.root / sub}")
        if stride < 1:
            raise InputError(f"stride must be >= 1, got {stride}")
        self.depth_scale = check_depth_scale_value(depth_scale, "dataset.options")
        self.check_depth = check_depth
        frame_ids = sorted(int(p.stem) for p in (self.root / "color").glob("*.jpg")
                           if p.stem.isdigit())[::stride]
        if not frame_ids:
            raise InputError(f"ScanNet scene {self.root} has no color/N.jpg images")
        self.intrinsics = self._depth_intrinsics(frame_ids[0])
        self.frame_ids, self._poses = self._valid_frames(frame_ids)
        if not self.frame_ids:
            raise InputError(f"ScanNet scene {self.root}: no frame has a valid pose")
        label_path = Path(label_file) if label_file else find_aggregation_file(self.root)
        self.labels = read_instance_labels(label_path) if label_path else {}
        if label_path is None and (self.root / "instance-filt").is_dir():
            log.warning("%s: instance masks without an aggregation file; no labels", self.root)

    def _depth_intrinsics(self, first_id: int) -> CameraIntrinsics:
        first_depth = read_depth_png(self.root / "depth" / f"{first_id}.png", self.depth_scale)
        height, width = first_depth.shape
        return read_intrinsic_matrix(self.root / "intrinsic" / "intrinsic_depth.txt",
                                     width, height)

    def _valid_frames(self, frame_ids: list[int]) -> tuple[list[int], list[np.ndarray]]:
        kept, poses = [], []
        for frame_id in frame_ids:
            pose = read_pose(self.root / "pose" / f"{frame_id}.txt")
            if pose is not None:
                kept.append(frame_id)
                poses.append(pose)
        return kept, poses

    def __len__(self) -> int:
        return len(self.frame_ids)

    def read_frame(self, index: int) -> RGBDFrame:
        frame_id = self.frame_ids[index]
        size = (self.intrinsics.width, self.intrinsics.height)
        depth_path = self.root / "depth" / f"{frame_id}.png"
        depth = read_depth_png(depth_path, self.depth_scale)
        if depth.shape[::-1] != size:
            raise InputError(f"{depth_path} is {depth.shape[1]}x{depth.shape[0]}, "
                             f"expected {size[0]}x{size[1]}")
        if self.check_depth:
            check_depth_scale(depth, self.depth_scale, depth_path)
        colour = read_colour(self.root / "color" / f"{frame_id}.jpg", size=size)
        mask, labels = self._instances(frame_id, size)
        return RGBDFrame(index=index, timestamp=frame_id / SCANNET_FPS, colour=colour,
                         depth=depth, intrinsics=self.intrinsics,
                         T_world_cam=self._poses[index], instance_mask=mask,
                         instance_labels=labels)

    def _instances(self, frame_id: int, size: tuple[int, int]):
        mask_path = self.root / "instance-filt" / f"{frame_id}.png"
        if not mask_path.parent.is_dir():
            return None, {}
        mask = read_label_png(mask_path, size=size)
        present = [int(i) for i in np.unique(mask) if i != 0]
        return mask, {i: self.labels.get(i, "unknown") for i in present}

    def poses(self) -> list[np.ndarray]:
        return list(self._poses)


@DATASETS.register("scannet")
def load_scannet(root: str | Path, **kwargs) -> ScanNetScene:
    """Registry factory: ``DATASETS.create("scannet", root, **ScanNetScene kwargs)``."""
    return ScanNetScene(root, **kwargs)

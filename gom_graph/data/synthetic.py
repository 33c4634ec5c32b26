"""The synthetic sequence folder format: writer and lazy per-frame reader.

Layout (documented in docs/formats.md, "Synthetic sequence format")::

    <sequence>/
      meta.json            format name and version, frame count, depth unit, generator settings
      intrinsics.json      fx, fy, cx, cy, width, height (pixel centres at +0.5)
      poses.txt            per frame: index timestamp and the top 3 rows of T_world_cam (row-major)
      labels.json          {instance id: category} of every object in the scene
      colour/NNNNNN.png    8-bit RGB
      depth/NNNNNN.png     16-bit z-depth in millimetres, 0 = missing
      mask/NNNNNN.png      16-bit instance ids, 0 = background (floor, walls, ceiling)
      gt/objects.json      per object: id, category, 9-DoF pose, box corners, mesh file
      gt/meshes/object_NNN.ply   ground-truth mesh in world coordinates (metres)

Sequences are written into a staging folder and moved into place when complete, so a reader
never sees a partial sequence. The reader is registered as ``DATASETS["synthetic"]``.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np
import trimesh
from PIL import Image

from gom_graph.data.image_io import (check_depth_scale_value, read_colour, read_depth_png,
                                     read_label_png, read_text_rows)
from gom_graph.errors import InputError
from gom_graph.io.atomic import atomic_output_dir
from gom_graph.data.dataset import Dataset
from gom_graph.registry import DATASETS
from gom_graph.types import CameraIntrinsics, GroundTruthObject, ObjectPose, RGBDFrame

FORMAT_NAME = "gom-graph-synthetic"
FORMAT_VERSION = 1
DEPTH_SCALE = 1000.0
"""Depth PNG units per metre (millimetres)."""
MAX_DEPTH_RAW = 65535


def frame_name(index: int) -> str:
    return f"{index:06d}.png"


def object_mesh_name(object_id: int) -> str:
    return f"object_{object_id:03d}.ply"


# ----------------------------------------------------------------------------- writing
def _png_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    # Level 1: about 4x faster than the default for ~15% larger files (frames are noisy).
    Image.fromarray(array).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def encode_depth(depth_m: np.ndarray) -> np.ndarray:
    """uint16 millimetres (0 = missing) from float metres (0 or NaN = missing)."""
    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    raw = np.round(np.clip(depth, 0.0, None) * DEPTH_SCALE)
    return np.where(raw <= MAX_DEPTH_RAW, raw, 0).astype(np.uint16)


def encode_mask(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.min(initial=0) < 0 or mask.max(initial=0) > 65535:
        raise InputError("instance ids must lie in [0, 65535] to fit a 16-bit mask PNG")
    return mask.astype(np.uint16)


def _pose_line(frame: RGBDFrame) -> str:
    if frame.T_world_cam is None:
        raise InputError(f"frame {frame.index}: synthetic sequences need a camera pose per frame")
    values = " ".join(f"{v:.9f}" for v in frame.T_world_cam[:3].reshape(-1))
    return f"{frame.index} {frame.timestamp:.6f} {values}"


def _objects_json(objects: list[GroundTruthObject], extra: dict[int, dict]) -> list[dict]:
    entries = []
    for obj in objects:
        entry = {
            "object_id": obj.object_id,
            "category": obj.category,
            "pose": obj.pose.to_dict(),
            "box_corners_world": obj.pose.box_corners().tolist(),
            "mesh": f"meshes/{object_mesh_name(obj.object_id)}",
        }
        entry.update(extra.get(obj.object_id, {}))
        entries.append(entry)
    return entries


def _write_json(path: Path, data: object) -> None:
    path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")


def _write_frame(root: Path, frame: RGBDFrame) -> None:
    name = frame_name(frame.index)
    (root / "colour" / name).write_bytes(_png_bytes(frame.colour))
    (root / "depth" / name).write_bytes(_png_bytes(encode_depth(frame.depth)))
    mask = frame.instance_mask if frame.instance_mask is not None else np.zeros(frame.depth.shape, int)
    (root / "mask" / name).write_bytes(_png_bytes(encode_mask(mask)))


def write_sequence(out_dir: Path, intrinsics: CameraIntrinsics, frames: Iterable[RGBDFrame],
                   objects: list[GroundTruthObject], meta: dict | None = None,
                   object_info: dict[int, dict] | None = None, overwrite: bool = False) -> Path:
    """Write a synthetic sequence; ``frames`` may be a generator (frames are written one by one).

    ``meta`` is stored under ``"generator"`` in meta.json; ``object_info`` adds fields to each
    object's entry in gt/objects.json (e.g. its procedural shape seed). Frame indices must count
    0, 1, 2, ... The folder appears only once everything is written.
    """
    with atomic_output_dir(Path(out_dir), overwrite=overwrite) as staging:
        staging.chmod(0o755)  # staging folders are created private
        for sub in ("colour", "depth", "mask", "gt/meshes"):
            (staging / sub).mkdir(parents=True)
        pose_lines = ["# index timestamp_s T_world_cam rows 0-2 (r00 r01 r02 tx r10 ... tz), metres"]
        for expected, frame in enumerate(frames):
            if frame.index != expected:
                raise InputError(f"frame indices must count from 0; got {frame.index} at {expected}")
            if frame.intrinsics != intrinsics:
                raise InputError(f"frame {frame.index}: intrinsics differ from the sequence's")
            _write_frame(staging, frame)
            pose_lines.append(_pose_line(frame))
        n_frames = len(pose_lines) - 1
        (staging / "poses.txt").write_text("\n".join(pose_lines) + "\n")
        _write_json(staging / "intrinsics.json", intrinsics.to_dict())
        _write_json(staging / "labels.json", {str(o.object_id): o.category for o in objects})
        _write_json(staging / "gt" / "objects.json", _objects_json(objects, object_info or {}))
        for obj in objects:
            data = obj.mesh_world.export(file_type="ply")
            (staging / "gt" / "meshes" / object_mesh_name(obj.object_id)).write_bytes(data)
        _write_json(staging / "meta.json", {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "n_frames": n_frames,
            "depth_scale": DEPTH_SCALE, "generator": meta or {}})
    return Path(out_dir)


# ----------------------------------------------------------------------------- reading
def _read_json(path: Path) -> object:
    if not path.is_file():
        raise InputError(f"missing file {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"corrupt JSON file {path}: {err}") from None


@dataclass(frozen=True)
class _PoseRecord:
    timestamp: float
    T_world_cam: np.ndarray


def read_poses(path: Path) -> list[_PoseRecord]:
    """The per-frame records of a synthetic ``poses.txt``, checked to count 0, 1, 2, ..."""
    records = []
    for row_index, fields in enumerate(read_text_rows(path, min_columns=14)):
        try:
            index, stamp = int(fields[0]), float(fields[1])
            values = np.array([float(v) for v in fields[2:14]])
        except ValueError:
            raise InputError(f"{path}: non-numeric pose line {' '.join(fields)}") from None
        if index != row_index:
            raise InputError(f"{path}: pose lines must count frames from 0, got {index} at row {row_index}")
        T = np.eye(4)
        T[:3] = values.reshape(3, 4)
        records.append(_PoseRecord(stamp, T))
    return records


class SyntheticSequence(Dataset):
    """A synthetic sequence folder, read lazily: images are loaded when a frame is requested."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"synthetic sequence folder {self.root} does not exist")
        self.meta = self._read_meta()
        self.intrinsics = self._read_intrinsics()
        self.labels = self._read_labels()
        self.records = read_poses(self.root / "poses.txt")
        if len(self.records) != self.meta["n_frames"]:
            raise InputError(f"{self.root}: poses.txt has {len(self.records)} frames, meta.json says "
                             f"{self.meta['n_frames']}")

    def _read_intrinsics(self) -> CameraIntrinsics:
        path = self.root / "intrinsics.json"
        data = _read_json(path)
        if not isinstance(data, dict):
            raise InputError(f"{path} must hold an object")
        try:
            return CameraIntrinsics.from_dict(data)
        except InputError as err:
            raise InputError(f"{path}: {err}") from None
        except (TypeError, ValueError) as err:
            raise InputError(f"{path}: non-numeric intrinsics ({err})") from None

    def _read_labels(self) -> dict[int, str]:
        path = self.root / "labels.json"
        data = _read_json(path)
        try:
            return {int(k): str(v) for k, v in data.items()}
        except (AttributeError, ValueError):
            raise InputError(f"{path} must map integer instance ids to categories") from None

    def _read_meta(self) -> dict:
        meta = _read_json(self.root / "meta.json")
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise InputError(f"{self.root / 'meta.json'} is not a {FORMAT_NAME} description")
        if meta.get("version") != FORMAT_VERSION:
            raise InputError(f"{self.root}: unsupported format version {meta.get('version')!r}")
        if not isinstance(meta.get("n_frames"), int):
            raise InputError(f"{self.root / 'meta.json'}: n_frames must be an integer")
        meta["depth_scale"] = check_depth_scale_value(meta.get("depth_scale", DEPTH_SCALE),
                                                      str(self.root / "meta.json"))
        return meta

    def __len__(self) -> int:
        return len(self.records)

    def read_frame(self, index: int) -> RGBDFrame:
        name = frame_name(index)
        size = (self.intrinsics.width, self.intrinsics.height)
        colour = read_colour(self.root / "colour" / name)
        depth = read_depth_png(self.root / "depth" / name, float(self.meta.get("depth_scale", DEPTH_SCALE)))
        mask = read_label_png(self.root / "mask" / name)
        for what, image in (("colour", colour), ("depth", depth), ("mask", mask)):
            if image.shape[1::-1] != size:
                raise InputError(f"{self.root / what / name} is {image.shape[1]}x{image.shape[0]}, "
                                 f"the intrinsics say {size[0]}x{size[1]}")
        present = [int(i) for i in np.unique(mask) if i != 0]
        unknown = [i for i in present if i not in self.labels]
        if unknown:
            raise InputError(f"{self.root / 'mask' / name}: instance ids {unknown} are not in labels.json")
        record = self.records[index]
        return RGBDFrame(index=index, timestamp=record.timestamp, colour=colour, depth=depth,
                         intrinsics=self.intrinsics, T_world_cam=record.T_world_cam,
                         instance_mask=mask, instance_labels={i: self.labels[i] for i in present})

    def poses(self) -> list[np.ndarray]:
        """Camera-to-world poses of all frames, without reading any image."""
        return [r.T_world_cam for r in self.records]

    def object_entries(self) -> list[dict]:
        """The raw entries of gt/objects.json."""
        entries = _read_json(self.root / "gt" / "objects.json")
        if not isinstance(entries, list):
            raise InputError(f"{self.root / 'gt' / 'objects.json'} must hold a list")
        return entries

    def ground_truth(self, load_meshes: bool = True) -> list[GroundTruthObject]:
        """Ground-truth objects (world meshes loaded from gt/meshes unless ``load_meshes`` is off)."""
        objects = []
        for entry in self.object_entries():
            try:
                pose = ObjectPose.from_dict(entry["pose"])
                object_id, category = int(entry["object_id"]), str(entry["category"])
                mesh_file = str(entry["mesh"])
            except (KeyError, TypeError, ValueError) as err:
                raise InputError(f"{self.root / 'gt' / 'objects.json'}: bad object entry ({err})") from None
            mesh = _load_mesh(self.root / "gt" / mesh_file) if load_meshes else None
            objects.append(GroundTruthObject(object_id, category, pose, mesh))
        return objects


def _load_mesh(path: Path) -> trimesh.Trimesh:
    if not path.is_file():
        raise InputError(f"missing ground-truth mesh {path}")
    try:
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except Exception as err:  # trimesh raises many types on bad files
        raise InputError(f"corrupt ground-truth mesh {path}: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError(f"ground-truth mesh {path} has no triangles")
    return mesh


@DATASETS.register("synthetic")
def load_synthetic(root: str | Path) -> SyntheticSequence:
    """Registry factory: ``DATASETS.create("synthetic", root)``."""
    return SyntheticSequence(root)

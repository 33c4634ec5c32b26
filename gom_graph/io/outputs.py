"""The output folder of a mapping run (layout documented in docs/outputs.md).

::

    <output>/
      map.json            objects (id, category, prompt, 9-DoF pose, box corners, files, metrics)
      trajectory.txt      estimated keyframe poses, TUM format (timestamp tx ty tz qx qy qz qw)
      config.yaml         the fully resolved configuration of the run
      recording.rrd       rerun recording (when visualisation is on)
      objects/<stem>.ply  world-frame mesh with vertex colours (and .glb), latent in <stem>.pt
      objects/<stem>_detail.pt     the detail grids and base field of the object's code
      objects/<stem>_view<k>.png   crops of the input views that observe the object
      ground_truth/<stem>.ply      ground-truth mesh (when the sequence has ground truth)

Every file is written atomically; callers write the whole folder inside
``gom_graph.io.atomic.atomic_output_dir`` so a failed run leaves nothing behind.
"""

from __future__ import annotations

import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from gom_graph.errors import InputError
from gom_graph.io.atomic import atomic_write_bytes, atomic_write_text
from gom_graph.results import MappedObject, MapResult

MAP_JSON = "map.json"
TRAJECTORY = "trajectory.txt"
CONFIG = "config.yaml"
RECORDING = "recording.rrd"
OBJECTS_DIR = "objects"
GROUND_TRUTH_DIR = "ground_truth"
FORMAT_VERSION = 1


@dataclass
class OutputExtras:
    """Optional material written next to the map."""

    object_metrics: dict[int, dict[str, float]] = field(default_factory=dict)
    """Per-object metrics against ground truth (Chamfer, F-score, box IoU), by object id."""
    map_metrics: dict[str, float] = field(default_factory=dict)
    """Whole-map metrics (ATE, mean Chamfer, ...)."""
    views: dict[int, list[np.ndarray]] = field(default_factory=dict)
    """Input-view crops (H x W x 3 uint8) of each object, by object id."""
    ground_truth_meshes: dict[int, object] = field(default_factory=dict)
    """Ground-truth trimesh.Trimesh (world frame) matched to each mapped object id."""
    config_yaml: str | None = None
    """The resolved configuration as YAML text."""
    recording: str | None = None
    """Recording file name relative to the output folder, when one was written."""


def object_stem(obj: MappedObject) -> str:
    """File-name stem of an object: zero-padded id and a slug of its category."""
    slug = re.sub(r"[^a-z0-9]+", "-", obj.category.lower()).strip("-") or "object"
    return f"{obj.object_id:03d}_{slug}"


def _export_mesh(mesh, file_type: str) -> bytes:
    data = mesh.export(file_type=file_type)
    return data if isinstance(data, bytes) else data.encode()


def _png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def write_object_files(out_dir: Path, obj: MappedObject,
                       views: list[np.ndarray] | None = None) -> dict[str, object]:
    """Mesh (PLY + GLB), latent (.pt) and view crops of one object; returns relative paths."""
    objects_dir = out_dir / OBJECTS_DIR
    objects_dir.mkdir(parents=True, exist_ok=True)
    stem = object_stem(obj)
    files: dict[str, object] = {}
    buffer = io.BytesIO()
    torch.save(obj.latent.detach().cpu(), buffer)
    atomic_write_bytes(objects_dir / f"{stem}.pt", buffer.getvalue())
    files["latent"] = f"{OBJECTS_DIR}/{stem}.pt"
    if obj.detail is not None:
        buffer = io.BytesIO()
        torch.save({"detail": obj.detail.detach().cpu(), "base": obj.base}, buffer)
        atomic_write_bytes(objects_dir / f"{stem}_detail.pt", buffer.getvalue())
        files["detail"] = f"{OBJECTS_DIR}/{stem}_detail.pt"
    if obj.mesh_world is not None and len(getattr(obj.mesh_world, "faces", [])) > 0:
        for file_type in ("ply", "glb"):
            atomic_write_bytes(objects_dir / f"{stem}.{file_type}", _export_mesh(obj.mesh_world, file_type))
            files[f"mesh_{file_type}"] = f"{OBJECTS_DIR}/{stem}.{file_type}"
    view_files = []
    for k, view in enumerate(views or []):
        name = f"{OBJECTS_DIR}/{stem}_view{k}.png"
        atomic_write_bytes(out_dir / name, _png_bytes(view))
        view_files.append(name)
    if view_files:
        files["views"] = view_files
    return files


def object_record(obj: MappedObject, files: dict[str, object],
                  metrics: dict[str, float] | None = None) -> dict:
    """The map.json entry of one object."""
    pose = obj.pose
    record = {
        "id": int(obj.object_id),
        "category": obj.category,
        "prompt": obj.prompt,
        "pose": {
            "t": pose.t_world_obj.tolist(),
            "rotvec": Rotation.from_matrix(pose.R_world_obj).as_rotvec().tolist(),
            "R": pose.R_world_obj.tolist(),
            "scale": pose.scale.tolist(),
        },
        "box_corners_world": obj.world_box().box_corners().tolist(),
        "observed_frames": [int(i) for i in obj.observed_frames],
        "final_loss": float(obj.loss_history[-1]) if obj.loss_history else None,
        "files": files,
    }
    if obj.pose_covariance is not None:
        record["pose_covariance"] = np.asarray(obj.pose_covariance).tolist()
    metrics = dict(metrics or {})
    if "ground_truth_id" in metrics:
        record["ground_truth_id"] = int(metrics.pop("ground_truth_id"))
    if metrics:
        record["metrics"] = {k: float(v) for k, v in metrics.items()}
    return record


def trajectory_tum_text(T_world_cam: dict[int, np.ndarray], timestamps: dict[int, float]) -> str:
    """TUM trajectory text: one ``timestamp tx ty tz qx qy qz qw`` line per keyframe."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for index in sorted(T_world_cam):
        T = np.asarray(T_world_cam[index], dtype=np.float64)
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
        tx, ty, tz = T[:3, 3]
        stamp = timestamps.get(index, float(index))
        lines.append(f"{stamp:.6f} {tx:.6f} {ty:.6f} {tz:.6f} {qx:.6f} {qy:.6f} {qz:.6f} {qw:.6f}")
    return "\n".join(lines) + "\n"


def read_trajectory_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps (N,) and camera-to-world poses (N, 4, 4) from a TUM trajectory file."""
    stamps, poses = [], []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        values = line.split()
        if len(values) != 8:
            raise InputError(f"{path}:{number}: expected 8 values, got {len(values)}")
        numbers = np.array(values, dtype=np.float64)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(numbers[4:8]).as_matrix()
        T[:3, 3] = numbers[1:4]
        stamps.append(numbers[0])
        poses.append(T)
    return np.array(stamps), np.array(poses).reshape(-1, 4, 4)


def map_document(result: MapResult, records: list[dict], extras: OutputExtras) -> dict:
    """The whole map.json document."""
    return {
        "format_version": FORMAT_VERSION,
        "objects": records,
        "trajectory": TRAJECTORY,
        "recording": extras.recording,
        "num_keyframes": len(result.T_world_cam),
        "stats": {k: float(v) for k, v in result.stats.items()},
        "metrics": {k: float(v) for k, v in extras.map_metrics.items()},
    }


def write_outputs(out_dir: Path, result: MapResult, extras: OutputExtras | None = None) -> Path:
    """Write the map, trajectory, meshes, latents and config into ``out_dir``; returns map.json."""
    extras = extras or OutputExtras()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records = []
    for obj in result.objects:
        files = write_object_files(out_dir, obj, extras.views.get(obj.object_id))
        gt_mesh = extras.ground_truth_meshes.get(obj.object_id)
        if gt_mesh is not None:
            (out_dir / GROUND_TRUTH_DIR).mkdir(exist_ok=True)
            name = f"{GROUND_TRUTH_DIR}/{object_stem(obj)}.ply"
            atomic_write_bytes(out_dir / name, _export_mesh(gt_mesh, "ply"))
            files["ground_truth_mesh"] = name
        records.append(object_record(obj, files, extras.object_metrics.get(obj.object_id)))
    atomic_write_text(out_dir / TRAJECTORY, trajectory_tum_text(result.T_world_cam, result.timestamps))
    if extras.config_yaml is not None:
        atomic_write_text(out_dir / CONFIG, extras.config_yaml)
    document = map_document(result, records, extras)
    return atomic_write_text(out_dir / MAP_JSON, dumps_compact(document))


_NUMBER_LIST = re.compile(r"\[\s+([-+0-9.eE,\s]+?)\s+\]")


def dumps_compact(document: dict) -> str:
    """Indented JSON with lists of numbers kept on one line (vectors, matrix rows)."""
    text = json.dumps(document, indent=2)
    return _NUMBER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text) + "\n"


def load_object_code(out_dir: Path, record: dict) -> tuple[torch.Tensor, torch.Tensor | None, str]:
    """(raw latent, detail vector or None, base field) of one map.json object record: what
    ``MappedObject(latent=..., detail=..., base=...).code()`` needs to rebuild its field."""
    files = record.get("files", {})
    if "latent" not in files:
        raise InputError(f"object {record.get('id')} has no saved latent")

    def read(name: str):
        path = Path(out_dir) / files[name]
        if not path.is_file():
            raise InputError(f"object {record.get('id')}: {path} is missing")
        return torch.load(path, map_location="cpu", weights_only=True)

    latent = read("latent")
    if "detail" not in files:
        return latent, None, "decoder"
    blob = read("detail")
    return latent, blob["detail"], str(blob["base"])


def load_map(out_dir: Path) -> dict:
    """Read an output folder's map.json, with a clear error when it is missing or corrupt."""
    path = Path(out_dir) / MAP_JSON
    if not path.is_file():
        raise InputError(f"{out_dir} is not a gom-graph output folder (no {MAP_JSON})")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"{path} is not valid JSON: {err}") from None

"""Small fakes for the output, CLI and bad-input tests: frames, a dataset, a prior and a
mapper that return instantly, so the user-facing layer is tested without real mapping."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image

from gom_graph.errors import PriorUnavailableError
from gom_graph.geometry import make_T, rot_z
from gom_graph.results import MappedObject, MapResult
from gom_graph.data.dataset import Dataset
from gom_graph.pipeline import Components
from gom_graph.stages.load import LoadedSequence, sequence_from_dataset
from gom_graph.stages.odometry import Odometry
from gom_graph.prior.base import Condition
from gom_graph.types import CameraIntrinsics, GroundTruthObject, ObjectPose, RGBDFrame

INTR = CameraIntrinsics(40.0, 40.0, 16.0, 12.0, 32, 24)
KNOWN_CATEGORIES = ("chair", "table")


def camera_pose(i: int) -> np.ndarray:
    """Cameras on a line along world y, looking along world +x (OpenCV axes)."""
    R_world_cam = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return make_T(R_world_cam, np.array([0.0, 0.1 * i, 0.5]))


def make_frame(i: int, objects: dict[int, str] | None = None, intr: CameraIntrinsics = INTR,
               depth_value: float = 2.0) -> RGBDFrame:
    """A frame with a square mask per object (ids 1, 2, ... side by side)."""
    objects = {1: "chair"} if objects is None else objects
    h, w = intr.height, intr.width
    mask = np.zeros((h, w), np.int32)
    for k, object_id in enumerate(sorted(objects)):
        mask[4:14, 2 + 12 * k:12 + 12 * k] = object_id
    colour = np.full((h, w, 3), 40, np.uint8)
    colour[mask > 0] = (200, 60, 60)
    depth = np.full((h, w), depth_value, np.float32)
    return RGBDFrame(i, 0.1 * i, colour, depth, intr, camera_pose(i), mask, dict(objects))


def coloured_box(pose: ObjectPose, rgb=(200, 60, 60)) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=2 * pose.scale, transform=pose.rigid())
    mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def gt_pose(object_id: int) -> ObjectPose:
    return ObjectPose(rot_z(0.3 * object_id), [2.0, 0.5 * object_id, 0.4], [0.3, 0.25, 0.4])


class FakeDataset(Dataset):
    """List-like dataset of frames with ground-truth objects (the loader protocol)."""

    def __init__(self, frames: list, ground_truth: bool = True) -> None:
        self.frames = frames
        ids = sorted({k for f in frames if isinstance(f, RGBDFrame) for k in f.instance_labels})
        labels = {k: v for f in frames if isinstance(f, RGBDFrame) for k, v in f.instance_labels.items()}
        self._ground_truth = [
            GroundTruthObject(k, labels[k], gt_pose(k), coloured_box(gt_pose(k), (90, 90, 200)))
            for k in ids] if ground_truth else []

    def __len__(self) -> int:
        return len(self.frames)

    def read_frame(self, i: int) -> RGBDFrame:
        item = self.frames[i]
        if callable(item):  # a frame whose reading fails (raises InputError)
            return item()
        return item

    def poses(self) -> list:
        return [f.T_world_cam if isinstance(f, RGBDFrame) else None for f in self.frames]

    def ground_truth(self) -> list[GroundTruthObject]:
        return list(self._ground_truth)


class FakePrior:
    """encode_prompt as the ShapePrior contract says: unknown prompts -> category None."""

    def encode_prompt(self, prompt: str) -> Condition:
        return Condition(prompt, None, prompt if prompt in KNOWN_CATEGORIES else None)


def fake_map_sequence(frames, odometry_poses, odometry_noise, prior, config, sink) -> MapResult:
    """Objects at a perturbed ground-truth pose with box meshes; logs a few scalars."""
    labels = {k: v for f in frames for k, v in f.instance_labels.items()}
    prompts = config.prior.prompts if config is not None else {}  # as the back-end records them
    for it in range(3):
        sink.log_scalar("loss/total", 1.0 / (1 + it), it)
    objects = []
    for k, category in sorted(labels.items()):
        true = gt_pose(k)
        pose = ObjectPose(true.R_world_obj, true.t_world_obj + 0.02, true.scale * 1.05)
        seen = [f.index for f in frames if k in f.instance_labels]
        objects.append(MappedObject(k, category, prompts.get(category, category), pose,
                                    torch.zeros(4, 8, 8, 8),
                                    coloured_box(pose), [1.0, 0.5], seen))
    return MapResult(objects, {f.index: T for f, T in zip(frames, odometry_poses)},
                     {f.index: f.timestamp for f in frames}, {"graph_error": 0.1},
                     T_world_cam_odometry={f.index: T for f, T in zip(frames, odometry_poses)})


def ground_truth_odometry(frames, config) -> Odometry:
    return Odometry([f.T_world_cam for f in frames])


def fake_components(frames: list | None = None, ground_truth: bool = True, **overrides) -> Components:
    """Components reading ``frames`` (default: 4 frames with one chair) and mapping instantly."""
    frames = [make_frame(i) for i in range(4)] if frames is None else frames

    def load(path, config, show_progress=True) -> LoadedSequence:
        return sequence_from_dataset(FakeDataset(frames, ground_truth), Path(path).name, config, False)

    parts = dict(load_sequence=load, estimate_odometry=ground_truth_odometry,
                 load_prior=lambda config: FakePrior(), map_sequence=fake_map_sequence)
    parts.update(overrides)
    return Components(**parts)


def missing_prior(config):
    raise PriorUnavailableError("the bundled prior needs prior.pt, which does not exist; "
                                "create the weights with `gom-graph train-prior`")


# ----------------------------------------------------------------------------- TUM files
def write_tum_sequence(root: Path, n: int = 3, size=(32, 24), depth_raw: int = 10000,
                       camera: dict | None = None) -> Path:
    """A tiny TUM sequence in the numbered layout (rgb/NNNN.png, depth/NNNN.png, camera.json)."""
    import json

    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    w, h = size
    camera = camera if camera is not None else {"fx": 40.0, "fy": 40.0, "cx": w / 2, "cy": h / 2,
                                                "width": w, "height": h, "depth_scale": 5000.0}
    (root / "camera.json").write_text(json.dumps(camera))
    lines = []
    for i in range(n):
        Image.fromarray(np.full((h, w, 3), 100, np.uint8)).save(root / "rgb" / f"{i:04d}.png")
        Image.fromarray(np.full((h, w), depth_raw, np.uint16)).save(root / "depth" / f"{i:04d}.png")
        lines.append(f"{0.1 * i:.2f} {0.1 * i} 0 0 0 0 0 1")
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root

"""Generation of synthetic RGB-D benchmark sequences (scene -> trajectory -> render -> files).

Splits: train scenes (seeds 0 .. 999_999) use train shapes only and exist for training shape
priors; test scenes (seeds >= 1_000_000) use test shapes only and are the evaluation benchmark.
Everything is deterministic in (split, seed, settings): generating twice gives identical bytes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from gom_graph.data.procedural import TEST_SEED_OFFSET, split_seeds
from gom_graph.data.render import DepthNoiseConfig, SceneRenderer, ShadingConfig, add_depth_noise
from gom_graph.data.scene import Scene, SceneConfig, make_scene
from gom_graph.data.synthetic import write_sequence
from gom_graph.data.trajectory import TRAJECTORIES, TrajectoryConfig, make_trajectory
from gom_graph.errors import InputError
from gom_graph.io.atomic import atomic_write_text
from gom_graph.types import CameraIntrinsics, RGBDFrame

_SEED_STRIDE = 100_003
"""Scene seeds of dataset seed ``s`` start at ``s * _SEED_STRIDE`` within the split's range."""


@dataclass(frozen=True)
class GenerationConfig:
    """Everything that shapes a synthetic sequence besides its seeds and size."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Room layout."""
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    """Camera paths."""
    shading: ShadingConfig = field(default_factory=ShadingConfig)
    """Colour rendering."""
    noise: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    """Depth sensor model."""
    fps: float = 30.0
    """Frame rate used for the timestamps."""
    focal_px_at_640: float = 525.0
    """Focal length in pixels for a 640-pixel-wide image (Kinect v1); scaled with the width."""


def synthetic_intrinsics(width: int, height: int, config: GenerationConfig | None = None) -> CameraIntrinsics:
    """Kinect-like pinhole intrinsics for a ``width`` x ``height`` image, principal point centred."""
    config = config or GenerationConfig()
    focal = config.focal_px_at_640 * width / 640.0
    return CameraIntrinsics(focal, focal, width / 2.0, height / 2.0, int(width), int(height))


def scene_seeds(split: str, n_scenes: int, seed: int) -> list[int]:
    """Scene seeds of a dataset: ``n_scenes`` seeds inside ``split``'s range, shifted by ``seed``."""
    if int(seed) != seed or seed < 0:
        raise InputError(f"the dataset seed must be a non-negative integer, got {seed!r}")
    offset = split_seeds(split, 1)[0] if n_scenes > 0 else 0
    split_seeds(split, n_scenes)  # validates the split name and the count
    return [offset + (int(seed) * _SEED_STRIDE + i) % TEST_SEED_OFFSET for i in range(n_scenes)]


def render_frames(scene: Scene, poses: np.ndarray, intrinsics: CameraIntrinsics,
                  rng: np.random.Generator, config: GenerationConfig) -> Iterator[RGBDFrame]:
    """Noisy RGB-D frames of ``scene`` seen from each of ``poses``, rendered one at a time."""
    renderer = SceneRenderer(scene.meshes_with_ids(), config.shading)
    labels = scene.labels()
    for index, T_world_cam in enumerate(poses):
        view = renderer.render(T_world_cam, intrinsics, rng)
        depth = add_depth_noise(view, rng, config.noise)
        present = [int(i) for i in np.unique(view.instance_mask) if i != 0]
        yield RGBDFrame(index=index, timestamp=index / config.fps, colour=view.colour, depth=depth,
                        intrinsics=intrinsics, T_world_cam=T_world_cam,
                        instance_mask=view.instance_mask,
                        instance_labels={i: labels[i] for i in present})


def generate_sequence(out_dir: Path, scene_seed: int, dataset_seed: int, trajectory: str,
                      n_frames: int, intrinsics: CameraIntrinsics, config: GenerationConfig,
                      overwrite: bool = False) -> Path:
    """Build, render and write one sequence of the scene ``scene_seed``."""
    scene = make_scene(scene_seed, config.scene)
    trajectory_rng, noise_rng = (np.random.default_rng(s) for s in
                                 np.random.SeedSequence([int(dataset_seed), int(scene_seed)]).spawn(2))
    poses = make_trajectory(trajectory, n_frames, scene.centre, scene.cluster_radius_m,
                            trajectory_rng, config.trajectory)
    meta = {"scene_seed": int(scene_seed), "dataset_seed": int(dataset_seed),
            "split": "test" if scene_seed >= TEST_SEED_OFFSET else "train",
            "trajectory": trajectory, "config": asdict(config)}
    shape_seeds = {object_id: {"shape_seed": shape.seed, "half_extents_m": shape.half_extents_m.tolist()}
                   for object_id, shape in scene.shapes.items()}
    frames = render_frames(scene, poses, intrinsics, noise_rng, config)
    return write_sequence(out_dir, intrinsics, frames, scene.objects, meta, shape_seeds, overwrite)


def generate_dataset(out_dir: Path, n_scenes: int, split: str, seed: int,
                     trajectory: str = "one-sided", n_frames: int = 30, width: int = 320,
                     height: int = 240, config: GenerationConfig | None = None,
                     overwrite: bool = False) -> list[Path]:
    """Write ``n_scenes`` sequences ``<out_dir>/<split>_NNNN`` and an index ``dataset.json``.

    Each sequence folder appears complete or not at all. Existing sequences are an error unless
    ``overwrite``. Returns the sequence folders in order.
    """
    config = config or GenerationConfig()
    if trajectory not in TRAJECTORIES:
        raise InputError(f"unknown trajectory '{trajectory}'; known: {', '.join(TRAJECTORIES)}")
    if int(n_frames) != n_frames or n_frames < 1:
        raise InputError(f"n_frames must be a positive integer, got {n_frames!r}")
    seeds = scene_seeds(split, n_scenes, seed)
    intrinsics = synthetic_intrinsics(width, height, config)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, scene_seed in enumerate(seeds):
        path = out_dir / f"{split}_{i:04d}"
        paths.append(generate_sequence(path, scene_seed, seed, trajectory, int(n_frames), intrinsics,
                                       config, overwrite))
    index = {"split": split, "seed": int(seed), "trajectory": trajectory, "n_frames": int(n_frames),
             "width": int(width), "height": int(height),
             "sequences": [{"path": p.name, "scene_seed": s} for p, s in zip(paths, seeds)]}
    text = json.dumps(index, indent=1, sort_keys=True) + "\n"
    index_path = atomic_write_text(out_dir / "dataset.json", text)
    index_path.chmod(0o644)  # temporary files are created private
    return paths

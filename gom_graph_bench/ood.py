"""Out-of-distribution benchmark: real scanned YCB meshes (no prior was trained on them) placed
upright on a floor, seen from a one-sided walk, mapped with the prompt "an object" and with a
fitting noun."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from gom_graph.data.render import DepthNoiseConfig, SceneRenderer, add_depth_noise
from gom_graph.data.trajectory import TrajectoryConfig, make_trajectory
from gom_graph.errors import GomGraphError, InputError
from gom_graph.geometry import rot_z
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.prior.base import ShapePrior
from gom_graph.types import CameraIntrinsics, ObjectPose, RGBDFrame
from gom_graph_bench.mapping import Scores, score

YCB_NOUNS = {
    "003_cracker_box": "a box", "004_sugar_box": "a box", "005_tomato_soup_can": "a can",
    "006_mustard_bottle": "a bottle", "009_gelatin_box": "a box", "010_potted_meat_can": "a can",
}
"""A fitting noun for each object (none of them is a category of the bundled prior)."""


@dataclass
class OODConfig:
    """Scene and views of the out-of-distribution benchmark."""

    views: int = 3
    """Views per object."""
    n_frames: int = 12
    """Frames of the walk the views are chosen from (evenly)."""
    width: int = 320
    height: int = 240
    modes: tuple[str, ...] = ("joint", "no-prior")
    trajectory: TrajectoryConfig = field(default_factory=lambda: TrajectoryConfig(
        height_m=(0.45, 0.6), standoff_m=(0.35, 0.5), arc_deg=(60.0, 90.0), bob_m=0.01,
        look_jitter_m=0.01))
    """Close-range walk: the objects are 10-25 cm tall."""
    mapper: MapperConfig = field(default_factory=MapperConfig)


@dataclass
class OODTrial(Scores):
    name: str
    prompt: str
    mode: str


def place_mesh(mesh: trimesh.Trimesh, yaw: float) -> tuple[trimesh.Trimesh, ObjectPose]:
    """The mesh standing on z = 0 at the origin, turned by ``yaw``, and its 9-DoF box."""
    lo, hi = mesh.bounds
    centre = (lo + hi) / 2
    half = (hi - lo) / 2
    pose = ObjectPose(rot_z(yaw), np.array([0.0, 0.0, half[2]]), half)
    world = mesh.copy()
    world.apply_translation(-centre)
    world.apply_transform(pose.rigid())
    world.visual.face_colors = np.array([200, 120, 60, 255], np.uint8)
    return world, pose


def floor_mesh(half_size: float = 2.0) -> trimesh.Trimesh:
    floor = trimesh.creation.box(extents=(2 * half_size, 2 * half_size, 0.02))
    floor.apply_translation((0.0, 0.0, -0.01))
    floor.visual.face_colors = np.array([150, 150, 150, 255], np.uint8)
    return floor


def render_views(mesh_world: trimesh.Trimesh, pose: ObjectPose, config: OODConfig,
                 rng: np.random.Generator) -> list[ObjectObservation]:
    focal = 525.0 * config.width / 640
    intr = CameraIntrinsics(focal, focal, config.width / 2, config.height / 2, config.width, config.height)
    renderer = SceneRenderer([(floor_mesh(), 0), (mesh_world, 1)])
    radius = float(np.linalg.norm(pose.scale[:2]))
    poses = make_trajectory("one-sided", config.n_frames, pose.t_world_obj, radius, rng, config.trajectory)
    picks = np.linspace(0, len(poses) - 1, config.views).round().astype(int)
    observations = []
    for i in picks:
        view = renderer.render(poses[i], intr, rng)
        depth = add_depth_noise(view, rng, DepthNoiseConfig())
        frame = RGBDFrame(index=int(i), timestamp=float(i), colour=view.colour, depth=depth,
                          intrinsics=intr, T_world_cam=poses[i], instance_mask=view.instance_mask,
                          instance_labels={1: "object"})
        observations.append(ObjectObservation.from_instance(frame, 1))
    return observations


def run_ood(ycb_dir: Path, prior: ShapePrior, config: OODConfig, seed: int = 0) -> list[OODTrial]:
    if not ycb_dir.is_dir():
        raise InputError(f"YCB mesh folder {ycb_dir} does not exist")
    mapper = ObjectMapper(prior, config.mapper)
    rng = np.random.default_rng(seed)
    trials = []
    for path in sorted(ycb_dir.glob("*.ply")):
        name = path.stem
        mesh_world, pose = place_mesh(trimesh.load(path, force="mesh"), float(rng.uniform(0, 2 * np.pi)))
        observations = render_views(mesh_world, pose, config, rng)
        for prompt in ("an object", YCB_NOUNS.get(name, "an object")):
            for mode in config.modes:
                if mode == "no-prior" and prompt != "an object":
                    continue  # the prompt does not matter without a prior
                trial = OODTrial(name, prompt, mode)
                trials.append(trial)
                start = time.perf_counter()
                try:
                    mapped = mapper.map_object(observations, prompt, mode=mode)
                except GomGraphError as err:
                    trial.error = str(err)
                    continue
                trial.seconds = time.perf_counter() - start
                for key, value in score(mapped, pose, mesh_world, tau=0.01).items():
                    setattr(trial, key, value)
    return trials

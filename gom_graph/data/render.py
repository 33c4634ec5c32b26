"""CPU ray-cast rendering of synthetic scenes (open3d RaycastingScene) with Kinect-like noise.

``SceneRenderer`` casts one ray per pixel centre and returns colour (Lambert shading of
per-triangle albedo under a fixed sun plus a head light), metric z-depth and instance masks
(the id of the mesh hit, 0 for the floor and walls). ``add_depth_noise`` then degrades the depth
like a structured-light sensor: depth-dependent Gaussian noise
``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` (Nguyen et al. 2012), holes at depth discontinuities
and at grazing angles, random dropout, a working range, and 1 mm quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

from gom_graph.errors import InputError
from gom_graph.geometry import invert_T
from gom_graph.types import CameraIntrinsics

_MISS = o3d.t.geometry.RaycastingScene.INVALID_ID


@dataclass(frozen=True)
class ShadingConfig:
    """Lambert shading of the synthetic colour images."""

    sun_direction: tuple[float, float, float] = (0.35, 0.25, 1.0)
    """Direction towards the sun (world frame, normalised on use)."""
    ambient: float = 0.35
    """Light reaching every surface."""
    sun: float = 0.45
    """Weight of the sun's Lambert term."""
    head_light: float = 0.25
    """Weight of a light at the camera (keeps surfaces facing away from the sun readable)."""
    pixel_noise: float = 2.0
    """Standard deviation of the colour noise, in 8-bit levels (0 = none)."""


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Kinect-like depth degradation."""

    sigma_base_m: float = 0.0012
    """Constant term of the axial noise standard deviation."""
    sigma_quadratic: float = 0.0019
    """Quadratic term: ``sigma = base + quadratic * (z - sigma_reference_m)^2``."""
    sigma_reference_m: float = 0.4
    """Depth where the axial noise is smallest."""
    quantisation_m: float = 0.001
    """Depth resolution (1 mm, the 16-bit PNG unit)."""
    edge_threshold_m: float = 0.04
    """A pixel whose depth differs from a 4-neighbour's by more than this plus 2% of its depth is
    on a depth edge."""
    edge_hole_prob: float = 0.7
    """Chance that a depth-edge pixel has no measurement."""
    grazing_cos: float = 0.12
    """Pixels whose surface is seen at |cos(incidence)| below this have no measurement."""
    dropout_prob: float = 0.01
    """Chance that any other pixel has no measurement."""
    min_depth_m: float = 0.4
    """Nearest measurable depth."""
    max_depth_m: float = 8.0
    """Farthest measurable depth."""


@dataclass
class RenderedView:
    """Noise-free render of one camera."""

    colour: np.ndarray
    """H x W x 3 uint8."""
    depth: np.ndarray
    """H x W float32 z-depth in metres, 0 where no surface was hit."""
    instance_mask: np.ndarray
    """H x W int32 instance ids (0 = background, floor, walls or nothing)."""
    cos_incidence: np.ndarray
    """H x W float32 |cos| of the angle between the ray and the surface normal (0 on misses)."""


class SceneRenderer:
    """Ray caster over a fixed set of meshes, each with an instance id and face colours."""

    def __init__(self, meshes_with_ids: list[tuple[trimesh.Trimesh, int]],
                 shading: ShadingConfig | None = None) -> None:
        if not meshes_with_ids:
            raise InputError("a scene renderer needs at least one mesh")
        self.shading = shading or ShadingConfig()
        self._scene = o3d.t.geometry.RaycastingScene()
        instance_of_geometry, colours = [], []
        for mesh, instance_id in meshes_with_ids:
            geometry_id = self._scene.add_triangles(
                o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
            if geometry_id != len(instance_of_geometry):
                raise RuntimeError("open3d geometry ids are expected to count from 0")
            instance_of_geometry.append(instance_id)
            colours.append(np.asarray(mesh.visual.face_colors)[:, :3].astype(np.float32) / 255.0)
        self._instance_of_geometry = np.array(instance_of_geometry, dtype=np.int32)
        # One flat albedo table; a hit's row is its geometry's offset plus its primitive id.
        self._face_offset = np.cumsum([0] + [len(c) for c in colours])[:-1]
        self._albedo = np.concatenate(colours)

    def render(self, T_world_cam: np.ndarray, intrinsics: CameraIntrinsics,
               rng: np.random.Generator | None = None) -> RenderedView:
        """Render the camera ``T_world_cam``; ``rng`` adds colour noise when given."""
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(intrinsics.K), o3d.core.Tensor(invert_T(T_world_cam)),
            intrinsics.width, intrinsics.height)
        hits = self._scene.cast_rays(rays)
        directions = rays.numpy()[..., 3:]
        geometry = hits["geometry_ids"].numpy()
        hit = geometry != _MISS
        depth = np.where(hit, hits["t_hit"].numpy(), 0.0).astype(np.float32)
        safe_geometry = np.where(hit, geometry, 0).astype(np.int64)
        mask = np.where(hit, self._instance_of_geometry[safe_geometry], 0).astype(np.int32)
        normals = hits["primitive_normals"].numpy()
        cos_view = np.sum(normals * directions, axis=-1) / np.linalg.norm(directions, axis=-1)
        # Orient normals towards the camera so every surface shades as if seen from its front.
        normals = normals * np.where(cos_view > 0, np.float32(-1), np.float32(1))[..., None]
        face = self._face_offset[safe_geometry] + np.where(hit, hits["primitive_ids"].numpy(), 0)
        albedo = self._albedo[face]
        colour = self._shade(albedo, normals, np.abs(cos_view), hit, rng)
        return RenderedView(colour, depth, mask, np.where(hit, np.abs(cos_view), 0).astype(np.float32))

    def _shade(self, albedo: np.ndarray, normals: np.ndarray, cos_view: np.ndarray,
               hit: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        cfg = self.shading
        sun = np.asarray(cfg.sun_direction, dtype=np.float32)
        sun = sun / np.linalg.norm(sun)
        light = cfg.ambient + cfg.sun * np.clip(normals @ sun, 0, None) + cfg.head_light * cos_view
        rgb = albedo * (light[..., None] * np.float32(255.0))
        if rng is not None and cfg.pixel_noise > 0:
            rgb = rgb + rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(cfg.pixel_noise)
        rgb = np.where(hit[..., None], rgb, 0.0)
        return np.clip(np.round(rgb), 0, 255).astype(np.uint8)


def depth_noise_sigma(depth_m: np.ndarray, config: DepthNoiseConfig) -> np.ndarray:
    """Axial standard deviation of the depth noise at each depth."""
    return config.sigma_base_m + config.sigma_quadratic * (depth_m - config.sigma_reference_m) ** 2


def depth_edges(depth_m: np.ndarray, config: DepthNoiseConfig) -> np.ndarray:
    """Pixels with a depth jump to a 4-neighbour (misses count as infinitely far)."""
    far = np.where(depth_m > 0, depth_m, 1e3)
    padded = np.pad(far, 1, mode="edge")
    centre = padded[1:-1, 1:-1]
    neighbours = [padded[:-2, 1:-1], padded[2:, 1:-1], padded[1:-1, :-2], padded[1:-1, 2:]]
    jump = np.max([np.abs(centre - n) for n in neighbours], axis=0)
    return (jump > config.edge_threshold_m + 0.02 * centre) & (depth_m > 0)


def add_depth_noise(view: RenderedView, rng: np.random.Generator,
                    config: DepthNoiseConfig | None = None) -> np.ndarray:
    """Kinect-like H x W float32 depth in metres (0 = missing) from a clean render."""
    config = config or DepthNoiseConfig()
    clean = view.depth.astype(np.float32)
    valid = clean > 0
    noise = rng.standard_normal(clean.shape, dtype=np.float32)
    noisy = clean + noise * depth_noise_sigma(clean, config).astype(np.float32)
    edge_draw, dropout_draw = rng.random((2, *clean.shape), dtype=np.float32)
    holes = depth_edges(clean, config) & (edge_draw < config.edge_hole_prob)
    holes |= view.cos_incidence < config.grazing_cos
    holes |= dropout_draw < config.dropout_prob
    holes |= (noisy < config.min_depth_m) | (noisy > config.max_depth_m)
    quantised = np.round(noisy / np.float32(config.quantisation_m)) * np.float32(config.quantisation_m)
    return np.where(valid & ~holes, quantised, 0.0).astype(np.float32)

"""Synthetic rooms: a floor, four walls, a ceiling and 3-8 procedural objects standing on the floor.

Objects are placed in a cluster around the room centre so that they occlude each other from
most viewpoints. Their 2D footprints (the pose's box projected on the floor, plus a margin) never
overlap, so objects never interpenetrate. Each object turns about z only (yaw).

A scene is deterministic in its seed. Scenes with a test seed (>= ``TEST_SEED_OFFSET``) only use
test shape seeds, and train scenes only train shape seeds, so a prior trained on train shapes
never saw a test object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from gom_graph.data.procedural import CATEGORIES, TEST_SEED_OFFSET, ProceduralShape, make_shape
from gom_graph.errors import InputError
from gom_graph.geometry import rot_z
from gom_graph.types import GroundTruthObject, ObjectPose

BACKGROUND_ID = 0
"""Instance id of the floor and the walls."""


@dataclass(frozen=True)
class SceneConfig:
    """How synthetic rooms are laid out."""

    min_objects: int = 3
    """Fewest objects in a room."""
    max_objects: int = 8
    """Most objects in a room."""
    categories: tuple[str, ...] = CATEGORIES
    """Categories objects are drawn from (uniformly)."""
    footprint_margin_m: float = 0.08
    """Free space kept between two objects' floor footprints."""
    cluster_radius_m: tuple[float, float] = (1.0, 1.8)
    """Range of the radius of the disc the object centres are drawn in."""
    axis_aligned_prob: float = 0.6
    """Chance that an object's yaw is a multiple of 90 degrees plus a small jitter."""
    wall_clearance_m: float = 1.9
    """Distance from the object cluster to the walls (room for the camera)."""
    wall_height_m: float = 2.6
    """Height of the walls."""
    tile_size_m: float = 0.5
    """Edge of the floor/wall tiles, which get slightly different colours (texture for odometry)."""
    look_at_height_m: float = 0.5
    """Height of the point (above the cluster centre) that cameras look at."""
    placement_tries: int = 300
    """Random positions tried per object before it is left out."""

    def __post_init__(self) -> None:
        if not 1 <= self.min_objects <= self.max_objects:
            raise InputError(f"need 1 <= min_objects <= max_objects, got {self.min_objects}, "
                             f"{self.max_objects}")
        unknown = set(self.categories) - set(CATEGORIES)
        if unknown or not self.categories:
            raise InputError(f"unknown scene categories {sorted(unknown)}; known: {CATEGORIES}")


@dataclass
class Scene:
    """A synthetic room with its ground truth."""

    seed: int
    objects: list[GroundTruthObject]
    shapes: dict[int, ProceduralShape]
    """Procedural shape of each object id (canonical frame)."""
    background: trimesh.Trimesh
    """Floor, walls and ceiling in world coordinates, with face colours."""
    room_half_size_m: np.ndarray
    """(2,) half-extents of the floor along world x and y (the room is centred at the origin)."""
    cluster_radius_m: float
    """Radius of a vertical cylinder about the origin containing every object footprint."""
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Point the cameras look at: the middle of the object cluster, at table height."""

    def meshes_with_ids(self) -> list[tuple[trimesh.Trimesh, int]]:
        """The background (id 0) and each object's world mesh with its instance id."""
        return [(self.background, BACKGROUND_ID)] + [(o.mesh_world, o.object_id) for o in self.objects]

    def labels(self) -> dict[int, str]:
        return {o.object_id: o.category for o in self.objects}


def split_of_seed(seed: int) -> str:
    """The split a scene or shape seed belongs to."""
    return "test" if seed >= TEST_SEED_OFFSET else "train"


def _footprint(pose: ObjectPose) -> np.ndarray:
    """(4, 2) floor corners of the pose's box, counter-clockwise."""
    sx, sy = pose.scale[0], pose.scale[1]
    local = np.array([[sx, sy], [-sx, sy], [-sx, -sy], [sx, -sy]])
    return local @ pose.R_world_obj[:2, :2].T + pose.t_world_obj[:2]


def footprints_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Separating-axis test of two convex (4, 2) rectangles, each grown by ``margin``."""
    for poly in (a, b):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() - margin or pb.max() + margin < pa.min() - margin:
                return False
    return True


def _sample_yaw(rng: np.random.Generator, config: SceneConfig) -> float:
    if rng.uniform() < config.axis_aligned_prob:
        return float(rng.integers(4) * np.pi / 2 + rng.normal(0.0, np.deg2rad(5.0)))
    return float(rng.uniform(-np.pi, np.pi))


def _place(rng: np.random.Generator, config: SceneConfig, half_extents: np.ndarray,
           placed: list[np.ndarray], radius: float) -> ObjectPose | None:
    for _ in range(config.placement_tries):
        r, angle = radius * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        t = np.array([r * np.cos(angle), r * np.sin(angle), half_extents[2]])
        pose = ObjectPose(rot_z(_sample_yaw(rng, config)), t, half_extents)
        corners = _footprint(pose)
        if not any(footprints_overlap(corners, other, config.footprint_margin_m / 2) for other in placed):
            placed.append(corners)
            return pose
    return None


def _object_mesh(shape: ProceduralShape, pose: ObjectPose) -> trimesh.Trimesh:
    mesh = shape.mesh()
    mesh.vertices = pose.to_world(np.asarray(mesh.vertices))
    return mesh


def _tiled_quad(origin: np.ndarray, u: np.ndarray, v: np.ndarray, tile: float,
                base_colour: np.ndarray, rng: np.random.Generator) -> trimesh.Trimesh:
    """A rectangle ``origin + a u + b v`` (a, b in [0, 1]) split into tiles of varying colour;
    triangles wind so that the normal is ``u x v``."""
    nu = max(1, int(np.ceil(np.linalg.norm(u) / tile)))
    nv = max(1, int(np.ceil(np.linalg.norm(v) / tile)))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    q00, q10, q11, q01 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([q00, q10, q11], -1).reshape(-1, 3),
                            np.stack([q00, q11, q01], -1).reshape(-1, 3)])
    tile_colour = np.clip(base_colour + rng.normal(0, 0.04, size=(nu * nv, 1)), 0, 1)
    face_rgb = np.concatenate([tile_colour, tile_colour]) * np.ones(3)
    rgba = np.concatenate([np.round(face_rgb * 255), np.full((len(faces), 1), 255)], 1).astype(np.uint8)
    return trimesh.Trimesh(vertices, faces, face_colors=rgba, process=False)


def _room(rng: np.random.Generator, half: np.ndarray, config: SceneConfig) -> trimesh.Trimesh:
    hx, hy, h = half[0], half[1], config.wall_height_m
    floor_colour = np.array([[0.55, 0.45, 0.35], [0.6, 0.6, 0.58], [0.35, 0.3, 0.28],
                             [0.7, 0.65, 0.55]])[rng.integers(4)]
    wall_colour = np.array([[0.85, 0.84, 0.8], [0.75, 0.8, 0.82], [0.82, 0.78, 0.7],
                            [0.65, 0.7, 0.65]])[rng.integers(4)]
    ceiling_colour = np.array([0.92, 0.92, 0.9])
    ex, ey, ez = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
    quads = [  # (origin, u, v): the normal u x v points into the room
        (np.array([-hx, -hy, 0]), 2 * hx * ex, 2 * hy * ey, floor_colour),
        (np.array([-hx, -hy, 0]), 2 * hy * ey, h * ez, wall_colour),
        (np.array([hx, -hy, 0]), h * ez, 2 * hy * ey, wall_colour),
        (np.array([-hx, -hy, 0]), h * ez, 2 * hx * ex, wall_colour),
        (np.array([-hx, hy, 0]), 2 * hx * ex, h * ez, wall_colour),
        (np.array([-hx, -hy, h]), 2 * hy * ey, 2 * hx * ex, ceiling_colour),
    ]
    meshes = [_tiled_quad(o, u, v, config.tile_size_m, c, rng) for o, u, v, c in quads]
    return trimesh.util.concatenate(meshes)


def _place_objects(rng: np.random.Generator, config: SceneConfig, shapes: list[ProceduralShape],
                   seed: int) -> tuple[list[GroundTruthObject], dict[int, ProceduralShape], np.ndarray]:
    """Objects (ids 1, 2, ...), their shapes by id, and all footprint corners (M, 2)."""
    # Largest first: big objects are the hardest to fit.
    order = np.argsort([-np.prod(s.half_extents_m[:2]) for s in shapes], kind="stable")
    # The disc must be large enough for the footprints to fit at a packing density of ~50%.
    area = sum(4.0 * s.half_extents_m[0] * s.half_extents_m[1] for s in shapes)
    radius = max(rng.uniform(*config.cluster_radius_m), float(np.sqrt(2.0 * area / np.pi)))
    placed: list[np.ndarray] = []
    objects: list[GroundTruthObject] = []
    by_id: dict[int, ProceduralShape] = {}
    for index in order:
        shape = shapes[index]
        pose = _place(rng, config, shape.half_extents_m, placed, radius)
        for _ in range(10):
            if pose is not None or len(objects) >= config.min_objects:
                break
            radius *= 1.2  # widen the cluster until the minimum number of objects fits
            pose = _place(rng, config, shape.half_extents_m, placed, radius)
        if pose is None:
            if len(objects) >= config.min_objects:
                continue  # leave this one out
            raise InputError(f"scene {seed}: could not place {config.min_objects} objects")
        object_id = len(objects) + 1
        objects.append(GroundTruthObject(object_id, shape.category, pose, _object_mesh(shape, pose)))
        by_id[object_id] = shape
    return objects, by_id, np.concatenate(placed)


def make_scene(seed: int, config: SceneConfig | None = None) -> Scene:
    """The synthetic room ``seed``; deterministic in (seed, config)."""
    config = config or SceneConfig()
    if int(seed) != seed or seed < 0:
        raise InputError(f"scene seeds are non-negative integers, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([7919, int(seed)]))
    shape_offset = TEST_SEED_OFFSET if split_of_seed(seed) == "test" else 0
    n_objects = int(rng.integers(config.min_objects, config.max_objects + 1))
    categories = [config.categories[i] for i in rng.integers(len(config.categories), size=n_objects)]
    shapes = [make_shape(c, shape_offset + int(rng.integers(TEST_SEED_OFFSET))) for c in categories]
    objects, by_id, corners = _place_objects(rng, config, shapes, int(seed))
    cluster = float(np.linalg.norm(corners, axis=1).max())
    half = np.full(2, cluster + config.wall_clearance_m) + rng.uniform(0.0, 1.0, size=2)
    centre = np.array([0.0, 0.0, config.look_at_height_m])
    return Scene(int(seed), objects, by_id, _room(rng, half, config), half, cluster, centre)

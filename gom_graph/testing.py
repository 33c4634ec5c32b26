"""Test fakes and analytic stand-ins: exact ray-cast RGB-D frames of ellipsoid objects, the
analytic ellipsoid and rounded-box fields, and a prior and a latent refiner built on them, for
tests, benchmarks and examples (no trained network needed), seeded perturbed graph Values of a
scene and central differences of factor errors through ``gtsam.Values.retract`` (the reference
the factors' Jacobians are tested against).

The ray-cast objects match ``ellipsoid_field`` (semi-axes in canonical units, colour
``sigmoid(2 p_obj)``), so a factor graph built on those frames has a known optimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import torch
from gtsam.symbol_shorthand import O, S, X

from gom_graph.geometry import make_T, pixel_grid, rot_z
from gom_graph.types import CameraIntrinsics, ObjectPose, RGBDFrame


# ----------------------------------------------------------------------------- analytic fields
def ellipsoid_field(latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic field with the ``FieldModel`` API: an ellipsoid with semi-axes ``latent[:3]``
    (canonical units; ones fill the object box). The sdf is the usual first-order approximation
    ``(|p / a| - 1) * min(a)``; the colour varies with position so colour residuals see pose."""
    axes = latent[:3]
    q = points / axes
    sdf = (torch.sqrt((q * q).sum(-1) + 1e-12) - 1.0) * axes.min()
    rgb = torch.sigmoid(2.0 * points)
    return sdf, rgb


def box_field(latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Analytic rounded-box field: half-extents ``latent[:3]``, edge radius ``latent[3]``."""
    half, radius = latent[:3], latent[3]
    q = points.abs() - (half - radius)
    outside = torch.sqrt((torch.clamp_min(q, 0.0) ** 2).sum(-1) + 1e-12)
    inside = torch.clamp_max(q.amax(-1), 0.0)
    return outside + inside - radius, torch.sigmoid(2.0 * points)


# ----------------------------------------------------------------------------- ray-cast scenes
@dataclass
class EllipsoidObject:
    instance_id: int
    label: str
    pose: ObjectPose
    axes: np.ndarray
    """Canonical semi-axes (ones fill the object box)."""


def raycast_frame(index: int, T_world_cam: np.ndarray, intr: CameraIntrinsics,
                  objects: list[EllipsoidObject]) -> RGBDFrame:
    """Depth, colour and instance mask of ``objects`` seen from ``T_world_cam``."""
    uu, vv = pixel_grid(intr)
    d_cam = np.stack([(uu - intr.cx) / intr.fx, (vv - intr.cy) / intr.fy, np.ones_like(uu)], -1)
    d_world = d_cam.reshape(-1, 3) @ T_world_cam[:3, :3].T
    o_world = T_world_cam[:3, 3]
    depth = np.full(d_world.shape[0], np.inf)
    ids = np.zeros(d_world.shape[0], np.int32)
    colour = np.zeros((d_world.shape[0], 3))
    for obj in objects:
        R, t, s = obj.pose.R_world_obj, obj.pose.t_world_obj, obj.pose.scale
        o = ((o_world - t) @ R / s) / obj.axes
        d = (d_world @ R / s) / obj.axes
        a = (d * d).sum(-1)
        b = 2 * (d @ o)
        c = o @ o - 1.0
        disc = b * b - 4 * a * c
        hit = disc > 0
        t_hit = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        t_hit = np.where(t_hit > 0, t_hit, np.inf)
        closer = t_hit < depth
        depth = np.where(closer, t_hit, depth)
        ids = np.where(closer, obj.instance_id, ids)
        p_obj = (o[None] + t_hit[:, None] * d) * obj.axes
        colour = np.where(closer[:, None], 0.5 * (1 + np.tanh(np.nan_to_num(p_obj))), colour)
    depth = np.where(np.isfinite(depth), depth, 0.0).reshape(intr.height, intr.width)
    return RGBDFrame(index=index, timestamp=float(index), intrinsics=intr,
                     colour=(colour.reshape(intr.height, intr.width, 3) * 255).astype(np.uint8),
                     depth=depth.astype(np.float32), T_world_cam=T_world_cam,
                     instance_mask=ids.reshape(intr.height, intr.width),
                     instance_labels={o.instance_id: o.label for o in objects
                                      if (ids == o.instance_id).any()})


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera at ``eye`` looking at ``target`` (world z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], 1), eye)


def default_scene(n_cameras: int = 3, n_objects: int = 2, width: int = 64,
                  height: int = 48) -> tuple[list[RGBDFrame], list[EllipsoidObject]]:
    """A small table-top scene: ``n_objects`` ellipsoids on the floor seen by cameras on an arc."""
    intr = CameraIntrinsics(fx=0.9 * width, fy=0.9 * width, cx=width / 2, cy=height / 2,
                            width=width, height=height)
    specs = [(np.array([0.0, 0.0, 0.25]), 0.3, np.array([0.35, 0.2, 0.25]), "chair"),
             (np.array([0.5, 0.45, 0.2]), -0.5, np.array([0.25, 0.15, 0.2]), "box")]
    objects = [EllipsoidObject(i + 1, label, ObjectPose(rot_z(yaw), t, s), np.ones(3))
               for i, (t, yaw, s, label) in enumerate(specs[:n_objects])]
    centre = np.mean([o.pose.t_world_obj for o in objects], 0)
    frames = []
    for k in range(n_cameras):
        ang = -0.5 + k * (1.0 / max(1, n_cameras - 1)) if n_cameras > 1 else 0.0
        eye = centre + np.array([-2.2 * np.cos(ang), -2.2 * np.sin(ang), 0.9])
        frames.append(raycast_frame(k, look_at(eye, centre), intr, objects))
    return frames, objects


# ----------------------------------------------------------------------------- numerical checks
def perturbed_values(frames: list[RGBDFrame], objects: list[EllipsoidObject],
                     seed: int = 3) -> gtsam.Values:
    """Values of a scene's objects ``O(i)``, ``S(i)`` and cameras ``X(k)`` off their true
    states by seeded noise (object 0.05 rad / 0.03 m, log-scale 0.05, camera 0.01 rad /
    0.02 m)."""
    rng = np.random.default_rng(seed)
    values = gtsam.Values()
    for o in objects:
        noise = gtsam.Pose3.Expmap(np.r_[rng.normal(0, 0.05, 3), rng.normal(0, 0.03, 3)])
        values.insert(O(o.instance_id), gtsam.Pose3(o.pose.rigid()).compose(noise))
        values.insert(S(o.instance_id), o.pose.log_scale + rng.normal(0, 0.05, 3))
    for f in frames:
        noise = gtsam.Pose3.Expmap(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.02, 3)])
        values.insert(X(f.index), gtsam.Pose3(f.T_world_cam).compose(noise))
    return values


def tangent_dim(key: int) -> int:
    """Tangent size of a graph key: 3 for a log-scale ``S(i)``, 6 for a Pose3."""
    return 3 if gtsam.Symbol(key).chr() == ord("s") else 6


def retract_key(values: gtsam.Values, key: int, delta: np.ndarray) -> gtsam.Values:
    """``values`` with ``key`` moved by ``delta`` on its tangent space (the others kept)."""
    vv = gtsam.VectorValues()
    for k in values.keys():
        vv.insert(k, delta if k == key else np.zeros(tangent_dim(k)))
    return values.retract(vv)


def numerical_blocks(error_fn, values: gtsam.Values, keys: list[int], h: float = 1e-6) -> list[np.ndarray]:
    """Central differences of ``error_fn(values)`` on each key's tangent space."""
    blocks = []
    for key in keys:
        cols = []
        for j in range(tangent_dim(key)):
            e = np.zeros(tangent_dim(key))
            e[j] = h
            cols.append((error_fn(retract_key(values, key, e))
                         - error_fn(retract_key(values, key, -e))) / (2 * h))
        blocks.append(np.stack(cols, 1))
    return blocks


# ----------------------------------------------------------------------------- stand-ins
@dataclass
class AnalyticState:
    """An ObjectState-like record (same field names as the object mapper's)."""

    z: torch.Tensor
    t: torch.Tensor
    rotvec: torch.Tensor
    log_scale: torch.Tensor


class AnalyticPrior:
    """A prior stand-in whose shape model decodes with an analytic field (default
    ``ellipsoid_field``) and reads the latent as it is (the ellipsoid's canonical semi-axes):
    lets the graph run without a trained network."""

    def __init__(self, axes: np.ndarray = np.ones(3), field: object | None = None) -> None:
        from gom_graph.shape.model import ShapeModel

        self.shape_model = ShapeModel(ellipsoid_field if field is None else field)
        self._axes = torch.as_tensor(np.asarray(axes, dtype=np.float64))

    def mean_latent(self, prompt: str) -> torch.Tensor:
        return self._axes.clone()


class StaticMapper:
    """A LatentRefiner that keeps the latent fixed (refine is a no-op) and initialises the pose
    from the observed points: centroid, yaw 0, half the axis-aligned extent as scale."""

    def __init__(self, prior: AnalyticPrior, yaw: float = 0.0) -> None:
        self.prior = prior
        self.yaw = yaw
        self.refine_calls = 0

    def initialise(self, observations: list, prompt: str) -> AnalyticState:
        from gom_graph.geometry import backproject, transform_points

        points = np.concatenate([transform_points(o.frame.T_world_cam,
                                                  backproject(o.frame.depth, o.frame.intrinsics, o.mask))
                                 for o in observations])
        lo, hi = np.percentile(points, 2, 0), np.percentile(points, 98, 0)
        as_t = lambda x: torch.tensor(np.array(x, dtype=np.float64))  # noqa: E731
        return AnalyticState(self.prior.mean_latent(prompt), as_t((lo + hi) / 2),
                             as_t([0.0, 0.0, self.yaw]), as_t(np.log(np.maximum((hi - lo) / 2, 0.05))))

    def refine(self, state: AnalyticState, observations: list, prompt: str, iterations: int,
               optimise_pose: bool = False) -> tuple[AnalyticState, list[float]]:
        self.refine_calls += 1
        return state, [0.0]

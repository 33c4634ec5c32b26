"""An object's observation factors: rendering and point-to-surface factors weighted as the shared
observation model's objective (``gom_graph.observation_model``).

Both factor kinds of one object are built together, because their weights depend on all of the
object's views (each sampled pixel or point stands for its share of the object's pools), and so
that the graph's error of an object is ``observation_weight`` times its number of sampled pixels
times the objective the per-object mapper descends.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import gtsam
import numpy as np
import torch

from gom_graph.factors.points import (PointEstimate, PointFactorBatch, PointFactorConfig,
                                      sample_points, weighted_huber_noise)
from gom_graph.factors.rendering import FactorBatch, RenderFactorConfig, object_samples
from gom_graph.observation_model import ObservationModel, object_scale, point_weights
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObservationFactorConfig:
    """Which observation factors link an object to the cameras that see it."""

    rendering: bool = True
    """Rendering factors (depth, silhouette, miss, colour at sampled pixels)."""
    points: bool = True
    """Point-to-surface factors (observed depth points against the object's sdf): a wide basin
    that pulls drifted cameras back where the silhouettes no longer overlap."""
    points: bool = True
    max_points: int = 64
    """Depth points per (object, view) point factor."""


def factor_config(base: RenderFactorConfig, mapper_config) -> RenderFactorConfig:
    """The rendering-factor settings with the mapper's observation model and opacity sharpness
    (one objective for both halves of the alternation)."""
    if mapper_config is None:
        return base
    render = dataclasses.replace(base.render, sharpness=mapper_config.render.sharpness,
                                 box_pad=mapper_config.render.box_pad)
    return dataclasses.replace(base, model=mapper_config.observation_model(), render=render)


def point_config(model: ObservationModel, max_points: int, seed: int,
                 closed_form_jacobian: bool = True) -> PointFactorConfig:
    """Point-factor settings of the observation model (``closed_form_jacobian``: the
    rendering factors' setting, so that one switch sets both)."""
    return PointFactorConfig(max_points=max_points, sigma=model.point_sigma,
                             robust_k=model.huber_delta,
                             noise_reference_depth=model.noise_reference_depth,
                             normal_metric=model.point_normal_metric, seed=seed,
                             closed_form_jacobian=closed_form_jacobian)


@dataclass
class ObjectFactorKeys:
    """The keys of one object and of the cameras of its views."""

    pose_key: int
    scale_key: int
    camera_keys: list[int]


@dataclass
class ObjectEstimate:
    """The object's and its views' cameras' estimates the factors are built at (they fix the
    point factors' normals of the metric conversion, ``factors.points``)."""

    T_world_obj: np.ndarray
    """4 x 4 rigid object pose."""
    log_scale: np.ndarray
    """(3,) log half-extents."""
    cameras: list[np.ndarray]
    """4 x 4 camera pose of each view, in the order of the views."""

    def of_view(self, i: int) -> PointEstimate:
        return PointEstimate(self.T_world_obj, self.log_scale, self.cameras[i])


def add_observation_factors(graph: gtsam.NonlinearFactorGraph, keys: ObjectFactorKeys,
                            views: list[tuple[RGBDFrame, np.ndarray]], latent: torch.Tensor,
                            render_batch: FactorBatch, point_batch: PointFactorBatch | None,
                            config: ObservationFactorConfig,
                            estimate: ObjectEstimate | None = None) -> int:
    """Add one object's rendering and point factors to ``graph``; returns how many.
    ``estimate``: the current object and camera estimates: with the model's
    ``point_normal_metric`` the point factors' metric conversion reads the field's normals there
    (None, or without it: the geometric mean of the half-extents)."""
    render_config = render_batch.config
    samples = object_samples(views, render_config)
    n_sampled = sum(s.n_pixels for s in samples if s is not None)
    added = 0
    if config.rendering:
        for sample, camera in zip(samples, keys.camera_keys):
            if sample is not None:
                graph.add(render_batch.add(keys.pose_key, keys.scale_key, camera, sample, latent))
                added += 1
    if config.points and point_batch is not None and render_config.model.points_weight > 0:
        added += _add_point_factors(graph, keys, views, latent, point_batch, render_config,
                                    n_sampled, estimate)
    return added


def _add_point_factors(graph: gtsam.NonlinearFactorGraph, keys: ObjectFactorKeys,
                       views: list[tuple[RGBDFrame, np.ndarray]], latent: torch.Tensor,
                       batch: PointFactorBatch, render_config: RenderFactorConfig,
                       n_sampled_pixels: int, estimate: ObjectEstimate | None) -> int:
    rng = np.random.default_rng(batch.config.seed)
    samples = [sample_points(frame, mask, batch.config, rng) for frame, mask in views]
    if estimate is not None:
        samples = [s if s is None else batch.with_normals(s, latent, **vars(estimate.of_view(i)))
                   for i, s in enumerate(samples)]
    used = [(s, c, s.pool_size or s.n_points)
            for s, c in zip(samples, keys.camera_keys) if s is not None]
    if not used:
        return 0
    scale = object_scale(max(n_sampled_pixels, sum(s.n_points for s, _, _ in used)),
                         render_config.observation_weight)
    weights = point_weights([p for _, _, p in used], [s.n_points for s, _, _ in used],
                            render_config.model, scale)
    for (sample, camera, _), weight in zip(used, weights):
        sample.weight = float(weight)
        noise = weighted_huber_noise(sample.n_points, batch.config.robust_k, sample.weight)
        graph.add(batch.add(keys.pose_key, keys.scale_key, camera, sample, latent, noise))
    return len(used)

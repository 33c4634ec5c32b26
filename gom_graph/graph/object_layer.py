"""The object layer: objects for a host SLAM pipeline that owns its own GTSAM graph and iSAM2
(and the object half of ``graph.incremental.IncrementalMapper``).

The host keeps its keyframe keys (any Pose3 keys) and its optimiser. Per keyframe it hands the
layer the key, the frame (with instance masks) and its current camera estimate, and gets back an
``ObjectUpdate``: new object Values and factors (rendering factors, weak priors) to pass to its
own ``isam.update``. After the update the host reports the iSAM2 indices of those factors with
``commit``, so that the layer can later ask for them to be removed when it refines shape latents
(``refine`` returns replacement factors plus ``remove_indices``)::

    update = layer.add_keyframe(key, frame, T_world_cam_estimate)
    graph.push_back(update.factors); values.insert(update.values)       # after the host's own
    result = isam.update(graph, values)
    layer.commit(update, list(result.getNewFactorsIndices())[n_host_factors:])
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Callable

import gtsam
import numpy as np

from gom_graph.errors import InputError
from gom_graph.factors.rendering import (FactorBatch, RenderFactorConfig, sample_pixels,
                                         weigh_samples)
from gom_graph.factors.points import PointFactorBatch, sample_points, weighted_huber_noise
from gom_graph.graph.observation_factors import (ObservationFactorConfig, factor_config,
                                                 point_config)
from gom_graph.observation_model import object_scale, point_weights
from gom_graph.graph import keys
from gom_graph.graph.association import AssociationConfig, Associator
from gom_graph.graph.objects import (LatentRefiner, ObjectPriorConfig, ObjectRecord,
                                     default_refiner, detail_spec, joint_covariance,
                                     make_observation, mapped_object, object_field, object_latent,
                                     object_prior_factors, object_values, state_pose,
                                     with_camera, with_pose)
from gom_graph.graph.refinement import Refinement
from gom_graph.results import MappedObject
from gom_graph.types import RGBDFrame
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObjectLayerConfig:
    """Settings of the object layer."""

    factor: RenderFactorConfig = RenderFactorConfig()
    """How rendering factors are built (their observation model is the mapper's)."""
    observation_factors: ObservationFactorConfig = ObservationFactorConfig()
    """Which observation factors (rendering, point-to-surface) each view adds."""
    association: AssociationConfig = AssociationConfig()
    """Data association (``min_frames`` is not applied: objects enter the graph when first seen,
    held by weak priors)."""
    object_priors: ObjectPriorConfig = ObjectPriorConfig()
    """Weak priors added with each new object."""
    pose_key: Callable[[int], int] = keys.object_pose_key
    """Object id -> Pose3 key (change it if the host already uses the symbol 'o')."""
    scale_key: Callable[[int], int] = keys.object_scale_key
    """Object id -> Vector3 log-scale key (symbol 's' by default)."""


@dataclass
class ObjectUpdate:
    """What the host adds to (and removes from) its graph."""

    factors: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    """Initial values of the new object keys only (never keys the host already has)."""
    remove_indices: list[int] = field(default_factory=list)
    """iSAM2 factor indices the host should remove in the same update."""
    owners: list[tuple[int, tuple[Any, int] | None]] = field(default_factory=list)
    """Per factor: (object id, (factor batch, entry id) of an observation factor, or None for
    priors)."""


@dataclass
class _LayerObject:
    record: ObjectRecord
    """The object's id, label, state and observations."""
    cameras: list[int] = field(default_factory=list)
    """Host camera key of each observation (aligned with record.observations)."""
    factor_indices: list[int] = field(default_factory=list)
    """Host iSAM2 indices of this object's observation (rendering and point) factors."""
    entries: list[tuple[Any, int]] = field(default_factory=list)
    """(factor batch, entry id) of each observation factor (aligned with factor_indices)."""


class ObjectLayer:
    """Objects for a host pose graph: association, factors, latent refinement, covariances.

    ``refinement`` initialises and refines the objects (prompts, mode, local or on an
    executor); ``mapper`` is the short form of ``Refinement(mapper)``; neither: the package's
    ObjectMapper with ``mapper_config``, built on first use."""

    def __init__(self, prior: Any, config: ObjectLayerConfig = ObjectLayerConfig(),
                 mapper: LatentRefiner | None = None, sink: Sink = NullSink(),
                 mapper_config: Any = None, refinement: Refinement | None = None) -> None:
        if mapper is not None and refinement is not None:
            raise InputError("pass a mapper or a refinement, not both (a Refinement holds its mapper)")
        self.prior = prior
        self.config = config
        self.sink = sink
        self._refinement = refinement if refinement is not None else (
            None if mapper is None else Refinement(mapper, mapper_config=mapper_config))
        self._mapper_config = (mapper_config if self._refinement is None
                               else self._refinement.mapper_config)
        self.detail_spec = detail_spec(prior, self._mapper_config)
        """Detail grid sizes of the objects' codes (None: raw latents)."""
        self.factor_config = factor_config(config.factor, self._mapper_config)
        """The rendering factors' settings with the mapper's observation model."""
        field_model = object_field(prior, self.detail_spec)
        self.batch = FactorBatch(field_model, self.factor_config)
        self.point_batch = PointFactorBatch(field_model, point_config(
            self.factor_config.model, config.observation_factors.max_points, self.factor_config.seed,
            self.factor_config.closed_form_jacobian))
        self.associator = Associator(config.association)
        self.objects: dict[int, _LayerObject] = {}
        self.frames: dict[int, RGBDFrame] = {}
        """Host camera key -> frame."""
        self.refine_calls = 0
        """How many times ``refine`` ran (the round index of its executor seeds)."""

    @property
    def refinement(self) -> Refinement:
        if self._refinement is None:
            self._refinement = Refinement(default_refiner(self.prior, self.sink, self._mapper_config),
                                          mapper_config=self._mapper_config)
        return self._refinement

    def keys_of(self, object_id: int) -> tuple[int, int]:
        return self.config.pose_key(object_id), self.config.scale_key(object_id)

    # -------------------------------------------------------------- per keyframe
    def add_keyframe(self, camera_key: int, frame: RGBDFrame, T_world_cam: np.ndarray) -> ObjectUpdate:
        """Associate the frame's detections and return the new values and factors."""
        T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
        frame = with_camera(frame, T_world_cam)
        self.frames[camera_key] = frame
        assignment = self.associator.update(frame, T_world_cam)
        update = ObjectUpdate(gtsam.NonlinearFactorGraph(), gtsam.Values())
        by_track: dict[int, list[int]] = {}
        for instance_id, track_id in assignment.items():
            by_track.setdefault(track_id, []).append(instance_id)
        for track_id, instance_ids in sorted(by_track.items()):
            mask = np.isin(frame.instance_mask, instance_ids)
            obj = self.objects.get(track_id)
            if obj is None:
                obj = self._new_object(track_id, frame, mask, update)
            obj.record.observations.append((frame.index, mask))
            obj.cameras.append(camera_key)
            self._add_render_factor(obj, camera_key, frame, mask, update)
        return update

    def commit(self, update: ObjectUpdate, indices: list[int]) -> None:
        """Record the host's iSAM2 indices of ``update.factors`` (same order)."""
        if len(indices) != len(update.owners):
            raise ValueError(f"commit got {len(indices)} indices for {len(update.owners)} factors")
        for index, (object_id, entry) in zip(indices, update.owners):
            if entry is not None:
                self.objects[object_id].factor_indices.append(int(index))
                self.objects[object_id].entries.append(entry)

    def _new_object(self, track_id: int, frame: RGBDFrame, mask: np.ndarray,
                    update: ObjectUpdate) -> _LayerObject:
        label = self.associator.tracks[track_id].label
        state = self.refinement.initialise([make_observation(frame, mask)], label)
        record = ObjectRecord(track_id, label, state)
        obj = _LayerObject(record)
        self.objects[track_id] = obj
        pose_key, scale_key = self.keys_of(track_id)
        values = object_values(record)
        update.values.insert(pose_key, values.atPose3(record.pose_key))
        update.values.insert(scale_key, values.atVector(record.scale_key))
        priors = object_prior_factors(record, self.config.object_priors, pose_key, scale_key,
                                      self.factor_config.observation_weight)
        update.factors.push_back(priors)
        update.owners.extend([(track_id, None)] * priors.size())
        log.info("new object %d (%s) from frame %d", track_id, label, frame.index)
        return obj

    def _add_render_factor(self, obj: _LayerObject, camera_key: int, frame: RGBDFrame,
                           mask: np.ndarray, update: ObjectUpdate) -> None:
        sample = sample_pixels(frame, mask, self.factor_config)
        if sample is None:
            return
        # views arrive one at a time: each is weighted on its own (its factor's error is
        # observation_weight x its pixels x the mapper's objective of that view)
        weigh_samples([sample], self.factor_config)
        pose_key, scale_key = self.keys_of(obj.record.object_id)
        latent = object_latent(self.prior, obj.record.state, self.detail_spec)
        entry_id = len(self.batch)
        update.factors.add(self.batch.add(pose_key, scale_key, camera_key, sample, latent))
        update.owners.append((obj.record.object_id, (self.batch, entry_id)))
        if not (self.config.observation_factors.points and self.factor_config.model.points_weight > 0):
            return
        points = sample_points(frame, mask, self.point_batch.config)
        if points is None:
            return
        rigid, log_scale = state_pose(obj.record.state)  # normals at the current estimates
        points = self.point_batch.with_normals(points, latent, rigid.matrix(), log_scale,
                                               frame.T_world_cam)
        # the view's points weighted as the batch back-end weighs one view (observation_model)
        points.weight = point_weights([points.n_points], [points.n_points], self.factor_config.model,
                                      object_scale(sample.n_pixels, self.factor_config.observation_weight))[0]
        entry_id = len(self.point_batch)
        noise = weighted_huber_noise(points.n_points, self.point_batch.config.robust_k, points.weight)
        update.factors.add(self.point_batch.add(pose_key, scale_key, camera_key, points, latent, noise))
        update.owners.append((obj.record.object_id, (self.point_batch, entry_id)))

    # -------------------------------------------------------------- latents
    def refine(self, estimate: gtsam.Values, iterations: int,
               object_ids: list[int] | None = None) -> ObjectUpdate:
        """Refine latents with the host's poses fixed; returns the replacement rendering
        factors and the indices of the old ones to remove (pass both to one iSAM2 update)."""
        update = ObjectUpdate(gtsam.NonlinearFactorGraph(), gtsam.Values())
        chosen = [self.objects[i] for i in (object_ids if object_ids is not None else list(self.objects))]
        for obj in chosen:
            self._sync_pose(obj, estimate)
        observations = [[make_observation(with_camera(self.frames[c], estimate.atPose3(c).matrix()), m)
                         for c, (_, m) in zip(obj.cameras, obj.record.observations)] for obj in chosen]
        self.refinement.refine([obj.record for obj in chosen], observations, iterations,
                               self.refine_calls)
        self.refine_calls += 1
        for obj in chosen:
            update.remove_indices.extend(obj.factor_indices)
            for batch, entry_id in obj.entries:
                batch.deactivate(entry_id)
            obj.factor_indices, obj.entries = [], []
            for camera_key, (_, mask) in zip(obj.cameras, obj.record.observations):
                frame = with_camera(self.frames[camera_key], estimate.atPose3(camera_key).matrix())
                self._add_render_factor(obj, camera_key, frame, mask, update)
        return update

    def _sync_pose(self, obj: _LayerObject, estimate: gtsam.Values) -> None:
        pose_key, scale_key = self.keys_of(obj.record.object_id)
        obj.record.state = with_pose(obj.record.state, estimate.atPose3(pose_key),
                                     estimate.atVector(scale_key))

    # -------------------------------------------------------------- results
    def covariance(self, source: gtsam.ISAM2 | gtsam.Marginals, object_id: int) -> np.ndarray:
        """9x9 marginal covariance [rot, trans, log-scale] from the host's iSAM2 or Marginals."""
        return joint_covariance(source, *self.keys_of(object_id))

    def mapped_objects(self, estimate: gtsam.Values,
                       covariance_source: gtsam.ISAM2 | gtsam.Marginals | None = None,
                       mesh_resolution: int = 0) -> list[MappedObject]:
        """The objects at the host's estimate (covariances from ``covariance_source``, meshes
        at ``mesh_resolution`` when > 0)."""
        out = []
        for object_id, obj in self.objects.items():
            self._sync_pose(obj, estimate)
            pose_key, scale_key = self.keys_of(object_id)
            cov = self.covariance(covariance_source, object_id) if covariance_source is not None else None
            out.append(mapped_object(obj.record, self.prior, estimate.atPose3(pose_key),
                                     estimate.atVector(scale_key), cov, mesh_resolution,
                                     self.detail_spec, self.refinement.prompt_of(obj.record.label)))
        return out

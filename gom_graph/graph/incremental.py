"""The incremental back-end: keyframes arrive one at a time and iSAM2 (Dogleg steps) keeps the
estimate up to date.

``IncrementalMapper`` is a thin host around ``graph.object_layer.ObjectLayer``: it owns the
odometry chain and the iSAM2 instance, the layer owns the objects. ``map_incremental`` runs it
over a whole sequence and returns the same ``MapResult`` as the batch ``map_sequence``
(``backend.incremental: true`` in a run's config).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import gtsam
import numpy as np

from gom_graph.errors import InputError
from gom_graph.factors.priors import odometry_factor, pose_prior
from gom_graph.graph import keys
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.graph.object_layer import ObjectLayer, ObjectLayerConfig
from gom_graph.graph.odometry_noise import noise_covariance, step_noise_model, step_noise_models
from gom_graph.graph.objects import LatentRefiner
from gom_graph.graph.refinement import Refinement
from gom_graph.graph.step_check import (CheckedStep, failure_covariance, measure_step,
                                        object_points, step_factor)
from gom_graph.results import MappedObject, MapResult
from gom_graph.types import RGBDFrame
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)


def isam2_params(relinearize_threshold: float = 1e-3) -> gtsam.ISAM2Params:
    """iSAM2 with Dogleg steps (Gauss-Newton steps diverged with weak priors)."""
    params = gtsam.ISAM2Params()
    params.setOptimizationParams(gtsam.ISAM2DoglegParams())
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = 1
    return params


class IncrementalMapper:
    """Frames arrive one at a time; iSAM2 (Dogleg) keeps the estimate up to date.

    ``refinement`` (or ``mapper``, its short form) initialises and refines the objects, as in
    ``graph.batch.map_sequence``. The sink gets the refinement's loss histories; logging the
    map is the caller's.
    """

    def __init__(self, prior: Any, config: BackendConfig = BackendConfig(), sink: Sink = NullSink(),
                 mapper: LatentRefiner | None = None, odometry_noise: Any = (0.01, 0.02),
                 refinement: Refinement | None = None) -> None:
        self.config = config
        self.sink = sink
        self.odometry_noise = step_noise_model(odometry_noise)
        self.layer = ObjectLayer(prior, ObjectLayerConfig(
            factor=config.factor, association=config.association,
            object_priors=config.object_priors), mapper=mapper, sink=sink, refinement=refinement)
        self.isam = gtsam.ISAM2(isam2_params(config.isam_relinearize_threshold))
        self._last: tuple[int, np.ndarray] | None = None
        """(frame index, odometry T_world_cam) of the previous frame."""
        self.n_frames = 0
        self.timestamps: dict[int, float] = {}
        """Frame index -> timestamp of every frame added."""
        self.odometry: dict[int, np.ndarray] = {}
        """The front-end's pose of each keyframe (before the graph)."""
        self.checked_steps: list[CheckedStep] = []
        """Odometry steps the objects measured (``graph.step_check``, ``backend.step_check``)."""
        self._window: list[tuple[int, np.ndarray]] = []
        """(frame index, object points) of the last ``step_check.window`` keyframes."""

    def add_frame(self, frame: RGBDFrame, T_world_cam_odometry: np.ndarray,
                  odometry_noise: Any = None) -> gtsam.ISAM2Result:
        """Add a keyframe with its odometry pose (``odometry_noise``: of the step from the
        previous keyframe, default the mapper's); returns the last iSAM2 result."""
        key = keys.camera_key(frame.index)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        T_odom = np.asarray(T_world_cam_odometry, dtype=np.float64)
        check = self.config.step_check
        points = object_points(frame, check.max_depth) if check.enabled else None
        if self._last is None:
            T_init = T_odom
            graph.add(pose_prior(key, T_odom, self.config.gauge_sigma, self.config.gauge_sigma))
        else:
            prev_index, prev_odom = self._last
            prev_est = self.isam.calculateEstimatePose3(keys.camera_key(prev_index))
            step = gtsam.Pose3(prev_odom).between(gtsam.Pose3(T_odom))
            T_init = prev_est.compose(step).matrix()
            noise = self.odometry_noise if odometry_noise is None else step_noise_model(odometry_noise)
            measured = self._measure_step(frame, points, step.matrix(), noise)
            if measured is not None:
                T_init = prev_est.matrix() @ measured.T_prev_cur
                graph.add(step_factor(keys.camera_key(prev_index), key, measured,
                                      self.config.odometry_robust_k))
                if measured.contradicted:
                    noise = gtsam.noiseModel.Gaussian.Covariance(
                        failure_covariance(self.config.step_check))
            graph.add(odometry_factor(keys.camera_key(prev_index), key, prev_odom, T_odom, noise))
        if points is not None:
            self._window = (self._window + [(frame.index, points)])[-check.window:]
        values.insert(key, gtsam.Pose3(T_init))
        n_host = graph.size()
        update = self.layer.add_keyframe(key, frame, T_init)
        graph.push_back(update.factors)
        values.insert(update.values)
        result = self.isam.update(graph, values)
        self.layer.commit(update, list(result.getNewFactorsIndices())[n_host:])
        self._last = (frame.index, T_odom)
        self.timestamps[frame.index] = frame.timestamp
        self.odometry[frame.index] = T_odom
        self.n_frames += 1
        if self.config.refine_every and self.n_frames % self.config.refine_every == 0:
            result = self._refine_latents()
        for _ in range(self.config.isam_extra_updates):
            result = self.isam.update()
        return result

    def _measure_step(self, frame: RGBDFrame, points: np.ndarray | None, odo_step: np.ndarray,
                      noise: gtsam.noiseModel.Base) -> CheckedStep | None:
        """The step to ``frame`` as its object points measure it against the last keyframes
        (at their current estimates); None when off, when the step's noise has no covariance
        (a robust model) or when the objects cannot judge it."""
        covariance = noise_covariance(noise)
        if points is None or not self._window or covariance is None:
            return None
        window = [(self.isam.calculateEstimatePose3(keys.camera_key(f)).matrix(), p)
                  for f, p in self._window]
        step = measure_step(points, window, odo_step, covariance,
                            len(self.checked_steps), self.config.step_check,
                            f"keyframe {frame.index}")
        if step is not None:
            self.checked_steps.append(step)
        return step

    def _refine_latents(self) -> gtsam.ISAM2Result:
        update = self.layer.refine(self.isam.calculateEstimate(), self.config.refine_iterations)
        result = self.isam.update(update.factors, gtsam.Values(), update.remove_indices)
        self.layer.commit(update, list(result.getNewFactorsIndices()))
        return result

    def estimate(self, mesh_resolution: int = 0) -> MapResult:
        """Current map (covariances from iSAM2 when configured; meshes at ``mesh_resolution``
        when > 0)."""
        values = self.isam.calculateEstimate()
        cameras = {int(gtsam.Symbol(k).index()): values.atPose3(k).matrix()
                   for k in values.keys() if gtsam.Symbol(k).chr() == ord("x")}
        cov_source = self.isam if self.config.compute_covariances else None
        return MapResult(objects=self.layer.mapped_objects(values, cov_source, mesh_resolution),
                         T_world_cam=cameras, timestamps=dict(self.timestamps),
                         T_world_cam_odometry=dict(self.odometry))

    def graph_error(self) -> float:
        """Error of iSAM2's factors at the current estimate."""
        return float(self.isam.getFactorsUnsafe().error(self.isam.calculateEstimate()))

    def covariance(self, object_id: int) -> np.ndarray:
        """9x9 marginal covariance [rot, trans, log-scale] of an object."""
        return self.layer.covariance(self.isam, object_id)


def seen_enough(objects: list[MappedObject], min_frames: int) -> list[MappedObject]:
    """The objects observed in at least ``min_frames`` keyframes (the others are logged)."""
    kept = [o for o in objects if len(o.observed_frames) >= min_frames]
    for obj in objects:
        if len(obj.observed_frames) < min_frames:
            log.info("object %d (%s): seen in %d keyframe(s) < association.min_frames = %d; "
                     "left out of the map", obj.object_id, obj.category, len(obj.observed_frames),
                     min_frames)
    return kept


def map_incremental(frames: list[RGBDFrame], odometry_poses: list[np.ndarray], odometry_noise: Any,
                    prior: Any, config: BackendConfig = BackendConfig(), sink: Sink = NullSink(),
                    mapper: LatentRefiner | None = None,
                    refinement: Refinement | None = None) -> MapResult:
    """``map_sequence``'s contract, frame by frame: every keyframe goes through
    ``IncrementalMapper.add_frame`` in order; the result is the final estimate (meshes at
    ``config.mesh_resolution``, None: the mapper's) without the objects seen in fewer than
    ``association.min_frames`` keyframes, as in batch mode. The sink gets the final graph
    error."""
    if not frames:
        raise InputError("map_incremental needs at least one frame")
    if len(odometry_poses) != len(frames):
        raise InputError(f"{len(frames)} frames but {len(odometry_poses)} odometry poses")
    started = time.perf_counter()
    noise = (0.01, 0.02) if odometry_noise is None else odometry_noise
    steps = step_noise_models(noise, len(frames) - 1)
    inc = IncrementalMapper(prior, config, sink, mapper, steps[0] if steps else (0.01, 0.02),
                            refinement)
    for k, (frame, T) in enumerate(zip(frames, odometry_poses)):
        inc.add_frame(frame, T, steps[k - 1] if k > 0 else None)
    result = inc.estimate(inc.layer.refinement.mesh_resolution(config.mesh_resolution))
    result.objects = seen_enough(result.objects, config.association.min_frames)
    error = inc.graph_error()
    sink.log_scalar("graph/error", error, 0)
    result.stats.update({"n_objects": float(len(result.objects)), "graph_error": error,
                         "frames": float(inc.n_frames), "seconds": time.perf_counter() - started,
                         "steps_checked": float(len(inc.checked_steps)),
                         "steps_contradicted": float(sum(s.contradicted for s in inc.checked_steps))})
    return result

"""The batch back-end: a whole sequence of keyframes, alternating latent refinement and
Levenberg-Marquardt solves.

Each round: (a) every object's latent is refined with poses fixed (``graph.refinement``), then
(b) one graph solve over cameras X(k), object poses O(i) and log-scales S(i) with latents fixed.

``BatchProblem.build`` assembles the graph from small named parts (``camera_factors``,
``object_factors``); a new kind of factor is one more part.
"""

from __future__ import annotations

import copy
import logging
import time
from typing import Any

import gtsam
import numpy as np

from gom_graph.errors import InputError
from gom_graph.factors.priors import odometry_factor, pose_prior
from gom_graph.factors.points import PointFactorBatch
from gom_graph.factors.rendering import FactorBatch
from gom_graph.graph import keys
from gom_graph.graph.association import ObjectTrack, associate
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.graph.objects import (LatentRefiner, ObjectRecord, default_refiner, detail_spec,
                                     joint_covariance, make_observation, mapped_object,
                                     object_field, object_latent, object_prior_factors,
                                     object_values, state_pose, with_camera, with_pose)
from gom_graph.graph.observation_factors import (ObjectEstimate, ObjectFactorKeys,
                                                 add_observation_factors,
                                                 factor_config, point_config)
from gom_graph.graph.odometry_noise import noise_covariance, robust_odometry, step_noise_models
from gom_graph.graph.reanchor import anchored_pose, better_pose, mean_correction, needs_reanchor
from gom_graph.graph.refinement import Refinement
from gom_graph.graph.step_check import CheckedStep, check_steps, failure_covariance, step_factor
from gom_graph.results import MapResult
from gom_graph.types import RGBDFrame
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)


class BatchProblem:
    """Cameras + objects of a whole sequence, solved with Levenberg-Marquardt."""

    def __init__(self, frames: list[RGBDFrame], odometry_poses: list[np.ndarray],
                 odometry_noise: Any, prior: Any, config: BackendConfig,
                 mapper_config: Any = None) -> None:
        self.frames = {f.index: f for f in frames}
        self.order = [f.index for f in frames]
        self.odometry = {f.index: np.asarray(T, dtype=np.float64) for f, T in zip(frames, odometry_poses)}
        self.base_step_noises = step_noise_models(odometry_noise, len(frames) - 1)
        self.step_noises = [robust_odometry(n, config.odometry_robust_k)
                            for n in self.base_step_noises]
        """Noise model of each odometry step (``order[i]`` -> ``order[i + 1]``)."""
        self.prior = prior
        self.config = config
        self.factor_config = factor_config(config.factor, mapper_config)
        """The rendering factors' settings: the mapper's observation model (one objective)."""
        self.detail_spec = detail_spec(prior, mapper_config)
        self.field_model = object_field(prior, self.detail_spec)
        self.cameras: dict[int, np.ndarray] = dict(self.odometry)
        self.initial_cameras: dict[int, np.ndarray] = dict(self.odometry)
        """Where the graph's cameras start: the odometry, with the step check's corrections."""
        self.objects: dict[int, ObjectRecord] = {}
        self.last_graph: gtsam.NonlinearFactorGraph | None = None
        self.last_values: gtsam.Values | None = None
        self.n_reanchored = 0
        """Objects that took their re-anchored pose, over all solves."""
        self.n_refinements_undone = 0
        """Latent refinements undone because they raised the objective (``keep_better``)."""
        self.n_solves_rejected = 0
        """Graph solves not taken because they moved a camera implausibly far (``implausible``)."""
        self.checked_steps: list[CheckedStep] = []
        """Keyframe steps the objects' depth measured (``check_odometry``): each is a factor of
        the chain; the odometry factor of a step they contradict has the failure covariance."""

    def check_odometry(self) -> None:
        """``graph.step_check``, before association: the steps the objects' depth measures
        become factors of the chain and start the cameras; the odometry factor of a step they
        contradict gets the failure covariance."""
        if not self.config.step_check.enabled or len(self.order) < 2:
            return
        frames = [self.frames[f] for f in self.order]
        covariances = [noise_covariance(m) for m in self.base_step_noises]
        check = check_steps(frames, [self.odometry[f] for f in self.order], covariances,
                            self.config.step_check)
        self.cameras = {f: T for f, T in zip(self.order, check.cameras)}
        self.initial_cameras = dict(self.cameras)
        self.checked_steps = check.steps
        failure = gtsam.noiseModel.Gaussian.Covariance(failure_covariance(self.config.step_check))
        for step in check.contradicted:
            self.step_noises[step.index] = robust_odometry(failure, self.config.odometry_robust_k)

    def observations_of(self, record: ObjectRecord) -> list:
        """The object's observations, placed with the current camera estimates."""
        return [make_observation(with_camera(self.frames[f], self.cameras[f]), mask)
                for f, mask in record.observations]

    def camera_factors(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Camera values, the gauge prior on the first camera and the odometry chain."""
        first = self.order[0]
        for k in self.order:
            values.insert(keys.camera_key(k), gtsam.Pose3(self.cameras[k]))
        graph.add(pose_prior(keys.camera_key(first), self.odometry[first], self.config.gauge_sigma,
                             self.config.gauge_sigma))
        for a, b, noise in zip(self.order[:-1], self.order[1:], self.step_noises):
            graph.add(odometry_factor(keys.camera_key(a), keys.camera_key(b), self.odometry[a],
                                      self.odometry[b], noise))
        for step in self.checked_steps:
            graph.add(step_factor(keys.camera_key(self.order[step.index]),
                                  keys.camera_key(self.order[step.index + 1]), step,
                                  self.config.odometry_robust_k))

    def object_factors(self, record: ObjectRecord, graph: gtsam.NonlinearFactorGraph,
                       values: gtsam.Values, batches: tuple[FactorBatch, PointFactorBatch]) -> None:
        """One object's values, its weak priors and its observation factors (rendering and
        point-to-surface, weighted as the shared observation model's objective)."""
        values.insert(object_values(record))
        graph.push_back(object_prior_factors(record, self.config.object_priors,
                                             weight=self.factor_config.observation_weight))
        self.observation_factors(record, graph, batches)

    def observation_factors(self, record: ObjectRecord, graph: gtsam.NonlinearFactorGraph,
                            batches: tuple[FactorBatch, PointFactorBatch],
                            pose: tuple[gtsam.Pose3, np.ndarray] | None = None) -> int:
        """Only the object's observation factors (``graph.observation_factors``), built at
        ``pose`` (rigid pose, log-scale; default: the record's state) and the current cameras."""
        latent = object_latent(self.prior, record.state, self.detail_spec)
        views = [(self.frames[f], mask) for f, mask in record.observations]
        object_keys = ObjectFactorKeys(record.pose_key, record.scale_key,
                                       [keys.camera_key(f) for f, _ in record.observations])
        rigid, log_scale = pose if pose is not None else state_pose(record.state)
        estimate = ObjectEstimate(rigid.matrix(), np.asarray(log_scale, dtype=np.float64),
                                  [self.cameras[f] for f, _ in record.observations])
        return add_observation_factors(graph, object_keys, views, latent, batches[0], batches[1],
                                       self.config.observation_factors, estimate)

    def new_batches(self) -> tuple[FactorBatch, PointFactorBatch]:
        """Empty rendering and point factor batches on the objects' field."""
        return (FactorBatch(self.field_model, self.factor_config),
                PointFactorBatch(self.field_model, point_config(
                    self.factor_config.model, self.config.observation_factors.max_points,
                    self.factor_config.seed, self.factor_config.closed_form_jacobian)))

    def build(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, FactorBatch]:
        """The graph of the current estimate (latents fixed)."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.camera_factors(graph, values)
        batches = self.new_batches()
        for record in self.objects.values():
            self.object_factors(record, graph, values, batches)
        return graph, values, batches[0]

    def solve(self) -> tuple[float, float, float]:
        """One LM solve; updates cameras and object poses. Returns (error before, after, max move)."""
        graph, values, _ = self.build()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.lm_max_iterations)
        params.setRelativeErrorTol(self.config.lm_relative_tol)
        cameras_before = dict(self.cameras)
        poses_before = {i: state_pose(r.state)[0] for i, r in self.objects.items()}
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        if self.implausible(result):
            self.n_solves_rejected += 1
            self.last_graph, self.last_values = graph, values
            return graph.error(values), graph.error(values), 0.0
        pose_keys = [keys.camera_key(i) for i in self.order] + [r.pose_key for r in self.objects.values()]
        moved = max((float(np.abs(values.atPose3(k).localCoordinates(result.atPose3(k))).max())
                     for k in pose_keys), default=0.0)
        for k in self.order:
            self.cameras[k] = result.atPose3(keys.camera_key(k)).matrix()
        for record in self.objects.values():
            record.state = with_pose(record.state, result.atPose3(record.pose_key),
                                     result.atVector(record.scale_key))
        self.last_graph, self.last_values = graph, result
        self.n_reanchored += self.reanchor(cameras_before, poses_before)
        return graph.error(values), graph.error(result), float(moved)

    def implausible(self, result: gtsam.Values) -> bool:
        """Whether the solve moved a camera farther from its initial pose (the odometry's, or the
        step check's where the objects measured the step) than ``max_camera_correction`` (a
        diverged solve: the result is then not taken)."""
        limit = self.config.max_camera_correction
        if limit is None:
            return False
        worst = max(float(np.linalg.norm(result.atPose3(keys.camera_key(k)).translation()
                                         - self.initial_cameras[k][:3, 3])) for k in self.order)
        if worst > limit:
            log.warning("graph solve rejected: it moved a camera %.2f m from its initial pose "
                        "(backend.max_camera_correction = %.2f m); the cameras are kept", worst,
                        limit)
            return True
        return False

    def reanchor(self, cameras_before: dict[int, np.ndarray],
                 poses_before: dict[int, gtsam.Pose3]) -> int:
        """Offer every object whose cameras the solve moved its pre-solve pose moved with them
        (``graph.reanchor``); returns how many took it."""
        taken = 0
        for object_id, record in self.objects.items():
            frames = [f for f, _ in record.observations]
            T = mean_correction(cameras_before, self.cameras, frames)
            if not needs_reanchor(cameras_before, self.cameras, frames, T, self.config.reanchor):
                continue
            pose, log_scale = state_pose(record.state)
            best, changed = better_pose(lambda p: self.observation_error(record, p, log_scale),
                                        pose, anchored_pose(T, poses_before[object_id]))
            if changed:
                record.state = with_pose(record.state, best, log_scale)
                taken += 1
        if taken:
            log.info("%d object(s) re-anchored to their corrected cameras", taken)
        return taken

    def snapshot(self, records: list[ObjectRecord]) -> dict[int, tuple[Any, float]]:
        """Each record's state (a copy) and its observation error, before a refinement."""
        return {r.object_id: (copy.deepcopy(r.state), self.observation_error(r, *state_pose(r.state)))
                for r in records}

    def keep_better(self, records: list[ObjectRecord], saved: dict[int, tuple[Any, float]],
                    tolerance: float | None) -> int:
        """Undo a refinement that raised an object's observation error (the graph's objective,
        on its fixed samples) by more than ``tolerance`` (a fraction; None: keep every
        refinement). Returns how many were undone."""
        if tolerance is None:
            return 0
        undone = 0
        for record in records:
            state, error_before = saved[record.object_id]
            if getattr(state, "base", None) != getattr(record.state, "base", None):
                continue  # the mode switched the shape's base (scratch): not comparable
            error_after = self.observation_error(record, *state_pose(record.state))
            if error_after > (1.0 + tolerance) * error_before:
                log.info("object %d: refinement raised its observation error %.4g -> %.4g; "
                         "undone", record.object_id, error_before, error_after)
                record.state = state
                undone += 1
        self.n_refinements_undone += undone
        return undone

    def observation_error(self, record: ObjectRecord, pose: gtsam.Pose3,
                          log_scale: np.ndarray) -> float:
        """The object's observation factors' error at ``pose`` under the current cameras."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        for f, _ in record.observations:
            values.insert(keys.camera_key(f), gtsam.Pose3(self.cameras[f]))
        values.insert(record.pose_key, pose)
        values.insert(record.scale_key, np.asarray(log_scale, dtype=np.float64))
        self.observation_factors(record, graph, self.new_batches(), (pose, log_scale))
        return float(graph.error(values))


def records_from_tracks(tracks: list[ObjectTrack], frames: dict[int, RGBDFrame]) -> list[ObjectRecord]:
    """One record (no state yet) per association track, with its masks."""
    records = []
    for track in tracks:
        obs = []
        for f in track.frames:
            mask = track.mask_in(frames[f])
            if mask is not None:
                obs.append((f, mask))
        records.append(ObjectRecord(track.track_id, track.label, state=None, observations=obs))
    return records


def resolve_refinement(prior: Any, sink: Sink, mapper: LatentRefiner | None,
                       refinement: Refinement | None) -> Refinement:
    """``refinement``, or one around ``mapper`` (default: the package's ObjectMapper), in this
    process."""
    if mapper is not None and refinement is not None:
        raise InputError("pass a mapper or a refinement, not both (a Refinement holds its mapper)")
    if refinement is not None:
        return refinement
    return Refinement(mapper if mapper is not None else default_refiner(prior, sink))


def map_sequence(frames: list[RGBDFrame], odometry_poses: list[np.ndarray], odometry_noise: Any,
                 prior: Any, config: BackendConfig = BackendConfig(), sink: Sink = NullSink(),
                 mapper: LatentRefiner | None = None,
                 refinement: Refinement | None = None) -> MapResult:
    """Map a whole sequence of keyframes.

    ``odometry_poses[k]`` is the front-end's T_world_cam of ``frames[k]`` (initial values and
    relative-pose measurements); ``odometry_noise`` is the noise of every odometry step (a
    gtsam noise model, 6 sigmas [rot x3 (rad), trans x3 (m)], (sigma_rot, sigma_trans) or a
    6 x 6 covariance) or a list with one of those per step (``graph.odometry_noise``).
    ``refinement`` initialises the objects and runs step (a) of each round (prompts, mode,
    local or on an executor); ``mapper`` is the short form of ``Refinement(mapper)`` (this
    process); neither: the package's ObjectMapper in this process. The sink gets the graph
    error of each round (and the executor's loss histories); logging the map is the caller's.
    """
    if not frames:
        raise InputError("map_sequence needs at least one frame")
    if len(odometry_poses) != len(frames):
        raise InputError(f"{len(frames)} frames but {len(odometry_poses)} odometry poses")
    started = time.perf_counter()
    refinement = resolve_refinement(prior, sink, mapper, refinement)
    problem = BatchProblem(frames, odometry_poses, odometry_noise, prior, config,
                           refinement.mapper_config)
    problem.check_odometry()
    tracks = associate(frames, [problem.cameras[f.index] for f in frames], config.association)
    for record in records_from_tracks(tracks, problem.frames):
        record.state = refinement.initialise(problem.observations_of(record), record.label)
        problem.objects[record.object_id] = record
    stats = run_rounds(problem, refinement, config, sink)
    stats["steps_checked"] = float(len(problem.checked_steps))
    stats["steps_contradicted"] = float(sum(s.contradicted for s in problem.checked_steps))
    result = batch_result(problem, frames, config, refinement)
    stats["seconds"] = time.perf_counter() - started
    result.stats.update(stats)
    return result


def run_rounds(problem: BatchProblem, refinement: Refinement, config: BackendConfig,
               sink: Sink) -> dict[str, float]:
    """The alternation until the graph error or the poses stop changing; returns its stats."""
    stats: dict[str, float] = {"n_objects": float(len(problem.objects))}
    previous = None
    for round_index in range(config.rounds):
        records = list(problem.objects.values())
        saved = problem.snapshot(records)
        refinement.refine(records, [problem.observations_of(r) for r in records],
                          config.refine_iterations, round_index)
        problem.keep_better(records, saved, config.refine_accept_tolerance)
        before, after, moved = problem.solve()
        sink.log_scalar("graph/error", after, round_index)
        log.info("round %d: graph error %.4g -> %.4g, largest move %.2e", round_index, before, after, moved)
        stats.update({"graph_error_initial": stats.get("graph_error_initial", before),
                      "graph_error": after, "rounds": float(round_index + 1),
                      "reanchored": float(problem.n_reanchored),
                      "refinements_undone": float(problem.n_refinements_undone),
                      "solves_rejected": float(problem.n_solves_rejected)})
        stats[f"graph_error_round{round_index}"] = after
        stats[f"graph_error_round{round_index}_start"] = before
        converged = previous is not None and (previous - after) <= config.round_relative_tol * max(previous, 1e-12)
        previous = after
        if converged or moved < config.round_pose_tol:
            break
    return stats


def batch_result(problem: BatchProblem, frames: list[RGBDFrame], config: BackendConfig,
                 refinement: Refinement) -> MapResult:
    """The map of the last solve, with marginal covariances when configured."""
    marginals = None
    if config.compute_covariances and problem.last_graph is not None:
        try:
            marginals = gtsam.Marginals(problem.last_graph, problem.last_values)
        except RuntimeError as err:
            log.warning("marginal covariances unavailable: %s", err)
    resolution = refinement.mesh_resolution(config.mesh_resolution)
    objects = []
    for record in problem.objects.values():
        pose, log_scale = state_pose(record.state)
        cov = joint_covariance(marginals, record.pose_key, record.scale_key) if marginals else None
        objects.append(mapped_object(record, problem.prior, pose, log_scale, cov, resolution,
                                     problem.detail_spec, refinement.prompt_of(record.label)))
    return MapResult(objects=objects, T_world_cam=dict(problem.cameras),
                     timestamps={f.index: f.timestamp for f in frames},
                     T_world_cam_odometry=dict(problem.odometry))

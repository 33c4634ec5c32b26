"""The mapping back-end: alternate shape-latent refinement and factor-graph solves.

Each round: (a) every object's latent is refined with poses fixed (an injected ``LatentRefiner``,
by default ``gom_graph.mapping.object_mapper.ObjectMapper``), then (b) one graph solve over
cameras X(k), object poses O(i) and log-scales S(i) with latents fixed: Levenberg-Marquardt for a
batch (``map_sequence``), iSAM2 with Dogleg steps for frames arriving one at a time
(``IncrementalMapper``, built on ``graph.plugin.ObjectLayer``).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import gtsam
import numpy as np
import torch

from gom_graph.errors import InputError
from gom_graph.factors.priors import (as_pose_noise, log_scale_prior, odometry_factor, pose_prior,
                                      up_axis_factor)
from gom_graph.factors.rendering import FactorBatch, RenderFactorConfig, float64_field, sample_pixels
from gom_graph.geometry import make_T, so3_exp, so3_log
from gom_graph.graph import keys
from gom_graph.graph.association import AssociationConfig, ObjectTrack, associate
from gom_graph.mapping.result import MappedObject, MapResult
from gom_graph.shape.detail import DetailConfig, DetailField, DetailSpec, object_code, zero_detail
from gom_graph.types import ObjectPose, RGBDFrame
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- interfaces
class LatentRefiner(Protocol):
    """What the back-end needs from an object mapper (``ObjectMapper`` satisfies it)."""

    def initialise(self, observations: list, prompt: str) -> Any:
        """ObjectState (z, t, rotvec, log_scale tensors) from the first observations."""

    def refine(self, state: Any, observations: list, prompt: str, iterations: int,
               optimise_pose: bool = False) -> tuple[Any, list[float]]:
        """Refined ObjectState and the loss history."""


def make_observation(frame: RGBDFrame, mask: np.ndarray) -> Any:
    """An ``ObjectObservation(frame, mask)`` of the object mapper."""
    from gom_graph.mapping.observations import ObjectObservation

    return ObjectObservation(frame=frame, mask=mask)


def default_refiner(prior: Any, sink: Sink, mapper_config: Any = None) -> LatentRefiner:
    """The package's ObjectMapper (imported lazily: the graph does not need it to load)."""
    from gom_graph.mapping import object_mapper

    config = object_mapper.MapperConfig() if mapper_config is None else mapper_config
    return object_mapper.ObjectMapper(prior, config, sink)


# ----------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class ObjectPriorConfig:
    """Weak priors that keep every object determinate (an object seen once included)."""

    sigma_rot: float = 0.5
    """Object pose prior around its initialisation, radians."""
    sigma_trans: float = 0.5
    """Metres."""
    sigma_log_scale: float = 0.5
    """Log-scale prior around its initialisation."""
    up_axis_sigma: float | None = 0.05
    """Up-axis prior (object z along world z); None disables it."""


@dataclass(frozen=True)
class BackendConfig:
    """Alternation and graph-solve settings."""

    rounds: int = 3
    """Maximum alternation rounds (latent refinement + graph solve)."""
    refine_iterations: int = 50
    """Latent-refinement iterations per object per round (0 skips refinement)."""
    lm_max_iterations: int = 30
    """Levenberg-Marquardt iterations per graph solve."""
    lm_relative_tol: float = 1e-4
    """LM relative error decrease at which one solve stops."""
    round_relative_tol: float = 1e-3
    """Stop the rounds when the graph error after a solve drops by less than this fraction."""
    round_pose_tol: float = 1e-3
    """... or when no object and no camera moved more than this (metres / radians)."""
    factor: RenderFactorConfig = RenderFactorConfig()
    """How rendering factors are built."""
    association: AssociationConfig = AssociationConfig()
    """Data association."""
    object_priors: ObjectPriorConfig = ObjectPriorConfig()
    """Weak object priors."""
    gauge_sigma: float = 1e-4
    """Prior on the first camera (fixes the gauge), radians and metres."""
    compute_covariances: bool = True
    """Attach 9x9 marginal covariances to the mapped objects."""
    mesh_resolution: int = 64
    """Marching-cubes grid of the result's object meshes (0: no meshes)."""
    mapper_config: Any = None
    """Config handed to the default ObjectMapper (None: its defaults)."""
    isam_relinearize_threshold: float = 1e-3
    """iSAM2 relinearisation threshold (incremental mode); 0.01 left objects ~3 deg off where
    LM reached ~1 deg."""
    isam_extra_updates: int = 2
    """Extra iSAM2 update() calls after each frame (more nonlinear iterations)."""
    refine_every: int = 0
    """Incremental mode: refine latents of the objects seen every this many frames (0: never)."""


# ----------------------------------------------------------------------------- objects
@dataclass
class ObjectRecord:
    """Everything the back-end keeps about one object."""

    object_id: int
    label: str
    state: Any
    """ObjectState of the mapper (z, t, rotvec, log_scale)."""
    observations: list[tuple[int, np.ndarray]] = field(default_factory=list)
    """(frame index, boolean mask)."""
    losses: list[float] = field(default_factory=list)

    @property
    def pose_key(self) -> int:
        return keys.object_pose_key(self.object_id)

    @property
    def scale_key(self) -> int:
        return keys.object_scale_key(self.object_id)


def state_pose(state: Any) -> tuple[gtsam.Pose3, np.ndarray]:
    """(rigid Pose3, log-scale (3,)) of an ObjectState."""
    as_np = lambda x: np.asarray(torch.as_tensor(x).detach().double().cpu().numpy())  # noqa: E731
    T = make_T(so3_exp(as_np(state.rotvec).reshape(3)), as_np(state.t).reshape(3))
    return gtsam.Pose3(T), as_np(state.log_scale).reshape(3)


def with_pose(state: Any, pose: gtsam.Pose3, log_scale: np.ndarray) -> Any:
    """Copy of an ObjectState with a new pose (tensors keep their dtype)."""
    like = torch.as_tensor(state.t)
    t = lambda x: torch.tensor(np.array(x, dtype=np.float64), dtype=like.dtype)  # noqa: E731
    fields = dict(t=t(pose.translation()), rotvec=t(so3_log(pose.rotation().matrix())),
                  log_scale=t(log_scale))
    if dataclasses.is_dataclass(state):
        return dataclasses.replace(state, **fields)
    import copy

    new = copy.copy(state)
    for name, value in fields.items():
        setattr(new, name, value)
    return new


def detail_spec(prior: Any, mapper_config: Any = None) -> DetailSpec | None:
    """Detail grid sizes of the objects' codes: the mapper config's (or the default), or None
    when the prior's decoder is not a network (analytic stand-ins read their raw latents)."""
    if not isinstance(getattr(prior, "decoder", None), torch.nn.Module):
        return None
    return getattr(mapper_config, "detail", DetailConfig()).spec


def object_field(prior: Any, spec: DetailSpec | None) -> Any:
    """The float64 field model of the rendering factors: the combined field
    (``shape.detail.DetailField``) over object codes, or the decoder alone without a spec."""
    decoder = float64_field(prior.decoder)
    return decoder if spec is None else DetailField(decoder, prior.latent_spec.shape, spec)


def state_detail(state: Any) -> torch.Tensor | None:
    """The state's flat detail vector [sdf residual | colour residual], None without grids."""
    sdf, rgb = getattr(state, "detail_sdf", None), getattr(state, "detail_rgb", None)
    if sdf is None or rgb is None:
        return None
    return torch.cat([torch.as_tensor(sdf).reshape(-1), torch.as_tensor(rgb).reshape(-1)]).detach()


def object_latent(prior: Any, state: Any, spec: DetailSpec | None = None) -> torch.Tensor:
    """What the factors' field reads for a state, float64 and detached (held fixed): with a
    detail ``spec`` the code [latent | base | detail] (zero detail for a state without grids),
    else the raw latent of the decoder."""
    latent = prior.denormalise(torch.as_tensor(state.z).detach()).detach().double()
    if spec is None:
        return latent
    detail = state_detail(state)
    detail = zero_detail(spec, torch.float64) if detail is None else detail.double()
    return object_code(latent, detail, getattr(state, "base", "decoder"))


def object_values(record: ObjectRecord) -> gtsam.Values:
    values = gtsam.Values()
    pose, log_scale = state_pose(record.state)
    values.insert(record.pose_key, pose)
    values.insert(record.scale_key, log_scale)
    return values


def object_prior_factors(record: ObjectRecord, config: ObjectPriorConfig,
                         pose_key: int | None = None, scale_key: int | None = None) -> gtsam.NonlinearFactorGraph:
    """Weak pose and log-scale priors at the object's initialisation (+ the up-axis prior)."""
    pose_key = record.pose_key if pose_key is None else pose_key
    scale_key = record.scale_key if scale_key is None else scale_key
    pose, log_scale = state_pose(record.state)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(pose_prior(pose_key, pose, config.sigma_rot, config.sigma_trans))
    graph.add(log_scale_prior(scale_key, log_scale, config.sigma_log_scale))
    if config.up_axis_sigma is not None:
        graph.add(up_axis_factor(pose_key, config.up_axis_sigma))
    return graph


def mapped_object(record: ObjectRecord, prior: Any, pose: gtsam.Pose3, log_scale: np.ndarray,
                  covariance: np.ndarray | None, mesh_resolution: int = 0,
                  spec: DetailSpec | None = None) -> MappedObject:
    """The object's estimate, its detail grids included; with ``mesh_resolution`` > 0 also
    its world mesh (marching cubes of the combined field at that grid resolution)."""
    object_pose = ObjectPose(pose.rotation().matrix(), pose.translation(), np.exp(log_scale))
    latent = prior.denormalise(torch.as_tensor(record.state.z).detach())
    detail = state_detail(record.state)
    mapped = MappedObject(
        object_id=record.object_id, category=record.label, prompt=record.label,
        pose=object_pose, latent=latent, loss_history=list(record.losses),
        observed_frames=sorted({f for f, _ in record.observations}),
        pose_covariance=covariance, detail=None if detail is None else detail.float(),
        base=getattr(record.state, "base", "decoder"))
    mapped.mesh_world = world_mesh(prior, mapped, mesh_resolution, spec)
    return mapped


def world_mesh(prior: Any, mapped: MappedObject, resolution: int,
               spec: DetailSpec | None = None) -> Any:
    """World-frame mesh of a mapped object's field: the combined field when it has detail
    grids (``spec``: their sizes, default the mapper's), else the decoded latent alone (None
    when ``resolution`` is 0 or the field has no surface)."""
    if resolution <= 0:
        return None
    from gom_graph.shape.mesh import extract_mesh, mesh_to_world

    if mapped.detail is None:
        mesh = extract_mesh(prior.decoder, mapped.latent, resolution)
    else:
        field = DetailField(prior.decoder, prior.latent_spec.shape, spec or DetailConfig().spec)
        mesh = extract_mesh(field, mapped.code(), resolution)
    return None if mesh is None else mesh_to_world(mesh, mapped.pose)


def joint_covariance(source: gtsam.Marginals | gtsam.ISAM2, pose_key: int, scale_key: int) -> np.ndarray:
    """9x9 marginal covariance of [rot, trans, log-scale] of one object."""
    cov = np.asarray(source.jointMarginalCovariance(gtsam.KeyVector([pose_key, scale_key])).fullMatrix())
    assert cov.shape == (9, 9), cov.shape
    return cov


def with_camera(frame: RGBDFrame, T_world_cam: np.ndarray) -> RGBDFrame:
    """The frame with its pose replaced by the current estimate."""
    return dataclasses.replace(frame, T_world_cam=np.asarray(T_world_cam, dtype=np.float64))


# ----------------------------------------------------------------------------- batch problem
class BatchProblem:
    """Cameras + objects of a whole sequence, solved with Levenberg-Marquardt."""

    def __init__(self, frames: list[RGBDFrame], odometry_poses: list[np.ndarray],
                 odometry_noise: Any, prior: Any, config: BackendConfig) -> None:
        self.frames = {f.index: f for f in frames}
        self.order = [f.index for f in frames]
        self.odometry = {f.index: np.asarray(T, dtype=np.float64) for f, T in zip(frames, odometry_poses)}
        self.odometry_noise = as_pose_noise(odometry_noise)
        self.prior = prior
        self.config = config
        self.detail_spec = detail_spec(prior, config.mapper_config)
        self.field_model = object_field(prior, self.detail_spec)
        self.cameras: dict[int, np.ndarray] = dict(self.odometry)
        self.objects: dict[int, ObjectRecord] = {}
        self.last_graph: gtsam.NonlinearFactorGraph | None = None
        self.last_values: gtsam.Values | None = None

    def observations_of(self, record: ObjectRecord) -> list:
        return [make_observation(with_camera(self.frames[f], self.cameras[f]), mask)
                for f, mask in record.observations]

    def build(self) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, FactorBatch]:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        first = self.order[0]
        for k in self.order:
            values.insert(keys.camera_key(k), gtsam.Pose3(self.cameras[k]))
        graph.add(pose_prior(keys.camera_key(first), self.odometry[first], self.config.gauge_sigma,
                             self.config.gauge_sigma))
        for a, b in zip(self.order[:-1], self.order[1:]):
            graph.add(odometry_factor(keys.camera_key(a), keys.camera_key(b), self.odometry[a],
                                      self.odometry[b], self.odometry_noise))
        batch = FactorBatch(self.field_model, self.config.factor)
        for record in self.objects.values():
            values.insert(object_values(record))
            graph.push_back(object_prior_factors(record, self.config.object_priors))
            latent = object_latent(self.prior, record.state, self.detail_spec)
            for f, mask in record.observations:
                sample = sample_pixels(with_camera(self.frames[f], self.cameras[f]), mask, self.config.factor)
                if sample is not None:
                    graph.add(batch.add(record.pose_key, record.scale_key, keys.camera_key(f),
                                        sample, latent))
        return graph, values, batch

    def solve(self) -> tuple[float, float, float]:
        """One LM solve; updates cameras and object poses. Returns (error before, after, max move)."""
        graph, values, _ = self.build()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.lm_max_iterations)
        params.setRelativeErrorTol(self.config.lm_relative_tol)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        pose_keys = [keys.camera_key(i) for i in self.order] + [r.pose_key for r in self.objects.values()]
        moved = max((float(np.abs(values.atPose3(k).localCoordinates(result.atPose3(k))).max())
                     for k in pose_keys), default=0.0)
        for k in self.order:
            self.cameras[k] = result.atPose3(keys.camera_key(k)).matrix()
        for record in self.objects.values():
            record.state = with_pose(record.state, result.atPose3(record.pose_key),
                                     result.atVector(record.scale_key))
        self.last_graph, self.last_values = graph, result
        return graph.error(values), graph.error(result), float(moved)


def _records_from_tracks(tracks: list[ObjectTrack], frames: dict[int, RGBDFrame]) -> list[ObjectRecord]:
    records = []
    for track in tracks:
        obs = []
        for f in track.frames:
            mask = track.mask_in(frames[f])
            if mask is not None:
                obs.append((f, mask))
        records.append(ObjectRecord(track.track_id, track.label, state=None, observations=obs))
    return records


def map_sequence(frames: list[RGBDFrame], odometry_poses: list[np.ndarray], odometry_noise: Any,
                 prior: Any, config: BackendConfig = BackendConfig(), sink: Sink = NullSink(),
                 mapper: LatentRefiner | None = None,
                 refinement: "RoundRefinement | None" = None) -> MapResult:
    """Map a whole sequence of keyframes.

    ``odometry_poses[k]`` is the front-end's T_world_cam of ``frames[k]`` (initial values and
    relative-pose measurements); ``odometry_noise`` is a gtsam noise model, 6 sigmas
    [rot x3 (rad), trans x3 (m)] or (sigma_rot, sigma_trans) of one odometry step.
    ``refinement`` runs step (a) of each round (default: ``mapper`` in this process, one object
    after the other; ``ExecutorRefinement`` hands the objects to a local or Ray executor).
    """
    if not frames:
        raise InputError("map_sequence needs at least one frame")
    if len(odometry_poses) != len(frames):
        raise InputError(f"{len(frames)} frames but {len(odometry_poses)} odometry poses")
    started = time.perf_counter()
    mapper = mapper if mapper is not None else default_refiner(prior, sink, config.mapper_config)
    refinement = refinement if refinement is not None else SerialRefinement(mapper)
    problem = BatchProblem(frames, odometry_poses, odometry_noise, prior, config)
    tracks = associate(frames, [problem.cameras[f.index] for f in frames], config.association)
    for record in _records_from_tracks(tracks, problem.frames):
        record.state = mapper.initialise(problem.observations_of(record), record.label)
        problem.objects[record.object_id] = record
    stats: dict[str, float] = {"n_objects": float(len(problem.objects))}
    previous = None
    for round_index in range(config.rounds):
        refinement.refine_all(problem, config.refine_iterations, round_index)
        before, after, moved = problem.solve()
        sink.log_scalar("graph/error", after, round_index)
        log.info("round %d: graph error %.4g -> %.4g, largest move %.2e", round_index, before, after, moved)
        stats.update({"graph_error_initial": stats.get("graph_error_initial", before),
                      "graph_error": after, "rounds": float(round_index + 1)})
        converged = previous is not None and (previous - after) <= config.round_relative_tol * max(previous, 1e-12)
        previous = after
        if converged or moved < config.round_pose_tol:
            break
    result = _batch_result(problem, frames, config)
    stats["seconds"] = time.perf_counter() - started
    result.stats.update(stats)
    for obj in result.objects:
        sink.log_object(obj)
    sink.log_trajectory(np.array([result.T_world_cam[f.index][:3, 3] for f in frames]))
    return result


class RoundRefinement(Protocol):
    """Step (a) of a round: refine every object's latent with its pose fixed."""

    def refine_all(self, problem: BatchProblem, iterations: int, round_index: int) -> None:
        """Update ``record.state`` and extend ``record.losses`` of every object."""


@dataclass
class SerialRefinement:
    """The objects one after the other, in this process, with the injected mapper."""

    mapper: LatentRefiner

    def refine_all(self, problem: BatchProblem, iterations: int, round_index: int) -> None:
        if iterations <= 0:
            return
        for record in problem.objects.values():
            record.state, losses = self.mapper.refine(record.state, problem.observations_of(record),
                                                      record.label, iterations, optimise_pose=False)
            record.losses.extend(float(x) for x in losses)


@dataclass
class ExecutorRefinement:
    """The objects as tasks of a ``gom_graph.executor`` executor (local or Ray): the same
    per-object seeds (base seed, object id, round) whichever executor runs them, so both give
    identical results. A failed object keeps its previous state and is logged."""

    executor: Any
    """A ``gom_graph.executor.Executor``."""
    spec: Any
    """``gom_graph.mapping.distributed.refine_spec(prior, mapper_config)``, built once per run."""
    prompt_of: Callable[[str], str] = str
    """Category label -> text prompt."""
    mode: str = "joint"
    """Mapper mode of the refinement."""
    base_seed: int = 0
    sink: Sink = field(default_factory=NullSink)
    """Loss histories are logged from the driver (workers have no sink)."""

    def refine_all(self, problem: BatchProblem, iterations: int, round_index: int) -> None:
        from gom_graph.mapping.distributed import RefineJob, refine_task

        if iterations <= 0:
            return
        records = list(problem.objects.values())
        tasks = [refine_task(r.object_id, RefineJob(r.state, problem.observations_of(r),
                                                    self.prompt_of(r.label), iterations,
                                                    mode=self.mode,
                                                    start_iteration=round_index * iterations),
                             self.base_seed, round_index) for r in records]
        for record, result in zip(records, self.executor.map_objects(self.spec, tasks)):
            if not result.ok:
                log.warning("object %d: refinement failed, keeping its previous shape: %s",
                            record.object_id, result.error)
                continue
            record.state, losses = result.value
            for i, loss in enumerate(losses):
                self.sink.log_scalar(f"objects/{record.object_id}/loss", float(loss),
                                     round_index * iterations + i)
            record.losses.extend(float(x) for x in losses)


def _batch_result(problem: BatchProblem, frames: list[RGBDFrame], config: BackendConfig) -> MapResult:
    marginals = None
    if config.compute_covariances and problem.last_graph is not None:
        try:
            marginals = gtsam.Marginals(problem.last_graph, problem.last_values)
        except RuntimeError as err:
            log.warning("marginal covariances unavailable: %s", err)
    objects = []
    for record in problem.objects.values():
        pose, log_scale = state_pose(record.state)
        cov = joint_covariance(marginals, record.pose_key, record.scale_key) if marginals else None
        objects.append(mapped_object(record, problem.prior, pose, log_scale, cov,
                                     config.mesh_resolution, problem.detail_spec))
    return MapResult(objects=objects, T_world_cam=dict(problem.cameras),
                     timestamps={f.index: f.timestamp for f in frames})


# ----------------------------------------------------------------------------- incremental
class IncrementalMapper:
    """Frames arrive one at a time; iSAM2 (Dogleg) keeps the estimate up to date.

    A thin host around ``graph.plugin.ObjectLayer``: it owns the odometry chain and the iSAM2
    instance, the layer owns the objects.
    """

    def __init__(self, prior: Any, config: BackendConfig = BackendConfig(), sink: Sink = NullSink(),
                 mapper: LatentRefiner | None = None, odometry_noise: Any = (0.01, 0.02)) -> None:
        from gom_graph.graph.plugin import ObjectLayer, ObjectLayerConfig

        self.config = config
        self.sink = sink
        self.odometry_noise = as_pose_noise(odometry_noise)
        self.layer = ObjectLayer(prior, ObjectLayerConfig(
            factor=config.factor, association=config.association,
            object_priors=config.object_priors), mapper=mapper, sink=sink,
            mapper_config=config.mapper_config)
        self.isam = gtsam.ISAM2(isam2_params(config.isam_relinearize_threshold))
        self._last: tuple[int, np.ndarray] | None = None
        """(frame index, odometry T_world_cam) of the previous frame."""
        self.n_frames = 0

    def add_frame(self, frame: RGBDFrame, T_world_cam_odometry: np.ndarray,
                  odometry_noise: Any = None) -> gtsam.ISAM2Result:
        """Add a keyframe with its odometry pose; returns the last iSAM2 result."""
        key = keys.camera_key(frame.index)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        T_odom = np.asarray(T_world_cam_odometry, dtype=np.float64)
        if self._last is None:
            T_init = T_odom
            graph.add(pose_prior(key, T_odom, self.config.gauge_sigma, self.config.gauge_sigma))
        else:
            prev_index, prev_odom = self._last
            prev_est = self.isam.calculateEstimatePose3(keys.camera_key(prev_index))
            step = gtsam.Pose3(prev_odom).between(gtsam.Pose3(T_odom))
            T_init = prev_est.compose(step).matrix()
            noise = self.odometry_noise if odometry_noise is None else as_pose_noise(odometry_noise)
            graph.add(odometry_factor(keys.camera_key(prev_index), key, prev_odom, T_odom, noise))
        values.insert(key, gtsam.Pose3(T_init))
        n_host = graph.size()
        update = self.layer.add_keyframe(key, frame, T_init)
        graph.push_back(update.factors)
        values.insert(update.values)
        result = self.isam.update(graph, values)
        self.layer.commit(update, list(result.getNewFactorsIndices())[n_host:])
        self._last = (frame.index, T_odom)
        self.n_frames += 1
        if self.config.refine_every and self.n_frames % self.config.refine_every == 0:
            result = self._refine_latents()
        for _ in range(self.config.isam_extra_updates):
            result = self.isam.update()
        self.sink.log_frame(frame, self.isam.calculateEstimatePose3(key).matrix())
        return result

    def _refine_latents(self) -> gtsam.ISAM2Result:
        update = self.layer.refine(self.isam.calculateEstimate(), self.config.refine_iterations)
        result = self.isam.update(update.factors, gtsam.Values(), update.remove_indices)
        self.layer.commit(update, list(result.getNewFactorsIndices()))
        return result

    def estimate(self) -> MapResult:
        """Current map (covariances from iSAM2 when configured)."""
        values = self.isam.calculateEstimate()
        cameras = {int(gtsam.Symbol(k).index()): values.atPose3(k).matrix()
                   for k in values.keys() if gtsam.Symbol(k).chr() == ord("x")}
        cov_source = self.isam if self.config.compute_covariances else None
        return MapResult(objects=self.layer.mapped_objects(values, cov_source), T_world_cam=cameras)

    def covariance(self, object_id: int) -> np.ndarray:
        """9x9 marginal covariance [rot, trans, log-scale] of an object."""
        return self.layer.covariance(self.isam, object_id)


def isam2_params(relinearize_threshold: float = 1e-3) -> gtsam.ISAM2Params:
    """iSAM2 with Dogleg steps (Gauss-Newton steps diverged with weak priors)."""
    params = gtsam.ISAM2Params()
    params.setOptimizationParams(gtsam.ISAM2DoglegParams())
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = 1
    return params

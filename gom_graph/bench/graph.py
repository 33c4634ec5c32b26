"""Benchmarks of the factor-graph back-end (``gom_graph.graph.batch``).

Three measurements, each a function of a config dataclass that returns table rows (dicts):

- ``run_odometry_vs_graph``: synthetic test sequences; camera ATE of the odometry alone vs. the
  object graph (``map_sequence`` fed with those odometry poses), and object IoU / CD with the
  graph's cameras vs. with ground-truth cameras.
- ``run_solve_scaling``: seconds per graph round (build + a fixed number of Levenberg-Marquardt
  iterations) against the number of keyframes and objects, on ray-cast ellipsoid scenes.
- ``run_tum_cabinet_graph``: the real TUM fr3 cabinet; ATE of open3d / kiss-icp odometry alone
  vs. with the cabinet as an object in the graph.

Evaluation conventions:

- ATE: RMSE of keyframe positions after SE(3) Umeyama alignment (``metrics.ate``), odometry and
  graph over the same keyframes.
- Keyframes are every ``keyframe_stride``-th frame, the same for every pose source, so the
  odometry, graph and ground-truth-camera runs see identical observations.
- Objects are scored in the world frame without alignment: odometry starts at the first frame's
  ground-truth pose and the graph's gauge prior keeps the first camera there. Mapped objects are
  matched to ground-truth objects by the Hungarian assignment on centre distance (gated by
  ``match_distance``); IoU is the world-AABB IoU (as the GOM paper) averaged over every
  ground-truth object observed in at least ``min_frames`` keyframes, 0 for a missed one; CD is
  the Chamfer distance (m) averaged over matched objects.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from gom_graph import metrics
from gom_graph.errors import InputError
from gom_graph.graph import frontend as fe
from gom_graph.graph.association import AssociationConfig
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.graph.batch import BatchProblem, map_sequence
from gom_graph.graph.objects import ObjectRecord
from gom_graph.results import MappedObject, MapResult
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import GroundTruthObject, ObjectPose, RGBDFrame

log = logging.getLogger(__name__)

DEFAULT_TUM = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "tum_fr3_cabinet"


# ----------------------------------------------------------------------------- priors
@dataclass
class PriorSetup:
    """A shape prior, the latent refiner that goes with it, and its canonical meshes."""

    prior: Any
    mapper: Any
    """LatentRefiner, or None for the back-end's default ObjectMapper."""
    canonical_mesh: Callable[[torch.Tensor], Any]
    """Raw latent -> canonical-frame trimesh (None when it has no surface)."""
    name: str


def _ellipsoid_mesh(latent: torch.Tensor):
    import trimesh

    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.vertices = mesh.vertices * np.asarray(latent.detach().double().cpu().numpy())[:3]
    return mesh


def _analytic_setup(field_kind: str = "ellipsoid") -> PriorSetup:
    """The ellipsoid (or rounded-box) stand-in with a no-op latent refinement."""
    from gom_graph.factors.rendering import box_field
    from gom_graph.factors.synthetic import AnalyticPrior, StaticMapper

    if field_kind == "box":
        prior = AnalyticPrior(np.array([1.0, 1.0, 1.0, 0.05]))
        prior.decoder = box_field

        def mesh(latent: torch.Tensor):
            import trimesh

            return trimesh.creation.box(extents=2 * latent.detach().double().numpy()[:3])
    else:
        prior, mesh = AnalyticPrior(), _ellipsoid_mesh
    return PriorSetup(prior, StaticMapper(prior), mesh, f"analytic-{field_kind}")


def _bundled_setup(mesh_resolution: int = 32) -> PriorSetup:
    """The bundled diffusion prior and its decoder; the back-end's default ObjectMapper."""
    from gom_graph.prior.bundled import BundledPrior
    from gom_graph.shape.mesh import extract_mesh

    prior = BundledPrior.load()
    return PriorSetup(prior, None, lambda z: extract_mesh(prior.decoder, z, mesh_resolution),
                      "bundled")


PRIOR_SETUPS: dict[str, Callable[[], PriorSetup]] = {
    "analytic": _analytic_setup,
    "analytic-box": lambda: _analytic_setup("box"),
    "bundled": _bundled_setup,
}
"""Prior name -> setup factory."""


def get_prior_setup(name: str) -> PriorSetup:
    if name not in PRIOR_SETUPS:
        raise InputError(f"unknown prior '{name}'; known: {sorted(PRIOR_SETUPS)}")
    return PRIOR_SETUPS[name]()


class FirstViewsMapper:
    """A LatentRefiner that initialises each object from its first ``n_views`` observations
    only (the back-end hands ``initialise`` all of a track's observations, placed with the
    odometry cameras: under drift their union is smeared); refinement is delegated."""

    def __init__(self, mapper: Any, n_views: int) -> None:
        self.mapper = mapper
        self.n_views = n_views

    def initialise(self, observations: list, prompt: str) -> Any:
        return self.mapper.initialise(list(observations)[:self.n_views], prompt)

    def refine(self, state: Any, observations: list, prompt: str, iterations: int,
               optimise_pose: bool = False) -> tuple[Any, list[float]]:
        return self.mapper.refine(state, observations, prompt, iterations, optimise_pose)


def with_init_views(setup: PriorSetup, n_views: int | None, backend: BackendConfig) -> PriorSetup:
    """The setup with its mapper wrapped in ``FirstViewsMapper`` (None: unchanged)."""
    if n_views is None:
        return setup
    from gom_graph.graph.objects import default_refiner
    from gom_graph.viz.sink import NullSink

    mapper = setup.mapper or default_refiner(setup.prior, NullSink())
    return dataclasses.replace(setup, mapper=FirstViewsMapper(mapper, n_views))


def fast_backend(**overrides: Any) -> BackendConfig:
    """Back-end settings sized for the shared CPU (fewer rounds, no covariances, no meshes in
    the result: ``world_mesh`` makes them from the prior setup when scoring)."""
    base = dict(rounds=2, refine_iterations=20, lm_max_iterations=30, compute_covariances=False,
                mesh_resolution=0, association=AssociationConfig(min_frames=2))
    base.update(overrides)
    return BackendConfig(**base)


# ----------------------------------------------------------------------------- helpers
def odometry_sigmas(trajectory: fe.Trajectory, keyframes: list[int], scale: float = 1.0) -> np.ndarray:
    """Median per-axis sigmas [rot x3 (rad), trans x3 (m)] of the composed keyframe-to-keyframe
    steps (the back-end takes one noise model for the whole chain)."""
    sigmas = [trajectory.relative(a, b).sigmas() for a, b in zip(keyframes[:-1], keyframes[1:])]
    if not sigmas:
        return np.r_[[1e-3] * 3, [1e-3] * 3]
    return scale * np.median(np.array(sigmas), axis=0)


def with_poses(frames: list[RGBDFrame], poses: list[np.ndarray]) -> list[RGBDFrame]:
    """Copies of the frames carrying the given T_world_cam (no ground truth reaches the graph)."""
    return [dataclasses.replace(f, T_world_cam=np.asarray(T, dtype=np.float64))
            for f, T in zip(frames, poses)]


def keyframe_ate(result: MapResult, frames: list[RGBDFrame], truth: list[np.ndarray]) -> float:
    estimate = np.array([result.T_world_cam[f.index] for f in frames])
    return metrics.ate(estimate, np.array(truth)).rmse


def world_mesh(obj: MappedObject, setup: PriorSetup):
    if obj.mesh_world is not None:
        return obj.mesh_world
    from gom_graph.shape.mesh import mesh_to_world

    mesh = setup.canonical_mesh(obj.latent)
    return None if mesh is None else mesh_to_world(mesh, obj.pose)


def match_objects(mapped: list[MappedObject], truth: list[GroundTruthObject],
                  max_distance: float) -> dict[int, MappedObject]:
    """Ground-truth object id -> its mapped object (Hungarian on centre distance, gated)."""
    if not mapped or not truth:
        return {}
    cost = np.array([[np.linalg.norm(m.pose.t_world_obj - g.pose.t_world_obj) for m in mapped]
                     for g in truth])
    rows, cols = linear_sum_assignment(np.where(cost <= max_distance, cost, 1e6))
    return {truth[r].object_id: mapped[c] for r, c in zip(rows, cols) if cost[r, c] <= max_distance}


@dataclass
class ObjectScores:
    iou: float
    """Mean world-AABB IoU over the observed ground-truth objects (0 for a missed one)."""
    cd: float
    """Mean Chamfer distance (m) over matched objects."""
    n_truth: int
    n_matched: int


def score_objects(result: MapResult, truth: list[GroundTruthObject], setup: PriorSetup,
                  max_distance: float, samples: int) -> ObjectScores:
    matches = match_objects(result.objects, truth, max_distance)
    ious, cds = [], []
    for gt in truth:
        obj = matches.get(gt.object_id)
        ious.append(0.0 if obj is None else metrics.box_iou_aabb(obj.pose, gt.pose))
        if obj is None or gt.mesh_world is None:
            continue
        mesh = world_mesh(obj, setup)
        if mesh is not None:
            cds.append(metrics.chamfer_distance(mesh, gt.mesh_world, samples))
    mean = lambda x: float(np.mean(x)) if x else float("nan")  # noqa: E731
    return ObjectScores(mean(ious), mean(cds), len(truth), len(matches))


def observed_truth(frames: list[RGBDFrame], truth: list[GroundTruthObject], min_pixels: int,
                   min_frames: int) -> list[GroundTruthObject]:
    """Ground-truth objects seen with at least ``min_pixels`` in at least ``min_frames`` frames."""
    counts = {g.object_id: sum(int((f.instance_mask == g.object_id).sum()) >= min_pixels
                               for f in frames) for g in truth}
    return [g for g in truth if counts[g.object_id] >= min_frames]


# ----------------------------------------------------------------------------- 1: synthetic
@dataclass
class OdometryGraphConfig:
    """Odometry alone vs. the object graph on synthetic test sequences."""

    data_root: Path = Path("/tmp/gom_graph_bench_graph")
    """Where the sequences are generated (reused when already there with the same settings)."""
    trajectories: tuple[str, ...] = ("one-sided", "orbit")
    """Camera path kinds; ``n_scenes`` sequences of each."""
    n_scenes: int = 3
    """Test scenes per trajectory kind."""
    n_frames: int = 100
    """Frames per sequence (odometry runs over all of them)."""
    width: int = 160
    """Image width (pixels)."""
    height: int = 120
    """Image height (pixels)."""
    seed: int = 0
    """Dataset seed."""
    keyframe_stride: int = 5
    """Every n-th frame is a keyframe of the graph."""
    pose_sources: tuple[str, ...] = ("kiss-icp", "open3d-rgbd")
    """Odometry sources (POSE_SOURCES names)."""
    kiss_icp: fe.KissICPConfig = field(default_factory=lambda: fe.KissICPConfig(convergence_criterion=1e-3))
    """kiss-icp settings (1e-3 convergence: ~3x faster at the same accuracy, see RESULTS.md)."""
    odometry_noise_scale: float = 1.0
    """Factor on the front-end's odometry sigmas handed to the graph."""
    prior: str = "analytic"
    """PRIOR_SETUPS name."""
    backend: BackendConfig = field(default_factory=fast_backend)
    """Back-end settings."""
    init_views: int | None = None
    """Initialise objects from their first n observations only (None: all, the back-end's
    default)."""
    ground_truth_cameras: bool = True
    """Also map with ground-truth cameras (the IoU / CD reference)."""
    min_mask_pixels: int = 100
    """A keyframe observes a ground-truth object when its mask has this many pixels."""
    match_distance: float = 0.75
    """Largest centre distance (m) of a mapped / ground-truth object match."""
    chamfer_samples: int = 2000
    """Surface samples per mesh for CD."""


def ensure_sequences(config: OdometryGraphConfig, trajectory: str) -> list[Path]:
    """The generated sequences of one trajectory kind (generated once, then reused)."""
    import json

    from gom_graph.data.generate import generate_dataset

    root = Path(config.data_root) / f"{trajectory}_{config.n_frames}f_{config.width}x{config.height}_s{config.seed}"
    index = root / "dataset.json"
    if index.is_file():
        entries = json.loads(index.read_text())["sequences"]
        if len(entries) >= config.n_scenes:
            return [root / e["path"] for e in entries[:config.n_scenes]]
    return generate_dataset(root, config.n_scenes, "test", config.seed, trajectory=trajectory,
                            n_frames=config.n_frames, width=config.width, height=config.height,
                            overwrite=True)


def make_pose_source(name: str, kiss_icp: fe.KissICPConfig) -> fe.PoseSource:
    if name == "kiss-icp":
        return POSE_SOURCES.create(name, kiss_icp)
    return POSE_SOURCES.create(name)


def _graph_run(frames: list[RGBDFrame], poses: list[np.ndarray], sigmas: np.ndarray,
               setup: PriorSetup, backend: BackendConfig) -> tuple[MapResult, float]:
    start = time.perf_counter()
    result = map_sequence(with_poses(frames, poses), poses, sigmas, setup.prior, backend,
                          mapper=setup.mapper)
    return result, time.perf_counter() - start


def run_sequence(path: Path, trajectory: str, config: OdometryGraphConfig,
                 setup: PriorSetup) -> list[dict]:
    """Rows (one per pose source) of one synthetic sequence."""
    from gom_graph.data.synthetic import SyntheticSequence

    sequence = SyntheticSequence(path)
    frames = list(sequence)
    truth_all = [f.T_world_cam for f in frames]
    kf = list(range(0, len(frames), config.keyframe_stride))
    kf_frames, kf_truth = [frames[k] for k in kf], [truth_all[k] for k in kf]
    gt_objects = observed_truth(kf_frames, sequence.ground_truth(), config.min_mask_pixels,
                                config.backend.association.min_frames)
    score = lambda r: score_objects(r, gt_objects, setup, config.match_distance,  # noqa: E731
                                    config.chamfer_samples)
    reference = ObjectScores(float("nan"), float("nan"), len(gt_objects), 0)
    if config.ground_truth_cameras:
        exact = np.r_[[np.radians(0.01)] * 3, [0.0005] * 3]
        gt_result, _ = _graph_run(kf_frames, kf_truth, exact, setup, config.backend)
        reference = score(gt_result)
    rows = []
    for source in config.pose_sources:
        start = time.perf_counter()
        trajectory_est = fe.track(make_pose_source(source, config.kiss_icp), frames)
        odo_seconds = time.perf_counter() - start
        odo = [trajectory_est.T_world_cam[k] for k in kf]
        sigmas = odometry_sigmas(trajectory_est, kf, config.odometry_noise_scale)
        result, graph_seconds = _graph_run(kf_frames, odo, sigmas, setup, config.backend)
        ate_odo = metrics.ate(np.array(odo), np.array(kf_truth)).rmse
        ate_graph = keyframe_ate(result, kf_frames, kf_truth)
        scores = score(result)
        rows.append(dict(
            sequence=path.name, trajectory=trajectory, source=source, keyframes=len(kf),
            objects=len(gt_objects), mapped=scores.n_matched,
            ate_odometry_all=metrics.ate(np.array(trajectory_est.T_world_cam), np.array(truth_all)).rmse,
            ate_odometry=ate_odo, ate_graph=ate_graph,
            ate_reduction=1.0 - ate_graph / ate_odo if ate_odo > 0 else float("nan"),
            iou=scores.iou, cd=scores.cd, iou_gt_cameras=reference.iou, cd_gt_cameras=reference.cd,
            mapped_gt_cameras=reference.n_matched, seconds_odometry=odo_seconds,
            seconds_graph=graph_seconds, rounds=result.stats.get("rounds", float("nan"))))
        log.info("%s %s: ATE %.3f -> %.3f m, IoU %.3f (gt cams %.3f)", path.name, source, ate_odo,
                 ate_graph, scores.iou, reference.iou)
    return rows


def run_odometry_vs_graph(config: OdometryGraphConfig = OdometryGraphConfig(),
                          progress: Callable[[str], None] = lambda s: None) -> list[dict]:
    """One row per (sequence, pose source); see the module docstring for the metrics."""
    setup = with_init_views(get_prior_setup(config.prior), config.init_views, config.backend)
    rows = []
    for trajectory in config.trajectories:
        for path in ensure_sequences(config, trajectory):
            progress(f"{trajectory} {path.name}")
            rows += run_sequence(path, trajectory, config, setup)
    return rows


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.mean(finite)) if finite else float("nan")


def summarise_odometry_vs_graph(rows: list[dict]) -> list[dict]:
    """Means per (trajectory, source) and overall per source."""
    keys = ["ate_odometry", "ate_graph", "iou", "iou_gt_cameras", "cd", "cd_gt_cameras",
            "seconds_graph"]
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["trajectory"], row["source"]), []).append(row)
        groups.setdefault(("all", row["source"]), []).append(row)
    out = []
    for (trajectory, source), group in groups.items():
        summary = {"trajectory": trajectory, "source": source, "sequences": len(group)}
        summary.update({k: _nanmean([r[k] for r in group]) for k in keys})
        summary["ate_reduction"] = 1.0 - summary["ate_graph"] / summary["ate_odometry"]
        summary["iou_gap"] = summary["iou_gt_cameras"] - summary["iou"]
        out.append(summary)
    return out


# ----------------------------------------------------------------------------- 2: scaling
@dataclass
class SolveScalingConfig:
    """Time of one graph round against keyframes and objects (ray-cast ellipsoid scenes)."""

    keyframes: tuple[int, ...] = (10, 20, 40, 80)
    """Numbers of camera keyframes."""
    objects: tuple[int, ...] = (1, 5, 10)
    """Numbers of objects."""
    width: int = 64
    """Image width (pixels)."""
    height: int = 48
    """Image height (pixels)."""
    lm_iterations: int = 3
    """Levenberg-Marquardt iterations per round (fixed: tolerances off)."""
    field: str = "analytic"
    """"analytic" (ellipsoid field) or "decoder" (the trained decoder, one fixed latent)."""
    perturb_trans: float = 0.03
    """Camera and object translation noise of the initial values (m)."""
    perturb_rot: float = 0.02
    """Rotation noise (rad)."""
    factor: Any = None
    """RenderFactorConfig (None: the back-end's default)."""
    seed: int = 0
    """Perturbation seed."""


def scaling_scene(n_keyframes: int, n_objects: int, width: int, height: int):
    """``n_objects`` ellipsoids on a ring of radius ~0.9 m, cameras on a 3.2 m circle around."""
    from gom_graph.factors.synthetic import EllipsoidObject, look_at, raycast_frame
    from gom_graph.geometry import rot_z
    from gom_graph.types import CameraIntrinsics

    intr = CameraIntrinsics(0.8 * width, 0.8 * width, width / 2, height / 2, width, height)
    rng = np.random.default_rng(1)
    objects = []
    for i in range(n_objects):
        angle = 2 * np.pi * i / n_objects
        radius = 0.0 if n_objects == 1 else 0.9
        half = rng.uniform([0.15, 0.1, 0.15], [0.3, 0.2, 0.3])
        t = np.array([radius * np.cos(angle), radius * np.sin(angle), half[2]])
        objects.append(EllipsoidObject(i + 1, f"obj{i}", ObjectPose(rot_z(rng.uniform(-1, 1)), t, half),
                                       np.ones(3)))
    frames = []
    for k in range(n_keyframes):
        angle = 2 * np.pi * k / n_keyframes
        eye = np.array([3.2 * np.cos(angle), 3.2 * np.sin(angle), 1.6])
        frames.append(raycast_frame(k, look_at(eye, np.array([0.0, 0.0, 0.2])), intr, objects))
    return frames, objects


def _perturbed(T: np.ndarray, rng: np.random.Generator, rot: float, trans: float) -> np.ndarray:
    import gtsam

    xi = np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)]
    return T @ gtsam.Pose3.Expmap(xi).matrix()


class FixedLatentDecoder:
    """The trained decoder as a prior stand-in: raw latents, identity normalisation."""

    def __init__(self, decoder: Any) -> None:
        self.decoder = decoder

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        return z


def fit_latent(decoder: Any, steps: int = 150, seed: int = 0) -> torch.Tensor:
    """A raw latent whose decoded sdf approximates the ellipsoid that fills the object box
    (decoder frozen; Adam on the latent only)."""
    gen = torch.Generator().manual_seed(seed)
    latent = torch.nn.Parameter(0.01 * torch.randn(decoder.spec.shape, generator=gen))
    optimiser = torch.optim.Adam([latent], lr=0.05)
    for _ in range(steps):
        points = 2.5 * torch.rand(2048, 3, generator=gen) - 1.25
        target = (points.norm(dim=-1) - 1.0).clamp(-0.3, 0.3)
        sdf, _ = decoder(latent, points)
        loss = (sdf.clamp(-0.3, 0.3) - target).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return latent.detach().double()


@functools.lru_cache(maxsize=2)
def _scaling_prior(kind: str):
    """(prior, latent of every object): the ellipsoid field, or the trained decoder
    (``gom_graph/prior/weights/decoder.pt``) with one fixed latent fitted to an ellipsoid."""
    if kind == "analytic":
        from gom_graph.factors.synthetic import AnalyticPrior

        prior = AnalyticPrior()
        return prior, lambda label: prior.mean_latent(label)
    if kind == "decoder":
        from gom_graph.shape.field import load_decoder

        decoder = load_decoder(Path(__file__).resolve().parents[1] / "prior" / "weights" / "decoder.pt")
        latent = fit_latent(decoder)
        return FixedLatentDecoder(decoder), lambda label: latent
    raise InputError(f"unknown scaling field '{kind}'; known: analytic, decoder")


def scaling_problem(frames: list[RGBDFrame], objects: list, config: SolveScalingConfig) -> BatchProblem:
    """A BatchProblem over perturbed cameras and objects, one observation per visible pair."""
    from gom_graph.factors.synthetic import AnalyticState
    from gom_graph.geometry import so3_log

    rng = np.random.default_rng(config.seed)
    prior, latent_of = _scaling_prior(config.field)
    backend = BackendConfig() if config.factor is None else BackendConfig(factor=config.factor)
    odometry = [_perturbed(f.T_world_cam, rng, config.perturb_rot, config.perturb_trans) if i else
                f.T_world_cam for i, f in enumerate(frames)]
    problem = BatchProblem(frames, odometry, (0.01, 0.03), prior, backend)
    as_t = lambda x: torch.tensor(np.array(x, dtype=np.float64))  # noqa: E731
    for obj in objects:
        T = _perturbed(obj.pose.rigid(), rng, config.perturb_rot, config.perturb_trans)
        state = AnalyticState(latent_of(obj.label), as_t(T[:3, 3]), as_t(so3_log(T[:3, :3])),
                              as_t(np.log(obj.pose.scale) + rng.normal(0, 0.05, 3)))
        obs = [(f.index, f.instance_mask == obj.instance_id) for f in frames
               if (f.instance_mask == obj.instance_id).sum() >= backend.factor.model.min_mask_pixels]
        problem.objects[obj.instance_id] = ObjectRecord(obj.instance_id, obj.label, state, obs)
    return problem


def time_round(problem: BatchProblem, lm_iterations: int) -> dict:
    """Seconds to build the graph and run ``lm_iterations`` LM iterations on it."""
    import gtsam

    start = time.perf_counter()
    cpu_start = time.process_time()
    graph, values, _ = problem.build()
    built = time.perf_counter()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(lm_iterations)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    optimizer.optimize()
    end = time.perf_counter()
    n_render = sum(len(r.observations) for r in problem.objects.values())
    return dict(render_factors=n_render, factors=graph.size(), build_s=built - start,
                solve_s=end - built, round_s=end - start, cpu_s=time.process_time() - cpu_start,
                iterations=int(optimizer.iterations()),
                error_initial=graph.error(values), error_final=graph.error(optimizer.values()))


def run_solve_scaling(config: SolveScalingConfig = SolveScalingConfig(),
                      progress: Callable[[str], None] = lambda s: None) -> list[dict]:
    """One row per (keyframes, objects)."""
    rows = []
    for n_objects in config.objects:
        for n_keyframes in config.keyframes:
            progress(f"{n_keyframes} keyframes, {n_objects} objects")
            frames, objects = scaling_scene(n_keyframes, n_objects, config.width, config.height)
            problem = scaling_problem(frames, objects, config)
            row = dict(keyframes=n_keyframes, objects=n_objects)
            row.update(time_round(problem, config.lm_iterations))
            rows.append(row)
    return rows


def loglog_slope(x: list[float], y: list[float]) -> float:
    """Least-squares slope of log y against log x (1 = linear growth)."""
    lx, ly = np.log(np.asarray(x, float)), np.log(np.asarray(y, float))
    return float(np.polyfit(lx, ly, 1)[0])


def scaling_slopes(rows: list[dict], key: str = "round_s") -> dict[str, float]:
    """Log-log slopes of ``key`` against keyframes (per object count), against objects (per
    keyframe count), and against the number of rendering factors (all rows)."""
    out = {}
    for n_obj in sorted({r["objects"] for r in rows}):
        sel = [r for r in rows if r["objects"] == n_obj]
        if len(sel) > 1:
            out[f"vs keyframes, {n_obj} objects"] = loglog_slope([r["keyframes"] for r in sel],
                                                                 [r[key] for r in sel])
    for n_kf in sorted({r["keyframes"] for r in rows}):
        sel = [r for r in rows if r["keyframes"] == n_kf]
        if len(sel) > 1:
            out[f"vs objects, {n_kf} keyframes"] = loglog_slope([r["objects"] for r in sel],
                                                                [r[key] for r in sel])
    if len(rows) > 1:
        out["vs rendering factors, all"] = loglog_slope([max(r["render_factors"], 1) for r in rows],
                                                        [r[key] for r in rows])
    return out


# ----------------------------------------------------------------------------- 3: TUM cabinet
@dataclass
class TumCabinetGraphConfig:
    """Odometry alone vs. with the cabinet as an object, TUM fr3 cabinet (58 real frames)."""

    data: Path = DEFAULT_TUM
    """The sequence folder (loader DATASETS "tum")."""
    pose_sources: tuple[str, ...] = ("open3d-rgbd", "kiss-icp")
    """Odometry sources (run on the full-resolution frames)."""
    kiss_icp: fe.KissICPConfig = field(default_factory=fe.KissICPConfig)
    """kiss-icp settings (the defaults gave the 1.124 m of RESULTS.md)."""
    frame_stride: int = 1
    """Every n-th frame is a keyframe of the graph."""
    prior: str = "analytic-box"
    """PRIOR_SETUPS name ("bundled" once its weights exist)."""
    label: str = "cabinet"
    """Category label of the object."""
    odometry_noise_scale: float = 1.0
    """Factor on the front-end's odometry sigmas."""
    backend: BackendConfig = field(default_factory=lambda: fast_backend(
        association=AssociationConfig(voxel_size=0.25, min_overlap=0.05, merge_overlap=0.2,
                                      min_frames=2)))
    """Back-end settings; coarse association voxels, so that one cabinet stays one track
    under metre-scale odometry drift."""
    max_frames: int | None = None
    """Use only the first n frames (None: all)."""
    init_views: int | None = None
    """Initialise the cabinet from its first n observations only (None: all)."""


def cabinet_frames(frames: list[RGBDFrame], label: str, downscale: int) -> list[RGBDFrame]:
    """Frames at 1/downscale resolution with the cabinet as instance 1.

    Masks come from ``bench.tum_cabinet.object_mask`` with the floor plane fitted to all frames
    in ground-truth poses: a segmentation oracle standing in for a detector. The masks are the
    only place the ground truth enters; the graph's cameras come from odometry.
    """
    from gom_graph.bench.tum_cabinet import (CabinetConfig, downscale_frame, floor_plane,
                                             frame_points_world, object_mask)

    cab = CabinetConfig(downscale=downscale)
    sample = np.concatenate([frame_points_world(f, cab.max_depth)[0][::97] for f in frames])
    plane = floor_plane(sample)
    rng = np.random.default_rng(0)
    out = []
    for frame in frames:
        small, mask = downscale_frame(frame, cab.downscale, object_mask(frame, plane, cab, rng))
        labels = {1: label} if mask.any() else {}
        out.append(dataclasses.replace(small, instance_mask=mask.astype(np.int32),
                                       instance_labels=labels))
    return out


def run_tum_cabinet_graph(config: TumCabinetGraphConfig = TumCabinetGraphConfig(),
                          progress: Callable[[str], None] = lambda s: None) -> list[dict]:
    """One row per pose source: ATE (m, SE(3)-aligned, keyframes) alone and with the object."""
    import gom_graph.data.tum  # noqa: F401  (registers the "tum" loader)
    from gom_graph.registry import DATASETS

    if not Path(config.data).is_dir():
        raise InputError(f"TUM cabinet data {config.data} is absent")
    sequence = DATASETS.create("tum", config.data)
    n = len(sequence) if config.max_frames is None else min(config.max_frames, len(sequence))
    frames = [sequence[i] for i in range(n)]
    truth = [f.T_world_cam for f in frames]
    progress("masks")
    small = cabinet_frames(frames, config.label, 2)
    kf = list(range(0, n, config.frame_stride))
    setup = with_init_views(get_prior_setup(config.prior), config.init_views, config.backend)
    rows = []
    for source in config.pose_sources:
        progress(source)
        start = time.perf_counter()
        trajectory = fe.track(make_pose_source(source, config.kiss_icp), frames)
        odo_seconds = time.perf_counter() - start
        odo = [trajectory.T_world_cam[k] for k in kf]
        sigmas = odometry_sigmas(trajectory, kf, config.odometry_noise_scale)
        kf_frames = [small[k] for k in kf]
        result, graph_seconds = _graph_run(kf_frames, odo, sigmas, setup, config.backend)
        kf_truth = [truth[k] for k in kf]
        ate_odo = metrics.ate(np.array(odo), np.array(kf_truth)).rmse
        ate_graph = keyframe_ate(result, kf_frames, kf_truth)
        rows.append(dict(source=source, frames=len(kf), objects=len(result.objects),
                         ate_odometry=ate_odo, ate_graph=ate_graph,
                         ate_reduction=1.0 - ate_graph / ate_odo,
                         unreliable_steps=sum(not s.reliable for s in trajectory.steps),
                         sigma_rot_deg=float(np.degrees(sigmas[:3].mean())),
                         sigma_trans=float(sigmas[3:].mean()),
                         graph_error_initial=result.stats.get("graph_error_initial", float("nan")),
                         graph_error=result.stats.get("graph_error", float("nan")),
                         seconds_odometry=odo_seconds, seconds_graph=graph_seconds))
    return rows


# ----------------------------------------------------------------------------- tables
def markdown_table(rows: list[dict], columns: list[str] | None = None, digits: int = 3) -> str:
    """Rows as a Markdown table (floats with ``digits`` decimals)."""
    if not rows:
        return "(no rows)"
    columns = columns or list(rows[0])
    fmt = lambda v: (f"{v:.{digits}f}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)

"""Benchmarks of the factor-graph back-end (``gom_graph.graph.batch``).

Three measurements, each a function of a config dataclass that returns table rows (dicts):

- ``run_odometry_vs_graph``: synthetic test sequences; camera ATE of the odometry alone vs. the
  object graph (``map_sequence`` fed with those odometry poses), and object IoU / CD with the
  graph's cameras vs. with ground-truth cameras.
- ``run_solve_scaling``: seconds per graph round (build + a fixed number of Levenberg-Marquardt
  iterations) against the number of keyframes and objects, on ray-cast ellipsoid scenes.
- ``run_tum_cabinet_graph``: the real TUM fr3 cabinet; ATE of open3d / kiss-icp odometry alone
  vs. with the cabinet as an object in the graph.

The odometry, the step noise handed to the graph and the scoring are the pipeline's own stages
(``gom_graph.stages``), not copies:

- Odometry: ``stages.odometry.estimate_odometry`` with the pose source named in the benchmark
  config (``odometry_config``); the back-end gets ``stages.odometry.step_noise``: one composed
  6 x 6 covariance per keyframe step (``Odometry.step_covariances``), as ``gom-graph map``
  does. The ground-truth-camera reference runs the ``ground-truth`` source through the same
  stage.
- Keyframes are every ``keyframe_stride``-th frame (the keyframe stage with motion thresholds
  off and ``max_gap = keyframe_stride``), the same for every pose source, so the odometry,
  graph and ground-truth-camera runs see identical observations.
- ATE: RMSE of keyframe positions after SE(3) Umeyama alignment (``metrics.ate``); the graph's
  is ``stages.evaluation.evaluate``'s ``ate_rmse``, the odometry's the same metric over the
  same keyframes.
- Objects are scored by ``stages.evaluation.evaluate`` in the world frame without alignment:
  odometry starts at the first frame's ground-truth pose and the graph's gauge prior keeps the
  first camera there. Mapped objects are matched to ground-truth objects as the pipeline
  matches them (``stages.evaluation.match_ground_truth``: Hungarian assignment on centre
  distance, a different category costs ``match_distance`` more, pairs farther than
  ``match_distance`` unmatched); IoU
  is the world-AABB IoU (as the GOM paper) averaged over every ground-truth object observed in
  at least ``min_frames`` keyframes, 0 for a missed one; CD is the Chamfer distance (m)
  averaged over matched objects.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from gom_graph import metrics
from gom_graph.config import EvaluationConfig, GomConfig, OdometryConfig
from gom_graph.errors import InputError
from gom_graph.graph.association import AssociationConfig
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.graph.batch import BatchProblem, map_sequence
from gom_graph.graph.objects import ObjectRecord
from gom_graph.odometry.kiss_icp import KissICPConfig
from gom_graph.results import MappedObject, MapResult
from gom_graph.stages.evaluation import evaluate
from gom_graph.stages.load import LoadedSequence
from gom_graph.stages.odometry import estimate_odometry, step_noise, with_poses
from gom_graph.types import GroundTruthObject, ObjectPose, RGBDFrame

log = logging.getLogger(__name__)

DEFAULT_DATA_ROOT = Path("outputs/bench_data/graph")
"""Where the synthetic sequences are generated (relative to the working directory)."""
DEFAULT_TUM = Path("../shared/data/tum_fr3_cabinet")
"""The TUM fr3 cabinet folder (relative to the working directory, as in the README)."""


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
    from gom_graph.testing import AnalyticPrior, StaticMapper, box_field

    if field_kind == "box":
        prior = AnalyticPrior(np.array([1.0, 1.0, 1.0, 0.05]), field=box_field)

        def mesh(latent: torch.Tensor):
            import trimesh

            return trimesh.creation.box(extents=2 * latent.detach().double().numpy()[:3])
    else:
        prior, mesh = AnalyticPrior(), _ellipsoid_mesh
    return PriorSetup(prior, StaticMapper(prior), mesh, f"analytic-{field_kind}")


def _bundled_setup(mesh_resolution: int = 32) -> PriorSetup:
    """The bundled diffusion prior and its shape model; the back-end's default ObjectMapper."""
    from gom_graph.prior.bundled import BundledPrior

    prior = BundledPrior.load()
    return PriorSetup(prior, None, lambda z: prior.shape_model.extract_mesh(z, mesh_resolution),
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


# ----------------------------------------------------------------------------- pipeline steps
def odometry_config(source: str, keyframe_stride: int, kiss_icp: KissICPConfig | None = None
                    ) -> GomConfig:
    """A run config whose odometry stage is the pose source ``source`` (POSE_SOURCES name) with
    a keyframe every ``keyframe_stride``-th frame (motion thresholds off), so that every source
    maps the same keyframes; everything else is the pipeline's default."""
    odometry = OdometryConfig(source=source)
    keyframes = dataclasses.replace(odometry.keyframes, min_translation=math.inf,
                                    min_rotation_deg=math.inf, max_gap=keyframe_stride)
    odometry = dataclasses.replace(odometry, keyframes=keyframes)
    if kiss_icp is not None:
        odometry = dataclasses.replace(odometry, kiss_icp=kiss_icp)
    return GomConfig(odometry=odometry)


@dataclass
class OdometryRun:
    """The pipeline's odometry stage over a sequence, and what the back-end gets from it."""

    odometry: Any
    """``stages.odometry.Odometry``: every frame's pose, the keyframes, the per-step covariances."""
    noise: Any
    """``stages.odometry.step_noise``: the per-keyframe-step covariances (or sigmas), scaled."""
    seconds: float
    """Wall time of the odometry stage."""
    config: GomConfig
    """The run config it was made with."""

    @property
    def keyframe_poses(self) -> list[np.ndarray]:
        return [self.odometry.T_world_cam[k] for k in self.odometry.keyframes]


def scale_noise(noise: Any, scale: float) -> Any:
    """Step noise with every standard deviation times ``scale`` (covariances times scale^2)."""
    if scale == 1.0 or noise is None:
        return noise
    if isinstance(noise, list):
        return [np.asarray(c, dtype=np.float64) * scale ** 2 for c in noise]
    return np.asarray(noise, dtype=np.float64) * scale


def median_sigmas(noise: Any) -> np.ndarray:
    """Median per-axis standard deviations [rot (rad) x3, trans (m) x3] of the step noise handed
    to the graph (NaN without any)."""
    if noise is None:
        return np.full(6, np.nan)
    if isinstance(noise, list):
        sigmas = [np.sqrt(np.diag(c)) for c in noise]
        return np.median(sigmas, axis=0) if sigmas else np.full(6, np.nan)
    return np.asarray(noise, dtype=np.float64)


def run_odometry(frames: list[RGBDFrame], source: str, keyframe_stride: int,
                 kiss_icp: KissICPConfig | None = None, noise_scale: float = 1.0) -> OdometryRun:
    """``stages.odometry.estimate_odometry`` with ``source`` over all frames, and
    ``stages.odometry.step_noise`` of its keyframes (every ``keyframe_stride``-th frame)."""
    config = odometry_config(source, keyframe_stride, kiss_icp)
    start = time.perf_counter()
    odometry = estimate_odometry(frames, config)
    seconds = time.perf_counter() - start
    expected = list(range(0, len(frames), keyframe_stride))
    if list(odometry.keyframes) != expected:
        raise InputError(f"the odometry stage picked keyframes {odometry.keyframes}, not every "
                         f"{keyframe_stride}-th frame")
    noise = step_noise(odometry, len(expected), config)
    return OdometryRun(odometry, scale_noise(noise, noise_scale), seconds, config)


def unreliable_steps(run: OdometryRun) -> int:
    """Keyframe steps that compose an unreliable odometry step (its failure covariance: a
    rotation standard deviation of at least ``step_noise.failure_sigma_rot_deg``)."""
    limit = np.radians(run.config.odometry.step_noise.failure_sigma_rot_deg) * (1 - 1e-6)
    return sum(bool(np.sqrt(np.diag(c)[:3]).max() >= limit)
               for c in run.odometry.step_covariances or [])


def world_mesh(obj: MappedObject, setup: PriorSetup):
    if obj.mesh_world is not None:
        return obj.mesh_world
    from gom_graph.shape.mesh import mesh_to_world

    mesh = setup.canonical_mesh(obj.latent)
    return None if mesh is None else mesh_to_world(mesh, obj.pose)


@dataclass
class ObjectScores:
    iou: float
    """Mean world-AABB IoU over the observed ground-truth objects (0 for a missed one)."""
    cd: float
    """Mean Chamfer distance (m) over matched objects."""
    n_truth: int
    n_matched: int
    ate: float = float("nan")
    """ATE (m) of the map's keyframes against the frames' ground truth (NaN under 3 keyframes)."""


def evaluate_map(result: MapResult, frames: list[RGBDFrame], truth: list[GroundTruthObject],
                 setup: PriorSetup, max_distance: float = 0.5, samples: int = 2000) -> ObjectScores:
    """``stages.evaluation.evaluate`` of the map against ``truth`` and the ground-truth poses of
    ``frames``; objects without a mesh get one from the prior setup first."""
    objects = [dataclasses.replace(o, mesh_world=world_mesh(o, setup)) for o in result.objects]
    sequence = LoadedSequence("benchmark", frames, list(truth))
    config = GomConfig(evaluation=EvaluationConfig(num_samples=samples,
                                                   max_match_distance=max_distance))
    per_object, per_map = evaluate(dataclasses.replace(result, objects=objects), sequence, config)
    iou = sum(row["iou_aabb"] for row in per_object.values()) / len(truth) if truth else math.nan
    return ObjectScores(iou, per_map.get("mean_chamfer", math.nan), len(truth), len(per_object),
                        per_map.get("ate_rmse", math.nan))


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

    data_root: Path = DEFAULT_DATA_ROOT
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
    kiss_icp: KissICPConfig = field(default_factory=lambda: KissICPConfig(convergence_criterion=1e-3))
    """kiss-icp settings (1e-3 convergence: ~3x faster at the same accuracy, see RESULTS.md)."""
    odometry_noise_scale: float = 1.0
    """Factor on the odometry stage's step standard deviations handed to the graph."""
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
    """Largest centre distance (m) of a mapped / ground-truth object match (the pipeline's
    ``evaluation.max_match_distance``)."""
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


def _graph_run(frames: list[RGBDFrame], poses: list[np.ndarray], noise: Any,
               setup: PriorSetup, backend: BackendConfig) -> tuple[MapResult, float]:
    start = time.perf_counter()
    result = map_sequence(with_poses(frames, poses), poses, noise, setup.prior, backend,
                          mapper=setup.mapper)
    return result, time.perf_counter() - start


def _sequence_row(path: Path, trajectory: str, source: str, run: OdometryRun, scores: ObjectScores,
                  reference: ObjectScores, truth_all: list[np.ndarray], result: MapResult,
                  graph_seconds: float) -> dict:
    kf = run.odometry.keyframes
    ate_odo = metrics.ate(np.array(run.keyframe_poses), np.array([truth_all[k] for k in kf])).rmse
    return dict(
        sequence=path.name, trajectory=trajectory, source=source, keyframes=len(kf),
        objects=scores.n_truth, mapped=scores.n_matched,
        ate_odometry_all=metrics.ate(np.array(run.odometry.T_world_cam), np.array(truth_all)).rmse,
        ate_odometry=ate_odo, ate_graph=scores.ate,
        ate_reduction=1.0 - scores.ate / ate_odo if ate_odo > 0 else float("nan"),
        iou=scores.iou, cd=scores.cd, iou_gt_cameras=reference.iou, cd_gt_cameras=reference.cd,
        mapped_gt_cameras=reference.n_matched, seconds_odometry=run.seconds,
        seconds_graph=graph_seconds, rounds=result.stats.get("rounds", float("nan")))


def run_sequence(path: Path, trajectory: str, config: OdometryGraphConfig,
                 setup: PriorSetup) -> list[dict]:
    """Rows (one per pose source) of one synthetic sequence."""
    from gom_graph.data.synthetic import SyntheticSequence

    sequence = SyntheticSequence(path)
    frames = list(sequence)
    truth_all = [f.T_world_cam for f in frames]
    kf_frames = frames[::config.keyframe_stride]
    gt_objects = observed_truth(kf_frames, sequence.ground_truth(), config.min_mask_pixels,
                                config.backend.association.min_frames)

    def mapped(source: str) -> tuple[OdometryRun, MapResult, float, ObjectScores]:
        run = run_odometry(frames, source, config.keyframe_stride, config.kiss_icp,
                           config.odometry_noise_scale)
        result, seconds = _graph_run(kf_frames, run.keyframe_poses, run.noise, setup, config.backend)
        scores = evaluate_map(result, kf_frames, gt_objects, setup, config.match_distance,
                              config.chamfer_samples)
        return run, result, seconds, scores

    reference = ObjectScores(float("nan"), float("nan"), len(gt_objects), 0)
    if config.ground_truth_cameras:
        reference = mapped("ground-truth")[3]
    rows = []
    for source in config.pose_sources:
        run, result, graph_seconds, scores = mapped(source)
        rows.append(_sequence_row(path, trajectory, source, run, scores, reference, truth_all,
                                  result, graph_seconds))
        log.info("%s %s: ATE %.3f -> %.3f m, IoU %.3f (gt cams %.3f)", path.name, source,
                 rows[-1]["ate_odometry"], scores.ate, scores.iou, reference.iou)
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
    seeds: tuple[int, ...] = ()
    """Perturbation seeds to run, each a problem of its own (empty: ``seed`` alone)."""
    jacobians: tuple[str, ...] = ("closed-form",)
    """Linearisations to time (``JACOBIANS``): "closed-form" (the field's point Jacobian, the
    default) and / or "forward-ad" (forward-mode AD through the network, the code before it).
    With several, each (keyframes, objects) alternates between them, on the same problem."""
    search_grids: tuple[int | None, ...] = (None,)
    """Surface-search grids to time (``RenderFactorConfig.search_grid``: vertices per axis of
    each object's sdf grid, 0 for none; None: the factor configuration's own). With several,
    each (keyframes, objects) alternates between them as between the linearisations."""
    repeats: int = 1
    """Rounds per (keyframes, objects, linearisation, search grid), alternating with the other
    variants: the machine's speed drifts within minutes, alternation spreads it evenly."""


JACOBIANS: dict[str, bool] = {"closed-form": True, "forward-ad": False}
"""Linearisation name -> ``RenderFactorConfig.closed_form_jacobian`` (the point factors follow)."""


def scaling_scene(n_keyframes: int, n_objects: int, width: int, height: int):
    """``n_objects`` ellipsoids on a ring of radius ~0.9 m, cameras on a 3.2 m circle around."""
    from gom_graph.geometry import rot_z
    from gom_graph.testing import EllipsoidObject, look_at, raycast_frame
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
        from gom_graph.shape.model import ShapeModel

        self.shape_model = ShapeModel(decoder)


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
    (``gom_graph/shape/weights/decoder.pt``) with one fixed latent fitted to an ellipsoid."""
    if kind == "analytic":
        from gom_graph.testing import AnalyticPrior

        prior = AnalyticPrior()
        return prior, lambda label: prior.mean_latent(label)
    if kind == "decoder":
        from gom_graph.shape.field import load_decoder

        decoder = load_decoder()  # the shipped weights
        latent = fit_latent(decoder)
        return FixedLatentDecoder(decoder), lambda label: latent
    raise InputError(f"unknown scaling field '{kind}'; known: analytic, decoder")


def scaling_problem(frames: list[RGBDFrame], objects: list, config: SolveScalingConfig) -> BatchProblem:
    """A BatchProblem over perturbed cameras and objects, one observation per visible pair."""
    from gom_graph.geometry import so3_log
    from gom_graph.testing import AnalyticState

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


def time_round(problem: BatchProblem, lm_iterations: int,
               reference: BatchProblem | None = None) -> dict:
    """Seconds to build the graph and run ``lm_iterations`` LM iterations on it. With a
    ``reference`` (the same problem under other factor settings, built outside the timing),
    ``error_final_reference`` is the reference graph's error at the final values: the
    objective of one setting, compared across settings."""
    import gtsam

    reference_graph = reference.build()[0] if reference is not None else None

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
    row = dict(render_factors=n_render, factors=graph.size(), build_s=built - start,
               solve_s=end - built, round_s=end - start, cpu_s=time.process_time() - cpu_start,
               iterations=int(optimizer.iterations()),
               error_initial=graph.error(values), error_final=graph.error(optimizer.values()))
    if reference_graph is not None:
        row["error_final_reference"] = reference_graph.error(optimizer.values())
    return row


def run_solve_scaling(config: SolveScalingConfig = SolveScalingConfig(),
                      progress: Callable[[str], None] = lambda s: None) -> list[dict]:
    """One row per (keyframes, objects, repeat, linearisation)."""
    unknown = [j for j in config.jacobians if j not in JACOBIANS]
    if unknown or not config.jacobians:
        raise InputError(f"unknown linearisation(s) {unknown or '(none given)'}; known: "
                         f"{', '.join(JACOBIANS)}")
    if config.repeats < 1:
        raise InputError(f"repeats must be >= 1, got {config.repeats}")
    base = config.factor if config.factor is not None else BackendConfig().factor
    if not config.search_grids:
        raise InputError("no search grid given (None: the factor configuration's own)")
    grids = [base.search_grid if g is None else g for g in config.search_grids]
    for g in grids:  # RenderFactorConfig checks each before anything runs
        dataclasses.replace(base, search_grid=g)
    # the objective every variant's final values are also scored by: the first variant's
    reference = dataclasses.replace(base, closed_form_jacobian=JACOBIANS[config.jacobians[0]],
                                    search_grid=grids[0])
    several = len(config.jacobians) > 1 or len(grids) > 1
    rows = []
    for n_objects in config.objects:
        for n_keyframes in config.keyframes:
            progress(f"{n_keyframes} keyframes, {n_objects} objects")
            frames, objects = scaling_scene(n_keyframes, n_objects, config.width, config.height)
            for seed, repeat in itertools.product(config.seeds or (config.seed,),
                                                  range(config.repeats)):
                for jacobian, grid in itertools.product(config.jacobians, grids):
                    factor = dataclasses.replace(base, closed_form_jacobian=JACOBIANS[jacobian],
                                                 search_grid=grid)
                    problem = scaling_problem(frames, objects, dataclasses.replace(
                        config, factor=factor, seed=seed))
                    ref = (scaling_problem(frames, objects, dataclasses.replace(
                        config, factor=reference, seed=seed)) if several else None)
                    row = dict(keyframes=n_keyframes, objects=n_objects, jacobian=jacobian,
                               search_grid=grid, seed=seed, repeat=repeat)
                    row.update(time_round(problem, config.lm_iterations, ref))
                    rows.append(row)
    return rows


def scaling_means(rows: list[dict], key: str = "round_s") -> list[dict]:
    """Mean and spread of ``key`` per (keyframes, objects, linearisation, search grid) over the
    seeds and repeats."""
    groups: dict[tuple, list[float]] = {}
    for r in rows:
        groups.setdefault((r["keyframes"], r["objects"], r["jacobian"], r.get("search_grid")),
                          []).append(r[key])
    return [dict(keyframes=k, objects=o, jacobian=j, search_grid=g, runs=len(v),
                 mean=float(np.mean(v)), min=float(np.min(v)), max=float(np.max(v)))
            for (k, o, j, g), v in groups.items()]


def loglog_slope(x: list[float], y: list[float]) -> float:
    """Least-squares slope of log y against log x (1 = linear growth); NaN without two distinct
    positive x with positive y."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = (x > 0) & (y > 0) & np.isfinite(x) & np.isfinite(y)
    if len(np.unique(x[keep])) < 2:
        return float("nan")
    return float(np.polyfit(np.log(x[keep]), np.log(y[keep]), 1)[0])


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
    kiss_icp: KissICPConfig = field(default_factory=KissICPConfig)
    """kiss-icp settings (the defaults gave the 1.124 m of RESULTS.md)."""
    frame_stride: int = 1
    """Every n-th frame is a keyframe of the graph."""
    prior: str = "analytic-box"
    """PRIOR_SETUPS name ("bundled" once its weights exist)."""
    label: str = "cabinet"
    """Category label of the object."""
    odometry_noise_scale: float = 1.0
    """Factor on the odometry stage's step standard deviations."""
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

    Masks come from ``gom_graph_bench.tum_cabinet.object_mask`` with the floor plane fitted to all frames
    in ground-truth poses: a segmentation oracle standing in for a detector. The masks are the
    only place the ground truth enters; the graph's cameras come from odometry.
    """
    from gom_graph_bench.tum_cabinet import (CabinetConfig, downscale_frame, floor_plane,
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
    setup = with_init_views(get_prior_setup(config.prior), config.init_views, config.backend)
    rows = []
    for source in config.pose_sources:
        progress(source)
        run = run_odometry(frames, source, config.frame_stride, config.kiss_icp,
                           config.odometry_noise_scale)
        kf_frames = [small[k] for k in run.odometry.keyframes]
        result, graph_seconds = _graph_run(kf_frames, run.keyframe_poses, run.noise, setup,
                                           config.backend)
        rows.append(_tum_row(source, run, result, kf_frames, truth, setup, graph_seconds))
    return rows


def _tum_row(source: str, run: OdometryRun, result: MapResult, kf_frames: list[RGBDFrame],
             truth: list[np.ndarray], setup: PriorSetup, graph_seconds: float) -> dict:
    kf = run.odometry.keyframes
    ate_odo = metrics.ate(np.array(run.keyframe_poses), np.array([truth[k] for k in kf])).rmse
    ate_graph = evaluate_map(result, kf_frames, [], setup).ate
    sigmas = median_sigmas(run.noise)
    return dict(source=source, frames=len(kf), objects=len(result.objects),
                ate_odometry=ate_odo, ate_graph=ate_graph, ate_reduction=1.0 - ate_graph / ate_odo,
                unreliable_steps=unreliable_steps(run),
                sigma_rot_deg=float(np.degrees(sigmas[:3].mean())),
                sigma_trans=float(sigmas[3:].mean()),
                graph_error_initial=result.stats.get("graph_error_initial", float("nan")),
                graph_error=result.stats.get("graph_error", float("nan")),
                seconds_odometry=run.seconds, seconds_graph=graph_seconds)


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

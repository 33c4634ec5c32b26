"""End-to-end glue: sequence -> odometry -> object mapping -> outputs and metrics.

Each stage is a plain function; ``Components`` bundles them so that tests (and other front
ends) can swap any stage for a fake. Nothing here knows which algorithm runs: loaders, pose
sources and priors come from ``gom_graph.registry`` by name.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, TypeVar

import numpy as np

from gom_graph.config import GomConfig, config_to_yaml
from gom_graph.errors import GomGraphError, InputError
from gom_graph.io import outputs
from gom_graph.io.atomic import atomic_output_dir
from gom_graph.results import MappedObject, MapResult
from gom_graph.registry import DATASETS, POSE_SOURCES, PRIORS
from gom_graph.types import GroundTruthObject, RGBDFrame
from gom_graph.viz.progress import mapping_progress, odometry_progress, progress_enabled
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)
T = TypeVar("T")


def load_plugins() -> None:
    """Fill the dataset, pose-source and prior registries (see ``gom_graph.plugins``)."""
    importlib.import_module("gom_graph.plugins")


def check_names(config: GomConfig) -> None:
    """Every loader, pose source, prior, mode and executor the config names exists (and the Ray
    address is well formed): an InputError before any frame is read."""
    from gom_graph.executor import check_executor_config
    from gom_graph.mapping.modes import get_mode

    load_plugins()
    DATASETS.get(config.dataset.format)
    POSE_SOURCES.get(config.odometry.source)
    check_options(PRIORS.get(config.prior.name), config.prior.options,
                  f"prior.options for '{config.prior.name}'")
    get_mode(config.mode)
    check_executor_config(config.executor)


def check_options(factory: Callable[..., Any], options: dict[str, Any], what: str) -> None:
    """InputError when ``factory`` does not take the keyword arguments ``options``."""
    import inspect

    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # no signature to check (a builtin): the call will tell
        return
    try:
        signature.bind_partial(**options)
    except TypeError as err:
        known = [n for n, p in signature.parameters.items()
                 if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
        raise InputError(f"bad {what}: {err}; known: {', '.join(known) or 'none'}") from None


# ----------------------------------------------------------------------------- progress
def track(items: Iterable[T], description: str, total: int | None = None,
          enabled: bool = True) -> Iterator[T]:
    """A rich progress bar over ``items`` (transient; silent when ``enabled`` is False)."""
    if not enabled:
        yield from items
        return
    from rich.progress import track as rich_track

    yield from rich_track(items, description=description, total=total, transient=True)


@contextlib.contextmanager
def status(description: str, enabled: bool = True) -> Iterator[None]:
    """A rich spinner on stderr for a stage without progress callbacks."""
    log.info(description)
    if not enabled:
        yield
        return
    from rich.console import Console

    with Console(stderr=True).status(description):
        yield


# ----------------------------------------------------------------------------- loading
@dataclass
class LoadedSequence:
    """Frames read into memory, with whatever ground truth the sequence has."""

    name: str
    frames: list[RGBDFrame]
    ground_truth: list[GroundTruthObject] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """Human-readable reasons for every frame or object dropped on the way."""
    masks: str = ""
    """What the mask stage gave (source and objects), for the reason of an empty map."""

    @property
    def T_world_cam_true(self) -> dict[int, np.ndarray]:
        return {f.index: f.T_world_cam for f in self.frames if f.T_world_cam is not None}


def open_sequence(path: Path, config: GomConfig) -> Any:
    """The dataset object of ``path`` from the loader named ``config.dataset.format``."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"sequence {path} does not exist")
    if not path.is_dir():
        raise InputError(f"sequence {path} is a file, not a folder; expected a sequence folder "
                         f"of the '{config.dataset.format}' format (see docs/formats.md)")
    factory = DATASETS.get(config.dataset.format)
    try:
        return factory(path, **config.dataset.options)
    except TypeError as err:
        raise InputError(f"bad dataset.options for '{config.dataset.format}': {err}") from None


def _ground_truth_of(dataset: Any) -> list[GroundTruthObject]:
    """The dataset's ground-truth objects: its ``ground_truth()`` method (synthetic) or
    ``ground_truth_objects`` attribute; none for datasets without object ground truth."""
    objects = getattr(dataset, "ground_truth", None) or getattr(dataset, "ground_truth_objects", None)
    if callable(objects):
        objects = objects()
    return list(objects or [])


FAIL_FAST_FRAMES = 3
"""When this many frames fail before any succeeds, the problem is systematic: stop at once."""


def read_frames(dataset: Any, config: GomConfig, show_progress: bool = True
                ) -> tuple[list[RGBDFrame], list[str]]:
    """The selected frames; unreadable ones are skipped (logged) up to a limit."""
    indices = list(range(0, len(dataset), config.dataset.stride))[:config.dataset.max_frames]
    frames, skipped = [], []
    for i in track(indices, "reading frames", total=len(indices), enabled=show_progress):
        try:
            frames.append(dataset[i])
        except InputError as err:
            log.info("skipping frame %d: %s", i, err)
            skipped.append(f"frame {i}: {err}")
            if not frames and len(skipped) == min(FAIL_FAST_FRAMES, len(indices)):
                raise InputError(f"the first {len(skipped)} frames are unreadable; "
                                 f"{skipped[0]}") from None
    if not indices:
        raise InputError("the sequence has no frames (check dataset.stride / max_frames)")
    if len(skipped) / len(indices) > config.input.max_bad_frame_fraction:
        raise InputError(f"{len(skipped)} of {len(indices)} frames are unreadable; first: "
                         f"{skipped[0]}")
    if skipped:
        log.warning("skipped %d unreadable frame(s); first: %s", len(skipped), skipped[0])
    return frames, skipped


def sequence_from_dataset(dataset: Any, name: str, config: GomConfig,
                          show_progress: bool = True) -> LoadedSequence:
    """Read and sanity-filter the frames of an opened dataset."""
    frames, skipped = read_frames(dataset, config, show_progress)
    frames, dropped = filter_frames(frames, config)
    return LoadedSequence(name, frames, _ground_truth_of(dataset), skipped + dropped)


def load_sequence(path: Path, config: GomConfig, show_progress: bool = True) -> LoadedSequence:
    """Open ``path`` with the configured loader, read and sanity-filter its frames."""
    return sequence_from_dataset(open_sequence(path, config), Path(path).name, config, show_progress)


# ----------------------------------------------------------------------------- input filters
def _drop_small_masks(frame: RGBDFrame, min_pixels: int) -> list[str]:
    if frame.instance_mask is None:
        return []
    ids, counts = np.unique(frame.instance_mask, return_counts=True)
    dropped = []
    for instance, count in zip(ids, counts):
        if instance != 0 and count < min_pixels:
            frame.instance_mask[frame.instance_mask == instance] = 0
            dropped.append(f"frame {frame.index}: mask of object {instance} has {count} pixels "
                           f"(< input.min_mask_pixels = {min_pixels}); dropped")
    present = set(np.unique(frame.instance_mask).tolist())
    frame.instance_labels = {k: v for k, v in frame.instance_labels.items() if k in present}
    return dropped


def _clean_depth(frame: RGBDFrame) -> None:
    """Infinite or negative depth becomes NaN (= missing)."""
    bad = ~np.isfinite(frame.depth) | (frame.depth < 0)
    if bad.any():
        frame.depth = np.where(bad, np.float32(np.nan), frame.depth).astype(np.float32)


def _views_per_object(frames: list[RGBDFrame]) -> dict[int, int]:
    views: dict[int, int] = {}
    for frame in frames:
        for instance in frame.instance_labels:
            views[instance] = views.get(instance, 0) + 1
    return views


def _drop_objects(frames: list[RGBDFrame], object_ids: set[int]) -> None:
    for frame in frames:
        if frame.instance_mask is not None and object_ids & set(frame.instance_labels):
            frame.instance_mask[np.isin(frame.instance_mask, list(object_ids))] = 0
        frame.instance_labels = {k: v for k, v in frame.instance_labels.items() if k not in object_ids}


def filter_frames(frames: list[RGBDFrame], config: GomConfig) -> tuple[list[RGBDFrame], list[str]]:
    """Drop frames without enough depth, tiny masks and objects seen too rarely (all logged)."""
    kept, dropped = [], []
    for frame in frames:
        _clean_depth(frame)
        valid = float(frame.valid_depth.mean())
        if valid < config.input.min_valid_depth_fraction:
            dropped.append(f"frame {frame.index}: only {valid:.1%} of the depth is valid; skipped")
            continue
        dropped += _drop_small_masks(frame, config.input.min_mask_pixels)
        kept.append(frame)
    if not kept:
        raise InputError("no frame has usable depth (all depth missing, NaN or non-positive)")
    if not any(f.instance_labels for f in kept):
        log.info("no frame has instance masks; the mask stage makes them (masks.source)")
    rare = {k for k, n in _views_per_object(kept).items() if n < config.input.min_views}
    _drop_objects(kept, rare)
    dropped += [f"object {k}: seen in fewer than input.min_views = {config.input.min_views} "
                f"frames; skipped" for k in sorted(rare)]
    for message in dropped:
        log.info(message)
    if dropped:
        log.warning("input filters dropped %d item(s) (frames, masks, objects); -v lists them",
                    len(dropped))
    return kept, dropped


# ----------------------------------------------------------------------------- odometry, prior
@dataclass
class Odometry:
    """Initial camera poses for mapping."""

    T_world_cam: list[np.ndarray]
    """One 4 x 4 camera-to-world pose per frame, in frame order."""
    noise: Any = None
    """Typical odometry uncertainty of one keyframe step, 6 sigmas [rot (rad) x3, trans (m) x3]
    (median over the steps; None = the back-end's default)."""
    keyframes: list[int] | None = None
    """Positions of the keyframes in the frame list (None = every frame)."""
    step_covariances: list[np.ndarray] | None = None
    """One 6 x 6 covariance per consecutive keyframe pair, of ``T_kf_i^-1 T_kf_j`` composed over
    the frames in between, in GTSAM's Pose3 tangent order [rot, trans] with right perturbations
    (None = only ``noise`` is known)."""


def _pose_source(config: GomConfig) -> Any:
    """The configured pose source; its factory reads its own settings from the section."""
    return POSE_SOURCES.create(config.odometry.source, config.odometry)


def keyframe_covariances(trajectory: Any, keyframes: list[int]) -> list[np.ndarray]:
    """The composed covariance of every step between consecutive keyframes."""
    return [trajectory.relative(i, j).covariance for i, j in zip(keyframes[:-1], keyframes[1:])]


def keyframe_noise(trajectory: Any, keyframes: list[int]) -> np.ndarray | None:
    """Median sigmas of the composed odometry steps between consecutive keyframes."""
    sigmas = [np.sqrt(np.diag(c)) for c in keyframe_covariances(trajectory, keyframes)]
    return np.median(np.array(sigmas), axis=0) if sigmas else None


def estimate_odometry(frames: list[RGBDFrame], config: GomConfig) -> Odometry:
    """Run the pose source named ``config.odometry.source`` over the frames, pick keyframes."""
    from gom_graph.graph.frontend import track as track_poses

    trajectory = track_poses(_pose_source(config), frames, config.odometry.keyframes,
                             config.odometry.step_noise)
    if len(trajectory.T_world_cam) != len(frames):
        raise InputError(f"pose source '{config.odometry.source}' gave "
                         f"{len(trajectory.T_world_cam)} poses for {len(frames)} frames")
    keyframes = list(trajectory.keyframes)
    return Odometry(list(trajectory.T_world_cam), keyframe_noise(trajectory, keyframes), keyframes,
                    keyframe_covariances(trajectory, keyframes))


def load_prior(config: GomConfig) -> Any:
    """The shape prior named ``config.prior.name`` (PriorUnavailableError without weights)."""
    try:
        return PRIORS.create(config.prior.name, **config.prior.options)
    except TypeError as err:  # a factory taking **kwargs passes them on: checked only here
        if "keyword argument" not in str(err) or not config.prior.options:
            raise
        raise InputError(f"bad prior.options for '{config.prior.name}': {err}") from None


def check_prompts(frames: list[RGBDFrame], prior: Any, config: GomConfig) -> list[str]:
    """Log every category whose prompt the prior does not know (it maps them unconditionally)."""
    categories = sorted({c for f in frames for c in f.instance_labels.values()})
    notes = []
    for category in categories:
        prompt = config.prior.prompts.get(category, category)
        condition = prior.encode_prompt(prompt)
        if getattr(condition, "category", prompt) is None:
            notes.append(f"prompt '{prompt}' matches no category of prior '{config.prior.name}'; "
                         "its objects are mapped with the unconditional prior")
            log.warning(notes[-1])
    return notes


def make_refinement(prior: Any, config: GomConfig, sink: Sink, executor: Any) -> Any:
    """The back-end's ``graph.refinement.Refinement`` of a run, the one place where the run's
    mapper settings (``mapper``: detail grids, mesh resolution), prompts (``prior.prompts``),
    mode and seed reach it: the object mapper initialises objects here, ``executor`` (local or
    Ray) refines them."""
    from gom_graph.graph.refinement import Refinement
    from gom_graph.mapping.distributed import refine_spec
    from gom_graph.mapping.object_mapper import ObjectMapper

    return Refinement(ObjectMapper(prior, config.mapper, sink), prompts=config.prior.prompts,
                      mode=config.mode, executor=executor, spec=refine_spec(prior, config.mapper),
                      base_seed=config.seed, mapper_config=config.mapper, sink=sink)


def backend_config(config: GomConfig) -> Any:
    """The back-end settings of a run: ``backend`` with an association that keeps tracks seen
    in ``input.min_views`` frames (1: objects seen once are mapped). The mapper's own settings
    reach the back-end through ``make_refinement``, not through these."""
    association = config.backend.association
    association = dataclasses.replace(association, min_frames=min(association.min_frames,
                                                                  config.input.min_views))
    return dataclasses.replace(config.backend, association=association)


def default_map_sequence(frames, odometry_poses, odometry_noise, prior, config: GomConfig, sink):
    """The back-end the config names (``graph.batch.map_sequence``, or
    ``graph.incremental.map_incremental`` with ``backend.incremental``) with the run's
    refinement on the configured executor."""
    from gom_graph.executor import executor_from_config
    from gom_graph.graph.batch import map_sequence
    from gom_graph.graph.incremental import map_incremental
    from gom_graph.mapping.modes import get_mode

    get_mode(config.mode)  # unknown modes fail before any work
    backend = backend_config(config)
    run = map_incremental if backend.incremental else map_sequence
    with executor_from_config(config.executor) as executor:
        refinement = make_refinement(prior, config, sink, executor)
        return run(frames, odometry_poses, odometry_noise, prior, backend, sink,
                   refinement=refinement)


# ----------------------------------------------------------------------------- evaluation
def match_ground_truth(objects: list[MappedObject], truth: list[GroundTruthObject],
                       max_distance: float, same_category: bool = True
                       ) -> dict[int, GroundTruthObject]:
    """Mapped object id -> ground-truth object: a one-to-one assignment minimising the box-centre
    distance (with ``same_category``, different categories cost an extra ``max_distance``:
    they never match); pairs farther apart than
    ``max_distance`` stay unmatched. Mapped ids are the back-end's track ids, not instance ids."""
    from scipy.optimize import linear_sum_assignment

    if not objects or not truth:
        return {}
    centres = np.array([o.pose.t_world_obj for o in objects])
    true_centres = np.array([gt.pose.t_world_obj for gt in truth])
    cost = np.linalg.norm(centres[:, None] - true_centres[None], axis=-1)
    if same_category:
        cost += max_distance * np.array([[o.category != gt.category for gt in truth] for o in objects])
    rows, cols = linear_sum_assignment(cost)
    return {objects[r].object_id: truth[c] for r, c in zip(rows, cols) if cost[r, c] <= max_distance}


def evaluate(result: MapResult, sequence: LoadedSequence, config: GomConfig
             ) -> tuple[dict[int, dict[str, float]], dict[str, float]]:
    """Per-object and whole-map metrics against the ground truth the sequence has."""
    from gom_graph import metrics

    ev = config.evaluation
    matches = match_ground_truth(result.objects, sequence.ground_truth, ev.max_match_distance,
                                 ev.match_category)
    per_object: dict[int, dict[str, float]] = {}
    for obj in result.objects:
        gt = matches.get(obj.object_id)
        if gt is None:
            continue
        row = {"ground_truth_id": float(gt.object_id),
               "iou_aabb": metrics.box_iou_aabb(obj.pose, gt.pose),
               "iou_oriented": metrics.box_iou_oriented(obj.pose, gt.pose)}
        if obj.mesh_world is not None and gt.mesh_world is not None:
            row["chamfer"] = metrics.chamfer_distance(obj.mesh_world, gt.mesh_world, ev.num_samples)
            row["fscore"] = metrics.fscore(obj.mesh_world, gt.mesh_world, ev.fscore_tau,
                                           ev.num_samples).fscore
        per_object[obj.object_id] = row
    return per_object, _map_metrics(per_object, result, sequence)


def _map_metrics(per_object: dict[int, dict[str, float]], result: MapResult,
                 sequence: LoadedSequence) -> dict[str, float]:
    from gom_graph import metrics

    summary: dict[str, float] = {}
    for key in ("chamfer", "fscore", "iou_aabb", "iou_oriented"):
        values = [row[key] for row in per_object.values() if key in row]
        if values:
            summary[f"mean_{key}"] = float(np.mean(values))
    truth = sequence.T_world_cam_true
    common = sorted(set(truth) & set(result.T_world_cam))
    if len(common) >= 3:
        estimate = np.array([result.T_world_cam[i] for i in common])
        reference = np.array([truth[i] for i in common])
        summary["ate_rmse"] = float(metrics.ate(estimate, reference).rmse)
    return summary


# ----------------------------------------------------------------------------- masks
def run_masks(frames: list[RGBDFrame], prior: Any, mapper_config: Any, config: Any) -> Any:
    """The mask stage of ``gom_graph.masks`` (its source and the category choice)."""
    from gom_graph.masks import run_mask_stage

    return run_mask_stage(frames, prior, mapper_config, config)


def filter_masks(frames: list[RGBDFrame], config: GomConfig) -> list[str]:
    """The input filters on the mask stage's masks: tiny masks and rarely seen objects."""
    dropped = [note for frame in frames for note in _drop_small_masks(frame, config.input.min_mask_pixels)]
    rare = {k for k, n in _views_per_object(frames).items() if n < config.input.min_views}
    _drop_objects(frames, rare)
    return dropped + [f"object {k}: its masks are in fewer than input.min_views = "
                      f"{config.input.min_views} keyframes; skipped" for k in sorted(rare)]


def apply_masks(frames: list[RGBDFrame], prior: Any, config: GomConfig, sequence: LoadedSequence,
                components: "Components", show_progress: bool) -> tuple[list[RGBDFrame], GomConfig]:
    """The keyframes with the mask stage's masks (filtered), and the run's config with the
    prompts the stage set (``masks.prompt``)."""
    with status(f"instance masks ({config.masks.source}) for {len(frames)} keyframes",
                show_progress):
        stage = components.make_masks(frames, prior, config.mapper, config.masks)
    frames = [dataclasses.replace(f, instance_mask=None if f.instance_mask is None
                                  else f.instance_mask.copy()) for f in stage.frames]
    found = len({i for f in frames for i in f.instance_labels})
    dropped = filter_masks(frames, config)
    kept = len({i for f in frames for i in f.instance_labels})
    sequence.masks = (f"the {stage.source} masks have {found} object(s)"
                      + (f", {found - kept} dropped by the input filters" if found > kept else ""))
    sequence.skipped += stage.notes + dropped
    config = dataclasses.replace(config, prior=dataclasses.replace(
        config.prior, prompts={**config.prior.prompts, **stage.prompts}))
    sequence.skipped += check_prompts(frames, prior, config)
    return frames, config


def empty_map_reason(summary: "RunSummary") -> str:
    """Why a run mapped no object, in one line."""
    return (f"no object was mapped from {summary.num_frames} frames: {summary.masks or 'no masks'}"
            "; -v lists what was dropped (--allow-empty accepts an empty map)")


# ----------------------------------------------------------------------------- outputs
def _object_mask(frame: RGBDFrame, obj: MappedObject, instance_id: int | None) -> np.ndarray:
    """The object's pixels: its matched instance id, else its projected box."""
    if instance_id is not None and frame.instance_mask is not None:
        return frame.instance_mask == instance_id
    from gom_graph.geometry import invert_T, transform_points

    mask = np.zeros((frame.intrinsics.height, frame.intrinsics.width), bool)
    if frame.T_world_cam is None:
        return mask
    corners = transform_points(invert_T(frame.T_world_cam), obj.pose.box_corners())
    if (corners[:, 2] <= 0.05).any():
        return mask
    uv = corners[:, :2] / corners[:, 2:] @ np.diag([frame.intrinsics.fx, frame.intrinsics.fy]) \
        + [frame.intrinsics.cx, frame.intrinsics.cy]
    u0, v0 = np.clip(uv.min(0).astype(int), 0, None)
    u1, v1 = uv.max(0).astype(int)
    mask[v0:max(v1, 0), u0:max(u1, 0)] = True
    return mask


def crop_views(frames: list[RGBDFrame], obj: MappedObject, n: int, pad: float = 0.15,
               instance_id: int | None = None) -> list[np.ndarray]:
    """Up to ``n`` colour crops around the object in the frames that observe it."""
    observed = set(obj.observed_frames)
    crops = []
    for frame in frames:
        if len(crops) >= n or (observed and frame.index not in observed):
            continue
        vs, us = np.nonzero(_object_mask(frame, obj, instance_id))
        if len(us) == 0:
            continue
        h, w = frame.colour.shape[:2]
        du, dv = pad * (us.max() - us.min() + 1), pad * (vs.max() - vs.min() + 1)
        u0, u1 = int(max(us.min() - du, 0)), int(min(us.max() + du + 1, w))
        v0, v1 = int(max(vs.min() - dv, 0)), int(min(vs.max() + dv + 1, h))
        crops.append(frame.colour[v0:v1, u0:u1].copy())
    return crops


def build_extras(result: MapResult, sequence: LoadedSequence, config: GomConfig,
                 metrics_per_object: dict, metrics_map: dict, recording: str | None
                 ) -> outputs.OutputExtras:
    truth = {gt.object_id: gt for gt in sequence.ground_truth}
    matched = {obj_id: truth.get(int(row["ground_truth_id"]))
               for obj_id, row in metrics_per_object.items() if "ground_truth_id" in row}
    gt_meshes = ({k: gt.mesh_world for k, gt in matched.items()
                  if gt is not None and gt.mesh_world is not None}
                 if config.output.ground_truth_meshes else {})
    views = {o.object_id: crop_views(sequence.frames, o, config.output.view_crops,
                                     instance_id=matched[o.object_id].object_id
                                     if matched.get(o.object_id) is not None else None)
             for o in result.objects} if config.output.view_crops > 0 else {}
    return outputs.OutputExtras(metrics_per_object, metrics_map, views, gt_meshes,
                                config_to_yaml(config), recording)


# ----------------------------------------------------------------------------- the run
@dataclass
class Components:
    """The stages of a run; swap any for a fake in tests."""

    load_sequence: Callable[..., LoadedSequence] = load_sequence
    estimate_odometry: Callable[[list[RGBDFrame], GomConfig], Odometry] = estimate_odometry
    load_prior: Callable[[GomConfig], Any] = load_prior
    map_sequence: Callable[..., MapResult] = default_map_sequence
    make_sink: Callable[[Path], Sink] | None = None
    """Sink factory given the recording path; None = RerunSink (or NullSink when off)."""
    make_masks: Callable[..., Any] = run_masks
    """(keyframes, prior, mapper config, MaskConfig) -> gom_graph.masks.MaskStageResult."""


def default_components() -> Components:
    """The real stages (tests replace this function to run the CLI on fakes)."""
    return Components()


@dataclass
class RunSummary:
    """What a run did, for the summary table."""

    output_dir: Path
    sequence: str
    num_frames: int
    result: MapResult
    object_metrics: dict[int, dict[str, float]]
    map_metrics: dict[str, float]
    skipped: list[str]
    seconds: float
    masks: str = ""
    """What the mask stage gave (LoadedSequence.masks)."""


def _make_sink(staging: Path, config: GomConfig, components: Components) -> tuple[Sink, str | None]:
    if not config.output.recording:
        return NullSink(), None
    path = staging / outputs.RECORDING
    if components.make_sink is not None:
        return components.make_sink(path), outputs.RECORDING
    from gom_graph.viz.rerun_sink import RerunSink

    return RerunSink(path), outputs.RECORDING


def _with_poses(frames: list[RGBDFrame], poses: list[np.ndarray]) -> list[RGBDFrame]:
    """Copies of the frames carrying the odometry poses (ground truth never leaks into mapping)."""
    return [dataclasses.replace(f, T_world_cam=T) for f, T in zip(frames, poses)]


def step_noise(odometry: Odometry, n_keyframes: int, config: GomConfig) -> Any:
    """The odometry step noise for the back-end: the list of per-step 6 x 6 covariances when
    the odometry has one per keyframe step, else its (6,) sigmas. A single keyframe has no
    odometry step (and no odometry factor): it gets the exact-source sigmas, which no factor
    uses."""
    covariances = odometry.step_covariances
    if covariances is not None and n_keyframes > 1 and len(covariances) == n_keyframes - 1:
        return [np.asarray(c, dtype=np.float64) for c in covariances]
    if odometry.noise is not None or n_keyframes > 1:
        return odometry.noise
    exact = config.odometry.step_noise
    return np.array([np.deg2rad(exact.exact_sigma_rot_deg)] * 3 + [exact.exact_sigma_trans] * 3)


def _map(sequence: LoadedSequence, config: GomConfig, sink: Sink, components: Components,
         show_progress: bool) -> MapResult:
    bars = progress_enabled(show_progress)  # bars with counts replace the spinners
    with status(f"odometry ({config.odometry.source}) over {len(sequence.frames)} frames",
                show_progress and not bars), odometry_progress(sequence.frames, bars) as counted:
        odometry = components.estimate_odometry(counted, config)
    with status(f"loading the shape prior '{config.prior.name}'", show_progress):
        prior = components.load_prior(config)
    keep = odometry.keyframes if odometry.keyframes is not None else range(len(sequence.frames))
    poses = [odometry.T_world_cam[k] for k in keep]
    frames = _with_poses([sequence.frames[k] for k in keep], poses)
    frames, config = apply_masks(frames, prior, config, sequence, components, show_progress)
    rounds = 1 if config.backend.incremental else config.backend.rounds
    with status(f"mapping {len(frames)} keyframes of {len(sequence.frames)} frames "
                f"(mode {config.mode})", show_progress and not bars), \
            mapping_progress(sink, rounds, bars) as counting_sink:
        result = components.map_sequence(frames, poses, step_noise(odometry, len(frames), config),
                                         prior, config, counting_sink)
    log_map(sink, frames, result)
    return result


def log_map(sink: Sink, frames: list[RGBDFrame], result: MapResult) -> None:
    """The map into the recording, the one place it is logged (the back-end logs only its
    scalars): the keyframes at their optimised poses, the objects, the trajectory."""
    for frame in frames:
        sink.log_frame(frame, result.T_world_cam.get(frame.index, frame.T_world_cam))
    for obj in result.objects:
        sink.log_object(obj)
    if result.T_world_cam:
        sink.log_trajectory(np.array([result.T_world_cam[i][:3, 3] for i in sorted(result.T_world_cam)]))


def map_into(staging: Path, sequence_path: Path, config: GomConfig,
             components: Components | None = None, show_progress: bool = True) -> RunSummary:
    """Map ``sequence_path`` and write every output into the (staging) folder ``staging``."""
    components = components or default_components()
    check_names(config)
    start = time.perf_counter()
    np.random.seed(config.seed)
    sequence = components.load_sequence(sequence_path, config, show_progress)
    sink, recording = _make_sink(staging, config, components)
    try:
        result = _map(sequence, config, sink, components, show_progress)
    finally:
        sink.close()
    with status("evaluating against ground truth", show_progress and bool(sequence.ground_truth)):
        per_object, per_map = (evaluate(result, sequence, config)
                               if config.evaluation.enabled else ({}, {}))
    with status("writing outputs", show_progress):
        extras = build_extras(result, sequence, config, per_object, per_map, recording)
        outputs.write_outputs(staging, result, extras)
    return RunSummary(staging, sequence.name, len(sequence.frames), result, per_object, per_map,
                      sequence.skipped, time.perf_counter() - start, sequence.masks)


def run_map(sequence_path: Path, output_dir: Path, config: GomConfig, overwrite: bool = False,
            components: Components | None = None, show_progress: bool = True) -> RunSummary:
    """Map a sequence into ``output_dir`` atomically (nothing is left behind on failure)."""
    final = Path(output_dir)
    with atomic_output_dir(final, overwrite) as staging:
        summary = map_into(staging, sequence_path, config, components, show_progress)
    summary.output_dir = final
    return summary


# ----------------------------------------------------------------------------- batch
def sequence_folders(folder: Path) -> list[Path] | None:
    """The sequences of a dataset folder written by ``gom-graph generate`` (its
    ``dataset.json``), or None when ``folder`` is a single sequence."""
    index = Path(folder) / "dataset.json"
    if not index.is_file():
        return None
    try:
        entries = json.loads(index.read_text())["sequences"]
        return [Path(folder) / entry["path"] for entry in entries]
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(f"{index} is not a dataset index ({err})") from None


@dataclass(frozen=True)
class BatchItem:
    """One sequence of a batch run."""

    sequence: Path
    output_dir: Path
    config: GomConfig
    overwrite: bool


def map_batch_item(item: BatchItem) -> dict[str, Any]:
    """Map one sequence of a batch (a task of ``Executor.map_sequences``): its own atomic
    output folder, its own seeds; per-object refinement stays in the task's process."""
    load_plugins()
    config = dataclasses.replace(item.config, executor=dataclasses.replace(
        item.config.executor, name="local"))
    summary = run_map(item.sequence, item.output_dir, config, item.overwrite, show_progress=False)
    return {"sequence": summary.sequence, "output_dir": str(summary.output_dir),
            "objects": len(summary.result.objects), "seconds": summary.seconds,
            **summary.map_metrics}


def run_batch(sequences: list[Path], output_root: Path, config: GomConfig,
              overwrite: bool = False) -> list[tuple[Path, Any]]:
    """Map every sequence into ``output_root/<sequence name>`` as tasks of the configured
    executor (Ray tasks with ``executor.name = ray``). A failed sequence is reported with its
    error; the others' outputs are still written. Returns (sequence, TaskResult) pairs."""
    from gom_graph.executor import executor_from_config

    check_names(config)
    items = [BatchItem(s, Path(output_root) / s.name, config, overwrite) for s in sequences]
    with executor_from_config(config.executor) as executor:
        results = executor.map_sequences(map_batch_item, items)
    return list(zip(sequences, results))


__all__ = ["BatchItem", "Components", "GomGraphError", "LoadedSequence", "Odometry", "RunSummary",
           "default_components", "filter_frames", "load_plugins", "load_sequence", "map_batch_item",
           "map_into", "run_batch", "run_map", "sequence_folders", "sequence_from_dataset"]

"""A mapping run as its list of stages:

``load -> filter -> odometry -> prior -> masks -> floor -> map -> evaluate -> write``

Each stage is a small module of ``gom_graph.stages``; ``Components`` bundles the swappable ones
so that tests (and other front ends) can replace any stage with a fake. Nothing here knows which
algorithm runs: loaders, pose sources, mask sources and priors come from ``gom_graph.registry``
by name.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.io import outputs
from gom_graph.io.atomic import atomic_output_dir
from gom_graph.results import MapResult
from gom_graph.stages.checks import check_names
from gom_graph.stages.evaluation import evaluate
from gom_graph.stages.floor import apply_floor
from gom_graph.stages.load import LoadedSequence, load_sequence
from gom_graph.stages.mapping import default_map_sequence, log_map
from gom_graph.stages.masks import apply_masks, run_masks
from gom_graph.stages.odometry import Odometry, estimate_odometry, step_noise, with_poses
from gom_graph.stages.outputs import build_extras, make_sink
from gom_graph.stages.prior import load_prior
from gom_graph.stages.progress import status
from gom_graph.threads import open3d_threads
from gom_graph.types import RGBDFrame
from gom_graph.viz.progress import mapping_progress, odometry_progress, progress_enabled
from gom_graph.viz.sink import Sink


@dataclass
class Components:
    """The stages of a run; swap any for a fake in tests."""

    load_sequence: Callable[..., LoadedSequence] = load_sequence
    """(path, config, show_progress) -> the loaded, filtered sequence (load + filter)."""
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


def empty_map_reason(summary: RunSummary) -> str:
    """Why a run mapped no object, in one line."""
    return (f"no object was mapped from {summary.num_frames} frames: {summary.masks or 'no masks'}"
            "; -v lists what was dropped (--allow-empty accepts an empty map)")


def _odometry(sequence: LoadedSequence, config: GomConfig, components: Components,
              show_progress: bool) -> Odometry:
    bars = progress_enabled(show_progress)  # bars with counts replace the spinners
    with status(f"odometry ({config.odometry.source}) over {len(sequence.frames)} frames",
                show_progress and not bars), odometry_progress(sequence.frames, bars) as counted:
        return components.estimate_odometry(counted, config)


def _prior(config: GomConfig, components: Components, show_progress: bool) -> Any:
    with status(f"loading the shape prior '{config.prior.name}'", show_progress):
        return components.load_prior(config)


def _keyframes(sequence: LoadedSequence, odometry: Odometry
               ) -> tuple[list[RGBDFrame], list[np.ndarray]]:
    """The keyframes carrying their odometry poses (ground truth never leaks into mapping)."""
    keep = odometry.keyframes if odometry.keyframes is not None else range(len(sequence.frames))
    poses = [odometry.T_world_cam[k] for k in keep]
    return with_poses([sequence.frames[k] for k in keep], poses), poses


def _map_keyframes(frames: list[RGBDFrame], poses: list[np.ndarray], odometry: Odometry,
                   prior: Any, config: GomConfig, sink: Sink, components: Components,
                   n_frames: int, show_progress: bool) -> MapResult:
    bars = progress_enabled(show_progress)
    rounds = 1 if config.backend.incremental else config.backend.rounds
    with status(f"mapping {len(frames)} keyframes of {n_frames} frames (mode {config.mode})",
                show_progress and not bars), \
            mapping_progress(sink, rounds, bars) as counting_sink:
        result = components.map_sequence(frames, poses, step_noise(odometry, len(frames), config),
                                         prior, config, counting_sink)
    log_map(sink, frames, result)
    return result


def _map(sequence: LoadedSequence, config: GomConfig, sink: Sink, components: Components,
         show_progress: bool) -> MapResult:
    """odometry -> prior -> masks -> floor -> map."""
    odometry = _odometry(sequence, config, components, show_progress)
    prior = _prior(config, components, show_progress)
    frames, poses = _keyframes(sequence, odometry)
    frames, config = apply_masks(frames, prior, config, sequence, components.make_masks,
                                 show_progress)
    config = apply_floor(frames, config)  # after the masks: the category fits do better without
    return _map_keyframes(frames, poses, odometry, prior, config, sink, components,
                          len(sequence.frames), show_progress)


def map_into(staging: Path, sequence_path: Path, config: GomConfig,
             components: Components | None = None, show_progress: bool = True) -> RunSummary:
    """Map ``sequence_path`` and write every output into the (staging) folder ``staging``:
    load + filter, odometry, prior, masks, map, evaluate, write."""
    components = components or default_components()
    check_names(config)
    start = time.perf_counter()
    np.random.seed(config.seed)
    with open3d_threads(config.executor.open3d_threads):  # bit-reproducible runs
        sequence = components.load_sequence(sequence_path, config, show_progress)
        sink, recording = make_sink(staging, config, components.make_sink)
        try:
            result = _map(sequence, config, sink, components, show_progress)
        finally:
            sink.close()
        with status("evaluating against ground truth",
                    show_progress and bool(sequence.ground_truth)):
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

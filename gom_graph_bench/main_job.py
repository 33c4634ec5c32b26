"""The main job (``gom-graph map`` with its defaults) on generated scenes, once per pose source
and once with ground-truth cameras: what the objects lose to estimated cameras.

``run_main_job`` maps every scene of a ``gom-graph generate`` folder through
``pipeline.run_map``, the CLI's own path, with the config's defaults, the dataset's masks and
labels, and only the pose source changed (recording and view crops off: they do not change the
map). Per scene and source it reports the odometry's ATE and the graph's (``map.json``
``ate_odometry_rmse`` and ``ate_rmse``), and the mean world-AABB IoU and CD of the objects.

The IoU is averaged over the ground-truth objects that any run of the scene matched (the
ground-truth-camera run or a pose source's), 0 for a run that missed one, so the estimated and
the ground-truth cameras are scored on the same objects. The CD is the mean over the objects
the run matched.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from gom_graph.config import load_config
from gom_graph.errors import InputError
from gom_graph.pipeline import RunSummary, run_map
from gom_graph.stages.batch import sequence_folders

REFERENCE = "ground-truth"
"""The pose source of the reference run."""


@dataclass(frozen=True)
class MainJobConfig:
    """What ``run_main_job`` maps."""

    data: Path
    """A ``gom-graph generate`` folder (its dataset.json), or one sequence folder."""
    sources: tuple[str, ...] = ("kiss-icp", "open3d-rgbd")
    """Pose sources compared with the ground-truth cameras."""
    scenes: int = 4
    """The first this many sequences of ``data``."""
    overrides: tuple[str, ...] = ()
    """Further ``section.key=value`` settings for every run."""


def scene_paths(data: Path, n: int) -> list[Path]:
    paths = (sequence_folders(data) or [Path(data)])[:n]
    missing = [p for p in paths if not p.is_dir()]
    if missing:
        raise InputError(f"no sequence folder at {missing[0]}")
    return paths


def map_with(path: Path, source: str, out: Path, overrides: tuple[str, ...]) -> RunSummary:
    """``gom-graph map path --set odometry.source=source`` with recording and view crops off."""
    config = load_config(overrides=["output.recording=false", "output.view_crops=0",
                                    f"odometry.source={source}", *overrides])
    return run_map(path, out, config, overwrite=True, show_progress=False)


def matched_iou(summary: RunSummary) -> dict[int, float]:
    """Ground-truth id -> world-AABB IoU of the mapped object matched to it."""
    return {int(m["ground_truth_id"]): float(m["iou_aabb"]) for m in summary.object_metrics.values()}


def mean_ious(runs: dict[str, RunSummary]) -> tuple[dict[str, float], int]:
    """Run name -> mean IoU over the ground-truth objects any of ``runs`` matched (0 where a
    run missed one), and how many objects that is."""
    ious = {name: matched_iou(run) for name, run in runs.items()}
    truth = sorted(set().union(*ious.values()))
    if not truth:
        return {name: float("nan") for name in runs}, 0
    return {name: float(np.mean([iou.get(k, 0.0) for k in truth])) for name, iou in ious.items()}, len(truth)


def undone_share(run: RunSummary) -> float:
    """Share of the run's latent refinements (objects x rounds) that raised the graph's
    objective and were undone (``BatchProblem.keep_better``; map.json ``stats``)."""
    stats = run.result.stats
    done = stats.get("n_objects", 0.0) * stats.get("rounds", 0.0)
    return stats.get("refinements_undone", float("nan")) / done if done else float("nan")


def scene_rows(path: Path, runs: dict[str, RunSummary]) -> list[dict]:
    """One row per pose source of one scene, scored against the scene's reference run."""
    iou, n_truth = mean_ious(runs)
    reference = runs[REFERENCE].map_metrics
    rows = []
    for name, run in runs.items():
        if name == REFERENCE:
            continue
        m = run.map_metrics
        rows.append({"sequence": path.name, "source": name, "objects": n_truth,
                     "ate_odometry": m.get("ate_odometry_rmse", float("nan")),
                     "ate_graph": m.get("ate_rmse", float("nan")),
                     "iou": iou[name], "iou_gt_cameras": iou[REFERENCE],
                     "cd": m.get("mean_chamfer", float("nan")),
                     "cd_gt_cameras": reference.get("mean_chamfer", float("nan")),
                     "undone": undone_share(run), "undone_gt_cameras": undone_share(runs[REFERENCE]),
                     "seconds": run.seconds})
        rows[-1]["ate_ratio"] = rows[-1]["ate_graph"] / rows[-1]["ate_odometry"]
        rows[-1]["iou_gap"] = rows[-1]["iou_gt_cameras"] - rows[-1]["iou"]
    return rows


def run_main_job(config: MainJobConfig, progress: Callable[[str], None] = lambda _: None
                 ) -> list[dict]:
    """Rows of ``scene_rows`` for every scene and pose source of ``config``."""
    if REFERENCE in config.sources:
        raise InputError(f"'{REFERENCE}' is the reference run; name only the sources to compare")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in scene_paths(config.data, config.scenes):
            runs = {}
            for source in (REFERENCE, *config.sources):
                runs[source] = map_with(path, source, Path(tmp) / f"{path.name}-{source}",
                                        config.overrides)
                progress(f"{path.name} {source}: {len(runs[source].result.objects)} objects, "
                         f"{runs[source].seconds:.0f} s")
            rows += scene_rows(path, runs)
    return rows


def summarise_main_job(rows: list[dict]) -> list[dict]:
    """Per source: the means of the rows' measures and the worst ATE ratio and IoU gap."""
    out = []
    for source in dict.fromkeys(r["source"] for r in rows):
        mine = [r for r in rows if r["source"] == source]
        mean = {k: float(np.mean([r[k] for r in mine])) for k in
                ("ate_odometry", "ate_graph", "iou", "iou_gt_cameras", "iou_gap", "cd",
                 "cd_gt_cameras", "undone", "undone_gt_cameras")}
        out.append({"source": source, "sequences": len(mine), **mean,
                    "ate_ratio": mean["ate_graph"] / mean["ate_odometry"],
                    "worst_ate_ratio": max(r["ate_ratio"] for r in mine),
                    "worst_iou_gap": max(r["iou_gap"] for r in mine)})
    return out

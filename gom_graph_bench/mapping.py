"""The per-object mapping benchmark: tables shaped like GOM's Tables 1 and 2 and its ablation.

Every object instance of the synthetic test scenes is mapped from 1, 3 and 10 views (its
visible frames of a one-sided walk, evenly spaced), in every mode, with known cameras; poses
and meshes are scored in world coordinates against the ground truth:

- IoU: 3D IoU of the world axis-aligned boxes (as the paper) and of the oriented boxes;
- CD: Chamfer distance in metres (mean of the two directed mean nearest-neighbour distances);
- F: F-score at 5 cm and at 2 cm (2 cm sees holes and thin parts);
- colour: mean absolute RGB error (0..1) of renders at up to ``colour_views`` held-out views
  (frames that see the object but were not used to fit it), on the object's mask.

Rows carry the paper's names (``PAPER_NAMES``): GOM (joint), DSP-like (no-prior, a learned
latent space without the diffusion prior), Shap-E+ICP-like (prior-icp) and vMAP-like (scratch,
no learned shape space).

"Recon" rows start from, and keep, the ground-truth pose: they isolate shape quality.
"""

from __future__ import annotations

import csv
import io
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from gom_graph import metrics
from gom_graph.data.procedural import CATEGORIES
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.errors import GomGraphError
from gom_graph.io.atomic import atomic_write_text
from gom_graph.mapping.object_mapper import ColourError, MapperConfig, ObjectMapper
from gom_graph.mapping.observations import ObjectObservation
from gom_graph.results import MappedObject
from gom_graph.prior.base import ShapePrior
from gom_graph.shape.frames import true_pose_in_frame
from gom_graph.types import GroundTruthObject, ObjectPose

log = logging.getLogger(__name__)


@dataclass
class MappingBenchConfig:
    """What the mapping benchmark runs."""

    views: tuple[int, ...] = (1, 3, 10)
    """Numbers of views per object (Table 1 columns)."""
    modes: tuple[str, ...] = ("joint", "no-prior", "prior-icp", "scratch")
    """Modes compared at every number of views."""
    ablation_modes: tuple[str, ...] = ("joint", "optimize-then-diffuse", "diffuse-then-optimize",
                                       "direct-diffuse", "no-prior")
    """Modes of the ablation table (run at ``ablation_views``)."""
    ablation_views: int = 3
    """Number of views of the ablation and prompt tables."""
    prompt_variants: tuple[str, ...] = ("precise", "an object", "wrong")
    """Prompt variants for the joint mode at ``ablation_views``: the category noun, the
    unconditional prompt, and a wrong category."""
    recon: bool = True
    """Also run joint and no-prior from the ground-truth pose, pose fixed (Table 2 "Recon")."""
    min_mask_pixels: int = 150
    """A frame counts as a view of an object when its mask has at least this many pixels."""
    max_objects: int | None = None
    """Cap on object instances (None = all in the sequences)."""
    skip_objects: int = 0
    """Skip the first object instances (to split one benchmark over several processes)."""
    chamfer_samples: int = 5000
    """Surface samples per mesh for CD and F-score."""
    colour_views: int = 3
    """Held-out views (evenly spaced over the frames not used for fitting) of the colour
    error; 0 skips it."""
    warm_up_iterations: int = 2
    """Before the first timed trial, map the first object once per mode for this many
    iterations, untimed and unscored, so that the process's one-time costs (open3d's and
    torch's compiler stack's imports, which the first ICP and the first optimiser pull in;
    first kernel calls) fall outside every trial's ``seconds``. A mapping run pays them once,
    not per object. 0: no warm-up (the first object's trials carry them)."""
    mapper: MapperConfig = field(default_factory=MapperConfig)
    """The mapper's settings (iterations, rays, ...)."""


@dataclass(kw_only=True)
class Scores:
    """World-frame scores of one mapped object: NaN until scored, ``error`` when mapping failed."""

    iou_aabb: float = float("nan")
    iou_oriented: float = float("nan")
    cd: float = float("nan")
    """Chamfer distance, metres."""
    fscore: float = float("nan")
    """F-score at 5 cm."""
    fscore_2cm: float = float("nan")
    """F-score at 2 cm."""
    colour_error: float = float("nan")
    """Mean absolute RGB error (0..1) of renders at held-out views, on the object's mask."""
    yaw_error: float = float("nan")
    """Heading error about the world z axis, degrees (0..180, no symmetry taken into account)."""
    seconds: float = float("nan")
    """Wall time of the mapping call."""
    error: str = ""


@dataclass
class Trial(Scores):
    """One object mapped once."""

    sequence: str
    object_id: int
    category: str
    views: int
    mode: str
    prompt_kind: str
    prompt: str
    pose_source: str


PAPER_NAMES: dict[str, str] = {
    "joint": "GOM (joint)",
    "no-prior": "DSP-like (no-prior)",
    "prior-icp": "Shap-E+ICP-like (prior-icp)",
    "scratch": "vMAP-like (scratch)",
}
"""Row names of the printed tables, as the paper names its methods."""


def paper_name(mode: str) -> str:
    return PAPER_NAMES.get(mode, mode)


def train_half_extents(n_per_category: int = 120) -> dict[str, tuple[float, float, float]]:
    """Mean metric half-extents of each category's train-split shapes (the shapes the prior
    was trained on): the "typical size" the ICP initialisation completes unseen depth with."""
    from gom_graph.prior.sizes import procedural_category_sizes

    sizes = procedural_category_sizes(n_per_category)
    return {c: sizes[c].mean_m for c in CATEGORIES}


def benchmark_mapper_config(iterations: int) -> MapperConfig:
    """The mapper settings of the benchmark: defaults, plus what a SLAM system knows about a
    scene of upright objects: the floor plane (z = 0 in the synthetic scenes) and the
    categories' typical sizes from the training split."""
    config = MapperConfig(iterations=iterations)
    icp = replace(config.icp, floor_z=0.0, category_half_extents=train_half_extents())
    return replace(config, icp=icp)


def wrong_category(category: str) -> str:
    """A fixed, different category (the next one in CATEGORIES)."""
    i = CATEGORIES.index(category) if category in CATEGORIES else -1
    return CATEGORIES[(i + 3) % len(CATEGORIES)]


def prompt_for(category: str, kind: str) -> str:
    noun = {"precise": category, "wrong": wrong_category(category)}.get(kind)
    return f"a {noun}" if noun else kind


def visible_frames(sequence: SyntheticSequence, object_id: int, min_pixels: int) -> list[int]:
    """Indices of the frames whose mask of the object has at least ``min_pixels`` pixels."""
    return [i for i in range(len(sequence))
            if int((sequence[i].instance_mask == object_id).sum()) >= min_pixels]


def spread_views(visible: list[int], n_views: int) -> list[int]:
    """``n_views`` of the ``visible`` frames, evenly spaced (empty when fewer are visible)."""
    if len(visible) < n_views:
        return []
    picks = np.linspace(0, len(visible) - 1, n_views).round().astype(int)
    return [visible[p] for p in picks]


def select_views(sequence: SyntheticSequence, object_id: int, n_views: int,
                 min_pixels: int) -> list[int]:
    """Indices of ``n_views`` frames seeing the object, evenly spaced over the frames that see
    it (empty when fewer frames see it)."""
    return spread_views(visible_frames(sequence, object_id, min_pixels), n_views)


def score(mapped: MappedObject, ref_box: ObjectPose, ref_geometry, samples: int = 5000,
          tau: float = 0.05) -> dict[str, float]:
    """World-frame scores of a mapped object against a reference box and a reference mesh or
    point set: box IoUs, and (when the object has a mesh) Chamfer distance and F-score at tau."""
    box = mapped.world_box()
    out = {"iou_aabb": metrics.box_iou_aabb(box, ref_box),
           "iou_oriented": metrics.box_iou_oriented(box, ref_box),
           "yaw_error": metrics.yaw_error_deg(mapped.pose.R_world_obj, ref_box.R_world_obj)}
    if mapped.mesh_world is not None:
        out["cd"] = metrics.chamfer_distance(mapped.mesh_world, ref_geometry, samples)
        out["fscore"] = metrics.fscore(mapped.mesh_world, ref_geometry, tau, samples).fscore
        out["fscore_2cm"] = metrics.fscore(mapped.mesh_world, ref_geometry, 0.02, samples).fscore
    return out


def held_out_views(visible: list[int], used: list[int], n_views: int) -> list[int]:
    """Up to ``n_views`` of the ``visible`` frames not in ``used``, evenly spaced."""
    rest = [i for i in visible if i not in set(used)]
    return spread_views(rest, min(n_views, len(rest))) if rest and n_views > 0 else []


def held_out_colour_errors(mapper: ObjectMapper, mapped: MappedObject,
                           sequence: SyntheticSequence, object_id: int,
                           frames: list[int]) -> ColourError | None:
    """Colour error of ``mapped`` at the held-out ``frames``, split by the rays the map covers
    (``ObjectMapper.colour_errors``; None without any frame)."""
    if not frames:
        return None
    return mapper.colour_errors(mapped, [ObjectObservation.from_instance(sequence[i], object_id)
                                         for i in frames])


def held_out_colour_error(mapper: ObjectMapper, mapped: MappedObject, sequence: SyntheticSequence,
                          object_id: int, frames: list[int]) -> float:
    """Colour error of ``mapped`` at the held-out ``frames`` (NaN without any)."""
    split = held_out_colour_errors(mapper, mapped, sequence, object_id, frames)
    return float("nan") if split is None else split.mean


def _trial_specs(config: MappingBenchConfig) -> list[tuple[int, str, str, str]]:
    """(views, mode, prompt kind, pose source) of every trial of one object."""
    specs = [(v, m, "precise", "estimated") for v in config.views for m in config.modes]
    specs += [(config.ablation_views, m, "precise", "estimated") for m in config.ablation_modes]
    specs += [(config.ablation_views, "joint", k, "estimated") for k in config.prompt_variants]
    if config.recon:
        specs += [(config.ablation_views, m, "precise", "ground-truth") for m in ("joint", "no-prior")]
    return list(dict.fromkeys(specs))


def run_object(mapper: ObjectMapper, sequence: SyntheticSequence, gt: GroundTruthObject,
               config: MappingBenchConfig) -> list[Trial]:
    trials = []
    visible = visible_frames(sequence, gt.object_id, config.min_mask_pixels)  # read once
    for n_views, mode, kind, pose_source in _trial_specs(config):
        frames = spread_views(visible, n_views)
        prompt = prompt_for(gt.category, kind)
        trial = Trial(sequence.root.name, gt.object_id, gt.category, n_views, mode, kind, prompt,
                      pose_source)
        trials.append(trial)
        if not frames:
            trial.error = f"fewer than {n_views} views"
            continue
        observations = [ObjectObservation.from_instance(sequence[i], gt.object_id) for i in frames]
        start = time.perf_counter()
        try:
            if pose_source == "ground-truth":
                mapped = mapper.map_object(observations, prompt, mode=mode, object_id=gt.object_id,
                                           category=gt.category,
                                           init_pose=true_pose_in_frame(
                                               gt.pose, mapper.shape.canonical_frame),
                                           optimise_pose=False)
            else:
                mapped = mapper.map_object(observations, prompt, mode=mode, object_id=gt.object_id,
                                           category=gt.category)
        except GomGraphError as err:
            trial.error = str(err)
            log.warning("%s object %d (%s, %d views): %s", trial.sequence, gt.object_id, mode,
                        n_views, err)
            continue
        trial.seconds = time.perf_counter() - start
        for key, value in score(mapped, gt.pose, gt.mesh_world, config.chamfer_samples).items():
            setattr(trial, key, value)
        trial.colour_error = held_out_colour_error(
            mapper, mapped, sequence, gt.object_id,
            held_out_views(visible, frames, config.colour_views))
    return trials


def warm_up(prior: ShapePrior, config: MappingBenchConfig, sequence: SyntheticSequence,
            gt: GroundTruthObject) -> float:
    """Map ``gt`` from one view for ``config.warm_up_iterations`` iterations in each mode of
    ``config``'s trials, results discarded; returns the seconds it took. Every call of the
    mapper seeds its own generators, so this leaves the trials' results as they were."""
    modes = list(dict.fromkeys(mode for _, mode, _, _ in _trial_specs(config)))
    if not config.warm_up_iterations or not modes:
        return 0.0
    frames = spread_views(visible_frames(sequence, gt.object_id, config.min_mask_pixels), 1)
    if not frames:
        return 0.0
    mapper = ObjectMapper(prior, replace(config.mapper, iterations=config.warm_up_iterations))
    observations = [ObjectObservation.from_instance(sequence[frames[0]], gt.object_id)]
    start = time.perf_counter()
    for mode in modes:
        try:
            mapper.map_object(observations, gt.category, mode=mode, object_id=gt.object_id,
                              category=gt.category)
        except GomGraphError as err:
            log.warning("warm-up (%s): %s", mode, err)
    return time.perf_counter() - start


def run(sequences: Iterable[Path], prior: ShapePrior, config: MappingBenchConfig,
        progress: Callable[[str], None] = lambda s: None,
        on_object: Callable[[list[Trial]], object] = lambda trials: None) -> list[Trial]:
    """Map every ground-truth object of ``sequences`` with every trial of ``config``;
    ``on_object`` gets the trials so far after each object."""
    mapper = ObjectMapper(prior, config.mapper)
    trials: list[Trial] = []
    n_objects, warmed = 0, False
    for path in sequences:
        sequence = SyntheticSequence(path)
        for gt in sequence.ground_truth():
            if config.max_objects is not None and n_objects >= config.max_objects:
                return trials
            n_objects += 1
            if n_objects <= config.skip_objects:
                continue
            if not warmed:
                warmed = True
                if seconds := warm_up(prior, config, sequence, gt):
                    progress(f"warm-up, untimed: {seconds:.1f} s")
            progress(f"{sequence.root.name} object {gt.object_id} ({gt.category})")
            trials += run_object(mapper, sequence, gt, config)
            on_object(trials)
    return trials


# ----------------------------------------------------------------------------- tables
def _mean(trials: list[Trial], key: str) -> float:
    values = [getattr(t, key) for t in trials if not t.error]
    values = [v for v in values if np.isfinite(v)]
    return float(np.mean(values)) if values else float("nan")


def _select(trials: list[Trial], **where) -> list[Trial]:
    return [t for t in trials if all(getattr(t, k) == v for k, v in where.items())]


def _modes_run(trials: list[Trial], config: MappingBenchConfig) -> list[str]:
    """The Table 1 modes that have trials (a merged run may cover some modes only)."""
    return [m for m in config.modes if _select(trials, mode=m, pose_source="estimated")]


def _fmt(value: float, digits: int = 3) -> str:
    return "-" if not np.isfinite(value) else f"{value:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def table_views(trials: list[Trial], config: MappingBenchConfig) -> str:
    """Table 1: IoU (world AABB) and CD (cm) by number of views, per mode."""
    header = ["mode"] + [f"IoU {v}v" for v in config.views] + [f"CD {v}v (cm)" for v in config.views]
    rows = []
    for mode in _modes_run(trials, config):
        sel = [_select(trials, mode=mode, views=v, prompt_kind="precise", pose_source="estimated")
               for v in config.views]
        rows.append([paper_name(mode)] + [_fmt(_mean(s, "iou_aabb")) for s in sel]
                    + [_fmt(100 * _mean(s, "cd"), 2) for s in sel])
    return _table(header, rows)


def table_detail(trials: list[Trial], config: MappingBenchConfig) -> str:
    """F-score at 2 cm and held-out colour error by number of views, per mode, and how CD
    falls from ``ablation_views`` to the most views."""
    header = (["mode"] + [f"F@2cm {v}v" for v in config.views]
              + [f"colour err {v}v" for v in config.views])
    ratio = len(config.views) > 1 and config.ablation_views in config.views
    if ratio:
        header.append(f"CD {max(config.views)}v / {config.ablation_views}v")
    rows = []
    for mode in _modes_run(trials, config):
        sel = {v: _select(trials, mode=mode, views=v, prompt_kind="precise",
                          pose_source="estimated") for v in config.views}
        row = ([paper_name(mode)] + [_fmt(_mean(sel[v], "fscore_2cm")) for v in config.views]
               + [_fmt(_mean(sel[v], "colour_error")) for v in config.views])
        if ratio:
            row.append(_fmt(_mean(sel[max(config.views)], "cd")
                            / _mean(sel[config.ablation_views], "cd"), 2))
        rows.append(row)
    return _table(header, rows)


def table_categories(trials: list[Trial], config: MappingBenchConfig, views: int) -> str:
    """Table 2: CD (cm) per category at ``views`` views, Mapping (estimated pose) and, where
    those trials ran, Recon (ground-truth pose), on the objects every row has; the last line
    counts the categories where joint's mean CD is below no-prior's (Mapping)."""
    cats = sorted({t.category for t in trials})
    header = ["method", "setting"] + cats + ["mean"]
    rows = []
    settings = [(m, s, name) for s, name in (("estimated", "Mapping"), ("ground-truth", "Recon"))
                for m in ("joint", "no-prior")]
    selections = on_common_objects([
        _select(trials, mode=m, pose_source=s, prompt_kind="precise", views=views)
        for m, s, _ in settings])
    means = {}
    for (mode, pose, setting), sel in zip(settings, selections):
        if sel:
            means[mode, pose] = [100 * _mean(_select(sel, category=c), "cd") for c in cats]
            rows.append([paper_name(mode), setting] + [_fmt(v, 2) for v in means[mode, pose]]
                        + [_fmt(100 * _mean(sel, "cd"), 2)])
    table = _table(header, rows)
    if ("joint", "estimated") in means and ("no-prior", "estimated") in means:
        wins = sum(a < b for a, b in zip(means["joint", "estimated"], means["no-prior", "estimated"]))
        table += f"\n\njoint has the lower mean CD (Mapping) in {wins} of {len(cats)} categories."
    return table


def table_pose(trials: list[Trial], config: MappingBenchConfig, within: float = 15.0) -> str:
    """Heading of the estimated poses: share of objects with yaw error within ``within``
    degrees (no symmetry taken into account) and median yaw error, per mode and views."""
    header = (["mode"] + [f"yaw <= {within:.0f} deg, {v}v" for v in config.views]
              + [f"median yaw err {v}v (deg)" for v in config.views])
    rows = []
    for mode in _modes_run(trials, config):
        errs = [np.array([t.yaw_error for t in _select(trials, mode=mode, views=v,
                                                       prompt_kind="precise",
                                                       pose_source="estimated")
                          if not t.error and np.isfinite(t.yaw_error)]) for v in config.views]
        rows.append([paper_name(mode)]
                    + [f"{np.mean(e <= within):.0%}" if e.size else "-" for e in errs]
                    + [_fmt(float(np.median(e)), 1) if e.size else "-" for e in errs])
    return _table(header, rows)


def _object(t: Trial) -> tuple[str, int]:
    return (t.sequence, t.object_id)


def on_common_objects(selections: list[list[Trial]]) -> list[list[Trial]]:
    """The selections restricted to the objects present in every non-empty one, so that the
    rows of a table compare the same objects."""
    sets = [{_object(t) for t in sel} for sel in selections if sel]
    common = set.intersection(*sets) if sets else set()
    return [[t for t in sel if _object(t) in common] for sel in selections]


def unique_trials(trials: list[Trial]) -> list[Trial]:
    """Trials without repeats of the same (object, views, mode, prompt, pose source), e.g. from
    merged runs (the mapper is deterministic, so repeats are identical)."""
    keyed = {(_object(t), t.views, t.mode, t.prompt_kind, t.pose_source): t for t in trials}
    return list(keyed.values())


def table_ablation(trials: list[Trial], config: MappingBenchConfig) -> str:
    """Ablation: modes and prompt variants at ``ablation_views`` views, on the objects every
    variant ran on."""
    header = ["variant", "IoU", "oriented IoU", "CD (cm)", "F@5cm", "s / object", "failures"]
    rows = []
    variants = [(m, "precise") for m in config.ablation_modes]
    variants += [("joint", k) for k in config.prompt_variants if k != "precise"]
    selections = on_common_objects([
        _select(trials, mode=mode, prompt_kind=kind, views=config.ablation_views,
                pose_source="estimated") for mode, kind in variants])
    for (mode, kind), sel in zip(variants, selections):
        if not sel:
            continue
        name = paper_name(mode) if kind == "precise" else f"{paper_name(mode)}, prompt '{kind}'"
        rows.append([name, _fmt(_mean(sel, "iou_aabb")), _fmt(_mean(sel, "iou_oriented")),
                     _fmt(100 * _mean(sel, "cd"), 2), _fmt(_mean(sel, "fscore")),
                     _fmt(_mean(sel, "seconds"), 1), str(sum(bool(t.error) for t in sel))])
    return _table(header, rows)


def table_time(trials: list[Trial], config: MappingBenchConfig) -> str:
    header = ["mode"] + [f"s / object, {v} views" for v in config.views]
    rows = [[paper_name(m)] + [_fmt(_mean(_select(trials, mode=m, views=v, prompt_kind="precise",
                                      pose_source="estimated"), "seconds"), 1)
                   for v in config.views] for m in _modes_run(trials, config)]
    return _table(header, rows)


def table_paired(trials: list[Trial], config: MappingBenchConfig, mode: str = "joint",
                 baseline: str = "no-prior") -> str:
    """Per-object comparison of ``mode`` with ``baseline`` (same object, views and pose
    source): the share of objects whose CD ``mode`` lowers, and the median CDs. Means hide
    whether a few failures or many small changes make a difference."""
    header = ["views", "pose", "objects", f"{mode} lower CD", f"median CD {mode} (cm)",
              f"median CD {baseline} (cm)", "median CD ratio"]
    rows = []
    settings = [(v, "estimated") for v in config.views]
    if config.recon:
        settings.append((config.ablation_views, "ground-truth"))
    for views, pose in settings:
        pick = lambda m: {_object(t): t.cd for t in _select(  # noqa: E731
            trials, mode=m, views=views, prompt_kind="precise", pose_source=pose)
            if not t.error and np.isfinite(t.cd)}
        ours, theirs = pick(mode), pick(baseline)
        common = sorted(set(ours) & set(theirs))
        if not common:
            continue
        a = np.array([ours[k] for k in common])
        b = np.array([theirs[k] for k in common])
        rows.append([str(views), pose, str(len(common)), f"{np.mean(a < b):.0%}",
                     _fmt(100 * np.median(a), 2), _fmt(100 * np.median(b), 2),
                     _fmt(float(np.median(a / b)), 3)])
    return _table(header, rows)


def read_trials(path: Path) -> list[Trial]:
    """Trials back from a ``trials.csv`` written by ``write_results``."""
    types = {f.name: f.type for f in Trial.__dataclass_fields__.values()}
    casts = {"int": int, "float": float, "str": str}
    with open(path, newline="") as f:
        return [Trial(**{k: casts[str(types[k])](v) for k, v in row.items()})
                for row in csv.DictReader(f)]


def csv_text(header: list[str], rows: Iterable[list]) -> str:
    """CSV text of a header and rows (to write with ``atomic_write_text``)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


def write_results(trials: list[Trial], config: MappingBenchConfig, out_dir: Path,
                  command: str) -> str:
    """Write trials.csv, cd_by_views.csv (the input of ``gom-graph report --bench``) and
    tables.md into ``out_dir``, each file atomically; return the Markdown."""
    trials = unique_trials(trials)
    out_dir.mkdir(parents=True, exist_ok=True)
    fields = list(asdict(trials[0]).keys())
    atomic_write_text(out_dir / "trials.csv",
                      csv_text(fields, (list(asdict(t).values()) for t in trials)))
    atomic_write_text(out_dir / "cd_by_views.csv", csv_text(
        ["method", "n_views", "chamfer"],
        ([t.mode, t.views, t.cd] for t in trials
         if t.mode in config.modes and t.prompt_kind == "precise"
         and t.pose_source == "estimated" and not t.error and np.isfinite(t.cd))))
    n_objects = len({(t.sequence, t.object_id) for t in trials})
    md = "\n\n".join([
        f"Command: `{command}`",
        f"{n_objects} object instances, {config.mapper.iterations} iterations, "
        f"{config.mapper.rays_per_iteration} rays per iteration.",
        "### Table 1: IoU (world axis-aligned boxes) and CD by number of views\n\n"
        + table_views(trials, config),
        "### F-score at 2 cm, held-out colour error and CD with more views\n\n"
        + table_detail(trials, config),
        f"### Table 2: CD (cm) per category at {max(config.views)} views\n\n"
        + table_categories(trials, config, max(config.views)),
        f"### CD (cm) per category at {config.ablation_views} views, Mapping and Recon\n\n"
        + table_categories(trials, config, config.ablation_views),
        "### Heading of the estimated poses\n\n" + table_pose(trials, config),
        f"### Ablation at {config.ablation_views} views\n\n" + table_ablation(trials, config),
        "### joint against no-prior, object by object\n\n" + table_paired(trials, config),
        "### Seconds per object\n\n" + table_time(trials, config),
    ]) + "\n"
    atomic_write_text(out_dir / "tables.md", md)
    return md

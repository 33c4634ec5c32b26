"""The mask stage against its targets; prints Markdown tables.

Usage:
  python benchmarks/bench_masks.py synthetic --data DIR [--scenes 4] [--sources dataset geometric
                                            geometric-true-labels]
                                            [--settings demo|default] [--set KEY=VALUE ...]
  python benchmarks/bench_masks.py segments --data DIR [DIR ...] [--scenes 4] [--set KEY=VALUE ...]
  python benchmarks/bench_masks.py splits --data DIR [DIR ...] [--scenes 4] [--set KEY=VALUE ...]
  python benchmarks/bench_masks.py categorise --data DIR [--max-objects 35] [--iterations 30]
                                            [--energy-weight 1] [--energy-weights 0 0.3 3 ...]
                                            [--set KEY=VALUE ...] [--floor]
                                            [--masks dataset|geometric]
  python benchmarks/bench_masks.py changed --data DIR [DIR ...] [--scenes 4] --set KEY=VALUE ...
  python benchmarks/bench_masks.py timing [--frames 10]
  python benchmarks/bench_masks.py tum --run OUT [--side-run OUT10]

synthetic: each scene of DIR (``gom-graph generate``) mapped twice through the pipeline, with
the dataset masks and with the masks withheld (``masks.source=geometric``, ``--prompt auto``):
objects found (the pipeline's matching, any category, box IoU >= 0.5), false objects per
scene, and the CD of the objects both runs found. Ground-truth poses; the demo's short schedule,
or with ``--settings default`` the main job's.
``--sources geometric-true-labels`` (a diagnostic): the geometric masks with each instance's
true category (of the object holding most of its pixels) in place of ``--prompt auto``'s.
segments: the geometric source alone on the keyframes of each scene of DIR, against the
dataset's masks: an object is segmented when one instance, mostly its pixels, holds at least
half of its pixels (within ``max_depth``); every other instance is false; and every instance by
the keyframes it is seen in. Seconds, not minutes.
splits: every weak-link split of the clusters of each scene's keyframes, its cluster's share of
weak voxels, the ground-truth object of each part (by the dataset's masks), and how far apart
the tops and the colours of its two largest parts are.
categorise: ``--prompt auto``'s choice for the ground-truth objects of DIR (dataset masks,
3 views each; with ``--masks geometric`` the geometric source's instances that are mostly one
object's pixels, as a run fits them): confusion matrix and accuracy.
changed: the scenes whose geometric masks differ between the shipped settings and ``--set``
(which published rows a rule change leaves standing); a TUM folder too.
timing: seconds of the geometric source per keyframe on a generated 640x480 scene and on TUM.
tum: the output folders of the README's TUM command (all frames, and ``dataset.max_frames=10``
for the 10 frames of one side) against the fused-points reference of all 58 frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from gom_graph import metrics, pipeline
from gom_graph_bench.mapping import select_views
from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.masks.categorise import CategoriseConfig
from gom_graph.masks.config import MaskConfig
from gom_graph.registry import MASK_SOURCES
from gom_graph.stages.batch import sequence_folders

TUM = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "tum_fr3_cabinet"
FOUND_IOU = 0.5
VISIBLE_PIXELS = 200
TRUE_LABELS = "geometric-true-labels"
SOURCES = {"dataset": ["masks.source=dataset"],
           "geometric": ["masks.source=geometric", "masks.prompt=auto"],
           TRUE_LABELS: [f"masks.source={TRUE_LABELS}"]}
"""The synthetic suite's runs: name -> config overrides (the last one a diagnostic, not in the
default ``--sources``)."""
"""A ground-truth object counts when at least 2 frames show this many of its pixels."""


def command_line() -> str:
    return f"python benchmarks/bench_masks.py {shlex.join(sys.argv[1:])}"


@MASK_SOURCES.register(TRUE_LABELS)
def geometric_true_labels(frames: list, config) -> list:
    """The geometric source's instances, each labelled with the category of the dataset's object
    that holds most of its pixels (the categoriser's share of what the geometric runs miss);
    those mostly background stay unlabelled, so the prior still names them."""
    from gom_graph.masks.geometric import geometric_masks

    masked = geometric_masks(frames, config)
    pairs, categories = Counter(), {}
    for f, m in zip(frames, masked):
        categories.update(f.instance_labels)
        count_pairs(pairs, m.instance_mask.ravel(), f.instance_mask.ravel())
    labels = {i: categories[gt] for i, (gt, _, _) in instance_owners(pairs).items()
              if gt in categories}
    return [dataclasses.replace(m, instance_labels={i: labels.get(i, c) for i, c in
                                                    m.instance_labels.items()}) for m in masked]


def count_pairs(pairs: Counter, instances: np.ndarray, objects: np.ndarray) -> None:
    """Add to ``pairs`` the pixels of each (instance, ground-truth object) pair of two aligned
    pixel arrays (instance 0, no instance, left out)."""
    ids, n = np.unique(np.stack([instances, objects], 1), axis=0, return_counts=True)
    pairs.update({(int(a), int(b)): int(c) for (a, b), c in zip(ids, n) if a})


def scenes_of(data: Path, n: int) -> list[Path]:
    return (sequence_folders(data) or [data])[:n]


SETTINGS = {"demo": (DEFAULT_CONFIG, DEMO_CONFIG), "default": (DEFAULT_CONFIG,)}
"""Config layers of the synthetic suite's pipeline runs: the demo's short schedule (2 rounds of
20 iterations), or the main job's defaults (200 iterations, then 3 rounds of 50)."""


def map_scene(path: Path, out: Path, overrides: list[str],
              settings: str = "demo") -> pipeline.RunSummary:
    config = load_config(overrides=["output.recording=false", "output.view_crops=0",
                                    "odometry.source=ground-truth",
                                    "evaluation.match_category=false", *overrides],
                         layers=SETTINGS[settings])
    return pipeline.run_map(path, out, config, overwrite=True, show_progress=False)


def visible_objects(path: Path) -> set[int]:
    sequence = SyntheticSequence(path)
    counts = Counter()
    for i in range(len(sequence)):
        ids, n = np.unique(sequence[i].instance_mask, return_counts=True)
        counts.update(int(k) for k, c in zip(ids, n) if k and c >= VISIBLE_PIXELS)
    return {k for k, c in counts.items() if c >= 2}


def found(summary: pipeline.RunSummary) -> dict[int, dict]:
    """Ground-truth id -> metrics of the mapped object matched to it with IoU >= 0.5."""
    return {int(m["ground_truth_id"]): m for m in summary.object_metrics.values()
            if m["iou_aabb"] >= FOUND_IOU}


def right_categories(path: Path, summary: pipeline.RunSummary, ids: set[int]) -> int:
    """How many of the ground-truth objects ``ids`` were matched by a mapped object of their
    own category (the dataset's label or the one ``--prompt auto`` chose)."""
    truth = {g.object_id: g.category for g in SyntheticSequence(path).ground_truth(load_meshes=False)}
    category = {o.object_id: o.category for o in summary.result.objects}
    return sum(int(m["ground_truth_id"]) in ids
               and category.get(k) == truth.get(int(m["ground_truth_id"]))
               for k, m in summary.object_metrics.items() if m["iou_aabb"] >= FOUND_IOU)


def synthetic(args: argparse.Namespace) -> None:
    rows, cd_pairs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for path in scenes_of(args.data, args.scenes):
            visible = visible_objects(path)
            runs = {}
            for name, overrides in [(n, o) for n, o in SOURCES.items() if n in args.sources]:
                start = time.perf_counter()
                summary = map_scene(path, Path(tmp) / f"{path.name}-{name}",
                                    [*overrides, *args.set], args.settings)
                hits = {k: v for k, v in found(summary).items() if k in visible}
                false = len(summary.result.objects) - len(summary.object_metrics)
                runs[name] = hits
                named = right_categories(path, summary, set(hits))
                rows.append([path.name, name, len(visible), len(hits), false,
                             len(summary.result.objects), time.perf_counter() - start, named])
                ious = {int(m["ground_truth_id"]): round(float(m["iou_aabb"]), 3)
                        for m in summary.object_metrics.values()}
                missed = sorted(visible - set(hits))
                print(f"  matched IoU by ground-truth id {ious}; visible, not found: {missed}",
                      flush=True)
                print(f"[{time.strftime('%H:%M:%S')}] {path.name} {name}: {len(hits)}/{len(visible)} "
                      f"found, {false} false", flush=True)
            if {"dataset", "geometric"} - set(runs):
                continue
            both = set(runs["dataset"]) & set(runs["geometric"])
            cd_pairs += [(runs["dataset"][k]["chamfer"], runs["geometric"][k]["chamfer"]) for k in both
                         if "chamfer" in runs["dataset"][k] and "chamfer" in runs["geometric"][k]]
    print(f"\nCommand: `{command_line()}`\n")
    print("| scene | masks | visible objects | found (IoU >= 0.5) | false objects | mapped | "
          "found with the true category | s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[7]} | {r[6]:.0f} |")
    for name in args.sources:
        sel = [r for r in rows if r[1] == name]
        print(f"\n{name}: found {sum(r[3] for r in sel)}/{sum(r[2] for r in sel)} "
              f"({sum(r[3] for r in sel) / max(sum(r[2] for r in sel), 1):.0%}), false objects per "
              f"scene mean {np.mean([r[4] for r in sel]):.2f} max {max(r[4] for r in sel)}, "
              f"true category {sum(r[7] for r in sel)} of the {sum(r[3] for r in sel)} found")
    if cd_pairs:
        d, g = np.array(cd_pairs).T
        print(f"CD on the {len(cd_pairs)} objects both found: dataset {100 * d.mean():.2f} cm, "
              f"geometric {100 * g.mean():.2f} cm, ratio {g.mean() / d.mean():.2f}")


def keyframes(sequence: SyntheticSequence) -> list:
    """The frames a run of ``sequence`` keeps as keyframes (the default keyframe rule)."""
    from gom_graph.odometry.keyframes import KeyframeConfig, select_keyframes

    frames = [sequence[i] for i in range(len(sequence))]
    return [frames[i] for i in select_keyframes([f.T_world_cam for f in frames], KeyframeConfig())]


KEYFRAME_BINS = ((1, 4), (5, 9), (10, 21), (22, 10_000))
"""Keyframe-count bins of the segments suite's instance table."""


def unmasked_keyframes(path: Path, geometric: dict) -> tuple[list, object, list]:
    """One scene's keyframes, the geometric source's config from the settings ``geometric``,
    and the keyframes without their masks (what the source sees)."""
    from gom_graph.masks.geometric import GeometricMaskConfig

    frames = keyframes(SyntheticSequence(path))
    return frames, GeometricMaskConfig(**geometric), without_masks(frames)


def geometric_overrides(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items as GeometricMaskConfig keyword arguments (values read as YAML:
    ``null``, numbers, booleans)."""
    import yaml

    return {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in items)}


def without_masks(frames: list) -> list:
    """The frames without their instance masks and labels (what the geometric source sees)."""
    return [dataclasses.replace(f, instance_mask=None, instance_labels={}) for f in frames]


def traced_instances(path: Path, geometric: dict) -> tuple[list, list, object, Counter, Counter]:
    """The geometric source on one scene's keyframes, traced by the dataset's masks: (keyframes,
    their geometric masks, the source's config, pixel counts by (instance, ground-truth id) and
    by ground-truth id, within ``max_depth``)."""
    from gom_graph.masks.geometric import geometric_masks

    frames, config, bare = unmasked_keyframes(path, geometric)
    masked = geometric_masks(bare, SimpleNamespace(geometric=config))
    pairs, truth = Counter(), Counter()
    for f, m in zip(frames, masked):
        near = f.valid_depth & (np.nan_to_num(f.depth) < config.max_depth)
        truth.update(dict(zip(*[a.tolist() for a in np.unique(f.instance_mask[near], return_counts=True)])))
        count_pairs(pairs, m.instance_mask[near], f.instance_mask[near])
    return frames, masked, config, pairs, truth


def instance_owners(pairs: Counter) -> dict[int, tuple[int, int, bool]]:
    """Instance -> (the ground-truth id with most of its pixels (0: background), those pixels,
    whether they are at least half of the instance's)."""
    owner, total = {}, Counter()
    for (instance, gt), n in pairs.items():
        total[instance] += n
        if n > owner.get(instance, (0, 0))[1]:
            owner[instance] = (gt, n)
    return {i: (gt, n, n >= 0.5 * total[i]) for i, (gt, n) in owner.items()}


def segment_scene(path: Path, geometric: dict) -> tuple[int, int, int, list[tuple[str, bool, int]]]:
    """Visible objects, objects segmented and false instances of one scene's keyframes, and
    each instance's (kind, seen whole in some keyframe, keyframes with ``keyframe_pixels`` of
    its pixels);
    kind: ``true`` (the best instance of a visible object), ``structure`` (mostly background
    pixels) or ``piece`` (any other: a piece or a merge)."""
    from gom_graph.masks.geometric import keyframes_seen

    _, masked, config, pairs, truth = traced_instances(path, geometric)
    owner = instance_owners(pairs)
    visible, best = visible_objects(path), {}
    for instance, (gt, n, pure) in owner.items():
        if gt in visible and pure and n > best.get(gt, (0, 0))[1]:
            best[gt] = (instance, n)
    segmented = sum(n >= 0.5 * truth[gt] for gt, (_, n) in best.items())
    false = len(owner) - len(best)
    true_ids = {instance for instance, _ in best.values()}
    seen = keyframes_seen([m.instance_mask for m in masked], config.keyframe_pixels)
    kinds = [("true" if instance in true_ids else "structure" if gt == 0 else "piece",
              seen.get(instance, (0, 0))[1] > 0, seen.get(instance, (0, 0))[0])
             for instance, (gt, _, _) in owner.items()]
    return len(visible), segmented, false, kinds


def segments(args: argparse.Namespace) -> None:
    from gom_graph.masks.geometric import GeometricMaskConfig

    geometric = geometric_overrides(args.set)
    rows = [(f"{data.name}/{path.name}" if len(args.data) > 1 else path.name,
             *segment_scene(path, geometric))
            for data in args.data for path in scenes_of(data, args.scenes)]
    print(f"\nCommand: `{command_line()}`\n")
    print("| scene | visible objects | segmented | false instances |\n|---|---|---|---|")
    for name, visible, segmented, false, _ in rows:
        print(f"| {name} | {visible} | {segmented} | {false} |")
    total = [sum(r[k] for r in rows) for k in (1, 2)]
    print(f"\nsegmented {total[1]}/{total[0]}, false instances per scene "
          f"{', '.join(str(r[3]) for r in rows)}")
    kinds = Counter((kind, whole, next(i for i, (lo, hi) in enumerate(KEYFRAME_BINS) if lo <= n <= hi))
                    for *_, scene_kinds in rows for kind, whole, n in scene_kinds if n > 0)
    print(f"\nInstances by the keyframes with >= {GeometricMaskConfig(**geometric).keyframe_pixels} "
          f"of their pixels ({sum(kinds.values())}; "
          "'whole': not cut by the image border in some keyframe)\n")
    print("| instances | " + " | ".join(f"{lo}-{hi}" if hi < 10_000 else f">= {lo}"
                                       for lo, hi in KEYFRAME_BINS) + " |")
    print("|---|" + "---|" * len(KEYFRAME_BINS))
    for kind in ("true", "structure", "piece"):
        for whole in (True, False):
            print(f"| {kind}, {'whole' if whole else 'never whole'} | "
                  + " | ".join(str(kinds[(kind, whole, b)]) for b in range(len(KEYFRAME_BINS))) + " |")


def voxel_objects(frames: list, codes: np.ndarray, size: float, max_depth: float) -> np.ndarray:
    """The ground-truth object most of each voxel's points (``codes``, sorted) belong to, by the
    frames' own instance masks (-1: no point)."""
    from gom_graph.masks.geometric import encode, frame_points

    pairs = []
    for f in frames:
        points, pixels = frame_points(f, max_depth)
        pairs.append(np.stack([encode(points, size), f.instance_mask.ravel()[pixels]], 1))
    pair, n = np.unique(np.concatenate(pairs), axis=0, return_counts=True)
    pair = pair[np.lexsort((-n, pair[:, 0]))]
    first = np.r_[True, pair[1:, 0] != pair[:-1, 0]]
    voxel, owner = pair[first, 0], pair[first, 1]
    at = np.clip(np.searchsorted(voxel, codes), 0, len(voxel) - 1)
    return np.where(voxel[at] == codes, owner[at], -1)


def scene_splits(path: Path, geometric: dict) -> list[tuple[float, list[int], float, float]]:
    """Every weak-link split (``split_weak_links``) of the clusters of one scene's keyframes:
    the cluster's share of weak voxels, the ground-truth object of each part, and how far apart
    the tops (m) and the median colours (RGB) of its two largest parts are (``rejoin_top``)."""
    from gom_graph.masks import geometric as G

    frames, config, bare = unmasked_keyframes(path, geometric)
    vmap = G.build_voxel_map(bare, config)
    owner = voxel_objects(frames, vmap.codes, config.voxel_size, config.max_depth)
    free = np.flatnonzero(~G.support_and_structure(vmap.centres, config)[0])
    labels = G.stacked_clusters(vmap.centres[free], config)
    out = []
    for cluster in np.unique(labels):
        members = free[labels == cluster]
        parts = G.split_weak_links(vmap.centres[members], vmap.counts[members], config,
                                   vmap.colours[members])
        if len(parts) > 1:
            a, b = sorted(parts, key=len)[-2:]
            top, colour = G.top_and_colour_gaps(vmap.centres[members], vmap.colours[members], a, b)
            out.append((G.weak_share(vmap.counts[members], config),
                        [Counter(owner[members[p]].tolist()).most_common(1)[0][0] for p in parts],
                        top, colour))
    return out


def splits(args: argparse.Namespace) -> None:
    geometric = geometric_overrides(args.set)
    print(f"\nCommand: `{command_line()}`\n")
    print("| scene | weak share | objects of the parts | one object | tops apart (m) | "
          "colours apart (RGB) |\n|---|---|---|---|---|---|")
    rows = [(f"{data.name}/{path.name}", *split)
            for data in args.data for path in scenes_of(data, args.scenes)
            for split in scene_splits(path, geometric)]
    for name, share, ids, top, colour in sorted(rows, key=lambda r: r[1]):
        print(f"| {name} | {share:.2f} | {', '.join(map(str, ids))} | {len(set(ids)) < len(ids)} "
              f"| {top:.2f} | {colour:.0f} |")


def object_views(sequence: SyntheticSequence, path: Path, source: str, max_views: int
                 ) -> list[tuple[str, str, list]]:
    """(name, true category, observations) of the objects of one scene: each ground-truth
    object with the dataset's masks, or with ``source`` geometric each instance of the
    geometric source that is mostly one object's pixels, with that object's category and the
    views a run's category fit uses (``gom_graph.masks.object_observations``)."""
    from gom_graph.mapping.observations import ObjectObservation
    from gom_graph.masks import object_observations

    truth = {gt.object_id: gt.category for gt in sequence.ground_truth(load_meshes=False)}
    if source == "dataset":
        views = {i: select_views(sequence, i, max_views, VISIBLE_PIXELS) for i in truth}
        return [(f"object {i}", truth[i], [ObjectObservation.from_instance(sequence[v], i)
                                           for v in views[i]]) for i in truth if views[i]]
    _, masked, _, pairs, _ = traced_instances(path, {})
    return [(f"instance {i} (object {gt})", truth[gt], object_observations(masked, i, max_views))
            for i, (gt, _, pure) in sorted(instance_owners(pairs).items()) if pure and gt in truth]


def category_fits(args: argparse.Namespace, cat_config: CategoriseConfig) -> tuple[list, list]:
    """The prior's categories, and (true category, every candidate's score) per object."""
    from gom_graph.mapping.object_mapper import ObjectMapper
    from gom_graph.masks.categorise import choose_category
    from gom_graph.prior.bundled import BundledPrior
    from gom_graph.stages.floor import apply_floor

    config = load_config(overrides=args.set, layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    prior = BundledPrior.load()
    fits = []
    for path in scenes_of(args.data, 10_000):
        if len(fits) >= args.max_objects:
            break
        sequence = SyntheticSequence(path)
        # a run's category fits come before its floor stage; --floor gives them the floor
        scene_config = apply_floor(keyframes(sequence), config) if args.floor else config
        mapper = ObjectMapper(prior, scene_config.mapper)
        for name, category, observations in object_views(sequence, path, args.masks,
                                                         cat_config.max_views):
            if len(fits) >= args.max_objects:
                break
            if not observations:
                continue
            chosen, scores = choose_category(mapper, observations, cat_config)
            fits.append((category, scores))
            print(f"[{time.strftime('%H:%M:%S')}] {path.name} {name}: {category} -> {chosen}",
                  flush=True)
    return list(prior.categories), fits


def chosen_with(scores: list, weight: float, size_weight: float = 0.0,
                size_term: str | None = None, prior=None) -> str:
    """The candidate an energy weight of ``weight`` and a size weight of ``size_weight``
    choose from the same fits (the size term ``size_term`` recomputed from each fit's box
    with ``prior``'s size distributions; None: the one the fits were scored with)."""
    from gom_graph.masks.categorise import SIZE_TERMS

    def size(s) -> float:
        if size_term is None or s.half_extents is None:
            return s.size_nll
        return SIZE_TERMS[size_term](prior.size_distribution(s.category), s.half_extents, s.hidden)

    def score(s) -> float:
        value = s.observation_loss + weight * s.energy + size_weight * size(s)
        return value if np.isfinite(value) else float("inf")

    return min(scores, key=score).category


def categorise(args: argparse.Namespace) -> None:
    cat_config = CategoriseConfig(iterations=args.iterations, energy_weight=args.energy_weight,
                                  size_weight=args.size_weight, max_views=args.max_views)
    categories, fits = category_fits(args, cat_config)
    pairs = [(true, chosen_with(scores, cat_config.energy_weight, cat_config.size_weight))
             for true, scores in fits]
    print(f"\nCommand: `{command_line()}`\n\n{len(pairs)} objects, energy weight "
          f"{cat_config.energy_weight:g}, size weight {cat_config.size_weight:g}, rows: true, "
          f"columns: chosen\n")
    print("| true \\ chosen | " + " | ".join(categories) + " |")
    print("|---" * (len(categories) + 1) + "|")
    for true in categories:
        counts = Counter(c for t, c in pairs if t == true)
        print(f"| {true} | " + " | ".join(str(counts.get(c, 0)) for c in categories) + " |")
    accuracy = np.mean([t == c for t, c in pairs]) if pairs else float("nan")
    print(f"\naccuracy {accuracy:.1%} ({sum(t == c for t, c in pairs)}/{len(pairs)}), "
          f"chance {1 / len(categories):.0%}")
    if args.energy_weights or args.size_weights or args.size_terms:
        from gom_graph.prior.bundled import BundledPrior

        prior = BundledPrior.load()
        energies = args.energy_weights or [cat_config.energy_weight]
        sizes = args.size_weights or [cat_config.size_weight]
        for term in args.size_terms or [cat_config.size_term]:
            print(f"\nThe same fits scored with other weights, size term {term} (the fit does "
                  "not depend on them; rows: energy weight, columns: size weight):\n")
            print("| energy \\ size | " + " | ".join(f"{w:g}" for w in sizes) + " |")
            print("|---" * (len(sizes) + 1) + "|")
            for weight in energies:
                cells = []
                for size_weight in sizes:
                    hits = sum(true == chosen_with(scores, weight, size_weight, term, prior)
                               for true, scores in fits)
                    cells.append(f"{hits / max(len(fits), 1):.1%} ({hits}/{len(fits)})")
                print(f"| {weight:g} | " + " | ".join(cells) + " |")


def changed(args: argparse.Namespace) -> None:
    """Scenes whose geometric masks (on the keyframes a run keeps) differ between the shipped
    settings and the overrides ``--set``: the rows a rule change leaves standing."""
    from gom_graph.data.tum import TUMSequence
    from gom_graph.masks.geometric import GeometricMaskConfig, geometric_masks

    overrides = geometric_overrides(args.set)
    configs = [SimpleNamespace(geometric=GeometricMaskConfig()),
               SimpleNamespace(geometric=GeometricMaskConfig(**overrides))]
    print(f"\nCommand: `{command_line()}`\n")
    print("| scene | keyframes | masks the same | instances, shipped / overrides |\n|---|---|---|---|")
    same = total = 0
    for data in args.data:
        tum = (data / "groundtruth.txt").is_file() and not (data / "meta.json").is_file()
        for path in [data] if tum else scenes_of(data, args.scenes):
            bare = without_masks(keyframes(TUMSequence(path) if tum else SyntheticSequence(path)))
            masks = [[m.instance_mask for m in geometric_masks(bare, c)] for c in configs]
            equal = all(np.array_equal(a, b) for a, b in zip(*masks))
            same, total = same + equal, total + 1
            counts = [len(np.unique(np.concatenate([m.ravel() for m in ms]))) - 1 for ms in masks]
            print(f"| {data.name}/{path.name} | {len(bare)} | {'yes' if equal else '**no**'} "
                  f"| {counts[0]} / {counts[1]} |", flush=True)
    print(f"\nthe same masks on {same} of {total} scenes")


def timing(args: argparse.Namespace) -> None:
    from gom_graph.data.generate import generate_dataset
    from gom_graph.data.tum import TUMSequence
    from gom_graph.masks.geometric import geometric_masks

    import open3d  # noqa: F401  (imported once per process, not per keyframe)

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        path = generate_dataset(Path(tmp), 1, "test", 0, n_frames=args.frames, width=640,
                                height=480)[0]
        sequence = SyntheticSequence(path)
        sets = [("synthetic 640x480", [sequence[i] for i in range(len(sequence))])]
        if TUM.is_dir():
            tum = TUMSequence(TUM)
            sets.append(("TUM cabinet 640x480", [tum[i] for i in range(args.frames)]))
        for name, frames in sets:
            start = time.perf_counter()
            geometric_masks(frames, MaskConfig())
            rows.append((name, len(frames), (time.perf_counter() - start) / len(frames)))
    print(f"\nCommand: `{command_line()}` (open3d imported beforehand)\n")
    print("| frames | keyframes | s per keyframe |\n|---|---|---|")
    for name, n, s in rows:
        print(f"| {name} | {n} | {s:.3f} |")


def cabinet_reference(frames: list, config) -> tuple:
    from gom_graph_bench.tum_cabinet import floor_plane, frame_points_world, fuse_reference, reference_box

    sample = np.concatenate([frame_points_world(f, config.max_depth)[0][::97] for f in frames])
    plane = floor_plane(sample)
    reference = fuse_reference(frames, plane, config)
    return reference, reference_box(reference, plane)


def read_objects(run: Path) -> list[dict]:
    return json.loads((run / "map.json").read_text())["objects"]


def tum(args: argparse.Namespace) -> None:
    import trimesh

    from gom_graph_bench.tum_cabinet import CabinetConfig
    from gom_graph.data.tum import TUMSequence
    from gom_graph.types import ObjectPose

    sequence = TUMSequence(args.data)
    reference, ref_box = cabinet_reference([sequence[i] for i in range(len(sequence))],
                                           CabinetConfig())
    print(f"\nCommand: `{command_line()}`\n\nreference: {len(sequence)} frames, box half-extents "
          f"{ref_box.scale.round(3).tolist()} m\n")
    print("| run | objects | categories | best IoU (AABB) | its CD (cm) |\n|---|---|---|---|---|")
    for run in [r for r in (args.run, args.side_run) if r is not None]:
        objects = read_objects(run)
        scored = []
        for obj in objects:
            p = obj["pose"]
            pose = ObjectPose(np.array(p["R"]), np.array(p["t"]), np.array(p["scale"]))
            mesh_path = run / obj["files"]["mesh_ply"] if obj.get("files", {}).get("mesh_ply") else None
            cd = (metrics.chamfer_distance(trimesh.load(mesh_path, force="mesh"), reference)
                  if mesh_path is not None and mesh_path.is_file() else float("nan"))
            scored.append((metrics.box_iou_aabb(pose, ref_box), cd))
        best = max(scored, default=(float("nan"), float("nan")))
        print(f"| {run} | {len(objects)} | {', '.join(o['category'] for o in objects)} | "
              f"{best[0]:.3f} | {100 * best[1]:.2f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="suite", required=True)
    p = sub.add_parser("synthetic")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--sources", nargs="+", choices=list(SOURCES),
                   default=["dataset", "geometric"],
                   help=f"which runs (the CD ratio needs dataset and geometric; {TRUE_LABELS}: "
                        "the geometric masks with each instance's true category)")
    p.add_argument("--settings", choices=list(SETTINGS), default="demo",
                   help="demo: the demo's short schedule; default: the main job's defaults")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides of every run (e.g. floor.estimate=false)")
    p = sub.add_parser("segments")
    p.add_argument("--data", type=Path, nargs="+", required=True,
                   help="one or more generated datasets (their scenes in one table)")
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="GeometricMaskConfig overrides")
    p = sub.add_parser("splits", help="every weak-link split, traced to the objects of its parts")
    p.add_argument("--data", type=Path, nargs="+", required=True)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="GeometricMaskConfig overrides (link_max_weak_share=null: the splits "
                        "the share rule leaves whole too)")
    p = sub.add_parser("categorise")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--max-objects", type=int, default=35)
    p.add_argument("--iterations", type=int, default=CategoriseConfig.iterations)
    p.add_argument("--max-views", type=int, default=CategoriseConfig.max_views)
    p.add_argument("--energy-weight", type=float, default=CategoriseConfig.energy_weight)
    p.add_argument("--size-weight", type=float, default=CategoriseConfig.size_weight)
    p.add_argument("--size-weights", type=float, nargs="*", default=[],
                   help="also score the same fits with these size weights")
    p.add_argument("--size-terms", nargs="*", default=[], help="also score the same fits with "
                   "these size terms (masks.categorise.SIZE_TERMS names)")
    p.add_argument("--energy-weights", type=float, nargs="*", default=[],
                   help="also score the same fits with these energy weights")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config overrides of the mapper's fits")
    p.add_argument("--masks", choices=["dataset", "geometric"], default="dataset",
                   help="fit the dataset's objects, or the geometric source's instances that are "
                        "mostly one object (its category the truth)")
    p.add_argument("--floor", action="store_true",
                   help="fit from boxes that reach the scene's floor (as the mapping after the "
                        "floor stage does; a run's category fits come before it)")
    p = sub.add_parser("changed", help="scenes whose masks differ between the shipped settings "
                                       "and --set (synthetic datasets, or the TUM folder)")
    p.add_argument("--data", type=Path, nargs="+", required=True)
    p.add_argument("--scenes", type=int, default=4)
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="GeometricMaskConfig overrides")
    p = sub.add_parser("timing")
    p.add_argument("--frames", type=int, default=10)
    p = sub.add_parser("tum")
    p.add_argument("--data", type=Path, default=TUM)
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--side-run", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    {"synthetic": synthetic, "segments": segments, "splits": splits, "categorise": categorise, "changed": changed, "timing": timing, "tum": tum}[args.suite](args)


if __name__ == "__main__":
    main()

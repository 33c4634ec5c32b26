"""Input sanity filters: frames without enough depth, tiny masks, objects seen too rarely (every
drop is a human-readable note)."""

from __future__ import annotations

import logging

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.errors import InputError
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


def drop_small_masks(frame: RGBDFrame, min_pixels: int) -> list[str]:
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


def clean_depth(frame: RGBDFrame) -> None:
    """Infinite or negative depth becomes NaN (= missing)."""
    bad = ~np.isfinite(frame.depth) | (frame.depth < 0)
    if bad.any():
        frame.depth = np.where(bad, np.float32(np.nan), frame.depth).astype(np.float32)


def views_per_object(frames: list[RGBDFrame]) -> dict[int, int]:
    views: dict[int, int] = {}
    for frame in frames:
        for instance in frame.instance_labels:
            views[instance] = views.get(instance, 0) + 1
    return views


def drop_objects(frames: list[RGBDFrame], object_ids: set[int]) -> None:
    for frame in frames:
        if frame.instance_mask is not None and object_ids & set(frame.instance_labels):
            frame.instance_mask[np.isin(frame.instance_mask, list(object_ids))] = 0
        frame.instance_labels = {k: v for k, v in frame.instance_labels.items() if k not in object_ids}


def filter_frames(frames: list[RGBDFrame], config: GomConfig) -> tuple[list[RGBDFrame], list[str]]:
    """Drop frames without enough depth, tiny masks and objects seen too rarely (all logged)."""
    kept, dropped = [], []
    for frame in frames:
        clean_depth(frame)
        valid = float(frame.valid_depth.mean())
        if valid < config.input.min_valid_depth_fraction:
            dropped.append(f"frame {frame.index}: only {valid:.1%} of the depth is valid; skipped")
            continue
        dropped += drop_small_masks(frame, config.input.min_mask_pixels)
        kept.append(frame)
    if not kept:
        raise InputError("no frame has usable depth (all depth missing, NaN or non-positive)")
    if not any(f.instance_labels for f in kept):
        log.info("no frame has instance masks; the mask stage makes them (masks.source)")
    rare = {k for k, n in views_per_object(kept).items() if n < config.input.min_views}
    drop_objects(kept, rare)
    dropped += [f"object {k}: seen in fewer than input.min_views = {config.input.min_views} "
                f"frames; skipped" for k in sorted(rare)]
    for message in dropped:
        log.info(message)
    if dropped:
        log.warning("input filters dropped %d item(s) (frames, masks, objects); -v lists them",
                    len(dropped))
    return kept, dropped


def filter_masks(frames: list[RGBDFrame], config: GomConfig) -> list[str]:
    """The input filters on the mask stage's masks: tiny masks and rarely seen objects."""
    dropped = [note for frame in frames for note in drop_small_masks(frame, config.input.min_mask_pixels)]
    rare = {k for k, n in views_per_object(frames).items() if n < config.input.min_views}
    drop_objects(frames, rare)
    return dropped + [f"object {k}: its masks are in fewer than input.min_views = "
                      f"{config.input.min_views} keyframes; skipped" for k in sorted(rare)]

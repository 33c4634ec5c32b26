"""The mask stage: instance masks for the keyframes, between odometry and association.

Sources (``registry.MASK_SOURCES``, listed in ``gom_graph.masks.config``): ``dataset`` (the
format's masks), ``folder`` (the user's instance PNGs), ``geometric`` (class-agnostic, from depth
and poses) and ``auto`` (dataset masks where they exist, else geometric). Unlabelled instances then get their category from the prior
(``categorise``) or from ``masks.prompt``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

from gom_graph.masks.base import UNLABELLED, without_instances
from gom_graph.masks.categorise import CategoriseConfig, choose_category, spread
from gom_graph.masks.config import MaskConfig
from gom_graph.registry import MASK_SOURCES
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)
AUTO_PROMPT = "auto"
MIN_CATEGORISE_PIXELS = 200
"""Views with fewer pixels of an object are not used to choose its category."""


@dataclass
class MaskStageResult:
    """Keyframes with instance masks and the prompts of their labels."""

    frames: list[RGBDFrame]
    prompts: dict[str, str] = field(default_factory=dict)
    """Label -> text prompt, for labels whose prompt is not the label itself."""
    source: str = ""
    """The source that made the masks (auto resolved)."""
    notes: list[str] = field(default_factory=list)


def instance_ids(frames: list[RGBDFrame]) -> list[int]:
    return sorted({i for f in frames for i in f.instance_labels})


def relabel(frames: list[RGBDFrame], labels: dict[int, str]) -> list[RGBDFrame]:
    """Copies of the frames with the instance labels ``labels`` (others unchanged)."""
    return [dataclasses.replace(f, instance_labels={i: labels.get(i, c)
                                                    for i, c in f.instance_labels.items()})
            for f in frames]


def object_observations(frames: list[RGBDFrame], instance: int, max_views: int) -> list:
    """Up to ``max_views`` evenly spread views of ``instance``."""
    from gom_graph.mapping.observations import ObjectObservation

    views = [f for f in frames if instance in f.instance_labels
             and int((f.instance_mask == instance).sum()) >= MIN_CATEGORISE_PIXELS]
    return [ObjectObservation.from_instance(f, instance) for f in spread(views, max_views)]


def choose_labels(frames: list[RGBDFrame], instances: list[int], mapper,
                  config: CategoriseConfig) -> dict[int, str]:
    """The prior's category choice for each of ``instances`` (seen well enough)."""
    labels = {}
    for instance in instances:
        observations = object_observations(frames, instance, config.max_views)
        if observations:
            labels[instance], _ = choose_category(mapper, observations, config)
    return labels


def resolve_source(name: str, frames: list[RGBDFrame]) -> str:
    """The source that makes the masks of ``frames``: ``name``, or the one it hands them to
    when it only chooses (its ``choose(frames)``, e.g. ``auto``)."""
    choose = getattr(MASK_SOURCES.get(name), "choose", None)
    return choose(frames) if choose is not None else name


def run_mask_stage(frames: list[RGBDFrame], prior, mapper_config, config: MaskConfig
                   ) -> MaskStageResult:
    """Masks from the configured source, then categories for the unlabelled instances."""
    source = resolve_source(config.source, frames)
    frames = MASK_SOURCES.get(source)(frames, config)
    ids = instance_ids(frames)
    unlabelled = sorted({i for f in frames for i, c in f.instance_labels.items() if c == UNLABELLED})
    if config.prompt not in (None, AUTO_PROMPT):
        text = config.prompt
        category = getattr(prior.encode_prompt(text), "category", None) or text
        frames = relabel(frames, {i: category for i in unlabelled})
        labels = sorted({c for f in frames for c in f.instance_labels.values()})
        return MaskStageResult(frames, {c: text for c in labels}, source)
    targets = ids if config.prompt == AUTO_PROMPT else unlabelled
    notes = []
    if targets:
        from gom_graph.mapping.object_mapper import ObjectMapper

        chosen = choose_labels(frames, targets, ObjectMapper(prior, mapper_config), config.categorise)
        notes = [f"instance {i}: category chosen by the prior: {chosen[i]}" for i in sorted(chosen)]
        frames = relabel(frames, chosen)
        frames = drop_unlabelled(frames)
    return MaskStageResult(frames, {}, source, notes)


def drop_unlabelled(frames: list[RGBDFrame]) -> list[RGBDFrame]:
    """Instances still unlabelled (too little seen to choose a category) leave the masks."""
    out = []
    for frame in frames:
        gone = [i for i, c in frame.instance_labels.items() if c == UNLABELLED]
        if not gone:
            out.append(frame)
            continue
        mask = without_instances(frame.instance_mask, gone)
        out.append(dataclasses.replace(frame, instance_mask=mask, instance_labels={
            i: c for i, c in frame.instance_labels.items() if c != UNLABELLED}))
    return out


__all__ = ["MaskStageResult", "run_mask_stage"]

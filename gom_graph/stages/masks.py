"""The mask stage of a run: instance masks for the keyframes (``gom_graph.masks``), the input
filters on them, and the prompts the stage set."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from gom_graph.config import GomConfig
from gom_graph.stages.filters import filter_masks
from gom_graph.stages.load import LoadedSequence
from gom_graph.stages.prior import check_prompts
from gom_graph.stages.progress import status
from gom_graph.types import RGBDFrame


def run_masks(frames: list[RGBDFrame], prior: Any, mapper_config: Any, config: Any) -> Any:
    """The mask stage of ``gom_graph.masks`` (its source and the category choice)."""
    from gom_graph.masks import run_mask_stage

    return run_mask_stage(frames, prior, mapper_config, config)


def apply_masks(frames: list[RGBDFrame], prior: Any, config: GomConfig, sequence: LoadedSequence,
                make_masks: Callable[..., Any], show_progress: bool
                ) -> tuple[list[RGBDFrame], GomConfig]:
    """The keyframes with the mask stage's masks (filtered), and the run's config with the
    prompts the stage set (``masks.prompt``)."""
    with status(f"instance masks ({config.masks.source}) for {len(frames)} keyframes",
                show_progress):
        stage = make_masks(frames, prior, config.mapper, config.masks)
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

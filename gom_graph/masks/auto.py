"""The ``auto`` mask source (the default): dataset masks where they exist, else geometric."""

from __future__ import annotations

import logging
from typing import Any

from gom_graph.masks.base import has_masks
from gom_graph.registry import MASK_SOURCES
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


def auto_choice(frames: list[RGBDFrame]) -> str:
    """The source ``auto`` uses for these frames."""
    return "dataset" if has_masks(frames) else "geometric"


@MASK_SOURCES.register("auto")
def auto_masks(frames: list[RGBDFrame], config: Any) -> list[RGBDFrame]:
    source = auto_choice(frames)
    log.info("masks: auto chose the %s source", source)
    return MASK_SOURCES.get(source)(frames, config)


auto_masks.choose = auto_choice
"""A source that hands the frames to another one says which (``masks.resolve_source``)."""

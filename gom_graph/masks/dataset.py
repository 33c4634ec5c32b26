"""The ``dataset`` mask source: the instance masks the sequence's format provides."""

from __future__ import annotations

from typing import Any

from gom_graph.errors import InputError
from gom_graph.masks.base import has_masks
from gom_graph.registry import MASK_SOURCES
from gom_graph.types import RGBDFrame


@MASK_SOURCES.register("dataset")
def dataset_masks(frames: list[RGBDFrame], config: Any) -> list[RGBDFrame]:
    """The frames as loaded; an error when the format gave no mask at all."""
    if not has_masks(frames):
        raise InputError("masks.source = dataset, but no frame of the sequence has instance masks "
                         "(TUM has none): use --masks geometric, --masks auto or --masks DIR")
    return frames

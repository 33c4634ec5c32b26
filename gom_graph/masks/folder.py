"""The ``folder`` mask source: instance PNGs and a labels file from the user's own detector.

Layout (docs/formats.md, "Mask folder")::

    <masks>/
      labels.json      {"<instance id>": "<category>", ...}; optional
      NNNNNN.png       instance ids of frame NNNNNN (its index in the sequence, 6 digits),
                       8- or 16-bit single channel, 0 = background

Ids are the same object in every frame. A frame without a PNG has no instances. An id missing
from labels.json (or labelled "") is unlabelled: its category is chosen with the prior or given
by ``--prompt``. A PNG of another size than the frame is resized (nearest). It works for every
dataset format.
"""

from __future__ import annotations

from typing import Any

import json
from pathlib import Path

import numpy as np

from gom_graph.data.image_io import read_label_png
from gom_graph.data.synthetic import frame_name
from gom_graph.errors import InputError
from gom_graph.masks.base import UNLABELLED, with_masks
from gom_graph.registry import MASK_SOURCES
from gom_graph.types import RGBDFrame

LABELS_FILE = "labels.json"


def read_labels(folder: Path) -> dict[int, str]:
    """{instance id: category} of ``folder/labels.json``; empty when there is no such file."""
    path = Path(folder) / LABELS_FILE
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
        return {int(k): str(v) for k, v in data.items()}
    except ValueError as err:
        raise InputError(f"{path} is not valid JSON mapping instance ids to categories: {err}") from None
    except (AttributeError, TypeError):
        raise InputError(f"{path} must map integer instance ids to category strings") from None


def mask_path(folder: Path, frame: RGBDFrame) -> Path:
    """The instance PNG of ``frame`` in the mask folder."""
    return Path(folder) / frame_name(frame.index)


@MASK_SOURCES.register("folder")
def folder_masks(frames: list[RGBDFrame], config: Any) -> list[RGBDFrame]:
    """Frames with the folder's masks (their own masks are replaced)."""
    folder = config.folder
    if folder is None or not Path(folder).is_dir():
        raise InputError(f"mask folder {folder} does not exist (masks.folder / --masks DIR)")
    labels = read_labels(folder)
    found = [mask_path(folder, f).is_file() for f in frames]
    if not any(found):
        first = mask_path(folder, frames[0]).name if frames else "NNNNNN.png"
        raise InputError(f"mask folder {folder} has no PNG for any of the {len(frames)} keyframes "
                         f"(expected names like {first}; see docs/formats.md)")
    out = []
    for frame, present in zip(frames, found):
        if not present:
            out.append(with_masks(frame, np.zeros(frame.depth.shape, np.int32), {}))
            continue
        size = (frame.intrinsics.width, frame.intrinsics.height)
        mask = read_label_png(mask_path(folder, frame), size)
        if mask.ndim != 2:
            raise InputError(f"{mask_path(folder, frame)} must be a single-channel id image")
        ids = [int(i) for i in np.unique(mask) if i != 0]
        out.append(with_masks(frame, mask, {i: labels.get(i, UNLABELLED) for i in ids}))
    return out

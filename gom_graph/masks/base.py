"""What every mask source shares (the registry is ``registry.MASK_SOURCES``, the settings
``gom_graph.masks.config``).

A mask source takes the keyframes (with their odometry poses) and returns them with
``instance_mask`` and ``instance_labels`` set. Instance ids are consistent from frame to frame.
A source that cannot tell categories labels its instances ``UNLABELLED``; the stage then picks
their categories with the prior (``gom_graph.masks.categorise``) or gives them the ``--prompt``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gom_graph.types import RGBDFrame

UNLABELLED = ""
"""Label of an instance whose category the source does not know."""


def with_masks(frame: RGBDFrame, mask: np.ndarray, labels: dict[int, str]) -> RGBDFrame:
    """A copy of ``frame`` with the instance mask ``mask``; labels of absent ids are left out."""
    present = set(np.unique(mask).tolist()) - {0}
    return dataclasses.replace(frame, instance_mask=mask.astype(np.int32),
                               instance_labels={k: v for k, v in labels.items() if k in present})


def without_instances(mask: np.ndarray, ids) -> np.ndarray:
    """An int32 copy of ``mask`` with the instances ``ids`` set to background (0)."""
    return np.where(np.isin(mask, list(ids)), 0, mask).astype(np.int32)


def has_masks(frames: list[RGBDFrame]) -> bool:
    """Whether any frame carries at least one instance."""
    return any(f.instance_mask is not None and f.instance_labels for f in frames)

"""The dataset interface every entry of ``registry.DATASETS`` returns.

A dataset is a sequence of RGB-D frames read lazily: ``len(dataset)`` frames, ``dataset[i]``
reads frame ``i`` (negative indices count from the end; unreadable data is an InputError),
``poses()`` gives the camera poses without reading any image, and ``ground_truth()`` the
ground-truth objects (none for formats without them). A loader implements ``__len__``,
``read_frame`` and ``poses``; the base class gives the indexing, iteration and the empty ground
truth.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Iterator

import numpy as np

from gom_graph.types import GroundTruthObject, RGBDFrame


class Dataset(ABC):
    """A lazily read RGB-D sequence (module docstring)."""

    @abstractmethod
    def __len__(self) -> int:
        """Number of frames."""

    @abstractmethod
    def read_frame(self, index: int) -> RGBDFrame:
        """Frame ``index`` (``0 <= index < len(self)``) read from disk."""

    @abstractmethod
    def poses(self) -> list[np.ndarray | None]:
        """Camera-to-world pose of every frame (None where the format has none)."""

    def ground_truth(self) -> list[GroundTruthObject]:
        """The ground-truth objects of the sequence (default: none)."""
        return []

    def __getitem__(self, index: int) -> RGBDFrame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} of a {len(self)}-frame sequence")
        return self.read_frame(index % len(self))

    def __iter__(self) -> Iterator[RGBDFrame]:
        return (self[i] for i in range(len(self)))

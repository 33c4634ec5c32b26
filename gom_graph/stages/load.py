"""Loading: open a sequence with the loader ``dataset.format`` names (a ``data.dataset.Dataset``),
read its frames (unreadable ones skipped up to a limit), run the input filters."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.data.dataset import Dataset
from gom_graph.errors import InputError
from gom_graph.registry import DATASETS
from gom_graph.stages.filters import filter_frames
from gom_graph.stages.progress import track
from gom_graph.types import GroundTruthObject, RGBDFrame

log = logging.getLogger(__name__)


@dataclass
class LoadedSequence:
    """Frames read into memory, with whatever ground truth the sequence has."""

    name: str
    frames: list[RGBDFrame]
    ground_truth: list[GroundTruthObject] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """Human-readable reasons for every frame or object dropped on the way."""
    masks: str = ""
    """What the mask stage gave (source and objects), for the reason of an empty map."""

    @property
    def T_world_cam_true(self) -> dict[int, np.ndarray]:
        return {f.index: f.T_world_cam for f in self.frames if f.T_world_cam is not None}


def open_sequence(path: Path, config: GomConfig) -> Dataset:
    """The dataset object of ``path`` from the loader named ``config.dataset.format``."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"sequence {path} does not exist")
    if not path.is_dir():
        raise InputError(f"sequence {path} is a file, not a folder; expected a sequence folder "
                         f"of the '{config.dataset.format}' format (see docs/formats.md)")
    factory = DATASETS.get(config.dataset.format)
    try:
        return factory(path, **config.dataset.options)
    except TypeError as err:
        raise InputError(f"bad dataset.options for '{config.dataset.format}': {err}") from None


FAIL_FAST_FRAMES = 3
"""When this many frames fail before any succeeds, the problem is systematic: stop at once."""


def read_frames(dataset: Dataset, config: GomConfig, show_progress: bool = True
                ) -> tuple[list[RGBDFrame], list[str]]:
    """The selected frames; unreadable ones are skipped (logged) up to a limit."""
    indices = list(range(0, len(dataset), config.dataset.stride))[:config.dataset.max_frames]
    frames, skipped = [], []
    for i in track(indices, "reading frames", total=len(indices), enabled=show_progress):
        try:
            frames.append(dataset[i])
        except InputError as err:
            log.info("skipping frame %d: %s", i, err)
            skipped.append(f"frame {i}: {err}")
            if not frames and len(skipped) == min(FAIL_FAST_FRAMES, len(indices)):
                raise InputError(f"the first {len(skipped)} frames are unreadable; "
                                 f"{skipped[0]}") from None
    if not indices:
        raise InputError("the sequence has no frames (check dataset.stride / max_frames)")
    if len(skipped) / len(indices) > config.input.max_bad_frame_fraction:
        raise InputError(f"{len(skipped)} of {len(indices)} frames are unreadable; first: "
                         f"{skipped[0]}")
    if skipped:
        log.warning("skipped %d unreadable frame(s); first: %s", len(skipped), skipped[0])
    return frames, skipped


def sequence_from_dataset(dataset: Dataset, name: str, config: GomConfig,
                          show_progress: bool = True) -> LoadedSequence:
    """Read and sanity-filter the frames of an opened dataset."""
    frames, skipped = read_frames(dataset, config, show_progress)
    frames, dropped = filter_frames(frames, config)
    return LoadedSequence(name, frames, list(dataset.ground_truth()), skipped + dropped)


def load_sequence(path: Path, config: GomConfig, show_progress: bool = True) -> LoadedSequence:
    """Open ``path`` with the configured loader, read and sanity-filter its frames."""
    return sequence_from_dataset(open_sequence(path, config), Path(path).name, config, show_progress)

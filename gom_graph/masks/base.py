"""The mask stage's settings, its source registry and what every source shares.

A mask source takes the keyframes (with their odometry poses) and returns them with
``instance_mask`` and ``instance_labels`` set. Instance ids are consistent from frame to frame.
A source that cannot tell categories labels its instances ``UNLABELLED``; the stage then picks
their categories with the prior (``gom_graph.masks.categorise``) or gives them the ``--prompt``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from gom_graph.registry import Registry
from gom_graph.types import RGBDFrame

UNLABELLED = ""
"""Label of an instance whose category the source does not know."""


@dataclass(frozen=True)
class GeometricMaskConfig:
    """The class-agnostic segmenter: support planes out, world-frame voxel clusters in."""

    voxel_size: float = 0.03
    """Edge of the world voxels the keyframes' points are accumulated in, metres."""
    max_depth: float = 6.0
    """Depth beyond this (metres) is ignored."""
    max_points_per_frame: int = 80_000
    """Pixels of a keyframe accumulated into the voxel map: every k-th pixel along both axes,
    k the smallest step giving at most this many (k = 2 at 640 x 480, 1 at 320 x 240)."""
    min_voxel_points: int = 1
    """Voxels with fewer points (over all keyframes) are left out."""
    plane_distance: float = 0.025
    """RANSAC inlier distance of a plane, metres."""
    plane_iterations: int = 300
    """RANSAC iterations per plane."""
    max_planes: int = 10
    """Most planes extracted (support or not)."""
    min_plane_voxels: int = 300
    """Planes with fewer inlier voxels end the plane search."""
    horizontal_deg: float = 15.0
    """A plane whose normal is this close to world z is horizontal (floor, table top)."""
    floor_margin: float = 0.03
    """Voxels less than this above the floor plane (or below it) are floor."""
    floor_band: float = 0.12
    """Horizontal plane pieces this close (metres) to the floor's height are floor too (a
    real floor is not quite flat in the depth: distortion at range, pose errors)."""
    support_min_side: float = 1.5
    """A plane spanning at least this (metres) along its shorter in-plane axis and
    ``support_min_length`` along the longer one is room structure (floor, ceiling, wall)."""
    support_min_length: float = 2.2
    """See ``support_min_side``; larger than any object (a bed is about 2 m long)."""
    holding_height: float = 0.3
    """A horizontal plane above the floor holds objects when at least ``min_cluster_voxels``
    voxels lie up to this far above its own footprint (a table top)."""
    side_gap: float = 0.2
    side_depth: float = 0.15
    """A table top's rim has free space from ``side_gap`` to ``side_gap + side_depth`` below
    it (an apron may hang higher); a solid body's top face has its sides there."""
    max_side_fraction: float = 0.3
    """A horizontal plane whose rim has sides below it for more than this fraction is the top
    of a solid body (a mattress, a cabinet), which holds nothing."""
    min_held_height: float = 0.08
    """What a plane holds rises at least this far above it (a thinner layer is the plane's
    own depth noise)."""
    holding_min_voxels: int = 30
    """Voxels above a table top's footprint that make it a support."""
    stack_gap: float = 0.1
    """Clusters stacked closer than this (metres), one's footprint within the other's, are one
    object (a table top over its legs)."""
    min_cluster_voxels: int = 120
    """Clusters with fewer voxels are dropped."""
    min_extent: float = 0.15
    """Clusters whose largest extent is below this (metres) are dropped."""
    min_thickness: float = 0.05
    """Clusters thinner than this along their least principal axis or in height (metres) are
    flat (posters, rugs, wall or floor remnants) and dropped."""
    max_extent: float = 3.0
    """Clusters larger than this along any axis (metres) are room structure and dropped."""


@dataclass(frozen=True)
class CategoriseConfig:
    """Choosing a category with the prior: a short fit per candidate, scored by the posterior."""

    candidates: tuple[str, ...] = ()
    """Candidate categories; empty = every category the prior knows."""
    iterations: int = 30
    """Observation + prior iterations of each candidate's fit."""
    energy_weight: float = 1.0
    """Weight of the prior's energy against the final observation loss."""
    energy_t_range: tuple[int, int] = (200, 800)
    """Diffusion steps the energy is averaged over."""
    energy_steps: int = 8
    """Diffusion steps of the energy."""
    energy_noise: int = 2
    """Noise draws per step of the energy."""
    loss_batches: int = 4
    """Random ray batches the final observation loss is averaged over (same seed for all)."""
    max_views: int = 3
    """Views of the object used for the fits (evenly spread over those that see it)."""
    seed: int = 0
    """Seed of the energy's noise and the loss batches (shared by every candidate)."""


@dataclass(frozen=True)
class MaskConfig:
    """Where the instance masks come from, and how unlabelled objects get their prompt."""

    source: str = "auto"
    """Mask source in ``MASK_SOURCES``: auto (dataset masks where they exist, else
    geometric), dataset, geometric, folder."""
    folder: Path | None = None
    """The folder of the ``folder`` source (instance PNGs + labels.json, docs/formats.md)."""
    prompt: str | None = None
    """None: labels where the masks have them, else the prior's choice; "auto": the prior
    chooses for every object; any other text: that prompt for every object."""
    geometric: GeometricMaskConfig = field(default_factory=GeometricMaskConfig)
    """Settings of the geometric source."""
    categorise: CategoriseConfig = field(default_factory=CategoriseConfig)
    """Settings of the category choice (``prompt`` None or auto)."""


MaskSource = Callable[[list[RGBDFrame], MaskConfig], list[RGBDFrame]]
MASK_SOURCES: Registry = Registry("mask source")
"""Mask source name -> function (keyframes, MaskConfig) -> keyframes with instance masks."""


def with_masks(frame: RGBDFrame, mask: np.ndarray, labels: dict[int, str]) -> RGBDFrame:
    """A copy of ``frame`` with the instance mask ``mask``; labels of absent ids are left out."""
    present = set(np.unique(mask).tolist()) - {0}
    return dataclasses.replace(frame, instance_mask=mask.astype(np.int32),
                               instance_labels={k: v for k, v in labels.items() if k in present})


def has_masks(frames: list[RGBDFrame]) -> bool:
    """Whether any frame carries at least one instance."""
    return any(f.instance_mask is not None and f.instance_labels for f in frames)

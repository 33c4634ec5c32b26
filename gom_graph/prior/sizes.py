"""Category size statistics: the prior's knowledge of how large each category's objects are.

A 9-DoF pose's per-axis scale is the object's metric half-extents (the canonical box is
[-1, 1]^3), so a category's size distribution is a distribution over ``log_scale``. The shape
latent carries no proportions (each training shape is normalised per axis), so this is where the
prior says how deep a one-sided chair is. ``SizeDistribution`` is a per-axis log-normal fitted to
the training shapes' half-extents; its negative log-likelihood is the size term of the mapper's
prior modes (``MapperConfig.size_prior_weight``), and its mean is the typical size the mapping
benchmark gives the ICP initialisation for completing unseen extents
(``PoseInitConfig.category_half_extents``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping, Sequence

import numpy as np
import torch

from gom_graph.errors import InputError

STD_FLOOR = 0.05
"""Smallest per-axis standard deviation of log half-extents (5%): a category whose training
shapes all share one size along an axis must not pin that axis absolutely."""


@dataclass(frozen=True)
class SizeDistribution:
    """Per-axis log-normal distribution of an object's metric half-extents (x, y, z)."""

    mean_m: tuple[float, float, float]
    """Arithmetic mean half-extents, metres (the typical size)."""
    mean_log: tuple[float, float, float]
    """Mean of the log half-extents."""
    std_log: tuple[float, float, float]
    """Standard deviation of the log half-extents (at least ``STD_FLOOR``)."""

    def __post_init__(self) -> None:
        for name in ("mean_m", "mean_log", "std_log"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                raise InputError(f"SizeDistribution.{name} must be 3 finite values, got {value}")
        if min(self.mean_m) <= 0 or min(self.std_log) <= 0:
            raise InputError("SizeDistribution needs positive mean_m and std_log")

    @staticmethod
    def fit(half_extents: np.ndarray, std_floor: float = STD_FLOOR) -> "SizeDistribution":
        """Fit to (N, 3) positive metric half-extents (N >= 1)."""
        h = np.asarray(half_extents, dtype=np.float64).reshape(-1, 3)
        if len(h) == 0 or not np.all(np.isfinite(h)) or np.any(h <= 0):
            raise InputError("SizeDistribution.fit needs at least one row of positive, finite "
                             "half-extents")
        logs = np.log(h)
        std = np.maximum(logs.std(0), std_floor) if len(h) > 1 else np.full(3, std_floor)
        return SizeDistribution(tuple(float(v) for v in h.mean(0)),
                                tuple(float(v) for v in logs.mean(0)),
                                tuple(float(v) for v in std))

    def nll(self, log_scale: torch.Tensor, axes: torch.Tensor | None = None) -> torch.Tensor:
        """Negative log-likelihood (up to a constant) of ``log_scale`` (..., 3):
        ``0.5 * sum(((log_scale - mean_log) / std_log)^2)``, differentiable; ``axes`` (3,)
        weights the axes (e.g. 1 on the axes the views leave hidden, 0 elsewhere)."""
        mu = torch.as_tensor(self.mean_log, dtype=log_scale.dtype)
        sd = torch.as_tensor(self.std_log, dtype=log_scale.dtype)
        per_axis = 0.5 * ((log_scale - mu) / sd) ** 2
        if axes is not None:
            per_axis = per_axis * axes.to(log_scale.dtype)
        return per_axis.sum(-1)

    def to_state(self) -> dict:
        return {"mean_m": list(self.mean_m), "mean_log": list(self.mean_log),
                "std_log": list(self.std_log)}

    @staticmethod
    def from_state(state: Mapping) -> "SizeDistribution":
        return SizeDistribution(tuple(state["mean_m"]), tuple(state["mean_log"]),
                                tuple(state["std_log"]))


def fit_category_sizes(half_extents: Mapping[str, np.ndarray],
                       std_floor: float = STD_FLOOR) -> dict[str, SizeDistribution]:
    """One ``SizeDistribution`` per category from its shapes' (N, 3) half-extents."""
    return {c: SizeDistribution.fit(h, std_floor) for c, h in half_extents.items()}


def shape_sizes(categories: Sequence[str], seeds: Sequence[int],
                std_floor: float = STD_FLOOR) -> dict[str, SizeDistribution]:
    """Size distributions of the procedural shapes ``make_shape(category, seed)`` (the
    decoder's training shapes, as ``train_decoder`` returns them)."""
    from gom_graph.data.procedural import make_shape

    if len(categories) != len(seeds):
        raise InputError(f"{len(categories)} categories but {len(seeds)} seeds")
    extents: dict[str, list[np.ndarray]] = {}
    for category, seed in zip(categories, seeds):
        extents.setdefault(category, []).append(make_shape(category, int(seed)).half_extents_m)
    return fit_category_sizes({c: np.array(h) for c, h in extents.items()}, std_floor)


@lru_cache(maxsize=4)
def procedural_category_sizes(n_per_category: int = 120) -> dict[str, SizeDistribution]:
    """The size distributions of the procedural train split (the shapes the bundled decoder
    and prior were trained on), ``n_per_category`` shapes per category. Deterministic; cached
    because building the 840 default shapes takes several seconds (about 9 s on a loaded
    2-core machine). The shipped ``prior.pt`` stores the result, so loading it does not."""
    from gom_graph.data.procedural import CATEGORIES, split_seeds

    seeds = split_seeds("train", n_per_category)
    return shape_sizes([c for c in CATEGORIES for _ in seeds], seeds * len(CATEGORIES))

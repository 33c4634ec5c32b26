"""Where and at which noise level the prior steps act (pure functions).

Two ways to lower the variance and raise the relevance of a prior step, both off by default
unless the measured defaults in ``MapperConfig`` turn them on (docs/mapping.md):

- ``annealed_t_range``: the steps t of the prior gradient slide from the top of the configured
  range toward its bottom as the refinement proceeds: coarse structure first (large t), then
  finer corrections (small t), as in annealed score distillation.
- ``coverage_weights``: a weight per latent cell. Cells near many observed surface points are
  governed by the observations, so the prior's step there is damped to ``observed_weight``;
  cells nothing observed keep the full step, so the prior fills what the views do not show.
"""

from __future__ import annotations

import torch

from gom_graph.shape.field import LatentSpec


def annealed_t_range(t_range: tuple[int, int], anneal: float,
                     progress: float) -> tuple[int, int]:
    """The t window at ``progress`` in [0, 1] of a refinement.

    ``anneal`` in [0, 1): 0 keeps ``t_range``; otherwise the window, ``(1 - anneal)`` of the
    range wide, slides linearly from the top of the range (progress 0) to its bottom (1)."""
    lo, hi = t_range
    if anneal <= 0.0:
        return lo, hi
    span = hi - lo
    p = min(max(float(progress), 0.0), 1.0)
    start = lo + (1.0 - p) * anneal * span
    end = hi - p * anneal * span
    a, b = int(round(start)), int(round(end))
    return a, max(b, a + 1)


def cell_counts(points_obj: torch.Tensor, spec: LatentSpec) -> torch.Tensor:
    """Trilinear splat of canonical points (N, 3) onto the latent grid's nodes: (R, R, R)
    counts (each point adds 1 in total, over its 8 neighbouring nodes). Points outside the
    grid add nothing."""
    R, b = spec.resolution, spec.bound
    inside = (points_obj.abs() <= b).all(-1)
    g = ((points_obj[inside] + b) / (2 * b) * (R - 1)).clamp(0, R - 1 - 1e-4)
    i0 = torch.floor(g).long()
    f = g - i0.to(g.dtype)
    counts = torch.zeros(R ** 3, dtype=torch.float32)
    for dx in (0, 1):
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            wy = f[:, 1] if dy else 1 - f[:, 1]
            for dz in (0, 1):
                wz = f[:, 2] if dz else 1 - f[:, 2]
                idx = ((i0[:, 0] + dx) * R + (i0[:, 1] + dy)) * R + (i0[:, 2] + dz)
                counts.index_add_(0, idx, (wx * wy * wz).to(torch.float32))
    return counts.reshape(R, R, R)


def coverage_weights(points_obj: torch.Tensor, spec: LatentSpec,
                     observed_weight: float) -> torch.Tensor:
    """Per-value weights (D,) of the prior step for a flat latent laid out as (C, R, R, R).

    A node's coverage is its splatted point count over the count-weighted mean count of the
    nodes (so nodes that a point only grazes do not set the scale), clipped to [0, 1]; its weight is ``1 - (1 - observed_weight) * coverage``, the same for
    every channel. ``observed_weight = 1`` gives uniform weights."""
    if observed_weight >= 1.0 or len(points_obj) == 0:
        return torch.ones(spec.size)
    counts = cell_counts(points_obj.detach().to(torch.float32), spec).reshape(-1)
    total = float(counts.sum())
    if total <= 0.0:
        return torch.ones(spec.size)
    typical = float((counts ** 2).sum()) / total  # count-weighted mean: ignores sliver nodes
    coverage = (counts / typical).clamp(0.0, 1.0)
    weights = 1.0 - (1.0 - float(observed_weight)) * coverage
    return weights.repeat(spec.channels)

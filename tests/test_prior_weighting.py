"""Annealed t windows and per-cell prior weights of the mapper's prior step."""

import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.mapping.object_mapper import MapperConfig
from gom_graph.mapping.prior_weighting import annealed_t_range, cell_counts, coverage_weights
from gom_graph.shape.field import LatentSpec


def test_annealed_window_slides_from_top_to_bottom():
    assert annealed_t_range((200, 800), 0.0, 0.3) == (200, 800)
    assert annealed_t_range((200, 800), 0.5, 0.0) == (500, 800)
    assert annealed_t_range((200, 800), 0.5, 1.0) == (200, 500)
    lo, hi = annealed_t_range((200, 800), 0.5, 0.5)
    assert (lo, hi) == (350, 650)
    tops = [annealed_t_range((200, 800), 0.8, p)[1] for p in (0.0, 0.25, 0.5, 0.75, 1.0)]
    assert tops == sorted(tops, reverse=True) and all(t > 200 for t in tops)


def test_cell_counts_conserve_points_inside_the_grid():
    spec = LatentSpec(channels=2, resolution=6, bound=1.0)
    pts = torch.rand(500, 3) * 2.4 - 1.2  # some outside
    inside = int((pts.abs() <= 1.0).all(-1).sum())
    counts = cell_counts(pts, spec)
    assert counts.shape == (6, 6, 6)
    assert float(counts.sum()) == pytest.approx(inside, rel=1e-5)


def test_coverage_damps_observed_cells_only():
    spec = LatentSpec(channels=3, resolution=5, bound=1.0)
    pts = torch.tensor([[1.0, 1.0, 1.0]]).repeat(20, 1)  # all on the corner node (4, 4, 4)
    w = coverage_weights(pts, spec, observed_weight=0.2)
    assert w.shape == (spec.size,)
    grid = w.reshape(3, 5, 5, 5)
    assert torch.allclose(grid[:, 4, 4, 4], torch.full((3,), 0.2))
    assert float(grid[:, :4].min()) > 0.999  # a point on a node barely touches its neighbours
    assert torch.equal(coverage_weights(pts, spec, 1.0), torch.ones(spec.size))
    assert torch.equal(coverage_weights(torch.zeros(0, 3), spec, 0.2), torch.ones(spec.size))


@pytest.mark.parametrize("field,value", [("prior_t_anneal", 1.0), ("prior_t_anneal", -0.1),
                                         ("prior_observed_weight", 1.5),
                                         ("prior_gradient_weight", -1.0),
                                         ("prior_gradient_weight", float("nan"))])
def test_mapper_config_rejects_bad_prior_weighting(field, value):
    with pytest.raises(InputError, match=field):
        MapperConfig(**{field: value})


def test_mapper_config_overrides_reach_nested_sections():
    from gom_graph.config import with_overrides

    base = MapperConfig()
    cfg = with_overrides(base, ["prior_lr=0.05", "hypotheses.n_candidates=3",
                                "hypotheses.extent_factors=[0.7, 1.4]"])
    assert cfg.prior_lr == 0.05 and cfg.hypotheses.n_candidates == 3
    assert cfg.hypotheses.extent_factors == (0.7, 1.4)
    assert base.prior_lr != 0.05 and base.hypotheses.n_candidates == 1  # a copy
    with pytest.raises(InputError, match="unknown config key"):
        with_overrides(base, ["hypotheses.n_candidate=3"])

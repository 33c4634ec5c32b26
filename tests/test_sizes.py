"""Category size distributions (gom_graph.prior.sizes) and the mapper's size term."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.mapping.modes import get_mode
from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper
from gom_graph.prior.sizes import (STD_FLOOR, SizeDistribution, fit_category_sizes,
                                   procedural_category_sizes, shape_sizes)
from test_object_mapper import FAST, START
from test_initialisation import TRUE_POSE, GaussianTestPrior, scene, tiny_prior


def test_fit_is_a_log_normal_with_a_std_floor() -> None:
    h = np.array([[0.2, 0.5, 0.4], [0.4, 0.5, 0.4], [0.8, 0.5, 0.4]])
    d = SizeDistribution.fit(h)
    np.testing.assert_allclose(d.mean_m, h.mean(0))
    np.testing.assert_allclose(d.mean_log, np.log(h).mean(0))
    assert d.std_log[0] == pytest.approx(np.log(h[:, 0]).std())
    assert d.std_log[1] == d.std_log[2] == STD_FLOOR  # constant axes are not pinned
    single = SizeDistribution.fit(h[:1])
    assert single.std_log == (STD_FLOOR,) * 3


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.array([[0.1, -0.2, 0.3]]),
                                 np.array([[0.1, np.nan, 0.3]])])
def test_fit_rejects_bad_extents(bad) -> None:
    with pytest.raises(InputError):
        SizeDistribution.fit(bad)


def test_nll_is_zero_at_the_mean_and_pulls_towards_it() -> None:
    d = SizeDistribution((1.0, 1.0, 1.0), (0.0, math.log(0.5), 0.0), (0.1, 0.2, 0.1))
    at_mean = torch.tensor([0.0, math.log(0.5), 0.0])
    assert float(d.nll(at_mean)) == pytest.approx(0.0, abs=1e-12)
    x = torch.tensor([0.3, math.log(0.5) - 0.2, 0.0], requires_grad=True)
    d.nll(x).backward()
    assert float(d.nll(x.detach())) == pytest.approx(0.5 * (9.0 + 1.0))
    assert x.grad[0] > 0 and x.grad[1] < 0 and x.grad[2] == 0  # descent moves towards the mean


def test_state_round_trip() -> None:
    d = SizeDistribution((0.3, 0.2, 0.4), (-1.2, -1.6, -0.9), (0.1, 0.2, 0.3))
    assert SizeDistribution.from_state(d.to_state()) == d


def test_procedural_sizes_order_the_categories() -> None:
    sizes = procedural_category_sizes(6)
    assert sizes["bed"].mean_m[0] > sizes["chair"].mean_m[0]
    assert all(min(d.std_log) >= STD_FLOOR for d in sizes.values())
    again = shape_sizes(["bed"] * 6, list(range(6)))
    assert again["bed"] == sizes["bed"]
    with pytest.raises(InputError, match="seeds"):
        shape_sizes(["bed"], [0, 1])
    assert fit_category_sizes({"x": np.ones((2, 3))})["x"].mean_m == (1.0, 1.0, 1.0)


class SizedPrior(GaussianTestPrior):
    """The tiny test prior with a size distribution for "chair": the true half-extents."""

    def __init__(self, base: GaussianTestPrior, std_log: float) -> None:
        super().__init__(base.shape_model.decoder, base.means, base.std)
        scale = tuple(float(v) for v in TRUE_POSE.scale)
        self.sizes = {"chair": SizeDistribution(scale, tuple(math.log(v) for v in scale),
                                                (std_log,) * 3)}

    def size_distribution(self, prompt: str):
        return self.sizes.get(self.encode_prompt(prompt).category)


def test_the_size_term_applies_only_in_prior_modes_with_a_category() -> None:
    prior = SizedPrior(tiny_prior(), 0.05)
    on = ObjectMapper(prior, MapperConfig(size_prior_weight=1.0))
    assert on.size_term(get_mode("joint"), "a chair") is not None
    assert on.size_term(get_mode("joint"), "an object") is None
    assert on.size_term(get_mode("no-prior"), "a chair") is None
    everywhere = ObjectMapper(prior, MapperConfig(size_prior_weight=1.0, size_prior_everywhere=True))
    assert everywhere.size_term(get_mode("no-prior"), "a chair") is not None
    off = ObjectMapper(prior, MapperConfig())
    assert off.size_term(get_mode("joint"), "a chair") is None
    with pytest.raises(InputError, match="size_prior_weight"):
        MapperConfig(size_prior_weight=-1.0)


def test_a_strong_size_term_pulls_the_scale_to_the_category_size() -> None:
    """START is 20% too large on every axis; with a tight size distribution at the true size,
    joint ends much nearer the true scale than without it (same seed, same rays)."""
    obs = list(scene())
    prior = SizedPrior(tiny_prior(), 0.02)
    errors = {}
    for weight in (0.0, 10.0):
        mapper = ObjectMapper(prior, MapperConfig(**FAST, size_prior_weight=weight))
        mapped = mapper.map_object(obs, "a chair", mode="joint", init_pose=START)
        errors[weight] = float(np.abs(np.log(mapped.pose.scale / TRUE_POSE.scale)).mean())
    assert errors[10.0] < 0.5 * errors[0.0]
    assert errors[10.0] < 0.05


def test_hidden_axes_follow_the_cameras() -> None:
    from gom_graph.mapping.initialisation import PoseInitConfig, hidden_axes
    from gom_graph.types import ObjectPose

    pose = ObjectPose(np.eye(3), np.zeros(3), np.array([0.5, 0.3, 0.4]))
    config = PoseInitConfig()
    # cameras straight in front along +x: the x depth is hidden, the front face spans y
    front = np.array([[3.0, 0.0, 1.0], [3.0, 0.2, 1.0]])
    assert hidden_axes(pose, front, config) == [True, False, False]
    # cameras on both sides of x, and one seeing the side face: nothing hidden
    around = np.array([[3.0, 0.0, 1.0], [-3.0, 0.0, 1.0], [0.0, 3.0, 1.0]])
    assert hidden_axes(pose, around, config) == [False, False, False]


def test_the_hidden_axes_size_term_leaves_seen_axes_alone() -> None:
    obs = list(scene())  # three views around the chair: no hidden axis
    prior = SizedPrior(tiny_prior(), 0.02)
    mapper = ObjectMapper(prior, MapperConfig(**FAST, size_prior_weight=10.0,
                                              size_prior_axes="hidden"))
    batch = mapper.prepare(obs)
    state = mapper.initialise(batch, "a chair")
    assert mapper.size_term(get_mode("joint"), "a chair", state, batch) is None
    with pytest.raises(InputError, match="size_prior_axes"):
        MapperConfig(size_prior_axes="some")


def test_the_shipped_prior_carries_its_training_sizes() -> None:
    from gom_graph.prior.bundled import BundledPrior

    prior = BundledPrior.load()
    assert set(prior.category_sizes) == set(prior.categories)
    bed = prior.size_distribution("a bed")
    assert bed is not None and bed.mean_m[0] > prior.size_distribution("a chair").mean_m[0]
    assert prior.size_distribution("an object") is None

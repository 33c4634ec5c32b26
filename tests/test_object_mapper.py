"""The per-object mapper end to end, every mode, on the tiny synthetic scene.

The scene and the test prior live in tests/test_initialisation.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.mapping.modes import MODES, Interleaved, Sequential
from gom_graph.mapping.object_mapper import (MapperConfig, ObjectMapper, ObjectState,
                                             step_size_factor)
from gom_graph.results import MappedObject
from gom_graph.shape.renderer import RenderConfig
from gom_graph.types import ObjectPose
from test_initialisation import TRUE_POSE, scene, tiny_prior

FAST = dict(iterations=24, rays_per_iteration=96, points_per_iteration=64, mesh_resolution=20,
            render=RenderConfig(n_samples=16), lr=0.05, translation_lr=0.01, scale_lr=0.02)
# a start 6 cm / 0.15 rad / 20% off the truth, so every mode has something to fix
START = ObjectPose(TRUE_POSE.R_world_obj @ np.array([[math.cos(0.15), -math.sin(0.15), 0],
                                                     [math.sin(0.15), math.cos(0.15), 0],
                                                     [0, 0, 1]]),
                   TRUE_POSE.t_world_obj + np.array([0.05, -0.03, 0.0]), TRUE_POSE.scale * 1.2)


class RecordingSink:
    def __init__(self) -> None:
        self.scalars: dict[str, list[tuple[int, float]]] = {}
        self.objects: list[MappedObject] = []

    def log_scalar(self, name: str, value: float, iteration: int) -> None:
        self.scalars.setdefault(name, []).append((iteration, value))

    def log_object(self, obj: MappedObject) -> None:
        self.objects.append(obj)

    def log_frame(self, frame, T_world_cam) -> None:
        pass

    def log_trajectory(self, positions_world) -> None:
        pass

    def close(self) -> None:
        pass


def fixed_loss(mapper: ObjectMapper, state: ObjectState, batch) -> float:
    """Total loss of one fixed (seeded) batch of rays, to compare states fairly."""
    points = torch.as_tensor(batch.points_world, dtype=torch.float32)
    with torch.no_grad():
        terms = mapper.observation_losses(state, batch, points, torch.Generator().manual_seed(7))
        return float(mapper.total_loss(terms))


@pytest.mark.parametrize("mode", sorted(MODES))
def test_every_mode_runs_and_reduces_the_loss(mode: str) -> None:
    prior = tiny_prior()
    sink = RecordingSink()
    mapper = ObjectMapper(prior, MapperConfig(**FAST), sink)
    batch = mapper.prepare(list(scene()))
    mapped = mapper.map_object(batch, "a chair", mode=mode, object_id=3, init_pose=START)

    assert isinstance(mapped, MappedObject) and mapped.object_id == 3
    assert mapped.category == "chair" and mapped.prompt == "a chair"
    assert mapped.latent.shape == prior.latent_spec.shape
    assert torch.isfinite(mapped.latent).all()
    assert np.all(np.isfinite(mapped.pose.t_world_obj)) and np.all(mapped.pose.scale > 0)
    assert np.allclose(mapped.pose.R_world_obj.T @ mapped.pose.R_world_obj, np.eye(3), atol=1e-6)
    assert mapped.observed_frames == [0, 1, 2]
    iterations = round(MODES[mode].iteration_scale * FAST["iterations"])
    assert len(mapped.loss_history) == iterations
    assert all(np.isfinite(mapped.loss_history))
    assert sink.objects == [mapped]
    assert len(sink.scalars["objects/3/loss/total"]) == iterations
    if MODES[mode].prior_step is not None:
        assert len(sink.scalars["objects/3/prior/delta_norm"]) == FAST["iterations"] // 2

    start = mapper.with_detail(ObjectState.from_pose(
        START, mapper._initial_latent("a chair", MODES[mode].latent_init or "mean")), MODES[mode].base)
    end = mapper.state_of(mapped)
    assert fixed_loss(mapper, end, batch) < 0.9 * fixed_loss(mapper, start, batch)
    # the pose moved toward the truth (modes that refine it)
    assert not MODES[mode].optimise_pose or (np.linalg.norm(mapped.pose.t_world_obj - TRUE_POSE.t_world_obj)
            < np.linalg.norm(START.t_world_obj - TRUE_POSE.t_world_obj))


def test_mesh_is_in_world_coordinates() -> None:
    mapper = ObjectMapper(tiny_prior(), MapperConfig(**{**FAST, "iterations": 2}))
    mapped = mapper.map_object(list(scene()), "a chair", mode="no-prior", init_pose=TRUE_POSE)
    assert mapped.mesh_world is not None
    lo, hi = mapped.mesh_world.bounds
    box = TRUE_POSE.box_corners()
    assert np.all(lo > box.min(0) - 0.1) and np.all(hi < box.max(0) + 0.1)
    # the same field meshed again: identical at the mapper's resolution, finer at a higher one
    again = mapper.world_mesh_of(mapped)
    assert np.array_equal(again.vertices, mapped.mesh_world.vertices)
    finer = mapper.world_mesh_of(mapped, 2 * FAST["mesh_resolution"])
    assert len(finer.vertices) > 2 * len(mapped.mesh_world.vertices)
    assert np.all(finer.bounds[0] > box.min(0) - 0.1) and np.all(finer.bounds[1] < box.max(0) + 0.1)


def test_colour_errors_split_the_error_by_the_rays_the_map_covers() -> None:
    from dataclasses import replace

    mapper = ObjectMapper(tiny_prior(), MapperConfig(**{**FAST, "iterations": 2}))
    views = list(scene())
    mapped = mapper.map_object(views[:2], "a chair", mode="no-prior", init_pose=TRUE_POSE)
    held = views[2:]
    split = mapper.colour_errors(mapped, held)
    assert split.mean == pytest.approx(mapper.colour_error(mapped, held))
    assert 0.0 <= split.miss_share < 0.5 and 0.0 <= split.on_hits <= 1.0
    # the uncovered rays' part and the covered rays' mean make up the whole
    assert split.mean == pytest.approx(split.from_misses + (1 - split.miss_share) * split.on_hits,
                                       abs=1e-6)
    # moved 5 m away, the map covers no mask ray: every ray renders black, all of it misses
    away = replace(mapped, pose=ObjectPose(mapped.pose.R_world_obj,
                                           mapped.pose.t_world_obj + np.array([5.0, 0.0, 0.0]),
                                           mapped.pose.scale))
    gone = mapper.colour_errors(away, held)
    assert gone.miss_share == 1.0 and math.isnan(gone.on_hits)
    assert gone.from_misses == pytest.approx(gone.mean) and gone.mean > split.mean


def test_refine_without_pose_keeps_the_pose_and_moves_the_shape() -> None:
    prior = tiny_prior()
    mapper = ObjectMapper(prior, MapperConfig(**FAST))
    state = ObjectState.from_pose(START, prior.mean_latent("table"))
    new, history = mapper.refine(state, list(scene()), "a chair", iterations=6,
                                 optimise_pose=False, mode="joint")
    assert len(history) == 6
    assert torch.equal(new.t, state.t) and torch.equal(new.log_scale, state.log_scale)
    assert not torch.equal(new.z, state.z)
    assert new.z.requires_grad is False


def test_prior_steps_pull_toward_the_prompt_mean() -> None:
    prior = tiny_prior()
    mapper = ObjectMapper(prior, MapperConfig(**FAST, prior_lr=0.2))
    state = ObjectState.from_pose(TRUE_POSE, prior.mean_latent("table"))
    new, _ = mapper.refine(state, list(scene()), "a chair", iterations=20, mode="diffuse-then-optimize",
                           optimise_pose=False)
    chair = prior.mean_latent("chair")
    # 10 prior steps then observation steps: the latent ends much closer to the chair mean
    assert (new.z - chair).norm() < 0.7 * (state.z - chair).norm()


def test_a_prompt_without_condition_takes_the_unconditional_step_size() -> None:
    from gom_graph.mapping.object_mapper import prior_step_size
    from gom_graph.prior.base import Condition

    config = MapperConfig(prior_lr=0.12, prior_lr_unconditional=0.03)
    assert prior_step_size(config, Condition("a chair", torch.ones(3), "chair")) == 0.12
    assert prior_step_size(config, Condition("a chair", None, "chair")) == 0.12
    assert prior_step_size(config, Condition("a red mug", torch.ones(3), None)) == 0.12  # Shap-E
    assert prior_step_size(config, Condition("an object", None, None)) == 0.03
    prior = tiny_prior()
    state = ObjectState.from_pose(TRUE_POSE, prior.mean_latent("table"))
    moved = {}
    for lr in (0.0, 0.2):
        cfg = MapperConfig(**FAST, prior_lr=0.0, prior_lr_unconditional=lr)
        moved[lr], _ = ObjectMapper(prior, cfg).refine(
            state, list(scene()), "an object", iterations=8, mode="diffuse-then-optimize",
            optimise_pose=False)
    # only the unconditional step size moves the latent of an unconditioned prompt's prior steps
    assert not torch.equal(moved[0.0].z, moved[0.2].z)


def test_prior_gradient_mode_moves_the_latent_through_adam() -> None:
    prior = tiny_prior()
    silent = dict(depth_weight=0.0, colour_weight=0.0, silhouette_weight=0.0, miss_weight=0.0,
                  points_weight=0.0)  # no observation gradient: only the prior moves z
    state = ObjectState.from_pose(TRUE_POSE, prior.mean_latent("table"))
    chair = prior.mean_latent("chair")
    moved = {}
    for weight in (0.0, 1.0):
        config = MapperConfig(**{**FAST, **silent}, prior_lr=0.0, prior_gradient_weight=weight)
        moved[weight], _ = ObjectMapper(prior, config).refine(
            state, list(scene()), "a chair", iterations=20, optimise_pose=False, mode="joint")
    # a plain step of size 0 leaves z alone; the same Delta fed to Adam pulls z to the chair
    assert torch.equal(moved[0.0].z, state.z)
    assert (moved[1.0].z - chair).norm() < 0.9 * (state.z - chair).norm()


def test_prior_gradient_mode_keeps_plain_steps_where_no_observation_step_follows() -> None:
    prior = tiny_prior()
    config = MapperConfig(**FAST, prior_lr=0.2, prior_gradient_weight=1.0)
    state = ObjectState.from_pose(TRUE_POSE, prior.mean_latent("table"))
    new, _ = ObjectMapper(prior, config).refine(state, list(scene()), "a chair", iterations=20,
                                                mode="optimize-then-diffuse",
                                                optimise_pose=False)
    chair = prior.mean_latent("chair")
    # the 10 prior steps after the observation steps still act, as plain steps
    assert (new.z - chair).norm() < 0.7 * (state.z - chair).norm()


def test_schedules_order_the_steps() -> None:
    assert [s.prior for s in Interleaved().plan(4, 2)] == [False, True, False, True]
    plan = Sequential(prior_first=False).plan(4, 2)
    assert [(s.observe, s.prior) for s in plan] == [(True, False)] * 4 + [(False, True)] * 2
    plan = Sequential(prior_first=True).plan(4, 2)
    assert [(s.observe, s.prior) for s in plan] == [(False, True)] * 2 + [(True, False)] * 4


def test_refinement_is_deterministic() -> None:
    mapper = ObjectMapper(tiny_prior(), MapperConfig(**{**FAST, "iterations": 4}))
    a = mapper.map_object(list(scene()), "a chair", init_pose=START)
    b = mapper.map_object(list(scene()), "a chair", init_pose=START)
    assert a.loss_history == b.loss_history
    assert torch.equal(a.latent, b.latent)


def test_bad_names_raise_input_errors() -> None:
    mapper = ObjectMapper(tiny_prior(), MapperConfig(**FAST))
    with pytest.raises(InputError, match="unknown mapping mode"):
        mapper.map_object(list(scene()), "a chair", mode="nope", init_pose=START)
    with pytest.raises(InputError, match="init_latent"):
        MapperConfig(init_latent="zeros")
    with pytest.raises(InputError):
        mapper.map_object([], "a chair")


def test_gaussian_latent_init_has_the_latent_shape() -> None:
    prior = tiny_prior()
    mapper = ObjectMapper(prior, MapperConfig(**{**FAST, "iterations": 2}, init_latent="gaussian"))
    state = mapper.initialise(list(scene()), "a chair")
    assert state.z.shape == (prior.latent_spec.size,)
    assert not torch.allclose(state.z, prior.mean_latent("chair"))


def test_step_size_factor_falls_along_a_half_cosine() -> None:
    assert step_size_factor(0.1, 0.0) == 1.0
    assert step_size_factor(0.1, 1.0) == pytest.approx(0.1)
    assert step_size_factor(0.1, 0.5) == pytest.approx(0.55)
    values = [step_size_factor(0.2, p) for p in np.linspace(0, 1, 11)]
    assert all(a > b for a, b in zip(values, values[1:]))
    assert all(step_size_factor(1.0, p) == 1.0 for p in np.linspace(0, 1, 11))
    with pytest.raises(InputError, match="lr_final_fraction"):
        MapperConfig(lr_final_fraction=0.0)


def test_each_refinement_lowers_its_step_sizes_to_the_final_fraction(monkeypatch) -> None:
    prior = tiny_prior()
    mapper = ObjectMapper(prior, MapperConfig(**FAST, lr_final_fraction=0.1))
    seen: list[list[float]] = []
    step = ObjectMapper._observation_step

    def recording(self, state, batch, points, optimiser, *args, **kwargs):
        seen.append([g["lr"] for g in optimiser.param_groups])
        return step(self, state, batch, points, optimiser, *args, **kwargs)

    monkeypatch.setattr(ObjectMapper, "_observation_step", recording)
    state = ObjectState.from_pose(START, prior.mean_latent("table"))
    mapper.refine(state, list(scene()), "a chair", iterations=9, mode="no-prior")
    first, last = np.array(seen[0]), np.array(seen[-1])
    assert len(seen) == 9
    assert first[0] == FAST["lr"] and first[-1] == FAST["scale_lr"]
    np.testing.assert_allclose(last, 0.1 * first)
    assert all(a[0] > b[0] for a, b in zip(seen, seen[1:]))


def test_stratified_samples_change_the_refinement_and_stay_deterministic() -> None:
    prior = tiny_prior()
    runs = [ObjectMapper(prior, MapperConfig(**{**FAST, "iterations": 4}, stratified_samples=s))
            .map_object(list(scene()), "a chair", init_pose=START) for s in (True, True, False)]
    assert runs[0].loss_history == runs[1].loss_history
    assert runs[0].loss_history != runs[2].loss_history

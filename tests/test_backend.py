"""Back-end: a small graph with perturbed cameras and objects converges to the truth; iSAM2
stays determinate for an object seen once; the host object layer adds, replaces and reports;
the one refinement entry point passes prompts, mode and iteration offsets."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import torch

from gom_graph.geometry import so3_log
from gom_graph.errors import InputError
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.graph.step_check import StepCheckConfig
from gom_graph.graph.batch import map_sequence
from gom_graph.graph.incremental import IncrementalMapper, isam2_params, map_incremental
from gom_graph.graph.object_layer import ObjectLayer
from gom_graph.graph.objects import ObjectRecord, default_refiner
from gom_graph.graph.odometry_noise import step_noise_models
from gom_graph.graph.refinement import Refinement
from gom_graph.graph.association import AssociationConfig
from gom_graph.factors.rendering import RenderFactorConfig
from gom_graph.testing import AnalyticPrior, AnalyticState, StaticMapper, default_scene
from gom_graph.viz.sink import NullSink


class PerturbedTruthMapper(StaticMapper):
    """Initialises each object at its true pose moved by a fixed perturbation (the test knows the
    answer; a real mapper would start from ICP)."""

    def __init__(self, prior, objects, rot=0.08, trans=0.06, log_scale=0.12, prompts=None) -> None:
        super().__init__(prior)
        self.objects = {o.label: o for o in objects}
        self.by_prompt = {**self.objects, **{p: self.objects[c] for c, p in (prompts or {}).items()}}
        self.delta = (rot, trans, log_scale)

    def initialise(self, observations, prompt):
        o = self.by_prompt[prompt]
        rot, trans, ls = self.delta
        T = gtsam.Pose3(o.pose.rigid()).compose(gtsam.Pose3.Expmap(np.r_[rot, -rot, rot / 2, trans, trans, -trans]))
        as_t = lambda x: torch.tensor(np.array(x, dtype=np.float64))  # noqa: E731
        return AnalyticState(self.prior.mean_latent(prompt), as_t(T.translation()),
                             as_t(so3_log(T.rotation().matrix())), as_t(o.pose.log_scale + ls))


def _odometry(frames, sigma_rot=0.01, sigma_trans=0.03, seed=0):
    rng = np.random.default_rng(seed)
    out = [frames[0].T_world_cam]
    for f in frames[1:]:
        noise = gtsam.Pose3.Expmap(np.r_[rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_trans, 3)])
        out.append(f.T_world_cam @ noise.matrix())
    return out


def _pose_errors(obj, truth):
    dt = np.linalg.norm(obj.pose.t_world_obj - truth.pose.t_world_obj)
    dr = np.degrees(np.linalg.norm(so3_log(obj.pose.R_world_obj.T @ truth.pose.R_world_obj)))
    ds = np.abs(np.log(obj.pose.scale / truth.pose.scale)).max()
    return dt, dr, ds


@pytest.mark.parametrize("residual_model", ["surface", "volume", "window"])
def test_map_sequence_converges_to_the_truth(residual_model):
    frames, objects = default_scene(n_cameras=3, n_objects=2, width=128, height=96)
    prior = AnalyticPrior()
    mapper = PerturbedTruthMapper(prior, objects)
    odometry = _odometry(frames)
    config = BackendConfig(rounds=2, refine_iterations=5, association=AssociationConfig(min_frames=2),
                           factor=RenderFactorConfig(residual_model=residual_model))
    result = map_sequence(frames, odometry, (0.01, 0.03), prior, config, mapper=mapper)
    assert len(result.objects) == 2
    assert mapper.refine_calls >= 2, "latents are refined in every round"
    for obj in result.objects:
        truth = mapper.objects[obj.category]
        dt, dr, ds = _pose_errors(obj, truth)
        assert dt < 0.015, f"{obj.category}: translation off by {dt:.3f} m"
        assert dr < 2.5, f"{obj.category}: rotation off by {dr:.2f} deg"
        assert ds < 0.05, f"{obj.category}: log-scale off by {ds:.3f}"
        assert obj.pose_covariance.shape == (9, 9)
        assert np.all(np.linalg.eigvalsh(obj.pose_covariance) > 0)
        assert obj.observed_frames == [0, 1, 2]
    initial = max(np.linalg.norm(T[:3, 3] - f.T_world_cam[:3, 3]) for T, f in zip(odometry, frames))
    final = max(np.linalg.norm(result.T_world_cam[f.index][:3, 3] - f.T_world_cam[:3, 3]) for f in frames)
    assert final < 0.6 * initial and final < 0.025, (initial, final)
    assert result.stats["graph_error"] < result.stats["graph_error_initial"]


def test_incremental_single_view_object_is_determinate():
    frames, objects = default_scene(n_cameras=3, n_objects=1, width=128, height=96)
    prior = AnalyticPrior()
    mapper = PerturbedTruthMapper(prior, objects)
    config = BackendConfig(association=AssociationConfig(min_frames=1), refine_every=2,
                           refine_iterations=3)
    inc = IncrementalMapper(prior, config, mapper=mapper, odometry_noise=(0.01, 0.03))
    odometry = _odometry(frames)
    inc.add_frame(frames[0], odometry[0])  # the object is seen once: weak priors hold it
    cov = inc.covariance(1)
    assert cov.shape == (9, 9) and np.all(np.isfinite(cov))
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    for f, T in zip(frames[1:], odometry[1:]):
        inc.add_frame(f, T)
    assert mapper.refine_calls == 1, "refine_every=2 refines after the second frame"
    result = inc.estimate()
    dt, dr, ds = _pose_errors(result.objects[0], objects[0])
    assert dt < 0.02 and dr < 3.0 and ds < 0.06, (dt, dr, ds)
    assert np.trace(inc.covariance(1)) < np.trace(cov), "more views, less uncertainty"
    assert sorted(result.T_world_cam) == [0, 1, 2]


def test_host_plugin_adds_values_and_replaces_factors():
    frames, objects = default_scene(n_cameras=2, n_objects=2)
    prior = AnalyticPrior()
    mapper = PerturbedTruthMapper(prior, objects)
    layer = ObjectLayer(prior, mapper=mapper)
    isam = gtsam.ISAM2(isam2_params())
    host_keys = [gtsam.symbol("k", 100 + i) for i in range(len(frames))]  # the host's own keys
    for i, (key, f) in enumerate(zip(host_keys, frames)):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(key, gtsam.Pose3(f.T_world_cam))
        graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(f.T_world_cam),
                                         gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
        n_host = graph.size()
        update = layer.add_keyframe(key, f, f.T_world_cam)
        assert all(not values.exists(k) for k in update.values.keys())
        graph.push_back(update.factors)
        values.insert(update.values)
        result = isam.update(graph, values)
        layer.commit(update, list(result.getNewFactorsIndices())[n_host:])
    assert set(layer.objects) == {1, 2}
    n_before = isam.getFactorsUnsafe().nrFactors()
    old = list(layer.objects[1].factor_indices)
    refresh = layer.refine(isam.calculateEstimate(), iterations=2, object_ids=[1])
    assert refresh.remove_indices == old and refresh.factors.size() == len(old)
    result = isam.update(refresh.factors, gtsam.Values(), refresh.remove_indices)
    layer.commit(refresh, list(result.getNewFactorsIndices()))
    assert isam.getFactorsUnsafe().nrFactors() == n_before
    estimate = isam.calculateEstimate()
    mapped = {o.object_id: o for o in layer.mapped_objects(estimate, isam)}
    for object_id, obj in mapped.items():
        truth = mapper.objects[obj.category]
        dt, _, _ = _pose_errors(obj, truth)
        assert dt < 0.05
        assert obj.pose_covariance.shape == (9, 9)


def test_map_sequence_with_the_object_mapper_and_a_learned_decoder():
    """End to end with the package's ObjectMapper (ICP initialisation, latent refinement) and a
    small decoder fitted to a chair (the test prior of test_initialisation)."""
    from gom_graph.mapping.object_mapper import MapperConfig
    from gom_graph.shape.renderer import RenderConfig
    from test_initialisation import TRUE_POSE, scene, tiny_prior

    frames = [o.frame for o in scene()]
    prior = tiny_prior()
    fast = MapperConfig(iterations=24, rays_per_iteration=96, points_per_iteration=64,
                        mesh_resolution=20, render=RenderConfig(n_samples=16), lr=0.05,
                        translation_lr=0.01, scale_lr=0.02)
    config = BackendConfig(rounds=2, refine_iterations=6)
    refinement = Refinement(default_refiner(prior, NullSink(), fast))
    assert refinement.mapper_config is fast and refinement.mesh_resolution() == 20
    result = map_sequence(frames, [f.T_world_cam for f in frames], (0.01, 0.02), prior, config,
                          refinement=refinement)
    assert len(result.objects) == 1
    obj = result.objects[0]
    assert obj.category == "chair" and obj.latent.shape == prior.latent_spec.shape
    assert obj.mesh_world is not None, "meshes at the mapper's resolution"
    assert len(obj.loss_history) > 0, "the latent was refined"
    assert np.linalg.norm(obj.pose.t_world_obj - TRUE_POSE.t_world_obj) < 0.02
    assert np.abs(np.log(obj.pose.scale / TRUE_POSE.scale)).max() < 0.15
    assert obj.pose_covariance.shape == (9, 9)
    assert result.stats["graph_error"] < result.stats["graph_error_initial"]


class RecordingMapper:
    """A mapper with ObjectMapper's keywords that records every call."""

    def __init__(self) -> None:
        self.calls = []

    def initialise(self, observations, prompt, mode="joint"):
        self.calls.append(("init", prompt, mode))
        return "state"

    def refine(self, state, observations, prompt, iterations, optimise_pose=True, mode="joint",
               object_id=0, start_iteration=0):
        self.calls.append((prompt, iterations, mode, object_id, start_iteration, optimise_pose))
        return f"{state}+", [1.0] * iterations


def test_refinement_passes_prompts_mode_and_iteration_offsets():
    mapper = RecordingMapper()
    refinement = Refinement(mapper, prompts={"chair": "a wooden chair"}, mode="no-prior")
    assert refinement.initialise([], "chair") == "state"
    records = [ObjectRecord(3, "chair", "state"), ObjectRecord(5, "table", "s")]
    refinement.refine(records, [[], []], iterations=4, round_index=0)
    refinement.refine(records[:1], [[]], iterations=4, round_index=1)
    refinement.refine(records, [[], []], iterations=0, round_index=2)  # skipped
    assert mapper.calls == [("init", "a wooden chair", "no-prior"),
                            ("a wooden chair", 4, "no-prior", 3, 0, False),
                            ("table", 4, "no-prior", 5, 0, False),
                            ("a wooden chair", 4, "no-prior", 3, 4, False)]
    assert records[0].state == "state++" and records[0].losses == [1.0] * 8
    assert refinement.prompt_of("sofa") == "sofa"
    with pytest.raises(InputError, match="observation lists"):
        refinement.refine(records, [[]], iterations=1, round_index=0)
    with pytest.raises(InputError, match="WorkerSpec"):
        Refinement(mapper, executor=object())


def test_refinement_on_an_executor_keeps_a_failed_object_and_logs_losses():
    from gom_graph.executor import LocalExecutor, TaskResult

    class HalfFailing(LocalExecutor):
        def map_objects(self, spec, tasks):
            self.tasks = list(tasks)
            return [TaskResult(t.object_id, ("new", [2.0, 1.0])) if t.object_id == 1
                    else TaskResult(t.object_id, error="boom") for t in tasks]

    class Sink(NullSink):
        scalars = []

        def log_scalar(self, name, value, iteration):
            self.scalars.append((name, value, iteration))

    executor, sink = HalfFailing(), Sink()
    refinement = Refinement(RecordingMapper(), prompts={"chair": "a chair"}, mode="joint",
                            executor=executor, spec="spec", base_seed=7, sink=sink)
    records = [ObjectRecord(1, "chair", "old"), ObjectRecord(2, "table", "old")]
    refinement.refine(records, [["o1"], ["o2"]], iterations=2, round_index=3)
    assert [r.state for r in records] == ["new", "old"]
    assert records[0].losses == [2.0, 1.0] and records[1].losses == []
    job = executor.tasks[0].payload
    assert (job.prompt, job.mode, job.start_iteration, job.observations) == ("a chair", "joint", 6, ["o1"])
    assert executor.tasks[0].seed != executor.tasks[1].seed
    assert sink.scalars == [("objects/1/loss", 2.0, 6), ("objects/1/loss", 1.0, 7)]


def test_map_incremental_matches_the_batch_contract():
    frames, objects = default_scene(n_cameras=3, n_objects=2, width=128, height=96)
    prior = AnalyticPrior()
    prompts = {objects[0].label: "a prompt"}
    mapper = PerturbedTruthMapper(prior, objects, prompts=prompts)
    config = BackendConfig(incremental=True, refine_every=3, refine_iterations=2,
                           mesh_resolution=0, association=AssociationConfig(min_frames=1))
    refinement = Refinement(mapper, prompts=prompts)
    steps = [np.diag([1e-4] * 3 + [9e-4] * 3)] * (len(frames) - 1)  # per-step covariances
    result = map_incremental(frames, _odometry(frames), steps, prior, config,
                             refinement=refinement)
    assert sorted(result.T_world_cam) == sorted(result.timestamps) == [0, 1, 2]
    assert len(result.objects) == 2 and mapper.refine_calls == 2  # both objects, after frame 3
    prompts = {o.category: o.prompt for o in result.objects}
    assert prompts == {objects[0].label: "a prompt", objects[1].label: objects[1].label}
    for obj in result.objects:
        dt, dr, _ = _pose_errors(obj, mapper.objects[obj.category])
        assert dt < 0.03 and dr < 4.0, (obj.category, dt, dr)
        assert obj.pose_covariance.shape == (9, 9) and obj.mesh_world is None
    assert result.stats["frames"] == 3 and result.stats["graph_error"] >= 0
    with pytest.raises(InputError, match="mapper or a refinement"):
        map_sequence(frames, _odometry(frames), None, prior, config, mapper=mapper,
                     refinement=refinement)


def test_odometry_noise_is_shared_or_per_step():
    shared = step_noise_models((0.01, 0.03), 2)
    assert len(shared) == 2 and shared[0] is shared[1]
    np.testing.assert_allclose(shared[0].sigmas(), [0.01] * 3 + [0.03] * 3)
    cov = np.diag([1e-4] * 3 + [9e-4] * 3)
    per_step = step_noise_models([cov, 4 * cov], 2)
    np.testing.assert_allclose(per_step[1].covariance(), 4 * cov, rtol=1e-9)
    with pytest.raises(InputError, match="for 2 steps"):
        step_noise_models([cov], 2)
    with pytest.raises(InputError, match="positive definite"):
        step_noise_models([cov, -cov], 2)


def test_graph_never_makes_near_perfect_odometry_clearly_worse():
    """Odometry 1-2 mm per step (honest covariances), objects started 6 cm / 5 deg off: the
    graph's cameras end at most 10 % (+0.5 mm) further from the truth than the odometry's."""
    frames, objects = default_scene(n_cameras=5, n_objects=2, width=128, height=96)
    prior = AnalyticPrior()
    mapper = PerturbedTruthMapper(prior, objects)
    rng = np.random.default_rng(4)
    sigma_rot, sigma_trans = np.radians(0.05), 0.0015
    odometry = [frames[0].T_world_cam]
    for prev, cur in zip(frames[:-1], frames[1:]):
        step = np.linalg.inv(prev.T_world_cam) @ cur.T_world_cam
        noise = gtsam.Pose3.Expmap(np.r_[rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_trans, 3)])
        odometry.append(odometry[-1] @ step @ noise.matrix())
    config = BackendConfig(rounds=2, refine_iterations=3, association=AssociationConfig(min_frames=2))
    result = map_sequence(frames, odometry, (sigma_rot, sigma_trans), prior, config, mapper=mapper)
    assert len(result.objects) == 2

    def error(poses) -> float:
        return float(np.mean([np.linalg.norm(T[:3, 3] - f.T_world_cam[:3, 3])
                              for T, f in zip(poses, frames)]))

    before = error(odometry)
    after = error([result.T_world_cam[f.index] for f in frames])
    assert before > 0.001, "the odometry must have some error for the test to mean anything"
    assert after <= 1.10 * before + 0.0005, (before, after)


def test_a_solve_that_moves_cameras_implausibly_far_is_not_taken():
    """``max_camera_correction`` below the corrections the solve wants: the initial cameras
    (here the odometry: the step check, which would start from its own, is off) are kept."""
    frames, objects = default_scene(n_cameras=3, n_objects=1, width=128, height=96)
    prior = AnalyticPrior()
    odometry = _odometry(frames)
    config = BackendConfig(rounds=2, refine_iterations=1, association=AssociationConfig(min_frames=2),
                           max_camera_correction=1e-4, step_check=StepCheckConfig(enabled=False))
    result = map_sequence(frames, odometry, (0.01, 0.03), prior, config,
                          mapper=PerturbedTruthMapper(prior, objects))
    assert result.stats["solves_rejected"] >= 1
    for f, T in zip(frames, odometry):
        np.testing.assert_allclose(result.T_world_cam[f.index], T, atol=1e-9)
    free = map_sequence(frames, odometry, (0.01, 0.03), prior,
                        BackendConfig(rounds=1, refine_iterations=1,
                                      association=AssociationConfig(min_frames=2)),
                        mapper=PerturbedTruthMapper(prior, objects))
    assert free.stats["solves_rejected"] == 0
    assert max(np.linalg.norm(free.T_world_cam[f.index][:3, 3] - T[:3, 3])
               for f, T in zip(frames, odometry)) > 1e-4, "the unconstrained solve does move"


def test_object_priors_scale_with_the_observation_weight():
    """The weight sets objects against the odometry: an object's priors scale with it, so their
    strength against the object's own observations does not change."""
    from gom_graph.graph.objects import ObjectPriorConfig, object_prior_factors, object_values

    state = AnalyticState(z=torch.ones(3), t=torch.tensor([1.0, 0.5, 0.3]),
                          rotvec=torch.tensor([0.1, -0.05, 0.4]), log_scale=torch.zeros(3))
    record = ObjectRecord(1, "chair", state)
    values = object_values(record)
    moved = gtsam.Values()
    moved.insert(record.pose_key, values.atPose3(record.pose_key).retract(
        np.array([0.1, 0.05, -0.02, 0.2, -0.1, 0.05])))
    moved.insert(record.scale_key, values.atVector(record.scale_key) + 0.1)
    errors = [object_prior_factors(record, ObjectPriorConfig(), weight=w).error(moved)
              for w in (1.0, 0.1)]
    assert errors[0] > 0
    assert errors[1] == pytest.approx(0.1 * errors[0], rel=1e-9)
    with pytest.raises(InputError, match="weight"):
        object_prior_factors(record, ObjectPriorConfig(), weight=0.0)


@pytest.mark.parametrize("normals", [False, True])
def test_host_plugin_point_factors_carry_normals_with_point_normal_metric(normals):
    """With the mapper's ``point_normal_metric`` the layer's point factors hold the field's unit
    normals at the estimates they were built at; without it, zero normals (the geometric mean)."""
    from gom_graph.mapping.object_mapper import MapperConfig

    frames, objects = default_scene(n_cameras=2, n_objects=2)
    prior = AnalyticPrior()
    layer = ObjectLayer(prior, mapper=PerturbedTruthMapper(prior, objects),
                        mapper_config=MapperConfig(point_normal_metric=normals))
    for i, f in enumerate(frames):
        layer.add_keyframe(gtsam.symbol("k", 100 + i), f, f.T_world_cam)
    stacked = torch.cat([e.sample.normals for e in layer.point_batch._entries])
    assert len(stacked) > 0
    if normals:
        np.testing.assert_allclose(torch.linalg.vector_norm(stacked, dim=1).numpy(), 1.0,
                                   atol=1e-9)
    else:
        assert not stacked.any()

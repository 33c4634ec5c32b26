"""Executors: local and Ray give the same per-object results for the same seeds; failures are
reported per task; the worker state (the prior) is built once per worker.

The Ray tests start a local Ray instance with 2 CPUs (skipped when Ray is not installed).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.executor import (EXECUTORS, ExecutorConfig, LocalExecutor, ObjectTask, WorkerSpec,
                                executor_from_config, get_executor, object_seed)
from gom_graph.shape.field import LatentSpec, ShapeDecoder

TESTS_DIR = Path(__file__).resolve().parent


# ----------------------------------------------------------------------------- jobs
def tiny_decoder(count_file: str) -> ShapeDecoder:
    """Worker setup: a small fixed decoder; appends one line per call to ``count_file``."""
    with open(count_file, "a") as f:
        f.write(f"{os.getpid()}\n")
    torch.manual_seed(0)
    decoder = ShapeDecoder(LatentSpec(channels=4, resolution=4, bound=1.15), hidden=16,
                           n_layers=2, n_freqs=1)
    for p in decoder.parameters():
        p.requires_grad_(False)
    return decoder


def fit_latent(decoder: ShapeDecoder, task: ObjectTask) -> dict:
    """A few Adam steps fitting a latent to a sphere of radius ``payload`` at random points."""
    if task.payload == "raise":
        raise ValueError(f"object {task.object_id} has no views")
    if task.payload == "die":
        os._exit(3)
    generator = torch.Generator().manual_seed(task.seed)
    latent = (0.1 * torch.randn(decoder.spec.shape, generator=generator)).requires_grad_(True)
    optimiser = torch.optim.Adam([latent], lr=0.05)
    points = 2.0 * torch.rand(256, 3, generator=generator) - 1.0
    losses = []
    for _ in range(8):
        sdf, _ = decoder(latent, points)
        loss = (sdf - (points.norm(dim=-1) - task.payload)).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    return {"latent": latent.detach(), "losses": losses, "noise": float(torch.rand(()))}


def square(item: int) -> int:
    if item < 0:
        raise ValueError("negative item")
    return item * item


def thread_counts(item: object) -> tuple[int, int]:
    import open3d as o3d
    import torch

    return torch.get_num_threads(), o3d.utility.get_max_threads()


def tasks_of(payloads: list) -> list[ObjectTask]:
    return [ObjectTask(10 + i, p, object_seed(7, 10 + i)) for i, p in enumerate(payloads)]


# ----------------------------------------------------------------------------- no Ray needed
def test_importing_the_executor_does_not_import_ray() -> None:
    code = "import sys, gom_graph.executor; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_registry_and_config_select_executors() -> None:
    assert set(EXECUTORS) == {"local", "ray"}
    assert isinstance(get_executor("local"), LocalExecutor)
    assert isinstance(executor_from_config(ExecutorConfig()), LocalExecutor)
    with pytest.raises(InputError, match="unknown executor 'dask'"):
        get_executor("dask")
    with pytest.raises(InputError, match="unknown executor"):
        executor_from_config(ExecutorConfig(name="threads"))


def test_object_seeds_are_stable_and_distinct() -> None:
    seeds = {object_seed(0, i, r) for i in range(50) for r in range(4)}
    assert len(seeds) == 200 and all(0 <= s < 2 ** 31 for s in seeds)
    assert object_seed(3, 5, 1) == object_seed(3, 5, 1) != object_seed(3, 5, 2)


def test_local_reports_failures_per_object(tmp_path: Path) -> None:
    spec = WorkerSpec(fit_latent, tiny_decoder, (str(tmp_path / "count"),))
    with LocalExecutor(max_retries=1) as executor:
        results = executor.map_objects(spec, tasks_of([0.5, "raise", 0.7]))
        executor.map_objects(spec, tasks_of([0.6]))
        with pytest.raises(InputError, match="unique"):
            executor.map_objects(spec, [ObjectTask(1, 0.5), ObjectTask(1, 0.6)])
    assert [r.key for r in results] == [10, 11, 12]
    assert results[0].ok and results[2].ok
    assert not results[1].ok and results[1].error == "ValueError: object 11 has no views"
    assert results[1].attempts == 2 and results[1].value is None
    assert len((tmp_path / "count").read_text().split()) == 1  # setup once for both calls


# ----------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def ray_executor():
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'gom-graph[ray]')")
    from gom_graph.executor import RayExecutor

    # workers must import this module (the jobs) and test_initialisation (the test prior)
    path = os.pathsep.join([str(TESTS_DIR), os.environ.get("PYTHONPATH", "")])
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
    executor = RayExecutor(max_retries=1)
    yield executor
    executor.close()
    ray.shutdown()


@pytest.fixture(scope="module")
def fit_spec(tmp_path_factory) -> WorkerSpec:
    """One spec (so one actor pool) for the fit tests; the setup counts its calls in a file."""
    return WorkerSpec(fit_latent, tiny_decoder, (str(tmp_path_factory.mktemp("fit") / "count"),))


def test_ray_matches_local_and_builds_the_state_once_per_worker(ray_executor, fit_spec) -> None:
    spec = fit_spec
    count = Path(spec.setup_args[0])
    tasks = tasks_of([0.4, 0.5, 0.6, 0.7, 0.8, 0.9])
    remote = ray_executor.map_objects(spec, tasks)
    again = ray_executor.map_objects(spec, tasks[:3])
    pids = count.read_text().split()
    assert len(pids) == 2 and len(set(pids)) == 2  # one setup per actor, reused by 9 tasks
    with LocalExecutor() as local:
        expected = local.map_objects(spec, tasks)
    assert all(r.ok for r in remote + again), [r.error for r in remote]
    assert [r.key for r in remote] == [t.object_id for t in tasks]
    for got, want in zip(remote, expected):
        torch.testing.assert_close(got.value["latent"], want.value["latent"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got.value["losses"], want.value["losses"], rtol=1e-5)
        assert got.value["noise"] == want.value["noise"]  # torch's global RNG is seeded per task
        assert got.value["losses"][-1] < got.value["losses"][0]
    for got, want in zip(again, expected[:3]):  # the same seeds on a reused worker
        torch.testing.assert_close(got.value["latent"], want.value["latent"], rtol=1e-5, atol=1e-6)
    assert not torch.allclose(remote[0].value["latent"], remote[1].value["latent"])


def test_ray_reports_a_raising_task_and_a_dead_worker_per_object(ray_executor, fit_spec) -> None:
    spec = fit_spec
    results = ray_executor.map_objects(spec, tasks_of([0.5, "raise", "die", 0.7, 0.6]))
    assert [r.ok for r in results] == [True, False, False, True, True]
    assert results[1].error == "ValueError: object 11 has no views" and results[1].attempts == 2
    assert results[2].error.startswith("worker died") and results[2].attempts == 2
    with LocalExecutor() as local:
        expected = local.map_objects(spec, tasks_of([0.5, "raise", "x", 0.7, 0.6]))
    for i in (0, 3, 4):
        torch.testing.assert_close(results[i].value["latent"], expected[i].value["latent"],
                                   rtol=1e-5, atol=1e-6)
    # the pool replaced its dead actors and still works
    assert ray_executor.map_objects(spec, tasks_of([0.5]))[0].ok


def test_ray_object_refinement_matches_local(ray_executor) -> None:
    from gom_graph.mapping.distributed import RefineJob, refine_spec, refine_task
    from gom_graph.mapping.object_mapper import MapperConfig, ObjectState
    from gom_graph.shape.renderer import RenderConfig
    from test_initialisation import TRUE_POSE, GaussianTestPrior, scene

    torch.manual_seed(0)
    decoder = ShapeDecoder(LatentSpec(channels=4, resolution=6, bound=1.15), hidden=32,
                           n_layers=2, n_freqs=2)
    means = {"chair": 0.3 * torch.randn(decoder.spec.size)}
    prior = GaussianTestPrior(decoder, means, std=0.05)
    config = MapperConfig(iterations=3, rays_per_iteration=64, points_per_iteration=32,
                          render=RenderConfig(n_samples=12))
    observations = list(scene())
    state = ObjectState.from_pose(TRUE_POSE, means["chair"])
    spec = refine_spec(prior, config)
    tasks = [refine_task(i, RefineJob(state, observations, "a chair", 3), base_seed=0, round_index=1)
             for i in range(2)]
    remote = ray_executor.map_objects(spec, tasks)
    with LocalExecutor() as local:
        expected = local.map_objects(spec, tasks)
    assert all(r.ok for r in remote), [r.error for r in remote]
    for got, want in zip(remote, expected):
        (got_state, got_hist), (want_state, want_hist) = got.value, want.value
        assert len(got_hist) == 3
        np.testing.assert_allclose(got_hist, want_hist, rtol=1e-5)
        torch.testing.assert_close(got_state.z, want_state.z, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got_state.t, state.t)  # poses stay fixed
        assert not torch.equal(got_state.z, state.z)
    assert not torch.allclose(remote[0].value[0].z, remote[1].value[0].z)  # per-object seeds


def test_ray_map_sequences(ray_executor) -> None:
    items = [3, -1, 5]
    remote = ray_executor.map_sequences(square, items)
    local = LocalExecutor().map_sequences(square, items)
    assert [r.value for r in remote] == [r.value for r in local] == [9, None, 25]
    assert remote[1].error == local[1].error == "ValueError: negative item"
    assert remote[1].attempts == 2 and local[1].attempts == 1


def test_sequence_tasks_run_with_the_same_threads_on_both_executors(ray_executor) -> None:
    # A whole-sequence result depends on the thread counts in the last float bits (torch's
    # reductions, Open3D's ICP), and a Ray worker starts with one thread where this process
    # has one per core.
    before = thread_counts(None)
    for threads in (1, 2):
        [remote] = ray_executor.map_sequences(thread_counts, [None], threads=threads)
        [local] = LocalExecutor().map_sequences(thread_counts, [None], threads=threads)
        assert tuple(remote.value) == tuple(local.value) == (threads, threads)
    assert thread_counts(None) == before


def test_ray_maps_a_tiny_scene_like_local(ray_executor) -> None:
    """The whole alternation (ICP init, rounds of latent refinement on the executor, graph
    solves) on a tiny scene: the same poses, latents and meshes with ray as with local."""
    from gom_graph.graph.backend_config import BackendConfig
    from gom_graph.graph.batch import map_sequence
    from gom_graph.graph.objects import default_refiner
    from gom_graph.graph.refinement import Refinement
    from gom_graph.viz.sink import NullSink
    from gom_graph.mapping.distributed import refine_spec
    from gom_graph.mapping.object_mapper import MapperConfig
    from gom_graph.shape.renderer import RenderConfig
    from test_initialisation import TRUE_POSE, scene, tiny_prior

    frames = [o.frame for o in scene()]
    prior = tiny_prior()
    fast = MapperConfig(iterations=6, rays_per_iteration=64, points_per_iteration=32,
                        mesh_resolution=16, render=RenderConfig(n_samples=12))
    config = BackendConfig(rounds=2, refine_iterations=4)
    spec = refine_spec(prior, fast)

    def run(executor):
        refinement = Refinement(default_refiner(prior, NullSink(), fast), prompts={"chair": "a chair"},
                                executor=executor, spec=spec)
        return map_sequence(frames, [f.T_world_cam for f in frames], (0.01, 0.02), prior, config,
                            refinement=refinement)

    remote = run(ray_executor)
    with LocalExecutor() as local:
        expected = run(local)
    assert len(remote.objects) == len(expected.objects) == 1
    got, want = remote.objects[0], expected.objects[0]
    assert len(got.loss_history) == 2 * 4  # two rounds of refinement ran on the workers
    np.testing.assert_allclose(got.loss_history, want.loss_history, rtol=1e-5)
    torch.testing.assert_close(got.latent, want.latent, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.pose.t_world_obj, want.pose.t_world_obj, atol=1e-6)
    np.testing.assert_allclose(got.pose.R_world_obj, want.pose.R_world_obj, atol=1e-6)
    np.testing.assert_allclose(got.pose.scale, want.pose.scale, rtol=1e-6)
    assert np.linalg.norm(got.pose.t_world_obj - TRUE_POSE.t_world_obj) < 0.05
    mesh_got, mesh_want = (prior.shape_model.extract_mesh(o.latent, 16) for o in (got, want))
    assert (mesh_got is None) == (mesh_want is None)
    if mesh_got is not None:
        np.testing.assert_allclose(mesh_got.vertices, mesh_want.vertices, atol=1e-5)


def test_ray_batch_maps_sequences_like_local(ray_executor, tmp_path) -> None:
    """`gom-graph map DATASET --executor ray`: every sequence is a Ray task with its own atomic
    output; the outputs equal those of a local run."""
    import json

    from gom_graph.stages import batch
    from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
    from gom_graph.data.generate import generate_dataset
    from gom_graph.errors import PriorUnavailableError
    from gom_graph.prior.bundled import BundledPrior

    try:
        BundledPrior.load()
    except PriorUnavailableError as err:
        pytest.skip(str(err))
    [sequence] = generate_dataset(tmp_path / "data", 1, "test", 5, "one-sided", n_frames=4,
                                  width=80, height=60)
    config = load_config(None, ["backend.rounds=1", "backend.refine_iterations=2",
                                "mapper.iterations=2", "mapper.mesh_resolution=16",
                                "evaluation.num_samples=300", "output.recording=false"],
                         layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    items = [batch.BatchItem(sequence, tmp_path / where / sequence.name, config, False)
             for where in ("ray", "local")]
    [remote] = ray_executor.map_sequences(batch.map_batch_item, items[:1])
    with LocalExecutor() as local:
        [expected] = local.map_sequences(batch.map_batch_item, items[1:])
    assert remote.ok and expected.ok, (remote.error, expected.error)
    got, want = (json.loads((tmp_path / w / sequence.name / "map.json").read_text())
                 for w in ("ray", "local"))
    assert len(got["objects"]) == len(want["objects"]) > 0
    for a, b in zip(got["objects"], want["objects"]):
        np.testing.assert_allclose(a["pose"]["t"], b["pose"]["t"], atol=1e-6)
        np.testing.assert_allclose(a["pose"]["scale"], b["pose"]["scale"], rtol=1e-6)

"""Scale-out: one round of per-object latent refinement (poses fixed), `ray` vs `local`.

N objects of a synthetic room (gom_graph.data.scene; objects are repeated with other seeds
when the room has fewer) are refined for ``--iterations`` iterations each, as in step (a) of a
back-end round. Both executors run every object with 1 torch thread (local: one after the
other in this process; ray: one actor per CPU of a local Ray instance). Also measured: the
round trip of an empty actor call and of an empty task, and a throughput model (Amdahl) from
the per-object cost and the graph-solve cost (the serial part of a round).

    .venv/bin/python benchmarks/bench_ray.py --objects 8 --iterations 50 --cpus 2

Prior: the bundled architecture with random weights (same cost per step as the trained prior;
the weights do not change the time).
"""

from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from gom_graph.executor import LocalExecutor, ObjectTask, RayExecutor, WorkerSpec
from gom_graph.mapping.distributed import RefineJob, refine_spec, refine_task
from gom_graph_bench.surrogate import SurrogatePrior


def make_jobs(n_objects: int, views: int, iterations: int, width: int) -> list[RefineJob]:
    """Prepared observations (ObservationBatch: only the object's pixels travel) and ICP-free
    start states of ``n_objects`` objects."""
    from gom_graph.data.generate import GenerationConfig, render_frames, synthetic_intrinsics
    from gom_graph.data.scene import make_scene
    from gom_graph.data.trajectory import make_trajectory
    from gom_graph.mapping.object_mapper import MapperConfig, ObjectMapper, ObjectState
    from gom_graph.mapping.observations import ObjectObservation

    gen = GenerationConfig()
    scene = make_scene(1_000_003, gen.scene)
    rng = np.random.default_rng(0)
    poses = make_trajectory("one-sided", 24, scene.centre, scene.cluster_radius_m, rng, gen.trajectory)
    frames = list(render_frames(scene, poses, synthetic_intrinsics(width, width * 3 // 4, gen), rng, gen))
    mapper = ObjectMapper(SurrogatePrior(), MapperConfig())
    seen = []
    for gt in scene.objects:
        sizes = sorted(((int((f.instance_mask == gt.object_id).sum()), f) for f in frames),
                       key=lambda x: -x[0])
        sizes = [(n, f) for n, f in sizes if n > 50][:views]
        if len(sizes) >= 2:
            batch = mapper.prepare([ObjectObservation.from_instance(f, gt.object_id) for _, f in sizes])
            seen.append((gt, batch))
    if not seen:
        raise SystemExit("no object is seen twice in the benchmark room")
    jobs = []
    for i in range(n_objects):
        gt, batch = seen[i % len(seen)]
        state = ObjectState.from_pose(gt.pose, torch.zeros(mapper.prior.latent_spec.size))
        jobs.append(RefineJob(state, batch, f"a {gt.category}", iterations))
    return jobs


def timed_refine(worker: object, task: ObjectTask) -> tuple:
    """``refine_object`` plus the CPU seconds this task took in its process."""
    from gom_graph.mapping.distributed import refine_object

    c0 = time.process_time()
    value = refine_object(worker, task)
    return value, time.process_time() - c0


def empty(_: object, task: ObjectTask) -> None:
    return None


def noop(item: object) -> object:
    return item


def timed_round(executor, spec: WorkerSpec, jobs: list[RefineJob],
                round_index: int) -> tuple[float, float, list]:
    """Wall seconds, summed task CPU seconds, results of one round."""
    tasks = [refine_task(i, job, base_seed=0, round_index=round_index) for i, job in enumerate(jobs)]
    t0 = time.perf_counter()
    results = executor.map_objects(spec, tasks)
    elapsed = time.perf_counter() - t0
    failed = [r.error for r in results if not r.ok]
    if failed:
        raise SystemExit(f"refinement failed: {failed}")
    return elapsed, sum(r.value[1] for r in results), results


def max_difference(a: list, b: list) -> float:
    return max(float((x.value[0][0].z - y.value[0][0].z).abs().max()) for x, y in zip(a, b))


def throughput_table(per_object_s: float, overhead_s: float, solve_s: float, n_objects: int,
                     workers: list[int]) -> None:
    """Objects per minute of one round against workers: T(W) = solve + ceil(N/W) (c + o)."""
    print(f"\n# throughput model: N={n_objects} objects per round, c={per_object_s:.2f} s per "
          f"object, o={1000 * overhead_s:.1f} ms per task, graph solve s={solve_s:.2f} s (serial)")
    print("| workers | round s | objects/min | speed-up vs 1 worker |")
    print("|---|---|---|---|")
    t1 = solve_s + n_objects * (per_object_s + overhead_s)
    for w in workers:
        t = solve_s + math.ceil(n_objects / w) * (per_object_s + overhead_s)
        print(f"| {w} | {t:.1f} | {60 * n_objects / t:.1f} | {t1 / t:.2f}x |")
    limit = (solve_s + n_objects * per_object_s) / max(solve_s + per_object_s, 1e-9)
    print(f"# Amdahl limit with W >= N: {limit:.1f}x; serial share at W=1: "
          f"{solve_s / t1:.1%}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--pings", type=int, default=200)
    ap.add_argument("--solve-s", type=float, default=None,
                    help="graph-solve cost per round (default: an estimate from bench_factors)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    jobs = make_jobs(args.objects, args.views, args.iterations, args.width)
    spec = refine_spec(SurrogatePrior, threads=1, fn=timed_refine)  # prior built per worker
    print(f"# {args.objects} objects x {args.iterations} iterations, {args.views} views, "
          f"1 torch thread per worker, load average at start {os.getloadavg()[0]:.1f}")

    with LocalExecutor() as local:
        local_first, _, _ = timed_round(local, spec, jobs, 0)
        local_s, local_cpu, local_results = timed_round(local, spec, jobs, 1)
    print(f"local: first round {local_first:.2f} s (includes the prior build), steady round "
          f"{local_s:.2f} s wall, {local_cpu:.2f} s task CPU ({local_cpu / local_s:.2f} cores "
          f"obtained), {local_s / args.objects:.2f} s/object wall, {local_cpu / args.objects:.2f} CPU")

    with RayExecutor(num_cpus=args.cpus, max_retries=2) as ray_exec:
        t0 = time.perf_counter()
        ray_exec.ping_workers(spec, 1)  # actors up, prior built
        start_s = time.perf_counter() - t0
        ray_first, _, _ = timed_round(ray_exec, spec, jobs, 0)
        ray_s, ray_cpu, ray_results = timed_round(ray_exec, spec, jobs, 1)
        t0 = time.perf_counter()
        ray_exec.ping_workers(spec, args.pings)
        ping_s = (time.perf_counter() - t0) / args.pings
        empty_spec = WorkerSpec(empty)
        empty_tasks = [ObjectTask(i, None) for i in range(args.pings)]
        ray_exec.map_objects(empty_spec, empty_tasks[:4])
        t0 = time.perf_counter()
        ray_exec.map_objects(empty_spec, empty_tasks)
        map_empty_s = (time.perf_counter() - t0) / args.pings
        n_seq = max(args.pings // 4, 1)
        ray_exec.map_sequences(noop, list(range(4)))  # task workers up
        t0 = time.perf_counter()
        ray_exec.map_sequences(noop, list(range(n_seq)))
        task_s = (time.perf_counter() - t0) / n_seq
    print(f"ray: pool start + prior build {start_s:.2f} s, first round {ray_first:.2f} s, "
          f"steady round {ray_s:.2f} s wall, {ray_cpu:.2f} s task CPU ({ray_cpu / ray_s:.2f} "
          f"cores obtained)")
    print(f"speed-up (steady round, wall): {local_s / ray_s:.2f}x; CPU per object ray/local "
          f"{ray_cpu / local_cpu:.2f}; max |z_ray - z_local| = "
          f"{max_difference(ray_results, local_results):.2e}; load average now "
          f"{os.getloadavg()[0]:.1f}")
    print(f"overhead: actor call round trip {1000 * ping_s:.2f} ms (pipelined), map_objects empty "
          f"task {1000 * map_empty_s:.2f} ms/task, Ray task (map_sequences) {1000 * task_s:.2f} ms/task")

    # graph solve: given, or ~5 LM linearisations of (objects x views) rendering factors at the
    # 27 ms/factor of bench_factors (decoder, surface model, batched)
    solve_s = args.solve_s if args.solve_s is not None else 5 * args.objects * args.views * 0.027
    throughput_table(local_cpu / args.objects, map_empty_s, solve_s, args.objects, [1, 2, 4, 8, 16])
    throughput_table(local_cpu / args.objects, map_empty_s, solve_s * 4, 4 * args.objects,
                     [1, 2, 4, 8, 16, 32])


if __name__ == "__main__":
    main()

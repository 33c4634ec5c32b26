"""Cost of one linearisation of the rendering factors: batched (one vmap per linearisation)
vs per-factor callbacks, for the analytic ellipsoid field and the (untrained) ShapeDecoder.

    python benchmarks/bench_factors.py [--factors 12] [--repeats 5] [--threads 1]
                                       [--models volume surface]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import gtsam
import numpy as np
import torch
from gtsam.symbol_shorthand import O, S, X

from gom_graph.factors.rendering import (FactorBatch, RenderFactorConfig, float64_field,
                                         sample_pixels)
from gom_graph.shape.field import LatentSpec, ShapeDecoder
from gom_graph.testing import default_scene, ellipsoid_field


def build(field, latent, n_factors: int, batched: bool, config: RenderFactorConfig):
    frames, objects = default_scene(n_cameras=max(2, n_factors // 2), n_objects=2, width=128, height=96)
    batch = FactorBatch(field, config, batched=batched)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for o in objects:
        values.insert(O(o.instance_id), gtsam.Pose3(o.pose.rigid()))
        values.insert(S(o.instance_id), o.pose.log_scale)
    for f in frames:
        values.insert(X(f.index), gtsam.Pose3(f.T_world_cam))
        for o in objects:
            if graph.size() < n_factors:
                sample = sample_pixels(f, f.instance_mask == o.instance_id, config)
                graph.add(batch.add(O(o.instance_id), S(o.instance_id), X(f.index), sample, latent))
    return graph, values, batch


def time_linearise(graph, values, repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of one ``graph.linearize`` at slightly moved values."""
    rng = np.random.default_rng(0)
    graph.linearize(values)  # warm-up
    times = []
    for _ in range(repeats):
        vv = gtsam.VectorValues()
        for k in values.keys():
            vv.insert(k, rng.normal(0, 1e-3, 3 if gtsam.Symbol(k).chr() == ord("s") else 6))
        moved = values.retract(vv)
        wall, cpu = time.perf_counter(), time.process_time()
        graph.linearize(moved)
        times.append((time.perf_counter() - wall, time.process_time() - cpu))
    return tuple(np.median(np.array(times), 0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--factors", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--models", nargs="+", default=["volume", "window", "surface"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    spec = LatentSpec()
    fields = {
        "ellipsoid (analytic)": (ellipsoid_field, torch.ones(3, dtype=torch.float64)),
        "ShapeDecoder (untrained)": (float64_field(ShapeDecoder(spec)), 0.1 * torch.randn(spec.shape)),
    }
    base = RenderFactorConfig()
    print(f"{args.factors} factors, {base.max_pixels} pixels, "
          f"{base.render.n_samples} samples/ray, {base.n_terms} residuals/pixel, "
          f"{args.threads} thread(s)")
    print("ms per factor and linearisation, CPU time (wall time in brackets)")
    print("| field | residual model | per-factor | batched | speed-up (CPU) |")
    print("|---|---|---|---|---|")
    for name, (field, latent) in fields.items():
        for model in args.models:
            config = replace(base, residual_model=model)
            per = {}
            for batched in (False, True):
                graph, values, _ = build(field, latent, args.factors, batched, config)
                wall, cpu = time_linearise(graph, values, args.repeats)
                per[batched] = (cpu / graph.size() * 1e3, wall / graph.size() * 1e3)
            cell = lambda t: f"{t[0]:.1f} ({t[1]:.1f})"  # noqa: E731
            print(f"| {name} | {model} | {cell(per[False])} | {cell(per[True])} | "
                  f"{per[False][0] / per[True][0]:.2f}x |", flush=True)
    solve_times(args.models)


def solve_times(models: list[str]) -> None:
    """CPU seconds of a whole ``map_sequence`` (3 cameras, 2 objects, 2 rounds, analytic field)."""
    from gom_graph.graph.backend_config import BackendConfig
    from gom_graph.graph.batch import map_sequence
    from gom_graph.testing import AnalyticPrior, StaticMapper

    frames, _ = default_scene(n_cameras=3, n_objects=2, width=128, height=96)
    prior = AnalyticPrior()
    print("| residual model | map_sequence CPU s | graph error initial -> final |")
    print("|---|---|---|")
    for model in models:
        config = BackendConfig(rounds=2, factor=RenderFactorConfig(residual_model=model))
        cpu = time.process_time()
        result = map_sequence(frames, [f.T_world_cam for f in frames], (0.01, 0.03), prior, config,
                              mapper=StaticMapper(prior))
        print(f"| {model} | {time.process_time() - cpu:.2f} | "
              f"{result.stats['graph_error_initial']:.0f} -> {result.stats['graph_error']:.1f} |")


if __name__ == "__main__":
    main()

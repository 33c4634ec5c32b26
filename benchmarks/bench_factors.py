"""Cost of one linearisation of the rendering factors: batched (one vmap per linearisation)
vs per-factor callbacks, for the analytic ellipsoid field and the (untrained) ShapeDecoder.

    python benchmarks/bench_factors.py [--factors 12] [--repeats 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np
import torch
from gtsam.symbol_shorthand import O, S, X

from gom_graph.factors.rendering import (FactorBatch, RenderFactorConfig, ellipsoid_field,
                                         float64_field, sample_pixels)
from gom_graph.factors.synthetic import default_scene
from gom_graph.shape.field import LatentSpec, ShapeDecoder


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


def time_linearise(graph, values, repeats: int) -> float:
    rng = np.random.default_rng(0)
    graph.linearize(values)  # warm-up
    times = []
    for _ in range(repeats):
        vv = gtsam.VectorValues()
        for k in values.keys():
            vv.insert(k, rng.normal(0, 1e-3, 3 if gtsam.Symbol(k).chr() == ord("s") else 6))
        moved = values.retract(vv)
        t = time.perf_counter()
        graph.linearize(moved)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--factors", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = RenderFactorConfig()
    torch.manual_seed(0)
    spec = LatentSpec()
    fields = {
        "ellipsoid (analytic)": (ellipsoid_field, torch.ones(3, dtype=torch.float64)),
        "ShapeDecoder (untrained)": (float64_field(ShapeDecoder(spec)), 0.1 * torch.randn(spec.shape)),
    }
    print(f"{args.factors} factors, {config.max_mask_pixels}+{config.max_band_pixels} pixels, "
          f"{config.render.n_samples} samples/ray, {config.weights.n_terms} residuals/pixel, "
          f"{args.threads} thread(s)")
    print("| field | per-factor ms/factor | batched ms/factor | speed-up |")
    print("|---|---|---|---|")
    for name, (field, latent) in fields.items():
        per = {}
        for batched in (False, True):
            graph, values, batch = build(field, latent, args.factors, batched, config)
            per[batched] = time_linearise(graph, values, args.repeats) / graph.size() * 1e3
        print(f"| {name} | {per[False]:.1f} | {per[True]:.1f} | {per[False] / per[True]:.2f}x |")


if __name__ == "__main__":
    main()

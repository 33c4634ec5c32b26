"""Time of one differentiable render: N rays forward + backward (w.r.t. latent and ray origins);
and of one prior step of the bundled prior at the mapper's defaults (NoisePredict, ``prior_k``
noise draws, the whole ``prior_t_range``).

Run: ``python benchmarks/bench_render_speed.py --rays 1000 --repeats 20``
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from gom_graph.shape.field import DEFAULT_WEIGHTS, ShapeDecoder, load_decoder
from gom_graph.shape.renderer import RenderConfig, render_rays


def time_render(decoder: ShapeDecoder, latent: torch.Tensor, n_rays: int, repeats: int,
                config: RenderConfig) -> tuple[list[float], list[float]]:
    """Wall-clock and CPU (this process, all threads) milliseconds per render."""
    gen = torch.Generator().manual_seed(0)
    o = torch.tensor([-3.0, 0.0, 0.0]) + 0.05 * torch.randn(n_rays, 3, generator=gen)
    d = torch.cat([torch.ones(n_rays, 1), 0.4 * (torch.rand(n_rays, 2, generator=gen) - 0.5)], 1)
    times, cpu = [], []
    for i in range(repeats + 2):
        lat = latent.clone().requires_grad_(True)
        orig = o.clone().requires_grad_(True)
        t0, c0 = time.perf_counter(), time.process_time()
        out = render_rays(lambda p: decoder(lat, p), orig, d, config)
        loss = out.depth.sum() + out.opacity.sum() + out.colour.sum() + out.min_sdf.sum()
        loss.backward()
        if i >= 2:  # the first calls warm up the allocator
            times.append(1000 * (time.perf_counter() - t0))
            cpu.append(1000 * (time.process_time() - c0))
    return times, cpu


def time_prior_step(repeats: int, prompt: str = "a chair") -> tuple[list[float], list[float], int]:
    """Wall-clock and CPU milliseconds of one mapper prior step (``Delta`` of NoisePredict) of
    the bundled prior at ``MapperConfig``'s defaults; and its number of noise draws."""
    from gom_graph.mapping.modes import NoisePredict
    from gom_graph.mapping.object_mapper import MapperConfig
    from gom_graph.prior.bundled import BundledPrior

    prior, config = BundledPrior.load(), MapperConfig()
    cond = prior.encode_prompt(prompt)
    z = prior.mean_latent(prompt)
    gen = torch.Generator().manual_seed(0)
    times, cpu = [], []
    for i in range(repeats + 2):
        t0, c0 = time.perf_counter(), time.process_time()
        NoisePredict().delta(prior, z, cond, config.prior_k, config.prior_t_range, gen)
        if i >= 2:
            times.append(1000 * (time.perf_counter() - t0))
            cpu.append(1000 * (time.process_time() - c0))
    return times, cpu, config.prior_k


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rays", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    args = parser.parse_args()
    if DEFAULT_WEIGHTS.is_file():
        decoder, source = load_decoder(), "bundled weights"
        extra = torch.load(DEFAULT_WEIGHTS, weights_only=True).get("extra", {})
        latent = extra.get("mean_latent", torch.zeros(decoder.spec.shape))
    else:
        decoder, source = ShapeDecoder().eval(), "random weights (none bundled)"
        latent = 0.1 * torch.randn(decoder.spec.shape)
    config = RenderConfig()
    print(f"decoder: {source}, hidden {decoder.hidden} x {decoder.n_layers}, latent "
          f"{decoder.spec.shape}; {args.rays} rays x {config.n_samples} samples")
    for threads in args.threads:
        torch.set_num_threads(threads)
        times, cpu = time_render(decoder, latent, args.rays, args.repeats, config)
        print(f"threads {threads}: wall median {statistics.median(times):.1f} ms "
              f"(min {min(times):.1f}, max {max(times):.1f}), CPU median "
              f"{statistics.median(cpu):.1f} ms, over {len(times)} renders (forward + backward)")
        times, cpu, k = time_prior_step(args.repeats)
        print(f"threads {threads}: one prior step ({k} noise draws), wall median "
              f"{statistics.median(times):.2f} ms (min {min(times):.2f}), CPU median "
              f"{statistics.median(cpu):.2f} ms, over {len(times)} steps")


if __name__ == "__main__":
    main()

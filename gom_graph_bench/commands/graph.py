"""Measurements of the factor-graph back-end; prints Markdown tables.

Usage (``gom-graph bench graph ...`` or ``python benchmarks/bench_graph.py ...``):
  gom-graph bench graph synthetic [--scenes 3] [--frames 100] [--prior analytic]
  gom-graph bench graph scaling [--field analytic] [--lm-iterations 3]
  gom-graph bench graph tum [--prior analytic-box] [--sources open3d-rgbd kiss-icp]
  gom-graph bench graph main-job --data DIR [--scenes 4] [--sources kiss-icp open3d-rgbd]
  gom-graph bench graph all            (synthetic, scaling, tum)

synthetic: camera ATE of odometry alone vs. the object graph, object IoU / CD with the graph's
cameras vs. ground-truth cameras (gom_graph_bench.graph.run_odometry_vs_graph).
scaling: seconds per graph round vs. keyframes and objects, log-log slopes (run_solve_scaling).
tum: TUM fr3 cabinet, ATE alone vs. with the cabinet as an object (run_tum_cabinet_graph).
main-job: ``gom-graph map`` with its defaults on generated scenes, per pose source and with
ground-truth cameras (gom_graph_bench.main_job.run_main_job).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import torch

from gom_graph.config import with_overrides
from gom_graph.factors.rendering import RenderFactorConfig
from gom_graph.observation_model import ObservationModel
from gom_graph_bench import graph as gb
from gom_graph_bench import main_job as mj

SYNTHETIC_ROW_COLUMNS = ["trajectory", "sequence", "source", "keyframes", "objects", "mapped",
                         "ate_odometry", "ate_graph", "ate_reduction", "iou", "iou_gt_cameras",
                         "cd", "cd_gt_cameras", "seconds_odometry", "seconds_graph"]
SUMMARY_COLUMNS = ["trajectory", "source", "sequences", "ate_odometry", "ate_graph",
                   "ate_reduction", "iou", "iou_gt_cameras", "iou_gap", "cd", "cd_gt_cameras",
                   "seconds_graph"]
SCALING_COLUMNS = ["keyframes", "objects", "jacobian", "search_grid", "seed", "repeat",
                   "render_factors", "build_s", "solve_s", "round_s", "cpu_s", "iterations",
                   "error_initial", "error_final", "error_final_reference"]
MAIN_JOB_COLUMNS = ["sequence", "source", "objects", "ate_odometry", "ate_graph", "ate_ratio",
                    "iou", "iou_gt_cameras", "iou_gap", "cd", "cd_gt_cameras", "undone",
                    "undone_gt_cameras", "seconds"]
MAIN_JOB_SUMMARY_COLUMNS = ["source", "sequences", "ate_odometry", "ate_graph", "ate_ratio",
                            "worst_ate_ratio", "iou", "iou_gt_cameras", "iou_gap",
                            "worst_iou_gap", "cd", "cd_gt_cameras", "undone",
                            "undone_gt_cameras"]
TUM_COLUMNS = ["source", "frames", "objects", "ate_odometry", "ate_graph", "ate_reduction",
               "unreliable_steps", "sigma_rot_deg", "sigma_trans", "graph_error_initial",
               "graph_error", "seconds_odometry", "seconds_graph"]


def progress(text: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)


def synthetic(args: argparse.Namespace) -> None:
    config = gb.OdometryGraphConfig(
        data_root=args.data_root, trajectories=tuple(args.trajectories), n_scenes=args.scenes,
        n_frames=args.frames, width=args.width, height=args.height,
        keyframe_stride=args.keyframe_stride, prior=args.prior,
        odometry_noise_scale=args.noise_scale, init_views=args.init_views,
        pose_sources=tuple(args.sources),
        backend=with_overrides(gb.fast_backend(rounds=args.rounds,
                                               refine_iterations=args.refine_iterations,
                                               lm_max_iterations=args.lm_iterations), args.set))
    rows = gb.run_odometry_vs_graph(config, progress)
    print(f"\nprior {args.prior}, {args.frames} frames {args.width}x{args.height}, keyframe "
          f"stride {args.keyframe_stride}, ATE (m) over keyframes, CD (m)\n")
    print(gb.markdown_table(rows, SYNTHETIC_ROW_COLUMNS))
    print()
    print(gb.markdown_table(gb.summarise_odometry_vs_graph(rows), SUMMARY_COLUMNS))


def scaling(args: argparse.Namespace) -> None:
    factor = None
    if args.min_mask_pixels is not None:
        factor = RenderFactorConfig(model=ObservationModel(min_mask_pixels=args.min_mask_pixels))
    if args.set:
        factor = with_overrides(factor or RenderFactorConfig(), args.set)
    config = gb.SolveScalingConfig(keyframes=tuple(args.keyframes), objects=tuple(args.objects),
                                   field=args.field, lm_iterations=args.lm_iterations,
                                   factor=factor, jacobians=tuple(args.jacobians),
                                   search_grids=tuple(args.search_grids or [None]),
                                   seeds=tuple(args.seeds), repeats=args.repeats)
    gb.run_solve_scaling(gb.SolveScalingConfig(keyframes=(4,), objects=(1,), field=args.field,
                                               jacobians=config.jacobians,
                                               search_grids=config.search_grids))  # warm-up
    rows = gb.run_solve_scaling(config, progress)
    print(f"\nfield {args.field}, {config.lm_iterations} LM iterations per round, "
          f"{config.width}x{config.height} frames\n")
    print(gb.markdown_table(rows, SCALING_COLUMNS))
    several = len(config.jacobians) > 1 or len(config.search_grids) > 1
    if several or config.repeats > 1 or len(config.seeds) > 1:
        keys = ["round_s"] + (["error_final_reference"] if several else [])
        for key in keys:
            print(f"\n{key} over the seeds and repeats:\n")
            print(gb.markdown_table(gb.scaling_means(rows, key), [
                "keyframes", "objects", "jacobian", "search_grid", "runs", "mean", "min", "max"]))
    first = [r for r in rows if r["repeat"] == 0 and r["jacobian"] == config.jacobians[0]
             and r["search_grid"] == rows[0]["search_grid"] and r["seed"] == rows[0]["seed"]]
    if len({(r["keyframes"], r["objects"]) for r in first}) < 2:
        return  # one problem size: no slopes
    for key in ("round_s", "cpu_s"):
        print(f"\nlog-log slopes of {key} ({config.jacobians[0]}):")
        for name, slope in gb.scaling_slopes(first, key).items():
            print(f"- {name}: {slope:.2f}")


def tum(args: argparse.Namespace) -> None:
    config = gb.TumCabinetGraphConfig(pose_sources=tuple(args.sources), prior=args.prior,
                                      frame_stride=args.frame_stride,
                                      odometry_noise_scale=args.noise_scale,
                                      init_views=args.init_views)
    config.backend = with_overrides(config.backend, args.set)
    if args.data is not None:
        config.data = args.data
    rows = gb.run_tum_cabinet_graph(config, progress)
    print(f"\nprior {args.prior}, every {args.frame_stride} frame(s), ATE (m, SE(3)-aligned)\n")
    print(gb.markdown_table(rows, TUM_COLUMNS))


def main_job(args: argparse.Namespace) -> None:
    if args.data is None:
        raise SystemExit("main-job needs --data: a `gom-graph generate` folder")
    config = mj.MainJobConfig(data=args.data, sources=tuple(args.sources), scenes=args.scenes,
                              overrides=tuple(args.set))
    rows = mj.run_main_job(config, progress)
    print("\ngom-graph map with its defaults and the dataset's masks; ATE (m) over keyframes, "
          "IoU over the objects any run of a scene matched (0 where missed), CD (m)\n")
    print(gb.markdown_table(rows, MAIN_JOB_COLUMNS, digits=4))
    print()
    print(gb.markdown_table(mj.summarise_main_job(rows), MAIN_JOB_SUMMARY_COLUMNS, digits=4))


def main(argv: list[str] | None = None, prog: str = "gom-graph bench graph") -> None:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    parser.add_argument("what", choices=["synthetic", "scaling", "tum", "main-job", "all"])
    parser.add_argument("--data-root", type=Path, default=gb.DEFAULT_DATA_ROOT,
                        help="where the synthetic sequences are generated (and reused)")
    parser.add_argument("--trajectories", nargs="+", default=["one-sided", "orbit"])
    parser.add_argument("--scenes", type=int, default=None,
                        help="scenes per trajectory kind (default 3); main-job: sequences of --data (4)")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--keyframe-stride", type=int, default=5)
    parser.add_argument("--prior", default=None, help="PRIOR_SETUPS name")
    parser.add_argument("--noise-scale", type=float, default=1.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--refine-iterations", type=int, default=20)
    parser.add_argument("--lm-iterations", type=int, default=None)
    parser.add_argument("--field", default="analytic", help="scaling: analytic or decoder")
    parser.add_argument("--keyframes", type=int, nargs="+", default=[10, 20, 40, 80])
    parser.add_argument("--objects", type=int, nargs="+", default=[1, 5, 10])
    parser.add_argument("--min-mask-pixels", type=int, default=None,
                        help="scaling: smallest mask that gives an observation (default: the "
                             "observation model's; 20 keeps the small 64x48 masks)")
    parser.add_argument("--jacobians", nargs="+", default=["closed-form"],
                        choices=list(gb.JACOBIANS),
                        help="scaling: linearisations to time, alternating (closed-form: the "
                             "field's point Jacobian; forward-ad: forward-mode AD through it)")
    parser.add_argument("--search-grids", type=int, nargs="+", default=None,
                        help="scaling: surface-search sdf grids to time, alternating (vertices "
                             "per axis, 0: none; default: the factor configuration's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[],
                        help="scaling: perturbation seeds, one problem each (default: seed 0)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="scaling: rounds per size and linearisation, alternating")
    parser.add_argument("--sources", nargs="+", default=None,
                        help="pose sources (default: kiss-icp open3d-rgbd; tum: open3d-rgbd kiss-icp)")
    parser.add_argument("--frame-stride", type=int, default=1)
    parser.add_argument("--data", type=Path, default=None,
                        help="tum: the TUM cabinet folder; main-job: a `gom-graph generate` folder")
    parser.add_argument("--init-views", type=int, default=None,
                        help="initialise objects from their first n observations only")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="back-end overrides (synthetic, tum), e.g. "
                             "observation_factors.points=false odometry_robust_k=null; "
                             "scaling: rendering-factor overrides, e.g. residual_model=volume; "
                             "main-job: run config overrides, e.g. backend.rounds=2")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)
    jobs = {"synthetic": synthetic, "scaling": scaling, "tum": tum, "main-job": main_job}
    for name in (["synthetic", "scaling", "tum"] if args.what == "all" else [args.what]):
        job_args = argparse.Namespace(**vars(args))
        if job_args.prior is None:
            job_args.prior = "analytic-box" if name == "tum" else "analytic"
        if job_args.sources is None:
            job_args.sources = ["open3d-rgbd", "kiss-icp"] if name == "tum" else ["kiss-icp", "open3d-rgbd"]
        if job_args.scenes is None:
            job_args.scenes = mj.MainJobConfig.scenes if name == "main-job" else 3
        if job_args.lm_iterations is None:
            job_args.lm_iterations = 3 if name == "scaling" else 30
        start = time.perf_counter()
        print(f"\n## {name}\n", flush=True)
        jobs[name](job_args)
        print(f"\n{name}: {time.perf_counter() - start:.0f} s wall", flush=True)


if __name__ == "__main__":
    main()

"""Smoke tests of the back-end benchmarks (gom_graph_bench.graph) at minimal sizes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gom_graph.data.generate import generate_dataset
from gom_graph.errors import InputError
from gom_graph.graph.association import AssociationConfig
from gom_graph_bench import graph as gb


def test_loglog_slope_recovers_powers():
    x = [10, 20, 40, 80]
    assert gb.loglog_slope(x, [2.0 * v for v in x]) == pytest.approx(1.0)
    assert gb.loglog_slope(x, [0.1 * v ** 2 for v in x]) == pytest.approx(2.0)
    # one distinct size, or zero counts (no rendering factor): no slope, not an SVD error
    assert np.isnan(gb.loglog_slope([40, 40], [1.0, 2.0]))
    assert np.isnan(gb.loglog_slope([0, 0], [1.0, 2.0]))


def _pose(x):
    from gom_graph.types import ObjectPose

    return ObjectPose(np.eye(3), np.array([x, 0.0, 0.3]), np.full(3, 0.2))


def test_objects_are_scored_by_the_pipeline_evaluation():
    """Matching is the pipeline's (``match_ground_truth``): gated by distance, and a mapped
    object of another category never matches, however close."""
    import torch

    from gom_graph.results import MappedObject, MapResult
    from gom_graph.types import GroundTruthObject

    mapped = [MappedObject(7, "chair", "chair", _pose(0.05), torch.zeros(3)),
              MappedObject(8, "box", "box", _pose(2.1), torch.zeros(3)),
              MappedObject(9, "sofa", "sofa", _pose(4.02), torch.zeros(3))]
    truth = [GroundTruthObject(1, "chair", _pose(0.0), None),
             GroundTruthObject(2, "box", _pose(3.0), None),
             GroundTruthObject(3, "table", _pose(4.0), None)]
    setup = gb.PriorSetup(None, None, lambda latent: None, "none")
    scores = gb.evaluate_map(MapResult(mapped, {}), [], truth, setup, max_distance=0.5)
    assert scores.n_truth == 3 and scores.n_matched == 1  # box too far, sofa is no table
    assert scores.iou == pytest.approx((1 - 0.05 / 0.4) / (1 + 0.05 / 0.4) / 3)
    assert np.isnan(scores.cd) and np.isnan(scores.ate)  # no meshes, no keyframes


def test_odometry_is_the_pipeline_stage_with_fixed_keyframes(tmp_path: Path):
    from gom_graph.data.synthetic import SyntheticSequence

    [path] = generate_dataset(tmp_path, 1, "test", 0, trajectory="one-sided", n_frames=7,
                              width=64, height=48)
    frames = list(SyntheticSequence(path))
    run = gb.run_odometry(frames, "ground-truth", 3)
    assert run.odometry.keyframes == [0, 3, 6] and len(run.keyframe_poses) == 3
    assert all(np.allclose(T, frames[k].T_world_cam) for T, k in zip(run.keyframe_poses, [0, 3, 6]))
    assert isinstance(run.noise, list) and len(run.noise) == 2  # one covariance per keyframe step
    assert all(c.shape == (6, 6) for c in run.noise) and gb.unreliable_steps(run) == 0
    scaled = gb.run_odometry(frames, "ground-truth", 3, noise_scale=10.0)
    assert np.allclose(scaled.noise[0], 100.0 * run.noise[0])
    assert np.allclose(gb.median_sigmas(scaled.noise), 10.0 * gb.median_sigmas(run.noise))


def test_run_solve_scaling_smoke():
    from gom_graph.factors.rendering import RenderFactorConfig
    from gom_graph.observation_model import ObservationModel

    small_masks = RenderFactorConfig(model=ObservationModel(min_mask_pixels=20))  # 64 x 48 images
    config = gb.SolveScalingConfig(keyframes=(3, 5), objects=(1, 2), width=64, height=48,
                                   lm_iterations=1, factor=small_masks)
    rows = gb.run_solve_scaling(config)
    assert [(r["keyframes"], r["objects"]) for r in rows] == [(3, 1), (5, 1), (3, 2), (5, 2)]
    for row in rows:
        assert row["render_factors"] >= row["keyframes"] * row["objects"] // 2
        assert row["round_s"] > 0 and row["iterations"] == 1
        assert row["error_final"] < row["error_initial"], row
    slopes = gb.scaling_slopes(rows)
    assert set(slopes) >= {"vs keyframes, 1 objects", "vs objects, 3 keyframes"}
    assert all(np.isfinite(v) for v in slopes.values())


def test_run_solve_scaling_alternates_linearisations_with_equal_results():
    """With the trained decoder, the closed-form point Jacobian and forward-mode AD through the
    network give the same round (errors equal to rounding); rows alternate between them."""
    from gom_graph.factors.rendering import RenderFactorConfig
    from gom_graph.observation_model import ObservationModel

    small_masks = RenderFactorConfig(model=ObservationModel(min_mask_pixels=20))
    config = gb.SolveScalingConfig(keyframes=(4,), objects=(1,), lm_iterations=2, field="decoder",
                                   factor=small_masks, jacobians=("closed-form", "forward-ad"),
                                   repeats=2)
    rows = gb.run_solve_scaling(config)
    assert [(r["jacobian"], r["repeat"]) for r in rows] == [
        ("closed-form", 0), ("forward-ad", 0), ("closed-form", 1), ("forward-ad", 1)]
    for row in rows[1:]:
        assert row["error_final"] < row["error_initial"]
        np.testing.assert_allclose(row["error_final"], rows[0]["error_final"], rtol=1e-9)
    means = gb.scaling_means(rows)
    assert [(m["jacobian"], m["runs"]) for m in means] == [("closed-form", 2), ("forward-ad", 2)]
    with pytest.raises(InputError):
        gb.run_solve_scaling(dataclasses.replace(config, jacobians=("reverse",)))


def test_run_solve_scaling_alternates_search_grids():
    """Rows alternate between the direct search and the grid search; both rounds lower the
    error to nearly the same value (the grid search finds the same surfaces but on a few rays)."""
    from gom_graph.factors.rendering import RenderFactorConfig
    from gom_graph.observation_model import ObservationModel

    small_masks = RenderFactorConfig(model=ObservationModel(min_mask_pixels=20))
    config = gb.SolveScalingConfig(keyframes=(4,), objects=(1,), lm_iterations=2, field="decoder",
                                   factor=small_masks, search_grids=(0, 48), seeds=(0, 1))
    rows = gb.run_solve_scaling(config)
    assert [(r["seed"], r["search_grid"]) for r in rows] == [(0, 0), (0, 48), (1, 0), (1, 48)]
    for row in rows:
        assert row["error_final"] < row["error_initial"]
    assert rows[0]["error_initial"] != pytest.approx(rows[2]["error_initial"]), "seeds differ"
    for direct, grid in (rows[:2], rows[2:]):
        # scored by the first variant's objective (the direct search): its own error there
        np.testing.assert_allclose(direct["error_final_reference"], direct["error_final"], rtol=1e-12)
        np.testing.assert_allclose(grid["error_final_reference"], direct["error_final"], rtol=0.02)
    means = gb.scaling_means(rows)
    assert [(m["search_grid"], m["runs"]) for m in means] == [(0, 2), (48, 2)]
    default = gb.run_solve_scaling(dataclasses.replace(config, search_grids=(None,)))
    assert default[0]["search_grid"] == RenderFactorConfig().search_grid
    for bad in ((1,), ()):
        with pytest.raises(InputError):
            gb.run_solve_scaling(dataclasses.replace(config, search_grids=bad))


def test_run_odometry_vs_graph_smoke(tmp_path: Path):
    config = gb.OdometryGraphConfig(
        data_root=tmp_path, trajectories=("one-sided",), n_scenes=1, n_frames=12, width=64,
        height=48, keyframe_stride=3, pose_sources=("open3d-rgbd",), chamfer_samples=200,
        min_mask_pixels=20,
        backend=gb.fast_backend(rounds=1, lm_max_iterations=2,
                                association=AssociationConfig(min_frames=2)))
    rows = gb.run_odometry_vs_graph(config)
    assert len(rows) == 1
    row = rows[0]
    assert row["keyframes"] == 4 and row["source"] == "open3d-rgbd"
    assert np.isfinite(row["ate_odometry"]) and np.isfinite(row["ate_graph"])
    assert 0.0 <= row["iou"] <= 1.0 and 0.0 <= row["iou_gt_cameras"] <= 1.0
    assert row["objects"] >= 1
    assert row["mapped_gt_cameras"] >= 1 and np.isfinite(row["cd_gt_cameras"])
    assert row["iou_gt_cameras"] > 0.1
    summary = gb.summarise_odometry_vs_graph(rows)
    assert {s["trajectory"] for s in summary} == {"one-sided", "all"}
    assert "| trajectory |" in gb.markdown_table(summary, ["trajectory", "ate_graph"])
    # the generated sequences are reused, not regenerated
    again = gb.ensure_sequences(config, "one-sided")
    assert again == [tmp_path / "one-sided_12f_64x48_s0" / "test_0000"]


def _fake_tum(root: Path) -> Path:
    """A TUM-layout folder (rgb.txt, depth.txt, groundtruth.txt) from a synthetic walk."""
    from PIL import Image

    from gom_graph.data.synthetic import SyntheticSequence
    from gom_graph.geometry import so3_log

    seq_path = generate_dataset(root / "syn", 1, "test", 0, trajectory="one-sided", n_frames=6,
                                width=160, height=120)[0]
    sequence = SyntheticSequence(seq_path)
    tum = root / "tum_fr3_fake"
    (tum / "rgb").mkdir(parents=True)
    (tum / "depth").mkdir()
    rgb, depth, gt = [], [], []
    for frame in sequence:
        stamp = 100.0 + frame.index
        Image.fromarray(frame.colour).save(tum / "rgb" / f"{stamp:.6f}.png")
        raw = (np.nan_to_num(frame.depth) * 5000).astype(np.uint16)
        Image.fromarray(raw).save(tum / "depth" / f"{stamp:.6f}.png")
        rgb.append(f"{stamp:.6f} rgb/{stamp:.6f}.png")
        depth.append(f"{stamp:.6f} depth/{stamp:.6f}.png")
        from scipy.spatial.transform import Rotation

        q = Rotation.from_rotvec(so3_log(frame.T_world_cam[:3, :3])).as_quat()
        t = frame.T_world_cam[:3, 3]
        gt.append(f"{stamp:.6f} " + " ".join(f"{v:.6f}" for v in [*t, *q]))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (tum / name).write_text("\n".join(lines) + "\n")
    intr = sequence.intrinsics
    import json

    (tum / "camera.json").write_text(json.dumps(intr.to_dict() | {"depth_scale": 5000.0}))
    return tum


def test_run_tum_cabinet_graph_smoke(tmp_path: Path):
    tum = _fake_tum(tmp_path)
    config = gb.TumCabinetGraphConfig(
        data=tum, pose_sources=("open3d-rgbd",), frame_stride=2,
        backend=gb.fast_backend(rounds=1, lm_max_iterations=2,
                                association=AssociationConfig(voxel_size=0.25, min_overlap=0.05,
                                                              min_frames=1)))
    rows = gb.run_tum_cabinet_graph(config)
    assert len(rows) == 1 and rows[0]["frames"] == 3
    assert np.isfinite(rows[0]["ate_odometry"]) and np.isfinite(rows[0]["ate_graph"])
    assert rows[0]["objects"] >= 1


def test_tum_cabinet_graph_missing_data_is_input_error(tmp_path: Path):
    from gom_graph.errors import InputError

    with pytest.raises(InputError, match="absent"):
        gb.run_tum_cabinet_graph(gb.TumCabinetGraphConfig(data=tmp_path / "nowhere"))


def test_the_scaling_command_passes_rendering_factor_overrides(monkeypatch):
    from gom_graph_bench.commands import graph as command

    seen = []
    monkeypatch.setattr(gb, "run_solve_scaling", lambda config, progress=None: seen.append(config) or [])
    command.main(["scaling", "--keyframes", "4", "--objects", "1", "--min-mask-pixels", "20",
                  "--set", "residual_model=volume"])
    measured = seen[-1]  # after the warm-up
    assert measured.factor.residual_model == "volume"
    assert measured.factor.model.min_mask_pixels == 20

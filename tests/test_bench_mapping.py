"""The per-object mapping benchmark harness, end to end on a tiny generated scene."""

from dataclasses import replace

import numpy as np

from gom_graph_bench.mapping import (MappingBenchConfig, Trial, prompt_for, run, select_views,
                                     table_paired, train_half_extents, warm_up, write_results,
                                     wrong_category)
from gom_graph.data.generate import generate_dataset
from gom_graph.data.procedural import CATEGORIES
from gom_graph.data.synthetic import SyntheticSequence
from gom_graph.mapping.object_mapper import MapperConfig
from gom_graph.shape.renderer import RenderConfig
from test_initialisation import tiny_prior


def test_prompts_and_wrong_categories() -> None:
    assert prompt_for("chair", "precise") == "a chair"
    assert prompt_for("chair", "an object") == "an object"
    for category in CATEGORIES:
        assert wrong_category(category) != category
        assert prompt_for(category, "wrong") == f"a {wrong_category(category)}"


def test_typical_sizes_come_from_the_train_split() -> None:
    sizes = train_half_extents(n_per_category=3)
    assert set(sizes) == set(CATEGORIES)
    assert all(len(v) == 3 and min(v) > 0.05 for v in sizes.values())
    assert sizes["bed"][0] > sizes["chair"][0]  # beds are longer than chairs


def test_benchmark_runs_and_writes_tables(tmp_path) -> None:
    [path] = generate_dataset(tmp_path / "data", 1, "test", 3, "one-sided", n_frames=4,
                              width=80, height=60)
    sequence = SyntheticSequence(path)
    gt = sequence.ground_truth()[0]
    views = select_views(sequence, gt.object_id, 2, min_pixels=20)
    assert len(views) == 2 and views == sorted(views)
    assert select_views(sequence, gt.object_id, 5, min_pixels=20) == []  # only 4 frames

    mapper = MapperConfig(iterations=2, rays_per_iteration=32, points_per_iteration=16,
                          mesh_resolution=12, render=RenderConfig(n_samples=8))
    config = MappingBenchConfig(views=(1, 2), modes=("joint", "no-prior", "scratch"),
                                ablation_modes=("direct-diffuse",), ablation_views=2,
                                prompt_variants=("an object",), recon=True, min_mask_pixels=20,
                                max_objects=1, chamfer_samples=200, mapper=mapper)
    trials = run([path], tiny_prior(), config)
    kinds = {(t.views, t.mode, t.prompt_kind, t.pose_source) for t in trials}
    assert (2, "joint", "precise", "ground-truth") in kinds and (1, "no-prior", "precise", "estimated") in kinds
    assert len(trials) == len(kinds) == 2 * 3 + 1 + 1 + 2
    done = [t for t in trials if not t.error]
    assert done, [t.error for t in trials]
    assert all(0.0 <= t.iou_aabb <= 1.0 and t.seconds > 0 for t in done)
    # F at 2 cm is never above F at 5 cm; 2 of the 4 frames are held out of 2-view fits
    assert all(t.fscore_2cm <= t.fscore + 1e-9 for t in done if np.isfinite(t.fscore))
    two = [t for t in done if t.views == 2 and t.pose_source == "estimated"]
    assert two and all(0.0 <= t.colour_error <= 1.0 for t in two)
    recon = [t for t in done if t.pose_source == "ground-truth"]
    assert all(t.iou_aabb > 0.999 for t in recon)  # the ground-truth pose is kept
    assert all(t.yaw_error < 1e-3 for t in recon), [t.yaw_error for t in recon]
    assert all(0 <= t.yaw_error <= 180 for t in done)
    md = write_results(trials, replace(config), tmp_path / "out", "test")
    assert "Table 1" in md and "| GOM (joint) |" in md and "| vMAP-like (scratch) |" in md
    assert "F@2cm 2v" in md and "colour err 2v" in md and "CD 2v / 2v" in md
    assert "yaw <= 15 deg, 2v" in md and "lower mean CD (Mapping) in" in md
    assert (tmp_path / "out" / "trials.csv").read_text().count("\n") == len(trials) + 1
    assert (tmp_path / "out" / "cd_by_views.csv").read_text().startswith("method,n_views,chamfer")
    assert np.isfinite([t.iou_aabb for t in done]).all()


def test_warm_up_maps_before_the_trials_and_leaves_their_results(tmp_path) -> None:
    [path] = generate_dataset(tmp_path / "data", 1, "test", 3, "one-sided", n_frames=3,
                              width=80, height=60)
    mapper = MapperConfig(iterations=3, rays_per_iteration=32, points_per_iteration=16,
                          mesh_resolution=12, render=RenderConfig(n_samples=8))
    config = MappingBenchConfig(views=(2,), modes=("joint", "no-prior"), ablation_modes=(),
                                prompt_variants=(), recon=False, min_mask_pixels=20,
                                max_objects=1, chamfer_samples=200, colour_views=0,
                                mapper=mapper)
    prior, sequence = tiny_prior(), SyntheticSequence(path)
    gt = sequence.ground_truth()[0]
    assert warm_up(prior, replace(config, warm_up_iterations=0), sequence, gt) == 0.0
    assert warm_up(prior, config, sequence, gt) > 0.0
    cold = run([path], prior, replace(config, warm_up_iterations=0))
    warm = run([path], prior, config)
    assert len(cold) == len(warm) == 2 and not any(t.error for t in cold + warm)
    for a, b in zip(cold, warm):  # every mapper call seeds its own generators
        assert (a.mode, a.cd, a.iou_aabb, a.yaw_error) == (b.mode, b.cd, b.iou_aabb, b.yaw_error)


def test_paired_table_compares_the_same_objects() -> None:
    def trial(obj: int, mode: str, cd: float, error: str = "") -> Trial:
        return Trial("s", obj, "chair", 3, mode, "precise", "a chair", "estimated", cd=cd,
                     error=error)

    trials = [trial(1, "joint", 0.01), trial(1, "no-prior", 0.02),
              trial(2, "joint", 0.05), trial(2, "no-prior", 0.04),
              trial(3, "joint", 0.01), trial(3, "no-prior", 0.03, error="diverged"),
              trial(4, "joint", 0.02)]  # no baseline: not compared
    md = table_paired(trials, MappingBenchConfig(views=(1, 3), recon=False))
    rows = [line for line in md.splitlines() if line.startswith("| 3 ")]
    assert len(rows) == 1 and "| 1v" not in md
    cells = [c.strip() for c in rows[0].strip("|").split("|")]
    assert cells[2] == "2" and cells[3] == "50%"  # objects 1 and 2 only
    assert cells[4] == "3.00" and cells[5] == "3.00"  # medians of (1, 5) and (2, 4) cm
    assert float(cells[6]) == 0.875  # median of 0.5 and 1.25

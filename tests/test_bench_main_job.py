"""The main-job benchmark: scoring of estimated against ground-truth cameras (fake runs)."""

from __future__ import annotations

from pathlib import Path

import pytest

from gom_graph.errors import InputError
from gom_graph.pipeline import RunSummary
from gom_graph.results import MapResult
from gom_graph_bench import main_job as mj


def _summary(ious: dict[int, float], ate: float, ate_odometry: float, cd: float,
             undone: float = 0.0) -> RunSummary:
    metrics = {k + 100: {"ground_truth_id": float(k), "iou_aabb": v} for k, v in ious.items()}
    stats = {"n_objects": 4.0, "rounds": 2.0, "refinements_undone": undone}
    return RunSummary(Path("out"), "seq", 30, MapResult([], {}, stats=stats), metrics,
                      {"ate_rmse": ate, "ate_odometry_rmse": ate_odometry, "mean_chamfer": cd},
                      [], 1.0)


def test_a_missed_object_scores_zero_on_the_objects_any_run_matched():
    runs = {"ground-truth": _summary({1: 0.8, 2: 0.6}, 0.0, 0.0, 0.04, undone=2.0),
            "kiss-icp": _summary({1: 0.7, 3: 0.5}, 0.02, 0.10, 0.05, undone=6.0)}
    (row,) = mj.scene_rows(Path("scene"), runs)
    assert row["objects"] == 3  # 1, 2 and 3: the union of both runs' matches
    assert row["iou"] == pytest.approx((0.7 + 0.0 + 0.5) / 3)
    assert row["iou_gt_cameras"] == pytest.approx((0.8 + 0.6 + 0.0) / 3)
    assert row["iou_gap"] == pytest.approx(row["iou_gt_cameras"] - row["iou"])
    assert row["ate_ratio"] == pytest.approx(0.2)
    assert (row["cd"], row["cd_gt_cameras"]) == (0.05, 0.04)
    # refinements undone of 4 objects x 2 rounds
    assert (row["undone"], row["undone_gt_cameras"]) == (0.75, 0.25)


def test_summary_keeps_the_worst_scene():
    rows = [{"source": "open3d-rgbd", "ate_odometry": 0.01, "ate_graph": 0.012, "ate_ratio": 1.2,
             "iou": 0.6, "iou_gt_cameras": 0.7, "iou_gap": 0.1, "cd": 0.05, "cd_gt_cameras": 0.04,
             "undone": 0.5, "undone_gt_cameras": 0.25},
            {"source": "open3d-rgbd", "ate_odometry": 0.03, "ate_graph": 0.012, "ate_ratio": 0.4,
             "iou": 0.7, "iou_gt_cameras": 0.7, "iou_gap": 0.0, "cd": 0.04, "cd_gt_cameras": 0.04,
             "undone": 0.0, "undone_gt_cameras": 0.25}]
    (summary,) = mj.summarise_main_job(rows)
    assert summary["sequences"] == 2
    assert summary["ate_ratio"] == pytest.approx(0.012 / 0.02)
    assert summary["worst_ate_ratio"] == 1.2 and summary["worst_iou_gap"] == 0.1
    assert summary["iou_gap"] == pytest.approx(0.05)
    assert summary["undone"] == pytest.approx(0.25)


def test_every_scene_is_mapped_with_the_reference_first(tmp_path: Path, monkeypatch):
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    (tmp_path / "dataset.json").write_text('{"sequences": [{"path": "a"}, {"path": "b"}]}')
    calls = []

    def fake(path, source, out, overrides):
        calls.append((path.name, source, overrides))
        return _summary({1: 0.7 if source == "kiss-icp" else 0.8}, 0.01, 0.05, 0.04)

    monkeypatch.setattr(mj, "map_with", fake)
    rows = mj.run_main_job(mj.MainJobConfig(tmp_path, ("kiss-icp",), overrides=("seed=1",)))
    assert calls == [("a", "ground-truth", ("seed=1",)), ("a", "kiss-icp", ("seed=1",)),
                     ("b", "ground-truth", ("seed=1",)), ("b", "kiss-icp", ("seed=1",))]
    assert [r["sequence"] for r in rows] == ["a", "b"]
    assert all(r["iou_gap"] == pytest.approx(0.1) for r in rows)


def test_bad_requests_are_input_errors(tmp_path: Path):
    with pytest.raises(InputError, match="reference"):
        mj.run_main_job(mj.MainJobConfig(tmp_path, ("ground-truth",)))
    with pytest.raises(InputError, match="no sequence folder"):
        mj.run_main_job(mj.MainJobConfig(tmp_path / "missing"))


def test_the_command_maps_four_sequences_unless_told(tmp_path: Path, monkeypatch):
    from gom_graph_bench.commands import graph as command

    seen = []
    monkeypatch.setattr(mj, "run_main_job", lambda config, progress: seen.append(config) or [])
    command.main(["main-job", "--data", str(tmp_path)])
    command.main(["main-job", "--data", str(tmp_path), "--scenes", "2", "--sources", "kiss-icp"])
    assert [(c.scenes, c.sources) for c in seen] == [(4, ("kiss-icp", "open3d-rgbd")),
                                                     (2, ("kiss-icp",))]

"""Output folder: atomic writes, map.json contents, meshes, TUM trajectory, config round trip."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from fakes_io import fake_components, fake_map_sequence, make_frame
from gom_graph import pipeline
from gom_graph.stages.evaluation import match_ground_truth
from gom_graph.stages.outputs import crop_views
from gom_graph.config import config_from_dict, config_to_yaml, load_config, read_yaml
from gom_graph.errors import InputError
from gom_graph.io import outputs
from gom_graph.io.atomic import STAGING_PREFIX, atomic_output_dir, atomic_write_text
from gom_graph.viz.sink import NullSink


def _result():
    frames = [make_frame(i, {1: "chair", 2: "table"}) for i in range(3)]
    return fake_map_sequence(frames, [f.T_world_cam for f in frames], None, None, None, NullSink())


def test_write_outputs_layout_and_map_json(tmp_path):
    result = _result()
    extras = outputs.OutputExtras(object_metrics={1: {"chamfer": 0.01}}, map_metrics={"ate_rmse": 0.0},
                                  views={1: [np.zeros((5, 6, 3), np.uint8)]}, config_yaml="seed: 0\n")
    outputs.write_outputs(tmp_path, result, extras)
    doc = json.loads((tmp_path / "map.json").read_text())
    assert [o["id"] for o in doc["objects"]] == [1, 2]
    chair = doc["objects"][0]
    assert chair["category"] == "chair" and chair["prompt"] == "chair"
    obj = result.objects[0]
    np.testing.assert_allclose(chair["pose"]["t"], obj.pose.t_world_obj)
    np.testing.assert_allclose(chair["pose"]["R"], obj.pose.R_world_obj)
    np.testing.assert_allclose(chair["pose"]["scale"], obj.pose.scale)
    angle = np.linalg.norm(chair["pose"]["rotvec"])
    assert angle == pytest.approx(0.3, abs=1e-9)  # rot_z(0.3 * id)
    np.testing.assert_allclose(chair["box_corners_world"], obj.pose.box_corners())
    assert chair["metrics"] == {"chamfer": 0.01}
    assert "metrics" not in doc["objects"][1]
    assert doc["metrics"]["ate_rmse"] == 0.0 and doc["stats"]["graph_error"] == pytest.approx(0.1)
    for key in ("mesh_ply", "mesh_glb", "latent"):
        assert (tmp_path / chair["files"][key]).is_file(), key
    assert (tmp_path / chair["files"]["views"][0]).is_file()
    assert torch.load(tmp_path / chair["files"]["latent"]).shape == (4, 8, 8, 8)
    assert (tmp_path / "config.yaml").read_text() == "seed: 0\n"


def test_meshes_keep_vertex_colours(tmp_path):
    result = _result()
    outputs.write_outputs(tmp_path, result)
    stem = outputs.object_stem(result.objects[0])
    for ext in ("ply", "glb"):
        mesh = trimesh.load(tmp_path / "objects" / f"{stem}.{ext}", force="mesh")
        np.testing.assert_allclose(mesh.bounds, result.objects[0].mesh_world.bounds, atol=1e-5)
        assert np.all(np.asarray(mesh.visual.vertex_colors)[:, :3] == (200, 60, 60)), ext


def test_object_without_mesh_has_no_mesh_files(tmp_path):
    result = _result()
    result.objects[0].mesh_world = None
    outputs.write_outputs(tmp_path, result)
    files = json.loads((tmp_path / "map.json").read_text())["objects"][0]["files"]
    assert "mesh_ply" not in files and "latent" in files


def test_trajectory_tum_round_trip(tmp_path):
    result = _result()
    outputs.write_outputs(tmp_path, result)
    lines = [l for l in (tmp_path / "trajectory.txt").read_text().splitlines() if not l.startswith("#")]
    assert len(lines) == 3 and all(len(l.split()) == 8 for l in lines)
    stamps, poses = outputs.read_trajectory_tum(tmp_path / "trajectory.txt")
    np.testing.assert_allclose(stamps, [0.0, 0.1, 0.2])
    for i, T in enumerate(poses):
        np.testing.assert_allclose(T, result.T_world_cam[i], atol=1e-5)


def test_read_trajectory_rejects_bad_lines(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("0 1 2 3\n")
    with pytest.raises(InputError, match="expected 8 values"):
        outputs.read_trajectory_tum(path)


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    target = tmp_path / "a.txt"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    assert target.read_text() == "two"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]


def test_atomic_output_dir_commits_and_cleans_up(tmp_path):
    final = tmp_path / "out"
    with atomic_output_dir(final) as staging:
        assert staging.parent == tmp_path and staging.name.startswith(STAGING_PREFIX)
        (staging / "x").write_text("1")
        assert not final.exists()
    assert (final / "x").read_text() == "1"
    with pytest.raises(RuntimeError):
        with atomic_output_dir(final, overwrite=True) as staging:
            (staging / "x").write_text("2")
            raise RuntimeError("boom")
    assert (final / "x").read_text() == "1"  # the old output survives a failed overwrite
    with atomic_output_dir(final, overwrite=True) as staging:
        (staging / "y").write_text("3")
    assert sorted(p.name for p in final.iterdir()) == ["y"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_atomic_output_dir_refuses_existing_without_overwrite(tmp_path):
    (tmp_path / "out").mkdir()
    with pytest.raises(InputError, match="--overwrite"):
        with atomic_output_dir(tmp_path / "out"):
            pass


def test_run_map_writes_complete_folder(tmp_path):
    config = load_config(overrides=["output.recording=false"])
    summary = pipeline.run_map(tmp_path / "seq", tmp_path / "out", config,
                               components=fake_components(), show_progress=False)
    out = tmp_path / "out"
    assert summary.output_dir == out
    doc = json.loads((out / "map.json").read_text())
    chair = doc["objects"][0]
    assert chair["observed_frames"] == [0, 1, 2, 3]
    assert 0.0 < chair["metrics"]["iou_aabb"] < 1.0  # perturbed pose: overlapping, not equal
    assert chair["metrics"]["chamfer"] < 0.05
    assert (out / chair["files"]["ground_truth_mesh"]).is_file()
    assert doc["metrics"]["ate_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert doc["recording"] is None and not (out / "recording.rrd").exists()
    saved = read_yaml(out / "config.yaml")
    assert config_from_dict(saved) == config  # the saved config reproduces the run's config


def test_config_yaml_round_trip_with_overrides():
    config = load_config(overrides=["dataset.stride=3", "prior.prompts={chair: a wooden chair}",
                                    "evaluation.fscore_tau=0.1", "dataset.max_frames=null"])
    assert config.dataset.stride == 3 and config.prior.prompts == {"chair": "a wooden chair"}
    assert config.evaluation.fscore_tau == 0.1 and config.dataset.max_frames is None
    import yaml

    assert config_from_dict(yaml.safe_load(config_to_yaml(config))) == config


def test_no_staging_folders_left_after_runs(tmp_path):
    config = load_config(overrides=["output.recording=false"])
    pipeline.run_map(tmp_path / "seq", tmp_path / "out", config, components=fake_components(),
                     show_progress=False)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(STAGING_PREFIX)]


def test_ground_truth_matching_ignores_ids():
    from fakes_io import coloured_box, gt_pose
    from gom_graph.results import MappedObject
    from gom_graph.types import GroundTruthObject

    truth = [GroundTruthObject(k, c, gt_pose(k), coloured_box(gt_pose(k))) for k, c in
             ((1, "chair"), (2, "table"), (7, "sofa"))]
    mapped = [MappedObject(10, "table", "table", gt_pose(2), torch.zeros(1)),
              MappedObject(11, "chair", "chair", gt_pose(1), torch.zeros(1)),
              MappedObject(12, "bed", "bed", gt_pose(9), torch.zeros(1))]  # far from everything
    matches = match_ground_truth(mapped, truth, max_distance=0.5)
    assert {k: v.object_id for k, v in matches.items()} == {10: 2, 11: 1}


def test_view_crops_without_instance_masks_use_the_projected_box():
    from fakes_io import camera_pose, coloured_box
    from gom_graph.results import MappedObject
    from gom_graph.types import ObjectPose

    frame = make_frame(0)
    frame.instance_mask, frame.instance_labels = None, {}
    # a box 2 m in front of the camera (camera looks along world +x from y = 0, z = 0.5)
    pose = ObjectPose(np.eye(3), [2.0, 0.0, 0.5], [0.2, 0.2, 0.2])
    obj = MappedObject(5, "box", "box", pose, torch.zeros(1), coloured_box(pose), [], [0])
    crops = crop_views([frame], obj, n=2)
    assert len(crops) == 1
    h, w = crops[0].shape[:2]
    assert 4 < w < 32 and 4 < h < 24  # a crop around the box, not the whole frame


def test_object_code_round_trip(tmp_path):
    from gom_graph.shape.detail import DetailSpec

    result = _result()
    spec = DetailSpec(sdf_resolution=4, colour_resolution=3)
    chair, table = result.objects
    chair.detail = torch.linspace(-0.2, 0.3, spec.size)
    chair.base = "sphere"
    outputs.write_outputs(tmp_path, result)
    doc = json.loads((tmp_path / "map.json").read_text())
    latent, detail, base = outputs.load_object_code(tmp_path, doc["objects"][0])
    assert torch.equal(latent, chair.latent) and torch.equal(detail, chair.detail)
    assert base == "sphere"
    assert torch.equal(outputs.load_object_code(tmp_path, doc["objects"][0])[0].reshape(-1),
                       chair.code()[:chair.latent.numel()])
    latent, detail, base = outputs.load_object_code(tmp_path, doc["objects"][1])
    assert detail is None and base == "decoder" and "detail" not in doc["objects"][1]["files"]
    (tmp_path / doc["objects"][0]["files"]["detail"]).unlink()
    with pytest.raises(InputError):
        outputs.load_object_code(tmp_path, doc["objects"][0])

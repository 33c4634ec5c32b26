"""The rerun recording: entity tree, timelines, blueprint, read back from the file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rerun.chunk import RrdReader

from fakes_io import fake_components, fake_map_sequence, make_frame
from gom_graph import pipeline
from gom_graph.config import load_config
from gom_graph.viz.rerun_sink import MAX_CAMERA_VIEWS, RerunSink


def _record(path, n_frames=3):
    sink = RerunSink(path)
    frames = [make_frame(i, {1: "chair", 2: "table"}) for i in range(n_frames)]
    result = fake_map_sequence(frames, [f.T_world_cam for f in frames], None, None, None, sink)
    for frame in frames:
        sink.log_frame(frame, result.T_world_cam[frame.index])
    for obj in result.objects:
        sink.log_object(obj)
    sink.log_trajectory(np.array([T[:3, 3] for T in result.T_world_cam.values()]))
    sink.close()
    return result


def _chunks(path):
    return RrdReader(str(path)).stream().to_chunks()


def _entities(path) -> dict[str, set[str]]:
    entities: dict[str, set[str]] = {}
    for chunk in _chunks(path):
        entities.setdefault(str(chunk.entity_path), set()).update(chunk.timeline_names)
    return entities


def test_entity_tree_and_timelines(tmp_path):
    path = tmp_path / "rec.rrd"
    _record(path)
    entities = _entities(path)
    for k in range(3):
        base = f"/world/cameras/{k:04d}"
        for entity in (base, f"{base}/image", f"{base}/depth", f"{base}/masks"):
            assert "frame" in entities[entity], entity
    for object_id in (1, 2):
        base = f"/world/objects/{object_id:03d}"
        for entity in (base, f"{base}/mesh", f"{base}/box"):
            assert "iteration" in entities[entity], entity
    assert "/world/trajectory" in entities
    assert "iteration" in entities["/scalars/loss/total"]
    assert "frame" not in entities["/scalars/loss/total"]


def _columns(path, entity: str) -> set[str]:
    names: set[str] = set()
    for chunk in _chunks(path):
        if str(chunk.entity_path) == entity:
            names.update(chunk.to_record_batch().schema.names)
    return names


def test_archetypes_logged(tmp_path):
    path = tmp_path / "rec.rrd"
    _record(path)
    camera = " ".join(_columns(path, "/world/cameras/0000"))
    assert "Pinhole" in camera and "Transform3D" in camera
    obj = " ".join(_columns(path, "/world/objects/001"))
    assert "Transform3D:scale" in obj
    mesh = " ".join(_columns(path, "/world/objects/001/mesh"))
    assert "vertex_colors" in mesh and "vertex_positions" in mesh
    box = " ".join(_columns(path, "/world/objects/001/box"))
    assert "Boxes3D:labels" in box
    assert "LineStrips3D" in " ".join(_columns(path, "/world/trajectory"))


def test_object_scale_and_label_values(tmp_path):
    path = tmp_path / "rec.rrd"
    result = _record(path)
    for chunk in _chunks(path):
        if str(chunk.entity_path) == "/world/objects/002":
            batch = chunk.to_record_batch()
            column = next(n for n in batch.schema.names if n.endswith("Transform3D:scale"))
            scale = np.array(batch.column(column).to_pylist()[0]).reshape(-1)
            np.testing.assert_allclose(scale, result.objects[1].pose.scale, rtol=1e-6)
        if str(chunk.entity_path) == "/world/objects/002/box":
            batch = chunk.to_record_batch()
            column = next(n for n in batch.schema.names if n.endswith("Boxes3D:labels"))
            assert batch.column(column).to_pylist()[0] == ["2: table"]


def _blueprint_views(path) -> list[tuple[str, str]]:
    """(view class, space origin) of every view in the recording's blueprint."""
    reader = RrdReader(str(path))
    stores = reader.blueprints()
    assert stores, "no blueprint in the recording"
    views = []
    for chunk in reader.stream(store=stores[0]).to_chunks():
        batch = chunk.to_record_batch()
        kind = [n for n in batch.schema.names if n.endswith("class_identifier")]
        origin = [n for n in batch.schema.names if n.endswith("space_origin")]
        if kind and origin:
            views.append((batch.column(kind[0]).to_pylist()[0][0],
                          batch.column(origin[0]).to_pylist()[0][0]))
    return views


def test_blueprint_lays_out_3d_camera_and_time_series_views(tmp_path):
    path = tmp_path / "rec.rrd"
    _record(path, n_frames=5)
    views = set(_blueprint_views(path))
    assert ("3D", "world") in views
    assert ("TimeSeries", "scalars") in views
    cameras = sorted(origin for kind, origin in views if kind == "2D")
    assert cameras == [f"world/cameras/{k:04d}" for k in range(MAX_CAMERA_VIEWS)]


def test_pipeline_writes_recording(tmp_path):
    config = load_config()
    pipeline.run_map(tmp_path / "seq", tmp_path / "out", config, components=fake_components(),
                     show_progress=False)
    doc = json.loads((tmp_path / "out" / "map.json").read_text())
    assert doc["recording"] == "recording.rrd"
    entities = _entities(tmp_path / "out" / "recording.rrd")
    assert "/world/objects/001/mesh" in entities and "/world/cameras/0003/image" in entities

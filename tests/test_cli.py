"""The command line: help texts, map / demo / generate / report / view / bench on fakes."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from fakes_io import fake_components
from gom_graph import cli, pipeline

runner = CliRunner()
COMMANDS = ("demo", "map", "generate", "train-prior", "bench", "view", "report")


@pytest.fixture
def fake_pipeline(monkeypatch):
    monkeypatch.setattr(pipeline, "default_components", lambda: fake_components())


def invoke(*args: str):
    return runner.invoke(cli.app, [str(a) for a in args])


def assert_one_line_error(result, *fragments: str) -> str:
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def test_top_level_help_lists_every_command():
    result = invoke("--help")
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.output


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_has_help(command):
    result = invoke(command, "--help")
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_map_on_fakes_prints_summary_and_writes_outputs(tmp_path, fake_pipeline):
    out = tmp_path / "out"
    result = invoke("map", tmp_path, "--format", "synthetic", "--output", out,
                    "--set", "evaluation.num_samples=500")
    assert result.exit_code == 0, result.output
    assert "chair" in result.stdout and "CD (cm)" in result.stdout
    assert "ate_rmse" in result.stdout and "ate_odometry_rmse" in result.stdout
    doc = json.loads((out / "map.json").read_text())
    assert doc["objects"][0]["category"] == "chair"
    saved = (out / "config.yaml").read_text()
    assert "num_samples: 500" in saved and "format: synthetic" in saved
    assert (out / "recording.rrd").is_file()


def test_map_with_config_file(tmp_path, fake_pipeline):
    config = tmp_path / "run.yaml"
    config.write_text("output:\n  recording: false\n  view_crops: 0\n")
    result = invoke("map", tmp_path, "-o", tmp_path / "out", "-c", config)
    assert result.exit_code == 0, result.output
    assert not (tmp_path / "out" / "recording.rrd").exists()
    assert "views" not in json.loads((tmp_path / "out" / "map.json").read_text())["objects"][0]["files"]


def test_map_overwrite_replaces_output(tmp_path, fake_pipeline):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    result = invoke("map", tmp_path, "-o", out, "--overwrite")
    assert result.exit_code == 0, result.output
    assert not (out / "stale.txt").exists() and (out / "map.json").is_file()


def _fake_generator(out_dir, n_scenes, split, seed, trajectory="one-sided", n_frames=30,
                    width=320, height=240):
    scenes = []
    for k in range(n_scenes):
        scene = out_dir / f"scene_{k:03d}"
        scene.mkdir(parents=True)
        (scene / "meta.json").write_text(json.dumps({"split": split, "frames": n_frames}))
        scenes.append(scene)
    return scenes


def test_demo_on_fakes(tmp_path, fake_pipeline, monkeypatch):
    monkeypatch.setattr(cli, "_generator", lambda: _fake_generator)
    out = tmp_path / "demo"
    result = invoke("demo", "--output", out, "--overwrite")
    assert result.exit_code == 0, result.output
    assert (out / "scene" / "scene_000" / "meta.json").is_file()
    assert (out / "map.json").is_file() and (out / "recording.rrd").is_file()
    assert "gom-graph view" in result.stdout


def test_generate_on_fakes(tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "_generator", lambda: _fake_generator)
    result = invoke("generate", "--scenes", 2, "--split", "test", "--output", tmp_path / "data")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["scene_000", "scene_001"]
    assert "scene_001" in result.stdout


def test_report_figures(tmp_path, fake_pipeline):
    run = tmp_path / "run"
    assert invoke("map", tmp_path, "-o", run).exit_code == 0
    bench = tmp_path / "bench.csv"
    with bench.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["method", "n_views", "chamfer"])
        for method, base in (("no-prior", 0.08), ("gom", 0.05)):
            for views in (1, 2, 4):
                writer.writerow([method, views, base / views])
    result = invoke("report", run, "--baseline", run, "--bench", bench, "-o", tmp_path / "report")
    assert result.exit_code == 0, result.output
    from PIL import Image

    figure = np.asarray(Image.open(tmp_path / "report" / "object_001.png").convert("RGB"))
    assert figure.shape[1] > figure.shape[0] > 100
    assert (figure < 250).any(axis=-1).mean() > 0.02  # something was drawn, not a blank page
    assert (tmp_path / "report" / "cd_vs_views.png").is_file()


def test_render_mesh_sees_the_object():
    from fakes_io import coloured_box, gt_pose
    from gom_graph.viz.report import look_at_camera, render_mesh, view_for_box

    pose = gt_pose(1)
    camera = look_at_camera(*view_for_box(pose.box_corners(), pose.R_world_obj), size=(64, 48))
    image = render_mesh(coloured_box(pose), *camera, size=(64, 48))
    assert image.shape == (48, 64, 3)
    hit = (image < 0.99).any(-1)
    assert 0.05 < hit.mean() < 0.9  # the box fills part of the frame
    assert image[hit][:, 0].mean() > image[hit][:, 2].mean()  # red vertex colours survive


def test_view_without_display(tmp_path, monkeypatch):
    recording = tmp_path / "recording.rrd"
    recording.write_bytes(b"RRF2")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert_one_line_error(invoke("view", recording), "no display", "--web")


def test_view_spawns_rerun(tmp_path, monkeypatch):
    recording = tmp_path / "recording.rrd"
    recording.write_bytes(b"RRF2")
    calls = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(cli.subprocess, "call", lambda command: calls.append(command) or 0)
    result = invoke("view", tmp_path)  # an output folder works too
    assert result.exit_code == 0, result.output
    assert calls and calls[0][0].endswith("rerun") and calls[0][-1] == str(recording)


def test_bench_unknown_suite():
    assert_one_line_error(invoke("bench", "nope"), "unknown benchmark suite", "mapping")


def test_bench_dispatches_to_script(monkeypatch):
    calls = []
    monkeypatch.setattr(cli.subprocess, "call", lambda command: calls.append(command) or 0)
    monkeypatch.setattr(cli.Path, "is_file", lambda self: True)
    result = invoke("bench", "factors", "--quick")
    assert result.exit_code == 0, result.output
    assert calls[0][1].endswith("benchmarks/" + cli.BENCH_SCRIPTS["factors"])
    assert calls[0][2:] == ["--quick"]


@pytest.mark.parametrize("suite", sorted(cli.BENCH_MODULES))
def test_bench_runs_the_installed_entry_point(suite, monkeypatch):
    calls = []
    monkeypatch.setattr(cli.subprocess, "call", lambda command: calls.append(command) or 0)
    monkeypatch.setattr(cli, "REPO_ROOT", cli.Path("/nonexistent"))  # no source checkout needed
    result = invoke("bench", suite, "--scenes", "1")
    assert result.exit_code == 0, result.output
    assert calls[0][1:] == ["-m", cli.BENCH_MODULES[suite], "--scenes", "1"]


def test_bench_script_suite_says_it_needs_a_source_checkout(tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "REPO_ROOT", tmp_path)
    line = assert_one_line_error(invoke("bench", "factors"), "source checkout", "graph")
    assert str(tmp_path / "benchmarks" / "bench_factors.py") in line


def test_bench_passes_help_through_to_the_suite(capfd):
    """``gom-graph bench graph -- --help`` runs the installed entry point for real."""
    result = invoke("bench", "graph", "--", "--help")
    assert result.exit_code == 0, result.output
    assert "usage: gom-graph bench graph" in capfd.readouterr().out


def test_verbose_logs_skips(tmp_path, monkeypatch):
    from fakes_io import make_frame

    frames = [make_frame(i, {1: "chair", 2: "table"} if i == 0 else {1: "chair"}) for i in range(3)]
    monkeypatch.setattr(pipeline, "default_components", lambda: fake_components(frames))
    result = invoke("-v", "map", tmp_path, "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    assert "object 2" in result.stderr and "min_views" in result.stderr


def test_format_from_config_file_is_kept(tmp_path, fake_pipeline):
    config = tmp_path / "run.yaml"
    config.write_text("dataset:\n  format: tum\n")
    assert invoke("map", tmp_path, "-o", tmp_path / "out", "-c", config).exit_code == 0
    assert "format: tum" in (tmp_path / "out" / "config.yaml").read_text()


@pytest.mark.slow
def test_demo_end_to_end(tmp_path):
    """The real demo on a tiny scene (skipped until the bundled prior's weights exist)."""
    from gom_graph.errors import PriorUnavailableError
    from gom_graph.prior.bundled import BundledPrior

    try:
        BundledPrior.load()
    except PriorUnavailableError as err:
        pytest.skip(str(err))
    out = tmp_path / "demo"
    # ground-truth cameras: kiss-icp needs more than 6 frames of 96 x 72 to track (the demo's
    # own 12 frames of 160 x 120 are tracked; benchmarks measure that path)
    result = invoke("demo", "--output", out, "--frames", 6, "--width", 96, "--height", 72,
                    "--set", "odometry.source=ground-truth", "--set", "backend.rounds=1", "--set", "backend.refine_iterations=4",
                    "--set", "mapper.iterations=4", "--set", "mapper.mesh_resolution=24",
                    "--set", "evaluation.num_samples=500")
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "map.json").read_text())
    assert doc["objects"], "the demo mapped no object"
    assert all(len(o["pose"]["scale"]) == 3 for o in doc["objects"])
    assert "ate_rmse" in doc["metrics"]
    assert "ate_odometry_rmse" in doc["metrics"], "the odometry's ATE next to the graph's"
    assert (out / "recording.rrd").is_file() and (out / "trajectory.txt").is_file()


@pytest.mark.slow
def test_map_incremental_end_to_end(tmp_path):
    """`--set backend.incremental=true`: iSAM2 frame by frame, the same outputs as batch mode."""
    from gom_graph.data.generate import generate_dataset
    from gom_graph.errors import PriorUnavailableError
    from gom_graph.prior.bundled import BundledPrior

    try:
        BundledPrior.load()
    except PriorUnavailableError as err:
        pytest.skip(str(err))
    generate_dataset(tmp_path / "data", 1, "test", 5, "one-sided", n_frames=4, width=80, height=60)
    out = tmp_path / "out"
    result = invoke("map", tmp_path / "data" / "test_0000", "-o", out,
                    "--set", "backend.incremental=true", "--set", "backend.refine_every=2",
                    "--set", "backend.refine_iterations=2", "--set", "mapper.iterations=2",
                    "--set", "mapper.mesh_resolution=16", "--set", "evaluation.num_samples=300")
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "map.json").read_text())
    assert doc["objects"], "incremental mode mapped no object"
    assert doc["stats"]["frames"] >= 1, "the incremental back-end ran"
    assert any(o["files"].get("mesh_ply") for o in doc["objects"]), "meshes are written"
    assert "incremental: true" in (out / "config.yaml").read_text()
    assert (out / "trajectory.txt").is_file() and (out / "recording.rrd").is_file()

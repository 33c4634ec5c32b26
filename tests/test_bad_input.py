"""Malformed input: every case ends in one clear ``error: ...`` line (exit code != 0) or in a
logged skip, never in a traceback from deep inside and never in a partial output folder."""

from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from fakes_io import (INTR, coloured_box, fake_components, gt_pose, make_frame, missing_prior,
                      write_tum_sequence)
from gom_graph import cli, pipeline
from gom_graph.stages import odometry as stage_odometry
from gom_graph.stages.checks import check_options
from gom_graph.stages.load import load_sequence
from gom_graph.stages.mapping import backend_config
from gom_graph.stages.prior import load_prior
from gom_graph.config import load_config
from gom_graph.errors import InputError
from gom_graph.io import outputs
from gom_graph.io.atomic import STAGING_PREFIX
from gom_graph.types import CameraIntrinsics, RGBDFrame

runner = CliRunner()


def invoke(*args):
    return runner.invoke(cli.app, [str(a) for a in args])


def assert_clean_failure(result, tmp_path, *fragments: str, out_name: str = "out") -> str:
    """Exit code != 0, one ``error:`` line, no traceback, no output or staging folder left."""
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], result.stderr
    for fragment in fragments:
        assert fragment in errors[0], (fragment, errors[0])
    assert not (tmp_path / out_name).exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(STAGING_PREFIX)]
    return errors[0]


@pytest.fixture
def use_frames(monkeypatch):
    """Run the CLI on the given fake frames (items may be callables that raise on reading)."""

    def use(frames, **overrides):
        monkeypatch.setattr(pipeline, "default_components",
                            lambda: fake_components(frames, **overrides))

    return use


def _map(tmp_path, *extra, seq=None, verbose=False):
    """``gom-graph map`` of ``seq`` (default: tmp_path, read by the fakes) into tmp_path/out."""
    return invoke(*(["-v"] if verbose else []), "map", seq or tmp_path, "-o", tmp_path / "out", *extra)


def _objects(tmp_path) -> dict[int, dict]:
    doc = json.loads((tmp_path / "out" / "map.json").read_text())
    return {o["id"]: o for o in doc["objects"]}


def _raise(message):
    def read():
        raise InputError(message)
    return read


# ----------------------------------------------------------------------------- files on disk
def test_missing_depth_image(tmp_path):
    seq = write_tum_sequence(tmp_path / "seq")
    (seq / "depth" / "0001.png").unlink()
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path, "missing depth image",
                         "0001")


def test_one_corrupt_image_is_a_logged_skip(tmp_path, caplog, monkeypatch):
    seq = write_tum_sequence(tmp_path / "seq", n=4)
    (seq / "rgb" / "0002.png").write_bytes(b"not a png at all")
    monkeypatch.setattr(pipeline, "default_components",
                        lambda: fake_components(load_sequence=load_sequence))
    with caplog.at_level(logging.WARNING, logger="gom_graph"):
        result = _map(tmp_path, "--format", "tum", "--allow-empty", seq=seq)  # TUM has no masks
    assert result.exit_code == 0, result.output
    assert "skipped 1 unreadable frame(s); first: frame 2: corrupt or unreadable image" in caplog.text
    stamps, _ = outputs.read_trajectory_tum(tmp_path / "out" / "trajectory.txt")
    np.testing.assert_allclose(stamps, [0.0, 0.1, 0.3])


def test_all_images_corrupt(tmp_path):
    seq = write_tum_sequence(tmp_path / "seq", n=2)
    for path in (seq / "rgb").iterdir():
        path.write_bytes(b"\x89PNG garbage")
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path,
                         "the first 2 frames are unreadable", "corrupt")


def test_depth_in_the_wrong_unit_is_detected(tmp_path):
    write_tum_sequence(tmp_path / "seq", depth_raw=2)  # metres stored as integers, scale 5000
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=tmp_path / "seq"), tmp_path,
                         "depth scale is probably wrong")


def test_mismatched_image_sizes(tmp_path):
    seq = write_tum_sequence(tmp_path / "seq", n=2)
    from PIL import Image

    for path in (seq / "depth").iterdir():
        Image.fromarray(np.full((12, 16), 10000, np.uint16)).save(path)
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path,
                         "the intrinsics say 32x24")


def test_missing_intrinsics_field(tmp_path):
    write_tum_sequence(tmp_path / "seq", camera={"fy": 40.0, "cx": 16, "cy": 12,
                                                  "width": 32, "height": 24})
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=tmp_path / "seq"), tmp_path, "'fx'")


def test_invalid_intrinsics_values(tmp_path):
    write_tum_sequence(tmp_path / "seq", camera={"fx": -1, "fy": 40.0, "cx": 16, "cy": 12,
                                                  "width": 32, "height": 24})
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=tmp_path / "seq"), tmp_path,
                         "invalid camera intrinsics")


def test_invalid_pose_in_groundtruth(tmp_path):
    seq = write_tum_sequence(tmp_path / "seq")
    (seq / "groundtruth.txt").write_text("0 0 0 0 0 0 0 0\n0.1 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n")
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path, "invalid TUM pose")


def test_sequence_folder_missing(tmp_path):
    assert_clean_failure(invoke("map", tmp_path / "nope", "-o", tmp_path / "out"), tmp_path,
                         "does not exist")


def test_not_a_tum_folder(tmp_path):
    (tmp_path / "seq").mkdir()
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=tmp_path / "seq"), tmp_path,
                         "not a TUM sequence")


# ----------------------------------------------------------------------------- frame contents
def test_nan_depth_everywhere(tmp_path, use_frames):
    frames = [make_frame(i, depth_value=np.nan) for i in range(3)]
    use_frames(frames)
    assert_clean_failure(_map(tmp_path), tmp_path, "no frame has usable depth")


def test_partly_nan_and_negative_depth_become_missing(tmp_path, use_frames):
    frames = [make_frame(i) for i in range(3)]
    frames[0].depth[:5] = np.nan
    frames[1].depth[:5] = -1.0
    frames[2].depth[:5] = np.inf
    use_frames(frames)
    assert _map(tmp_path).exit_code == 0
    for frame in frames:
        assert np.isnan(frame.depth[:5]).all() and (frame.depth[5:] == 2.0).all()


def test_frame_without_valid_depth_is_skipped(tmp_path, use_frames, caplog):
    frames = [make_frame(i) for i in range(4)]
    frames[1].depth[:] = 0.0
    use_frames(frames)
    with caplog.at_level(logging.INFO, logger="gom_graph"):
        assert _map(tmp_path, verbose=True).exit_code == 0
    assert "frame 1: only 0.0% of the depth is valid; skipped" in caplog.text
    assert _objects(tmp_path)[1]["observed_frames"] == [0, 2, 3]


def test_non_orthonormal_pose_is_rejected():
    frame = make_frame(0)
    T = frame.T_world_cam.copy()
    T[:3, :3] *= 1.2
    with pytest.raises(InputError, match="not orthonormal"):
        RGBDFrame(0, 0.0, frame.colour, frame.depth, INTR, T)


def test_non_orthonormal_pose_frames_are_skipped_then_fail(tmp_path, use_frames):
    message = "frame 1 pose: rotation is not orthonormal (|R^T R - I| = 4.40e-01)"
    use_frames([make_frame(0), _raise(message), _raise(message)])
    assert_clean_failure(_map(tmp_path), tmp_path, "2 of 3 frames are unreadable", "orthonormal")


def test_a_few_unreadable_frames_are_skipped(tmp_path, use_frames, caplog):
    use_frames([make_frame(0), _raise("frame 1: corrupt"), make_frame(2), make_frame(3)])
    with caplog.at_level(logging.WARNING, logger="gom_graph"):
        assert _map(tmp_path).exit_code == 0
    assert "skipped 1 unreadable frame(s); first: frame 1: frame 1: corrupt" in caplog.text
    assert _objects(tmp_path)[1]["observed_frames"] == [0, 2, 3]


def test_mismatched_colour_and_depth_arrays():
    with pytest.raises(InputError, match="depth is"):
        RGBDFrame(0, 0.0, np.zeros((24, 32, 3), np.uint8), np.ones((12, 16), np.float32), INTR)


def test_empty_and_one_pixel_masks_are_dropped(tmp_path, use_frames, caplog):
    frames = [make_frame(i, {1: "chair", 2: "table"}) for i in range(3)]
    for frame in frames:
        frame.instance_mask[frame.instance_mask == 2] = 0
        frame.instance_mask[0, 0] = 2  # a one-pixel mask
    frames[0].instance_labels[3] = "sofa"  # a label whose mask is empty
    use_frames(frames)
    with caplog.at_level(logging.INFO, logger="gom_graph"):
        assert _map(tmp_path, verbose=True).exit_code == 0
    assert sorted(_objects(tmp_path)) == [1]
    assert "mask of object 2 has 1 pixels" in caplog.text
    assert all(2 not in f.instance_labels and 3 not in f.instance_labels for f in frames)
    assert not (frames[0].instance_mask == 2).any()


def test_object_seen_in_one_frame_is_skipped(tmp_path, use_frames, caplog):
    frames = [make_frame(i, {1: "chair", 2: "table"} if i == 1 else {1: "chair"}) for i in range(3)]
    use_frames(frames)
    with caplog.at_level(logging.INFO, logger="gom_graph"):
        result = _map(tmp_path, verbose=True)
    assert result.exit_code == 0
    assert "object 2: seen in fewer than input.min_views = 2 frames; skipped" in caplog.text
    assert sorted(_objects(tmp_path)) == [1]
    assert "skipped: 1" in result.stdout


def test_object_seen_in_one_frame_kept_when_allowed(tmp_path, use_frames):
    frames = [make_frame(i, {1: "chair", 2: "table"} if i == 1 else {1: "chair"}) for i in range(3)]
    use_frames(frames)
    assert _map(tmp_path, "--set", "input.min_views=1").exit_code == 0
    assert sorted(_objects(tmp_path)) == [1, 2]


def test_unknown_prompt_is_logged(tmp_path, use_frames, caplog):
    use_frames([make_frame(i, {1: "spaceship"}) for i in range(3)])
    with caplog.at_level(logging.WARNING, logger="gom_graph"):
        assert _map(tmp_path).exit_code == 0
    assert "prompt 'spaceship' matches no category" in caplog.text
    assert _objects(tmp_path)[1]["prompt"] == "spaceship"


def test_ground_truth_poses_missing(tmp_path, use_frames):
    frames = [make_frame(i) for i in range(3)]
    for frame in frames:
        frame.T_world_cam = None
    use_frames(frames, estimate_odometry=stage_odometry.estimate_odometry)
    assert_clean_failure(_map(tmp_path), tmp_path, "frame 0 has no ground-truth pose")


def test_unknown_pose_source(tmp_path, use_frames):
    use_frames(None, estimate_odometry=stage_odometry.estimate_odometry)
    assert_clean_failure(_map(tmp_path, "--set", "odometry.source=vins"), tmp_path,
                         "unknown pose source 'vins'", "kiss-icp")


def test_odometry_with_non_rigid_pose(tmp_path, use_frames):
    bad = np.eye(4)
    bad[:3, :3] *= 2.0
    use_frames([make_frame(i) for i in range(3)],
               estimate_odometry=lambda frames, config: stage_odometry.Odometry([bad] * len(frames)))
    assert_clean_failure(_map(tmp_path), tmp_path, "not orthonormal")


# ----------------------------------------------------------------------------- outputs
def test_unwritable_output_folder(tmp_path, use_frames):
    use_frames(None)
    result = invoke("map", tmp_path, "-o", "/proc/gom-graph-out/run")
    assert_clean_failure(result, tmp_path, "/proc/gom-graph-out")


def test_output_parent_is_a_file(tmp_path, use_frames):
    use_frames(None)
    (tmp_path / "file").write_text("x")
    line = assert_clean_failure(invoke("map", tmp_path, "-o", tmp_path / "file" / "out"),
                                tmp_path, "cannot create")
    assert "file" in line


def test_output_folder_exists_without_overwrite(tmp_path, use_frames):
    use_frames(None)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("mine")
    result = _map(tmp_path)
    assert result.exit_code != 0 and "--overwrite" in result.stderr
    assert (tmp_path / "out" / "keep.txt").read_text() == "mine"
    assert sorted(os.listdir(tmp_path / "out")) == ["keep.txt"]


def test_interrupted_write_leaves_nothing(tmp_path, use_frames, monkeypatch):
    use_frames(None)
    real = outputs.write_object_files

    def write_then_crash(out_dir, obj, views=None):
        real(out_dir, obj, views)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(outputs, "write_object_files", write_then_crash)
    result = _map(tmp_path)
    assert result.exit_code == 2 and "No space left on device" in result.stderr
    assert "Traceback" not in result.output
    assert not (tmp_path / "out").exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(STAGING_PREFIX)]


def test_interrupted_overwrite_keeps_the_old_output(tmp_path, use_frames):
    use_frames(None)
    assert _map(tmp_path).exit_code == 0
    before = (tmp_path / "out" / "map.json").read_text()

    def crash(*args):
        raise KeyboardInterrupt

    use_frames(None, map_sequence=crash)
    result = _map(tmp_path, "--overwrite")
    assert result.exit_code == 130 and "interrupted" in result.stderr
    assert (tmp_path / "out" / "map.json").read_text() == before
    assert not [p for p in os.listdir(tmp_path) if p.startswith(STAGING_PREFIX)]


# ----------------------------------------------------------------------------- names, config
def test_unknown_dataset_format(tmp_path):
    assert_clean_failure(_map(tmp_path, "--format", "kitti"), tmp_path, "unknown dataset 'kitti'",
                         "tum")


def test_unknown_prior_name(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "default_components",
                        lambda: fake_components(load_prior=load_prior))
    assert_clean_failure(_map(tmp_path, "--set", "prior.name=dreamfusion"), tmp_path,
                         "unknown shape prior 'dreamfusion'")


def test_missing_prior_weights(tmp_path, use_frames):
    use_frames(None, load_prior=missing_prior)
    assert_clean_failure(_map(tmp_path), tmp_path, "gom-graph train-prior")


@pytest.mark.parametrize("override, fragment", [
    ("dataset.stride", "expected section.key=value"),
    ("=3", "expected section.key=value"),
    ("dataset..stride=2", "expected section.key=value"),
    ("dataset.strid=2", "unknown config key 'dataset.strid'"),
    ("nosuch.key=1", "unknown config key 'nosuch'"),
    ("dataset.stride=fast", "must be int"),
    ("dataset.stride=0", "dataset.stride must be >= 1"),
    ("output.recording=maybe", "must be bool"),
    ("dataset.options=[1, 2", "not valid YAML"),
    ("dataset=3", "must be a mapping"),
])
def test_bad_set_override(tmp_path, override, fragment):
    assert_clean_failure(_map(tmp_path, "--set", override), tmp_path, fragment)


def test_bad_dataset_option(tmp_path):
    write_tum_sequence(tmp_path / "seq")
    assert_clean_failure(_map(tmp_path, "--format", "tum", "--set",
                              "dataset.options={no_such_option: 1}", seq=tmp_path / "seq"),
                         tmp_path, "bad dataset.options", "no_such_option")


def test_config_file_missing(tmp_path):
    assert_clean_failure(_map(tmp_path, "-c", tmp_path / "none.yaml"), tmp_path, "does not exist")


def test_config_file_invalid_yaml(tmp_path):
    (tmp_path / "bad.yaml").write_text("dataset: [unclosed\n")
    assert_clean_failure(_map(tmp_path, "-c", tmp_path / "bad.yaml"), tmp_path, "not valid YAML")


def test_config_file_not_a_mapping(tmp_path):
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    assert_clean_failure(_map(tmp_path, "-c", tmp_path / "list.yaml"), tmp_path, "must hold a mapping")


def test_view_missing_recording(tmp_path):
    assert_clean_failure(invoke("view", tmp_path / "none.rrd"), tmp_path, "does not exist")


def test_report_on_a_folder_that_is_not_an_output(tmp_path):
    (tmp_path / "run").mkdir()
    assert_clean_failure(invoke("report", tmp_path / "run", "-o", tmp_path / "out"), tmp_path,
                         "not a gom-graph output folder")


def test_report_bench_csv_without_columns(tmp_path, use_frames):
    use_frames(None)
    assert invoke("map", tmp_path, "-o", tmp_path / "run").exit_code == 0
    (tmp_path / "b.csv").write_text("method,views\ngom,1\n")
    assert_clean_failure(invoke("report", tmp_path / "run", "--bench", tmp_path / "b.csv",
                                "-o", tmp_path / "out"), tmp_path, "lacks the column", "chamfer")


def test_zero_size_intrinsics():
    with pytest.raises(InputError, match="invalid image size"):
        CameraIntrinsics(40.0, 40.0, 16.0, 12.0, 0, 24)


def test_train_prior_bad_override(tmp_path):
    result = invoke("train-prior", "--set", "decoder.iteratons=5")
    assert_clean_failure(result, tmp_path, "unknown config key 'decoder.iteratons'")


def test_train_prior_config_sections_are_typed():
    from gom_graph.config import load_train_prior_config

    config = load_train_prior_config(None, ["decoder.iterations=5", "prior.steps=7",
                                            "output_dir=/tmp/gom-weights"])
    assert type(config.decoder).__name__ == "TrainConfig" and config.decoder.iterations == 5
    assert config.prior.steps == 7 and str(config.output_dir) == "/tmp/gom-weights"
    assert load_train_prior_config(None, ["refit.shapes_per_category=240"]).refit.block == 120


def test_frames_without_any_mask_give_an_empty_map_only_when_allowed(tmp_path, use_frames):
    use_frames([make_frame(i, {}) for i in range(3)])
    result = _map(tmp_path)
    assert result.exit_code == 2 and "error: no object was mapped from 3 frames" in result.stderr
    assert "Traceback" not in result.output
    assert _map(tmp_path, "--allow-empty", "--overwrite").exit_code == 0
    assert _objects(tmp_path) == {}


# ----------------------------------------------------------------------------- reliability fixes
def _synthetic_sequence(root, n=3):
    """A tiny synthetic-format sequence written by the real writer (fake frames, no rendering)."""
    from gom_graph.data.synthetic import write_sequence
    from gom_graph.types import GroundTruthObject

    chair = GroundTruthObject(1, "chair", gt_pose(1), coloured_box(gt_pose(1)))
    return write_sequence(root, INTR, [make_frame(i) for i in range(n)], [chair])


@pytest.fixture
def real_loader(monkeypatch):
    """The real dataset loaders, then the instant fake odometry, prior and mapping."""
    monkeypatch.setattr(pipeline, "default_components",
                        lambda: fake_components(load_sequence=load_sequence))


def _save_8bit(path, value=200):
    from PIL import Image

    Image.fromarray(np.full((INTR.height, INTR.width), value, np.uint8)).save(path)


def _no_reading(monkeypatch):
    """Components whose loader fails the test if any frame is read."""
    def read(*args, **kwargs):
        raise AssertionError("frames were read before the config was checked")
    monkeypatch.setattr(pipeline, "default_components", lambda: fake_components(load_sequence=read))


def test_config_file_not_utf8(tmp_path):
    (tmp_path / "latin1.yaml").write_bytes("seed: 1 # caf\xe9\n".encode("latin-1"))
    assert_clean_failure(_map(tmp_path, "-c", tmp_path / "latin1.yaml"), tmp_path,
                         "is not UTF-8 text")


def test_config_file_is_a_folder(tmp_path):
    (tmp_path / "conf.yaml").mkdir()
    assert_clean_failure(_map(tmp_path, "-c", tmp_path / "conf.yaml"), tmp_path, "does not exist")


def test_string_fx_in_camera_json(tmp_path, real_loader):
    write_tum_sequence(tmp_path / "seq", camera={"fx": "forty", "fy": 40.0, "cx": 16, "cy": 12,
                                                  "width": 32, "height": 24})
    line = assert_clean_failure(_map(tmp_path, "--format", "tum", seq=tmp_path / "seq"),
                                tmp_path, "camera.json", "non-numeric intrinsics")
    assert "internal error" not in line


def test_camera_json_not_an_object(tmp_path, real_loader):
    seq = write_tum_sequence(tmp_path / "seq")
    (seq / "camera.json").write_text("[40, 40, 16, 12]")
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path, "must hold an object")


def test_zero_depth_scale_in_camera_json(tmp_path, real_loader):
    write_tum_sequence(tmp_path / "seq", camera={"fx": 40.0, "fy": 40.0, "cx": 16, "cy": 12,
                                                  "width": 32, "height": 24, "depth_scale": 0})
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=tmp_path / "seq"), tmp_path,
                         "depth_scale must be a positive number", "got 0")


@pytest.mark.parametrize("scale", ["0", "-5000", ".nan"])
def test_bad_depth_scale_option(tmp_path, real_loader, scale):
    write_tum_sequence(tmp_path / "seq")
    assert_clean_failure(_map(tmp_path, "--format", "tum", "--set",
                              f"dataset.options={{depth_scale: {scale}}}", seq=tmp_path / "seq"),
                         tmp_path, "dataset.options: depth_scale must be a positive number")


def test_zero_depth_scale_in_synthetic_meta(tmp_path, real_loader):
    seq = _synthetic_sequence(tmp_path / "seq")
    meta = json.loads((seq / "meta.json").read_text())
    (seq / "meta.json").write_text(json.dumps({**meta, "depth_scale": 0}))
    assert_clean_failure(_map(tmp_path, seq=seq), tmp_path, "meta.json", "depth_scale")


def test_8bit_depth_in_synthetic_format(tmp_path, real_loader):
    seq = _synthetic_sequence(tmp_path / "seq")
    for path in (seq / "depth").iterdir():
        _save_8bit(path)
    assert_clean_failure(_map(tmp_path, seq=seq), tmp_path, "000000.png is 8-bit",
                         "expected a 16-bit single-channel PNG (uint16, metres x 1000)")


def test_8bit_depth_in_tum_format(tmp_path, real_loader):
    seq = write_tum_sequence(tmp_path / "seq")
    for path in (seq / "depth").iterdir():
        _save_8bit(path)
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path, "0000.png is 8-bit",
                         "16-bit", "metres x 5000")


def test_8bit_depth_in_scannet_format(tmp_path, real_loader):
    from test_data_loaders import make_scannet

    make_scannet(tmp_path / "scene")
    for path in (tmp_path / "scene" / "depth").iterdir():
        _save_8bit(path)
    assert_clean_failure(_map(tmp_path, "--format", "scannet", seq=tmp_path / "scene"), tmp_path,
                         "is 8-bit", "16-bit")


def test_rgb_depth_image_is_rejected(tmp_path, real_loader):
    seq = write_tum_sequence(tmp_path / "seq")
    from PIL import Image

    for path in (seq / "depth").iterdir():
        Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(path)
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path,
                         "must be a 16-bit single-channel PNG", "mode RGB")


def test_colour_and_depth_sizes_differ_in_synthetic_format(tmp_path, real_loader):
    seq = _synthetic_sequence(tmp_path / "seq")
    from PIL import Image

    for path in (seq / "colour").iterdir():
        Image.fromarray(np.zeros((12, 16, 3), np.uint8)).save(path)
    assert_clean_failure(_map(tmp_path, seq=seq), tmp_path, "colour", "is 16x12",
                         "the intrinsics say 32x24")


def test_nan_pose_in_synthetic_frame(tmp_path, real_loader, caplog):
    seq = _synthetic_sequence(tmp_path / "seq", n=4)
    lines = (seq / "poses.txt").read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:2] + ["nan"] * 12)  # frame 1
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING, logger="gom_graph"):
        assert _map(tmp_path, seq=seq).exit_code == 0
    assert "frame 1 pose: the pose has non-finite values" in caplog.text
    assert "got shape" not in caplog.text


def test_non_finite_pose_message():
    from gom_graph.geometry import check_rigid

    T = np.eye(4)
    T[0, 3] = np.inf
    with pytest.raises(InputError, match="non-finite values"):
        check_rigid(T)


def test_quaternion_scaled_by_three_is_rejected(tmp_path, real_loader):
    seq = write_tum_sequence(tmp_path / "seq")
    (seq / "groundtruth.txt").write_text("0 0 0 0 0 0 0 3\n0.1 0 0 0 0 0 0 3\n0.2 0 0 0 0 0 0 3\n")
    assert_clean_failure(_map(tmp_path, "--format", "tum", seq=seq), tmp_path,
                         "quaternion has norm 3", "unit quaternions")


def test_quaternion_rounding_is_normalised():
    from gom_graph.data.tum import tum_pose_to_matrix

    T = tum_pose_to_matrix("0 0 0 0 0 0.7071 0.7072".split())
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)


def test_sequence_is_a_file(tmp_path):
    (tmp_path / "afile.txt").write_text("x")
    line = assert_clean_failure(_map(tmp_path, seq=tmp_path / "afile.txt"), tmp_path,
                                "is a file, not a folder", "expected a sequence folder")
    assert "does not exist" not in line


@pytest.mark.parametrize("override, fragment", [
    ("mapper.iterations=1000000000", "'mapper.iterations' must lie in [0, 100_000]"),
    ("backend.rounds=0", "'backend.rounds' must lie in [1, 1_000]"),
    ("evaluation.num_samples=-1", "'evaluation.num_samples' must lie in"),
    ("input.max_bad_frame_fraction=1.5", "'input.max_bad_frame_fraction' must lie in [0, 1]"),
    ("mapper.mesh_resolution=100000", "'mapper.mesh_resolution' must lie in [0, 512]"),
    ("seed=-5", "'seed' must lie in [0, 4_294_967_295]"),
    ("mapper.depth_sigma=0", "'mapper.depth_sigma' must lie in"),
    ("mapper.prior_every=0", "'mapper.prior_every' must lie in [1, 100_000]"),
    ("executor.num_workers=-2", "'executor.num_workers' must lie in [1, 100_000]"),
    ("backend.association.min_frames=0", "'backend.association.min_frames' must lie in"),
])
def test_values_out_of_bounds_fail_before_reading(tmp_path, monkeypatch, override, fragment):
    _no_reading(monkeypatch)
    assert_clean_failure(_map(tmp_path, "--set", override), tmp_path, fragment)


@pytest.mark.parametrize("override, fragment", [
    ("prior.name=dreamfusion", "unknown shape prior 'dreamfusion'"),
    ("mode=magic", "unknown mapping mode 'magic'"),
    ("odometry.source=vins", "unknown pose source 'vins'"),
    ("dataset.format=kitti", "unknown dataset 'kitti'"),
    ("executor.name=spark", "unknown executor 'spark'"),
])
def test_unknown_names_fail_before_reading(tmp_path, monkeypatch, override, fragment):
    _no_reading(monkeypatch)
    assert_clean_failure(_map(tmp_path, "--set", override), tmp_path, fragment)


@pytest.mark.parametrize("address", ["not an address", "http://", "ray://"])
def test_malformed_ray_address(tmp_path, monkeypatch, address):
    _no_reading(monkeypatch)
    assert_clean_failure(_map(tmp_path, "--executor", "ray", "--ray-address", address), tmp_path,
                         "bad Ray address")


def test_unreachable_ray_address_is_an_input_error(monkeypatch):
    import sys
    import types

    from gom_graph.executor import RayExecutor

    def refuse(**kwargs):
        raise ConnectionError(f"could not connect to {kwargs['address']}\nretrying")

    monkeypatch.setitem(sys.modules, "ray", types.SimpleNamespace(is_initialized=lambda: False,
                                                                  init=refuse))
    with pytest.raises(InputError, match="cannot connect to the Ray cluster at '10.0.0.9:6379': "
                                         "could not connect to 10.0.0.9:6379$"):
        RayExecutor(address="10.0.0.9:6379")


def test_single_frame_maps_with_min_views_1(tmp_path, use_frames):
    use_frames([make_frame(0)])
    result = _map(tmp_path, "--set", "input.min_views=1")
    assert result.exit_code == 0, result.output
    assert sorted(_objects(tmp_path)) == [1]


def test_single_keyframe_gets_a_noise_model():
    from gom_graph.config import load_config

    config = load_config()
    noise = stage_odometry.step_noise(stage_odometry.Odometry([np.eye(4)]), 1, config)
    assert noise.shape == (6,) and (noise > 0).all()
    assert stage_odometry.step_noise(stage_odometry.Odometry([np.eye(4)] * 2), 2, config) is None


def test_min_views_1_lowers_the_association_minimum():
    from gom_graph.config import load_config

    assert backend_config(load_config()).association.min_frames == 2
    config = load_config(None, ["input.min_views=1"])
    assert backend_config(config).association.min_frames == 1


def test_prompt_recorded_apart_from_category(tmp_path, use_frames):
    use_frames([make_frame(i, {1: "chair", 2: "spaceship"}) for i in range(3)])
    assert _map(tmp_path, "--set", "prior.prompts={chair: a wooden chair}").exit_code == 0
    objects = _objects(tmp_path)
    assert (objects[1]["category"], objects[1]["prompt"]) == ("chair", "a wooden chair")
    assert (objects[2]["category"], objects[2]["prompt"]) == ("spaceship", "spaceship")


def test_report_without_objects_folder(tmp_path, use_frames):
    import shutil

    use_frames(None)
    assert invoke("map", tmp_path, "-o", tmp_path / "run").exit_code == 0
    shutil.rmtree(tmp_path / "run" / "objects")
    assert_clean_failure(invoke("report", tmp_path / "run", "-o", tmp_path / "out"), tmp_path,
                         "objects is missing", "incomplete")


def test_report_with_a_missing_mesh(tmp_path, use_frames):
    use_frames(None)
    assert invoke("map", tmp_path, "-o", tmp_path / "run").exit_code == 0
    next((tmp_path / "run" / "objects").glob("*.ply")).unlink()
    assert_clean_failure(invoke("report", tmp_path / "run", "-o", tmp_path / "out"), tmp_path,
                         ".ply (object 1) is missing")


def test_report_of_a_run_without_objects(tmp_path):
    from gom_graph.results import MapResult

    outputs.write_outputs(tmp_path / "run", MapResult([], {0: np.eye(4)}))
    assert_clean_failure(invoke("report", tmp_path / "run", "-o", tmp_path / "out"), tmp_path,
                         "0 mapped objects")


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 a zip file"])
def test_view_web_checks_the_recording(tmp_path, monkeypatch, content):
    (tmp_path / "recording.rrd").write_bytes(content)
    calls = []
    monkeypatch.setattr(cli.subprocess, "call", lambda command: calls.append(command) or 0)
    assert_clean_failure(invoke("view", "--web", tmp_path / "recording.rrd"), tmp_path,
                         "is not a rerun recording")
    assert calls == []


def test_unknown_prior_option(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "default_components",
                        lambda: fake_components(load_prior=load_prior))
    assert_clean_failure(_map(tmp_path, "--set", "prior.options={foo: 1}"), tmp_path,
                         "bad prior.options for 'bundled'", "foo")


def test_options_are_checked_against_the_factory_signature():
    def factory(path, threshold: float = 0.5):
        return path

    check_options(factory, {"threshold": 0.2}, "x.options")
    with pytest.raises(InputError, match="bad x.options: .*'thresold'.*known: path, threshold"):
        check_options(factory, {"thresold": 0.2}, "x.options")

"""Odometry front-end on a synthetic box room rendered with open3d, keyframes, noise, registry."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gom_graph import metrics
from gom_graph.errors import InputError
from gom_graph.geometry import invert_T, make_T, rot_z, so3_exp
from gom_graph.odometry import config as odometry_config  # noqa: F401  (fills POSE_SOURCES)
from gom_graph.odometry.keyframes import KeyframeConfig, select_keyframes
from gom_graph.odometry.open3d_rgbd import Open3DRGBDConfig
from gom_graph.odometry.step_noise import StepNoiseConfig, estimate_step_noise, step_nees
from gom_graph.odometry.steps import RelativePose, Trajectory, compose_steps
from gom_graph.odometry.track import track
from gom_graph.registry import POSE_SOURCES
from gom_graph.types import CameraIntrinsics, RGBDFrame

R_WORLD_LOOK_X = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
"""Camera looking along world +x, image up = world +z."""


def room_scene():
    """A 6 x 5 x 2.8 m room with a few boxes on the floor, as an open3d RaycastingScene."""
    import open3d as o3d

    boxes = [((6, 5, 2.8), (-3, -2.5, 0)), ((0.6, 0.8, 0.9), (1.5, -1.0, 0)),
             ((0.4, 0.4, 1.4), (2.0, 1.2, 0)), ((1.0, 0.5, 0.5), (1.0, 0.3, 0)),
             ((0.3, 0.3, 0.3), (2.2, -0.2, 0.9))]
    scene = o3d.t.geometry.RaycastingScene()
    for size, corner in boxes:
        box = o3d.geometry.TriangleMesh.create_box(*size)
        box.translate(corner)
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    return scene


def render(scene, T_world_cam: np.ndarray, intr: CameraIntrinsics, index: int) -> RGBDFrame:
    """Depth = open3d's t_hit (z-depth for pinhole rays); colour = a world-fixed texture."""
    import open3d as o3d

    rays = scene.create_rays_pinhole(o3d.core.Tensor(intr.K), o3d.core.Tensor(invert_T(T_world_cam)),
                                     intr.width, intr.height)
    t_hit = scene.cast_rays(rays)["t_hit"].numpy()
    rays = rays.numpy()
    hit = np.isfinite(t_hit)
    p = np.where(hit[..., None], rays[..., :3] + np.where(hit, t_hit, 0)[..., None] * rays[..., 3:], 0)
    pattern = 0.5 + 0.25 * np.sin(9 * p[..., 0]) * np.sin(9 * p[..., 1]) \
        + 0.25 * np.sin(7 * p[..., 2] + 3 * p[..., 0])
    colour = (np.clip(pattern, 0, 1)[..., None] * [255, 220, 190]).astype(np.uint8)
    depth = np.where(hit, t_hit, 0).astype(np.float32)
    return RGBDFrame(index, index / 30, colour, depth, intr, T_world_cam)


def known_motion(n: int = 10) -> list[np.ndarray]:
    """3 cm forward, 1 cm left, 1.5 deg of yaw per frame."""
    return [make_T(rot_z(np.radians(1.5 * i)) @ R_WORLD_LOOK_X,
                   [-1.0 + 0.03 * i, -0.3 + 0.01 * i, 1.2 + 0.005 * i]) for i in range(n)]


@pytest.fixture(scope="module")
def room_frames() -> list[RGBDFrame]:
    scene = room_scene()
    intr = CameraIntrinsics(120.0, 120.0, 80.0, 60.0, 160, 120)
    return [render(scene, T, intr, i) for i, T in enumerate(known_motion())]


# kiss-icp's accuracy is bounded by its voxel map (5 cm voxels; 3-4 cm voxels lose track here).
@pytest.mark.parametrize("name, tolerance", [("kiss-icp", 0.06), ("open3d-rgbd", 0.02)])
def test_odometry_tracks_known_motion(room_frames, name, tolerance):
    trajectory = track(POSE_SOURCES.create(name), room_frames)
    truth = np.array([f.T_world_cam for f in room_frames])
    estimate = np.array(trajectory.T_world_cam)
    np.testing.assert_allclose(estimate[0], truth[0], atol=1e-9)  # anchored at frame 0's pose
    errors = np.linalg.norm(estimate[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert errors.max() < tolerance, errors
    assert metrics.rpe(estimate, truth).rot_mean_deg < 0.5
    assert len(trajectory.steps) == len(room_frames) - 1
    for step in trajectory.steps:
        assert step.reliable and step.fitness > 0.5
        assert step.covariance.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(step.covariance) > 0)
        assert 0.001 < step.sigmas()[3] < 0.1  # translation sigma: millimetres to centimetres


def test_ground_truth_and_given_sources(room_frames):
    gt = track(POSE_SOURCES.create("ground-truth"), room_frames)
    for T, frame in zip(gt.T_world_cam, room_frames):
        np.testing.assert_allclose(T, frame.T_world_cam)
    given = {f.index: f.T_world_cam for f in room_frames}
    tr = track(POSE_SOURCES.create("given", poses=given), room_frames)
    np.testing.assert_allclose(tr.T_world_cam[-1], room_frames[-1].T_world_cam)
    np.testing.assert_allclose(tr.steps[0].T_prev_cur,
                               invert_T(room_frames[0].T_world_cam) @ room_frames[1].T_world_cam,
                               atol=1e-12)
    del given[3]
    with pytest.raises(InputError, match="frame 3"):
        track(POSE_SOURCES.create("given", poses=given), room_frames)
    bare = [dataclasses.replace(f, T_world_cam=None) for f in room_frames[:2]]
    with pytest.raises(InputError, match="no ground-truth pose"):
        track(POSE_SOURCES.create("ground-truth"), bare)


def test_odometry_without_reference_pose_starts_at_identity(room_frames):
    bare = [dataclasses.replace(f, T_world_cam=None) for f in room_frames[:3]]
    tr = track(POSE_SOURCES.create("open3d-rgbd"), bare)
    np.testing.assert_allclose(tr.T_world_cam[0], np.eye(4))


def test_wrong_pose_misses_correspondences(room_frames):
    cfg = StepNoiseConfig()
    prev, cur = room_frames[0], room_frames[1]
    T_true = invert_T(prev.T_world_cam) @ cur.T_world_cam
    good = estimate_step_noise(prev, cur, T_true, cfg)
    bad = estimate_step_noise(prev, cur, make_T(so3_exp([0, 0.3, 0]), [0.5, 0, 0]) @ T_true,
                                 cfg)
    assert good.reliable and good.fitness > 0.8 and good.inlier_rmse < 0.03
    assert not bad.reliable and bad.fitness < good.fitness
    assert bad.sigmas()[3] == pytest.approx(cfg.failure_sigma_trans)


def test_keyframe_selection_by_motion():
    poses = [make_T(np.eye(3), [0.04 * i, 0, 0]) for i in range(10)]  # 4 cm per frame
    assert select_keyframes(poses, KeyframeConfig(min_translation=0.1)) == [0, 3, 6, 9]
    turning = [make_T(rot_z(np.radians(4 * i)), [0, 0, 0]) for i in range(8)]  # 4 deg per frame
    cfg = KeyframeConfig(min_translation=1.0, min_rotation_deg=10.0)
    assert select_keyframes(turning, cfg) == [0, 3, 6]
    still = [np.eye(4)] * 7
    assert select_keyframes(still, KeyframeConfig(max_gap=3)) == [0, 3, 6]
    assert select_keyframes(still, KeyframeConfig()) == [0]


def test_compose_steps_matches_poses_and_grows_covariance():
    rng = np.random.default_rng(0)
    steps = [RelativePose(make_T(so3_exp(rng.normal(0, 0.1, 3)), rng.normal(0, 0.2, 3)),
                             np.diag([1e-4] * 3 + [1e-3] * 3), 1.0, 0.0, True) for _ in range(4)]
    total = compose_steps(steps)
    expected = steps[0].T_prev_cur @ steps[1].T_prev_cur @ steps[2].T_prev_cur @ steps[3].T_prev_cur
    np.testing.assert_allclose(total.T_prev_cur, expected, atol=1e-12)
    assert np.trace(total.covariance) > 4 * np.trace(steps[0].covariance) * 0.99
    # first-order check by sampling: perturb each step on the right, compare covariances
    n = 3000
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for s in steps:
        xi = rng.multivariate_normal(np.zeros(6), s.covariance, size=n)
        E = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        E[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
        E[:, :3, 3] = xi[:, 3:]
        T = T @ s.T_prev_cur @ E
    D = invert_T(total.T_prev_cur) @ T
    samples = np.c_[Rotation.from_matrix(D[:, :3, :3]).as_rotvec(), D[:, :3, 3]]
    empirical = np.cov(samples.T)
    np.testing.assert_allclose(np.diag(empirical), np.diag(total.covariance), rtol=0.15)


def test_trajectory_relative_between_keyframes(room_frames):
    tr = track(POSE_SOURCES.create("ground-truth"), room_frames)
    rel = tr.relative(2, 7)
    np.testing.assert_allclose(rel.T_prev_cur, invert_T(tr.T_world_cam[2]) @ tr.T_world_cam[7],
                               atol=1e-9)


def test_unknown_pose_source_and_method():
    with pytest.raises(InputError, match="unknown pose source"):
        POSE_SOURCES.create("slam-magic")
    with pytest.raises(InputError, match="open3d odometry method"):
        POSE_SOURCES.create("open3d-rgbd", Open3DRGBDConfig(method="magic"))


# ----------------------------------------------------------------------------- calibration
@pytest.fixture(scope="module")
def synthetic_frames(tmp_path_factory) -> list[RGBDFrame]:
    """A small generated synthetic sequence (12 frames, 320 x 240)."""
    from gom_graph.data.generate import generate_dataset
    from gom_graph.data.synthetic import SyntheticSequence

    path = generate_dataset(tmp_path_factory.mktemp("synthetic"), 1, "test", 0, "one-sided", 12)[0]
    sequence = SyntheticSequence(path)
    return [sequence[i] for i in range(len(sequence))]


def _scaled(trajectory: Trajectory, factor: float) -> Trajectory:
    steps = [dataclasses.replace(s, covariance=s.covariance * factor) for s in trajectory.steps]
    return dataclasses.replace(trajectory, steps=steps)


def test_kiss_icp_step_covariances_are_calibrated(synthetic_frames):
    """Mean NEES of the keyframe steps near 6 (a 6-dof Gaussian); a 10x over-confident covariance
    (NEES x 100) and a 10x under-confident one (NEES / 100) both leave the band."""
    truth = [f.T_world_cam for f in synthetic_frames]
    trajectory = track(POSE_SOURCES.create("kiss-icp"), synthetic_frames)
    assert len(trajectory.keyframes) >= 8
    nees = step_nees(trajectory, truth)
    assert 2.0 < nees.mean() < 30.0, nees
    assert step_nees(_scaled(trajectory, 0.01), truth).mean() > 30.0
    assert step_nees(_scaled(trajectory, 100.0), truth).mean() < 2.0


def test_open3d_steps_use_the_information_matrix(room_frames):
    source = POSE_SOURCES.create("open3d-rgbd")
    trajectory = track(source, room_frames[:3])
    step = trajectory.steps[1]
    noise = Open3DRGBDConfig().noise
    # the same step without the floor has a full (not diagonal) covariance, in [rot, trans]
    floorless = dataclasses.replace(noise, min_sigma_rot_deg=0.0, min_sigma_trans=0.0,
                                    rot_sigma_per_rad=0.0)
    source.noise = floorless
    bare = source.step_noise(room_frames[1], room_frames[2], step.T_prev_cur, StepNoiseConfig())
    np.testing.assert_allclose(step.covariance - bare.covariance, noise.floor(step.T_prev_cur),
                               rtol=1e-3, atol=1e-9)
    assert np.abs(bare.covariance[:3, 3:]).max() > 0  # rotation-translation coupling kept
    assert step.reliable and step.fitness > 0.5
    # more effective measurements, proportionally smaller covariance
    source.noise = dataclasses.replace(floorless,
                                       effective_measurements=10 * noise.effective_measurements)
    tighter = source.step_noise(room_frames[1], room_frames[2], step.T_prev_cur,
                                StepNoiseConfig())
    np.testing.assert_allclose(tighter.covariance, bare.covariance / 10, rtol=1e-2, atol=1e-11)


def test_step_nees_of_exact_errors():
    """NEES = e^T Sigma^-1 e with e = Log(estimate^-1 truth), in [rot, trans] order."""
    T = [make_T(np.eye(3), [0.0, 0, 0]), make_T(np.eye(3), [1.0, 0, 0])]
    estimate = make_T(np.eye(3), [0.9, 0, 0])  # 10 cm short
    cov = np.diag([1e-4] * 3 + [0.01] * 3)  # 10 cm translation sigma
    steps = [RelativePose(estimate, cov, 1, 0, True)]
    trajectory = Trajectory([T[0], T[0] @ estimate], steps, [0, 1])
    np.testing.assert_allclose(step_nees(trajectory, T), [1.0], rtol=1e-9)


# ----------------------------------------------------------------------------- host sources
def test_host_drift_is_seeded_and_calibrated(room_frames):
    from gom_graph.odometry.host_drift import HostDriftConfig

    truth = [f.T_world_cam for f in room_frames]
    a = track(POSE_SOURCES.create("host-drift"), room_frames)
    b = track(POSE_SOURCES.create("host-drift"), room_frames)
    c = track(POSE_SOURCES.create("host-drift", HostDriftConfig(seed=1)), room_frames)
    np.testing.assert_allclose(a.T_world_cam[-1], b.T_world_cam[-1])
    assert not np.allclose(a.T_world_cam[-1], c.T_world_cam[-1])
    np.testing.assert_allclose(a.T_world_cam[0], truth[0])
    assert not np.allclose(a.T_world_cam[-1], truth[-1], atol=1e-4)
    # each step's covariance is the drift model's: rms offset = 1.5 % of the distance + floor
    step = a.steps[0]
    distance = np.linalg.norm((invert_T(truth[0]) @ truth[1])[:3, 3])
    np.testing.assert_allclose(np.sqrt(np.trace(step.covariance[3:, 3:])),
                               0.015 * distance + 0.0005, rtol=1e-9)
    np.testing.assert_allclose(np.degrees(np.sqrt(np.trace(step.covariance[:3, :3]))),
                               1.0 * distance + 0.05, rtol=1e-9)
    # many seeds: mean NEES of the frame steps of a chi-square with 6 dof
    frame_steps = dataclasses.replace(a, keyframes=list(range(len(room_frames))))
    nees = [step_nees(dataclasses.replace(
        track(POSE_SOURCES.create("host-drift", HostDriftConfig(seed=s)), room_frames),
        keyframes=frame_steps.keyframes), truth) for s in range(20)]
    assert 5.0 < np.mean(nees) < 7.0


def test_host_drift_grows_with_the_path():
    from gom_graph.odometry.host_drift import HostDriftConfig

    intr = CameraIntrinsics(50.0, 50.0, 16.0, 12.0, 32, 24)
    frames = [RGBDFrame(i, 0.1 * i, np.zeros((24, 32, 3), np.uint8), np.ones((24, 32), np.float32),
                        intr, make_T(np.eye(3), [0.1 * i, 0, 0])) for i in range(201)]
    errors = []
    for seed in range(10):
        tr = track(POSE_SOURCES.create("host-drift", HostDriftConfig(seed=seed)), frames)
        errors.append([np.linalg.norm(tr.T_world_cam[k][:3, 3] - frames[k].T_world_cam[:3, 3])
                       for k in (50, 200)])
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    assert rms[1] > 3 * rms[0]  # 4x the path: more than 3x the error (rotation drift compounds)
    assert 0.01 < rms[1] < 1.0  # 20 m of path: centimetres to decimetres


def test_host_drift_needs_ground_truth(room_frames):
    bare = [dataclasses.replace(f, T_world_cam=None) for f in room_frames[:2]]
    with pytest.raises(InputError, match="no ground-truth pose"):
        track(POSE_SOURCES.create("host-drift"), bare)
    from gom_graph.odometry.host_drift import HostDriftConfig

    with pytest.raises(InputError, match="translation_drift"):
        POSE_SOURCES.create("host-drift", HostDriftConfig(translation_drift=-0.1))


def write_tum_trajectory(path, frames, offset: float = 0.0, world=np.eye(4)):
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for f in frames:
        T = world @ f.T_world_cam
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        lines.append(" ".join(f"{v:.9f}" for v in [f.timestamp + offset, *T[:3, 3], *q]))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_trajectory_file_source(room_frames, tmp_path):
    from gom_graph.odometry.trajectory_file import TrajectoryFileConfig

    world = make_T(rot_z(0.7), [5.0, -2.0, 0.3])  # the host SLAM's own world frame
    path = write_tum_trajectory(tmp_path / "slam.txt", room_frames[::-1], offset=0.004, world=world)
    tr = track(POSE_SOURCES.create("trajectory", TrajectoryFileConfig(path)), room_frames)
    for T, frame in zip(tr.T_world_cam, room_frames):  # placed at the sequence's first pose
        np.testing.assert_allclose(T, frame.T_world_cam, atol=1e-6)
    assert all(s.reliable for s in tr.steps) and not POSE_SOURCES.create(
        "trajectory", TrajectoryFileConfig(path)).exact
    kept = track(POSE_SOURCES.create("trajectory", TrajectoryFileConfig(path, keep_world=True)),
                    room_frames)
    np.testing.assert_allclose(kept.T_world_cam[4], world @ room_frames[4].T_world_cam, atol=1e-6)


def test_trajectory_file_bad_input(room_frames, tmp_path):
    from gom_graph.odometry.trajectory_file import TrajectoryFileConfig

    def make(path, **kwargs):
        return POSE_SOURCES.create("trajectory", TrajectoryFileConfig(path, **kwargs))

    with pytest.raises(InputError, match="odometry.trajectory.path"):
        make(None)
    with pytest.raises(InputError, match="does not exist"):
        make(tmp_path / "missing.txt")
    good = write_tum_trajectory(tmp_path / "good.txt", room_frames)
    lines = good.read_text().splitlines()
    for name, line, message in [("short", "0.5 1 2 3", "expected 8 columns"),
                                ("word", "0.5 1 2 x 0 0 0 1", "not a number"),
                                ("quaternion", "0.5 1 2 3 0 0 0 3",
                                 "TUM pose .* quaternion has norm 3")]:
        bad = tmp_path / f"{name}.txt"
        bad.write_text("\n".join(lines[:3] + [line] + lines[3:]) + "\n")
        with pytest.raises(InputError, match=f"{name}.txt:4: {message}"):
            make(bad)
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(InputError, match="has no poses"):
        make(tmp_path / "empty.txt")
    gap = tmp_path / "gap.txt"
    gap.write_text("\n".join(lines[:5] + lines[6:]) + "\n")  # frame 4's pose is missing
    with pytest.raises(InputError, match=r"frame 4 \(timestamp 0.133333\) has no pose"):
        track(make(gap), room_frames)
    late = write_tum_trajectory(tmp_path / "late.txt", room_frames, offset=0.05)
    with pytest.raises(InputError, match="max_time_diff"):
        track(make(late), room_frames)
    track(make(late, max_time_diff=0.06), room_frames)  # within a wider tolerance: fine


# ----------------------------------------------------------------------------- pipeline, CLI
def test_sources_read_their_own_section():
    from gom_graph.config import load_config
    from gom_graph.stages.odometry import make_pose_source

    config = load_config(overrides=["odometry.source=open3d-rgbd",
                                    "odometry.open3d_rgbd.method=magic"])
    with pytest.raises(InputError, match="open3d odometry method 'magic'"):
        make_pose_source(config)
    config = load_config(overrides=["odometry.source=host-drift", "odometry.host_drift.seed=7"])
    assert make_pose_source(config).config.seed == 7
    with pytest.raises(InputError, match="host program"):
        make_pose_source(load_config(overrides=["odometry.source=given"]))


def test_estimate_odometry_keeps_per_step_covariances(room_frames):
    from gom_graph.config import load_config
    from gom_graph.stages import odometry as stage_odometry

    config = load_config(overrides=["odometry.source=host-drift",
                                    "odometry.keyframes.min_translation=0.05"])
    odometry = stage_odometry.estimate_odometry(room_frames, config)
    keyframes = odometry.keyframes
    assert 2 < len(keyframes) < len(room_frames)
    assert len(odometry.step_covariances) == len(keyframes) - 1
    trajectory = track(POSE_SOURCES.create("host-drift"), room_frames, config.odometry.keyframes)
    for (i, j), cov in zip(zip(keyframes[:-1], keyframes[1:]), odometry.step_covariances):
        np.testing.assert_allclose(cov, trajectory.relative(i, j).covariance)
    noise = stage_odometry.step_noise(odometry, len(keyframes), config)
    assert isinstance(noise, list) and len(noise) == len(keyframes) - 1
    assert noise[0].shape == (6, 6)
    np.testing.assert_allclose(odometry.noise, np.median(
        [np.sqrt(np.diag(c)) for c in odometry.step_covariances], axis=0))
    odometry.step_covariances = None  # without them: the median sigmas
    np.testing.assert_allclose(stage_odometry.step_noise(odometry, len(keyframes), config),
                               odometry.noise)


def _cli_map(tmp_path, monkeypatch, frames, *options):
    from typer.testing import CliRunner

    from fakes_io import fake_components
    from gom_graph import cli, pipeline
    from gom_graph.stages.odometry import estimate_odometry

    seen = {}

    def estimate(frames, config):
        seen["odometry"] = estimate_odometry(frames, config)
        return seen["odometry"]

    monkeypatch.setattr(pipeline, "default_components",
                        lambda: fake_components(frames, estimate_odometry=estimate))
    args = ["map", str(tmp_path), "-o", str(tmp_path / "out"), *options]
    return CliRunner().invoke(cli.app, args), seen


def test_cli_reaches_the_host_sources(tmp_path, monkeypatch):
    from fakes_io import make_frame

    frames = [make_frame(i) for i in range(4)]
    result, seen = _cli_map(tmp_path, monkeypatch, frames, "--set", "odometry.source=host-drift",
                            "--set", "odometry.host_drift.translation_drift=0.05")
    assert result.exit_code == 0, result.output
    assert seen["odometry"].step_covariances is not None
    path = write_tum_trajectory(tmp_path / "slam.txt", frames)
    result, seen = _cli_map(tmp_path, monkeypatch, frames, "--overwrite", "--set",
                            "odometry.source=trajectory",
                            "--set", f"odometry.trajectory.path={path}")
    assert result.exit_code == 0, result.output
    np.testing.assert_allclose(seen["odometry"].T_world_cam[3], frames[3].T_world_cam, atol=1e-6)


@pytest.mark.parametrize("content, message", [
    (None, "does not exist"),
    ("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0\n", "slam.txt:2: expected 8 columns"),
    ("0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", "frame 2 (timestamp 0.200000) has no pose"),
])
def test_cli_trajectory_bad_input(tmp_path, monkeypatch, content, message):
    from fakes_io import make_frame

    path = tmp_path / "slam.txt"
    if content is not None:
        path.write_text(content)
    result, _ = _cli_map(tmp_path, monkeypatch, [make_frame(i) for i in range(4)],
                         "--set", "odometry.source=trajectory",
                         "--set", f"odometry.trajectory.path={path}")
    assert result.exit_code != 0
    assert "Traceback" not in result.output
    assert f"error: " in result.stderr and message in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- the registry
def test_the_odometry_section_is_built_from_the_registry():
    """One sub-section per pose source with a config type, and nothing else per source: the
    section's fields are ``source``, the registry's sections, ``keyframes``, ``step_noise``."""
    import dataclasses

    from gom_graph.odometry.config import OdometryConfig, pose_source
    from gom_graph.odometry.host_drift import HostDriftConfig
    from gom_graph.registry import section_name

    configs = POSE_SOURCES.configs()
    assert set(configs) == {"kiss-icp", "open3d-rgbd", "trajectory", "host-drift"}
    assert {"ground-truth", "given"} <= set(POSE_SOURCES.names())
    fields = {f.name: f.type for f in dataclasses.fields(OdometryConfig)}
    assert set(fields) == {"source", "keyframes", "step_noise", *map(section_name, configs)}
    for name, cls in configs.items():
        assert fields[section_name(name)] is cls
    section = OdometryConfig(source="host-drift", host_drift=HostDriftConfig(seed=3))
    assert pose_source(section).config.seed == 3


def test_a_new_pose_source_is_one_registration():
    """A plug-in with a config type gets its section and is built from it (a fresh registry
    standing for POSE_SOURCES)."""
    import dataclasses

    from gom_graph.registry import Registry, stage_config

    @dataclasses.dataclass
    class WheelConfig:
        """Settings of a wheel-odometry source."""
        slip: float = 0.1
        """Slip fraction."""

    registry = Registry("pose source")
    registry.register("wheel-odometry", config=WheelConfig)(lambda config: ("wheel", config.slip))
    registry.register("fixed")(lambda: "fixed")
    Section = stage_config("Section", __name__, "A test section.", registry,
                           head=[("source", str, dataclasses.field(default="fixed"))], tail=[])
    section = Section(source="wheel-odometry", wheel_odometry=WheelConfig(slip=0.3))
    assert registry.from_section(section) == ("wheel", 0.3)
    assert registry.from_section(Section()) == "fixed"
    with pytest.raises(InputError, match="unknown pose source 'rail'; known: fixed, wheel-odometry"):
        registry.from_section(Section(source="rail"))

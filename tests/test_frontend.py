"""Odometry front-end on a synthetic box room rendered with open3d, keyframes, noise, registry."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gom_graph import metrics
from gom_graph.errors import InputError
from gom_graph.geometry import invert_T, make_T, rot_z, so3_exp
from gom_graph.graph import frontend as fe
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
    trajectory = fe.track(POSE_SOURCES.create(name), room_frames)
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
    gt = fe.track(POSE_SOURCES.create("ground-truth"), room_frames)
    for T, frame in zip(gt.T_world_cam, room_frames):
        np.testing.assert_allclose(T, frame.T_world_cam)
    given = {f.index: f.T_world_cam for f in room_frames}
    tr = fe.track(POSE_SOURCES.create("given", poses=given), room_frames)
    np.testing.assert_allclose(tr.T_world_cam[-1], room_frames[-1].T_world_cam)
    np.testing.assert_allclose(tr.steps[0].T_prev_cur,
                               invert_T(room_frames[0].T_world_cam) @ room_frames[1].T_world_cam,
                               atol=1e-12)
    del given[3]
    with pytest.raises(InputError, match="frame 3"):
        fe.track(POSE_SOURCES.create("given", poses=given), room_frames)
    bare = [dataclasses.replace(f, T_world_cam=None) for f in room_frames[:2]]
    with pytest.raises(InputError, match="no ground-truth pose"):
        fe.track(POSE_SOURCES.create("ground-truth"), bare)


def test_odometry_without_reference_pose_starts_at_identity(room_frames):
    bare = [dataclasses.replace(f, T_world_cam=None) for f in room_frames[:3]]
    tr = fe.track(POSE_SOURCES.create("open3d-rgbd"), bare)
    np.testing.assert_allclose(tr.T_world_cam[0], np.eye(4))


def test_wrong_pose_misses_correspondences(room_frames):
    cfg = fe.StepNoiseConfig()
    prev, cur = room_frames[0], room_frames[1]
    T_true = invert_T(prev.T_world_cam) @ cur.T_world_cam
    good = fe.estimate_step_noise(prev, cur, T_true, cfg)
    bad = fe.estimate_step_noise(prev, cur, make_T(so3_exp([0, 0.3, 0]), [0.5, 0, 0]) @ T_true,
                                 cfg)
    assert good.reliable and good.fitness > 0.8 and good.inlier_rmse < 0.03
    assert not bad.reliable and bad.fitness < good.fitness
    assert bad.sigmas()[3] == pytest.approx(cfg.failure_sigma_trans)


def test_keyframe_selection_by_motion():
    poses = [make_T(np.eye(3), [0.04 * i, 0, 0]) for i in range(10)]  # 4 cm per frame
    assert fe.select_keyframes(poses, fe.KeyframeConfig(min_translation=0.1)) == [0, 3, 6, 9]
    turning = [make_T(rot_z(np.radians(4 * i)), [0, 0, 0]) for i in range(8)]  # 4 deg per frame
    cfg = fe.KeyframeConfig(min_translation=1.0, min_rotation_deg=10.0)
    assert fe.select_keyframes(turning, cfg) == [0, 3, 6]
    still = [np.eye(4)] * 7
    assert fe.select_keyframes(still, fe.KeyframeConfig(max_gap=3)) == [0, 3, 6]
    assert fe.select_keyframes(still, fe.KeyframeConfig()) == [0]


def test_compose_steps_matches_poses_and_grows_covariance():
    rng = np.random.default_rng(0)
    steps = [fe.RelativePose(make_T(so3_exp(rng.normal(0, 0.1, 3)), rng.normal(0, 0.2, 3)),
                             np.diag([1e-4] * 3 + [1e-3] * 3), 1.0, 0.0, True) for _ in range(4)]
    total = fe.compose_steps(steps)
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
    tr = fe.track(POSE_SOURCES.create("ground-truth"), room_frames)
    rel = tr.relative(2, 7)
    np.testing.assert_allclose(rel.T_prev_cur, invert_T(tr.T_world_cam[2]) @ tr.T_world_cam[7],
                               atol=1e-9)


def test_unknown_pose_source_and_method():
    with pytest.raises(InputError, match="unknown pose source"):
        POSE_SOURCES.create("slam-magic")
    with pytest.raises(InputError, match="open3d odometry method"):
        POSE_SOURCES.create("open3d-rgbd", fe.Open3DRGBDConfig(method="magic"))

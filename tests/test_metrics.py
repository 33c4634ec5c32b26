"""Metrics on cases with known answers."""

import numpy as np
import pytest
import trimesh
from scipy.integrate import quad

from gom_graph import metrics
from gom_graph.errors import InputError
from gom_graph.geometry import make_T, rot_z, so3_exp
from gom_graph.types import ObjectPose


def _box(t=(0, 0, 0), scale=(1, 1, 1), R=None) -> ObjectPose:
    return ObjectPose(np.eye(3) if R is None else R, np.array(t, float), np.array(scale, float))


def _sphere_offset_cd(radius: float, offset: float) -> float:
    """Exact continuous CD of two spheres of equal radius: both directions are equal and the
    surface distance at polar angle theta is | |p - c| - r | with x = cos(theta) uniform."""
    def dist(x: float) -> float:
        return abs(np.sqrt(radius ** 2 + offset ** 2 - 2 * radius * offset * x) - radius)

    return quad(dist, -1, 1)[0] / 2


def test_chamfer_two_offset_spheres_matches_integral():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    moved = sphere.copy()
    moved.apply_translation([0.2, 0, 0])
    cd = metrics.chamfer_distance(sphere, moved, num_samples=20_000)
    expected = _sphere_offset_cd(1.0, 0.2)
    assert expected == pytest.approx(0.1, rel=0.02)  # ~offset / 2 for small offsets
    assert cd == pytest.approx(expected, rel=0.04)


def test_chamfer_identical_is_sampling_floor_and_seeded():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    cd = metrics.chamfer_distance(sphere, sphere)
    assert 0 < cd < 0.01
    assert cd == metrics.chamfer_distance(sphere, sphere)


def test_chamfer_parts_split_accuracy_from_completeness():
    # a hemisphere against the whole sphere: every predicted sample lies on the reference
    # (accuracy at the sampling floor), but the reference's missing half is far from it
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    keep = sphere.triangles_center[:, 2] > 0
    half = trimesh.Trimesh(sphere.vertices, sphere.faces[keep])
    parts = metrics.chamfer_parts(half, sphere, num_samples=5000)
    assert parts.pred_to_ref.mean() < 0.04  # the sampling floor at 5000 samples
    lower = parts.ref_points[:, 2] < -0.3
    assert parts.ref_to_pred[lower].mean() > 0.3 > parts.ref_to_pred[~lower].mean()
    assert parts.chamfer == metrics.chamfer_distance(half, sphere, num_samples=5000)


def test_fscore_thresholds():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    bigger = trimesh.creation.icosphere(subdivisions=4, radius=1.1)
    assert metrics.fscore(sphere, bigger, tau=0.05).fscore == 0.0
    full = metrics.fscore(sphere, bigger, tau=0.15)
    assert full.precision == full.recall == full.fscore == 1.0
    with pytest.raises(InputError):
        metrics.fscore(sphere, bigger, tau=0.0)


def test_box_iou_identical_disjoint_nested():
    a = _box(scale=(1, 2, 0.5), R=so3_exp([0.3, -0.2, 0.5]))
    assert metrics.box_iou_oriented(a, a) == pytest.approx(1.0, abs=1e-9)
    assert metrics.box_iou_aabb(a, a) == pytest.approx(1.0)
    far = _box(t=(10, 0, 0))
    assert metrics.box_iou_oriented(_box(), far) == 0.0
    assert metrics.box_iou_aabb(_box(), far) == 0.0
    inner = _box(t=(0.1, 0, 0), scale=(0.5, 0.5, 0.5))
    assert metrics.box_iou_aabb(_box(), inner) == pytest.approx(1 / 8)
    assert metrics.box_iou_oriented(_box(), inner) == pytest.approx(1 / 8)
    shifted = _box(t=(1, 0, 0))  # half overlap: inter 4, union 12
    assert metrics.box_iou_oriented(_box(), shifted) == pytest.approx(1 / 3)


def test_box_iou_45_degree_yaw_analytic():
    rotated = _box(R=rot_z(np.pi / 4))
    # Square of side 2 against its 45-degree copy: octagon of area 8 (sqrt2 - 1); IoU 1/sqrt2.
    assert metrics.box_iou_oriented(_box(), rotated) == pytest.approx(1 / np.sqrt(2), rel=1e-9)
    # World AABB of the rotated cube has footprint (2 sqrt2)^2 and contains the other cube.
    assert metrics.box_iou_aabb(_box(), rotated) == pytest.approx(0.5)


def test_box_iou_general_orientation_matches_yaw_path():
    tilt = so3_exp([0.5, 0.2, 0.0])  # rotating both boxes leaves the IoU unchanged
    a = _box(t=(0.3, 0, 0), scale=(1, 0.7, 0.4))
    b = _box(t=(0, 0.2, 0.1), scale=(0.8, 1, 0.5), R=rot_z(0.6))
    yaw_iou = metrics.box_iou_oriented(a, b)
    a_t = _box(t=tilt @ a.t_world_obj, scale=a.scale, R=tilt @ a.R_world_obj)
    b_t = _box(t=tilt @ b.t_world_obj, scale=b.scale, R=tilt @ b.R_world_obj)
    assert 0.1 < yaw_iou < 0.9
    assert metrics.box_iou_oriented(a_t, b_t) == pytest.approx(yaw_iou, rel=1e-6)


def test_volumetric_iou_nested_boxes():
    outer = trimesh.creation.box(extents=(2, 2, 2))
    inner = trimesh.creation.box(extents=(1, 2, 2))
    inner.apply_translation([0.5, 0, 0])
    assert metrics.volumetric_iou(outer, inner, resolution=32) == pytest.approx(0.5, abs=0.02)
    assert metrics.volumetric_iou(outer, outer, resolution=16) == pytest.approx(1.0)


def _trajectory(n: int = 30) -> np.ndarray:
    poses = []
    for i in range(n):
        a = 0.1 * i
        poses.append(make_T(so3_exp([0.05 * a, 0.1, a]), [np.cos(a), np.sin(a), 0.2 * a]))
    return np.array(poses)


def test_umeyama_recovers_sim3():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    R, t, s = so3_exp([0.4, -1.0, 0.7]), np.array([1.0, -2.0, 0.5]), 1.7
    sim = metrics.umeyama(src, s * src @ R.T + t, with_scale=True)
    assert sim.scale == pytest.approx(s)
    np.testing.assert_allclose(sim.R, R, atol=1e-9)
    np.testing.assert_allclose(sim.t, t, atol=1e-9)


def test_ate_zero_after_rigid_and_similarity_transform():
    ref = _trajectory()
    G = make_T(so3_exp([0.2, 0.3, -1.0]), [3.0, 1.0, -2.0])
    est = np.array([G @ T for T in ref])
    assert metrics.ate(est, ref).rmse < 1e-9
    assert metrics.ate(est, ref, align=False).rmse > 1.0
    scaled = est.copy()
    scaled[:, :3, 3] *= 2.0
    assert metrics.ate(scaled, ref).rmse > 0.1
    assert metrics.ate(scaled, ref, with_scale=True).rmse < 1e-9
    r = metrics.rpe(est, ref)
    assert r.trans_rmse < 1e-9 and r.rot_rmse_deg < 1e-6


def test_rpe_detects_constant_drift():
    ref = _trajectory()
    est = ref.copy()
    est[:, 0, 3] += 0.01 * np.arange(len(ref))  # 1 cm world-x drift per frame
    r = metrics.rpe(est, ref, delta=1)
    assert r.trans_mean == pytest.approx(0.01, rel=1e-6)
    assert r.rot_mean_deg < 1e-6
    with pytest.raises(InputError):
        metrics.rpe(est, ref[:-1])


def test_yaw_error_is_the_heading_difference():
    from gom_graph.geometry import rot_z
    from gom_graph.metrics import yaw_error_deg

    assert yaw_error_deg(rot_z(0.1), rot_z(0.1)) == pytest.approx(0.0, abs=1e-9)
    assert yaw_error_deg(rot_z(np.radians(10)), rot_z(np.radians(-20))) == pytest.approx(30.0)
    assert yaw_error_deg(rot_z(np.radians(170)), rot_z(np.radians(-170))) == pytest.approx(20.0)
    assert yaw_error_deg(rot_z(0.0), rot_z(np.pi)) == pytest.approx(180.0)

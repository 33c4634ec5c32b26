"""Odometry steps checked against the objects' depth (graph/step_check.py)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gom_graph.data.generate import GenerationConfig, render_frames, synthetic_intrinsics
from gom_graph.data.scene import make_scene
from gom_graph.data.procedural import TEST_SEED_OFFSET
from gom_graph.data.trajectory import make_trajectory
from gom_graph.errors import InputError
from gom_graph.geometry import invert_T, make_T, rot_z, so3_log
from gom_graph.graph import keys
from gom_graph.graph.backend_config import BackendConfig
from gom_graph.graph.batch import BatchProblem
from gom_graph.graph.step_check import StepCheckConfig, check_steps, register, step_factor
from gom_graph.testing import AnalyticPrior


@pytest.fixture(scope="module")
def keyframes():
    scene = make_scene(TEST_SEED_OFFSET + 2)
    rng = np.random.default_rng(0)
    poses = make_trajectory("one-sided", 6, scene.centre, scene.cluster_radius_m, rng)
    return list(render_frames(scene, poses, synthetic_intrinsics(160, 120), rng, GenerationConfig()))


def _error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    E = invert_T(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(np.linalg.norm(so3_log(E[:3, :3]))))


def _odometry_with_a_jump(frames, step: int, jump: np.ndarray) -> list[np.ndarray]:
    """The true poses with keyframe step ``step`` -> ``step + 1`` off by ``jump`` (every later
    pose moved with it)."""
    truth = [f.T_world_cam for f in frames]
    poses = [truth[0]]
    for k in range(1, len(truth)):
        rel = invert_T(truth[k - 1]) @ truth[k]
        if k - 1 == step:
            rel = rel @ jump
        poses.append(poses[-1] @ rel)
    return poses


def _covariances(n: int, sigma_rot_deg: float = 0.3, sigma_trans: float = 0.02) -> list[np.ndarray]:
    return [np.diag([np.radians(sigma_rot_deg) ** 2] * 3 + [sigma_trans ** 2] * 3)] * n


def test_a_step_the_objects_contradict_is_replaced_and_the_cameras_after_it_repaired(keyframes):
    jump = make_T(rot_z(np.radians(1.5)), np.array([0.3, 0.0, 0.1]))
    odometry = _odometry_with_a_jump(keyframes, 2, jump)
    check = check_steps(keyframes, odometry, _covariances(len(keyframes) - 1))
    assert [s.index for s in check.contradicted] == [2]
    assert len(check.steps) >= len(keyframes) - 2
    for frame, camera, odo in zip(keyframes, check.cameras, odometry):
        moved, turned = _error(frame.T_world_cam, camera)
        assert moved < 0.03 and turned < 1.0, (frame.index, moved, turned)
    assert _error(keyframes[-1].T_world_cam, odometry[-1])[0] > 0.25  # the odometry was off
    for camera in check.cameras:  # chained registrations stay rigid
        np.testing.assert_allclose(camera[:3, :3].T @ camera[:3, :3], np.eye(3), atol=1e-12)
    step = check.contradicted[0]
    assert step.correction_translation == pytest.approx(np.linalg.norm(jump[:3, 3]), abs=0.03)
    assert step.mahalanobis2 > StepCheckConfig().gate


def test_true_odometry_is_not_contradicted(keyframes):
    truth = [f.T_world_cam for f in keyframes]
    check = check_steps(keyframes, truth, _covariances(len(keyframes) - 1))
    assert check.contradicted == []
    for T, camera in zip(truth, check.cameras):
        assert _error(T, camera)[0] < 0.02


def test_frames_without_masks_leave_the_odometry_as_it_is(keyframes):
    import dataclasses

    bare = [dataclasses.replace(f, instance_mask=None, instance_labels={}) for f in keyframes]
    odometry = _odometry_with_a_jump(keyframes, 1, make_T(np.eye(3), np.array([0.3, 0, 0])))
    check = check_steps(bare, odometry, _covariances(len(bare) - 1))
    assert check.steps == []
    for T, camera in zip(odometry, check.cameras):
        np.testing.assert_allclose(camera, T, atol=1e-9)


def test_registration_recovers_a_known_motion_and_its_covariance_is_positive(keyframes):
    from gom_graph.graph.step_check import object_points

    frame = keyframes[0]
    points = object_points(frame, 10.0)
    T = make_T(rot_z(0.03), np.array([0.08, -0.05, 0.02]))
    reg = register(points, points, T, StepCheckConfig())
    moved, turned = _error(np.eye(4), reg.T_world_cam)
    assert moved < 0.005 and turned < 0.2
    assert reg.fitness > 0.95
    assert np.linalg.eigvalsh(reg.covariance).min() > 0


def test_the_batch_problem_adds_the_registered_steps_and_weakens_the_contradicted_one(keyframes):
    odometry = _odometry_with_a_jump(keyframes, 2, make_T(np.eye(3), np.array([0.3, 0, 0])))
    problem = BatchProblem(keyframes, odometry, _covariances(len(keyframes) - 1), AnalyticPrior(),
                           BackendConfig())
    problem.check_odometry()
    assert [s.index for s in problem.checked_steps if s.contradicted] == [2]
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    problem.camera_factors(graph, values)
    assert graph.size() == 1 + (len(keyframes) - 1) + len(problem.checked_steps)
    # the repaired cameras are the initial values; the chain there has little error left
    truth = [f.T_world_cam for f in keyframes]
    for k, T in zip(problem.order, truth):
        assert _error(T, values.atPose3(keys.camera_key(k)).matrix())[0] < 0.03
    off = BatchProblem(keyframes, odometry, _covariances(len(keyframes) - 1), AnalyticPrior(),
                       BackendConfig(step_check=StepCheckConfig(enabled=False)))
    off.check_odometry()
    assert off.checked_steps == [] and off.cameras == off.odometry


def test_step_factor_is_zero_at_its_measurement():
    from gom_graph.graph.step_check import CheckedStep

    T = make_T(rot_z(0.2), np.array([0.5, 0.1, 0.0]))
    step = CheckedStep(0, T, np.eye(6) * 1e-4, 0.9, 0.005, 50.0, 0.3, 1.0, True)
    factor = step_factor(keys.camera_key(0), keys.camera_key(1), step, 3.0)
    values = gtsam.Values()
    values.insert(keys.camera_key(0), gtsam.Pose3())
    values.insert(keys.camera_key(1), gtsam.Pose3(T))
    assert factor.error(values) == pytest.approx(0.0, abs=1e-12)


def test_bad_settings_are_refused():
    with pytest.raises(InputError, match="window"):
        StepCheckConfig(window=0)
    with pytest.raises(InputError, match="min_fitness"):
        StepCheckConfig(min_fitness=1.5)
    with pytest.raises(InputError, match="covariance per"):
        check_steps([], [np.eye(4)], [])


def test_an_odometry_more_precise_than_the_objects_can_measure_is_left_alone(keyframes):
    truth = [f.T_world_cam for f in keyframes]
    exact = _covariances(len(keyframes) - 1, sigma_rot_deg=0.01, sigma_trans=0.0005)
    check = check_steps(keyframes, truth, exact)
    assert check.steps == []
    for T, camera in zip(truth, check.cameras):
        np.testing.assert_allclose(camera, T, atol=1e-9)


def test_a_step_too_far_off_for_icp_is_registered_again_from_no_motion(keyframes):
    jump = make_T(rot_z(np.radians(25.0)), np.array([0.9, -0.6, 0.0]))
    odometry = _odometry_with_a_jump(keyframes, 2, jump)
    covariances = _covariances(len(keyframes) - 1)
    covariances[2] = np.diag([np.radians(30.0) ** 2] * 3 + [1.0] * 3)  # the front-end gave up
    without = check_steps(keyframes, odometry, covariances, StepCheckConfig(fallback_guesses=False))
    assert 2 not in [s.index for s in without.steps]
    check = check_steps(keyframes, odometry, covariances)
    assert 2 in [s.index for s in check.steps]
    for frame, camera in zip(keyframes, check.cameras):
        moved, turned = _error(frame.T_world_cam, camera)
        assert moved < 0.03 and turned < 1.0, (frame.index, moved, turned)


def test_the_incremental_mapper_measures_the_steps_too(keyframes):
    from gom_graph.graph.association import AssociationConfig
    from gom_graph.graph.incremental import map_incremental
    from gom_graph.testing import StaticMapper

    odometry = _odometry_with_a_jump(keyframes, 2, make_T(np.eye(3), np.array([0.3, 0.0, 0.1])))
    prior = AnalyticPrior()

    def run(enabled: bool):
        config = BackendConfig(association=AssociationConfig(min_frames=2), mesh_resolution=0,
                               compute_covariances=False,
                               step_check=StepCheckConfig(enabled=enabled))
        return map_incremental(keyframes, odometry, (0.005, 0.02), prior, config,
                               mapper=StaticMapper(prior))

    checked, plain = run(True), run(False)
    assert checked.stats["steps_contradicted"] >= 1 and plain.stats["steps_checked"] == 0
    last = keyframes[-1]
    assert _error(last.T_world_cam, checked.T_world_cam[last.index])[0] < 0.05
    assert _error(last.T_world_cam, plain.T_world_cam[last.index])[0] > 0.15


def test_a_robust_odometry_model_without_a_covariance_is_not_checked(keyframes):
    robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(3.0),
                                            gtsam.noiseModel.Isotropic.Sigma(6, 0.02))
    odometry = _odometry_with_a_jump(keyframes, 2, make_T(np.eye(3), np.array([0.3, 0, 0])))
    problem = BatchProblem(keyframes, odometry, robust, AnalyticPrior(), BackendConfig())
    problem.check_odometry()
    assert problem.checked_steps == []

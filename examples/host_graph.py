"""Drive the object layer from a host SLAM pipeline's own pose graph and iSAM2.

The host here is a toy: keyframe keys ``k0, k1, ...``, a prior on the first keyframe and noisy
odometry between consecutive ones. Objects come from ``ObjectLayer`` (analytic ellipsoid field,
so it runs in seconds without trained weights):

    python examples/host_graph.py
"""

from __future__ import annotations

import logging

import gtsam
import numpy as np
import torch

from gom_graph.graph.incremental import isam2_params
from gom_graph.graph.object_layer import ObjectLayer, ObjectLayerConfig
from gom_graph.testing import AnalyticPrior, StaticMapper, default_scene


def main() -> None:
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    frames, objects = default_scene(n_cameras=4, n_objects=2, width=128, height=96)
    rng = np.random.default_rng(0)
    odometry_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01] * 3 + [0.03] * 3))

    prior = AnalyticPrior()
    layer = ObjectLayer(prior, ObjectLayerConfig(), mapper=StaticMapper(prior))
    isam = gtsam.ISAM2(isam2_params())
    host_keys = [gtsam.symbol("k", i) for i in range(len(frames))]
    T_estimate = frames[0].T_world_cam
    for i, (key, frame) in enumerate(zip(host_keys, frames)):
        # --- the host's own factors and values
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if i == 0:
            graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(T_estimate),
                                             gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
        else:
            true_step = gtsam.Pose3(frames[i - 1].T_world_cam).between(gtsam.Pose3(frame.T_world_cam))
            measured = true_step.compose(gtsam.Pose3.Expmap(
                np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.03, 3)]))
            graph.add(gtsam.BetweenFactorPose3(host_keys[i - 1], key, measured, odometry_noise))
            T_estimate = isam.calculateEstimatePose3(host_keys[i - 1]).compose(measured).matrix()
        values.insert(key, gtsam.Pose3(T_estimate))
        n_host = graph.size()
        # --- the object layer's factors and new object values, in the same update
        update = layer.add_keyframe(key, frame, T_estimate)
        graph.push_back(update.factors)
        values.insert(update.values)
        result = isam.update(graph, values)
        layer.commit(update, list(result.getNewFactorsIndices())[n_host:])
        for _ in range(2):
            isam.update()

    # latents refined from the host's estimate (a no-op mapper here), factors swapped in place
    refresh = layer.refine(isam.calculateEstimate(), iterations=10)
    result = isam.update(refresh.factors, gtsam.Values(), refresh.remove_indices)
    layer.commit(refresh, list(result.getNewFactorsIndices()))
    for _ in range(3):
        isam.update()

    estimate = isam.calculateEstimate()
    truth = {o.label: o for o in objects}
    for obj in layer.mapped_objects(estimate, isam):
        gt = truth[obj.category]
        dt = np.linalg.norm(obj.pose.t_world_obj - gt.pose.t_world_obj)
        # an ellipsoid is the same shape after swapping or flipping its axes, so compare the
        # world-frame quadric R diag(s^2) R^T rather than the rotation itself
        quadric = lambda p: p.R_world_obj @ np.diag(p.scale ** 2) @ p.R_world_obj.T  # noqa: E731
        dq = np.linalg.norm(quadric(obj.pose) - quadric(gt.pose)) / np.linalg.norm(quadric(gt.pose))
        sigmas = np.sqrt(np.diag(obj.pose_covariance))
        print(f"object {obj.object_id} ({obj.category}): translation error {100 * dt:.1f} cm, "
              f"shape-matrix error {100 * dq:.1f} %, scale {np.round(obj.pose.scale, 3)} "
              f"(true {gt.pose.scale}); sigma trans {np.round(100 * sigmas[3:6], 1)} cm")
    for key, frame in zip(host_keys, frames):
        err = np.linalg.norm(estimate.atPose3(key).translation() - frame.T_world_cam[:3, 3])
        print(f"keyframe {frame.index}: camera error {100 * err:.1f} cm")


if __name__ == "__main__":
    main()

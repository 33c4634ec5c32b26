"""The evaluation stage: mapped objects matched to the ground truth, per-object and whole-map
metrics."""

from __future__ import annotations

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.results import MappedObject, MapResult
from gom_graph.stages.load import LoadedSequence
from gom_graph.types import GroundTruthObject


def match_ground_truth(objects: list[MappedObject], truth: list[GroundTruthObject],
                       max_distance: float, same_category: bool = True
                       ) -> dict[int, GroundTruthObject]:
    """Mapped object id -> ground-truth object: a one-to-one assignment minimising the box-centre
    distance (with ``same_category``, different categories cost an extra ``max_distance``:
    they never match); pairs farther apart than
    ``max_distance`` stay unmatched. Mapped ids are the back-end's track ids, not instance ids."""
    from scipy.optimize import linear_sum_assignment

    if not objects or not truth:
        return {}
    centres = np.array([o.pose.t_world_obj for o in objects])
    true_centres = np.array([gt.pose.t_world_obj for gt in truth])
    cost = np.linalg.norm(centres[:, None] - true_centres[None], axis=-1)
    if same_category:
        cost += max_distance * np.array([[o.category != gt.category for gt in truth] for o in objects])
    rows, cols = linear_sum_assignment(cost)
    return {objects[r].object_id: truth[c] for r, c in zip(rows, cols) if cost[r, c] <= max_distance}


def evaluate(result: MapResult, sequence: LoadedSequence, config: GomConfig
             ) -> tuple[dict[int, dict[str, float]], dict[str, float]]:
    """Per-object and whole-map metrics against the ground truth the sequence has."""
    from gom_graph import metrics

    ev = config.evaluation
    matches = match_ground_truth(result.objects, sequence.ground_truth, ev.max_match_distance,
                                 ev.match_category)
    per_object: dict[int, dict[str, float]] = {}
    for obj in result.objects:
        gt = matches.get(obj.object_id)
        if gt is None:
            continue
        row = {"ground_truth_id": float(gt.object_id),
               "iou_aabb": metrics.box_iou_aabb(obj.world_box(), gt.pose),
               "iou_oriented": metrics.box_iou_oriented(obj.world_box(), gt.pose)}
        if obj.mesh_world is not None and gt.mesh_world is not None:
            row["chamfer"] = metrics.chamfer_distance(obj.mesh_world, gt.mesh_world, ev.num_samples)
            row["fscore"] = metrics.fscore(obj.mesh_world, gt.mesh_world, ev.fscore_tau,
                                           ev.num_samples).fscore
        per_object[obj.object_id] = row
    return per_object, _map_metrics(per_object, result, sequence)


def _map_metrics(per_object: dict[int, dict[str, float]], result: MapResult,
                 sequence: LoadedSequence) -> dict[str, float]:
    from gom_graph import metrics

    summary: dict[str, float] = {}
    for key in ("chamfer", "fscore", "iou_aabb", "iou_oriented"):
        values = [row[key] for row in per_object.values() if key in row]
        if values:
            summary[f"mean_{key}"] = float(np.mean(values))
    truth = sequence.T_world_cam_true
    common = sorted(set(truth) & set(result.T_world_cam))
    if len(common) >= 3:
        reference = np.array([truth[i] for i in common])
        estimate = np.array([result.T_world_cam[i] for i in common])
        summary["ate_rmse"] = float(metrics.ate(estimate, reference).rmse)
        if set(common) <= set(result.T_world_cam_odometry):  # the odometry alone, same frames
            odometry = np.array([result.T_world_cam_odometry[i] for i in common])
            summary["ate_odometry_rmse"] = float(metrics.ate(odometry, reference).rmse)
    return summary

"""The output stage: the run's sink, input-view crops per object and the extras written next to
the map (``gom_graph.io.outputs`` writes the folder)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from gom_graph.config import GomConfig, config_to_yaml
from gom_graph.io import outputs
from gom_graph.results import MappedObject, MapResult
from gom_graph.stages.load import LoadedSequence
from gom_graph.types import RGBDFrame
from gom_graph.viz.sink import NullSink, Sink


def make_sink(staging: Path, config: GomConfig, factory: Callable[[Path], Sink] | None = None
              ) -> tuple[Sink, str | None]:
    """The run's sink and the recording's name in the output folder: ``factory`` (given the
    recording path) or a RerunSink; a NullSink without a recording."""
    if not config.output.recording:
        return NullSink(), None
    path = staging / outputs.RECORDING
    if factory is not None:
        return factory(path), outputs.RECORDING
    from gom_graph.viz.rerun_sink import RerunSink

    return RerunSink(path), outputs.RECORDING


def object_mask(frame: RGBDFrame, obj: MappedObject, instance_id: int | None) -> np.ndarray:
    """The object's pixels: its matched instance id, else its projected box."""
    if instance_id is not None and frame.instance_mask is not None:
        return frame.instance_mask == instance_id
    from gom_graph.geometry import invert_T, transform_points

    mask = np.zeros((frame.intrinsics.height, frame.intrinsics.width), bool)
    if frame.T_world_cam is None:
        return mask
    corners = transform_points(invert_T(frame.T_world_cam), obj.pose.box_corners())
    if (corners[:, 2] <= 0.05).any():
        return mask
    uv = corners[:, :2] / corners[:, 2:] @ np.diag([frame.intrinsics.fx, frame.intrinsics.fy]) \
        + [frame.intrinsics.cx, frame.intrinsics.cy]
    u0, v0 = np.clip(uv.min(0).astype(int), 0, None)
    u1, v1 = uv.max(0).astype(int)
    mask[v0:max(v1, 0), u0:max(u1, 0)] = True
    return mask


def crop_views(frames: list[RGBDFrame], obj: MappedObject, n: int, pad: float = 0.15,
               instance_id: int | None = None) -> list[np.ndarray]:
    """Up to ``n`` colour crops around the object in the frames that observe it."""
    observed = set(obj.observed_frames)
    crops = []
    for frame in frames:
        if len(crops) >= n or (observed and frame.index not in observed):
            continue
        vs, us = np.nonzero(object_mask(frame, obj, instance_id))
        if len(us) == 0:
            continue
        h, w = frame.colour.shape[:2]
        du, dv = pad * (us.max() - us.min() + 1), pad * (vs.max() - vs.min() + 1)
        u0, u1 = int(max(us.min() - du, 0)), int(min(us.max() + du + 1, w))
        v0, v1 = int(max(vs.min() - dv, 0)), int(min(vs.max() + dv + 1, h))
        crops.append(frame.colour[v0:v1, u0:u1].copy())
    return crops


def build_extras(result: MapResult, sequence: LoadedSequence, config: GomConfig,
                 metrics_per_object: dict, metrics_map: dict, recording: str | None
                 ) -> outputs.OutputExtras:
    """What the output folder gets besides the map: metrics, view crops, matched ground-truth
    meshes, the resolved config and the recording's name."""
    truth = {gt.object_id: gt for gt in sequence.ground_truth}
    matched = {obj_id: truth.get(int(row["ground_truth_id"]))
               for obj_id, row in metrics_per_object.items() if "ground_truth_id" in row}
    gt_meshes = ({k: gt.mesh_world for k, gt in matched.items()
                  if gt is not None and gt.mesh_world is not None}
                 if config.output.ground_truth_meshes else {})
    views = {o.object_id: crop_views(sequence.frames, o, config.output.view_crops,
                                     instance_id=matched[o.object_id].object_id
                                     if matched.get(o.object_id) is not None else None)
             for o in result.objects} if config.output.view_crops > 0 else {}
    return outputs.OutputExtras(metrics_per_object, metrics_map, views, gt_meshes,
                                config_to_yaml(config), recording)

"""A visualisation sink that writes a rerun recording file (no viewer is spawned).

Entity tree::

    world                          z-up world frame
    world/cameras/<keyframe>       Transform3D (camera pose) + Pinhole
        .../image                  colour image
        .../depth                  depth image (metres)
        .../masks                  instance segmentation (labels from an annotation context)
    world/objects/<id>             Transform3D with rotation, translation and per-axis scale
        .../mesh                   Mesh3D with vertex colours, in the canonical frame
        .../box                    labelled Boxes3D: the canonical cube [-1, 1]^3
    world/trajectory               LineStrips3D of the camera centres
    scalars/<name>                 optimisation scalars (losses, prior-gradient norm, graph error)

Timelines: ``frame`` (keyframe index) for frames, ``iteration`` for scalars and object updates.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

if TYPE_CHECKING:
    from gom_graph.results import MappedObject
    from gom_graph.types import RGBDFrame

FRAME_TIMELINE = "frame"
ITERATION_TIMELINE = "iteration"
CAMERAS = "world/cameras"
OBJECTS = "world/objects"
TRAJECTORY = "world/trajectory"
SCALARS = "scalars"
MAX_CAMERA_VIEWS = 3
"""Camera image views placed in the blueprint (the first keyframes logged)."""


def camera_entity(keyframe: int) -> str:
    return f"{CAMERAS}/{keyframe:04d}"


def object_entity(object_id: int) -> str:
    return f"{OBJECTS}/{object_id:03d}"


def build_blueprint(camera_entities: list[str]) -> rrb.Blueprint:
    """The layout: a 3D view of the world beside camera image views and the scalar plots."""
    camera_views = [
        rrb.Spatial2DView(origin=entity, name=entity.rsplit("/", 1)[-1])
        for entity in camera_entities[:MAX_CAMERA_VIEWS]
    ]
    side = [rrb.Tabs(*camera_views, name="cameras")] if camera_views else []
    side.append(rrb.TimeSeriesView(origin=SCALARS, name="optimisation"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="map"),
            rrb.Vertical(*side),
            column_shares=[2, 1],
        ),
        collapse_panels=False,
    )


def _colours_u8(mesh) -> np.ndarray | None:
    colours = getattr(getattr(mesh, "visual", None), "vertex_colors", None)
    if colours is None or len(colours) != len(mesh.vertices):
        return None
    return np.asarray(colours, dtype=np.uint8)[:, :3]


class RerunSink:
    """Sink protocol (gom_graph.viz.sink.Sink) implementation writing ``recording_path``."""

    def __init__(self, recording_path: Path, app_id: str = "gom-graph") -> None:
        self.recording_path = Path(recording_path)
        self._rec = rr.RecordingStream(app_id)
        self._rec.save(str(self.recording_path))
        self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._camera_entities: list[str] = []
        self._labels: dict[int, str] = {}
        self._iteration = 0
        self._closed = False

    # ------------------------------------------------------------------ frames
    def _log_annotations(self, labels: dict[int, str]) -> None:
        new = {int(k): v for k, v in labels.items() if self._labels.get(int(k)) != v}
        if not new:
            return
        self._labels.update(new)
        context = [(0, "background", (0, 0, 0))] + [
            (k, v, tuple(int(c) for c in _id_colour(k))) for k, v in sorted(self._labels.items())
        ]
        self._rec.log(CAMERAS, rr.AnnotationContext(context), static=True)

    def log_frame(self, frame: "RGBDFrame", T_world_cam: np.ndarray) -> None:
        entity = camera_entity(frame.index)
        if entity not in self._camera_entities:
            self._camera_entities.append(entity)
        self._rec.reset_time()
        self._rec.set_time(FRAME_TIMELINE, sequence=int(frame.index))
        T = np.asarray(T_world_cam, dtype=np.float64)
        intr = frame.intrinsics
        self._rec.log(entity, rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        self._rec.log(entity, rr.Pinhole(image_from_camera=intr.K, resolution=[intr.width, intr.height],
                                         camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.2))
        self._rec.log(f"{entity}/image", rr.Image(frame.colour))
        depth = np.nan_to_num(frame.depth.astype(np.float32), nan=0.0)
        self._rec.log(f"{entity}/depth", rr.DepthImage(depth, meter=1.0))
        if frame.instance_mask is not None:
            self._log_annotations(frame.instance_labels)
            self._rec.log(f"{entity}/masks", rr.SegmentationImage(frame.instance_mask.astype(np.uint16)))

    # ------------------------------------------------------------------ objects
    def log_object(self, obj: "MappedObject") -> None:
        entity = object_entity(obj.object_id)
        self._rec.reset_time()
        self._rec.set_time(ITERATION_TIMELINE, sequence=self._iteration)
        pose = obj.pose
        self._rec.log(entity, rr.Transform3D(translation=pose.t_world_obj, mat3x3=pose.R_world_obj,
                                             scale=pose.scale))
        colour = _id_colour(obj.object_id)
        box = obj.world_box()  # in the object's frame: [-1, 1]^3 unless the box is not the pose
        centre = pose.to_object(box.t_world_obj[None])[0]
        self._rec.log(f"{entity}/box", rr.Boxes3D(centers=[centre],
                                                  half_sizes=[box.scale / pose.scale],
                                                  colors=[colour],
                                                  labels=[f"{obj.object_id}: {obj.category}"]))
        mesh = obj.mesh_world
        if mesh is not None and len(getattr(mesh, "faces", [])) > 0:
            vertices_obj = pose.to_object(np.asarray(mesh.vertices, dtype=np.float64))
            self._rec.log(f"{entity}/mesh", rr.Mesh3D(
                vertex_positions=vertices_obj.astype(np.float32),
                triangle_indices=np.asarray(mesh.faces, dtype=np.uint32),
                vertex_colors=_colours_u8(mesh)))

    # ------------------------------------------------------------------ scalars, trajectory
    def log_scalar(self, name: str, value: float, iteration: int) -> None:
        self._iteration = int(iteration)
        self._rec.reset_time()
        self._rec.set_time(ITERATION_TIMELINE, sequence=self._iteration)
        self._rec.log(f"{SCALARS}/{name}", rr.Scalars([float(value)]))

    def log_trajectory(self, positions_world: np.ndarray) -> None:
        positions = np.asarray(positions_world, dtype=np.float32).reshape(-1, 3)
        self._rec.reset_time()
        self._rec.log(TRAJECTORY, rr.LineStrips3D([positions], colors=[(255, 200, 0)]), static=True)

    def close(self) -> None:
        """Send the blueprint (it lists the logged cameras) and flush the file."""
        if self._closed:
            return
        self._closed = True
        self._rec.send_blueprint(build_blueprint(self._camera_entities))
        self._rec.flush(timeout_sec=30.0)
        self._rec.disconnect()


def _id_colour(object_id: int) -> np.ndarray:
    """A stable, distinct colour per object id (golden-ratio hue walk)."""
    import colorsys

    hue = (int(object_id) * 0.618033988749895) % 1.0
    return (np.array(colorsys.hsv_to_rgb(hue, 0.65, 0.95)) * 255).astype(np.uint8)

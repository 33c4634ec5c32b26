"""Data association: per-frame instance masks -> object tracks across frames.

Each mask's depth points are back-projected to the world with the frame's current
``T_world_cam`` and voxelised. A detection matches a track by 3D overlap
``|A & B| / min(|A|, |B|)`` of their voxel sets (robust to a track that has grown beyond what one
view sees) and by label; one Hungarian assignment per frame, a new track for each unmatched
detection, then tracks that overlap strongly and share a label are merged. An instance id seen
before joins its track again whatever the overlap (``by_instance_id``: the mask stage's ids are
the same object in every frame). ``finalise`` drops
tracks seen in fewer than ``min_frames`` frames (logged).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from gom_graph.errors import InputError
from gom_graph.geometry import backproject, transform_points
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AssociationConfig:
    """Data-association settings."""

    voxel_size: float = 0.05
    """Voxel edge for the overlap test, metres."""
    min_overlap: float = 0.2
    """A detection matches a track only above this overlap."""
    merge_overlap: float = 0.5
    """Tracks with the same label that overlap more than this are merged."""
    require_same_label: bool = True
    """Forbid matches between different labels."""
    min_frames: int = 2
    """Tracks seen in fewer frames are dropped by ``finalise``."""
    min_points: int = 30
    """Detections with fewer valid depth points are skipped."""
    max_depth: float = 10.0
    """Depths beyond this are ignored, metres."""
    max_track_voxels: int = 50_000
    """Cap on the size of a track's voxel set (larger sets are truncated)."""
    by_instance_id: bool = True
    """An instance id (with its label) joins the track it joined before, whatever the overlap:
    the mask stage's ids are the same object in every frame (docs/formats.md), and views of
    different parts of one object (a bookshelf's top, later its foot) need not overlap. False:
    ids are per frame (a detector without tracking), and only the overlap associates."""


@dataclass
class ObjectTrack:
    """One object seen across frames."""

    track_id: int
    label: str
    observations: list[tuple[int, int]] = field(default_factory=list)
    """(frame index, instance id in that frame's mask), in arrival order."""
    voxels: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    """Sorted unique voxel codes of the fused points."""

    @property
    def frames(self) -> list[int]:
        return sorted({f for f, _ in self.observations})

    def mask_in(self, frame: RGBDFrame) -> np.ndarray | None:
        """Union of this track's instance masks in ``frame`` (None if unseen there)."""
        ids = [i for f, i in self.observations if f == frame.index]
        if not ids or frame.instance_mask is None:
            return None
        return np.isin(frame.instance_mask, ids)


def voxel_codes(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Sorted unique int64 codes of the voxels holding ``points`` (21 bits per axis)."""
    ijk = np.floor(points / voxel_size).astype(np.int64) + (1 << 20)
    ijk = np.clip(ijk, 0, (1 << 21) - 1)
    return np.unique((ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2])


def overlap(a: np.ndarray, b: np.ndarray) -> float:
    """``|A & B| / min(|A|, |B|)`` of two sorted unique code arrays."""
    if len(a) == 0 or len(b) == 0:
        return 0.0
    return len(np.intersect1d(a, b, assume_unique=True)) / min(len(a), len(b))


@dataclass
class _Detection:
    instance_id: int
    label: str
    voxels: np.ndarray


class Associator:
    """Incremental tracker: call ``update`` once per frame, ``finalise`` at the end."""

    def __init__(self, config: AssociationConfig = AssociationConfig()) -> None:
        self.config = config
        self.tracks: dict[int, ObjectTrack] = {}
        self._next_id = 1
        self.merged_into: dict[int, int] = {}
        """Id of a merged-away track -> the track that absorbed it."""
        self._track_of_id: dict[tuple[str, int], int] = {}
        """(label, instance id) -> the track it joined (``by_instance_id``)."""

    def resolve(self, track_id: int) -> int:
        """Current id of a track, following merges."""
        while track_id in self.merged_into:
            track_id = self.merged_into[track_id]
        return track_id

    def update(self, frame: RGBDFrame, T_world_cam: np.ndarray | None = None) -> dict[int, int]:
        """Associate ``frame``'s instances; returns instance id -> track id."""
        T = frame.T_world_cam if T_world_cam is None else T_world_cam
        if T is None:
            raise InputError(f"frame {frame.index}: association needs a camera pose")
        detections = self._detections(frame, T)
        assignment = self._known_ids(detections)
        assignment.update(self._assign([d for d in detections if d.instance_id not in assignment],
                                       exclude=set(assignment.values())))
        for det in detections:
            if det.instance_id not in assignment:
                assignment[det.instance_id] = self._new_track(det.label).track_id
            if self.config.by_instance_id:
                self._track_of_id[(det.label, det.instance_id)] = assignment[det.instance_id]
            track = self.tracks[assignment[det.instance_id]]
            track.observations.append((frame.index, det.instance_id))
            track.voxels = np.union1d(track.voxels, det.voxels)[-self.config.max_track_voxels:]
        self._merge_duplicates()
        return {i: self.resolve(t) for i, t in assignment.items()}

    def finalise(self) -> list[ObjectTrack]:
        """Tracks seen in at least ``min_frames`` frames; the others are dropped with a log line."""
        kept = []
        for track in self.tracks.values():
            if len(track.frames) < self.config.min_frames:
                log.info("dropping track %d (%s): seen in %d frame(s), fewer than %d",
                         track.track_id, track.label, len(track.frames), self.config.min_frames)
                continue
            kept.append(track)
        return kept

    # -------------------------------------------------------------- internals
    def _detections(self, frame: RGBDFrame, T_world_cam: np.ndarray) -> list[_Detection]:
        if frame.instance_mask is None:
            return []
        depth = np.where(frame.depth < self.config.max_depth, frame.depth, 0.0)
        out = []
        for inst in np.unique(frame.instance_mask):
            if inst == 0:
                continue
            points_cam = backproject(depth, frame.intrinsics, frame.instance_mask == inst)
            if len(points_cam) < self.config.min_points:
                log.info("frame %d: skipping instance %d with %d depth points", frame.index,
                         inst, len(points_cam))
                continue
            points_world = transform_points(T_world_cam, points_cam)
            label = frame.instance_labels.get(int(inst), "object")
            out.append(_Detection(int(inst), label, voxel_codes(points_world, self.config.voxel_size)))
        return out

    def _known_ids(self, detections: list[_Detection]) -> dict[int, int]:
        """Instance id -> the (current) track its id joined before (``by_instance_id``). One id
        per track and frame: a second id of a track (two tracks merged before) goes through the
        overlap assignment, and merges again with ``merge_overlap``."""
        if not self.config.by_instance_id:
            return {}
        known = {}
        for det in detections:
            track = self._track_of_id.get((det.label, det.instance_id))
            if track is not None and self.resolve(track) not in known.values():
                known[det.instance_id] = self.resolve(track)
        return known

    def _assign(self, detections: list[_Detection], exclude: set[int] = frozenset()
                ) -> dict[int, int]:
        """Instance id -> track by voxel overlap (Hungarian), tracks ``exclude`` left out."""
        track_ids = [t for t in self.tracks if t not in exclude]
        if not detections or not track_ids:
            return {}
        score = np.zeros((len(detections), len(track_ids)))
        for a, det in enumerate(detections):
            for b, tid in enumerate(track_ids):
                track = self.tracks[tid]
                if self.config.require_same_label and track.label != det.label:
                    continue
                score[a, b] = overlap(det.voxels, track.voxels)
        rows, cols = linear_sum_assignment(-score)
        return {detections[r].instance_id: track_ids[c] for r, c in zip(rows, cols)
                if score[r, c] >= self.config.min_overlap}

    def _new_track(self, label: str) -> ObjectTrack:
        track = ObjectTrack(self._next_id, label)
        self.tracks[track.track_id] = track
        self._next_id += 1
        return track

    def _merge_duplicates(self) -> None:
        merged = True
        while merged:
            merged = False
            ids = sorted(self.tracks)
            for i, a in enumerate(ids):
                for b in ids[i + 1:]:
                    ta, tb = self.tracks[a], self.tracks[b]
                    if ta.label == tb.label and overlap(ta.voxels, tb.voxels) > self.config.merge_overlap:
                        self._absorb(ta, tb)
                        merged = True
                        break
                if merged:
                    break

    def _absorb(self, keep: ObjectTrack, gone: ObjectTrack) -> None:
        log.info("merging track %d into track %d (%s)", gone.track_id, keep.track_id, keep.label)
        keep.observations.extend(gone.observations)
        keep.voxels = np.union1d(keep.voxels, gone.voxels)
        del self.tracks[gone.track_id]
        self.merged_into[gone.track_id] = keep.track_id


def associate(frames: list[RGBDFrame], T_world_cams: list[np.ndarray] | None = None,
              config: AssociationConfig = AssociationConfig()) -> list[ObjectTrack]:
    """Batch association of a whole sequence (poses default to each frame's own)."""
    if T_world_cams is not None and len(T_world_cams) != len(frames):
        raise InputError(f"{len(frames)} frames but {len(T_world_cams)} poses")
    associator = Associator(config)
    for k, frame in enumerate(frames):
        associator.update(frame, None if T_world_cams is None else T_world_cams[k])
    return associator.finalise()

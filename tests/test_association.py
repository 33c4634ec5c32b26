"""Association on synthetic masks: right tracks, duplicates merged, one-frame tracks dropped."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest

from gom_graph.errors import InputError
from gom_graph.geometry import rot_z
from gom_graph.graph.association import AssociationConfig, Associator, associate, overlap, voxel_codes
from gom_graph.testing import EllipsoidObject, default_scene, raycast_frame
from gom_graph.types import ObjectPose


@pytest.fixture(scope="module")
def scene():
    return default_scene(n_cameras=4, n_objects=2)


def _relabel(frame, mapping: dict[int, int], labels: dict[int, str]):
    mask = frame.instance_mask.copy()
    for old, new in mapping.items():
        mask[frame.instance_mask == old] = new
    return dataclasses.replace(frame, instance_mask=mask, instance_labels=labels)


def test_tracks_follow_objects_across_frames(scene):
    frames, objects = scene
    # instance ids differ from frame to frame (a detector numbers instances per image)
    shuffled = [_relabel(f, {1: 7 + k, 2: 3 + k}, {7 + k: "chair", 3 + k: "box"})
                for k, f in enumerate(frames)]
    tracks = associate(shuffled)
    assert len(tracks) == 2
    by_label = {t.label: t for t in tracks}
    assert set(by_label) == {"chair", "box"}
    assert by_label["chair"].frames == [0, 1, 2, 3]
    assert [i for _, i in by_label["chair"].observations] == [7, 8, 9, 10]
    assert [i for _, i in by_label["box"].observations] == [3, 4, 5, 6]
    mask = by_label["box"].mask_in(shuffled[2])
    assert np.array_equal(mask, shuffled[2].instance_mask == 5)


def test_label_disagreement_prevents_a_match(scene):
    frames, _ = scene
    relabelled = [frames[0], _relabel(frames[1], {}, {1: "table", 2: "box"})]
    tracks = associate(relabelled, config=AssociationConfig(min_frames=1))
    assert sorted(t.label for t in tracks) == ["box", "chair", "table"]


def test_split_detection_is_merged(scene):
    frames, _ = scene
    split = frames[1].instance_mask.copy()
    cols = np.nonzero((split == 1).any(0))[0]
    right = (split == 1) & (np.arange(split.shape[1])[None, :] > cols.mean())
    split[right] = 5
    labels = {1: "chair", 2: "box", 5: "chair"}
    frames_split = [frames[0], dataclasses.replace(frames[1], instance_mask=split, instance_labels=labels),
                    frames[2]]
    associator = Associator(AssociationConfig(min_frames=2))
    for f in frames_split:
        associator.update(f)
    tracks = associator.finalise()
    chairs = [t for t in tracks if t.label == "chair"]
    assert len(chairs) == 1, "the two halves of the chair must end as one track"
    assert sorted(i for f, i in chairs[0].observations if f == 1) == [1, 5]
    assert chairs[0].mask_in(frames_split[1]).sum() == (frames[1].instance_mask == 1).sum()


def test_duplicate_tracks_are_merged_later(scene):
    """Two tracks of the same object (created while the views did not overlap enough) merge
    once later views connect them."""
    frames, _ = scene
    associator = Associator(AssociationConfig(min_frames=1, min_overlap=0.99, merge_overlap=0.3,
                                              by_instance_id=False))
    for f in frames:
        associator.update(f)
    tracks = associator.finalise()
    assert len(tracks) == 2
    assert associator.merged_into, "duplicates were created and merged"


def test_one_frame_track_is_dropped(scene, caplog):
    frames, objects = scene
    lamp = EllipsoidObject(3, "lamp", ObjectPose(rot_z(0.0), np.array([-0.4, -0.6, 0.3]),
                                                 np.array([0.1, 0.1, 0.3])), np.ones(3))
    first = raycast_frame(0, frames[0].T_world_cam, frames[0].intrinsics, objects + [lamp])
    assert (first.instance_mask == 3).sum() > 30, "the lamp must be visible in the first frame"
    with caplog.at_level(logging.INFO, logger="gom_graph.graph.association"):
        tracks = associate([first] + frames[1:], config=AssociationConfig(min_frames=2))
    assert sorted(t.label for t in tracks) == ["box", "chair"]
    assert any("dropping track" in r.message and "lamp" in r.message for r in caplog.records)


def test_poses_are_used_for_backprojection(scene):
    frames, _ = scene
    wrong = [f.T_world_cam.copy() for f in frames]
    for T in wrong[1:]:
        T[:3, 3] += np.array([3.0, 0.0, 0.0])  # every later frame 3 m off: no overlap
    tracks = associate(frames, wrong, AssociationConfig(min_frames=1, by_instance_id=False))
    assert len(tracks) > 2
    with pytest.raises(InputError):
        associate(frames, wrong[:2])


def test_an_instance_id_stays_one_object_when_its_views_do_not_overlap(scene):
    """The mask stage's ids are the same object in every frame: views of one id that share no
    voxel (other parts of it, or drifted cameras) stay one track, unless ids are per frame."""
    frames, _ = scene
    apart = [f.T_world_cam.copy() for f in frames]
    for T in apart[1:]:
        T[:3, 3] += np.array([3.0, 0.0, 0.0])
    tracks = associate(frames, apart, AssociationConfig(min_frames=1))
    assert sorted((t.label, t.frames) for t in tracks) == [("box", [0, 1, 2, 3]),
                                                           ("chair", [0, 1, 2, 3])]
    assert len(associate(frames, apart, AssociationConfig(min_frames=1, by_instance_id=False))) > 2
    # the same id under another label is another object
    relabelled = [frames[0], _relabel(frames[1], {}, {1: "table", 2: "box"})]
    assert sorted(t.label for t in associate(relabelled, config=AssociationConfig(min_frames=1))) \
        == ["box", "chair", "table"]


def test_overlap_measure():
    a = voxel_codes(np.random.default_rng(0).uniform(0, 1, (500, 3)), 0.1)
    assert overlap(a, a) == 1.0
    assert overlap(a, voxel_codes(np.full((5, 3), 5.0), 0.1)) == 0.0

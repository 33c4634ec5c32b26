"""The mapping stage: the back-end the config names, with the run's refinement, and the map
into the recording."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.results import MapResult
from gom_graph.types import RGBDFrame
from gom_graph.viz.sink import Sink


def make_refinement(prior: Any, config: GomConfig, sink: Sink, executor: Any) -> Any:
    """The back-end's ``graph.refinement.Refinement`` of a run, the one place where the run's
    mapper settings (``mapper``: detail grids, mesh resolution), prompts (``prior.prompts``),
    mode and seed reach it: the object mapper initialises objects here, ``executor`` (local or
    Ray) refines them."""
    from gom_graph.graph.refinement import Refinement
    from gom_graph.mapping.distributed import refine_spec
    from gom_graph.mapping.object_mapper import ObjectMapper

    return Refinement(ObjectMapper(prior, config.mapper, sink), prompts=config.prior.prompts,
                      mode=config.mode, executor=executor, spec=refine_spec(prior, config.mapper),
                      base_seed=config.seed, mapper_config=config.mapper, sink=sink)


def backend_config(config: GomConfig) -> Any:
    """The back-end settings of a run: ``backend`` with an association that keeps tracks seen
    in ``input.min_views`` frames (1: objects seen once are mapped). The mapper's own settings
    reach the back-end through ``make_refinement``, not through these."""
    association = config.backend.association
    association = dataclasses.replace(association, min_frames=min(association.min_frames,
                                                                  config.input.min_views))
    return dataclasses.replace(config.backend, association=association)


def default_map_sequence(frames, odometry_poses, odometry_noise, prior, config: GomConfig, sink):
    """The back-end the config names (``graph.batch.map_sequence``, or
    ``graph.incremental.map_incremental`` with ``backend.incremental``) with the run's
    refinement on the configured executor."""
    from gom_graph.executor import executor_from_config
    from gom_graph.graph.batch import map_sequence
    from gom_graph.graph.incremental import map_incremental
    from gom_graph.mapping.modes import get_mode

    get_mode(config.mode)  # unknown modes fail before any work
    backend = backend_config(config)
    run = map_incremental if backend.incremental else map_sequence
    with executor_from_config(config.executor) as executor:
        refinement = make_refinement(prior, config, sink, executor)
        return run(frames, odometry_poses, odometry_noise, prior, backend, sink,
                   refinement=refinement)


def log_map(sink: Sink, frames: list[RGBDFrame], result: MapResult) -> None:
    """The map into the recording, the one place it is logged (the back-end logs only its
    scalars): the keyframes at their optimised poses, the objects, the trajectory."""
    for frame in frames:
        sink.log_frame(frame, result.T_world_cam.get(frame.index, frame.T_world_cam))
    for obj in result.objects:
        sink.log_object(obj)
    if result.T_world_cam:
        sink.log_trajectory(np.array([result.T_world_cam[i][:3, 3] for i in sorted(result.T_world_cam)]))

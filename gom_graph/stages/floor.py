"""The floor stage of a run: the floor height under the keyframes, for the mapper's box
initialisation (``mapper.icp.floor_z``)."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from gom_graph.config import GomConfig
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


def apply_floor(frames: list[RGBDFrame], config: GomConfig) -> GomConfig:
    """``config`` with the floor the keyframes show as ``mapper.icp.floor_z`` (and
    ``floor.contact`` as its ``floor_contact``), unless the floor is set or not estimated, and
    with the walls' yaw as ``mapper.icp.room_yaw`` (``floor.walls``, unless set)."""
    from gom_graph.masks.geometric import room_layout

    icp = config.mapper.icp
    want_floor = config.floor.estimate and icp.floor_z is None
    want_walls = config.floor.estimate and config.floor.walls and icp.room_yaw is None
    if not (want_floor or want_walls):
        return config
    layout = room_layout(frames, config.masks.geometric, walls=want_walls)
    changes = {}
    if want_floor:
        if layout.floor_z is None:
            log.info("floor: no floor plane in the keyframes; the boxes keep their observed bottoms")
        else:
            log.info("floor at z = %.3f m", layout.floor_z)
            changes.update(floor_z=layout.floor_z, floor_contact=config.floor.contact)
    if want_walls:
        if layout.wall_yaw is None:
            log.info("floor: no wall plane in the keyframes; no yaw hypotheses square to the walls")
        else:
            log.info("walls at yaw %.1f deg (mod 90)", float(np.degrees(layout.wall_yaw)))
            changes.update(room_yaw=layout.wall_yaw)
    if not changes:
        return config
    icp = dataclasses.replace(icp, **changes)
    return dataclasses.replace(config, mapper=dataclasses.replace(config.mapper, icp=icp))

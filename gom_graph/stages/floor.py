"""The floor stage of a run: the floor height under the keyframes, for the mapper's box
initialisation (``mapper.icp.floor_z``)."""

from __future__ import annotations

import dataclasses
import logging

from gom_graph.config import GomConfig
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


def apply_floor(frames: list[RGBDFrame], config: GomConfig) -> GomConfig:
    """``config`` with the floor the keyframes show as ``mapper.icp.floor_z`` (and
    ``floor.contact`` as its ``floor_contact``), unless the floor is set or not estimated."""
    from gom_graph.masks.geometric import floor_height

    icp = config.mapper.icp
    if not config.floor.estimate or icp.floor_z is not None:
        return config
    z = floor_height(frames, config.masks.geometric)
    if z is None:
        log.info("floor: no floor plane in the keyframes; the boxes keep their observed bottoms")
        return config
    log.info("floor at z = %.3f m", z)
    icp = dataclasses.replace(icp, floor_z=z, floor_contact=config.floor.contact)
    return dataclasses.replace(config, mapper=dataclasses.replace(config.mapper, icp=icp))

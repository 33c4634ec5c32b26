"""The prior stage: the shape prior the config names, and a note for every prompt it does not
know."""

from __future__ import annotations

import logging
from typing import Any

from gom_graph.config import GomConfig
from gom_graph.errors import InputError
from gom_graph.registry import PRIORS
from gom_graph.types import RGBDFrame

log = logging.getLogger(__name__)


def load_prior(config: GomConfig) -> Any:
    """The shape prior named ``config.prior.name`` (PriorUnavailableError without weights)."""
    try:
        return PRIORS.create(config.prior.name, **config.prior.options)
    except TypeError as err:  # a factory taking **kwargs passes them on: checked only here
        if "keyword argument" not in str(err) or not config.prior.options:
            raise
        raise InputError(f"bad prior.options for '{config.prior.name}': {err}") from None


def check_prompts(frames: list[RGBDFrame], prior: Any, config: GomConfig) -> list[str]:
    """Log every category whose prompt the prior does not know (it maps them unconditionally)."""
    categories = sorted({c for f in frames for c in f.instance_labels.values()})
    notes = []
    for category in categories:
        prompt = config.prior.prompts.get(category, category)
        condition = prior.encode_prompt(prompt)
        if getattr(condition, "category", prompt) is None:
            notes.append(f"prompt '{prompt}' matches no category of prior '{config.prior.name}'; "
                         "its objects are mapped with the unconditional prior")
            log.warning(notes[-1])
    return notes

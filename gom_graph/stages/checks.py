"""Up-front checks: every plug-in name the config uses exists before any frame is read."""

from __future__ import annotations

import importlib
from typing import Any, Callable

from gom_graph.config import GomConfig
from gom_graph.errors import InputError
from gom_graph.registry import DATASETS, MASK_SOURCES, POSE_SOURCES, PRIORS


def load_plugins() -> None:
    """Fill the dataset, pose-source, mask-source and prior registries (``gom_graph.plugins``)."""
    importlib.import_module("gom_graph.plugins")


def check_names(config: GomConfig) -> None:
    """Every loader, pose source, mask source, prior, mode and executor the config names
    exists (and the Ray address is well formed): an InputError before any frame is read."""
    from gom_graph.executor import check_executor_config
    from gom_graph.mapping.modes import get_mode

    load_plugins()
    DATASETS.get(config.dataset.format)
    POSE_SOURCES.get(config.odometry.source)
    MASK_SOURCES.get(config.masks.source)
    check_options(PRIORS.get(config.prior.name), config.prior.options,
                  f"prior.options for '{config.prior.name}'")
    get_mode(config.mode)
    check_executor_config(config.executor)


def check_options(factory: Callable[..., Any], options: dict[str, Any], what: str) -> None:
    """InputError when ``factory`` does not take the keyword arguments ``options``."""
    import inspect

    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # no signature to check (a builtin): the call will tell
        return
    try:
        signature.bind_partial(**options)
    except TypeError as err:
        known = [n for n, p in signature.parameters.items()
                 if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
        raise InputError(f"bad {what}: {err}; known: {', '.join(known) or 'none'}") from None

"""A small explicit registry for plug-ins (datasets, pose sources, mask sources, shape priors).

Plug-ins register a factory under a name, optionally with the config dataclass of their own
settings; callers look them up by that name. There is no import-time discovery: each registry is
filled by the modules that define its plug-ins, and one module per stage lists them (datasets and
priors: ``gom_graph.plugins``; pose sources: ``gom_graph.odometry.config``; mask sources:
``gom_graph.masks.config``).

A stage's config section is built from its registry (``stage_config``): every plug-in that
registered a config type gets a sub-section named after it (``-`` as ``_``, e.g.
``odometry.kiss_icp``), so a new plug-in needs only its module and one registry line.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Generic, TypeVar

from gom_graph.errors import InputError

T = TypeVar("T")


def section_name(name: str) -> str:
    """The config attribute of plug-in ``name``: ``"kiss-icp"`` -> ``"kiss_icp"``."""
    return name.replace("-", "_")


class Registry(Generic[T]):
    """Name -> factory map with clear errors for unknown names."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._factories: dict[str, Callable[..., T]] = {}
        self._configs: dict[str, type] = {}

    def register(self, name: str, config: type | None = None
                 ) -> Callable[[Callable[..., T]], Callable[..., T]]:
        """Register a factory under ``name``; ``config`` is the dataclass of its own settings
        (its section in the stage config, see ``stage_config``)."""
        def decorator(factory: Callable[..., T]) -> Callable[..., T]:
            if name in self._factories:
                raise ValueError(f"{self.kind} '{name}' is registered twice")
            self._factories[name] = factory
            if config is not None:
                self._configs[name] = config
            return factory

        return decorator

    def get(self, name: str) -> Callable[..., T]:
        try:
            return self._factories[name]
        except KeyError:
            raise InputError(
                f"unknown {self.kind} '{name}'; known: {', '.join(sorted(self._factories))}"
            ) from None

    def create(self, name: str, *args, **kwargs) -> T:
        return self.get(name)(*args, **kwargs)

    def from_section(self, section: Any, name: str | None = None, **kwargs) -> T:
        """The plug-in ``name`` (default ``section.source``) built from its own settings in the
        stage config ``section`` (none for a plug-in without a config type)."""
        name = section.source if name is None else name
        factory = self.get(name)
        if name in self._configs:
            return factory(getattr(section, section_name(name)), **kwargs)
        return factory(**kwargs)

    def configs(self) -> dict[str, type]:
        """Plug-in name -> config dataclass, in registration order."""
        return dict(self._configs)

    def names(self) -> list[str]:
        return sorted(self._factories)

    def __contains__(self, name: str) -> bool:
        return name in self._factories


def stage_config(cls_name: str, module: str, doc: str, registry: Registry,
                 head: list[tuple], tail: list[tuple], frozen: bool = False) -> type:
    """The config dataclass of a stage: the ``head`` fields, one sub-section per plug-in of
    ``registry`` with a config type (default: that type's defaults), then the ``tail`` fields.
    Fields are ``(name, type, dataclasses.field(...))`` triples as ``make_dataclass`` takes;
    ``module`` is where the class is bound (so that it pickles)."""
    sections = [(section_name(name), config, dataclasses.field(
        default_factory=config, metadata={"doc": f"Settings of the {name} {registry.kind}."}))
        for name, config in sorted(registry.configs().items())]
    cls = dataclasses.make_dataclass(cls_name, [*head, *sections, *tail], frozen=frozen)
    cls.__module__, cls.__doc__ = module, doc
    return cls


DATASETS: Registry = Registry("dataset")
PRIORS: Registry = Registry("shape prior")
SHAPE_MODELS: Registry = Registry("shape model")
POSE_SOURCES: Registry = Registry("pose source")
MASK_SOURCES: Registry = Registry("mask source")
"""Mask source name -> function (keyframes, MaskConfig) -> keyframes with instance masks."""

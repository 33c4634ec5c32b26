"""A small explicit registry for plug-ins (shape priors, datasets, pose sources).

Plug-ins register a factory under a name; callers look them up by that name. There is no
import-time discovery: each registry is filled by the modules that define its plug-ins, and the
package lists those modules in ``gom_graph.plugins``.
"""

from __future__ import annotations

from typing import Callable, Generic, TypeVar

from gom_graph.errors import InputError

T = TypeVar("T")


class Registry(Generic[T]):
    """Name -> factory map with clear errors for unknown names."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._factories: dict[str, Callable[..., T]] = {}

    def register(self, name: str) -> Callable[[Callable[..., T]], Callable[..., T]]:
        def decorator(factory: Callable[..., T]) -> Callable[..., T]:
            if name in self._factories:
                raise ValueError(f"{self.kind} '{name}' is registered twice")
            self._factories[name] = factory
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

    def names(self) -> list[str]:
        return sorted(self._factories)

    def __contains__(self, name: str) -> bool:
        return name in self._factories


DATASETS: Registry = Registry("dataset")
PRIORS: Registry = Registry("shape prior")
POSE_SOURCES: Registry = Registry("pose source")

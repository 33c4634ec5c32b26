"""Progress display of the stages: a transient bar over items, a spinner for a whole stage."""

from __future__ import annotations

import contextlib
import logging
from typing import Iterable, Iterator, TypeVar

log = logging.getLogger(__name__)
T = TypeVar("T")


def track(items: Iterable[T], description: str, total: int | None = None,
          enabled: bool = True) -> Iterator[T]:
    """A rich progress bar over ``items`` (transient; silent when ``enabled`` is False)."""
    if not enabled:
        yield from items
        return
    from rich.progress import track as rich_track

    yield from rich_track(items, description=description, total=total, transient=True)


@contextlib.contextmanager
def status(description: str, enabled: bool = True) -> Iterator[None]:
    """A rich spinner on stderr for a stage without progress callbacks."""
    log.info(description)
    if not enabled:
        yield
        return
    from rich.console import Console

    with Console(stderr=True).status(description):
        yield

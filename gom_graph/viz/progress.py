"""Progress bars with counts for the long stages of a run (odometry frames; mapping rounds,
objects and iterations), drawn on stderr only when it is a terminal.

The stages do not know about progress: odometry iterates a frame list that counts what it
hands out, and mapping logs to a sink that counts rounds (``graph/error``), objects and
iterations (``objects/<id>/loss...``) before passing every call on.
"""

from __future__ import annotations

import contextlib
import re
from typing import Any, Callable, Iterator

import numpy as np

_OBJECT_LOSS = re.compile(r"objects/(\d+)/loss(/total)?$")
"""Scalars logged once per refinement iteration of one object (driver or executor)."""
ROUND_SCALAR = "graph/error"
"""Scalar logged once per alternation round (after the graph solve)."""


def progress_enabled(show_progress: bool) -> bool:
    """Bars are drawn when asked for and stderr is an interactive terminal (never in logs,
    pipes or tests)."""
    if not show_progress:
        return False
    from rich.console import Console

    return Console(stderr=True).is_terminal


@contextlib.contextmanager
def progress_bars(enabled: bool) -> Iterator[Any]:
    """A transient rich Progress on stderr (None when disabled)."""
    if not enabled:
        yield None
        return
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                               TimeElapsedColumn, TimeRemainingColumn)

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=Console(stderr=True), transient=True) as progress:
        yield progress


class CountedFrames(list):
    """A frame list that calls ``advance`` for every frame it hands out while iterated."""

    def __init__(self, frames: list, advance: Callable[[], None]) -> None:
        super().__init__(frames)
        self.advance = advance

    def __iter__(self) -> Iterator[Any]:
        for frame in super().__iter__():
            yield frame
            self.advance()


class ProgressSink:
    """A sink that counts mapping work into ``on_round`` / ``on_iteration(object_id)`` and
    passes every call on to ``inner``."""

    def __init__(self, inner: Any, on_round: Callable[[], None],
                 on_iteration: Callable[[int], None]) -> None:
        self.inner, self.on_round, self.on_iteration = inner, on_round, on_iteration

    def log_frame(self, frame: Any, T_world_cam: np.ndarray) -> None:
        self.inner.log_frame(frame, T_world_cam)

    def log_object(self, obj: Any) -> None:
        self.inner.log_object(obj)

    def log_scalar(self, name: str, value: float, iteration: int) -> None:
        self.inner.log_scalar(name, value, iteration)
        if name == ROUND_SCALAR:
            self.on_round()
        elif (match := _OBJECT_LOSS.match(name)) is not None:
            self.on_iteration(int(match.group(1)))

    def log_trajectory(self, positions_world: np.ndarray) -> None:
        self.inner.log_trajectory(positions_world)

    def close(self) -> None:
        self.inner.close()


@contextlib.contextmanager
def odometry_progress(frames: list, enabled: bool) -> Iterator[list]:
    """``frames`` counted by an "odometry" bar (frames done / all)."""
    with progress_bars(enabled) as progress:
        if progress is None:
            yield frames
            return
        task = progress.add_task("odometry: frames", total=len(frames))
        yield CountedFrames(frames, lambda: progress.advance(task))


@contextlib.contextmanager
def mapping_progress(sink: Any, rounds: int, enabled: bool) -> Iterator[Any]:
    """``sink`` wrapped to drive three bars: rounds (of at most ``rounds``), objects refined
    and refinement iterations."""
    with progress_bars(enabled) as progress:
        if progress is None:
            yield sink
            return
        round_task = progress.add_task("mapping: rounds", total=rounds)
        object_task = progress.add_task("mapping: objects", total=None)
        iteration_task = progress.add_task("mapping: iterations", total=None)
        seen: set[int] = set()

        def on_iteration(object_id: int) -> None:
            progress.advance(iteration_task)
            if object_id not in seen:
                seen.add(object_id)
                progress.update(object_task, completed=len(seen))

        yield ProgressSink(sink, lambda: progress.advance(round_task), on_iteration)

"""Thread counts of the numerical libraries for a block of work, restored afterwards."""

from __future__ import annotations

import contextlib
from typing import Iterator


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (None: leave the count as it is)."""
    import torch

    if n is None:
        yield
        return
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


@contextlib.contextmanager
def open3d_threads(n: int | None) -> Iterator[None]:
    """Run the block with at most ``n`` Open3D threads (None: leave the count as it is)."""
    if n is None:
        yield
        return
    import open3d as o3d

    previous = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(n)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(previous)


@contextlib.contextmanager
def compute_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` threads in torch and in Open3D (None: leave both as they are).

    Part of determinism: a parallel float reduction (a matrix product, ICP's normal equations)
    may round differently with another thread count, and a sequence's map then differs in the
    last bits. A Ray worker starts with one thread per CPU it holds, this process with one per
    core, so the executors fix the count for every task they run."""
    with torch_threads(n), open3d_threads(n):
        yield

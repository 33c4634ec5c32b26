"""Batched evaluation of GTSAM custom factors on ``[O(i), S(i), X(k)]``, shared by the rendering
and point-to-surface factors.

GTSAM calls each CustomFactor's callback one after another. The first callback that finds no
cached result for its inputs evaluates *every* active factor of the batch whose keys are in the
Values with one ``vmap`` per chunk and caches the results; the following callbacks of the same
linearisation read their rows (a row is used only if that factor's inputs equal the cached ones
exactly, so a stale cache can never be served).

The factors of a batch are ordered by sample size and each chunk is padded to its own largest
sample: every padding row costs a full evaluation, and an object's factors range from a few
dozen pixels (a small or far mask) to ``max_pixels``. On the graph round of 80 keyframes x 10
objects (mean 63 of at most 104 pixels) that took the round from 20.7 to 14.2 s
(benchmarks/RESULTS.md, "Chunks padded to their own largest sample").

A subclass says how to stack its samples (``_stack_samples``), which per-factor residual /
Jacobian functions to vmap (passed to ``__init__``), how many rows a sample has
(``_sample_rows``), the factor's default noise (``_default_noise``) and how to flatten a row
into the factor's residual vector and Jacobian (``_flatten``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import gtsam
import numpy as np
import torch
from torch.func import vmap

from gom_graph.errors import InputError

BLOCK_WIDTHS = (6, 3, 6)
"""Jacobian block widths in key order: object pose, object log-scale, camera pose."""


@dataclass
class BatchEntry:
    """One registered observation of a batch."""

    keys: tuple[int, int, int]
    """(object pose, object log-scale, camera pose) keys."""
    sample: Any
    """The fixed observation sample (``PixelSample``, ``PointSample``): has ``padded(n)``."""
    latent: torch.Tensor
    """The shape latent, float64, detached (held fixed in the factor)."""
    active: bool = True
    """False once the factor was removed from the graph (no longer batch-evaluated)."""


@dataclass
class BatchCache:
    """The results of one batched evaluation."""

    index: dict[int, int]
    """Entry id -> row of ``inputs`` (rows are ordered by the entries' sample sizes)."""
    inputs: np.ndarray
    """(F, 35): flattened T_world_obj (16), log-scale (3), T_world_cam (16) of each row."""
    residuals: list[np.ndarray]
    """Per chunk, (F_chunk, P_chunk, ...) per-sample-row residuals, P_chunk the largest sample
    of the chunk."""
    jacobians: list[np.ndarray] | None
    """Per chunk, (F_chunk, P_chunk, ..., 15); None for an error-only evaluation."""
    chunk_size: int = 1
    """Rows per chunk: row r is row ``r % chunk_size`` of chunk ``r // chunk_size``."""
    ids: tuple[int, ...] = ()
    """The entries evaluated, in row order."""
    aux: list[tuple[torch.Tensor, ...]] | None = None
    """Per chunk, the detached auxiliaries of ``aux_fn`` (None without one): reused by the next
    evaluation at the same inputs (GTSAM linearises where it has just evaluated the error)."""


def read_inputs(values: gtsam.Values, keys: tuple[int, int, int]) -> np.ndarray:
    """(35,) flattened object pose matrix, log-scale and camera pose matrix of ``keys``."""
    o, s, c = keys
    return np.concatenate([values.atPose3(o).matrix().reshape(-1), values.atVector(s).reshape(3),
                           values.atPose3(c).matrix().reshape(-1)])


def split_blocks(J: np.ndarray, m: int) -> list[np.ndarray]:
    """The (m, 6), (m, 3), (m, 6) key blocks of an (m, 15) Jacobian, contiguous and checked."""
    blocks = [np.ascontiguousarray(J[:, 0:6]), np.ascontiguousarray(J[:, 6:9]),
              np.ascontiguousarray(J[:, 9:15])]
    for block, width in zip(blocks, BLOCK_WIDTHS):
        # GTSAM accepts wrongly shaped Jacobian blocks silently: check them here.
        assert block.shape == (m, width), f"Jacobian block {block.shape}, expected {(m, width)}"
    return blocks


class BatchedFactors:
    """Factors on ``[O(i), S(i), X(k)]`` that share one field model, linearised together.

    ``jacobian_fn(T_world_obj, log_scale, T_world_cam, latent, *sample_tensors)`` returns the
    (residual, Jacobian) of one factor at delta = 0 and ``residual_only_fn`` its residual; both
    are vmapped over the factors of a chunk. With an ``aux_fn`` (same arguments, returns a
    tuple of detached tensors, e.g. the surface search along the rays), its outputs are
    appended to the sample tensors of both, and kept for the next evaluation at the same
    inputs: an error evaluation followed by a linearisation at the same values computes them
    once.
    """

    def __init__(self, field_model: Callable, config: Any, batched: bool,
                 jacobian_fn: Callable, residual_only_fn: Callable,
                 aux_fn: Callable | None = None) -> None:
        self.field_model = field_model
        self.config = config
        self.batched = batched
        """False: every callback evaluates only its own factor (reference path, benchmarks)."""
        self._entries: list[BatchEntry] = []
        self._cache: BatchCache | None = None
        self.n_batched_calls = 0
        """How many batched evaluations ran (for tests and benchmarks)."""
        self._jac_fn = vmap(jacobian_fn)
        self._res_fn = vmap(residual_only_fn)
        self._aux_fn = vmap(aux_fn) if aux_fn is not None else None
        self.n_aux_calls = 0
        """How many chunks computed their auxiliaries (for tests and benchmarks)."""

    # -------------------------------------------------------------- subclass hooks
    def _sample_rows(self, sample: Any) -> int:
        """Rows (pixels, points) of a sample."""
        raise NotImplementedError

    def _default_noise(self, sample: Any) -> gtsam.noiseModel.Base:
        raise NotImplementedError

    def _aux_args(self, ids: list[int]) -> tuple[torch.Tensor, ...]:
        """Per-factor tensors (stacked over ``ids``) that ``aux_fn`` takes after the sample
        tensors (none by default)."""
        return ()

    def _stack_samples(self, samples: list[Any]) -> tuple[torch.Tensor, ...]:
        """The per-factor sample tensors of a chunk of equally padded samples, stacked."""
        raise NotImplementedError

    def _flatten(self, entry: BatchEntry, res: np.ndarray,
                 jac: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """The factor's residual (m,) and Jacobian (m, 15) from its cached rows."""
        raise NotImplementedError

    # -------------------------------------------------------------- building
    def add(self, pose_key: int, scale_key: int, camera_key: int, sample: Any,
            latent: torch.Tensor, noise: gtsam.noiseModel.Base | None = None) -> gtsam.CustomFactor:
        """Register an observation and return its CustomFactor (the subclass's default noise
        when ``noise`` is None)."""
        entry = BatchEntry((pose_key, scale_key, camera_key), sample,
                           torch.as_tensor(latent, dtype=torch.float64).detach())
        if self._entries and entry.latent.shape != self._entries[0].latent.shape:
            raise InputError(f"latent shape {tuple(entry.latent.shape)} differs from the batch's "
                             f"{tuple(self._entries[0].latent.shape)}")
        entry_id = len(self._entries)
        self._entries.append(entry)
        self._cache = None
        if noise is None:
            noise = self._default_noise(sample)
        return gtsam.CustomFactor(noise, list(entry.keys), partial(self._callback, entry_id))

    def deactivate(self, entry_id: int) -> None:
        """Stop evaluating an entry in batches (its factor was removed from the graph)."""
        self._entries[entry_id].active = False
        self._cache = None

    def __len__(self) -> int:
        return len(self._entries)

    def keys(self, entry_id: int) -> tuple[int, int, int]:
        """(object pose, object log-scale, camera pose) keys of an entry."""
        return self._entries[entry_id].keys

    # -------------------------------------------------------------- evaluation
    def linearize_entry(self, entry_id: int, values: gtsam.Values) -> tuple[np.ndarray, list[np.ndarray]]:
        """Residual (m,) and Jacobian blocks [(m, 6), (m, 3), (m, 6)] of one entry."""
        return self._evaluate(entry_id, values, want_jacobian=True)

    def error_entry(self, entry_id: int, values: gtsam.Values) -> np.ndarray:
        return self._evaluate(entry_id, values, want_jacobian=False)[0]

    def _callback(self, entry_id: int, this: gtsam.CustomFactor, values: gtsam.Values,
                  H: list | None) -> np.ndarray:
        r, blocks = self._evaluate(entry_id, values, want_jacobian=H is not None)
        if H is not None:
            for i, block in enumerate(blocks):
                H[i] = block
        return r

    def _evaluate(self, entry_id: int, values: gtsam.Values,
                  want_jacobian: bool) -> tuple[np.ndarray, list[np.ndarray]]:
        entry = self._entries[entry_id]
        inputs = read_inputs(values, entry.keys)
        row = self._cached_row(entry_id, inputs, want_jacobian)
        if row is None:
            ids = self._batch_ids(values, entry_id) if self.batched else [entry_id]
            self._cache = self._compute(ids, values, want_jacobian)
            row = self._cache.index[entry_id]
        return self._unpack(entry, row, want_jacobian)

    def _cached_row(self, entry_id: int, inputs: np.ndarray, want_jacobian: bool) -> int | None:
        cache = self._cache
        if cache is None or entry_id not in cache.index:
            return None
        if want_jacobian and cache.jacobians is None:
            return None
        row = cache.index[entry_id]
        return row if np.array_equal(cache.inputs[row], inputs) else None

    def _batch_ids(self, values: gtsam.Values, entry_id: int) -> list[int]:
        ids = [i for i, e in enumerate(self._entries)
               if e.active and all(values.exists(k) for k in e.keys)]
        return ids if entry_id in ids else ids + [entry_id]

    def _compute(self, ids: list[int], values: gtsam.Values, want_jacobian: bool) -> BatchCache:
        # Rows ordered by sample size (stable), each chunk padded to its own largest sample:
        # padding rows cost a full evaluation each, and sizes vary (a 20-pixel mask's factor
        # next to a 112-pixel one). Each row's result is its own, whatever chunk it is in.
        sizes = {i: self._sample_rows(self._entries[i].sample) for i in ids}
        ids = sorted(ids, key=sizes.__getitem__)
        inputs = np.stack([read_inputs(values, self._entries[i].keys) for i in ids])
        reuse = self._reusable_aux(ids, inputs)
        res_chunks, jac_chunks, aux_chunks = [], [], []
        size = max(1, self.config.chunk_size)
        for n_chunk, start in enumerate(range(0, len(ids), size)):
            chunk = ids[start:start + size]
            args = self._stack_args(chunk, inputs[start:start + size], sizes[chunk[-1]])
            with torch.no_grad():
                if self._aux_fn is not None:
                    aux = (reuse[n_chunk] if reuse is not None else
                           self._aux_fn(*args, *self._aux_args(chunk)))
                    self.n_aux_calls += reuse is None
                    aux_chunks.append(aux)
                    args = (*args, *aux)
                if want_jacobian:
                    r, J = self._jac_fn(*args)
                    jac_chunks.append(J.numpy())
                else:
                    r = self._res_fn(*args)
            res_chunks.append(r.numpy())
        if self.batched:
            self.n_batched_calls += 1
        return BatchCache(index={i: row for row, i in enumerate(ids)}, inputs=inputs,
                          residuals=res_chunks, jacobians=jac_chunks if want_jacobian else None,
                          chunk_size=size, ids=tuple(ids),
                          aux=aux_chunks if self._aux_fn is not None else None)

    def _reusable_aux(self, ids: list[int], inputs: np.ndarray) -> list | None:
        """The cached auxiliaries when the cache holds the same entries at the same inputs."""
        cache = self._cache
        if (cache is None or cache.aux is None or cache.ids != tuple(ids)
                or not np.array_equal(cache.inputs, inputs)):
            return None
        return cache.aux

    def _stack_args(self, ids: list[int], inputs: np.ndarray, n_rows: int) -> tuple[torch.Tensor, ...]:
        x = torch.as_tensor(inputs, dtype=torch.float64)
        samples = [self._entries[i].sample.padded(n_rows) for i in ids]
        return (x[:, :16].reshape(-1, 4, 4), x[:, 16:19], x[:, 19:].reshape(-1, 4, 4),
                torch.stack([self._entries[i].latent for i in ids]), *self._stack_samples(samples))

    def _unpack(self, entry: BatchEntry, row: int,
                want_jacobian: bool) -> tuple[np.ndarray, list[np.ndarray]]:
        cache = self._cache
        assert cache is not None
        P = self._sample_rows(entry.sample)
        chunk, offset = divmod(row, cache.chunk_size)
        jac = cache.jacobians[chunk][offset, :P] if want_jacobian else None
        r, J = self._flatten(entry, cache.residuals[chunk][offset, :P], jac)
        if not want_jacobian:
            return r, []
        return r, split_blocks(J, r.shape[0])

"""Training samples of a shape's signed distance and colour.

A shape (``gom_graph.data.procedural.ProceduralShape`` or anything with the same three methods)
is sampled in its canonical frame: points near the exterior surface (surface points plus
Gaussian noise at two scales, where the decoder needs its accuracy) and points uniform in the
latent grid's cube (so the far field stays a sane, positive distance). Targets are the exact sdf
and the surface colour.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from gom_graph.errors import InputError


class SampleableShape(Protocol):
    """What the sampler needs from a shape (canonical frame, numpy in and out)."""

    def sdf(self, points: np.ndarray) -> np.ndarray: ...

    def colour(self, points: np.ndarray) -> np.ndarray: ...

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray: ...


@dataclass(frozen=True)
class SampleConfig:
    """How many samples of each kind to draw per shape."""

    n_near_fine: int = 3000
    """Surface points moved by N(0, sigma_fine^2) noise per axis."""
    n_near_coarse: int = 3000
    """Surface points moved by N(0, sigma_coarse^2) noise per axis."""
    n_uniform: int = 2000
    """Points uniform in [-bound, bound]^3."""
    sigma_fine: float = 0.01
    """Canonical units."""
    sigma_coarse: float = 0.06
    """Canonical units."""
    bound: float = 1.15
    """Half-size of the cube for uniform points (the latent grid's bound)."""
    colour_band: float = 0.04
    """Samples with |sdf| below this supervise the colour."""


@dataclass
class SdfSamples:
    """Point samples with their targets, float32."""

    points: np.ndarray
    """(N, 3) canonical coordinates."""
    sdf: np.ndarray
    """(N,) signed distance, canonical units (negative inside)."""
    colour: np.ndarray
    """(N, 3) surface colour in [0, 1] (meaningful where ``near_surface``)."""
    near_surface: np.ndarray
    """(N,) bool, |sdf| < colour_band."""

    def __len__(self) -> int:
        return len(self.sdf)


def sample_shape(shape: SampleableShape, rng: np.random.Generator,
                 config: SampleConfig = SampleConfig()) -> SdfSamples:
    """Draw ``SdfSamples`` of one shape."""
    n_surface = config.n_near_fine + config.n_near_coarse
    if n_surface + config.n_uniform <= 0:
        raise InputError("SampleConfig asks for no samples")
    surface = np.asarray(shape.sample_surface(max(n_surface, 1), rng), dtype=np.float64)[:n_surface]
    sigma = np.concatenate([np.full(config.n_near_fine, config.sigma_fine),
                            np.full(config.n_near_coarse, config.sigma_coarse)])[:, None]
    near = surface + rng.normal(size=surface.shape) * sigma
    uniform = rng.uniform(-config.bound, config.bound, size=(config.n_uniform, 3))
    points = np.concatenate([near, uniform], 0)
    return samples_at(shape, points, config.colour_band)


def samples_at(shape: SampleableShape, points: np.ndarray, colour_band: float = 0.04) -> SdfSamples:
    """Exact targets of ``shape`` at given ``points``."""
    sdf = np.asarray(shape.sdf(points), dtype=np.float64)
    colour = np.clip(np.asarray(shape.colour(points), dtype=np.float64), 0.0, 1.0)
    if sdf.shape != (len(points),) or colour.shape != (len(points), 3):
        raise InputError(f"shape returned sdf {sdf.shape} / colour {colour.shape} for "
                         f"{len(points)} points")
    return SdfSamples(points.astype(np.float32), sdf.astype(np.float32),
                      colour.astype(np.float32), np.abs(sdf) < colour_band)


def dense_observation(shape: SampleableShape, rng: np.random.Generator, n_surface: int = 4000,
                      n_space: int = 4000) -> SdfSamples:
    """What a dense, all-round observation gives: surface points (sdf = 0, with colour) plus
    sdf samples around the surface and in free space. Used to measure how well a latent can
    fit a new shape with the decoder frozen."""
    surface = np.asarray(shape.sample_surface(n_surface, rng), dtype=np.float64)
    on_surface = SdfSamples(surface.astype(np.float32), np.zeros(len(surface), np.float32),
                            np.clip(shape.colour(surface), 0, 1).astype(np.float32),
                            np.ones(len(surface), bool))
    config = SampleConfig(n_near_fine=n_space // 4, n_near_coarse=n_space // 4,
                          n_uniform=n_space - 2 * (n_space // 4))
    return concat_samples([on_surface, sample_shape(shape, rng, config)])


def concat_samples(parts: list[SdfSamples]) -> SdfSamples:
    return SdfSamples(np.concatenate([p.points for p in parts]),
                      np.concatenate([p.sdf for p in parts]),
                      np.concatenate([p.colour for p in parts]),
                      np.concatenate([p.near_surface for p in parts]))

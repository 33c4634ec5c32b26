"""The shape model: decoder, latent layout, normalisation and mesh extraction in one object.

A shape prior works on *normalised* latents ``z``, flat vectors of ``latent_spec.size`` values;
the decoder works on *raw* latents of shape ``latent_spec.shape`` (the bundled decoder's feature
grid ``(C, R, R, R)``). ``ShapeModel.normalise`` / ``denormalise`` map between the two: an
optional per-dimension affine map (``LatentNormaliser``, the statistics of the latents a prior
was trained on) and a reshape. Without a ``latent_spec`` the decoder reads ``z`` as it is
(analytic stand-ins whose latent is, e.g., an ellipsoid's semi-axes).

Shape models are registered in ``gom_graph.registry.SHAPE_MODELS``; "bundled" is the grid
decoder shipped in ``gom_graph/shape/weights/decoder.pt``. A prior refers to the shape model its
latents belong to (``prior.shape_model``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from gom_graph.registry import SHAPE_MODELS
from gom_graph.shape.field import DEFAULT_WEIGHTS, LatentSpec, load_decoder

if TYPE_CHECKING:
    from gom_graph.shape.mesh import FieldModel

WEIGHTS_DIR = DEFAULT_WEIGHTS.parent
"""The package folder of the bundled shape model's weights."""
DECODER_FILE = DEFAULT_WEIGHTS.name


@dataclass(frozen=True)
class BundledShapeConfig:
    """Settings of the bundled shape model (the grid decoder)."""

    weights: Path | None = None
    """Decoder weight file; None = the ``decoder.pt`` shipped with the package."""


@dataclass(frozen=True)
class ShapeModelConfig:
    """Which shape model decodes the latents, and its settings."""

    name: str = "bundled"
    """Shape model name in ``registry.SHAPE_MODELS``."""
    bundled: BundledShapeConfig = field(default_factory=BundledShapeConfig)
    """Settings of the bundled shape model."""


@dataclass
class LatentNormaliser:
    """Per-dimension affine normalisation of flat latents."""

    mean: torch.Tensor
    """(D,)"""
    std: torch.Tensor
    """(D,), already floored."""

    @staticmethod
    def fit(flat: torch.Tensor, floor_ratio: float = 0.1) -> "LatentNormaliser":
        """Mean/std over the rows of ``flat`` (N, D); std floored at ``floor_ratio`` x median."""
        mean = flat.mean(0)
        std = flat.std(0) if len(flat) > 1 else torch.ones_like(mean)
        floor = floor_ratio * std.median().clamp_min(1e-12)
        return LatentNormaliser(mean.to(torch.float32), std.clamp_min(floor).to(torch.float32))


class ShapeModel:
    """A field decoder ``(raw latent, canonical points) -> (sdf, rgb)`` with its latent layout
    and the normalisation between the prior's flat latents and the decoder's raw ones."""

    def __init__(self, decoder: FieldModel, latent_spec: LatentSpec | None = None,
                 normaliser: LatentNormaliser | None = None) -> None:
        """``latent_spec`` None: the decoder reads latents as they are (no reshape, no
        normalisation). ``normaliser`` None: normalisation is the reshape alone."""
        self.decoder = decoder
        self.latent_spec = latent_spec
        self.normaliser = normaliser

    @property
    def canonical_frame(self) -> str:
        """The frame the decoder's shapes live in (``gom_graph.shape.frames``): "per-axis"
        (the default; analytic stand-ins too) or "proportional"."""
        return getattr(self.decoder, "canonical_frame", "per-axis")

    @property
    def is_network(self) -> bool:
        """The decoder is a torch module (not an analytic field)."""
        return isinstance(self.decoder, torch.nn.Module)

    def normalise(self, latent: torch.Tensor) -> torch.Tensor:
        """Raw latent (..., *latent_spec.shape) -> normalised flat (..., D)."""
        if self.latent_spec is None:
            return latent
        flat = latent.reshape(*latent.shape[:-len(self.latent_spec.shape)], -1)
        if self.normaliser is None:
            return flat
        return (flat - self.normaliser.mean) / self.normaliser.std

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        """Normalised flat (..., D) -> raw latent (..., *latent_spec.shape)."""
        if self.latent_spec is None:
            return z
        flat = z if self.normaliser is None else z * self.normaliser.std + self.normaliser.mean
        return flat.reshape(*z.shape[:-1], *self.latent_spec.shape)

    def extract_mesh(self, latent: torch.Tensor, resolution: int = 64) -> Any:
        """Coloured canonical-frame mesh of a raw ``latent`` (``shape.mesh.extract_mesh``);
        None when the decoded field has no surface."""
        from gom_graph.shape.mesh import extract_mesh

        return extract_mesh(self.decoder, latent, resolution)

    def with_normaliser(self, normaliser: LatentNormaliser | None) -> "ShapeModel":
        """The same decoder and layout with another normalisation (a prior's statistics)."""
        return ShapeModel(self.decoder, self.latent_spec, normaliser)


@SHAPE_MODELS.register("bundled", config=BundledShapeConfig)
def create_bundled_shape_model(config: BundledShapeConfig = BundledShapeConfig(),
                               normaliser: LatentNormaliser | None = None) -> ShapeModel:
    """Registry factory: the grid decoder of ``config.weights`` (default: the shipped
    ``decoder.pt``; eval mode, parameters frozen) with the normalisation ``normaliser``."""
    decoder = load_decoder(Path(config.weights) if config.weights is not None else DEFAULT_WEIGHTS)
    return ShapeModel(decoder, decoder.spec, normaliser)


def load_shape_model(config: ShapeModelConfig = ShapeModelConfig(), **kwargs) -> ShapeModel:
    """The shape model ``config.name`` built from its settings in ``config`` (InputError for an
    unknown name or missing weights); ``kwargs`` go to its factory (e.g. ``normaliser``)."""
    return SHAPE_MODELS.from_section(config, config.name, **kwargs)

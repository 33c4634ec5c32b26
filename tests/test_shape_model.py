"""The shape model: normalisation, registry, mesh extraction and where its weights ship."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
import torch

from gom_graph.errors import InputError
from gom_graph.registry import SHAPE_MODELS
from gom_graph.shape.field import DEFAULT_WEIGHTS, LatentSpec, ShapeDecoder, save_decoder
from gom_graph.shape.model import (DECODER_FILE, WEIGHTS_DIR, BundledShapeConfig, LatentNormaliser,
                                   ShapeModel, ShapeModelConfig, load_shape_model)

SPEC = LatentSpec(channels=2, resolution=3)  # D = 54


def sphere_field(latent: torch.Tensor, points: torch.Tensor):
    """An analytic field: a sphere of radius latent[0], grey."""
    sdf = points.norm(dim=-1) - latent[0]
    return sdf, torch.full((*points.shape[:-1], 3), 0.5)


def test_normalise_is_the_affine_map_and_a_reshape() -> None:
    gen = torch.Generator().manual_seed(0)
    mean, std = torch.randn(SPEC.size, generator=gen), torch.rand(SPEC.size, generator=gen) + 0.5
    shape = ShapeModel(ShapeDecoder(SPEC, hidden=8, n_layers=1), SPEC, LatentNormaliser(mean, std))
    latent = torch.randn(5, *SPEC.shape, generator=gen)
    z = shape.normalise(latent)
    assert z.shape == (5, SPEC.size)
    assert torch.equal(z, (latent.reshape(5, -1) - mean) / std)
    assert torch.equal(shape.denormalise(z), (z * std + mean).reshape(5, *SPEC.shape))
    torch.testing.assert_close(shape.denormalise(z), latent, atol=1e-5, rtol=1e-5)
    plain = shape.with_normaliser(None)
    assert plain.decoder is shape.decoder
    assert torch.equal(plain.normalise(latent), latent.reshape(5, -1))


def test_without_a_latent_spec_latents_are_read_as_they_are() -> None:
    shape = ShapeModel(sphere_field)
    axes = torch.tensor([0.7, 0.2, 0.1])
    assert shape.normalise(axes) is axes and shape.denormalise(axes) is axes
    assert not shape.is_network and ShapeModel(ShapeDecoder(SPEC), SPEC).is_network


def test_extract_mesh_decodes_the_latent() -> None:
    mesh = ShapeModel(sphere_field).extract_mesh(torch.tensor([0.6]), 24)
    radii = torch.as_tensor(mesh.vertices).norm(dim=-1)
    assert float((radii - 0.6).abs().max()) < 0.02
    assert ShapeModel(sphere_field).extract_mesh(torch.tensor([-1.0]), 16) is None  # no surface


def test_registry_builds_the_bundled_model_from_a_weight_file(tmp_path) -> None:
    import gom_graph.plugins  # noqa: F401  (fills the registries)

    assert "bundled" in SHAPE_MODELS
    decoder = ShapeDecoder(SPEC, hidden=8, n_layers=1)
    save_decoder(decoder, tmp_path / DECODER_FILE)
    norm = LatentNormaliser(torch.zeros(SPEC.size), torch.ones(SPEC.size))
    shape = load_shape_model(ShapeModelConfig(bundled=BundledShapeConfig(tmp_path / DECODER_FILE)),
                             normaliser=norm)
    assert shape.latent_spec == SPEC and shape.normaliser is norm
    assert torch.equal(shape.decoder.sdf_head.weight, decoder.sdf_head.weight)
    assert not any(p.requires_grad for p in shape.decoder.parameters())
    with pytest.raises(InputError, match="unknown shape model 'grid'; known: .*bundled"):
        load_shape_model(ShapeModelConfig(name="grid"))
    with pytest.raises(InputError, match="not found"):
        load_shape_model(ShapeModelConfig(bundled=BundledShapeConfig(tmp_path / "missing.pt")))


def test_the_shipped_decoder_is_the_shape_models_and_is_packaged() -> None:
    root = Path(__file__).resolve().parents[1]
    assert WEIGHTS_DIR == root / "gom_graph" / "shape" / "weights" == DEFAULT_WEIGHTS.parent
    setuptools = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "gom_graph.shape.weights" in setuptools["packages"]
    assert "*.pt" in setuptools["package-data"]["gom_graph.shape.weights"]
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip("the bundled decoder is not trained (gom-graph train-prior)")
    shape = load_shape_model()
    assert shape.latent_spec == LatentSpec() and shape.normaliser is None

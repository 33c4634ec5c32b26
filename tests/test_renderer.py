"""Differentiable SDF volume renderer: metric depth, silhouettes, gradients, forward mode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gom_graph.geometry import pixel_rays_cam, so3_exp, world_to_object_rays_t
from gom_graph.shape.field import LatentSpec, ShapeDecoder
from gom_graph.shape.renderer import RenderConfig, render_rays
from gom_graph.types import CameraIntrinsics


def assert_close(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-6) -> None:
    """Max-abs comparison (torch.testing's first call costs seconds of lazy imports)."""
    assert a.shape == b.shape, (a.shape, b.shape)
    diff = float((a.detach() - b.detach()).abs().max()) if a.numel() else 0.0
    assert diff <= atol, f"max difference {diff:.3g} > {atol:.3g}"

INTR = CameraIntrinsics(fx=60.0, fy=60.0, cx=16.0, cy=12.0, width=32, height=24)


def sphere_field(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit sphere in the canonical frame, colour = position-dependent."""
    return points.norm(dim=-1) - 1.0, (0.5 + 0.4 * points).clamp(0, 1)


def box_field(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The canonical box [-1, 1]^3 itself."""
    q = points.abs() - 1.0
    sdf = q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)
    return sdf, torch.full_like(points, 0.3)


def camera_rays(R_world_obj: np.ndarray, t_world_obj: np.ndarray, scale: np.ndarray):
    """Rays of a camera 2 m in front of the object (along the object's +x), looking at it,
    mapped into the canonical frame; plus the world-frame rays for the reference."""
    z_cam = -R_world_obj[:, 0]  # camera looks back along the object's front axis
    x_cam = R_world_obj[:, 1]
    y_cam = np.cross(z_cam, x_cam)
    R_world_cam = np.stack([x_cam, y_cam, z_cam], 1)
    cam_pos = t_world_obj + 2.0 * R_world_obj[:, 0]
    vs, us = np.meshgrid(np.arange(INTR.height), np.arange(INTR.width), indexing="ij")
    d_cam = pixel_rays_cam(us.ravel().astype(float), vs.ravel().astype(float), INTR)
    d_world = d_cam @ R_world_cam.T
    o_world = np.broadcast_to(cam_pos, d_world.shape)
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    o, d = world_to_object_rays_t(t(o_world), t(d_world), t(R_world_obj), t(t_world_obj), t(scale))
    return o, d


def slab_depth(o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact entry parameter of rays into [-1, 1]^3, and whether they hit."""
    ta, tb = (-1 - o) / d, (1 - o) / d
    near = torch.minimum(ta, tb).amax(-1)
    far = torch.maximum(ta, tb).amin(-1)
    return near, far > near


def sphere_depth(o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    a = (d * d).sum(-1)
    b = 2 * (o * d).sum(-1)
    c = (o * o).sum(-1) - 1.0
    disc = b * b - 4 * a * c
    t = (-b - disc.clamp_min(0).sqrt()) / (2 * a)
    return t, disc > 0


POSE_R = so3_exp(np.array([0.1, -0.2, 0.7]))
POSE_T = np.array([0.3, -0.2, 0.5])


@pytest.mark.parametrize("field, truth, scale", [
    (sphere_field, sphere_depth, np.array([0.5, 0.5, 0.5])),
    (box_field, slab_depth, np.array([0.5, 0.35, 0.4])),
])
def test_metric_depth_within_1cm(field, truth, scale) -> None:
    o, d = camera_rays(POSE_R, POSE_T, scale)
    out = render_rays(field, o, d, RenderConfig())
    t_true, hit_true = truth(o, d)
    # Rays well inside the silhouette (grazing rays near the rim are ambiguous by nature).
    t_exit, _ = truth(o + 3.0 * d, -d)
    # Rays whose chord through the object is at least 0.4 m: on the outermost rim (about the
    # outer 8% of the sphere's radius) the sdf never gets deep enough for the logistic opacity
    # (width 1 / sharpness) to saturate and depth is pulled backwards.
    chord = (3.0 - t_exit) - t_true
    inside = hit_true & (chord > 0.4)
    assert inside.sum() > 100
    err = (out.depth[inside] - t_true[inside]).abs()
    assert float(err.max()) < 0.01, f"max depth error {float(err.max()):.4f} m"
    assert float(out.opacity[inside].min()) > 0.97


def test_opacity_and_min_sdf_on_misses() -> None:
    o = torch.tensor([[-4.0, 0.0, 0.0], [-4.0, 0.3, 0.2], [-4.0, 3.0, 0.0], [-4.0, 0.0, -5.0]],
                     dtype=torch.float64)
    d = torch.tensor([[1.0, 0.0, 0.0]] * 4, dtype=torch.float64)
    out = render_rays(sphere_field, o, d)
    assert out.opacity[:2].min() > 0.99
    assert out.opacity[2:].max() < 1e-3
    assert bool(out.hit[:2].all()) and not bool(out.hit[2:].any())
    assert out.min_sdf[2:].min() > 0
    assert float(out.min_sdf[2]) == pytest.approx(2.0, abs=0.05)
    assert float(out.colour[2:].abs().max()) < 1e-3


def _small_decoder() -> tuple[ShapeDecoder, torch.Tensor]:
    torch.manual_seed(3)
    spec = LatentSpec(channels=1, resolution=3, bound=1.15)
    decoder = ShapeDecoder(spec, hidden=8, n_layers=2, n_freqs=1).double()
    # A latent whose decoded field is roughly a sphere, so rays cross a surface.
    with torch.no_grad():
        decoder.sdf_head.bias.fill_(0.0)
    latent = 0.3 * torch.randn(spec.shape, dtype=torch.float64)
    return decoder, latent


def _rays() -> tuple[torch.Tensor, torch.Tensor]:
    o = torch.tensor([[-3.0, 0.1, 0.05], [0.2, -3.0, 0.1]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0.02, 0.0], [0.0, 1.0, 0.03]], dtype=torch.float64)
    return o, d


def _rendered(decoder, latent, o, d, config) -> torch.Tensor:
    out = render_rays(lambda p: decoder(latent, p), o, d, config)
    return torch.cat([out.depth, out.opacity, out.colour.reshape(-1), out.min_sdf])


def test_gradients_match_finite_differences() -> None:
    decoder, latent = _small_decoder()
    o, d = _rays()
    config = RenderConfig(n_samples=16, sharpness=10.0)
    latent.requires_grad_(True)
    o.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda lat, orig: _rendered(decoder, lat, orig, d, config), (latent, o),
        eps=1e-6, atol=1e-5, rtol=1e-3)


def test_jacfwd_through_decoder_and_renderer() -> None:
    decoder, latent = _small_decoder()
    o, d = _rays()
    config = RenderConfig(n_samples=16, sharpness=10.0)
    fn = lambda lat, orig: _rendered(decoder, lat, orig, d, config)  # noqa: E731
    j_lat, j_o = torch.func.jacfwd(fn, argnums=(0, 1))(latent, o)
    r_lat, r_o = torch.func.jacrev(fn, argnums=(0, 1))(latent, o)
    assert_close(j_lat, r_lat)
    assert_close(j_o, r_o)
    assert float(j_lat.detach().abs().sum()) > 0 and float(j_o.detach().abs().sum()) > 0


def test_stratified_offsets_keep_the_depth_and_check_their_shape() -> None:
    """Samples at random depths within their bins render the sphere's metric depth as the
    evenly spaced ones do; zero offsets put them one bin apart; a wrong shape is an error."""
    o, d = camera_rays(POSE_R, POSE_T, np.array([0.5, 0.5, 0.5]))
    config = RenderConfig()
    generator = torch.Generator().manual_seed(0)
    offsets = torch.rand((len(o), config.n_samples), generator=generator, dtype=o.dtype)
    jittered = render_rays(sphere_field, o, d, config, offsets)
    t_true, hit_true = sphere_depth(o, d)
    t_exit, _ = sphere_depth(o + 3.0 * d, -d)
    inside = hit_true & ((3.0 - t_exit) - t_true > 0.4)  # as in test_metric_depth_within_1cm
    assert inside.sum() > 100
    err = (jittered.depth[inside] - t_true[inside]).abs()
    assert float(err.max()) < 0.015 and float(err.mean()) < 0.005
    assert not torch.equal(jittered.depth, render_rays(sphere_field, o, d, config).depth)
    seen = []
    render_rays(lambda p: (seen.append(p) or sphere_field(p)), o[:1], d[:1], config,
                torch.zeros((1, config.n_samples), dtype=o.dtype))
    t = ((seen[0][0] - o[0]) / d[0])[:, 0]
    assert float((t[1:] - t[:-1]).std()) < 1e-9  # evenly spaced, one bin apart
    with pytest.raises(ValueError, match="offsets must have shape"):
        render_rays(sphere_field, o, d, config, offsets[:, :3])

"""Shape latent and neural field.

A shape latent is a small feature grid ``(C, R, R, R)`` over the canonical cube
``[-bound, bound]^3`` (the object's box is ``[-1, 1]^3``). One decoder, shared by all objects,
maps (trilinearly interpolated grid feature, positional encoding of the point) to a signed
distance (canonical units) and an RGB colour in [0, 1].

Why a grid: the latent is local (a part of the object changes a part of the latent), which a
diffusion prior on a flat 4000-vector learns well on a CPU budget, and decoding is one small MLP.
Trilinear interpolation has two implementations of one function: torch's fused
``grid_sample`` (fast, reverse mode only) and gathers of the 8 cell corners, which also have
forward-mode derivatives (torch has none for ``grid_sampler_3d``, and the factor Jacobians use
``jacfwd``). ``trilinear`` takes the gathers under ``torch.func`` transforms and forward-mode
AD, and ``grid_sample`` everywhere else.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import torch
from torch import nn
from torch._C._functorch import is_functorch_wrapped_tensor
from torch.autograd import forward_ad

from gom_graph.errors import InputError
from gom_graph.shape.frames import check_frame

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "decoder.pt"
"""The bundled decoder, trained on the procedural categories (see docs/shape_model.md)."""


@dataclass(frozen=True)
class LatentSpec:
    """Shape of a shape latent."""

    channels: int = 4
    """Feature channels per grid cell."""
    resolution: int = 10
    """Grid cells per axis (4 x 10^3 = 4000 values: a cell every 0.26 canonical units)."""
    bound: float = 1.15
    """The grid covers the canonical cube [-bound, bound]^3 (the object box plus a margin)."""

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.channels, self.resolution, self.resolution, self.resolution)

    @property
    def size(self) -> int:
        return self.channels * self.resolution ** 3


def trilinear(grid: torch.Tensor, points: torch.Tensor, bound: float) -> torch.Tensor:
    """Interpolate ``grid`` (C, R, R, R), indexed [x, y, z], at ``points`` (..., 3) -> (..., C).

    Points outside the grid are clamped to its faces. A batch of grids ``(B, C, R, R, R)``
    takes points ``(B, ..., 3)`` (grid b is read at points[b]). The value and its derivatives
    are those of ``trilinear_gather`` whichever implementation runs (see the module docstring).
    """
    if _needs_forward_mode(grid, points):
        return trilinear_gather(grid, points, bound)
    return trilinear_fused(grid, points, bound)


_TOP_MARGIN = 1e-4
"""Both implementations read a point on the upper face of the grid at ``R - 1 - _TOP_MARGIN``
vertex units (inside the last cell, where the gathers need a next vertex)."""


def _needs_forward_mode(*tensors: torch.Tensor) -> bool:
    """Some tensor carries a forward-mode tangent or a ``torch.func`` wrapper (jacfwd, vmap)."""
    for t in tensors:
        if is_functorch_wrapped_tensor(t):
            return True
        if forward_ad._current_level >= 0 and forward_ad.unpack_dual(t).tangent is not None:
            return True
    return False


def trilinear_fused(grid: torch.Tensor, points: torch.Tensor, bound: float) -> torch.Tensor:
    """``trilinear`` by ``torch.nn.functional.grid_sample`` (no forward-mode derivative)."""
    batched = grid.dim() == 5
    grids = grid if batched else grid[None]
    B, C, R = grids.shape[0], grids.shape[1], grids.shape[2]
    lead = points.shape[1:-1] if batched else points.shape[:-1]
    # The same clamp as the gathers, in grid_sample's [-1, 1] coordinates (align_corners); it
    # keeps every read inside the grid, so the padding mode never acts ("border" would zero the
    # derivative on the lower faces, where the gathers keep it).
    top = 2.0 * (R - 1 - _TOP_MARGIN) / (R - 1) - 1.0
    coords = (points / bound).clamp(-1.0, top).reshape(B, -1, 1, 1, 3)
    # grid_sample reads (x, y, z) coordinates as (W, H, D): put the x axis last.
    dtype = torch.promote_types(grids.dtype, points.dtype)  # as the gathers' products promote
    volume = grids.permute(0, 1, 4, 3, 2).to(dtype)
    out = torch.nn.functional.grid_sample(volume, coords.to(dtype), mode="bilinear",
                                          padding_mode="zeros", align_corners=True)
    out = out.reshape(B, C, -1).transpose(1, 2).reshape(B, *lead, C)
    return out if batched else out[0]


def trilinear_gather(grid: torch.Tensor, points: torch.Tensor, bound: float) -> torch.Tensor:
    """``trilinear`` by gathers of the 8 cell corners (forward and reverse mode)."""
    return _trilinear_corners(grid, points, bound, with_gradient=False)[0]


def trilinear_with_gradient(grid: torch.Tensor, points: torch.Tensor,
                            bound: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``trilinear_gather`` (the same values, to the bit) and its derivative w.r.t. the points:
    (..., C) and (3, ..., C), row j the derivative along point coordinate j (zero where the
    clamp to the grid's faces holds the point)."""
    out, gradient = _trilinear_corners(grid, points, bound, with_gradient=True)
    assert gradient is not None
    return out, gradient


def _trilinear_corners(grid: torch.Tensor, points: torch.Tensor, bound: float,
                       with_gradient: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    batched = grid.dim() == 5
    C, R = grid.shape[-4], grid.shape[-3]
    raw = (points + bound) / (2 * bound) * (R - 1)
    g = raw.clamp(0, R - 1 - _TOP_MARGIN)
    i0 = torch.floor(g.detach()).long()
    f = g - i0.to(g.dtype)
    if batched:
        B = grid.shape[0]
        flat = grid.reshape(B, C, -1).transpose(1, 2).reshape(B * R ** 3, C)
        offset = (torch.arange(B, device=grid.device) * R ** 3).reshape(B, *([1] * (points.dim() - 2)))
    else:
        flat = grid.reshape(C, -1).T
        offset = 0
    base = (i0[..., 0] * R + i0[..., 1]) * R + i0[..., 2] + offset
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    out = 0.0
    gx = gy = gz = 0.0
    for dx in (0, 1):
        wx = fx if dx else 1 - fx
        for dy in (0, 1):
            wy = fy if dy else 1 - fy
            wxy = wx * wy
            for dz in (0, 1):
                wz = fz if dz else 1 - fz
                idx = base + ((dx * R + dy) * R + dz)
                feat = flat[idx.reshape(-1)].reshape(*idx.shape, C)
                out = out + (wxy * wz)[..., None] * feat
                if with_gradient:  # d w / d f of each axis: +1 on the upper corner, -1 below
                    gx = gx + ((1 if dx else -1) * wy * wz)[..., None] * feat
                    gy = gy + ((1 if dy else -1) * wx * wz)[..., None] * feat
                    gz = gz + ((1 if dz else -1) * wxy)[..., None] * feat
    if not with_gradient:
        return out, None
    held = ((raw >= 0) & (raw <= R - 1 - _TOP_MARGIN)).to(points.dtype) * ((R - 1) / (2 * bound))
    gradient = torch.stack([gx, gy, gz]) * held.movedim(-1, 0)[..., None]
    return out, gradient


@torch.no_grad()
def sample_on_grid(values: Callable[[torch.Tensor], torch.Tensor], resolution: int, bound: float,
                   dtype: torch.dtype = torch.float32, chunk: int = 65536) -> torch.Tensor:
    """``values(points)`` (one value per point) at the vertices of a ``resolution``^3 grid over
    [-bound, bound]^3, as an (R, R, R) tensor indexed [x, y, z] like ``trilinear``'s grids;
    evaluated ``chunk`` points at a time."""
    axis = torch.linspace(-bound, bound, resolution, dtype=dtype)
    points = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    out = torch.cat([values(points[i:i + chunk]) for i in range(0, len(points), chunk)])
    return out.reshape(resolution, resolution, resolution)


def positional_encoding(points: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """[p, sin(2^k pi p), cos(2^k pi p)] for k < n_freqs."""
    feats = [points]
    for k in range(n_freqs):
        feats += [torch.sin((2.0 ** k) * math.pi * points), torch.cos((2.0 ** k) * math.pi * points)]
    return torch.cat(feats, -1)


def positional_encoding_gradient(points: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """(3, ..., 3 (1 + 2 n_freqs)): row j the derivative of ``positional_encoding`` along point
    coordinate j."""
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    eye = eye.reshape(3, *([1] * (points.dim() - 1)), 3)
    rows = [eye.expand(3, *points.shape)]
    for k in range(n_freqs):
        c = (2.0 ** k) * math.pi
        rows += [eye * (c * torch.cos(c * points)), eye * (-c * torch.sin(c * points))]
    return torch.cat(rows, -1)


def softplus_slope(pre: torch.Tensor, softplus: nn.Softplus) -> torch.Tensor:
    """d softplus / d x at ``pre``, with torch's threshold (the identity above it)."""
    z = pre * softplus.beta
    return torch.where(z > softplus.threshold, torch.ones_like(pre), torch.sigmoid(z))


class ShapeDecoder(nn.Module):
    """Shared decoder: (latent grid, canonical points) -> (sdf, rgb)."""

    def __init__(self, spec: LatentSpec = LatentSpec(), hidden: int = 64, n_layers: int = 3,
                 n_freqs: int = 3, canonical_frame: str = "per-axis") -> None:
        super().__init__()
        if spec.size > 4096:
            raise InputError(f"latent of {spec.size} values is larger than the 4096 allowed")
        check_frame(canonical_frame)
        self.spec = spec
        self.canonical_frame = canonical_frame
        """The frame of the training shapes (``gom_graph.data.procedural.CANONICAL_FRAMES``):
        ``per-axis`` (each shape fills [-1, 1]^3) or ``proportional`` (the longest axis does)."""
        self.hidden = hidden
        self.n_layers = n_layers
        self.n_freqs = n_freqs
        d_in = spec.channels + 3 * (1 + 2 * n_freqs)
        layers: list[nn.Module] = []
        for i in range(n_layers):
            layers += [nn.Linear(d_in if i == 0 else hidden, hidden), nn.Softplus(beta=20)]
        self.trunk = nn.Sequential(*layers)
        self.sdf_head = nn.Linear(hidden, 1)
        self.rgb_head = nn.Linear(hidden, 3)

    def forward(self, latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``latent`` (C, R, R, R), ``points`` (..., 3) canonical -> sdf (...), rgb (..., 3).

        A batch of latents ``(B, C, R, R, R)`` takes points ``(B, ..., 3)``. Outside the grid the sdf grows with the distance to the grid, so rays that miss the
        object still see a smooth field.
        """
        h, outside_dist = self._features(latent, points)
        # Both heads as one (64 -> 4) product: the same values as two products, at a third of
        # the cost of their backward (products with 1 and 3 output columns are slow).
        out = torch.nn.functional.linear(h, torch.cat([self.sdf_head.weight, self.rgb_head.weight]),
                                         torch.cat([self.sdf_head.bias, self.rgb_head.bias]))
        return out[..., 0] + outside_dist, torch.sigmoid(out[..., 1:])

    def sdf(self, latent: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """The sdf of ``forward`` alone (no colour head), for searches along rays."""
        h, outside_dist = self._features(latent, points)
        return self.sdf_head(h)[..., 0] + outside_dist

    def point_jacobian(self, latent: torch.Tensor, points: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``forward`` with its derivative w.r.t. the points, in closed form: sdf (...),
        rgb (..., 3), d sdf / d p (..., 3) and d rgb / d p (..., 3, 3) (channel, coordinate).

        The values are those of ``forward`` under forward-mode AD (the gathers), to the bit.
        Three point tangents through the network cost less than forward-mode AD through it
        with the six ray tangents of a rendering factor (``factors.linearised``).
        """
        b = self.spec.bound
        inside = points.clamp(-b, b)
        held = ((points >= -b) & (points <= b)).to(points.dtype)  # d inside / d points
        off = points - inside
        norm = torch.sqrt((off ** 2).sum(-1) + 1e-12)
        outside_dist = norm - 1e-6
        feat, feat_t = trilinear_with_gradient(latent, inside, b)
        x = torch.cat([feat, positional_encoding(inside, self.n_freqs)], -1)
        x_t = torch.cat([feat_t, positional_encoding_gradient(inside, self.n_freqs)], -1)
        h, h_t = x, x_t * held.movedim(-1, 0)[..., None]
        for layer in self.trunk:
            if isinstance(layer, nn.Linear):
                pre = layer(h)
                h_t = torch.matmul(h_t, layer.weight.T)
            elif isinstance(layer, nn.Softplus):
                h_t = h_t * softplus_slope(pre, layer)
                h = layer(pre)
            else:
                raise TypeError(f"point_jacobian does not know the layer {layer}")
        weight = torch.cat([self.sdf_head.weight, self.rgb_head.weight])
        out = torch.nn.functional.linear(h, weight, torch.cat([self.sdf_head.bias, self.rgb_head.bias]))
        out_t = torch.matmul(h_t, weight.T)
        rgb = torch.sigmoid(out[..., 1:])
        # d outside_dist / d p = off / norm: off is zero wherever the clamp lets the point through
        sdf_t = out_t[..., 0] + (off / norm[..., None]).movedim(-1, 0)
        rgb_t = out_t[..., 1:] * (rgb * (1 - rgb))
        return (out[..., 0] + outside_dist, rgb, sdf_t.movedim(0, -1),
                rgb_t.movedim(0, -1))

    def _features(self, latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Trunk features at the clamped points and the distance of the points to the grid."""
        b = self.spec.bound
        inside = points.clamp(-b, b)
        outside_dist = torch.sqrt(((points - inside) ** 2).sum(-1) + 1e-12) - 1e-6
        feat = trilinear(latent, inside, b)
        return self.trunk(torch.cat([feat, positional_encoding(inside, self.n_freqs)], -1)), outside_dist

    def hyper_parameters(self) -> dict:
        """Plain-dict description from which ``from_hyper_parameters`` rebuilds the network."""
        return {"spec": asdict(self.spec), "hidden": self.hidden, "n_layers": self.n_layers,
                "n_freqs": self.n_freqs, "canonical_frame": self.canonical_frame}

    @staticmethod
    def from_hyper_parameters(hp: dict) -> "ShapeDecoder":
        return ShapeDecoder(LatentSpec(**hp["spec"]), hidden=int(hp["hidden"]),
                            n_layers=int(hp["n_layers"]), n_freqs=int(hp["n_freqs"]),
                           canonical_frame=str(hp.get("canonical_frame", "per-axis")))


def save_decoder(decoder: ShapeDecoder, path: Path, extra: dict | None = None) -> None:
    """Write the decoder (weights + hyper-parameters) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to(torch.float32).clone() for k, v in decoder.state_dict().items()}
    blob = {"state_dict": state, "hyper_parameters": decoder.hyper_parameters(),
            "extra": dict(extra or {})}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)


def load_decoder(path: Path = DEFAULT_WEIGHTS) -> ShapeDecoder:
    """Load a decoder written by ``save_decoder``; the module is in eval mode, weights frozen."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"decoder weights {path} not found (train them with "
                         f"`python -m gom_graph.shape.training`)")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    try:
        decoder = ShapeDecoder.from_hyper_parameters(blob["hyper_parameters"])
        decoder.load_state_dict(blob["state_dict"])
    except (KeyError, TypeError, RuntimeError) as err:
        raise InputError(f"decoder weights {path} are not a saved ShapeDecoder: {err}") from None
    decoder.eval()
    for p in decoder.parameters():
        p.requires_grad_(False)
    return decoder

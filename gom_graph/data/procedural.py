"""Procedural furniture: parametric families of box/cylinder assemblies with exact SDFs.

Each category is a small parametric model (a chair has legs, a seat, a back of varying height,
optional arms, ...). A shape is built in metres in the object frame (x forward = the object's
front, y left, z up, floor at z = 0) and then normalised per axis so that the union of its parts
has the axis-aligned bounding box [-1, 1]^3 exactly; the metric half-extents are kept in
``half_extents_m`` (the ``scale`` of a 9-DoF pose). Cylinders stand along z; under anisotropic
normalisation their radius is divided by the geometric mean of the x and y half-extents so that
they stay circular in the canonical frame (and exact SDFs stay available); scaled back to metres
by ``half_extents_m`` such a cylinder is slightly elliptic, and the ground-truth world meshes of
the synthetic scenes are built exactly that way.

Parts thinner than ``MIN_HALF_SIZE`` canonical units (half-size) are thickened, so that a coarse
latent grid (8^3 over [-1.25, 1.25]^3) can still represent them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import trimesh

from gom_graph.errors import InputError
from gom_graph.shape.frames import CANONICAL_FRAMES as _FRAMES
from gom_graph.shape.frames import check_frame

CATEGORIES: tuple[str, ...] = ("chair", "table", "sofa", "cabinet", "bookshelf", "bed", "bathtub")

MIN_HALF_SIZE = 0.031
"""Smallest half-size of a part along any axis, canonical units (full thickness ~0.06)."""

CANONICAL_FRAMES = _FRAMES
"""Canonical frames a shape can be built in (``gom_graph.shape.frames``): ``per-axis`` (the
union's AABB is [-1, 1]^3, the proportions live in the pose's scale) or ``proportional`` (the
per-axis frame scaled by ``half_extents_m / max(half_extents_m)``: the longest axis spans
[-1, 1], the others keep the object's proportions, and the pose's scale is
``max(half_extents_m)`` on every axis)."""

TEST_SEED_OFFSET = 1_000_000
"""Test seeds start here; train seeds are 0 .. TEST_SEED_OFFSET - 1."""

PART_KINDS = ("box", "cylinder")
_SDF_CHUNK = 16384
_NORMAL_STEP = 1e-6
"""Step along a sample's normal used to test whether the space outside it is free."""
_CYLINDER_SECTIONS = 32


# ----------------------------------------------------------------------------- parts
@dataclass
class Part:
    """One solid primitive. A cylinder stands along z with ``half_size = (r, r, half_height)``."""

    name: str
    kind: str
    centre: np.ndarray
    half_size: np.ndarray
    colour: np.ndarray
    """RGB floats in [0, 1]."""

    def __post_init__(self) -> None:
        if self.kind not in PART_KINDS:
            raise InputError(f"part '{self.name}': kind must be one of {PART_KINDS}, got {self.kind!r}")
        self.centre = np.asarray(self.centre, dtype=np.float64).reshape(3)
        self.half_size = np.asarray(self.half_size, dtype=np.float64).reshape(3)
        self.colour = np.clip(np.asarray(self.colour, dtype=np.float64).reshape(3), 0.0, 1.0)
        if np.any(self.half_size <= 0):
            raise InputError(f"part '{self.name}': half sizes must be positive, got {self.half_size}")

    @property
    def lo(self) -> np.ndarray:
        return self.centre - self.half_size

    @property
    def hi(self) -> np.ndarray:
        return self.centre + self.half_size

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance of (N, 3) points to this primitive."""
        return _SDF_BY_KIND[self.kind](points - self.centre, self.half_size)

    def mesh(self) -> trimesh.Trimesh:
        if self.kind == "box":
            mesh = trimesh.creation.box(extents=2.0 * self.half_size)
        else:
            mesh = trimesh.creation.cylinder(radius=self.half_size[0], height=2.0 * self.half_size[2],
                                             sections=_CYLINDER_SECTIONS)
        mesh.apply_translation(self.centre)
        rgba = np.append(np.round(self.colour * 255), 255).astype(np.uint8)
        mesh.visual.vertex_colors = np.tile(rgba, (len(mesh.vertices), 1))
        return mesh

    def surface_area(self) -> float:
        return _AREA_BY_KIND[self.kind](self.half_size)

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points uniformly distributed on the primitive's surface, and their outward normals."""
        points, normals = _SAMPLER_BY_KIND[self.kind](self.half_size, n, rng)
        return points + self.centre, normals


def _box_sdf(p: np.ndarray, h: np.ndarray) -> np.ndarray:
    q = np.abs(p)
    q -= h
    inside = np.minimum(q.max(axis=-1), 0.0)
    np.maximum(q, 0.0, out=q)
    return np.sqrt(np.einsum("...k,...k->...", q, q)) + inside


def _cylinder_sdf(p: np.ndarray, h: np.ndarray) -> np.ndarray:
    radial = np.hypot(p[..., 0], p[..., 1]) - h[..., 0]
    axial = np.abs(p[..., 2]) - h[..., 2]
    inside = np.minimum(np.maximum(radial, axial), 0.0)
    return np.hypot(np.maximum(radial, 0.0), np.maximum(axial, 0.0)) + inside


def _box_area(h: np.ndarray) -> float:
    return float(8.0 * (h[0] * h[1] + h[1] * h[2] + h[0] * h[2]))


def _cylinder_area(h: np.ndarray) -> float:
    return float(2.0 * np.pi * h[0] * h[0] + 4.0 * np.pi * h[0] * h[2])


def _sample_box(h: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    # Face pairs normal to x, y, z have areas proportional to h_y h_z, h_x h_z, h_x h_y.
    areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
    axis = rng.choice(3, size=n, p=areas / areas.sum())
    points = rng.uniform(-1.0, 1.0, size=(n, 3))
    sign = rng.choice([-1.0, 1.0], size=n)
    points[np.arange(n), axis] = sign
    normals = np.zeros((n, 3))
    normals[np.arange(n), axis] = sign
    return points * h, normals


def _sample_cylinder(h: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    r, hh = h[0], h[2]
    cap_area, side_area = np.pi * r * r, 4.0 * np.pi * r * hh
    on_side = rng.uniform(size=n) < side_area / (side_area + 2.0 * cap_area)
    angle = rng.uniform(0.0, 2.0 * np.pi, size=n)
    radius = np.where(on_side, r, r * np.sqrt(rng.uniform(size=n)))
    z = np.where(on_side, rng.uniform(-hh, hh, size=n), rng.choice([-hh, hh], size=n))
    points = np.stack([radius * np.cos(angle), radius * np.sin(angle), z], axis=1)
    normals = np.where(on_side[:, None],
                       np.stack([np.cos(angle), np.sin(angle), np.zeros(n)], axis=1),
                       np.stack([np.zeros(n), np.zeros(n), np.sign(z)], axis=1))
    return points, normals


_SDF_BY_KIND: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "box": _box_sdf, "cylinder": _cylinder_sdf}
_AREA_BY_KIND: dict[str, Callable[[np.ndarray], float]] = {"box": _box_area, "cylinder": _cylinder_area}
_SAMPLER_BY_KIND = {"box": _sample_box, "cylinder": _sample_cylinder}


# ----------------------------------------------------------------------------- shapes
@dataclass
class ProceduralShape:
    """A union of parts in the canonical frame (AABB exactly [-1, 1]^3)."""

    category: str
    seed: int
    parts: list[Part]
    half_extents_m: np.ndarray
    """(3,) metric half-extents of this instance: the 9-DoF pose's ``scale``."""

    def __post_init__(self) -> None:
        self.half_extents_m = np.asarray(self.half_extents_m, dtype=np.float64).reshape(3)
        if not self.parts:
            raise InputError(f"{self.category} {self.seed}: a shape needs at least one part")
        self._index = {kind: np.array([i for i, p in enumerate(self.parts) if p.kind == kind], int)
                       for kind in PART_KINDS}
        self._arrays = {kind: (np.array([self.parts[i].centre for i in idx]).reshape(-1, 3),
                               np.array([self.parts[i].half_size for i in idx]).reshape(-1, 3))
                        for kind, idx in self._index.items()}

    # -- queries ------------------------------------------------------------------------
    def part_sdf(self, points: np.ndarray) -> np.ndarray:
        """(N, P) signed distance of each point to each part, in canonical units."""
        points = _as_points(points)
        out = np.empty((len(points), len(self.parts)))
        for start in range(0, len(points), _SDF_CHUNK):
            chunk = points[start:start + _SDF_CHUNK]
            for kind, idx in self._index.items():
                if len(idx) == 0:
                    continue
                centres, halves = self._arrays[kind]
                out[start:start + len(chunk), idx] = _SDF_BY_KIND[kind](
                    chunk[:, None, :] - centres[None], halves[None])
        return out

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) signed distance to the union (negative inside), canonical units."""
        return self.part_sdf(points).min(axis=1)

    def colour(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3) colour of the part nearest to (or most deeply containing) each point."""
        colours = np.array([p.colour for p in self.parts])
        return colours[self.part_sdf(points).argmin(axis=1)]

    def mesh(self) -> trimesh.Trimesh:
        """Concatenation of the part meshes (with vertex colours), canonical frame."""
        return trimesh.util.concatenate([p.mesh() for p in self.parts])

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points uniformly distributed on the exterior surface of the union.

        A point drawn on one part's surface is kept when it is not inside another part and the
        space just outside it (along the part's normal) is free, so faces buried against another
        part are never sampled. Where two parts share an exterior face, only the first part's
        samples are kept, so the density stays uniform.
        """
        if n < 0:
            raise InputError(f"cannot sample {n} points")
        areas = np.array([p.surface_area() for p in self.parts])
        kept: list[np.ndarray] = []
        total = 0
        for _ in range(100):
            if total >= n:
                break
            counts = rng.multinomial(max(2 * (n - total), 256), areas / areas.sum())
            for i, (part, count) in enumerate(zip(self.parts, counts)):
                if count > 0:
                    exterior = self._exterior_samples(i, *part.sample_surface(int(count), rng))
                    kept.append(exterior)
                    total += len(exterior)
        if total < n:
            raise InputError(f"{self.category} {self.seed}: could not sample {n} surface points")
        points = np.concatenate(kept)
        return points[rng.permutation(len(points))[:n]]

    def _exterior_samples(self, i: int, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        tol = 1e-9
        others = np.delete(self.part_sdf(points), i, axis=1)
        outside = np.delete(self.part_sdf(points + _NORMAL_STEP * normals), i, axis=1)
        earlier = np.abs(others[:, :i]) <= tol  # columns of parts 0 .. i-1
        keep = (others.min(axis=1, initial=np.inf) > -tol) & (outside.min(axis=1, initial=np.inf) > 0)
        keep &= ~earlier.any(axis=1)
        return points[keep]

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        return _union_aabb(self.parts)


def _as_points(points: np.ndarray) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"expected (N, 3) points, got shape {points.shape}")
    return points


def _union_aabb(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    lo = np.min([p.lo for p in parts], axis=0)
    hi = np.max([p.hi for p in parts], axis=0)
    return lo, hi


# ----------------------------------------------------------------------------- normalisation
def _rescale(parts: list[Part], offset: np.ndarray, scale: np.ndarray) -> list[Part]:
    """Map ``p -> (p - offset) * scale`` per axis; cylinder radii use the x/y geometric mean."""
    radial = float(np.sqrt(scale[0] * scale[1]))
    out = []
    for p in parts:
        half = p.half_size * scale
        if p.kind == "cylinder":
            half = np.array([p.half_size[0] * radial, p.half_size[0] * radial, half[2]])
        out.append(Part(p.name, p.kind, (p.centre - offset) * scale, half, p.colour))
    return out


def _fit_unit_cube(parts: list[Part]) -> list[Part]:
    lo, hi = _union_aabb(parts)
    return _rescale(parts, (lo + hi) / 2.0, 2.0 / (hi - lo))


def _thicken(parts: list[Part]) -> list[Part]:
    out = []
    for p in parts:
        half = np.maximum(p.half_size, MIN_HALF_SIZE)
        if p.kind == "cylinder":
            half[1] = half[0]
        out.append(Part(p.name, p.kind, p.centre, half, p.colour))
    return out


def normalise_parts(parts_m: list[Part]) -> tuple[list[Part], np.ndarray]:
    """Canonical parts (union AABB == [-1, 1]^3) and the metric half-extents of ``parts_m``.

    Alternates thickening thin parts and refitting the cube until both hold; cylinders that
    touch the box sides make the fit a fixed-point iteration, which converges in a few rounds.
    """
    lo, hi = _union_aabb(parts_m)
    half_extents = (hi - lo) / 2.0
    parts = _fit_unit_cube(parts_m)
    for _ in range(50):
        parts = _fit_unit_cube(_thicken(parts))
        lo, hi = _union_aabb(parts)
        fits = max(np.abs(lo + 1).max(), np.abs(hi - 1).max()) < 1e-12
        if fits and min(float(p.half_size.min()) for p in parts) > 0.97 * MIN_HALF_SIZE:
            return parts, half_extents
    raise RuntimeError(f"normalising {len(parts)} parts did not converge (AABB {lo} .. {hi})")


# ----------------------------------------------------------------------------- building
class _Builder:
    """Collects metric parts from corner coordinates (``lo``/``hi``) for readable designs."""

    def __init__(self) -> None:
        self.parts: list[Part] = []

    def box(self, name: str, lo: tuple[float, float, float], hi: tuple[float, float, float],
            colour: np.ndarray) -> None:
        lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
        lo_a, hi_a = np.minimum(lo_a, hi_a), np.maximum(lo_a, hi_a)
        self.parts.append(Part(name, "box", (lo_a + hi_a) / 2.0, np.maximum((hi_a - lo_a) / 2.0, 1e-4),
                               colour))

    def cylinder(self, name: str, x: float, y: float, z_lo: float, z_hi: float, radius: float,
                 colour: np.ndarray) -> None:
        half_height = max(abs(z_hi - z_lo) / 2.0, 1e-4)
        self.parts.append(Part(name, "cylinder", (x, y, (z_lo + z_hi) / 2.0),
                               (radius, radius, half_height), colour))

    def leg(self, name: str, round_: bool, x: float, y: float, z_lo: float, z_hi: float,
            half: float, colour: np.ndarray) -> None:
        if round_:
            self.cylinder(name, x, y, z_lo, z_hi, half, colour)
        else:
            self.box(name, (x - half, y - half, z_lo), (x + half, y + half, z_hi), colour)


_PALETTES: dict[str, list[tuple[float, float, float]]] = {
    "wood": [(0.55, 0.38, 0.22), (0.72, 0.55, 0.36), (0.36, 0.24, 0.15), (0.82, 0.7, 0.52)],
    "paint": [(0.92, 0.92, 0.9), (0.15, 0.15, 0.17), (0.55, 0.6, 0.62), (0.3, 0.42, 0.55),
              (0.62, 0.2, 0.18)],
    "fabric": [(0.45, 0.47, 0.5), (0.22, 0.3, 0.45), (0.6, 0.52, 0.42), (0.35, 0.45, 0.3),
               (0.55, 0.25, 0.22), (0.75, 0.72, 0.66)],
    "metal": [(0.7, 0.7, 0.72), (0.25, 0.25, 0.27), (0.78, 0.65, 0.35)],
    "ceramic": [(0.95, 0.95, 0.94), (0.9, 0.9, 0.86), (0.85, 0.88, 0.9)],
    "linen": [(0.95, 0.95, 0.93), (0.85, 0.88, 0.92), (0.9, 0.85, 0.78)],
    "books": [(0.7, 0.15, 0.12), (0.15, 0.3, 0.6), (0.2, 0.5, 0.3), (0.85, 0.75, 0.3),
              (0.9, 0.9, 0.85), (0.3, 0.2, 0.35), (0.85, 0.45, 0.2)],
}


def _colour(rng: np.random.Generator, palette: str, jitter: float = 0.05) -> np.ndarray:
    choices = _PALETTES[palette]
    base = np.array(choices[rng.integers(len(choices))])
    return np.clip(base + rng.uniform(-jitter, jitter, size=3), 0.0, 1.0)


def _shade(colour: np.ndarray, factor: float) -> np.ndarray:
    return np.clip(colour * factor, 0.0, 1.0)


# -- chair ----------------------------------------------------------------------------
def _chair(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    W, D = rng.uniform(0.42, 0.6), rng.uniform(0.42, 0.56)
    seat_h, seat_t = rng.uniform(0.4, 0.5), rng.uniform(0.03, 0.07)
    back_h, back_t = rng.uniform(0.22, 0.62), rng.uniform(0.03, 0.06)
    frame = _colour(rng, rng.choice(["wood", "paint", "metal"]))
    seat_colour = _colour(rng, "fabric") if rng.uniform() < 0.5 else _shade(frame, 1.1)
    x0, x1, y0, y1 = -D / 2, D / 2, -W / 2, W / 2
    b.box("seat", (x0, y0, seat_h - seat_t), (x1, y1, seat_h), seat_colour)
    _chair_legs(b, rng, D, W, seat_h - seat_t, frame)
    top = seat_h + back_h
    style = rng.choice(["panel", "rails", "slats"])
    if style == "panel":
        b.box("back", (x0, y0, seat_h), (x0 + back_t, y1, top), seat_colour)
    else:
        post = rng.uniform(0.02, 0.035)
        b.box("back_post_left", (x0, y1 - 2 * post, seat_h), (x0 + back_t, y1, top), frame)
        b.box("back_post_right", (x0, y0, seat_h), (x0 + back_t, y0 + 2 * post, top), frame)
        rail = rng.uniform(0.05, 0.12)
        b.box("back_top_rail", (x0, y0, top - rail), (x0 + back_t, y1, top), frame)
        if style == "slats":
            n = int(rng.integers(2, 5))
            for i, y in enumerate(np.linspace(y0 + 2 * post, y1 - 2 * post, n + 2)[1:-1]):
                b.box(f"back_slat_{i}", (x0, y - 0.015, seat_h), (x0 + back_t * 0.8, y + 0.015, top), frame)
        else:
            b.box("back_mid_rail", (x0, y0, seat_h + back_h * 0.4),
                  (x0 + back_t, y1, seat_h + back_h * 0.4 + rail * 0.7), frame)
    if rng.uniform() < 0.35:
        arm_h, arm_w = rng.uniform(0.18, 0.26), rng.uniform(0.04, 0.07)
        for side, (ya, yb) in (("left", (y1 - arm_w, y1)), ("right", (y0, y0 + arm_w))):
            b.box(f"arm_{side}", (x0, ya, seat_h + arm_h - 0.04), (x1 - 0.02, yb, seat_h + arm_h), frame)
            b.box(f"arm_post_{side}", (x1 - 0.07, ya + 0.005, seat_h), (x1 - 0.03, yb - 0.005,
                                                                         seat_h + arm_h), frame)
    return b.parts


def _chair_legs(b: _Builder, rng: np.random.Generator, D: float, W: float, z_top: float,
                colour: np.ndarray) -> None:
    style = rng.choice(["box4", "round4", "pedestal"], p=[0.4, 0.4, 0.2])
    if style == "pedestal":
        b.cylinder("column", 0.0, 0.0, 0.04, z_top, rng.uniform(0.025, 0.04), colour)
        reach = 0.45 * min(D, W)
        if rng.uniform() < 0.5:
            b.cylinder("base", 0.0, 0.0, 0.0, 0.04, reach, colour)
        else:
            b.box("base_x", (-reach, -0.025, 0.0), (reach, 0.025, 0.04), colour)
            b.box("base_y", (-0.025, -reach, 0.0), (0.025, reach, 0.04), colour)
        return
    half = rng.uniform(0.015, 0.03)
    inset = rng.uniform(0.015, 0.04)
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        x = sx * (D / 2 - inset - half)
        y = sy * (W / 2 - inset - half)
        b.leg(f"leg_{i}", style == "round4", x, y, 0.0, z_top, half, colour)
    if rng.uniform() < 0.4:
        z = rng.uniform(0.1, 0.2)
        for side, sy in (("left", 1), ("right", -1)):
            y = sy * (W / 2 - inset - half)
            b.box(f"stretcher_{side}", (-D / 2 + inset, y - 0.012, z), (D / 2 - inset, y + 0.012, z + 0.025),
                  colour)


# -- table ----------------------------------------------------------------------------
def _table(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    round_top = rng.uniform() < 0.35
    if round_top:
        W = D = rng.uniform(0.7, 1.2)
    else:
        W = rng.uniform(0.8, 1.8)
        D = rng.uniform(0.6, min(1.0, W))
    H, top_t = rng.uniform(0.68, 0.78), rng.uniform(0.025, 0.05)
    top_colour = _colour(rng, rng.choice(["wood", "paint"]))
    leg_colour = top_colour if rng.uniform() < 0.6 else _colour(rng, "metal")
    if round_top:
        b.cylinder("top", 0.0, 0.0, H - top_t, H, W / 2, top_colour)
    else:
        b.box("top", (-D / 2, -W / 2, H - top_t), (D / 2, W / 2, H), top_colour)
    under = H - top_t
    if rng.uniform() < 0.35:
        _table_pedestal(b, rng, D, W, under, leg_colour, round_top)
        return b.parts
    half = rng.uniform(0.02, 0.04)
    if round_top:
        ax = ay = 0.42 * W / 2
    else:
        inset = rng.uniform(0.03, 0.1)
        ax, ay = D / 2 - inset - half, W / 2 - inset - half
    round_legs = rng.uniform() < 0.5
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        b.leg(f"leg_{i}", round_legs, sx * ax, sy * ay, 0.0, under, half, leg_colour)
    if rng.uniform() < 0.5:
        apron = rng.uniform(0.06, 0.1)
        z0 = under - apron
        b.box("apron_front", (ax - 0.01, -ay, z0), (ax + 0.01, ay, under), top_colour)
        b.box("apron_back", (-ax - 0.01, -ay, z0), (-ax + 0.01, ay, under), top_colour)
        b.box("apron_left", (-ax, ay - 0.01, z0), (ax, ay + 0.01, under), top_colour)
        b.box("apron_right", (-ax, -ay - 0.01, z0), (ax, -ay + 0.01, under), top_colour)
    if not round_top and rng.uniform() < 0.3:
        z = rng.uniform(0.12, 0.25)
        b.box("lower_shelf", (-ax, -ay, z), (ax, ay, z + 0.025), top_colour)
    return b.parts


def _table_pedestal(b: _Builder, rng: np.random.Generator, D: float, W: float, under: float,
                    colour: np.ndarray, round_top: bool) -> None:
    if not round_top and W > 1.3:
        # Trestle: two columns near the ends, each on a foot running front to back.
        for side, sy in (("left", 1), ("right", -1)):
            y = sy * (W / 2 - rng.uniform(0.15, 0.3))
            b.box(f"trestle_{side}", (-0.04, y - 0.04, 0.04), (0.04, y + 0.04, under), colour)
            b.box(f"foot_{side}", (-0.4 * D, y - 0.04, 0.0), (0.4 * D, y + 0.04, 0.045), colour)
        b.box("stretcher", (-0.02, -W / 2 + 0.3, under * 0.4), (0.02, W / 2 - 0.3, under * 0.4 + 0.06),
              colour)
        return
    b.cylinder("column", 0.0, 0.0, 0.04, under, rng.uniform(0.04, 0.08), colour)
    reach = rng.uniform(0.3, 0.42) * min(D, W)
    if rng.uniform() < 0.5:
        b.cylinder("base", 0.0, 0.0, 0.0, rng.uniform(0.03, 0.05), reach, colour)
    else:
        b.box("foot_x", (-reach, -0.03, 0.0), (reach, 0.03, 0.045), colour)
        b.box("foot_y", (-0.03, -reach, 0.0), (0.03, reach, 0.045), colour)


# -- sofa -----------------------------------------------------------------------------
def _sofa(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    W, D, H = rng.uniform(1.4, 2.4), rng.uniform(0.8, 1.0), rng.uniform(0.75, 0.95)
    fabric = _colour(rng, "fabric")
    cushion = _shade(fabric, rng.uniform(0.9, 1.15))
    leg_h = rng.uniform(0.04, 0.12) if rng.uniform() < 0.6 else 0.0
    base_h, back_t, cush_t = rng.uniform(0.2, 0.3), rng.uniform(0.15, 0.25), rng.uniform(0.1, 0.16)
    x0, x1 = -D / 2, D / 2
    if leg_h > 0:
        leg_colour = _colour(rng, rng.choice(["wood", "metal"]))
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            b.cylinder(f"leg_{i}", sx * (D / 2 - 0.07), sy * (W / 2 - 0.07), 0.0, leg_h + 0.01, 0.025,
                       leg_colour)
    b.box("base", (x0, -W / 2, leg_h), (x1, W / 2, leg_h + base_h), fabric)
    b.box("back", (x0, -W / 2, leg_h), (x0 + back_t, W / 2, H), fabric)
    inner = W / 2
    if rng.uniform() < 0.85:
        arm_w, arm_top = rng.uniform(0.1, 0.25), leg_h + base_h + rng.uniform(0.25, 0.4)
        for side, sy in (("left", 1), ("right", -1)):
            b.box(f"arm_{side}", (x0, sy * W / 2, leg_h), (x1, sy * (W / 2 - arm_w), arm_top), fabric)
        inner = W / 2 - arm_w
    seat_z = leg_h + base_h
    n = int(rng.integers(1, 4)) if W > 1.6 else int(rng.integers(1, 3))
    edges = np.linspace(-inner, inner, n + 1)
    gap = 0.008
    for i in range(n):
        b.box(f"seat_cushion_{i}", (x0 + back_t, edges[i] + gap, seat_z),
              (x1 - 0.01, edges[i + 1] - gap, seat_z + cush_t), cushion)
    if rng.uniform() < 0.6:
        top = min(H - 0.02, seat_z + cush_t + rng.uniform(0.3, 0.45))
        depth = rng.uniform(0.12, 0.2)
        for i in range(n):
            b.box(f"back_cushion_{i}", (x0 + back_t, edges[i] + gap, seat_z + cush_t),
                  (x0 + back_t + depth, edges[i + 1] - gap, top), cushion)
    return b.parts


# -- cabinet --------------------------------------------------------------------------
def _cabinet(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    W, D, H = rng.uniform(0.4, 1.2), rng.uniform(0.35, 0.6), rng.uniform(0.5, 1.9)
    body = _colour(rng, rng.choice(["wood", "paint"]))
    front = body if rng.uniform() < 0.6 else _colour(rng, rng.choice(["wood", "paint"]))
    handle_colour = _colour(rng, "metal")
    base = _cabinet_base(b, rng, D, W, body)
    has_top = rng.uniform() < 0.4
    top_t = 0.03 if has_top else 0.0
    door_t = rng.uniform(0.018, 0.025)
    b.box("body", (-D / 2, -W / 2, base), (D / 2, W / 2, H - top_t), body)
    if has_top:
        b.box("top", (-D / 2, -W / 2 - 0.01, H - top_t), (D / 2 + door_t + 0.005, W / 2 + 0.01, H), body)
    layout = rng.choice(["doors", "drawers", "mixed"])
    z0, z1 = base + 0.01, H - top_t - 0.01
    x_front = D / 2
    if layout == "drawers":
        _drawers(b, rng, x_front, door_t, W, z0, z1, int(rng.integers(2, 6)), front, handle_colour)
    elif layout == "doors":
        _doors(b, rng, x_front, door_t, W, z0, z1, front, handle_colour)
    else:
        split = z1 - rng.uniform(0.15, 0.25) * (1 if H < 1.0 else 2)
        _drawers(b, rng, x_front, door_t, W, split + 0.005, z1, 1 if H < 1.0 else 2, front, handle_colour)
        _doors(b, rng, x_front, door_t, W, z0, split - 0.005, front, handle_colour)
    return b.parts


def _cabinet_base(b: _Builder, rng: np.random.Generator, D: float, W: float,
                  colour: np.ndarray) -> float:
    """Adds a plinth or legs (or nothing); returns the height of the body's bottom."""
    style = rng.choice(["plinth", "legs", "none"], p=[0.5, 0.3, 0.2])
    if style == "none":
        return 0.0
    height = rng.uniform(0.05, 0.12)
    if style == "plinth":
        inset = rng.uniform(0.02, 0.06)
        b.box("plinth", (-D / 2 + inset * 0.5, -W / 2 + inset, 0.0), (D / 2 - inset, W / 2 - inset, height),
              _shade(colour, 0.7))
        return height
    round_legs = rng.uniform() < 0.5
    for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        b.leg(f"leg_{i}", round_legs, sx * (D / 2 - 0.05), sy * (W / 2 - 0.05), 0.0, height + 0.01,
              0.02, _colour(rng, "metal"))
    return height


def _doors(b: _Builder, rng: np.random.Generator, x_front: float, door_t: float, W: float,
           z0: float, z1: float, colour: np.ndarray, handle_colour: np.ndarray) -> None:
    n = 1 if W < 0.6 else 2
    edges = np.linspace(-W / 2 + 0.01, W / 2 - 0.01, n + 1)
    knob = rng.uniform() < 0.4
    for i in range(n):
        ya, yb = edges[i] + 0.003, edges[i + 1] - 0.003
        b.box(f"door_{i}", (x_front, ya, z0), (x_front + door_t, yb, z1), colour)
        # The handle sits near the edge where the door opens (the middle for double doors).
        y_handle = (yb - 0.05) if (n == 1 or i == 0) else (ya + 0.05)
        z_mid = z0 + min(0.55 * (z1 - z0), 1.0 - z0) if z1 - z0 > 0.9 else (z0 + z1) / 2
        if knob:
            b.cylinder(f"door_{i}_knob", x_front + door_t + 0.02, y_handle, z_mid - 0.03, z_mid + 0.03,
                       0.015, handle_colour)
        else:
            b.box(f"door_{i}_handle", (x_front + door_t, y_handle - 0.01, z_mid - 0.08),
                  (x_front + door_t + 0.025, y_handle + 0.01, z_mid + 0.08), handle_colour)


def _drawers(b: _Builder, rng: np.random.Generator, x_front: float, door_t: float, W: float,
             z0: float, z1: float, n: int, colour: np.ndarray, handle_colour: np.ndarray) -> None:
    edges = np.linspace(z0, z1, n + 1)
    handle_w = rng.uniform(0.08, min(0.25, 0.6 * W)) / 2
    for i in range(n):
        za, zb = edges[i] + 0.003, edges[i + 1] - 0.003
        b.box(f"drawer_{i}", (x_front, -W / 2 + 0.01, za), (x_front + door_t, W / 2 - 0.01, zb), colour)
        z_mid = (za + zb) / 2
        b.box(f"drawer_{i}_handle", (x_front + door_t, -handle_w, z_mid - 0.012),
              (x_front + door_t + 0.025, handle_w, z_mid + 0.012), handle_colour)


# -- bookshelf ------------------------------------------------------------------------
def _bookshelf(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    W, D, H = rng.uniform(0.6, 1.2), rng.uniform(0.25, 0.4), rng.uniform(0.8, 2.0)
    wood = _colour(rng, rng.choice(["wood", "paint"]))
    side_t, board_t = rng.uniform(0.018, 0.03), rng.uniform(0.018, 0.03)
    plinth = rng.uniform(0.04, 0.08) if rng.uniform() < 0.5 else 0.0
    back_t = 0.012 if rng.uniform() < 0.7 else 0.0
    y0, y1 = -W / 2 + side_t, W / 2 - side_t
    b.box("side_left", (-D / 2, y1, 0.0), (D / 2, W / 2, H), wood)
    b.box("side_right", (-D / 2, -W / 2, 0.0), (D / 2, y0, H), wood)
    if back_t:
        b.box("back", (-D / 2, y0, 0.0), (-D / 2 + back_t, y1, H), _shade(wood, 0.85))
    if plinth:
        b.box("plinth", (-D / 2, y0, 0.0), (D / 2 - 0.02, y1, plinth), _shade(wood, 0.8))
    n_comp = int(np.clip(round((H - plinth) / rng.uniform(0.28, 0.4)), 2, 7))
    levels = np.linspace(plinth, H - board_t, n_comp + 1)
    for i, z in enumerate(levels):
        name = "bottom" if i == 0 else ("top" if i == n_comp else f"shelf_{i}")
        b.box(name, (-D / 2 + back_t, y0, z), (D / 2, y1, z + board_t), wood)
    if rng.uniform() < 0.6:
        _books(b, rng, levels, board_t, D, back_t, y0, y1)
    return b.parts


def _books(b: _Builder, rng: np.random.Generator, levels: np.ndarray, board_t: float, D: float,
           back_t: float, y0: float, y1: float, max_books: int = 40) -> None:
    count = 0
    for level in range(len(levels) - 1):
        if rng.uniform() > 0.8 or count >= max_books:
            continue
        z_floor, gap = levels[level] + board_t, levels[level + 1] - levels[level] - board_t
        y = y0 + 0.005 + rng.uniform(0, 0.3) * (y1 - y0)
        y_end = y + rng.uniform(0.3, 1.0) * (y1 - y)
        while count < max_books:
            width = rng.uniform(0.025, 0.06)
            if y + width > y_end:
                break
            if rng.uniform() < 0.12:
                y += width
                continue
            height = rng.uniform(0.6, 0.92) * gap
            depth = rng.uniform(0.6, 0.95) * (D - back_t)
            x_back = -D / 2 + back_t
            b.box(f"book_{count}", (x_back, y, z_floor), (x_back + depth, y + width, z_floor + height),
                  _colour(rng, "books", jitter=0.08))
            y += width + 0.002
            count += 1


# -- bed ------------------------------------------------------------------------------
def _bed(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    W, L = rng.uniform(0.9, 1.9), rng.uniform(1.9, 2.2)
    leg_h = rng.uniform(0.05, 0.2) if rng.uniform() < 0.75 else 0.0
    frame_t, mattress_t = rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3)
    inset = rng.uniform(0.0, 0.04)
    head_t = rng.uniform(0.04, 0.1)
    frame_colour = _colour(rng, rng.choice(["wood", "paint", "fabric"]))
    linen = _colour(rng, "linen")
    has_foot = rng.uniform() < 0.4
    foot_t = rng.uniform(0.03, 0.06) if has_foot else 0.0
    x_head, x_foot = -L / 2 + head_t, L / 2 - foot_t
    frame_top = leg_h + frame_t
    mattress_top = frame_top + mattress_t
    head_top = max(rng.uniform(0.8, 1.3), mattress_top + 0.2)
    b.box("frame", (x_head, -W / 2, leg_h), (x_foot, W / 2, frame_top), frame_colour)
    b.box("mattress", (x_head + inset, -W / 2 + inset, frame_top),
          (x_foot - inset, W / 2 - inset, mattress_top), linen)
    b.box("headboard", (-L / 2, -W / 2, 0.0), (x_head, W / 2, head_top), frame_colour)
    if has_foot:
        b.box("footboard", (x_foot, -W / 2, 0.0), (L / 2, W / 2, frame_top + rng.uniform(0.1, 0.35)),
              frame_colour)
    if leg_h > 0:
        round_legs, half = rng.uniform() < 0.5, rng.uniform(0.025, 0.04)
        for i, (x, sy) in enumerate(((x_foot - 0.06, 1), (x_foot - 0.06, -1), (x_head + 0.06, 1),
                                     (x_head + 0.06, -1))):
            b.leg(f"leg_{i}", round_legs, x, sy * (W / 2 - 0.06), 0.0, leg_h + 0.01, half, frame_colour)
    if rng.uniform() < 0.7:
        n = 1 if W < 1.2 else 2
        edges = np.linspace(-W / 2 + inset + 0.05, W / 2 - inset - 0.05, n + 1)
        depth, height = rng.uniform(0.3, 0.45), rng.uniform(0.1, 0.15)
        pillow = _shade(linen, 1.03)
        for i in range(n):
            b.box(f"pillow_{i}", (x_head + inset + 0.05, edges[i] + 0.02, mattress_top),
                  (x_head + inset + 0.05 + depth, edges[i + 1] - 0.02, mattress_top + height), pillow)
    return b.parts


# -- bathtub --------------------------------------------------------------------------
def _bathtub(rng: np.random.Generator) -> list[Part]:
    b = _Builder()
    X, Y, H = rng.uniform(0.7, 0.85), rng.uniform(1.4, 1.8), rng.uniform(0.45, 0.62)
    ceramic = _colour(rng, "ceramic", jitter=0.03)
    feet = rng.uniform() < 0.4
    foot_h = rng.uniform(0.08, 0.15) if feet else 0.0
    wall_t, bottom_t = rng.uniform(0.05, 0.1), rng.uniform(0.05, 0.08)
    rim_t, overhang = rng.uniform(0.03, 0.05), rng.uniform(0.0, 0.03)
    xo, yo = X / 2 - overhang, Y / 2 - overhang  # outer faces of the walls
    xi, yi = xo - wall_t, yo - wall_t  # inner faces of the walls
    z_rim = H - rim_t
    if feet:
        foot_colour = _colour(rng, "metal")
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            b.cylinder(f"foot_{i}", sx * (xo - 0.12), sy * (yo - 0.15), 0.0, foot_h + 0.01,
                       rng.uniform(0.03, 0.05), foot_colour)
    b.box("bottom", (-xo, -yo, foot_h), (xo, yo, foot_h + bottom_t), ceramic)
    b.box("wall_front", (xi, -yo, foot_h), (xo, yo, z_rim), ceramic)
    b.box("wall_back", (-xo, -yo, foot_h), (-xi, yo, z_rim), ceramic)
    b.box("wall_left", (-xi, yi, foot_h), (xi, yo, z_rim), ceramic)
    b.box("wall_right", (-xi, -yo, foot_h), (xi, -yi, z_rim), ceramic)
    rim = _shade(ceramic, 0.97)
    b.box("rim_front", (xi, -Y / 2, z_rim), (X / 2, Y / 2, H), rim)
    b.box("rim_back", (-X / 2, -Y / 2, z_rim), (-xi, Y / 2, H), rim)
    b.box("rim_left", (-xi, yi, z_rim), (xi, Y / 2, H), rim)
    b.box("rim_right", (-xi, -Y / 2, z_rim), (xi, -yi, H), rim)
    if rng.uniform() < 0.5:
        tap = _colour(rng, "metal")
        b.cylinder("tap", -xi + 0.05, 0.0, H, H + 0.12, 0.02, tap)
        b.box("spout", (-xi + 0.03, -0.015, H + 0.09), (-xi + 0.15, 0.015, H + 0.12), tap)
    return b.parts


_DESIGNS: dict[str, Callable[[np.random.Generator], list[Part]]] = {
    "chair": _chair, "table": _table, "sofa": _sofa, "cabinet": _cabinet,
    "bookshelf": _bookshelf, "bed": _bed, "bathtub": _bathtub,
}


# ----------------------------------------------------------------------------- public API
def make_shape(category: str, seed: int, frame: str = "per-axis") -> ProceduralShape:
    """The procedural instance ``seed`` of ``category`` in the canonical ``frame`` (one of
    ``CANONICAL_FRAMES``); deterministic in (category, seed)."""
    check_frame(frame)
    if category not in _DESIGNS:
        raise InputError(f"unknown procedural category '{category}'; known: {', '.join(CATEGORIES)}")
    if int(seed) != seed or seed < 0:
        raise InputError(f"shape seeds are non-negative integers, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([CATEGORIES.index(category), int(seed)]))
    parts, half_extents = normalise_parts(_DESIGNS[category](rng))
    shape = ProceduralShape(category, int(seed), parts, half_extents)
    return proportional_shape(shape) if frame == "proportional" else shape


def proportional_shape(shape: ProceduralShape) -> ProceduralShape:
    """``shape`` (per-axis frame) in the proportion-keeping frame: scaled per axis by
    ``half_extents_m / max(half_extents_m)``; its ``half_extents_m`` (the pose's scale) is
    ``max(half_extents_m)`` on every axis. The metric geometry is the per-axis shape's (thin
    parts keep the thickness they had there, so along short axes they may be thinner than
    ``MIN_HALF_SIZE`` in this frame); cylinders become circular again."""
    h = shape.half_extents_m
    parts = _rescale(shape.parts, np.zeros(3), h / h.max())
    return ProceduralShape(shape.category, shape.seed, parts, np.full(3, h.max()))


_SPLIT_OFFSETS = {"train": 0, "test": TEST_SEED_OFFSET}


def split_seeds(split: str, n: int) -> list[int]:
    """Shape/scene seeds of a split: train 0..n-1, test 1_000_000.. (disjoint by construction)."""
    if split not in _SPLIT_OFFSETS:
        raise InputError(f"unknown split '{split}'; known: {', '.join(_SPLIT_OFFSETS)}")
    if int(n) != n or n < 0 or n > TEST_SEED_OFFSET:
        raise InputError(f"split size must be an integer in [0, {TEST_SEED_OFFSET}], got {n!r}")
    start = _SPLIT_OFFSETS[split]
    return list(range(start, start + int(n)))

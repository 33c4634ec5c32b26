"""Procedural shape families: canonical boxes, exact SDFs, determinism, seed splits."""

import numpy as np
import pytest

from gom_graph.data.procedural import (
    CATEGORIES, MIN_HALF_SIZE, Part, ProceduralShape, make_shape, split_seeds,
)
from gom_graph.errors import InputError

N_SEEDS = 40


@pytest.mark.parametrize("category", CATEGORIES)
def test_every_seed_fills_the_unit_cube_exactly(category: str) -> None:
    part_counts = set()
    for seed in range(N_SEEDS):
        shape = make_shape(category, seed)
        lo, hi = shape.aabb()
        np.testing.assert_allclose(lo, -1.0, atol=1e-9)
        np.testing.assert_allclose(hi, 1.0, atol=1e-9)
        assert min(p.half_size.min() for p in shape.parts) >= 0.95 * MIN_HALF_SIZE
        assert np.all(shape.half_extents_m > 0.1) and np.all(shape.half_extents_m < 1.3)
        assert len({p.name for p in shape.parts}) == len(shape.parts), "part names must be unique"
        part_counts.add(len(shape.parts))
    assert len(part_counts) >= 3, f"{category} shows too little structural variety: {part_counts}"


@pytest.mark.parametrize("category", CATEGORIES)
def test_sdf_signs_and_surface_samples(category: str) -> None:
    shape = make_shape(category, 7)
    rng = np.random.default_rng(1)
    surface = shape.sample_surface(2000, rng)
    assert surface.shape == (2000, 3)
    assert np.abs(shape.sdf(surface)).max() < 1e-9
    for part in shape.parts:  # every part's centre is inside the union
        assert shape.sdf(part.centre[None])[0] < 0
    outside = np.array([[1.2, 0.0, 0.0], [0.0, -1.3, 0.0], [0.0, 0.0, 1.1], [1.1, 1.1, 1.1]])
    assert np.all(shape.sdf(outside) > 0)
    # Exterior samples: no sample lies strictly inside any part.
    assert np.all(shape.part_sdf(surface).min(axis=1) > -1e-9)
    colours = shape.colour(surface)
    assert colours.shape == (2000, 3) and colours.min() >= 0 and colours.max() <= 1


def test_sdf_matches_a_single_box_exactly() -> None:
    part = Part("b", "box", np.zeros(3), np.ones(3), np.ones(3) * 0.5)
    shape = ProceduralShape("chair", 0, [part], np.array([0.2, 0.2, 0.4]))
    points = np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.2, 0.1], [2.0, 2.0, 1.0]])
    np.testing.assert_allclose(shape.sdf(points), [1.0, -1.0, -0.5, np.sqrt(2.0)])


def test_sdf_matches_a_single_cylinder_exactly() -> None:
    part = Part("c", "cylinder", np.zeros(3), np.array([0.5, 0.5, 1.0]), np.ones(3))
    shape = ProceduralShape("table", 0, [part], np.ones(3))
    points = np.array([[1.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.5], [1.5, 0.0, 2.0]])
    np.testing.assert_allclose(shape.sdf(points), [1.0, -0.5, 0.5, np.sqrt(2.0)])


def test_bathtub_basin_is_hollow() -> None:
    shape = make_shape("bathtub", 3)
    assert shape.sdf(np.array([[0.0, 0.0, 0.5]]))[0] > 0.1


def test_mesh_matches_the_canonical_box_and_has_colours() -> None:
    shape = make_shape("chair", 2)
    mesh = shape.mesh()
    np.testing.assert_allclose(mesh.bounds, [[-1, -1, -1], [1, 1, 1]], atol=1e-6)
    assert mesh.visual.vertex_colors.shape == (len(mesh.vertices), 4)


def test_shapes_are_deterministic_and_seeds_differ() -> None:
    a, b, c = make_shape("sofa", 5), make_shape("sofa", 5), make_shape("sofa", 6)
    assert [p.name for p in a.parts] == [p.name for p in b.parts]
    for pa, pb in zip(a.parts, b.parts):
        np.testing.assert_array_equal(pa.centre, pb.centre)
        np.testing.assert_array_equal(pa.half_size, pb.half_size)
    np.testing.assert_array_equal(a.half_extents_m, b.half_extents_m)
    assert not np.allclose(a.half_extents_m, c.half_extents_m)


def test_unknown_category_and_bad_seed_raise() -> None:
    with pytest.raises(InputError, match="unknown procedural category"):
        make_shape("lamp", 0)
    with pytest.raises(InputError):
        make_shape("chair", -1)


def test_split_seeds_are_disjoint() -> None:
    train, test = split_seeds("train", 100), split_seeds("test", 100)
    assert train == list(range(100))
    assert test[0] == 1_000_000 and len(test) == 100
    assert not set(train) & set(test)
    with pytest.raises(InputError, match="unknown split"):
        split_seeds("val", 3)
    with pytest.raises(InputError):
        split_seeds("train", -1)


def test_surface_samples_skip_buried_faces_and_keep_shared_exterior_faces() -> None:
    big = Part("big", "box", np.zeros(3), np.ones(3), np.ones(3))
    # A box inside the big one that shares its faces x = 1, y = +-1 and z = 1.
    corner = Part("corner", "box", np.array([0.5, 0.0, 0.5]), np.array([0.5, 1.0, 0.5]), np.zeros(3))
    shape = ProceduralShape("cabinet", 0, [big, corner], np.ones(3))
    points = shape.sample_surface(12000, np.random.default_rng(0))
    on_cube = np.isclose(np.abs(points).max(axis=1), 1.0)
    assert on_cube.all(), "nothing is sampled on the inner box's buried faces"
    front = np.isclose(points[:, 0], 1.0)
    # Uniform over the cube: 1/6 of the samples on x = 1, half of those with z > 0, no duplicates.
    assert abs(front.mean() - 1 / 6) < 0.02
    assert abs((points[front, 2] > 0).mean() - 0.5) < 0.05

"""Procedural shape families: determinism, watertight single solids, unit-cube normalisation."""

import numpy as np
import pytest

from nvmg_warp.data.procedural import CATEGORIES, generate_shape, generate_shapes, resolve_categories
from nvmg_warp.errors import NvmgError


@pytest.mark.parametrize("category", CATEGORIES)
def test_generator_is_deterministic_per_seed(category):
    """The same (category, seed) gives bit-identical meshes; another seed gives another shape."""
    a = generate_shape(category, 7)
    b = generate_shape(category, 7)
    c = generate_shape(category, 8)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


@pytest.mark.parametrize("category", CATEGORIES)
def test_shapes_are_watertight_single_solids_in_unit_cube(category):
    """Every draw is one closed, outward-oriented body whose bbox is centred in [0,1]^3, longest side 1."""
    for mesh in generate_shapes(category, 4, seed=100):
        assert mesh.is_watertight
        assert mesh.is_winding_consistent
        assert mesh.body_count == 1
        assert mesh.volume > 0
        lo, hi = mesh.bounds
        np.testing.assert_allclose(0.5 * (lo + hi), 0.5, atol=1e-9)
        np.testing.assert_allclose((hi - lo).max(), 1.0, atol=1e-9)
        assert mesh.metadata["category"] == category


def test_shapes_vary_within_a_class():
    """Different seeds give different proportions (volumes all distinct)."""
    vols = [round(m.volume, 6) for m in generate_shapes("chair", 8, seed=0)]
    assert len(set(vols)) == len(vols)


def test_bad_input_raises_nvmg_error():
    """Unknown category, n < 1 and negative seeds are reported as NvmgError."""
    with pytest.raises(NvmgError, match="unknown shape category"):
        generate_shape("sofa", 0)
    with pytest.raises(NvmgError, match=">= 1"):
        generate_shapes("chair", 0)
    with pytest.raises(NvmgError):
        generate_shape("chair", -1)
    assert resolve_categories("all") == list(CATEGORIES)
    assert resolve_categories("lamp, chair,lamp") == ["lamp", "chair"]


@pytest.mark.parametrize("seed", [1268, 2227])
def test_a_lamp_shade_thinner_than_its_wall_is_a_solid_cap(seed):
    """These lamp seeds draw an arm dome shade whose radius is under its wall thickness; Manifold refused the
    hollowing sphere of radius <= 0 and the whole dataset build stopped. They now give one closed solid."""
    mesh = generate_shape("lamp", seed)
    assert mesh.is_watertight and mesh.body_count == 1 and mesh.volume > 0

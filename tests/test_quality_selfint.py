"""The Warp self-intersection kernel (``kernels.selfint``) against the numpy reference of ``quality``."""

import numpy as np
import pytest

from nvmg_warp.quality import self_intersections
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid


def _both(p, f):
    a = self_intersections(p, f, method="numpy")
    b = self_intersections(p, f, method="warp")
    return a, b


def _ball_surface(n=10):
    x, y, z = np.mgrid[:n, :n, :n]
    c = (n - 1) / 2
    occ = (x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2 <= (0.45 * n) ** 2
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 0.1))
    return tpl.mesh.points, np.asarray(tpl.surface_faces)


@pytest.mark.parametrize("noise", [0.0, 0.02, 0.05, 0.12])
def test_kernel_equals_numpy_on_noisy_surfaces(noise):
    p, f = _ball_surface()
    rng = np.random.default_rng(3)
    q = p + noise * rng.standard_normal(p.shape)
    a, b = _both(q, f)
    if noise >= 0.05:
        assert len(a) > 0  # the noise folds the surface: something to compare
    else:
        assert len(a) == 0
    np.testing.assert_array_equal(a, b)


def test_kernel_equals_numpy_on_two_overlapping_copies():
    p, f = _ball_surface(8)
    q = np.concatenate([p, p + np.array([0.23, 0.11, 0.07])])
    g = np.concatenate([f, f + len(p)])
    a, b = _both(q, g)
    assert len(a) > 50
    np.testing.assert_array_equal(a, b)


def test_crafted_cases():
    # crossing (no shared vertex), coplanar overlap, touching at a vertex, shared vertex with crossing
    # opposite edge, a fold onto the shared edge, and two apart
    tris = [
        [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0.2, 0.2, -1], [0.2, 0.2, 1], [0.3, 0.25, 0]],  # crossing
        [[5, 0, 0], [6, 0, 0], [5, 1, 0]], [[5.2, 0.2, 0], [6.2, 0.2, 0], [5.2, 1.2, 0]],  # coplanar overlap
        [[10, 0, 0], [11, 0, 0], [10, 1, 0]], [[11, 0, 0], [12, 0, 1], [12, 0, -1]],  # touch at a corner
        [[20, 0, 0], [21, 0, 0], [20, 1, 0]], [[30, 0, 0], [31, 0, 0], [30, 1, 0]],  # apart
    ]
    p = np.array(tris, dtype=np.float64).reshape(-1, 3)
    f = np.arange(len(p)).reshape(-1, 3)
    # shared vertex (index 0 of a new pair) whose opposite edge crosses the other triangle
    sv = np.array([[40, 0, 0], [41, 0, 0], [40, 1, 0], [40.2, 0.2, -1], [40.2, 0.2, 1]], dtype=np.float64)
    fs = np.array([[0, 1, 2], [0, 3, 4]]) + len(p)
    # a fold: two triangles on one edge, the second folded flat onto the first
    fo = np.array([[50, 0, 0], [51, 0, 0], [50, 1, 0], [50.2, 0.3, 0]], dtype=np.float64)
    ff = np.array([[0, 1, 2], [1, 0, 3]]) + len(p) + len(sv)
    P = np.concatenate([p, sv, fo])
    F = np.concatenate([f, fs, ff])
    a, b = _both(P, F)
    np.testing.assert_array_equal(a, b)
    assert [tuple(r) for r in b] == [(0, 1), (2, 3), (4, 5), (8, 9), (10, 11)]


def test_auto_method_and_small_inputs():
    p, f = _ball_surface()
    assert self_intersections(p, f).shape == (0, 2)
    assert self_intersections(p, f[:1]).shape == (0, 2)
    with pytest.raises(ValueError):
        self_intersections(p, f, method="gpu")

"""The quality-kept snap's tet measures as a Warp kernel (``kernels.tetquality``) against numpy."""

import numpy as np
import warp as wp

from nvmg_warp._warp import init_warp
from nvmg_warp.optim import _tet_quality, _TetQuality
from nvmg_warp.quality import dihedral_angles, tet_aspect_ratio
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid


def test_kernel_matches_numpy_measures():
    init_warp()
    rng = np.random.default_rng(1)
    tpl = voxels_to_tets(VoxelGrid(np.ones((6, 6, 6), bool), np.zeros(3), 0.1))
    p = (tpl.mesh.points + 0.015 * rng.standard_normal(tpl.mesh.points.shape)).astype(np.float32)
    t = tpl.mesh.tets
    a0, d0 = _tet_quality(p.astype(np.float64), t)
    a1, d1 = _TetQuality(t, "cpu")(wp.array(p, dtype=wp.vec3, device="cpu"))
    np.testing.assert_allclose(a1, a0, rtol=1e-12)
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-9)
    # and the report's own measures (orientation-blind aspect ratio, smallest of the six angles)
    np.testing.assert_allclose(a1, tet_aspect_ratio(p.astype(np.float64), t), rtol=1e-12)
    np.testing.assert_allclose(d1, dihedral_angles(p.astype(np.float64), t).min(axis=1), atol=1e-9)
    assert a1.min() >= 1.0 and (a1 > 1.5).any()


def test_flat_tet_is_infinite_and_empty_set():
    init_warp()
    x = wp.array(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], np.float32), dtype=wp.vec3, device="cpu")
    a, d = _TetQuality(np.array([[0, 1, 2, 3]]), "cpu")(x)
    assert np.isinf(a[0])
    a, d = _TetQuality(np.zeros((0, 4), np.int64), "cpu")(x)
    assert a.shape == (0,) and d.shape == (0,)

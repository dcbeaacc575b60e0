"""The quality report's tet measures as a Warp kernel (``kernels.tetquality.tet_report_kernel``) against numpy."""

import numpy as np

from nvmg_warp import quality as q
from nvmg_warp.mesh import TetMesh
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid


def _mesh(noise=0.012, n=14):
    rng = np.random.default_rng(0)
    tpl = voxels_to_tets(VoxelGrid(np.ones((n, n, n), bool), np.zeros(3), 0.1))
    p = tpl.mesh.points + noise * rng.standard_normal(tpl.mesh.points.shape)
    return TetMesh(p, tpl.mesh.tets, tpl.surface_faces)


def test_kernel_measures_equal_numpy(monkeypatch):
    m = _mesh()
    t = m.tets.copy()
    t[0] = t[0, [1, 0, 2, 3]]  # one inverted tet
    p = m.points
    assert len(t) >= q.TET_KERNEL_MIN_TETS
    vol, hmax, ar, dih = q._tet_measures(p, t)
    monkeypatch.setattr(q, "TET_KERNEL_MIN_TETS", 10**12)
    vol0, hmax0, ar0, dih0 = q._tet_measures(p, t)
    assert vol[0] < 0 and (vol[1:] > 0).all()
    np.testing.assert_allclose(vol, vol0, rtol=1e-12, atol=0)
    np.testing.assert_allclose(hmax, hmax0, rtol=1e-14)
    np.testing.assert_allclose(ar, ar0, rtol=1e-12)
    np.testing.assert_allclose(dih, dih0, rtol=1e-12, atol=1e-10)


def test_report_same_either_way(monkeypatch):
    m = _mesh()
    a = q.quality_report(m).to_dict()
    monkeypatch.setattr(q, "TET_KERNEL_MIN_TETS", 10**12)
    b = q.quality_report(m).to_dict()
    for k in ("inverted_tets", "degenerate_tets", "tet_count"):
        assert a[k] == b[k]
    for k in ("min_volume", "total_volume"):
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12)
    np.testing.assert_allclose(a["tet_aspect_ratio"]["max"], b["tet_aspect_ratio"]["max"], rtol=1e-12)
    np.testing.assert_allclose(a["tet_aspect_ratio"]["percentiles"]["p95"],
                               b["tet_aspect_ratio"]["percentiles"]["p95"], rtol=1e-12)
    for k in ("min", "max", "mean"):
        np.testing.assert_allclose(a["dihedral_deg"][k], b["dihedral_deg"][k], rtol=1e-12)


def test_flat_tet_gives_infinite_ratio_and_degenerate_count():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]], float)
    t = np.array([[0, 1, 2, 3]] + [[0, 1, 2, 4]] * (q.TET_KERNEL_MIN_TETS - 1))
    vol, hmax, ar, dih = q._tet_measures(p, t)
    assert vol[0] == 0 and np.isinf(ar[0]) and np.isfinite(ar[1:]).all()
    rep = q.quality_report(TetMesh(p, t, np.array([[0, 2, 1], [0, 1, 4], [1, 2, 4], [2, 0, 4]])))
    assert rep.degenerate_tets == 1

"""Session 6 speed work of the close fit: kernels that replace scipy on the mesh path, the topology cache,
and trim='auto' choosing after the main deformations."""

from __future__ import annotations

import numpy as np
import pytest

from nvmg_warp._warp import init_warp


def test_nearest_within_equals_brute_force():
    from nvmg_warp.kernels.knn import nearest_within

    init_warp()
    rng = np.random.default_rng(4)
    p, q, r = rng.random((400, 3)), rng.random((900, 3)), 0.09
    d = np.linalg.norm(q[:, None] - p[None], axis=2)
    order = np.argsort(d, axis=1, kind="stable")[:, :2]
    dd = np.take_along_axis(d, order, axis=1)
    want_i = np.where(dd <= r, order, len(p))
    want_d = np.where(dd <= r, dd, np.inf)
    got_d, got_i = nearest_within(p, q, r, k=2)
    np.testing.assert_array_equal(got_i, want_i)
    np.testing.assert_allclose(got_d, want_d, rtol=1e-15)
    d1, i1 = nearest_within(p, q, r)
    np.testing.assert_array_equal(i1, want_i[:, 0])
    assert np.isinf(d1).any() and np.isfinite(d1).any()  # both cases met
    with pytest.raises(ValueError):
        nearest_within(p, q, r, k=3)


def test_normal_equation_cg_solves_the_least_squares_system():
    from nvmg_warp.lsfit import _solve_normal

    rng = np.random.default_rng(2)
    n, K = 60, 400
    cols = rng.integers(0, n, (K, 9))
    vals = rng.standard_normal((K, 9))
    r = rng.standard_normal(K)
    reg = np.full(n, 0.3)
    extra = rng.standard_normal(n) * 0.1
    J = np.zeros((K, n))
    np.add.at(J, (np.repeat(np.arange(K), 9), cols.ravel()), vals.ravel())
    want = np.linalg.solve(J.T @ J + np.diag(reg), -J.T @ r + extra)
    got = _solve_normal(vals, cols, r, reg, extra, n, rtol=1e-12, maxiter=500)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10)
    assert not _solve_normal(vals, cols, np.zeros(K), reg, np.zeros(n), n).any()  # zero right-hand side


def test_topology_cache_serves_only_the_same_template():
    from nvmg_warp import optim
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import VoxelGrid

    a = voxels_to_tets(VoxelGrid(np.ones((3, 3, 3), bool), np.zeros(3), 0.1))
    occ = np.ones((3, 3, 3), bool)
    occ[0, 0, 0] = False
    b = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 0.1))
    args = lambda t: (t.mesh.tets, np.asarray(t.surface_faces), np.asarray(t.surface_vertices),  # noqa: E731
                      len(t.mesh.points))
    ta = optim._cached_topology(*args(a))
    assert optim._cached_topology(*args(a)) is ta  # the same arrays again: remembered
    tb = optim._cached_topology(*args(b))
    assert tb is not ta
    for x, y in zip(tb, optim.problem_topology(*args(b))):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("select", ["main", "final"])
def test_trim_auto_both_selections_are_flip_free(select, monkeypatch):
    import nvmg_warp.targets as targets
    from nvmg_warp.quality import self_intersections
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import voxelize_mesh
    from tests.test_trim import _cuboid, _union

    monkeypatch.setattr(targets, "TRIM_SELECT", select)
    # two blocks a third of a cell apart: the band bridges the gap, so the trimmed fit is tried too
    v, f = _union(_cuboid([0, 0, 0], [1, 0.6, 0.6]), _cuboid([0, 0, 0.63], [1, 0.6, 1.2]))
    grid = voxelize_mesh(v, f, 16, device="cpu")
    tpl, res, si, info = targets.fit_surface(grid, v, f, config=targets.fit_config(steps=20), device="cpu",
                                             trim="auto", qef={"steps": 5, "samples_per_vertex": 10})
    assert res.min_det_ratio > 0 and not info["fallback"]
    assert info["bridged"] > targets.TRIM_GATE and info["runs"] >= 4  # both grids' main runs, at least
    np.testing.assert_array_equal(si, self_intersections(res.points, tpl.surface_faces))
    full = len(voxels_to_tets(grid).mesh.tets)
    assert (len(tpl.mesh.tets) < full) if info["trimmed"] else (len(tpl.mesh.tets) <= full)


def test_close_fit_imports_no_scipy():
    """The mesh path (voxelize, close fit with trim='auto', quality report) runs without importing scipy (0.3 s of
    CPU a process): the KD-tree, sparse CG and grid-hash parts are Warp kernels or numpy."""
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "from nvmg_warp.pipeline import mesh_surface\n"
            "from tests.test_fidelity import box\n"
            "v, f = box()\n"
            "r = mesh_surface(v, f, resolution=12, device='cpu', trim='auto')\n"
            "assert r.report is not None and r.report.inverted_tets == 0\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n")
    import os

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout

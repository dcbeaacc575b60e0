"""Warp energy/gradient kernels vs the float64 numpy references (tests/reference/energies.py).

Tolerances: kernels run in float32.  The references are evaluated on the float32-rounded inputs so
only the kernel's own arithmetic is compared: rtol 1e-5..1e-4 on well-shaped elements (the barrier
``(d - v0)^2 log(d / v0)`` loses a few digits through the log), looser near degeneracy as stated per test;
``atol`` scales with the largest element value.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from _util import DEVICES, i32, random_tets, ref, small_template, vec3
from nvmg_warp.kernels import barrier, projection, smoothness

from nvmg_warp.optim import adjacent_face_pairs, face_edges, neighbor_csr, unique_edges


def _f32(x):
    return np.asarray(x, dtype=np.float32).astype(np.float64)


@pytest.fixture(scope="module")
def mesh():
    tpl, x = small_template()
    t = tpl.mesh.tets.astype(np.int64)
    f = tpl.surface_faces.astype(np.int64)
    s = tpl.surface_vertices
    e = unique_edges(t)
    V = len(x)
    off_v, nb_v = neighbor_csr(e, np.arange(V), V)
    off_s, nb_s = neighbor_csr(face_edges(f), s, V)
    pairs = adjacent_face_pairs(f)
    assert len(t) != V and len(f) != V and len(s) != V
    return dict(x=_f32(x), tets=t, faces=f, surf=s, edges=e, off_v=off_v, nb_v=nb_v, off_s=off_s, nb_s=nb_s,
                pairs=pairs)


def _grad_buf(V, device):
    return wp.zeros(V, dtype=wp.vec3, device=device)


def _run_term(term, m, device, weight=0.7, v0=1.0, k=0.3, eps=1e-2, seed=3):
    """Return (kernel energy (n,), kernel grad (V, 3), reference energy, reference grad)."""
    x = m["x"]
    V = len(x)
    xw = vec3(x, device)
    g = _grad_buf(V, device)
    if term == "barrier":
        n = len(m["tets"])
        e = wp.zeros(n, dtype=float, device=device)
        barrier.launch_tet_barrier_energy_grad(xw, i32(m["tets"], device), v0, weight, e, g)
        re, rg = ref.barrier(x, m["tets"], v0, weight)
    elif term == "edge":
        e = wp.zeros(len(m["edges"]), dtype=float, device=device)
        smoothness.launch_edge_energy_grad(xw, i32(m["edges"], device), weight, e, g)
        re, rg = ref.edge(x, m["edges"], weight)
    elif term in ("lap_v", "lap_s"):
        rows = np.arange(V) if term == "lap_v" else m["surf"]
        off, nb = (m["off_v"], m["nb_v"]) if term == "lap_v" else (m["off_s"], m["nb_s"])
        e = wp.zeros(len(rows), dtype=float, device=device)
        smoothness.launch_laplacian_energy_grad(xw, i32(rows, device), i32(off, device), i32(nb, device), weight, e, g)
        re, rg = ref.laplacian(x, rows, off, nb, weight)
    elif term == "normal":
        e = wp.zeros(len(m["pairs"]), dtype=float, device=device)
        smoothness.launch_normal_energy_grad(xw, i32(m["faces"], device), i32(m["pairs"], device), weight, e, g)
        re, rg = ref.normal(x, m["faces"], m["pairs"], weight)
    elif term == "projection":
        rng = np.random.default_rng(seed)
        S = len(m["surf"])
        h = _f32(x[m["surf"]] + rng.normal(0, 0.3, (S, 3)))
        nz = _f32(rng.standard_normal((S, 3)))
        nz[0] = 0.0
        h[0] = x[m["surf"][0]]  # r = 0 exactly: gradient defined (= 0) thanks to the smoothed norm
        e = wp.zeros(S, dtype=float, device=device)
        projection.launch_projection_energy_grad(xw, i32(m["surf"], device), vec3(h, device), vec3(nz, device), k, eps,
                                                 weight, e, g)
        re, rg = ref.projection(x, m["surf"], h, nz, k, eps, weight)
    return e.numpy().astype(np.float64), g.numpy().astype(np.float64), re, rg


TERMS = ["barrier", "edge", "lap_v", "lap_s", "normal", "projection"]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("term", TERMS)
def test_kernel_matches_reference(term, device, mesh):
    """Per-element energies and the scattered gradient agree with the float64 reference."""
    e, g, re, rg = _run_term(term, mesh, device)
    assert e.shape == re.shape
    np.testing.assert_allclose(e, re, rtol=1e-4, atol=1e-6 * max(np.abs(re).max(), 1e-12))
    np.testing.assert_allclose(g, rg, rtol=1e-4, atol=1e-5 * max(np.abs(rg).max(), 1e-12))
    # order-independent totals
    np.testing.assert_allclose(e.sum(), re.sum(), rtol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["good", "flat", "inverted"])
def test_barrier_kernel_on_random_tets(kind, device):
    """Barrier energy/gradient on separate random, near-degenerate (det ~ 1e-3) and inverted tets.

    Near degeneracy, float32 rounding of the coordinates (1e-7 relative) moves a det of 1e-3 by up to
    ~1e-6 relative... amplified by the edge cross products; we allow rtol 1e-3 there.  Inverted tets
    must give +inf energy and a zero gradient.
    """
    rng = np.random.default_rng({"good": 1, "flat": 2, "inverted": 3}[kind])
    pts, tets = random_tets(50, rng, kind)
    pts = _f32(pts)
    v0 = 0.3 if kind != "good" else 4.0  # "good" tets (det ~ 1) are inside the active zone with v0 = 4
    xw = vec3(pts, device)
    e = wp.zeros(len(tets), dtype=float, device=device)
    g = _grad_buf(len(pts), device)
    barrier.launch_tet_barrier_energy_grad(xw, i32(tets, device), v0, 1.0, e, g)
    re, rg = ref.barrier(pts, tets, v0)
    e, g = e.numpy().astype(np.float64), g.numpy().astype(np.float64)
    if kind == "inverted":
        assert np.isinf(e).all() and (e > 0).all()
        assert np.isinf(re).all()
        np.testing.assert_array_equal(g, 0.0)
        return
    assert (re > 0).all()
    rtol = 1e-4 if kind == "good" else 1e-3
    np.testing.assert_allclose(e, re, rtol=rtol)
    np.testing.assert_allclose(g, rg, rtol=rtol, atol=rtol * np.abs(rg).max())


def _fd_check(fun, x, rng, h=1e-6, count=4):
    """Directional central differences of ``sum(fun(x)[0])`` vs ``<grad, u>`` (float64)."""
    e, g = fun(x)
    for _ in range(count):
        u = rng.standard_normal(x.shape)
        u /= np.linalg.norm(u)
        fd = (fun(x + h * u)[0].sum() - fun(x - h * u)[0].sum()) / (2 * h)
        ana = np.sum(g * u)
        np.testing.assert_allclose(ana, fd, rtol=1e-6, atol=1e-9 * max(abs(fd), 1.0))


def test_reference_gradients_match_finite_differences(mesh):
    """Every reference gradient is the derivative of its energy (central FD, rel 1e-6)."""
    m = mesh
    rng = np.random.default_rng(0)
    x = m["x"]
    S = len(m["surf"])
    h_t = x[m["surf"]] + rng.normal(0, 0.3, (S, 3))
    nz = rng.standard_normal((S, 3))
    funs = {
        "barrier": lambda y: ref.barrier(y, m["tets"], 3.0, 0.7),  # v0 = 3: all tets active
        "edge": lambda y: ref.edge(y, m["edges"], 0.7),
        "lap_v": lambda y: ref.laplacian(y, np.arange(len(x)), m["off_v"], m["nb_v"], 0.7),
        "lap_s": lambda y: ref.laplacian(y, m["surf"], m["off_s"], m["nb_s"], 0.7),
        "normal": lambda y: ref.normal(y, m["faces"], m["pairs"], 0.7),
        "projection": lambda y: ref.projection(y, m["surf"], h_t, nz, 0.3, 1e-2, 0.7),
    }
    assert (ref.barrier(x, m["tets"], 3.0)[0] > 0).all()
    for name, f in funs.items():
        _fd_check(f, x, rng, h=1e-6)


def _rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


@pytest.mark.parametrize("term", ["barrier", "edge", "lap_v", "lap_s", "normal"])
def test_energy_invariant_under_rigid_motion(term, mesh):
    """Regularisers do not change under a rotation + translation (kernel, float32: rtol 1e-4)."""
    rng = np.random.default_rng(5)
    e0 = _run_term(term, mesh, "cpu")[0].sum()
    R = _rotation(rng)
    moved = dict(mesh, x=_f32(mesh["x"] @ R.T + np.array([3.0, -2.0, 0.5])))
    e1 = _run_term(term, moved, "cpu")[0].sum()
    np.testing.assert_allclose(e1, e0, rtol=1e-4)


def test_barrier_blows_up_and_is_c2_at_threshold():
    """l(d) -> +inf as d -> 0+, l = l' = l'' = 0 at d = v0 from both sides (C2), and l = +inf for d <= 0."""
    v0 = 0.3
    d = v0 * np.logspace(-1, -300, 12)
    vals = ref.barrier_scalar(d, v0)
    assert np.all(np.diff(vals) > 0)
    assert vals[-1] > 100 * vals[0]
    assert np.isinf(ref.barrier_scalar(np.array([0.0, -1e-9]), v0)).all()
    for delta in (1e-4, 1e-6):
        lo, hi = np.array([v0 - delta]), np.array([v0 + delta])
        assert abs(ref.barrier_scalar(lo, v0)[0] - ref.barrier_scalar(hi, v0)[0]) < 20 / v0 * delta**3
        assert abs(ref.barrier_scalar_deriv(lo, v0)[0] - ref.barrier_scalar_deriv(hi, v0)[0]) < 20 / v0 * delta**2
        assert abs(ref.barrier_scalar_deriv2(lo, v0)[0] - ref.barrier_scalar_deriv2(hi, v0)[0]) < 20 / v0 * delta
    # the analytic derivatives are the derivatives of l (FD)
    x = np.linspace(0.01, 0.29, 9)
    h = 1e-7
    np.testing.assert_allclose(ref.barrier_scalar_deriv(x, v0),
                               (ref.barrier_scalar(x + h, v0) - ref.barrier_scalar(x - h, v0)) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(ref.barrier_scalar_deriv2(x, v0),
                               (ref.barrier_scalar_deriv(x + h, v0) - ref.barrier_scalar_deriv(x - h, v0)) / (2 * h),
                               rtol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_kernel_barrier_large_near_zero(device):
    """The float32 kernel gives huge finite energies for tiny positive dets and +inf at det <= 0."""
    scale = np.array([1e-2, 1e-4, 1e-6, 0.0, -1e-6])
    pts = np.zeros((4 * len(scale), 3))
    for i, s in enumerate(scale):
        pts[4 * i:4 * i + 4] = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, s]]
    tets = np.arange(4 * len(scale)).reshape(-1, 4)
    e = wp.zeros(len(scale), dtype=float, device=device)
    barrier.launch_tet_barrier_energy(vec3(pts, device), i32(tets, device), 0.3, 1.0, e)
    e = e.numpy()
    assert np.all(np.diff(e[:3]) > 0) and np.isfinite(e[:3]).all()
    assert np.isinf(e[3:]).all()


@pytest.mark.parametrize("device", DEVICES)
def test_step_bound_never_crosses_zero(device, mesh):
    """Along x + s d for every s in [0, alpha] each det stays >= keep_fraction x det(0) (dense sampling)."""
    rng = np.random.default_rng(11)
    x = mesh["x"]
    t = mesh["tets"]
    d0 = ref.tet_det(x, t)
    for trial in range(5):
        dirn = rng.standard_normal(x.shape) * (0.5 + trial)
        alpha = wp.zeros(1, dtype=float, device=device)
        barrier.launch_tet_step_bound(vec3(x, device), vec3(dirn, device), i32(t, device), 0.1, 1.0, alpha)
        a = float(alpha.numpy()[0])
        assert 0.0 < a <= 1.0
        dirn32 = _f32(dirn)
        for s in np.linspace(0, a, 201):
            assert (ref.tet_det(x + s * dirn32, t) >= 0.1 * d0 * (1 - 1e-4)).all()
    # a pure translation never needs a cut
    alpha = wp.zeros(1, dtype=float, device=device)
    barrier.launch_tet_step_bound(vec3(x, device), vec3(np.tile([5.0, 0, 0], (len(x), 1)), device), i32(t, device),
                                  0.1, 1.0, alpha)
    assert float(alpha.numpy()[0]) == 1.0


@pytest.mark.parametrize("device", DEVICES)
def test_fused_laplacian_edge_kernel_equals_separate_terms(device, mesh):
    """The fused volume Laplacian + edge kernel gives the two terms' totals and their summed gradient."""
    x = mesh["x"]
    V = len(x)
    g = _grad_buf(V, device)
    el = wp.zeros(V, dtype=float, device=device)
    ee = wp.zeros(V, dtype=float, device=device)
    smoothness.launch_laplacian_edge_energy_grad(vec3(x, device), i32(mesh["off_v"], device), i32(mesh["nb_v"], device),
                                                 0.6, 0.3, el, ee, g)
    rl, gl = ref.laplacian(x, np.arange(V), mesh["off_v"], mesh["nb_v"], 0.6)
    re, ge = ref.edge(x, mesh["edges"], 0.3)
    np.testing.assert_allclose(el.numpy(), rl, rtol=1e-5, atol=1e-6 * rl.max())
    np.testing.assert_allclose(np.sum(ee.numpy(), dtype=np.float64), re.sum(), rtol=1e-5)
    rg = gl + ge
    np.testing.assert_allclose(g.numpy(), rg, rtol=1e-4, atol=1e-5 * np.abs(rg).max())


@pytest.mark.parametrize("device", DEVICES)
def test_step_bound_matches_reference_lower_bound(device, mesh):
    """The kernel's alpha equals (to bisection resolution) the first crossing of the concave lower bound
    ``c0 + c1 s - |c2| s^2 - |c3| s^3 = keep c0`` computed in float64 from the exact det cubic, and the
    per-vertex bound of every vertex is >= the global one."""
    rng = np.random.default_rng(5)
    x = mesh["x"]
    t = mesh["tets"]
    dirn = _f32(rng.standard_normal(x.shape) * 1.5)
    alpha = wp.zeros(1, dtype=float, device=device)
    barrier.launch_tet_step_bound(vec3(x, device), vec3(dirn, device), i32(t, device), 0.1, 1.0, alpha)
    # det(x + s d) sampled at 4 points -> exact cubic coefficients per tet
    ss = np.array([0.0, 1.0, 2.0, 3.0])
    vals = np.stack([ref.tet_det(x + s * dirn, t) for s in ss], axis=1)
    coef = np.linalg.solve(np.vander(ss, 4, increasing=True), vals.T).T  # (T, 4): c0..c3
    c0, c1, c2, c3 = coef.T
    grid = np.linspace(0.0, 1.0, 200001)
    g = c0[:, None] + c1[:, None] * grid - np.abs(c2)[:, None] * grid**2 - np.abs(c3)[:, None] * grid**3
    ok = g >= 0.1 * c0[:, None]
    first_bad = np.where(ok.all(axis=1), 1.0, grid[np.argmin(ok, axis=1)])
    want = float(first_bad.min())
    assert want < 1.0
    np.testing.assert_allclose(float(alpha.numpy()[0]), want, atol=2e-5)
    va = wp.zeros(len(x), dtype=float, device=device)
    barrier.launch_tet_step_bound_vertex(vec3(x, device), vec3(dirn, device), i32(t, device), 0.1, 1.0, va)
    assert (va.numpy() >= float(alpha.numpy()[0]) - 1e-7).all() and va.numpy().min() < 1.0


@pytest.mark.parametrize("device", DEVICES)
def test_relaxed_queries_match_numpy(mesh, device):
    """q_s = v_s + r w_s (mean of the surface neighbours - v_s), per surface vertex, float64 numpy reference."""
    tpl, x = small_template()
    s = tpl.surface_vertices
    off, nb = neighbor_csr(face_edges(tpl.surface_faces.astype(np.int64)), s, len(x))
    rng = np.random.default_rng(3)
    w = rng.uniform(0.0, 1.0, len(s)).astype(np.float32)
    out = wp.zeros(len(s), dtype=wp.vec3, device=device)
    projection.launch_relaxed_queries(vec3(x, device), i32(s, device), i32(off, device), i32(nb, device), 0.7,
                                      wp.array(w, dtype=float, device=device), out)
    xf = _f32(x)
    mean = np.stack([xf[nb[off[k]:off[k + 1]]].mean(axis=0) for k in range(len(s))])
    expect = xf[s] + 0.7 * w[:, None].astype(np.float64) * (mean - xf[s])
    np.testing.assert_allclose(out.numpy(), expect, rtol=1e-5, atol=1e-5)

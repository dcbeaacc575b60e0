"""Conformal AMIPS distortion kernel (kernels/distortion.py) vs its float64 reference.

Float32 kernel: rtol 1e-5 on well-shaped tets; near degeneracy (det J ~ 1e-3 of the rest det) the
energy is ~1e2..1e3 and loses digits through ``det^(2/3)`` of a cancelling cubic, so rtol 2e-3 there.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from _util import DEVICES, i32, random_tets, ref, small_template, vec3
from nvmg_warp.kernels import distortion


def _f32(x):
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def _rest_and_current(n, kind, seed):
    rng = np.random.default_rng(seed)
    rest, tets = random_tets(n, rng, "good")
    cur, _ = random_tets(n, rng, kind)
    cur = cur * rng.uniform(0.5, 2.0)  # a scale different from the rest: the energy must not care
    return _f32(rest), _f32(cur), tets


def _kernel(x, rest, tets, weight, device):
    T, V = len(tets), len(x)
    tw = i32(tets, device)
    dminv = wp.zeros(T, dtype=wp.mat33, device=device)
    distortion.launch_tet_rest_inverse(vec3(rest, device), tw, dminv)
    e = wp.zeros(T, dtype=float, device=device)
    g = wp.zeros(V, dtype=wp.vec3, device=device)
    distortion.launch_tet_distortion_energy_grad(vec3(x, device), tw, dminv, weight, e, g)
    return e.numpy().astype(np.float64), g.numpy().astype(np.float64)


def test_reference_gradient_matches_finite_differences():
    """The float64 reference gradient equals central differences of the reference energy (rel 1e-6)."""
    tpl, x = small_template(jitter=0.25, seed=4)
    t = tpl.mesh.tets
    dminv = ref.rest_inverse(tpl.mesh.points, t)
    _, g = ref.distortion(x, t, dminv, 0.7)
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(5):
        u = rng.standard_normal(x.shape)
        u /= np.linalg.norm(u)
        e_plus = ref.distortion(x + h * u, t, dminv, 0.7)[0].sum()
        fd = (e_plus - ref.distortion(x - h * u, t, dminv, 0.7)[0].sum()) / (2 * h)
        np.testing.assert_allclose(np.sum(g * u), fd, rtol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
def test_distortion_kernel_matches_reference_on_template(device):
    """Kernel energy and gradient match the reference on a jittered Kuhn grid (T != V)."""
    tpl, x = small_template(jitter=0.2, seed=2)
    x = _f32(x)
    t = tpl.mesh.tets
    assert len(t) != len(x)
    e, g = _kernel(x, tpl.mesh.points, t, 0.7, device)
    re, rg = ref.distortion(x, t, ref.rest_inverse(_f32(tpl.mesh.points), t), 0.7)
    np.testing.assert_allclose(e, re, rtol=1e-4, atol=1e-5 * re.max())
    np.testing.assert_allclose(g, rg, rtol=1e-4, atol=1e-5 * np.abs(rg).max())


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kind", ["good", "flat", "inverted"])
def test_distortion_kernel_on_random_tets(kind, device):
    """Random, near-degenerate (det ~ 1e-3) and inverted tets against random rest tets."""
    rest, x, tets = _rest_and_current(64, kind, seed=7)
    e, g = _kernel(x, rest, tets, 1.3, device)
    re, rg = ref.distortion(x, tets, ref.rest_inverse(rest, tets), 1.3)
    if kind == "inverted":
        assert np.isinf(e).all() and np.isinf(re).all()
        np.testing.assert_array_equal(g, 0.0)
        return
    rtol = 1e-5 if kind == "good" else 2e-3
    np.testing.assert_allclose(e, re, rtol=rtol, atol=1e-6)
    scale = np.abs(rg).reshape(-1, 12).max(axis=1)  # per tet (each tet has its own 4 vertices)
    err = np.abs(g - rg).reshape(-1, 12).max(axis=1)
    assert (err <= rtol * scale).all(), f"worst relative gradient error {np.max(err / scale):.2e}"


def test_distortion_invariant_under_similarity():
    """Energy is unchanged by rotation + translation + uniform scale of the current tet; 0 at the rest."""
    rest, x, tets = _rest_and_current(32, "good", seed=11)
    dminv = ref.rest_inverse(rest, tets)
    e0, _ = ref.distortion(x, tets, dminv)
    q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((3, 3)))
    q *= np.sign(np.linalg.det(q))  # proper rotation
    y = 3.7 * x @ q.T + np.array([5.0, -2.0, 0.3])
    e1, _ = ref.distortion(y, tets, dminv)
    np.testing.assert_allclose(e1, e0, rtol=1e-10, atol=1e-12)
    assert (e0 > 0).all()
    e_rest, g_rest = ref.distortion(0.4 * rest @ q.T + 1.0, tets, dminv)
    np.testing.assert_allclose(e_rest, 0.0, atol=1e-12)
    np.testing.assert_allclose(g_rest, 0.0, atol=1e-10)


@pytest.mark.parametrize("device", DEVICES)
def test_distortion_blows_up_as_det_goes_to_zero(device):
    """Flattening a tet onto its base plane drives the energy to +inf (monotonically), inf at det <= 0."""
    rest = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    tets = np.array([[0, 1, 2, 3]])
    dminv = ref.rest_inverse(rest, tets)
    vals = []
    for h in (1e-1, 1e-2, 1e-3, 1e-4, 1e-5):
        x = rest.copy()
        x[3, 2] = h
        vals.append(ref.distortion(x, tets, dminv)[0][0])
        ek, _ = _kernel(_f32(x), rest, tets, 1.0, device)
        np.testing.assert_allclose(ek[0], vals[-1], rtol=1e-3)
    assert np.all(np.diff(vals) > 0) and vals[-1] > 1e3
    x = rest.copy()
    x[3, 2] = 0.0
    assert np.isinf(ref.distortion(x, tets, dminv)[0][0])
    assert np.isinf(_kernel(x, rest, tets, 1.0, device)[0][0])


@pytest.mark.parametrize("device", DEVICES)
def test_fused_tet_kernel_equals_separate_kernels(device):
    """The fused barrier + distortion kernel gives the energies and the summed gradient of the two kernels."""
    tpl, x = small_template(jitter=0.3, seed=5)
    x = _f32(x)
    t = tpl.mesh.tets
    T, V = len(t), len(x)
    xw, tw = vec3(x, device), i32(t, device)
    dminv = wp.zeros(T, dtype=wp.mat33, device=device)
    distortion.launch_tet_rest_inverse(vec3(tpl.mesh.points, device), tw, dminv)
    v0 = 0.9  # some tets inside the barrier's active range
    eb, ed = wp.zeros(T, dtype=float, device=device), wp.zeros(T, dtype=float, device=device)
    g = wp.zeros(V, dtype=wp.vec3, device=device)
    distortion.launch_tet_barrier_distortion_energy_grad(xw, tw, dminv, v0, 50.0, 2.0, eb, ed, g)
    re_b, rg_b = ref.barrier(x, t, v0, 50.0)
    re_d, rg_d = ref.distortion(x, t, ref.rest_inverse(_f32(tpl.mesh.points), t), 2.0)
    assert (re_b > 0).any()
    np.testing.assert_allclose(eb.numpy(), re_b, rtol=1e-4, atol=1e-5 * re_b.max())
    np.testing.assert_allclose(ed.numpy(), re_d, rtol=1e-4, atol=1e-5 * re_d.max())
    rg = rg_b + rg_d
    np.testing.assert_allclose(g.numpy(), rg, rtol=1e-4, atol=1e-5 * np.abs(rg).max())

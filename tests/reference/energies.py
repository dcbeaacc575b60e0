"""Vectorised float64 numpy references of every deformation energy and its analytic gradient.

Each ``<term>(...)`` returns ``(per_element_energy, grad)`` with ``grad`` of shape (V, 3), the
gradient of the *sum* of the per-element energies.  Conventions match ``nvmg_warp.kernels``.
"""

from __future__ import annotations

import numpy as np


def tet_det(x: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """``det[b - a, c - a, d - a]`` per tet, shape (T,)."""
    a = x[tets[:, 0]]
    return np.einsum("ij,ij->i", x[tets[:, 1]] - a, np.cross(x[tets[:, 2]] - a, x[tets[:, 3]] - a))


def barrier_scalar(d: np.ndarray, v0: float) -> np.ndarray:
    """``l(d) = -(d - v0)^2 log(d / v0)`` on (0, v0), 0 above, +inf at d <= 0."""
    d = np.asarray(d, dtype=np.float64)
    out = np.zeros_like(d)
    act = (d > 0) & (d < v0)
    out[act] = -((d[act] - v0) ** 2) * np.log(d[act] / v0)
    out[d <= 0] = np.inf
    return out


def barrier_scalar_deriv(d: np.ndarray, v0: float) -> np.ndarray:
    """``l'(d)`` on (0, v0), 0 elsewhere."""
    d = np.asarray(d, dtype=np.float64)
    out = np.zeros_like(d)
    act = (d > 0) & (d < v0)
    r = d[act] - v0
    out[act] = -2.0 * r * np.log(d[act] / v0) - r * r / d[act]
    return out


def barrier_scalar_deriv2(d: np.ndarray, v0: float) -> np.ndarray:
    """``l''(d)`` on (0, v0), 0 elsewhere."""
    d = np.asarray(d, dtype=np.float64)
    out = np.zeros_like(d)
    act = (d > 0) & (d < v0)
    x = d[act]
    r = x - v0
    out[act] = -2.0 * np.log(x / v0) - 4.0 * r / x + r * r / (x * x)
    return out


def barrier(x, tets, v0, weight=1.0):
    """Orientation barrier per tet and its gradient."""
    t = np.asarray(tets, dtype=np.int64)
    a, b, c, d = (x[t[:, k]] for k in range(4))
    det = np.einsum("ij,ij->i", b - a, np.cross(c - a, d - a))
    e = weight * barrier_scalar(det, v0)
    s = weight * barrier_scalar_deriv(det, v0)[:, None]
    gb = s * np.cross(c - a, d - a)
    gc = s * np.cross(d - a, b - a)
    gd = s * np.cross(b - a, c - a)
    g = np.zeros_like(x, dtype=np.float64)
    for idx, val in ((t[:, 0], -(gb + gc + gd)), (t[:, 1], gb), (t[:, 2], gc), (t[:, 3], gd)):
        np.add.at(g, idx, val)
    return e, g


def edge(x, edges, weight=1.0):
    """``weight ||v_i - v_j||^2`` per edge and its gradient."""
    r = x[edges[:, 0]] - x[edges[:, 1]]
    e = weight * np.einsum("ij,ij->i", r, r)
    g = np.zeros_like(x, dtype=np.float64)
    np.add.at(g, edges[:, 0], 2 * weight * r)
    np.add.at(g, edges[:, 1], -2 * weight * r)
    return e, g


def laplacian(x, rows, offsets, neighbors, weight=1.0):
    """``weight ||mean(v_nbrs) - v_row||^2`` per CSR row and its gradient."""
    rows = np.asarray(rows, dtype=np.int64)
    counts = np.diff(offsets).astype(np.int64)
    row_of = np.repeat(np.arange(len(rows)), counts)
    acc = np.zeros((len(rows), 3))
    np.add.at(acc, row_of, x[neighbors])
    has = counts > 0
    mean = np.where(has[:, None], acc / np.maximum(counts, 1)[:, None], x[rows])
    res = mean - x[rows]
    e = weight * np.einsum("ij,ij->i", res, res)
    g = np.zeros_like(x, dtype=np.float64)
    np.add.at(g, rows, -2 * weight * res)
    np.add.at(g, neighbors, (2 * weight * res / np.maximum(counts, 1)[:, None])[row_of])
    return e, g


def normal(x, faces, pairs, weight=1.0):
    """``weight (1 - cos(n_0, n_1))`` per adjacent face pair and its gradient."""
    faces = np.asarray(faces, dtype=np.int64)
    g = np.zeros_like(x, dtype=np.float64)
    f0, f1 = faces[pairs[:, 0]], faces[pairs[:, 1]]

    def raw(f):
        a, b, c = x[f[:, 0]], x[f[:, 1]], x[f[:, 2]]
        return a, b, c, np.cross(b - a, c - a)

    a0, b0, c0, m0 = raw(f0)
    a1, b1, c1, m1 = raw(f1)
    l0 = np.linalg.norm(m0, axis=1, keepdims=True)
    l1 = np.linalg.norm(m1, axis=1, keepdims=True)
    n0, n1 = m0 / l0, m1 / l1
    cs = np.einsum("ij,ij->i", n0, n1)[:, None]
    e = weight * (1 - cs[:, 0])
    g0 = -weight * (n1 - cs * n0) / l0
    g1 = -weight * (n0 - cs * n1) / l1
    for f, a, b, c, gm in ((f0, a0, b0, c0, g0), (f1, a1, b1, c1, g1)):
        gb = np.cross(c - a, gm)
        gc = np.cross(gm, b - a)
        np.add.at(g, f[:, 0], -(gb + gc))
        np.add.at(g, f[:, 1], gb)
        np.add.at(g, f[:, 2], gc)
    return e, g


def projection(x, surface_vertices, targets, noise, k, eps, weight=1.0):
    """``weight (sqrt(||v - h + k n||^2 + eps^2) - eps)`` per surface vertex and its gradient."""
    r = x[surface_vertices] - targets + k * noise
    q = np.sqrt(np.einsum("ij,ij->i", r, r) + eps * eps)
    e = weight * (q - eps)
    g = np.zeros_like(x, dtype=np.float64)
    np.add.at(g, surface_vertices, weight * r / q[:, None])
    return e, g


def rest_inverse(rest, tets):
    """``D_m^-1`` per tet, shape (T, 3, 3), with ``D_m = [b - a, c - a, d - a]`` (edges as columns)."""
    t = np.asarray(tets, dtype=np.int64)
    a = rest[t[:, 0]]
    dm = np.stack([rest[t[:, 1]] - a, rest[t[:, 2]] - a, rest[t[:, 3]] - a], axis=2)
    return np.linalg.inv(dm)


def distortion(x, tets, dm_inv, weight=1.0):
    """Conformal AMIPS ``weight (||J||_F^2 / (3 det(J)^(2/3)) - 1)``, ``J = D_s D_m^-1``, per tet and its gradient.

    ``+inf`` (and zero gradient) for ``det J <= 0``.
    """
    t = np.asarray(tets, dtype=np.int64)
    a = x[t[:, 0]]
    ds = np.stack([x[t[:, 1]] - a, x[t[:, 2]] - a, x[t[:, 3]] - a], axis=2)
    F = ds @ dm_inv
    j = np.linalg.det(F)
    f = np.einsum("tij,tij->t", F, F)
    ok = j > 0
    jj = np.where(ok, j, 1.0)
    e = np.where(ok, weight * (f / (3.0 * np.cbrt(jj) ** 2) - 1.0), np.inf)
    cof = np.stack([np.cross(F[:, :, 1], F[:, :, 2]), np.cross(F[:, :, 2], F[:, :, 0]),
                    np.cross(F[:, :, 0], F[:, :, 1])], axis=2)
    s = (2.0 / (3.0 * np.cbrt(jj) ** 2))[:, None, None]
    dF = weight * (s * F - (s * (f / (3.0 * jj))[:, None, None]) * cof)
    dF[~ok] = 0.0
    gds = dF @ np.transpose(dm_inv, (0, 2, 1))
    g = np.zeros_like(x, dtype=np.float64)
    gb, gc, gd = gds[:, :, 0], gds[:, :, 1], gds[:, :, 2]
    for idx, val in ((t[:, 0], -(gb + gc + gd)), (t[:, 1], gb), (t[:, 2], gc), (t[:, 3], gd)):
        np.add.at(g, idx, val)
    return e, g

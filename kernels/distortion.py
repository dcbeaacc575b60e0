"""Scale-invariant shape-quality term: conformal AMIPS distortion of every tet w.r.t. its rest tet.

Per tet ``t = (a, b, c, d)`` with edge matrix ``D_s = [b - a, c - a, d - a]`` (columns) and the rest
(template) edge matrix ``D_m``: ``J = D_s D_m^-1`` and

    E_t = w (||J||_F^2 / (3 det(J)^(2/3)) - 1)

``E_t >= 0`` with equality exactly when ``J`` is a similarity (rotation x uniform scale), so tets may
move, rotate, shrink and grow freely but not distort; ``E_t -> +inf`` as ``det J -> 0+`` and is
``+inf`` for ``det J <= 0``.  Gradient (hand-written, ``f = ||J||_F^2``, ``j = det J``)::

    dE/dJ   = w (2 / (3 j^(2/3))) (J - (f / (3 j)) cof(J)),      cof(J) = j J^-T
    dE/dD_s = dE/dJ D_m^-T   (columns: gradients of b, c, d; a gets minus their sum)

``D_m^-1`` is computed once per template (:func:`eval_tet_rest_inverse`).  One thread per tet; vertex
gradients are scattered with ``wp.atomic_add``.
"""

from __future__ import annotations

import warp as wp

from ._tet import orientation_barrier, orientation_barrier_deriv, tet_det

wp.set_module_options({"enable_backward": False})


@wp.func
def tet_edge_matrix(a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3):
    """Return ``D = [b - a, c - a, d - a]`` with the edges as columns."""
    return wp.matrix_from_cols(b - a, c - a, d - a)


@wp.func
def amips_energy(F: wp.mat33):
    """Return ``||F||_F^2 / (3 det(F)^(2/3)) - 1`` (``+inf`` for ``det F <= 0``)."""
    j = wp.determinant(F)
    if j <= 0.0:
        return wp.inf
    f = wp.ddot(F, F)
    return f / (3.0 * wp.pow(j, 2.0 / 3.0)) - 1.0


@wp.func
def amips_grad(F: wp.mat33):
    """Return ``d amips_energy / dF`` (zero matrix for ``det F <= 0``)."""
    j = wp.determinant(F)
    if j <= 0.0:
        return wp.mat33(0.0)
    f = wp.ddot(F, F)
    Ft = wp.transpose(F)  # rows = columns f0, f1, f2 of F
    cof = wp.matrix_from_cols(wp.cross(Ft[1], Ft[2]), wp.cross(Ft[2], Ft[0]), wp.cross(Ft[0], Ft[1]))
    s = 2.0 / (3.0 * wp.pow(j, 2.0 / 3.0))
    return s * F - (s * f / (3.0 * j)) * cof


@wp.func
def amips_energy_and_grad(F: wp.mat33):
    """Return ``(amips_energy(F), amips_grad(F))`` sharing ``det`` and ``det^(-2/3)`` (one ``pow``)."""
    Ft = wp.transpose(F)  # rows = columns f0, f1, f2 of F
    c0 = wp.cross(Ft[1], Ft[2])
    j = wp.dot(Ft[0], c0)
    if j <= 0.0:
        return wp.inf, wp.mat33(0.0)
    f = wp.ddot(F, F)
    jm = wp.pow(j, -2.0 / 3.0)
    cof = wp.matrix_from_cols(c0, wp.cross(Ft[2], Ft[0]), wp.cross(Ft[0], Ft[1]))
    s = (2.0 / 3.0) * jm
    return f * jm / 3.0 - 1.0, s * F - (s * f / (3.0 * j)) * cof


@wp.func
def amips_edge_grad(e1: wp.vec3, e2: wp.vec3, e3: wp.vec3, dminv: wp.mat33):
    """Return ``(amips(J), dE/de1, dE/de2, dE/de3)`` for edges ``e_i`` (columns of ``D_s``), ``J = D_s D_m^-1``.

    Vector form of :func:`amips_energy_and_grad` (no 3x3 temporaries): the columns of ``J`` are
    ``f_k = sum_i e_i Dminv[i, k]``, ``cof(J)`` has columns ``f1 x f2, f2 x f0, f0 x f1`` and
    ``dE/de_i = sum_k (dE/dJ)_k Dminv[i, k]``.  Zero gradient and ``+inf`` for ``det J <= 0``.
    """
    f0 = e1 * dminv[0, 0] + e2 * dminv[1, 0] + e3 * dminv[2, 0]
    f1 = e1 * dminv[0, 1] + e2 * dminv[1, 1] + e3 * dminv[2, 1]
    f2 = e1 * dminv[0, 2] + e2 * dminv[1, 2] + e3 * dminv[2, 2]
    c0 = wp.cross(f1, f2)
    j = wp.dot(f0, c0)
    zero = wp.vec3(0.0, 0.0, 0.0)
    if j <= 0.0:
        return wp.inf, zero, zero, zero
    f = wp.dot(f0, f0) + wp.dot(f1, f1) + wp.dot(f2, f2)
    jm = wp.pow(j, -2.0 / 3.0)
    s = (2.0 / 3.0) * jm
    q = s * f / (3.0 * j)
    g0 = s * f0 - q * c0
    g1 = s * f1 - q * wp.cross(f2, f0)
    g2 = s * f2 - q * wp.cross(f0, f1)
    ge1 = g0 * dminv[0, 0] + g1 * dminv[0, 1] + g2 * dminv[0, 2]
    ge2 = g0 * dminv[1, 0] + g1 * dminv[1, 1] + g2 * dminv[1, 2]
    ge3 = g0 * dminv[2, 0] + g1 * dminv[2, 1] + g2 * dminv[2, 2]
    return f * jm / 3.0 - 1.0, ge1, ge2, ge3


@wp.kernel
def eval_tet_rest_inverse(
    # inputs:
    rest_points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    # outputs:
    rest_inverse_out: wp.array[wp.mat33],
):
    """Write ``D_m^-1`` of every rest tet (rest tets must have ``det D_m > 0``)."""
    t = wp.tid()
    dm = tet_edge_matrix(rest_points[tets[t, 0]], rest_points[tets[t, 1]], rest_points[tets[t, 2]],
                         rest_points[tets[t, 3]])
    rest_inverse_out[t] = wp.inverse(dm)


@wp.kernel
def eval_tet_distortion_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    rest_inverse: wp.array[wp.mat33],
    weight: float,
    compute_grad: int,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Per-tet energy ``weight * amips(D_s D_m^-1)``; its gradient is added when ``compute_grad != 0``."""
    t = wp.tid()
    i0 = tets[t, 0]
    i1 = tets[t, 1]
    i2 = tets[t, 2]
    i3 = tets[t, 3]
    a = points[i0]
    dminv = rest_inverse[t]
    F = tet_edge_matrix(a, points[i1], points[i2], points[i3]) * dminv
    if compute_grad == 0:
        energy_out[t] = weight * amips_energy(F)
    else:
        e, ge1, ge2, ge3 = amips_edge_grad(points[i1] - a, points[i2] - a, points[i3] - a, dminv)
        energy_out[t] = weight * e
        gb = weight * ge1
        gc = weight * ge2
        gd = weight * ge3
        wp.atomic_add(grad_out, i0, -(gb + gc + gd))
        wp.atomic_add(grad_out, i1, gb)
        wp.atomic_add(grad_out, i2, gc)
        wp.atomic_add(grad_out, i3, gd)


@wp.func
def tet_barrier_distortion(
    t: int,
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    rest_inverse: wp.array[wp.mat33],
    v0: float,
    weight_barrier: float,
    weight_distortion: float,
    barrier_energy_out: wp.array[float],
    distortion_energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Tet ``t`` of :func:`eval_tet_barrier_distortion_energy_grad` (shared with the scheduled kernel)."""
    i0 = tets[t, 0]
    i1 = tets[t, 1]
    i2 = tets[t, 2]
    i3 = tets[t, 3]
    a = points[i0]
    b = points[i1]
    c = points[i2]
    d = points[i3]
    x = tet_det(a, b, c, d)
    barrier_energy_out[t] = weight_barrier * orientation_barrier(x, v0)
    e, ge1, ge2, ge3 = amips_edge_grad(b - a, c - a, d - a, rest_inverse[t])
    distortion_energy_out[t] = weight_distortion * e
    gb = weight_distortion * ge1
    gc = weight_distortion * ge2
    gd = weight_distortion * ge3
    if x > 0.0 and x < v0:
        s = weight_barrier * orientation_barrier_deriv(x, v0)
        gb += s * wp.cross(c - a, d - a)
        gc += s * wp.cross(d - a, b - a)
        gd += s * wp.cross(b - a, c - a)
    wp.atomic_add(grad_out, i0, -(gb + gc + gd))
    wp.atomic_add(grad_out, i1, gb)
    wp.atomic_add(grad_out, i2, gc)
    wp.atomic_add(grad_out, i3, gd)


@wp.kernel
def eval_tet_barrier_distortion_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    rest_inverse: wp.array[wp.mat33],
    v0: float,
    weight_barrier: float,
    weight_distortion: float,
    # outputs:
    barrier_energy_out: wp.array[float],
    distortion_energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Both per-tet terms in one pass (one load of the tet).

    The orientation barrier ``weight_barrier * l(det)`` of :mod:`nvmg_warp.kernels.barrier` and
    ``weight_distortion * amips(J)``; gradients added to ``grad_out``.
    """
    tet_barrier_distortion(wp.tid(), points, tets, rest_inverse, v0, weight_barrier, weight_distortion,
                           barrier_energy_out, distortion_energy_out, grad_out)


@wp.kernel
def eval_tet_barrier_distortion_energy_grad_sched(
    # inputs:
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    rest_inverse: wp.array[wp.mat33],
    schedule: wp.array2d[float],
    step: wp.array[wp.int32],
    v0_column: int,
    weight_barrier: float,
    weight_distortion: float,
    # outputs:
    barrier_energy_out: wp.array[float],
    distortion_energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """:func:`eval_tet_barrier_distortion_energy_grad` with ``v0 = schedule[step[0], v0_column]`` read on the device.

    A CUDA graph freezes a launch's scalar arguments: a step that replays must read what changes from
    step to step (here the barrier threshold) from memory.
    """
    v0 = schedule[step[0], v0_column]
    tet_barrier_distortion(wp.tid(), points, tets, rest_inverse, v0, weight_barrier, weight_distortion,
                           barrier_energy_out, distortion_energy_out, grad_out)


def launch_tet_barrier_distortion_energy_grad(points: wp.array, tets: wp.array, rest_inverse: wp.array, v0: float,
                                              weight_barrier: float, weight_distortion: float,
                                              barrier_energy_out: wp.array, distortion_energy_out: wp.array,
                                              grad_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_tet_barrier_distortion_energy_grad` (barrier + distortion, energies and gradient).

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        tets: Vertex indices, shape (tet_count, 4), wp.int32.
        rest_inverse: ``D_m^-1`` per tet, shape (tet_count,), wp.mat33.
        v0: Barrier activation threshold on the det (length^3).
        weight_barrier: Multiplier of the barrier.
        weight_distortion: Multiplier of the distortion.
        barrier_energy_out: Per-tet barrier energy, shape (tet_count,), float32 (overwritten).
        distortion_energy_out: Per-tet distortion energy, shape (tet_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3 (accumulated: zero it first).
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_tet_barrier_distortion_energy_grad, dim=tets.shape[0],
              inputs=[points, tets, rest_inverse, float(v0), float(weight_barrier), float(weight_distortion)],
              outputs=[barrier_energy_out, distortion_energy_out, grad_out], device=device or points.device)


def launch_tet_rest_inverse(rest_points: wp.array, tets: wp.array, rest_inverse_out: wp.array, *,
                            device=None) -> None:
    """Launch :func:`eval_tet_rest_inverse`.

    Args:
        rest_points: Rest (template) vertex positions, shape (vertex_count,), wp.vec3.
        tets: Vertex indices, shape (tet_count, 4), wp.int32, every rest det > 0.
        rest_inverse_out: Output ``D_m^-1``, shape (tet_count,), wp.mat33.
        device: Warp device; defaults to ``rest_points.device``.
    """
    wp.launch(eval_tet_rest_inverse, dim=tets.shape[0], inputs=[rest_points, tets], outputs=[rest_inverse_out],
              device=device or rest_points.device)


def launch_tet_distortion_energy_grad(points: wp.array, tets: wp.array, rest_inverse: wp.array, weight: float,
                                      energy_out: wp.array, grad_out: wp.array | None = None, *,
                                      device=None) -> None:
    """Launch :func:`eval_tet_distortion_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        tets: Vertex indices, shape (tet_count, 4), wp.int32.
        rest_inverse: ``D_m^-1`` per tet, shape (tet_count,), wp.mat33 (:func:`launch_tet_rest_inverse`).
        weight: Multiplier of the energy.
        energy_out: Per-tet energy, shape (tet_count,), float32 (overwritten; ``+inf`` if inverted).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3, accumulated; ``None`` skips it.
        device: Warp device; defaults to ``points.device``.
    """
    g = grad_out if grad_out is not None else points
    wp.launch(eval_tet_distortion_energy_grad, dim=tets.shape[0],
              inputs=[points, tets, rest_inverse, float(weight), int(grad_out is not None)],
              outputs=[energy_out, g], device=device or points.device)

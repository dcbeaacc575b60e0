"""Orientation barrier (paper Sec. 3.3, eq. ``R_orientation``) and the exact flip-free step bound.

Per tet ``t = (a, b, c, d)``: ``x_t = det[b - a, c - a, d - a]`` (see :mod:`nvmg_warp.kernels._tet`
for the sign convention) and ``E_t = w * l(x_t)`` with ``l(x) = -(x - v0)^2 log(x / v0)`` for
``0 < x < v0``, ``0`` for ``x >= v0`` and ``+inf`` for ``x <= 0``.  ``l`` is C2 at ``x = v0``.
One thread per tet; vertex gradients are scattered with ``wp.atomic_add``.
"""

from __future__ import annotations

import warp as wp

from ._tet import (
    cubic_lower_root,
    det_cubic,
    orientation_barrier,
    orientation_barrier_deriv,
    tet_det,
    tet_det_cubic,
    tet_det_grad_b,
    tet_det_grad_c,
    tet_det_grad_d,
)

wp.set_module_options({"enable_backward": False})


@wp.kernel
def eval_tet_det(
    # inputs:
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    # outputs:
    det_out: wp.array[float],
):
    """Write ``det[b - a, c - a, d - a]`` (6 x signed volume) of every tet."""
    t = wp.tid()
    det_out[t] = tet_det(points[tets[t, 0]], points[tets[t, 1]], points[tets[t, 2]], points[tets[t, 3]])


@wp.kernel
def eval_tet_det64(
    # inputs:
    points: wp.array[wp.vec3d],
    tets: wp.array2d[wp.int32],
    center: wp.vec3d,
    scale: wp.float64,
    # outputs:
    det_out: wp.array[wp.float64],
):
    """Float64 ``det[b - a, c - a, d - a]`` of every tet at the points ``(p - center) / scale``.

    The same float64 operations as numpy's ``(p - center) / scale`` then ``dot(b - a, cross(c - a, d - a))``
    (the final check of a deformation: its sign is what counts).
    """
    t = wp.tid()
    a = (points[tets[t, 0]] - center) / scale
    b = (points[tets[t, 1]] - center) / scale
    c = (points[tets[t, 2]] - center) / scale
    d = (points[tets[t, 3]] - center) / scale
    det_out[t] = wp.dot(b - a, wp.cross(c - a, d - a))


def launch_tet_det64(points: wp.array, tets: wp.array, center, scale: float, det_out: wp.array, *,
                     device=None) -> None:
    """Launch :func:`eval_tet_det64`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3d (float64).
        tets: Vertex indices, shape (tet_count, 4), wp.int32.
        center: Subtracted from every point first, 3 floats.
        scale: Then divided by this (> 0).
        det_out: Output dets, shape (tet_count,), wp.float64.
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_tet_det64, dim=tets.shape[0],
              inputs=[points, tets, wp.vec3d(*[float(c) for c in center]), wp.float64(scale)], outputs=[det_out],
              device=device or points.device)


@wp.kernel
def eval_tet_barrier_energy(
    # inputs:
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    v0: float,
    weight: float,
    # outputs:
    energy_out: wp.array[float],
):
    """Write the per-tet barrier energy ``weight * l(det)`` (``+inf`` for inverted tets)."""
    t = wp.tid()
    x = tet_det(points[tets[t, 0]], points[tets[t, 1]], points[tets[t, 2]], points[tets[t, 3]])
    energy_out[t] = weight * orientation_barrier(x, v0)


@wp.kernel
def eval_tet_barrier_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    v0: float,
    weight: float,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Write the per-tet barrier energy and atomically add its gradient to ``grad_out``."""
    t = wp.tid()
    i0 = tets[t, 0]
    i1 = tets[t, 1]
    i2 = tets[t, 2]
    i3 = tets[t, 3]
    a = points[i0]
    b = points[i1]
    c = points[i2]
    d = points[i3]
    x = tet_det(a, b, c, d)
    energy_out[t] = weight * orientation_barrier(x, v0)
    if x > 0.0 and x < v0:
        s = weight * orientation_barrier_deriv(x, v0)
        gb = s * tet_det_grad_b(a, b, c, d)
        gc = s * tet_det_grad_c(a, b, c, d)
        gd = s * tet_det_grad_d(a, b, c, d)
        wp.atomic_add(grad_out, i0, -(gb + gc + gd))
        wp.atomic_add(grad_out, i1, gb)
        wp.atomic_add(grad_out, i2, gc)
        wp.atomic_add(grad_out, i3, gd)


@wp.kernel
def eval_tet_step_bound(
    # inputs:
    points: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    keep_fraction: float,
    det_floor: float,
    alpha_max: float,
    slot: int,
    # outputs:
    alpha_out: wp.array[float],
):
    """Lower the scalar ``alpha_out[slot]`` to a step that keeps every tet's det above a safe fraction.

    The bound is ``max(keep_fraction * det0, min(det_floor, det0))``: a det never falls below
    ``det_floor`` (it may only grow once there), which keeps it far above float32 round-off of the det
    (~1e-6 x edge^3).

    The det along ``points + s * direction`` is a cubic ``c0 + c1 s + c2 s^2 + c3 s^3``; the concave
    lower bound ``c0 + c1 s - |c2| s^2 - |c3| s^3`` is solved by bisection, so for every ``s`` in
    ``[0, alpha]`` the det stays ``>= keep_fraction * c0 > 0``: no tet crosses zero anywhere on the
    segment (not only at its end).  Only threads whose bound is below ``alpha_max`` touch the shared
    scalar (``wp.atomic_min``), so contention is small.  A tet already at ``det <= 0`` forces 0.
    """
    t = wp.tid()
    c0, c1, c2, c3 = tet_det_cubic(points, direction, tets, t)
    if c0 <= 0.0:
        wp.atomic_min(alpha_out, slot, 0.0)
        return
    target = wp.max(keep_fraction * c0, wp.min(det_floor, c0))
    s = cubic_lower_root(c0, c1, c2, c3, target, alpha_max)
    if s < alpha_max:
        wp.atomic_min(alpha_out, slot, s)


@wp.kernel
def eval_tet_step_bound_vertex(
    # inputs:
    points: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    keep_fraction: float,
    det_floor: float,
    alpha_max: float,
    # outputs:
    vertex_alpha_out: wp.array[float],
):
    """Per-vertex version of :func:`eval_tet_step_bound`.

    Each tet lowers ``vertex_alpha_out`` of its 4 vertices to its own bound.  Not a guarantee by itself
    (vertices then move by different fractions): the scaled direction must go through
    :func:`eval_tet_step_bound` again; it only keeps one bad tet from stopping every other vertex.
    """
    t = wp.tid()
    i0 = tets[t, 0]
    i1 = tets[t, 1]
    i2 = tets[t, 2]
    i3 = tets[t, 3]
    a = points[i0]
    pa = direction[i0]
    e1 = points[i1] - a
    e2 = points[i2] - a
    e3 = points[i3] - a
    f1 = direction[i1] - pa
    f2 = direction[i2] - pa
    f3 = direction[i3] - pa
    c0, c1, c2, c3 = det_cubic(e1, e2, e3, f1, f2, f3)
    s = float(0.0)
    if c0 > 0.0:
        target = wp.max(keep_fraction * c0, wp.min(det_floor, c0))
        s = cubic_lower_root(c0, c1, c2, c3, target, alpha_max)
    if s < alpha_max:
        wp.atomic_min(vertex_alpha_out, i0, s)
        wp.atomic_min(vertex_alpha_out, i1, s)
        wp.atomic_min(vertex_alpha_out, i2, s)
        wp.atomic_min(vertex_alpha_out, i3, s)


def launch_tet_step_bound_vertex(points: wp.array, direction: wp.array, tets: wp.array, keep_fraction: float,
                                 alpha_max: float, vertex_alpha_out: wp.array, *, det_floor: float = 0.0,
                                 device=None) -> None:
    """Per-vertex step bounds into ``vertex_alpha_out`` ((vertex_count,) float32, filled with ``alpha_max`` first)."""
    vertex_alpha_out.fill_(float(alpha_max))
    wp.launch(eval_tet_step_bound_vertex, dim=tets.shape[0],
              inputs=[points, direction, tets, float(keep_fraction), float(det_floor), float(alpha_max)],
              outputs=[vertex_alpha_out], device=device or points.device)


def launch_tet_det(points: wp.array, tets: wp.array, det_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_tet_det`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        tets: Vertex indices, shape (tet_count, 4), wp.int32.
        det_out: Output 6 x signed volume, shape (tet_count,), float32.
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_tet_det, dim=tets.shape[0], inputs=[points, tets], outputs=[det_out],
              device=device or points.device)


def launch_tet_barrier_energy(points: wp.array, tets: wp.array, v0: float, weight: float,
                              energy_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_tet_barrier_energy` (per-tet energy, shape (tet_count,), float32)."""
    wp.launch(eval_tet_barrier_energy, dim=tets.shape[0], inputs=[points, tets, float(v0), float(weight)],
              outputs=[energy_out], device=device or points.device)


def launch_tet_barrier_energy_grad(points: wp.array, tets: wp.array, v0: float, weight: float,
                                   energy_out: wp.array, grad_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_tet_barrier_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        tets: Vertex indices, shape (tet_count, 4), wp.int32.
        v0: Barrier activation threshold on the det (units of length^3).
        weight: Multiplier of the energy.
        energy_out: Per-tet energy, shape (tet_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3 (accumulated: zero it first).
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_tet_barrier_energy_grad, dim=tets.shape[0], inputs=[points, tets, float(v0), float(weight)],
              outputs=[energy_out, grad_out], device=device or points.device)


def launch_tet_step_bound(points: wp.array, direction: wp.array, tets: wp.array, keep_fraction: float,
                          alpha_max: float, alpha_out: wp.array, *, det_floor: float = 0.0, slot: int = 0,
                          fill: bool = True, device=None) -> None:
    """Compute the flip-free step bound into ``alpha_out[slot]`` (fills ``alpha_out`` with ``alpha_max`` first).

    Two CPU threads may bound two blocks of tets (``tets[lo:hi]`` views) into two slots of one
    ``alpha_out`` (filled once, ``fill=False`` for both): the step is the smaller slot.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3; every det must be > 0.
        direction: Search direction, shape (vertex_count,), wp.vec3.
        tets: Vertex indices, shape (tet_count, 4), wp.int32.
        keep_fraction: In [0, 1): each det stays >= ``keep_fraction`` x its current value on the segment.
        alpha_max: Largest step considered.
        alpha_out: Output, shape (>= slot + 1,), float32.
        det_floor: No det is lowered below this value (length^3); 0 disables the floor.
        slot: Element of ``alpha_out`` to lower.
        fill: Fill ``alpha_out`` with ``alpha_max`` first.
        device: Warp device; defaults to ``points.device``.
    """
    if fill:
        alpha_out.fill_(float(alpha_max))
    if tets.shape[0] == 0:
        return
    wp.launch(eval_tet_step_bound, dim=tets.shape[0],
              inputs=[points, direction, tets, float(keep_fraction), float(det_floor), float(alpha_max), int(slot)],
              outputs=[alpha_out], device=device or points.device)

"""Per-tet and per-triangle geometric ``@wp.func`` helpers shared by the kernels (warp + math only).

Orientation convention: for a tet ``(a, b, c, d)`` we use ``det[b - a, c - a, d - a]`` (six times the
signed volume), positive for the template's tets.  The paper's 4x4 homogeneous determinant with rows
``[x_i, y_i, z_i, 1]`` equals ``-det[b - a, c - a, d - a]``; its "right-hand rule" vertex ordering makes
the initial tets positive, which is exactly our ``tet_det > 0``.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def tet_det(a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3):
    """Return ``det[b - a, c - a, d - a]`` = 6 x signed volume [m^3]."""
    return wp.dot(b - a, wp.cross(c - a, d - a))


@wp.func
def tet_det_grad_b(a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3):
    """Return ``d tet_det / d b`` = ``(c - a) x (d - a)``."""
    return wp.cross(c - a, d - a)


@wp.func
def tet_det_grad_c(a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3):
    """Return ``d tet_det / d c`` = ``(d - a) x (b - a)``."""
    return wp.cross(d - a, b - a)


@wp.func
def tet_det_grad_d(a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3):
    """Return ``d tet_det / d d`` = ``(b - a) x (c - a)``."""
    return wp.cross(b - a, c - a)


@wp.func
def orientation_barrier(x: float, v0: float):
    """Return the barrier ``l(x) = -(x - v0)^2 log(x / v0)`` for ``0 < x < v0``, 0 above, +inf at ``x <= 0``."""
    if x <= 0.0:
        return wp.inf
    if x >= v0:
        return 0.0
    return -(x - v0) * (x - v0) * wp.log(x / v0)


@wp.func
def orientation_barrier_deriv(x: float, v0: float):
    """Return ``l'(x) = -2 (x - v0) log(x / v0) - (x - v0)^2 / x``; 0 above ``v0`` and (undefined) 0 at ``x <= 0``."""
    if x <= 0.0 or x >= v0:
        return 0.0
    r = x - v0
    return -2.0 * r * wp.log(x / v0) - r * r / x


@wp.func
def det_cubic(e1: wp.vec3, e2: wp.vec3, e3: wp.vec3, f1: wp.vec3, f2: wp.vec3, f3: wp.vec3):
    """Return ``(c0, c1, c2, c3)`` with ``det[e1 + s f1, e2 + s f2, e3 + s f3] = c0 + c1 s + c2 s^2 + c3 s^3``.

    Six cross products: the cofactor columns ``n_i`` of ``E`` and ``m_i`` of ``F`` give
    ``c1 = sum f_i . n_i`` and ``c2 = sum e_i . m_i``.
    """
    n1 = wp.cross(e2, e3)
    n2 = wp.cross(e3, e1)
    n3 = wp.cross(e1, e2)
    m1 = wp.cross(f2, f3)
    m2 = wp.cross(f3, f1)
    m3 = wp.cross(f1, f2)
    c0 = wp.dot(e1, n1)
    c1 = wp.dot(f1, n1) + wp.dot(f2, n2) + wp.dot(f3, n3)
    c2 = wp.dot(e1, m1) + wp.dot(e2, m2) + wp.dot(e3, m3)
    c3 = wp.dot(f1, m1)
    return c0, c1, c2, c3


@wp.func
def tet_det_cubic(points: wp.array[wp.vec3], direction: wp.array[wp.vec3], tets: wp.array2d[wp.int32], t: int):
    """:func:`det_cubic` of tet ``t`` moving along ``points + s * direction``: ``(c0, c1, c2, c3)``."""
    i0 = tets[t, 0]
    a = points[i0]
    pa = direction[i0]
    e1 = points[tets[t, 1]] - a
    e2 = points[tets[t, 2]] - a
    e3 = points[tets[t, 3]] - a
    f1 = direction[tets[t, 1]] - pa
    f2 = direction[tets[t, 2]] - pa
    f3 = direction[tets[t, 3]] - pa
    return det_cubic(e1, e2, e3, f1, f2, f3)


@wp.func
def cubic_lower_root(c0: float, c1: float, c2: float, c3: float, target: float, alpha_max: float):
    """Largest step ``t`` in ``[0, alpha_max]`` with ``c0 + c1 t - |c2| t^2 - |c3| t^3 >= target`` on all of [0, t].

    ``g(t) = c0 + c1 t - |c2| t^2 - |c3| t^3`` is a lower bound of the cubic ``c0 + c1 t + c2 t^2 + c3 t^3``
    for ``t >= 0`` and is concave, so ``g >= target`` holds on ``[0, t*]`` up to its first crossing
    ``t*``.  Requires ``c0 >= target`` (``c0 == target``: only directions that increase the det pass).  Bisection
    keeps the returned ``t`` on the safe side; 26 halvings reach float32 resolution of ``alpha_max`` (more
    only repeat the same ``mid``).
    """
    a2 = wp.abs(c2)
    a3 = wp.abs(c3)
    g_max = c0 + c1 * alpha_max - a2 * alpha_max * alpha_max - a3 * alpha_max * alpha_max * alpha_max
    # concave g: if g(0) > target and g(alpha_max) >= target then g >= target on the whole interval
    if g_max >= target and (c0 > target or c1 >= 0.0):
        return alpha_max
    lo = float(0.0)
    hi = alpha_max
    for _i in range(26):
        mid = 0.5 * (lo + hi)
        g = c0 + c1 * mid - a2 * mid * mid - a3 * mid * mid * mid
        if g >= target:
            lo = mid
        else:
            hi = mid
    return lo


@wp.func
def triangle_normal_raw(a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Return the unnormalised right-hand normal ``(b - a) x (c - a)`` (twice the area vector) [m^2]."""
    return wp.cross(b - a, c - a)

"""Self-intersecting triangle pairs of a surface, one thread per triangle (warp only; issue 13 speed).

The same predicate as the numpy reference :func:`nvmg_warp.quality._self_intersections_numpy`, in
float64: a pair ``i < j`` is tested when its bounding spheres and its axis-aligned boxes overlap (both
with the same ``1e-12`` slack), and counts when the closed triangles intersect or touch other than at
what they share -- no shared vertex: the exact triangle-triangle test (coplanar pairs by a 2-D
separating-axis test); one shared vertex: the edge of either opposite that vertex crosses the other;
a shared edge: the two are folded flat onto each other (unit normals' cosine below ``-1 + 1e-9``).

The candidates come from a float32 BVH of the triangles (``wp.mesh_query_aabb``) queried with each
triangle's box padded by a relative 1e-5 of the extent, a superset of the boxes that overlap in float64,
so the BVH loses no pair; every decision is the float64 one.  Pairs go to a buffer through an atomic
counter (re-launched with a larger buffer when it overflows) and are sorted on the host.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})

_F0 = wp.constant(wp.float64(0.0))
_F1 = wp.constant(wp.float64(1.0))
_TOL = wp.constant(wp.float64(1e-12))
_TINY = wp.constant(wp.float64(1e-300))
_FOLD = wp.constant(wp.float64(-1.0 + 1e-9))


@wp.func
def _seg_tri_hit(p0: wp.vec3d, p1: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, eps: wp.float64):
    """Closed segment [p0, p1] vs closed triangle abc (non-coplanar case): ``quality._seg_tri_hit``."""
    e1 = b - a
    e2 = c - a
    d = p1 - p0
    h = wp.cross(d, e2)
    det = wp.dot(e1, h)
    if not (wp.abs(det) > eps):
        return False
    inv = _F1 / det
    s = p0 - a
    u = wp.dot(s, h) * inv
    q = wp.cross(s, e1)
    v = wp.dot(d, q) * inv
    t = wp.dot(e2, q) * inv
    return u >= -_TOL and v >= -_TOL and u + v <= _F1 + _TOL and t >= -_TOL and t <= _F1 + _TOL


@wp.func
def _axis_separates(axis: wp.vec3d, a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d,
                    b2: wp.vec3d, eps: wp.float64):
    pa0 = wp.dot(a0, axis)
    pa1 = wp.dot(a1, axis)
    pa2 = wp.dot(a2, axis)
    pb0 = wp.dot(b0, axis)
    pb1 = wp.dot(b1, axis)
    pb2 = wp.dot(b2, axis)
    amax = wp.max(wp.max(pa0, pa1), pa2)
    amin = wp.min(wp.min(pa0, pa1), pa2)
    bmax = wp.max(wp.max(pb0, pb1), pb2)
    bmin = wp.min(wp.min(pb0, pb1), pb2)
    return amax < bmin - eps or bmax < amin - eps


@wp.func
def _coplanar_overlap(a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d, b2: wp.vec3d,
                      eps: wp.float64):
    """Coplanar triangles overlap or touch (2-D separating axes on the six edge normals)."""
    n = wp.cross(a1 - a0, a2 - a0)
    if _axis_separates(wp.cross(n, a1 - a0), a0, a1, a2, b0, b1, b2, eps):
        return False
    if _axis_separates(wp.cross(n, a2 - a1), a0, a1, a2, b0, b1, b2, eps):
        return False
    if _axis_separates(wp.cross(n, a0 - a2), a0, a1, a2, b0, b1, b2, eps):
        return False
    if _axis_separates(wp.cross(n, b1 - b0), a0, a1, a2, b0, b1, b2, eps):
        return False
    if _axis_separates(wp.cross(n, b2 - b1), a0, a1, a2, b0, b1, b2, eps):
        return False
    if _axis_separates(wp.cross(n, b0 - b2), a0, a1, a2, b0, b1, b2, eps):
        return False
    return True


@wp.func
def _absmax(a: wp.vec3d):
    return wp.max(wp.max(wp.abs(a[0]), wp.abs(a[1])), wp.abs(a[2]))


@wp.func
def _all_same_side(d0: wp.float64, d1: wp.float64, d2: wp.float64, tol: wp.float64):
    return (d0 > tol and d1 > tol and d2 > tol) or (d0 < -tol and d1 < -tol and d2 < -tol)


@wp.func
def _tri_tri(a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d, b2: wp.vec3d):
    """Closed triangles intersect or touch: ``quality._tri_tri_intersect`` for one pair."""
    scale = wp.max(wp.max(wp.max(_absmax(a0), _absmax(a1)), _absmax(a2)),
                   wp.max(wp.max(_absmax(b0), _absmax(b1)), _absmax(b2))) + wp.float64(1e-30)
    eps = _TOL * scale
    na = wp.cross(a1 - a0, a2 - a0)
    db0 = wp.dot(b0 - a0, na)
    db1 = wp.dot(b1 - a0, na)
    db2 = wp.dot(b2 - a0, na)
    nb = wp.cross(b1 - b0, b2 - b0)
    da0 = wp.dot(a0 - b0, nb)
    da1 = wp.dot(a1 - b0, nb)
    da2 = wp.dot(a2 - b0, nb)
    tol_b = _TOL * wp.length(na) * scale
    tol_a = _TOL * wp.length(nb) * scale
    if _all_same_side(db0, db1, db2, tol_b) or _all_same_side(da0, da1, da2, tol_a):
        return False
    if wp.abs(db0) <= tol_b and wp.abs(db1) <= tol_b and wp.abs(db2) <= tol_b:
        return _coplanar_overlap(a0, a1, a2, b0, b1, b2, eps)
    if _seg_tri_hit(a0, a1, b0, b1, b2, _TINY) or _seg_tri_hit(a1, a2, b0, b1, b2, _TINY) \
            or _seg_tri_hit(a2, a0, b0, b1, b2, _TINY):
        return True
    return _seg_tri_hit(b0, b1, a0, a1, a2, _TINY) or _seg_tri_hit(b1, b2, a0, a1, a2, _TINY) \
        or _seg_tri_hit(b2, b0, a0, a1, a2, _TINY)


@wp.func
def _unit(n: wp.vec3d):
    ln = wp.length(n)
    if ln > _F0:
        return n / ln
    return wp.vec3d(_F0, _F0, _F0)


@wp.func
def _pair_hit(p: wp.array(dtype=wp.vec3d), fi: wp.vec3i, fj: wp.vec3i):
    a0 = p[fi[0]]
    a1 = p[fi[1]]
    a2 = p[fi[2]]
    b0 = p[fj[0]]
    b1 = p[fj[1]]
    b2 = p[fj[2]]
    nshared = int(0)
    sa = int(-1)
    sb = int(-1)
    for k in range(3):
        if fi[k] == fj[0] or fi[k] == fj[1] or fi[k] == fj[2]:
            nshared += 1
            if sa < 0:
                sa = k
    for m in range(3):
        if sb < 0:
            if fj[m] == fi[0] or fj[m] == fi[1] or fj[m] == fi[2]:
                sb = m
    if nshared == 0:
        return _tri_tri(a0, a1, a2, b0, b1, b2)
    if nshared == 1:
        # the edge opposite the shared vertex of either triangle crosses the other
        x1 = p[fi[(sa + 1) % 3]]
        x2 = p[fi[(sa + 2) % 3]]
        y1 = p[fj[(sb + 1) % 3]]
        y2 = p[fj[(sb + 2) % 3]]
        return _seg_tri_hit(x1, x2, b0, b1, b2, _TINY) or _seg_tri_hit(y1, y2, a0, a1, a2, _TINY)
    if nshared == 2:
        ua = _unit(wp.cross(a1 - a0, a2 - a0))
        ub = _unit(wp.cross(b1 - b0, b2 - b0))
        return wp.dot(ua, ub) < _FOLD
    return False


@wp.kernel
def self_intersection_kernel(bvh: wp.uint64, p: wp.array(dtype=wp.vec3d), faces: wp.array(dtype=wp.vec3i),
                             cen: wp.array(dtype=wp.vec3d), rad: wp.array(dtype=wp.float64),
                             lo: wp.array(dtype=wp.vec3d), hi: wp.array(dtype=wp.vec3d),
                             qlo: wp.array(dtype=wp.vec3), qhi: wp.array(dtype=wp.vec3),
                             count: wp.array(dtype=wp.int32), pairs: wp.array(dtype=wp.vec2i)):
    """Triangle ``i``: every ``j > i`` whose box the BVH lists, prefiltered and tested; hits appended to ``pairs``."""
    i = wp.tid()
    query = wp.mesh_query_aabb(bvh, qlo[i], qhi[i])
    j = int(0)
    while wp.mesh_query_aabb_next(query, j):
        if j > i:
            # the numpy reference's two prefilters, in float64
            if wp.length(cen[i] - cen[j]) <= rad[i] + rad[j] + _TOL:
                li = lo[i]
                hj = hi[j]
                lj = lo[j]
                hii = hi[i]
                if (li[0] <= hj[0] + _TOL and li[1] <= hj[1] + _TOL and li[2] <= hj[2] + _TOL
                        and lj[0] <= hii[0] + _TOL and lj[1] <= hii[1] + _TOL and lj[2] <= hii[2] + _TOL):
                    if _pair_hit(p, faces[i], faces[j]):
                        k = wp.atomic_add(count, 0, 1)
                        if k < pairs.shape[0]:
                            pairs[k] = wp.vec2i(i, j)


def self_intersection_pairs(points: np.ndarray, faces: np.ndarray, cen: np.ndarray, rad: np.ndarray,
                            lo: np.ndarray, hi: np.ndarray, *, device="cpu", capacity: int = 1024) -> np.ndarray:
    """Pairs ``i < j`` of triangles of ``(points, faces)`` that intersect or touch, (k, 2) int64, sorted.

    ``cen``, ``rad``, ``lo``, ``hi``: each triangle's vertex mean, largest vertex distance from it and box
    corners (float64, as the numpy reference computes them, so both prefilter alike).
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.ascontiguousarray(np.asarray(faces, dtype=np.int32))
    c0 = 0.5 * (p.min(axis=0) + p.max(axis=0)) if len(p) else np.zeros(3)
    ext = float(np.ptp(p, axis=0).max()) if len(p) else 1.0
    pad = 1e-5 * (ext + float(np.abs(c0).max()) + 1e-30)
    dev = wp.get_device(device)
    bvh_p = wp.array((p - c0).astype(np.float32), dtype=wp.vec3, device=dev)
    bvh_i = wp.array(f.ravel(), dtype=wp.int32, device=dev)
    mesh = wp.Mesh(points=bvh_p, indices=bvh_i)
    args = [mesh.id, wp.array(p, dtype=wp.vec3d, device=dev), wp.array(f, dtype=wp.vec3i, device=dev),
            wp.array(cen, dtype=wp.vec3d, device=dev), wp.array(rad, dtype=wp.float64, device=dev),
            wp.array(lo, dtype=wp.vec3d, device=dev), wp.array(hi, dtype=wp.vec3d, device=dev),
            wp.array((lo - c0 - pad).astype(np.float32), dtype=wp.vec3, device=dev),
            wp.array((hi - c0 + pad).astype(np.float32), dtype=wp.vec3, device=dev)]
    cap = max(int(capacity), 16)
    while True:
        count = wp.zeros(1, dtype=wp.int32, device=dev)
        pairs = wp.zeros(cap, dtype=wp.vec2i, device=dev)
        wp.launch(self_intersection_kernel, dim=len(f), inputs=args, outputs=[count, pairs], device=dev)
        n = int(count.numpy()[0])
        if n <= cap:
            break
        cap = n
    out = pairs.numpy()[:n].astype(np.int64).reshape(-1, 2)
    if len(out) > 1:
        out = out[np.lexsort((out[:, 1], out[:, 0]))]
    return out

"""Aspect ratio and smallest dihedral angle of tets, float64, one thread per tet (warp only).

The quality-kept snap (:func:`nvmg_warp.optim._quality_snap`) measures the tets touching the surface
after every round; this is :func:`nvmg_warp.optim._tet_quality_numpy` (the same measures as
:func:`nvmg_warp.quality.tet_aspect_ratio` / ``dihedral_angles``) as a kernel reading the float32
positions straight from the optimiser's array, every product in float64.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

_F0 = wp.constant(wp.float64(0.0))


@wp.func
def _d(v: wp.vec3):
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.func
def _face_n(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d):
    return wp.cross(b - a, c - a)


@wp.func
def _face_normals(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d, p3: wp.vec3d):
    """A tet's four outward area normals (float64), faces as ``TET_FACES``: (1,2,3), (0,3,2), (0,1,3), (0,2,1)."""
    return _face_n(p1, p2, p3), _face_n(p0, p3, p2), _face_n(p0, p1, p3), _face_n(p0, p2, p1)


@wp.func
def _longest_edge_sq(p0: wp.vec3d, p1: wp.vec3d, p2: wp.vec3d, p3: wp.vec3d):
    """Squared length of a tet's longest edge (float64)."""
    h2 = wp.length_sq(p1 - p0)
    h2 = wp.max(h2, wp.length_sq(p2 - p0))
    h2 = wp.max(h2, wp.length_sq(p3 - p0))
    h2 = wp.max(h2, wp.length_sq(p2 - p1))
    h2 = wp.max(h2, wp.length_sq(p3 - p1))
    return wp.max(h2, wp.length_sq(p3 - p2))


@wp.kernel
def tet_quality_kernel(x: wp.array(dtype=wp.vec3), tets: wp.array(dtype=wp.vec4i),
                       aspect: wp.array(dtype=wp.float64), min_cos: wp.array(dtype=wp.float64)):
    """Tet ``t``: aspect ratio and the cosine of its smallest dihedral angle.

    ``aspect[t]`` = h_max / (2 sqrt(6) r_in) (inf if flat); ``min_cos[t]`` = the largest cosine of a dihedral
    angle (that of the smallest angle; 2 where a face is degenerate).
    """
    t = wp.tid()
    q = tets[t]
    p0 = _d(x[q[0]])
    p1 = _d(x[q[1]])
    p2 = _d(x[q[2]])
    p3 = _d(x[q[3]])
    n0, n1, n2, n3 = _face_normals(p0, p1, p2, p3)
    l0 = wp.length(n0)
    l1 = wp.length(n1)
    l2 = wp.length(n2)
    l3 = wp.length(n3)
    vol = wp.abs(wp.dot(p1 - p0, wp.cross(p2 - p0, p3 - p0))) / wp.float64(6.0)
    h2 = _longest_edge_sq(p0, p1, p2, p3)
    rin = wp.float64(3.0) * vol / (wp.float64(0.5) * (((l0 + l1) + l2) + l3))
    if rin > _F0:
        aspect[t] = wp.sqrt(h2) / (wp.float64(2.0) * wp.sqrt(wp.float64(6.0)) * rin)
    else:
        aspect[t] = wp.float64(1.0e300) * wp.float64(1.0e300)  # inf
    if l0 > _F0 and l1 > _F0 and l2 > _F0 and l3 > _F0:
        u0 = n0 / l0
        u1 = n1 / l1
        u2 = n2 / l2
        u3 = n3 / l3
        c = wp.float64(-1.0)
        c = wp.max(c, -wp.dot(u0, u1))
        c = wp.max(c, -wp.dot(u0, u2))
        c = wp.max(c, -wp.dot(u0, u3))
        c = wp.max(c, -wp.dot(u1, u2))
        c = wp.max(c, -wp.dot(u1, u3))
        c = wp.max(c, -wp.dot(u2, u3))
        min_cos[t] = c
    else:
        min_cos[t] = wp.float64(2.0)


def launch_tet_quality(x: wp.array, tets: wp.array, aspect: wp.array, min_cos: wp.array) -> None:
    """Fill ``aspect`` and ``min_cos`` (T,) float64 for ``tets`` (T,) vec4i of ``x`` (V,) vec3."""
    wp.launch(tet_quality_kernel, dim=tets.shape[0], inputs=[x, tets], outputs=[aspect, min_cos], device=x.device)


@wp.func
def _angle(u: wp.vec3d, v: wp.vec3d):
    """Interior dihedral angle [deg] between outward unit face normals ``u`` and ``v``."""
    c = wp.clamp(-wp.dot(u, v), wp.float64(-1.0), wp.float64(1.0))
    return wp.acos(c) * wp.float64(57.29577951308232)


@wp.kernel
def tet_report_kernel(p: wp.array(dtype=wp.vec3d), tets: wp.array(dtype=wp.vec4i),
                      volume: wp.array(dtype=wp.float64), hmax: wp.array(dtype=wp.float64),
                      aspect: wp.array(dtype=wp.float64), dih: wp.array(dtype=wp.float64, ndim=2)):
    """Tet ``t`` of float64 points: signed volume, longest edge, aspect ratio, and the dihedral angles' min, max, sum.

    The measures of ``quality.signed_volumes``, ``tet_aspect_ratio`` and ``dihedral_angles`` (normals turned
    outward for negative tets); a degenerate face gives NaN angles as there.
    """
    t = wp.tid()
    q = tets[t]
    p0 = p[q[0]]
    p1 = p[q[1]]
    p2 = p[q[2]]
    p3 = p[q[3]]
    det = wp.dot(p1 - p0, wp.cross(p2 - p0, p3 - p0))
    vol = det / wp.float64(6.0)
    volume[t] = vol
    h2 = _longest_edge_sq(p0, p1, p2, p3)
    h = wp.sqrt(h2)
    hmax[t] = h
    n0, n1, n2, n3 = _face_normals(p0, p1, p2, p3)
    l0 = wp.length(n0)
    l1 = wp.length(n1)
    l2 = wp.length(n2)
    l3 = wp.length(n3)
    area = wp.float64(0.5) * (((l0 + l1) + l2) + l3)
    rin = wp.float64(3.0) * wp.abs(vol) / area
    if rin > _F0:
        aspect[t] = h / (wp.float64(2.0) * wp.sqrt(wp.float64(6.0)) * rin)
    else:
        aspect[t] = wp.float64(1.0e300) * wp.float64(1.0e300)  # inf
    if l0 > _F0 and l1 > _F0 and l2 > _F0 and l3 > _F0:
        s = wp.float64(1.0)
        if det < _F0:
            s = wp.float64(-1.0)
        u0 = n0 * (s / l0)
        u1 = n1 * (s / l1)
        u2 = n2 * (s / l2)
        u3 = n3 * (s / l3)
        a01 = _angle(u0, u1)
        a02 = _angle(u0, u2)
        a03 = _angle(u0, u3)
        a12 = _angle(u1, u2)
        a13 = _angle(u1, u3)
        a23 = _angle(u2, u3)
        dih[t, 0] = wp.min(wp.min(wp.min(a01, a02), wp.min(a03, a12)), wp.min(a13, a23))
        dih[t, 1] = wp.max(wp.max(wp.max(a01, a02), wp.max(a03, a12)), wp.max(a13, a23))
        dih[t, 2] = a01 + a02 + a03 + a12 + a13 + a23
    else:
        nan = wp.float64(0.0) * (wp.float64(1.0e300) * wp.float64(1.0e300))
        dih[t, 0] = nan
        dih[t, 1] = nan
        dih[t, 2] = nan


def tet_report_measures(points, tets, device="cpu"):
    """``(signed volume, h_max, aspect ratio, dihedral (T, 3): min, max, sum [deg])`` of every tet, float64 numpy."""
    import numpy as np

    dev = wp.get_device(device)
    T = len(tets)
    p = wp.array(np.ascontiguousarray(points, dtype=np.float64), dtype=wp.vec3d, device=dev)
    t = wp.array(np.ascontiguousarray(tets, dtype=np.int32).reshape(-1, 4), dtype=wp.vec4i, device=dev)
    vol = wp.empty(T, dtype=wp.float64, device=dev)
    hmax = wp.empty(T, dtype=wp.float64, device=dev)
    ar = wp.empty(T, dtype=wp.float64, device=dev)
    dih = wp.empty((T, 3), dtype=wp.float64, device=dev)
    if T:
        wp.launch(tet_report_kernel, dim=T, inputs=[p, t], outputs=[vol, hmax, ar, dih], device=dev)
    return vol.numpy().copy(), hmax.numpy().copy(), ar.numpy().copy(), dih.numpy().copy()

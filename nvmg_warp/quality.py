"""Mesh quality metrics (paper appendix B) and the :class:`QualityReport`, vectorised numpy float64.

Definitions:
- triangle aspect ratio ``R / (2 r)`` (circumradius over twice the inradius; 1 for equilateral);
- tet aspect ratio ``h_max / (2 sqrt(6) r_in)`` (longest edge over the inradius, normalised so the
  regular tet gives 1);
- dihedral angles between the faces meeting at each of a tet's six edges;
- Chamfer distance: the mean of the two mean point-to-surface distances between two surfaces,
  by exact closest points from uniform surface samples (unsigned, not squared).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

import numpy as np

from .mesh import TET_EDGES, TET_FACES, TetMesh, row_keys, signed_volumes

#: |volume| below ``DEGENERATE_REL * h_max^3`` counts as degenerate (a regular tet has 0.118 h^3).
DEGENERATE_REL = 1e-6
#: Quantiles reported for every distribution.
PERCENTILES = (1, 5, 25, 75, 95, 99)


# --------------------------------------------------------------------------- per-cell measures


def tri_aspect_ratio(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle aspect ratio R/(2r), shape (F,), float64; ``inf`` for a zero-area triangle."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces)
    a = np.linalg.norm(p[f[:, 1]] - p[f[:, 2]], axis=1)
    b = np.linalg.norm(p[f[:, 2]] - p[f[:, 0]], axis=1)
    c = np.linalg.norm(p[f[:, 0]] - p[f[:, 1]], axis=1)
    s = (a + b + c) / 2
    # R/(2r) = abc / (8 (s-a)(s-b)(s-c)), from R = abc/(4A), r = A/s, A^2 = s(s-a)(s-b)(s-c)
    den = 8.0 * (s - a) * (s - b) * (s - c)
    with np.errstate(divide="ignore", invalid="ignore"):
        ar = np.where(den > 0, a * b * c / np.where(den > 0, den, 1.0), np.inf)
    return ar


def tet_aspect_ratio(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Tet aspect ratio h_max / (2 sqrt(6) r_in), shape (T,), float64; ``inf`` when degenerate.

    The inradius is ``3 |V| / (sum of face areas)``; the measure is orientation-blind (inverted
    tets are counted separately).
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets)
    e = p[t[:, TET_EDGES[:, 1]]] - p[t[:, TET_EDGES[:, 0]]]  # (T, 6, 3)
    hmax = np.linalg.norm(e, axis=2).max(axis=1)
    fv = p[t[:, TET_FACES]]  # (T, 4, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(fv[:, :, 1] - fv[:, :, 0], fv[:, :, 2] - fv[:, :, 0]), axis=2).sum(axis=1)
    vol = np.abs(signed_volumes(p, t))
    with np.errstate(divide="ignore", invalid="ignore"):
        rin = 3.0 * vol / area
        ar = np.where(rin > 0, hmax / (2.0 * np.sqrt(6.0) * np.where(rin > 0, rin, 1.0)), np.inf)
    return ar


def dihedral_angles(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Interior dihedral angles [deg], shape (T, 6), float64, one per edge in ``TET_EDGES`` order."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets)
    fv = p[t[:, TET_FACES]]
    n = np.cross(fv[:, :, 1] - fv[:, :, 0], fv[:, :, 2] - fv[:, :, 0])  # outward for positive tets
    vol = signed_volumes(p, t)
    n = n * np.where(vol < 0, -1.0, 1.0)[:, None, None]
    nn = np.linalg.norm(n, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / nn
    # Edge (i, j) is shared by the faces opposite the two other vertices k, l.
    out = np.zeros((len(t), 6))
    for e, (i, j) in enumerate(TET_EDGES):
        k, m = [x for x in range(4) if x not in (i, j)]
        cosang = np.clip(-np.einsum("ij,ij->i", n[:, k], n[:, m]), -1.0, 1.0)
        out[:, e] = np.degrees(np.arccos(cosang))
    return out


def face_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals of triangles by the right-hand rule, shape (F, 3); zero for degenerate faces."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces)
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def flipped_triangles(points: np.ndarray, faces: np.ndarray, template_points: np.ndarray) -> np.ndarray:
    """Mask of surface triangles whose normal turned by more than 90° from the template's, (F,) bool."""
    return np.einsum("ij,ij->i", face_normals(points, faces), face_normals(template_points, faces)) < 0


# --------------------------------------------------------------------------- surface topology


def edge_face_incidence(faces: np.ndarray):
    """Undirected edges of a triangle mesh and how often each appears.

    Returns:
        ``(edges (E,2) int64 sorted rows, counts (E,), inverse (3F,))`` where ``inverse`` maps each
        directed half-edge ``(f, k) -> edge`` in the order ``faces[:, [0,1]], [1,2], [2,0]``.
    """
    f = np.asarray(faces, dtype=np.int64)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(he, axis=1)
    _, first, inverse, counts = np.unique(row_keys(key), return_index=True, return_inverse=True,
                                          return_counts=True)
    return key[first], counts, inverse.ravel()


def surface_topology(faces: np.ndarray, vertex_count: int | None = None) -> dict:
    """Watertightness, orientation and manifoldness of a triangle mesh.

    Returns:
        dict with ``watertight`` (every edge in exactly two faces), ``consistently_oriented`` (the
        two faces of each such edge traverse it in opposite directions), ``edge_manifold`` (no edge
        in more than two faces), ``vertex_manifold`` (the faces around each vertex form one fan),
        ``manifold`` (edge and vertex manifold), ``euler_characteristic`` (V - E + F over used
        vertices), ``boundary_edges``, ``nonmanifold_edges``, ``nonmanifold_vertices``, ``components``.
    """
    from .surface import connected_components  # numpy: no scipy import on the mesh path

    f = np.asarray(faces, dtype=np.int64)
    nf = len(f)
    edges, counts, inv = edge_face_incidence(f)
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    face_of = np.tile(np.arange(nf), 3)
    forward = he[:, 0] < he[:, 1]
    # orientation: each interior edge must be used once forward, once backward
    fwd_count = np.bincount(inv, weights=forward, minlength=len(edges))
    two = counts == 2
    oriented = bool(np.all(fwd_count[two] == 1))
    used = np.unique(f)
    # vertex manifoldness: nodes are (vertex, face) incidences; faces sharing an edge at a vertex link
    # pair every half-edge with the first half-edge of its edge group (vectorised)
    order = np.argsort(inv, kind="stable")
    inv_s = inv[order]
    is_start = np.r_[True, inv_s[1:] != inv_s[:-1]]
    starts = np.flatnonzero(is_start)
    group = np.cumsum(is_start) - 1
    first = order[starts[group]]
    pair_a, pair_b = first[~is_start], order[~is_start]
    # node id for (vertex, face): index into corners array (3F)
    corners_v = f.ravel()
    corners_f = np.repeat(np.arange(nf), 3)
    node_key = corners_v * nf + corners_f
    uniq_nodes, node_inv = np.unique(node_key, return_inverse=True)
    rows, cols = [], []
    if len(pair_a):
        pa, pb = pair_a, pair_b
        for endpoint in (0, 1):
            v = he[pa, endpoint]
            na = np.searchsorted(uniq_nodes, v * nf + face_of[pa])
            nb = np.searchsorted(uniq_nodes, v * nf + face_of[pb])
            rows.append(na)
            cols.append(nb)
    n_nodes = len(uniq_nodes)
    r_ = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    c_ = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    _, labels = connected_components(n_nodes, r_, c_)
    node_vertex = uniq_nodes // nf
    fan_keys = np.unique(node_vertex * (int(labels.max()) + 1) + labels)
    fans_per_vertex = np.bincount(fan_keys // (int(labels.max()) + 1),
                                  minlength=int(node_vertex.max()) + 1)[used]
    nonmanifold_v = int((fans_per_vertex > 1).sum())
    # connected components of faces via shared edges
    comp_rows, comp_cols = face_of[pair_a], face_of[pair_b]
    ncomp = connected_components(nf, comp_rows, comp_cols)[0] if nf else 0
    edge_manifold = bool(np.all(counts <= 2))
    return {
        "watertight": bool(np.all(counts == 2)) and nf > 0,
        "consistently_oriented": oriented,
        "edge_manifold": edge_manifold,
        "vertex_manifold": nonmanifold_v == 0,
        "manifold": edge_manifold and nonmanifold_v == 0,
        "euler_characteristic": int(len(used) - len(edges) + nf),
        "boundary_edges": int((counts == 1).sum()),
        "nonmanifold_edges": int((counts > 2).sum()),
        "nonmanifold_vertices": nonmanifold_v,
        "components": int(ncomp),
    }


# --------------------------------------------------------------------------- self-intersections


def _seg_tri_hit(p0, p1, a, b, c, eps):
    """Closed segment [p0, p1] vs closed triangle abc (non-coplanar case), vectorised (N,3)."""
    e1, e2 = b - a, c - a
    d = p1 - p0
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    ok = np.abs(det) > eps
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = p0 - a
    u = np.einsum("ij,ij->i", s, h) * inv
    q = np.cross(s, e1)
    v = np.einsum("ij,ij->i", d, q) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    tol = 1e-12
    return ok & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol) & (t >= -tol) & (t <= 1 + tol)


def _coplanar_overlap(A, B, eps):
    """Coplanar triangles (N,3,3) pairs: True when they overlap or touch (2-D SAT on edge normals)."""
    n = np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0])
    hit = np.ones(len(A), dtype=bool)
    for T in (A, B):
        for k in range(3):
            e = T[:, (k + 1) % 3] - T[:, k]
            axis = np.cross(n, e)
            pa = np.einsum("nij,nj->ni", A, axis)
            pb = np.einsum("nij,nj->ni", B, axis)
            sep = (pa.max(1) < pb.min(1) - eps) | (pb.max(1) < pa.min(1) - eps)
            hit &= ~sep
    return hit


def _tri_tri_intersect(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Do closed triangles A[i] and B[i] intersect or touch? (N,3,3) each -> (N,) bool."""
    scale = np.maximum(np.abs(A).max(axis=(1, 2)), np.abs(B).max(axis=(1, 2))) + 1e-30
    eps = 1e-12 * scale
    nA = np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0])
    dB = np.einsum("nij,nj->ni", B - A[:, :1], nA)
    nB = np.cross(B[:, 1] - B[:, 0], B[:, 2] - B[:, 0])
    dA = np.einsum("nij,nj->ni", A - B[:, :1], nB)
    tolB = 1e-12 * np.linalg.norm(nA, axis=1)[:, None] * scale[:, None]
    tolA = 1e-12 * np.linalg.norm(nB, axis=1)[:, None] * scale[:, None]
    sepB = (dB > tolB).all(1) | (dB < -tolB).all(1)
    sepA = (dA > tolA).all(1) | (dA < -tolA).all(1)
    cand = ~(sepA | sepB)
    coplanar = (np.abs(dB) <= tolB).all(1)
    hit = np.zeros(len(A), dtype=bool)
    cp = cand & coplanar
    if cp.any():
        hit[cp] = _coplanar_overlap(A[cp], B[cp], eps[cp])
    ncp = cand & ~coplanar
    if ncp.any():
        a3, b3 = A[ncp], B[ncp]
        h = np.zeros(len(a3), dtype=bool)
        for X, Y in ((a3, b3), (b3, a3)):
            for k in range(3):
                h |= _seg_tri_hit(X[:, k], X[:, (k + 1) % 3], Y[:, 0], Y[:, 1], Y[:, 2], eps[ncp] * 0 + 1e-300)
        hit[ncp] = h
    return hit


def _candidate_pairs(cen: np.ndarray, rad: np.ndarray) -> np.ndarray:
    # Bounding-sphere overlaps. Small triangles (radius <= 2x median) pair through one fixed-radius
    # query; the few large ones query individually, so one big triangle cannot blow the radius up.
    small = np.flatnonzero(rad <= 1.5 * float(np.median(rad)))
    large = np.flatnonzero(rad > 1.5 * float(np.median(rad)))
    r0 = float(rad[small].max()) + 1e-15 if len(small) else 0.0
    out = []
    if len(small) > 1:
        from .surface import close_pairs  # numpy grid hash: no scipy import on the mesh path

        out.append(small[close_pairs(cen[small], 2.0 * r0)])
        for li in large:
            h = small[np.flatnonzero(np.linalg.norm(cen[small] - cen[li], axis=1) <= float(rad[li]) + r0)]
            if len(h):
                out.append(np.stack([np.minimum(h, li), np.maximum(h, li)], axis=1))
    if len(large) > 1:
        a, b = np.triu_indices(len(large), 1)
        out.append(np.stack([large[a], large[b]], axis=1))
    if not out:
        return np.zeros((0, 2), dtype=np.int64)
    return np.concatenate(out).astype(np.int64)


#: :func:`self_intersections` runs the Warp kernel (``kernels.selfint``, float64, about 10x faster on a CPU)
#: from this many triangles on; below, and where Warp cannot start, the numpy reference.
SELF_INTERSECTION_KERNEL_MIN_FACES = 256


def self_intersections(points: np.ndarray, faces: np.ndarray, *, method: str = "auto") -> np.ndarray:
    """Pairs of surface triangles that intersect or touch, other than at what they share.

    Candidate pairs are the triangles whose bounding spheres and boxes overlap; each is tested exactly
    (closed triangles, so touching counts). Triangles sharing an edge intersect only when folded onto
    each other (coplanar on the same side); triangles sharing one vertex are tested with their opposite
    edges.  ``method``: ``"warp"`` (``kernels.selfint``: one CPU thread per triangle over a BVH, the same
    float64 predicate), ``"numpy"`` (the reference: a grid hash and vectorised tests) or ``"auto"`` (Warp
    from :data:`SELF_INTERSECTION_KERNEL_MIN_FACES` triangles on).

    Returns:
        (k, 2) int64 array of face index pairs ``i < j``, sorted (rows in lexicographic order).
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    if method not in ("auto", "warp", "numpy"):
        raise ValueError(f"self_intersections: method must be 'auto', 'warp' or 'numpy', got {method!r}")
    tri = p[f]
    cen = tri.mean(axis=1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(axis=1)
    if method == "warp" or (method == "auto" and len(f) >= SELF_INTERSECTION_KERNEL_MIN_FACES):
        from ._warp import init_warp

        init_warp()
        from .kernels.selfint import self_intersection_pairs

        return self_intersection_pairs(p, f, cen, rad, tri.min(axis=1), tri.max(axis=1))
    out = _self_intersections_numpy(p, f, tri, cen, rad)
    return out[np.lexsort((out[:, 1], out[:, 0]))] if len(out) > 1 else out


def _self_intersections_numpy(p, f, tri, cen, rad) -> np.ndarray:
    """The numpy reference of :func:`self_intersections` (rows in candidate order)."""
    pairs = _candidate_pairs(cen, rad)
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(cen[i] - cen[j], axis=1) <= rad[i] + rad[j] + 1e-12
    i, j = i[near], j[near]
    tlo, thi = tri.min(axis=1), tri.max(axis=1)
    near = ((tlo[i] <= thi[j] + 1e-12) & (tlo[j] <= thi[i] + 1e-12)).all(axis=1)
    i, j = i[near], j[near]
    fi, fj = f[i], f[j]
    shared = (fi[:, :, None] == fj[:, None, :])  # (N, 3, 3)
    nshared = shared.any(2).sum(1)
    hit = np.zeros(len(i), dtype=bool)
    m0 = nshared == 0
    if m0.any():
        hit[m0] = _tri_tri_intersect(tri[i[m0]], tri[j[m0]])
    m1 = nshared == 1
    if m1.any():
        # Shared vertex s: they intersect elsewhere iff the edge of one opposite s crosses the other.
        ia, ja = i[m1], j[m1]
        sa = np.argmax(shared[m1].any(2), axis=1)
        sb = np.argmax(shared[m1].any(1), axis=1)
        A, B = tri[ia], tri[ja]
        r_ = np.arange(len(ia))
        a1, a2 = A[r_, (sa + 1) % 3], A[r_, (sa + 2) % 3]
        b1, b2 = B[r_, (sb + 1) % 3], B[r_, (sb + 2) % 3]
        h = _seg_tri_hit(a1, a2, B[:, 0], B[:, 1], B[:, 2], 1e-300)
        h |= _seg_tri_hit(b1, b2, A[:, 0], A[:, 1], A[:, 2], 1e-300)
        hit[m1] = h
    m2 = nshared == 2
    if m2.any():
        # Shared edge: folded flat onto each other when the normals are opposite (angle ~ 0).
        na = face_normals(p, fi[m2])
        nb = face_normals(p, fj[m2])
        hit[m2] = np.einsum("ij,ij->i", na, nb) < -1 + 1e-9
    return np.stack([i[hit], j[hit]], axis=1)


# --------------------------------------------------------------------------- Chamfer distance


def sample_surface(points: np.ndarray, faces: np.ndarray, n: int, *, seed: int = 0,
                   return_faces: bool = False):
    """``n`` area-uniform random points on a triangle mesh, shape (n, 3), float64.

    With ``return_faces`` also the index of the face of each point, (n,) int64.
    """
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]]), axis=1)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(f), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = p[f[idx]]
    out = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    return (out, idx) if return_faces else out


def _closest_distance(query: np.ndarray, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    try:
        from .closest import SurfaceClosestPoint
    except ImportError:  # pragma: no cover - optional fast path
        SurfaceClosestPoint = None
    if SurfaceClosestPoint is not None:
        cp = SurfaceClosestPoint(points, faces)(query)
    else:  # pragma: no cover
        import trimesh

        cp, _, _ = trimesh.proximity.closest_point(trimesh.Trimesh(points, faces, process=False), query)
    return np.linalg.norm(np.asarray(cp) - query, axis=1)


def buried_faces(points: np.ndarray, faces: np.ndarray, *, offset: float = 1e-4) -> np.ndarray:
    """Faces of a surface that lie buried inside other parts of it, (F,) bool.

    A face inside another part (overlapping convex pieces, self-intersecting unions) has solid on
    both sides: the generalized winding number is above 0.5 just off either side of it, while a
    face of the outer surface has outside space (winding number ~0) on one side. Each face is
    tested once, at its centroid, ``offset * extent`` off each side along its normal (the winding
    number exactly on the surface is ill-defined).
    """
    import warp as wp

    from .kernels.winding import launch_point_occupancy
    from .surface import orient_consistently

    p = np.asarray(points, dtype=np.float64)
    f = orient_consistently(p, faces)
    c = p.mean(axis=0)
    extent = float(np.ptp(p, axis=0).max())
    mesh = wp.Mesh(points=wp.array(p - c, dtype=wp.vec3),
                   indices=wp.array(f.astype(np.int32).ravel(), dtype=wp.int32), support_winding_number=True)
    n = face_normals(p, f)
    cen = p[f].mean(axis=1)
    both = np.concatenate([cen + offset * extent * n, cen - offset * extent * n]) - c
    q = wp.array(both.astype(np.float32), dtype=wp.vec3)
    inside = wp.zeros(len(both), dtype=wp.int32)
    dist = wp.zeros(len(both), dtype=float)
    # accuracy 1 (the dipole expansion's beta): off-surface points need no more, and it is ~3x faster
    launch_point_occupancy(mesh, q, 4.0 * extent, inside, dist, accuracy=1.0, threshold=0.5)
    ins = inside.numpy().reshape(2, -1).astype(bool)
    return ins[0] & ins[1]


def chamfer_distance(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray], *,
                     samples: int = 20000, seed: int = 0, normalize: bool = True,
                     outer_only: bool = True) -> float:
    """Symmetric point-to-surface Chamfer distance between surfaces ``a`` and ``b`` (each ``(V, F)``).

    ``0.5 * (mean_{x~a} d(x, b) + mean_{y~b} d(y, a))`` with ``samples`` area-uniform points per
    surface and exact closest points. With ``normalize`` it is divided by the longest side of
    ``b``'s bounding box (so it is in units of the reference's unit cube). With ``outer_only``, the
    samples of ``b`` (the reference) that lie on faces buried inside other parts of ``b`` are left
    out (:func:`buried_faces`): a solid's boundary cannot pass through them. ``a``'s samples
    still measure their distance to all of ``b``.
    """
    pa = sample_surface(*a, samples, seed=seed)
    pb, fb = sample_surface(*b, samples, seed=seed + 1, return_faces=True)
    if outer_only:
        keep = ~buried_faces(np.asarray(b[0], dtype=np.float64), np.asarray(b[1]))[fb]
        if keep.sum() >= max(16, samples // 100):
            pb = pb[keep]
    d = 0.5 * (_closest_distance(pa, *b).mean() + _closest_distance(pb, *a).mean())
    if normalize:
        bv = np.asarray(b[0])[np.unique(np.asarray(b[1]))]
        d /= float((bv.max(0) - bv.min(0)).max())
    return float(d)


# --------------------------------------------------------------------------- report


def _stats(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"mean": None, "median": None, "min": None, "max": None, "percentiles": {}}
    fin = x[np.isfinite(x)]
    out = {
        "mean": float(x.mean()) if fin.size == x.size else float("inf"),
        "median": float(np.median(x)),
        "min": float(x.min()),
        "max": float(x.max()),
        "percentiles": {f"p{q}": float(np.percentile(x, q)) for q in PERCENTILES},
    }
    return out


@dataclass
class QualityReport:
    """Quality of one tet mesh. Serialises to JSON with :meth:`to_json`.

    Distribution fields are dicts ``{mean, median, min, max, percentiles}``.
    """

    vertex_count: int
    tet_count: int
    surface_triangle_count: int
    inverted_tets: int
    degenerate_tets: int
    min_volume: float
    total_volume: float
    tet_aspect_ratio: dict
    tri_aspect_ratio: dict
    dihedral_deg: dict
    self_intersections: int
    self_intersecting_triangles: int
    flipped_triangles: int | None
    watertight: bool
    manifold: bool
    consistently_oriented: bool
    euler_characteristic: int
    surface_components: int
    chamfer: float | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """Plain-JSON dict (inf becomes the string "inf")."""
        return _jsonable(asdict(self))

    def to_json(self, **kw) -> str:
        """JSON text of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), **kw)

    def summary(self) -> str:
        """A few human-readable lines."""
        t, s, d = self.tet_aspect_ratio, self.tri_aspect_ratio, self.dihedral_deg
        lines = [
            f"vertices {self.vertex_count}  tets {self.tet_count}  surface triangles {self.surface_triangle_count}",
            f"inverted tets {self.inverted_tets}  degenerate {self.degenerate_tets}  min volume {self.min_volume:.3g}",
            f"tet aspect ratio mean {t['mean']:.3f} median {t['median']:.3f} max {t['max']:.3f}",
            f"tri aspect ratio mean {s['mean']:.3f} median {s['median']:.3f} max {s['max']:.3f}",
            f"dihedral [deg] min {d['min']:.2f} max {d['max']:.2f}",
            f"self-intersections {self.self_intersections}  flipped triangles {self.flipped_triangles}",
            f"watertight {self.watertight}  manifold {self.manifold}  oriented {self.consistently_oriented}"
            f"  euler {self.euler_characteristic}  components {self.surface_components}",
        ]
        if self.chamfer is not None:
            lines.append(f"chamfer (unit cube) {self.chamfer:.3g}")
        return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if np.isfinite(x) else ("inf" if x > 0 else ("-inf" if x < 0 else "nan"))
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


#: :func:`quality_report` measures the tets with the Warp kernel (``kernels.tetquality.tet_report_kernel``,
#: float64) from this many tets on; below, and where Warp cannot start, with the numpy functions above.
TET_KERNEL_MIN_TETS = 2048


def _tet_measures(p: np.ndarray, t: np.ndarray):
    """``(signed volumes, h_max, aspect ratios, dihedral (T, 3): min / max / sum [deg])`` of every tet, float64."""
    p = np.asarray(p, dtype=np.float64)
    t = np.asarray(t)
    if len(t) >= TET_KERNEL_MIN_TETS:
        from ._warp import init_warp

        init_warp()
        from .kernels.tetquality import tet_report_measures

        return tet_report_measures(p, t)
    vol = signed_volumes(p, t)
    e = p[t[:, TET_EDGES[:, 1]]] - p[t[:, TET_EDGES[:, 0]]]
    hmax = np.linalg.norm(e, axis=2).max(axis=1)
    dih = dihedral_angles(p, t)
    dih3 = np.stack([dih.min(axis=1), dih.max(axis=1), dih.sum(axis=1)], axis=1) if len(t) else np.zeros((0, 3))
    return vol, hmax, tet_aspect_ratio(p, t), dih3


def quality_report(mesh: TetMesh, *, reference: tuple[np.ndarray, np.ndarray] | None = None,
                   template_points: np.ndarray | None = None, chamfer_samples: int = 20000,
                   seed: int = 0) -> QualityReport:
    """Measure a tet mesh.

    Args:
        mesh: The tets; its ``surface_faces`` are used when set, else the boundary is extracted.
        reference: Optional reference surface ``(vertices, faces)`` for the Chamfer distance.
        template_points: Optional template vertex positions (same indexing) to count triangles
            whose orientation flipped during deformation.
        chamfer_samples: Surface samples per side for the Chamfer distance.
        seed: Seed of the surface sampling.
    """
    p, t = mesh.points, mesh.tets
    faces = mesh.surface_faces if mesh.surface_faces is not None else mesh.boundary_faces()
    vol, hmax, tet_ar, dih3 = _tet_measures(p, t)
    degenerate = np.abs(vol) <= DEGENERATE_REL * hmax**3
    topo = surface_topology(faces)
    si = self_intersections(p, faces)
    flipped = None
    if template_points is not None:
        flipped = int(flipped_triangles(p, faces, template_points).sum())
    chamfer = None
    if reference is not None:
        chamfer = chamfer_distance((p, faces), reference, samples=chamfer_samples, seed=seed)
    return QualityReport(
        vertex_count=mesh.vertex_count,
        tet_count=mesh.tet_count,
        surface_triangle_count=int(len(faces)),
        inverted_tets=int((vol <= 0).sum()),
        degenerate_tets=int(degenerate.sum()),
        min_volume=float(vol.min()) if len(vol) else 0.0,
        total_volume=float(vol.sum()),
        tet_aspect_ratio=_stats(tet_ar),
        tri_aspect_ratio=_stats(tri_aspect_ratio(p, faces)),
        dihedral_deg={"min": float(dih3[:, 0].min()), "max": float(dih3[:, 1].max()),
                      "mean": float(dih3[:, 2].sum() / (6 * len(dih3)))},
        self_intersections=int(len(si)),
        self_intersecting_triangles=int(len(np.unique(si))) if len(si) else 0,
        flipped_triangles=flipped,
        watertight=topo["watertight"],
        manifold=topo["manifold"],
        consistently_oriented=topo["consistently_oriented"],
        euler_characteristic=topo["euler_characteristic"],
        surface_components=topo["components"],
        chamfer=chamfer,
    )

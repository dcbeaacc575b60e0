"""Surface edge flips by adding or removing one tet, after the close fit (issue 13, sharp edges).

The fitted surface can have its vertices on an input crease and still miss it: where the diagonal of two
surface triangles ``(a, b, c)``, ``(b, a, d)`` runs *across* the crease (``c`` and ``d`` on it), the two
triangles cut a convex crease short or bridge a concave one by up to half a cell.  In a tet mesh the
surface flip of ``ab`` to ``cd`` is one tet:

* concave (the solid lies under the chord ``ab``): if ``(a, b, c, d)`` is a tet of the mesh whose two
  boundary faces are those triangles, removing it exposes ``(a, d, c)`` and ``(d, b, c)``;
* convex (the chord cuts the crease off): adding the tet ``(a, b, c, d)`` on the outside of both triangles
  makes the same two new faces the boundary.

No vertex moves and no existing tet changes, so the mesh stays flip-free exactly; an added tet is checked
in float64 against the mesh's own worst tet (aspect ratio and dihedral angle no worse than the worst already
there, and within AR 5 / 10 deg) and a volume floor, the new triangles against the
triangle aspect bound and the template normals, the surface against new self-intersections, and the
surface stays a 2-manifold (``cd`` may not already be an edge; every vertex keeps at least three surface
triangles).  A flip is taken only where the new triangles lie clearly closer to the input (closest points
from its BVH) than the old ones, with no sample point of them farther than the old ones' farthest.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Barycentric sample points per triangle for the fit score (centroid, edge midpoints, inner points).
_BARY = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5],
                  [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])

#: Default bounds of :func:`flip_creases`: an added tet's largest aspect ratio and smallest dihedral angle
#: (the close fit's own quality bounds), its smallest volume / cell^3, a new triangle's aspect ratio.
TET_AR_MAX = 5.0
DIHEDRAL_MIN_DEG = 10.0
VOLUME_MIN = 0.02
TRI_AR_MAX = 3.0

#: Whether :func:`nvmg_warp.pipeline.mesh_surface` runs :func:`flip_template` after the close fit.
ENABLED = True


@dataclasses.dataclass
class FlipReport:
    """What :func:`flip_creases` did.

    Attributes:
        added: Tets added (convex creases).
        removed: Tets removed (concave creases).
        rounds: Rounds run.
        candidates: Surface edges whose flip was scored (first round).
        reverted: Flips undone because the surface then self-intersected.
    """

    added: int = 0
    removed: int = 0
    rounds: int = 0
    candidates: int = 0
    reverted: int = 0


def _orient(p, q, r, s):
    """Six times the signed volume of tets ``(p, q, r, s)``, each (n, 3) float64."""
    return np.einsum("ij,ij->i", q - p, np.cross(r - p, s - p))


def _tri_samples(points, tris):
    """Sample points of triangles (n, 3) int -> (n, 7, 3)."""
    return np.einsum("sk,nkd->nsd", _BARY, points[tris])


def _surface_edges(faces):
    """Surface edges with their two faces (:func:`nvmg_warp.optim.adjacent_face_pairs`).

    Returns ``(a, b, f1, f2)`` with ``a -> b`` in ``f1`` (then ``b -> a`` in ``f2`` on a consistently oriented
    surface).
    """
    from .optim import adjacent_face_pairs

    f = np.asarray(faces, dtype=np.int64)
    pairs = adjacent_face_pairs(f)
    f1, f2 = pairs[:, 0], pairs[:, 1]
    t1, t2 = f[f1], f[f2]
    # the directed edge k -> k+1 of f1 whose two ends are both in f2
    both = np.stack([(t2 == t1[:, k, None]).any(1) & (t2 == t1[:, (k + 1) % 3, None]).any(1) for k in range(3)], 1)
    k = np.argmax(both, axis=1)
    rows = np.arange(len(f1))
    return t1[rows, k], t1[rows, (k + 1) % 3], f1, f2


def _opposite(faces, fi, a, b):
    """Per row, the vertex of face ``faces[fi]`` that is neither ``a`` nor ``b``."""
    tri = faces[fi]
    m = (tri != a[:, None]) & (tri != b[:, None])
    return tri[np.arange(len(fi)), np.argmax(m, axis=1)]


def _apply(p, faces, take, fl):
    """The surface and tet changes of the flips ``take`` (indices into the candidate arrays ``fl``).

    Returns ``(faces, removed tet ids, added tets (k, 4) positively oriented)``; new faces come last, two a
    flip.
    """
    keep = np.ones(len(faces), dtype=bool)
    keep[fl["f1"][take]] = False
    keep[fl["f2"][take]] = False
    out = np.concatenate([faces[keep], fl["new"][take].reshape(-1, 3)])
    rem = fl["is_tet"][take]
    drop = fl["tet_id"][take][rem]
    t4 = np.stack([fl[k][take][~rem] for k in "abcd"], 1)
    neg = _orient(p[t4[:, 0]], p[t4[:, 1]], p[t4[:, 2]], p[t4[:, 3]]) < 0
    t4[neg] = t4[neg][:, [1, 0, 2, 3]]
    return out, drop, t4


def _face_owner(tets, tris):
    """Per triangle (k, 3), the index of a tet of ``tets`` (T, 4) that has it as a face."""
    if len(tris) == 0:
        return np.zeros(0, dtype=np.int64)
    kv = int(max(tets.max(), tris.max())) + 1
    if kv ** 3 >= 2 ** 63:  # the int64 face codes below would overflow
        raise ValueError(f"flip_creases: {kv} vertices is more than the face codes hold")
    faces4 = np.sort(tets[:, [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]], axis=2).reshape(-1, 3)
    code = (faces4[:, 0] * kv + faces4[:, 1]) * kv + faces4[:, 2]
    order = np.argsort(code)
    t = np.sort(tris, axis=1)
    q = (t[:, 0] * kv + t[:, 1]) * kv + t[:, 2]
    pos = np.minimum(np.searchsorted(code[order], q), len(code) - 1)
    if not (code[order][pos] == q).all():
        raise ValueError("flip_creases: a surface triangle is not a face of any tet")
    return order[pos] // 4


def flip_creases(points, tets, surface_faces, closest_point, cell_size: float, *, template_points=None,
                 rounds: int = 3, gain: float = 0.5, min_error: float = 0.05, tet_ar_max: float | None = None,
                 dihedral_min_deg: float | None = None, volume_min: float = VOLUME_MIN,
                 tri_ar_max: float = TRI_AR_MAX, tet_range: tuple[int, int] | None = None):
    """Flip surface edges that cross an input crease, by adding or removing one tet each.

    Args:
        points: Deformed vertex positions [m], (V, 3) float64; not changed.
        tets: Positively oriented tets, (T, 4) int.
        surface_faces: Outward boundary triangles of ``tets``, (F, 3) int.
        closest_point: Callable (n, 3) float64 -> (n, 3) closest points on the input surface.
        cell_size: Template cell size [m] (the scale of every bound).
        template_points: Optional template positions (V, 3): a new triangle must face the same way there.
        rounds: Passes (a flip can make the next one possible).
        gain: A flip is taken when the new triangles' mean squared distance to the input is below ``gain``
            times the old one's.
        min_error: Only edges whose old triangles are farther than this many cells (largest sample) are
            tried.
        tet_ar_max: An added tet's largest aspect ratio (``None``: the mesh's own worst, at most
            :data:`TET_AR_MAX`, so the flips never make the worst tet worse).
        dihedral_min_deg: An added tet's smallest dihedral angle [deg] (``None``: the mesh's own smallest, at
            least :data:`DIHEDRAL_MIN_DEG`).
        volume_min: An added tet's smallest volume [cell^3].
        tri_ar_max: A new triangle's aspect-ratio bound (or no worse than the worse old one).
        tet_range: ``(lo, hi)``: the tet count stays within it (a tet budget's tolerance); ``None``: free.

    Returns:
        ``(tets, surface_faces, source_tet, report)``: the new tets (T', 4) int32, boundary (F', 3) int32,
        per new tet the index of the old tet it was or sits against (T',) int64, and a :class:`FlipReport`.
    """
    from .quality import dihedral_angles, face_normals, self_intersections, tet_aspect_ratio, tri_aspect_ratio

    p = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    faces = np.asarray(surface_faces, dtype=np.int64)
    source = np.arange(len(tets), dtype=np.int64)
    report = FlipReport()
    h = float(cell_size)
    si_before = len(self_intersections(p, faces))
    if tet_ar_max is None or dihedral_min_deg is None:
        with np.errstate(invalid="ignore", divide="ignore"):
            if tet_ar_max is None:
                tet_ar_max = min(TET_AR_MAX, float(tet_aspect_ratio(p, tets).max()))
            if dihedral_min_deg is None:
                dihedral_min_deg = max(DIHEDRAL_MIN_DEG, float(dihedral_angles(p, tets).min()))
    for r in range(rounds):
        a, b, f1, f2 = _surface_edges(faces)
        c = _opposite(faces, f1, a, b)
        d = _opposite(faces, f2, a, b)
        ok = c != d  # f1 = (a, b, c), f2 = (b, a, d) cyclically
        a, b, f1, f2, c, d = (x[ok] for x in (a, b, f1, f2, c, d))
        if len(a) == 0:
            break
        # the fit score: squared distance of triangle samples to the input, old pair vs flipped pair
        old = np.stack([np.stack([a, b, c], 1), np.stack([b, a, d], 1)], 1)
        new = np.stack([np.stack([a, d, c], 1), np.stack([d, b, c], 1)], 1)
        sf = _tri_samples(p, faces)  # every face once: (F, 7, 3)
        d2f = ((sf - closest_point(sf.reshape(-1, 3)).reshape(sf.shape)) ** 2).sum(-1)
        e_old = 0.5 * (d2f[f1].mean(1) + d2f[f2].mean(1))
        err_old_max = np.sqrt(np.maximum(d2f[f1].max(1), d2f[f2].max(1)))
        cand = np.flatnonzero(err_old_max > min_error * h)
        if r == 0:
            report.candidates = int(len(cand))
        if len(cand) == 0:
            break
        a, b, c, d, f1, f2, e_old = (x[cand] for x in (a, b, c, d, f1, f2, e_old))  # err_old_max: by cand
        new = new[cand]
        s_new = _tri_samples(p, new.reshape(-1, 3)).reshape(len(a), -1, 3)
        qn = closest_point(s_new.reshape(-1, 3)).reshape(s_new.shape)
        d2n = ((s_new - qn) ** 2).sum(-1)
        e_new = d2n.mean(1)
        # clearly closer on average, and no sample of the new pair farther than the old pair's farthest
        good = (e_new < gain * e_old) & (d2n.max(1) <= err_old_max[cand] ** 2)
        # topology: is (a, b, c, d) a tet of the mesh (concave: remove) or not (convex: add)? It is exactly
        # when the one tet under the boundary face (a, b, c) has d as its fourth vertex
        owner = _face_owner(tets, np.stack([a, b, c], 1))
        ot = tets[owner]
        fourth = ot[np.arange(len(a)), np.argmax((ot != a[:, None]) & (ot != b[:, None]) & (ot != c[:, None]), 1)]
        is_tet = fourth == d
        tet_id = np.where(is_tet, owner, -1)
        kv = int(len(p))
        # cd must not be a surface edge (remove) / any mesh edge (add)
        se = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        scode = np.unique(se[:, 0] * kv + se[:, 1])
        te = np.sort(tets[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), axis=1)
        tcode = np.unique(te[:, 0] * kv + te[:, 1])
        cd = np.minimum(c, d) * kv + np.maximum(c, d)
        good &= np.where(is_tet, ~np.isin(cd, scode), ~np.isin(cd, tcode))
        # every vertex of the flip keeps >= 3 surface triangles (a and b each lose one)
        val = np.bincount(faces.ravel(), minlength=len(p))
        good &= (val[a] >= 4) & (val[b] >= 4)
        # convex: the added tet lies outside both old triangles and meets the quality bounds
        n1 = np.cross(p[b] - p[a], p[c] - p[a])
        n2 = np.cross(p[a] - p[b], p[d] - p[b])
        outside = (np.einsum("ij,ij->i", p[d] - p[a], n1) > 0) & (np.einsum("ij,ij->i", p[c] - p[b], n2) > 0)
        add = ~is_tet & outside
        good &= is_tet | add
        if add.any():
            t4 = np.stack([a, b, c, d], 1)
            vol = _orient(p[a], p[b], p[c], p[d])
            t4 = np.where((vol < 0)[:, None], t4[:, [1, 0, 2, 3]], t4)
            vol6 = np.abs(vol)
            with np.errstate(invalid="ignore", divide="ignore"):
                ar = tet_aspect_ratio(p, t4)
                dih = dihedral_angles(p, t4).min(axis=1)
            qual = (vol6 / 6 >= volume_min * h ** 3) & (ar <= tet_ar_max) & (dih >= dihedral_min_deg)
            good &= ~add | qual
        # the new triangles' shape, and their facing in the template
        tri_new = tri_aspect_ratio(p, new.reshape(-1, 3)).reshape(-1, 2).max(1)
        tri_old = tri_aspect_ratio(p, old[cand].reshape(-1, 3)).reshape(-1, 2).max(1)
        good &= tri_new <= np.maximum(tri_ar_max, tri_old)
        nn = face_normals(p, new.reshape(-1, 3)).reshape(-1, 2, 3)
        no = face_normals(p, old[cand].reshape(-1, 3)).reshape(-1, 2, 3)
        good &= (np.einsum("nij,nij->ni", nn, no[:, [0, 0]]).min(1) > 0) | (
            np.einsum("nij,nij->ni", nn, no[:, [1, 1]]).min(1) > 0)
        if template_points is not None:
            tp = np.asarray(template_points, dtype=np.float64)
            tn = face_normals(tp, new.reshape(-1, 3)).reshape(-1, 2, 3)
            good &= (np.einsum("nij,nij->ni", tn, nn) > 0).all(1)
        # independent flips only: greedy by gain, no shared vertex
        idx = np.flatnonzero(good)
        idx = idx[np.argsort(e_new[idx] / np.maximum(e_old[idx], 1e-300))]
        used = np.zeros(len(p), dtype=bool)
        take = []
        count = len(tets)
        for i in idx:
            vs = (a[i], b[i], c[i], d[i])
            step = -1 if is_tet[i] else 1
            if used[list(vs)].any() or (tet_range is not None and not tet_range[0] <= count + step <= tet_range[1]):
                continue
            used[list(vs)] = True
            take.append(i)
            count += step
        if not take:
            break
        take = np.asarray(take)
        flips = dict(a=a, b=b, c=c, d=d, f1=f1, f2=f2, new=new, is_tet=is_tet, tet_id=tet_id)
        cand_faces, drop_tets, new_tets = _apply(p, faces, take, flips)
        si_after = self_intersections(p, cand_faces)
        if len(si_after) > si_before:  # undo this round's flips whose new triangles intersect something
            nf0 = len(faces) - 2 * len(take)
            bad = np.unique(si_after.ravel())
            bad_flip = np.unique((bad[bad >= nf0] - nf0) // 2)
            report.reverted += len(bad_flip)
            take = np.delete(take, bad_flip)
            if len(take) == 0:
                break
            cand_faces, drop_tets, new_tets = _apply(p, faces, take, flips)
            count = len(tets) + len(new_tets) - len(drop_tets)
            if len(self_intersections(p, cand_faces)) > si_before or (
                    tet_range is not None and not tet_range[0] <= count <= tet_range[1]):
                report.reverted += len(take)
                break
        faces_old, faces = faces, cand_faces
        keep_t = np.ones(len(tets), dtype=bool)
        keep_t[drop_tets] = False
        # an added tet takes the source of the tet under its first old face (its voxel, for the template)
        src_new = source[_face_owner(tets, faces_old[f1[take][~is_tet[take]]])]
        tets = np.concatenate([tets[keep_t], new_tets])
        source = np.concatenate([source[keep_t], src_new])
        report.added += len(new_tets)
        report.removed += len(drop_tets)
        report.rounds = r + 1
    return tets.astype(np.int32), faces.astype(np.int32), source, report


def after_fit(template, result, info: dict, vertices, faces, *, device=None, tet_range=None):
    """What :func:`nvmg_warp.pipeline.mesh_surface` runs after ``targets.fit_surface``.

    :func:`flip_template` when :data:`ENABLED` and the fit did not fall back to the plain stage.

    Returns ``(template, result, report)``; ``report`` is None when nothing ran.
    """
    if not ENABLED or info.get("fallback"):
        return template, result, None
    return flip_template(template, result, vertices, faces, device=device, tet_range=tet_range)


def flip_template(template, result, vertices, faces, *, device=None, **kw):
    """:func:`flip_creases` on a close-fit ``(template, DeformResult)`` against the input ``(vertices, faces)``.

    Returns ``(template, result, report)``: the template with the new tets and boundary (its points, the
    undeformed positions, unchanged; an added tet takes the voxel of the tet it sits against), the result
    with ``min_det_ratio`` of the new tets.
    """
    from .closest import SurfaceClosestPoint
    from .mesh import TetMesh

    p = result.points
    tets, sfaces, source, report = flip_creases(p, template.mesh.tets, template.surface_faces,
                                                SurfaceClosestPoint(vertices, faces, device=device),
                                                template.cell_size, template_points=template.mesh.points, **kw)
    if report.added == 0 and report.removed == 0:
        return template, result, report
    t = tets.astype(np.int64)
    det = _orient(p[t[:, 0]], p[t[:, 1]], p[t[:, 2]], p[t[:, 3]])
    mesh = TetMesh(template.mesh.points, tets, sfaces)
    out = dataclasses.replace(template, mesh=mesh, surface_vertices=np.unique(sfaces).astype(np.int64),
                              surface_faces=mesh.surface_faces, voxel_index=template.voxel_index[source])
    res = dataclasses.replace(result, min_det_ratio=float(det.min() / template.cell_size ** 3),
                              self_intersections=None)
    return out, res, report

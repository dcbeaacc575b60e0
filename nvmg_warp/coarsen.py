"""Tet budget by coarsening a fine mesh: quality- and topology-checked edge collapses (issue 13), numpy only.

A uniform Kuhn grid meets a tet budget with a coarse cell everywhere, spending most tets inside the body.
:func:`coarsen_to_budget` starts instead from a fine, good mesh (the close fit at a resolution whose tet count
is several times the budget) and removes vertices by edge collapses, cheapest first:

* interior vertices cost no surface error (only a small edge-length term, so the interior coarsens evenly);
* surface edges cost the quadric error (Garland-Heckbert, area-weighted planes of the fine surface, summed as
  vertices merge) at the new position, chosen among the two ends, the midpoint and the quadric's minimum;
* sharp edges of the fine surface (dihedral over ``feature_angle``) are kept: a corner (not two sharp edges) never
  moves, a vertex on a sharp line only collapses along it, onto a vertex of the line.

A collapse is applied only when

* the link condition holds (Dey et al.; the boundary as a cone to a vertex at infinity): the result stays a
  manifold tet mesh with a manifold boundary, no duplicate tet, no interior edge between two surface vertices
  collapsed, no part removed; a surface vertex never moves onto an interior one;
* every tet it changes keeps a signed volume above ``min_volume`` (float64, the actual new positions: flip-free
  exactly), aspect ratio at most ``max(max_aspect, worst before)`` and min dihedral at least
  ``min(min_dihedral, worst before)`` in the changed tets;
* every surface triangle it changes turns by less than ``max_normal_turn`` (no local fold of the surface).

After the collapses, :func:`project_to_reference` moves the surface vertices onto the reference surface (exact
closest points) as far as the same tet checks allow.
"""

from __future__ import annotations

import heapq
import math
import time

import numpy as np

from .errors import ConfigError, InvalidMeshError
from .mesh import TET_FACES, TetMesh, boundary_faces

__all__ = ["coarsen_to_budget", "project_to_reference", "CoarsenStats"]

_OMEGA = -1  # the vertex at infinity of the boundary cone (link condition)
_FACE_IDX = TET_FACES  # face k of a tet is opposite its vertex k, wound outward
#: For a corner k of a tet, the other three wound so that their right-hand normal points towards corner k.
_OPP = np.array([[1, 3, 2], [0, 2, 3], [0, 3, 1], [0, 1, 2]])
_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_PAIR_K = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])  # faces sharing tet edge e = (i, j)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # np.cross without its axis bookkeeping (several times faster on small arrays)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def tet_measures(p4: np.ndarray):
    """Signed volume, aspect ratio (as :func:`nvmg_warp.quality.tet_aspect_ratio`) and min dihedral [deg].

    Args:
        p4: (k, 4, 3) float64 corner positions.
    """
    p0, p1, p2, p3 = p4[:, 0], p4[:, 1], p4[:, 2], p4[:, 3]
    e01, e02, e03, e12, e13, e23 = p1 - p0, p2 - p0, p3 - p0, p2 - p1, p3 - p1, p3 - p2
    # outward (area x 2) normals of the faces opposite corners 0..3 (TET_FACES), one batched cross product
    n = _cross(np.stack([e12, e03, e01, e02], axis=1), np.stack([e13, e02, e03, e01], axis=1))
    vol = -(e03 * n[:, 3]).sum(axis=1) / 6.0
    nn = np.sqrt((n * n).sum(axis=2))
    area = 0.5 * nn.sum(axis=1)
    el = np.stack([e01, e02, e03, e12, e13, e23], axis=1)
    hmax = np.sqrt((el * el).sum(axis=2).max(axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        rin = 3.0 * np.abs(vol) / area
        ar = np.where(rin > 0, hmax / (2.0 * math.sqrt(6.0) * np.where(rin > 0, rin, 1.0)), np.inf)
        un = n / np.where(nn > 0, nn, 1.0)[..., None]
        un = un * np.where(vol < 0, -1.0, 1.0)[:, None, None]
        c = -(un[:, _PAIR_K[:, 0]] * un[:, _PAIR_K[:, 1]]).sum(axis=2)
    dih = np.degrees(np.arccos(np.clip(c.max(axis=1), -1.0, 1.0)))
    dih = np.where(np.isfinite(ar), dih, 0.0)
    return vol, ar, dih


class CoarsenStats(dict):
    """Counters and timings of one coarsening (a dict)."""


def _surface_quadrics(points: np.ndarray, faces: np.ndarray, nv: int):
    """Per-vertex quadric (A (V,3,3), b (V,3), c (V,), area (V,)) of the area-weighted face planes."""
    tri = points[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(n, axis=1)
    un = n / np.maximum(2.0 * area, 1e-300)[:, None]
    d = -np.einsum("ij,ij->i", un, tri[:, 0])
    w = area / 3.0
    A = np.zeros((nv, 3, 3))
    b = np.zeros((nv, 3))
    c = np.zeros(nv)
    ar = np.zeros(nv)
    nnT = un[:, :, None] * un[:, None, :] * w[:, None, None]
    for k in range(3):
        np.add.at(A, faces[:, k], nnT)
        np.add.at(b, faces[:, k], un * (d * w)[:, None])
        np.add.at(c, faces[:, k], d * d * w)
        np.add.at(ar, faces[:, k], w)
    return A, b, c, ar


def _feature_edges(points: np.ndarray, faces: np.ndarray, angle_deg: float) -> set[tuple[int, int]]:
    """Surface edges whose two faces turn by more than ``angle_deg`` (and non-manifold/open edges)."""
    e = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    fid = np.repeat(np.arange(len(faces)), 3)
    key = e[:, 0] * (int(e.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    ks, es, fs = key[order], e[order], fid[order]
    tri = points[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-300)[:, None]
    out: set[tuple[int, int]] = set()
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    count = np.diff(np.r_[start, len(ks)])
    two = start[count == 2]
    cos = np.einsum("ij,ij->i", n[fs[two]], n[fs[two + 1]])
    for i in two[cos < math.cos(math.radians(angle_deg))]:
        out.add((int(es[i, 0]), int(es[i, 1])))
    for i in start[count != 2]:
        out.add((int(es[i, 0]), int(es[i, 1])))
    return out


def coarsen_to_budget(mesh: TetMesh, target_tets: int, *, reference=None, max_aspect: float = 5.0,
                      min_dihedral: float = 10.0, feature_angle: float = 40.0, max_normal_turn: float = 45.0,
                      min_volume_ratio: float = 2e-3, interior_weight: float = 0.02, surface_weight: float = 0.05,
                      project: bool = False, keep_thickness: bool = True,
                      max_tries_per_vertex: int = 6, max_retries: int = 3,
                      interior_first: bool = True, smooth_rounds: int = 4, stats: dict | None = None) -> TetMesh:
    """Coarsen ``mesh`` by edge collapses to at most ``target_tets`` tets (see the module docstring).

    Args:
        mesh: A valid, positively oriented tet mesh (e.g. the close fit at a fine resolution).
        target_tets: Tets wanted; the result has at most this many, and usually within a few tets of it (each
            collapse removes the 3-8 tets around an edge). When no further collapse passes the checks the result
            has more (``stats["reached"]`` is False; the caller decides).
        reference: ``(vertices, faces)`` of the surface to stay close to (the input surface); ``None``: the fine
            mesh's own boundary. Used by the final projection.
        max_aspect: Aspect-ratio bound of changed tets (or the worst before, if that is larger).
        min_dihedral: Min dihedral angle [deg] of changed tets (or the worst before, if smaller).
        feature_angle: Dihedral of the fine surface [deg] above which an edge is kept as a sharp edge.
        max_normal_turn: Largest turn [deg] of a surface triangle's normal in one collapse.
        min_volume_ratio: Volume floor of a changed tet, as a fraction of the mean tet volume at the budget (twice
            the sim mesh's default sliver floor, :data:`nvmg_warp.topology.DEFAULT_MIN_VOLUME_RATIO`).
        interior_weight: Cost of an interior collapse per squared edge length (relative to the quadric error).
        surface_weight: Cost of a surface collapse per squared edge length, added to the quadric error.
        project: Move the surface vertices onto the reference afterwards (:func:`project_to_reference`; off by
            default: on smooth shapes the fine mesh's vertices already sit where the Chamfer is smallest).
        keep_thickness: Refuse a collapse that makes a tet with four surface vertices and an edge through the
            inside (not on the surface): a part at least two tets thick stays so (a part one tet thick bends
            badly and inverts in simulation, issue 11). When the budget cannot be met so, the collapses go on
            without this rule (``stats["thickness_relaxed"]``).
        interior_first: A first stage of interior collapses only (no surface error), then all.
        max_retries: A vertex's refused collapses are tried again when its neighbourhood changes until it has been
            refused this many times in a round (then at the next round, after the interior smoothing).
        max_tries_per_vertex: Collapse attempts per fine vertex (per stage) before giving up: bounds the time
            where the checks refuse nearly everything.
        smooth_rounds: When the collapses stall above the budget, smooth the interior vertices (checked, each
            move must make the vertex's worst tet better) and collapse again, at most this many times.
        stats: A dict to fill with counters and timings.

    Returns:
        A new :class:`TetMesh` (compacted vertices, boundary in ``surface_faces``), every tet above the floor.

    Raises:
        ConfigError: ``target_tets`` not a positive integer, or not below the mesh's tet count.
        InvalidMeshError: An invalid or inverted input mesh.
    """
    t0 = time.process_time()
    if not isinstance(target_tets, (int, np.integer)) or int(target_tets) <= 0:
        raise ConfigError(f"target_tets must be a positive integer, got {target_tets!r}")
    target = int(target_tets)
    if not isinstance(mesh, TetMesh):
        raise InvalidMeshError(f"coarsen_to_budget: expected a TetMesh, got {type(mesh).__name__}")
    mesh.validate()
    if target >= mesh.tet_count:
        raise ConfigError(f"target_tets {target} is not below the fine mesh's {mesh.tet_count} tets: "
                          f"nothing to coarsen (mesh finer first)")
    P = np.array(mesh.points, dtype=np.float64)
    T = np.array(mesh.tets, dtype=np.int64)
    nv = len(P)
    bf = boundary_faces(T).astype(np.int64)
    surf = np.zeros(nv, dtype=bool)
    surf[bf.ravel()] = True
    # the floor is a fraction of the coarse mesh's mean volume (what a sim mesh's sliver floor compares with)
    vmin = min_volume_ratio * float(mesh.volumes().sum()) / target
    A, B, C, W = _surface_quadrics(P, bf, nv)
    bbox = float((P.max(0) - P.min(0)).max())
    feat = _feature_edges(P, bf, feature_angle)
    fdeg = np.zeros(nv, dtype=np.int64)
    for a, b in feat:
        fdeg[a] += 1
        fdeg[b] += 1
    # a corner: not exactly two sharp edges through it (ends, junctions)
    _, TQ_ar, TQ_dih = tet_measures(P[T])  # the current quality of every tet, updated as tets change
    TL: list[list[int]] = T.tolist()  # the tets as Python lists: per-collapse work is Python-set work
    vt: list[set[int]] = [set() for _ in range(nv)]
    for i, t in enumerate(TL):
        for x in t:
            vt[x].add(i)
    alive_t = np.ones(len(T), dtype=bool)
    alive_v = np.ones(nv, dtype=bool)
    n_alive = len(T)
    ver = [0] * nv
    cos_turn = math.cos(math.radians(max_normal_turn))
    st = stats if stats is not None else CoarsenStats()
    rejects = {"link": 0, "volume": 0, "quality": 0, "normal": 0, "thickness": 0}
    surf_l = surf.tolist()
    inv_b2 = 1.0 / (bbox * bbox)

    def quad_err(x: int, y: int, p: np.ndarray) -> float:
        w = W[x] + W[y]
        if w <= 0:
            return 0.0
        return max(float(p @ (A[x] + A[y]) @ p + 2.0 * ((B[x] + B[y]) @ p) + C[x] + C[y]), 0.0) / w

    def nbrs_of(x: int) -> set[int]:
        s = set()
        for ti in vt[x]:
            s.update(TL[ti])
        s.discard(x)
        return s

    def positions(u: int, v: int):
        """Candidate positions of the merged vertex (u removed, v kept), or None when not allowed by type."""
        if not surf_l[u]:  # interior vertex removed: v stays, or both meet half-way when v is interior too
            return [P[v]] if surf_l[v] else [P[v], 0.5 * (P[u] + P[v])]
        if interior_only or not surf_l[v]:
            return None  # a surface vertex never moves inside (and stays in the interior-first stage)
        if fdeg[u] not in (0, 2):
            return None  # a corner of the sharp edges stays
        if fdeg[u] == 2:  # on a sharp line: only along it, onto the line
            if ((u, v) if u < v else (v, u)) not in feat:
                return None
            return [P[v]] if fdeg[v] != 2 else [P[v], 0.5 * (P[u] + P[v])]
        if fdeg[v] > 0:
            return [P[v]]
        return [P[v], 0.5 * (P[u] + P[v])]

    def cost_of(u: int, v: int):
        ps = positions(u, v)
        if ps is None:
            return None
        d = P[u] - P[v]
        l2 = float(d @ d) * inv_b2
        if not surf_l[u]:
            return interior_weight * l2
        return min(quad_err(u, v, p) for p in ps) * inv_b2 + surface_weight * l2

    def boundary_of_star(x: int) -> list[tuple[int, int, int]]:
        # outward boundary faces containing x (every tet holding such a face contains x)
        cnt: dict = {}
        for ti in vt[x]:
            t = TL[ti]
            k = t.index(x)
            for j in range(4):
                if j == k:
                    continue
                fi = _FACE_IDX[j]
                f = (t[fi[0]], t[fi[1]], t[fi[2]])
                key = frozenset(f)
                cnt[key] = None if key in cnt else f
        return [f for f in cnt.values() if f is not None]

    def link(x: int, bnd):
        tri = set()
        for ti in vt[x]:
            t = TL[ti]
            tri.add(frozenset([y for y in t if y != x]))
        for f in bnd:
            tri.add(frozenset([_OMEGA] + [y for y in f if y != x]))
        edges = set()
        for s in tri:
            a, b, c = tuple(s)
            edges.add(frozenset((a, b)))
            edges.add(frozenset((a, c)))
            edges.add(frozenset((b, c)))
        verts = set().union(*tri)
        return verts, edges, tri

    def try_collapse(u: int, v: int) -> bool:
        nonlocal n_alive
        ps = positions(u, v)
        if ps is None:
            return False
        su_t, sv_t = vt[u], vt[v]
        shared = su_t & sv_t
        if not shared:
            return False
        if surf_l[u] and fdeg[u] == 0 and fdeg[v] == 0:
            a = A[u] + A[v]
            if abs(np.linalg.det(a)) > 1e-6 * (np.trace(a) / 3.0) ** 3:
                ps = ps + [np.linalg.solve(a, -(B[u] + B[v]))]
        if len(ps) > 1:
            errs = [quad_err(u, v, p) for p in ps]
            ps = [ps[i] for i in np.argsort(errs)]
        changed_u = [ti for ti in su_t if ti not in shared]
        changed_v = [ti for ti in sv_t if ti not in shared]
        pv_moves = [not (p is P[v] or np.array_equal(p, P[v])) for p in ps]
        moving = any(pv_moves)
        changed = changed_u + changed_v if moving else changed_u
        if not changed_u:
            return False  # every tet of u holds v: removing u would leave nothing of its star
        idx = np.array([TL[ti] for ti in changed], dtype=np.int64)
        ku = len(changed_u)
        # each changed tet holds exactly one of u, v (the shared ones go): its new volume is linear in the
        # merged vertex's position p, n . p + d with n the inward normal of the face opposite it
        which = np.zeros(len(changed), dtype=np.int64)
        which[:ku] = u
        which[ku:] = v
        loc = np.argmax(idx == which[:, None], axis=1)
        opp = _OPP[loc]  # (k, 3) local corners of the opposite face, wound so that n points to the corner
        tri = P[np.take_along_axis(idx, opp, axis=1)]
        nrm = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        d0 = -(nrm * tri[:, 0]).sum(1)
        pp = np.stack(ps)  # (m, 3)
        vol = (pp @ nrm.T + d0[None, :]) / 6.0  # (m, k)
        ci = np.array(changed, dtype=np.int64)
        ar_lim = max(max_aspect, float(TQ_ar[ci].max()))
        dih_lim = min(min_dihedral, float(TQ_dih[ci].min()))
        chosen = None
        for i in range(len(ps)):
            kk = len(changed) if pv_moves[i] else ku
            if not (vol[i, :kk] > vmin).all():
                rejects["volume"] += 1
                continue
            q4 = P[np.where(idx[:kk] == u, v, idx[:kk])]
            q4[loc[:kk, None] == np.arange(4)[None, :]] = pp[i]
            _, ar, dih = tet_measures(q4)
            if not ((ar <= ar_lim).all() and (dih >= dih_lim).all()):
                rejects["quality"] += 1
                continue
            chosen = i
            new_ar, new_dih, kchg = ar, dih, kk
            break
        if chosen is None:
            return False
        bu = boundary_of_star(u) if surf_l[u] else []
        bv = boundary_of_star(v) if surf_l[v] else []
        if surf_l[u]:
            p = ps[chosen]
            faces = [f for f in bu if v not in f] + ([f for f in bv if u not in f] if pv_moves[chosen] else [])
            if faces:
                fa = np.array(faces, dtype=np.int64)
                o = P[fa]
                n0 = _cross(o[:, 1] - o[:, 0], o[:, 2] - o[:, 0])
                nf = np.where(fa == u, v, fa)
                q = P[nf]
                q[nf == v] = p
                n1 = _cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0])
                l0 = np.sqrt((n0 * n0).sum(1))
                l1 = np.sqrt((n1 * n1).sum(1))
                if not (((n0 * n1).sum(1) > cos_turn * l0 * l1) & (l1 > 0)).all():
                    rejects["normal"] += 1
                    return False
        if keep_thick:
            # no new tet may span the body: four surface vertices and an edge through the inside (a part one
            # tet thick); a changed tet that spanned before may still (a part already one tet thick at the fine
            # resolution)
            q_idx = np.where(idx[:kchg] == u, v, idx[:kchg])
            span = surf[q_idx].all(axis=1)
            if span.any():
                old_e, new_e = set(), set()
                faces_near = list(bu) + list(bv)
                for x in set(idx[:kchg][span].ravel().tolist()) - {u, v}:
                    faces_near += boundary_of_star(x)
                for f in faces_near:
                    old_e.update((frozenset((f[0], f[1])), frozenset((f[1], f[2])), frozenset((f[0], f[2]))))
                    g = [v if y == u else y for y in f]
                    if g[0] == g[1] or g[1] == g[2] or g[0] == g[2]:
                        continue  # a face of the collapsed edge: it goes
                    new_e.update((frozenset((g[0], g[1])), frozenset((g[1], g[2])), frozenset((g[0], g[2]))))
                for t_old, t_new in zip(idx[:kchg][span].tolist(), q_idx[span].tolist()):
                    if any(frozenset((t_new[a], t_new[b])) not in new_e for a, b in _EDGES):
                        was = surf[t_old].all() and any(frozenset((t_old[a], t_old[b])) not in old_e
                                                        for a, b in _EDGES)
                        if not was:
                            rejects["thickness"] += 1
                            return False
        lu, lv = link(u, bu), link(v, bv)
        le_v, le_e = set(), set()
        for ti in shared:
            rest = [y for y in TL[ti] if y != u and y != v]
            le_e.add(frozenset(rest))
            le_v.update(rest)
        for f in bu:
            if v in f:
                w = [y for y in f if y != u and y != v][0]
                le_e.add(frozenset((_OMEGA, w)))
                le_v.update((_OMEGA, w))
        if (lu[2] & lv[2]) or (lu[1] & lv[1]) != le_e or (lu[0] & lv[0]) != le_v:
            rejects["link"] += 1
            return False
        # apply
        p = ps[chosen]
        TQ_ar[ci[:kchg]] = new_ar
        TQ_dih[ci[:kchg]] = new_dih
        for ti in shared:
            alive_t[ti] = False
            for y in TL[ti]:
                vt[y].discard(ti)
        n_alive -= len(shared)
        for ti in changed_u:
            t = TL[ti]
            t[t.index(u)] = v
            vt[v].add(ti)
        vt[u] = set()
        alive_v[u] = False
        P[v] = p
        A[v] += A[u]
        B[v] += B[u]
        C[v] += C[u]
        W[v] += W[u]
        if fdeg[u]:
            for e in [e for e in feat if u in e]:
                w = e[0] if e[1] == u else e[1]
                feat.discard(e)
                fdeg[u] -= 1
                fdeg[w] -= 1
                if w != v:
                    e2 = (v, w) if v < w else (w, v)
                    if e2 not in feat:
                        feat.add(e2)
                        fdeg[v] += 1
                        fdeg[w] += 1
        return True

    heap: list = []
    rejected: list[dict] = [dict() for _ in range(nv)]  # x -> {y: cost} of refused collapses x -> y

    def push(x: int, y: int):
        c = cost_of(x, y)
        if c is not None:
            heapq.heappush(heap, (c, x, y, ver[x], ver[y]))

    def smooth_interior(rounds: int = 3) -> int:
        """Interior vertices towards their neighbours' mean where that makes their worst tet better (checked)."""
        live = np.flatnonzero(alive_t)
        tn = np.array([TL[i] for i in live.tolist()], dtype=np.int64)
        mover = alive_v & ~surf
        e = np.sort(tn[:, [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]].reshape(-1, 2), axis=1)
        e = np.unique(e[:, 0] * nv + e[:, 1])
        e = np.stack([e // nv, e % nv], axis=1)
        cnt = np.bincount(e.ravel(), minlength=nv).astype(np.float64)
        rng = np.random.default_rng(0)
        moved = 0
        for _ in range(rounds):
            s_ = np.zeros((nv, 3))
            np.add.at(s_, e[:, 0], P[e[:, 1]])
            np.add.at(s_, e[:, 1], P[e[:, 0]])
            goal = s_ / np.maximum(cnt, 1)[:, None]
            _, ar_t0, _ = tet_measures(P[tn])
            worst0 = np.zeros(nv)
            np.maximum.at(worst0, tn.ravel(), np.repeat(ar_t0, 4))
            q = P.copy()
            q[mover] = goal[mover]
            vol1, ar_t1, _ = tet_measures(q[tn])
            worst1 = np.zeros(nv)
            np.maximum.at(worst1, tn.ravel(), np.repeat(np.where(vol1 > vmin, ar_t1, np.inf), 4))
            cand = mover & (worst1 < worst0 - 1e-6)
            pr = rng.random(nv)
            pr[~cand] = -1.0
            nb = np.full(nv, -1.0)
            np.maximum.at(nb, e[:, 0], pr[e[:, 1]])
            np.maximum.at(nb, e[:, 1], pr[e[:, 0]])
            acc = cand & (pr > nb)  # no two accepted movers share an edge (so no tet holds two)
            q = P.copy()
            q[acc] = goal[acc]
            vol2, ar2, dih2 = tet_measures(q[tn])
            ok_t = (vol2 > vmin) & (ar2 <= np.maximum(max_aspect, ar_t0)) & (dih2 >= np.minimum(min_dihedral,
                                                                                                 TQ_dih[live]))
            worst2 = np.zeros(nv)
            np.maximum.at(worst2, tn.ravel(), np.repeat(np.where(ok_t, ar2, np.inf), 4))
            acc &= worst2 < worst0 - 1e-6
            if not acc.any():
                break
            P[acc] = goal[acc]
            moved += int(acc.sum())
            _, TQ_ar[live], TQ_dih[live] = tet_measures(P[tn])
        return moved

    collapses = 0
    tried = 0
    smoothed = 0
    keep_thick = False
    interior_only = False
    st["setup_cpu_s"] = time.process_time() - t0
    relaxed = False
    interior_only = False
    stages = [(interior_first, keep_thickness), (False, keep_thickness)] + ([(False, False)] if keep_thickness else [])
    for stage, (interior_only, keep_thick) in enumerate(stages):
        if interior_only is False and stage == 0:
            continue  # no interior-first stage
        cap = tried + max_tries_per_vertex * nv
        if keep_thickness and not keep_thick:
            relaxed = True  # the budget needs parts one tet thick: go on without the rule
            st["thickness_stage_tets"] = int(n_alive)
        if stage == 1:
            st["interior_stage_tets"] = int(n_alive)
        for rnd in range(smooth_rounds + 1):
            heap.clear()
            for r in rejected:
                r.clear()
            fails = [0] * nv  # refusals per vertex this round: after max_retries its refused edges wait a round
            for x in np.flatnonzero(alive_v).tolist():
                ver[x] += 1
            for x in np.flatnonzero(alive_v).tolist():
                for y in nbrs_of(x):
                    push(x, y)
            while heap and n_alive > target and tried < cap:
                cost, u, v, vu, vv = heapq.heappop(heap)
                if not (alive_v[u] and alive_v[v]) or ver[u] != vu or ver[v] != vv:
                    continue
                if n_alive - len(vt[u] & vt[v]) < target - 8:  # would overshoot the budget by more than one collapse
                    continue
                tried += 1
                touched = nbrs_of(u) | nbrs_of(v)
                if try_collapse(u, v):
                    collapses += 1
                    touched.discard(v)
                    rejected[v].clear()
                    ver[v] += 1  # its position and quadric changed: every edge at v gets a new cost
                    for y in nbrs_of(v):
                        push(v, y)
                        push(y, v)
                    for y in touched:  # a refused collapse near the change may pass now
                        r = rejected[y]
                        if r and fails[y] < max_retries:
                            for z, c in r.items():
                                if alive_v[z]:
                                    heapq.heappush(heap, (c, y, z, ver[y], ver[z]))
                            r.clear()
                else:
                    rejected[u][v] = cost
                    fails[u] += 1
            if n_alive <= target or rnd == smooth_rounds or tried >= cap:
                break
            smoothed += smooth_interior()
        if n_alive <= target:
            break
    st["collapse_cpu_s"] = time.process_time() - t0 - st["setup_cpu_s"]
    keep = np.flatnonzero(alive_t)
    T2 = np.array([TL[i] for i in keep.tolist()], dtype=np.int64).reshape(-1, 4)
    used = np.unique(T2)
    remap = np.full(nv, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    T2 = remap[T2]
    P2 = P[used]
    if project:
        ref = reference if reference is not None else (mesh.points, bf)
        P2 = project_to_reference(P2, T2, ref, min_volume=vmin, max_aspect=max_aspect, min_dihedral=min_dihedral)
    out = TetMesh(P2, T2, boundary_faces(T2))
    out.validate(min_volume=0.0)
    st.update(collapses=collapses, tried=tried, smoothed=smoothed, thickness_relaxed=relaxed, rejects=rejects,
              tets=int(len(T2)), vertices=int(len(P2)),
              surface_vertices=int(len(np.unique(out.surface_faces))), reached=bool(len(T2) <= target),
              cpu_s=time.process_time() - t0)
    return out


def project_to_reference(points: np.ndarray, tets: np.ndarray, reference, *, min_volume: float = 0.0,
                         max_aspect: float = 5.0, min_dihedral: float = 10.0, rounds: int = 6,
                         closest=None) -> np.ndarray:
    """Surface vertices moved towards their exact closest points on ``reference``, keeping every tet valid.

    Each round proposes the full step for every surface vertex still off; vertices of a tet that the step would
    push below ``min_volume`` or past the quality bounds (``max(max_aspect, before)``, ``min(min_dihedral,
    before)``) halve their step and try again next round.

    Returns:
        New points (V, 3) float64.
    """
    from .closest import SurfaceClosestPoint

    p = np.array(points, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    sv = np.unique(boundary_faces(t))
    if closest is None:
        closest = SurfaceClosestPoint(np.asarray(reference[0], np.float64), np.asarray(reference[1], np.int64))
    target = closest(p[sv])
    step = np.ones(len(sv))
    vol0, ar0, dih0 = tet_measures(p[t])
    ar_lim = np.maximum(max_aspect, ar0)
    dih_lim = np.minimum(min_dihedral, dih0)
    in_sv = np.full(len(p), -1, dtype=np.int64)
    in_sv[sv] = np.arange(len(sv))
    touching = np.flatnonzero((in_sv[t] >= 0).any(axis=1))
    tt = t[touching]
    done = np.zeros(len(sv), dtype=bool)
    for _ in range(rounds):
        active = ~done & (step > 1e-3)
        if not active.any():
            break
        q = p.copy()
        q[sv[active]] += step[active, None] * (target[active] - p[sv[active]])
        vol, ar, dih = tet_measures(q[tt])
        bad = ~((vol > min_volume) & (ar <= ar_lim[touching]) & (dih >= dih_lim[touching]))
        blame = np.zeros(len(sv), dtype=bool)
        bi = in_sv[tt[bad]]
        blame[bi[bi >= 0]] = True
        ok = active & ~blame
        p[sv[ok]] = q[sv[ok]]
        # the accepted moves stay; the rest halve and try again (from the new positions)
        done |= ok & (step >= 1.0)
        target_left = ok & (step < 1.0)
        step[blame & active] *= 0.5
        step[target_left] = 1.0
    # moves accepted in one round were checked together: a tet with an accepted and a refused vertex may fail;
    # put the vertices of failing tets back until none fails (all back is the valid input)
    p0 = np.asarray(points, dtype=np.float64)
    for _ in range(20):
        vol, ar, dih = tet_measures(p[tt])
        bad = ~((vol > min_volume) & (ar <= ar_lim[touching]) & (dih >= dih_lim[touching]))
        if not bad.any():
            return p
        revert = np.unique(tt[bad])
        p[revert] = p0[revert]
    return p0.copy()


def spanning_tets(tets: np.ndarray) -> np.ndarray:
    """Tets that span the body: four boundary vertices and an edge that is not a boundary edge, (k,) int64.

    Where a part is one tet thick every tet spans it; :func:`coarsen_to_budget` (``keep_thickness``) makes none.
    """
    t = np.asarray(tets, dtype=np.int64)
    bf = boundary_faces(t).astype(np.int64)
    nv = int(t.max()) + 1
    surf = np.zeros(nv, dtype=bool)
    surf[bf.ravel()] = True
    be = np.sort(bf[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    bkeys = np.unique(be[:, 0] * nv + be[:, 1])
    cand = np.flatnonzero(surf[t].all(axis=1))
    e = np.sort(t[cand][:, np.array(_EDGES)], axis=2)  # (k, 6, 2)
    inner = ~np.isin(e[..., 0] * nv + e[..., 1], bkeys)
    return cand[inner.any(axis=1)]

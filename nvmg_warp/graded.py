"""A graded template: fine Kuhn tets at the surface, coarse ones inside (issue 13, tet budgets), numpy only.

The uniform template spends most of a tet budget in the interior (at 3000 tets a shape is ~8-16 voxels
across).  Here the same surface is made with far fewer tets:

1. the fine occupancy grid (``voxelize_mesh`` at the fine pitch ``h``) is cleaned by
   :func:`nvmg_warp.tetra.make_manifold`, exactly as for the uniform template;
2. a coarse grid of cubes ``2^L`` fine cells wide covering it is split into Kuhn tets (6 a cube, vertex order
   along the path ``x0 -> x0 + e_a -> x0 + e_a + e_b -> x0 + (1, 1, 1)``, tag 3);
3. every tet closer than ``margin x its size`` to the boundary of the fine grid (a voxel with a face
   neighbour of the other occupancy) is bisected by **Maubach's newest-vertex bisection** (Maubach 1995;
   Traxler 1997 for the Kuhn/Freudenthal triangulation): a tet ``(x0, x1, x2, x3)`` of tag ``k`` is cut at
   the midpoint ``z`` of its refinement edge ``x0 xk`` into ``(x0 .. x_{k-1}, z, x_{k+1} .. x3)`` and
   ``(x1 .. xk, z, x_{k+1} .. x3)``, both of tag ``k - 1`` (3 after 1).  **Conforming closure**: every tet
   holding an edge that was cut is cut too (at its own refinement edge, repeated until none holds a cut
   edge), so the mesh never has a hanging vertex.  Three generations make a cube's 6 Kuhn tets into the
   (reflected) Kuhn tets of its 8 half cubes: the tets fall into 3 similarity classes whatever the depth,
   so their quality is bounded by construction (aspect ratio <= 2.7 before the deformation,
   :func:`bisection_quality`);
4. after ``3 L`` generations the tets at the boundary are the Kuhn tets of single fine voxels; a tet is kept
   when the fine voxel holding its centroid is filled (tets away from the boundary cover voxels that are all
   filled or all empty, by the margin test), so the kept tets are exactly the filled fine voxels, and the
   boundary is the same 2-manifold staircase as the uniform template's at pitch ``h`` (every surface
   vertex and triangle of the fine size), with coarse tets inside.

Every vertex is on the fine lattice (integer coordinates in fine cells: a midpoint of a refinement edge of a
cube of side ``2^l`` is a multiple of ``2^(l-1)``), so the construction is exact.  The deformation
(:func:`nvmg_warp.optim.deform`, with ``cell_size = h``) then runs unchanged: its length unit is the fine
cell, the surface lives at the fine size, and the flip-free step bound is per tet.

:func:`graded_fit_surface` is :func:`nvmg_warp.targets.fit_surface` (close fit, ``trim=False``) on a graded
template; :func:`graded_budget` searches the fine pitch whose graded, peeled template has ``target`` tets
(+-10 %), the continuous-cell-size search of :func:`nvmg_warp.pipeline.fit_tet_budget`.
"""

from __future__ import annotations

import time
from itertools import permutations

import numpy as np

from .errors import InvalidVoxelError, NvmgError
from .mesh import TET_FACES, TetMesh, signed_volumes
from .tetra import Template, _boundary_faces, make_manifold
from .voxelize import VoxelGrid

__all__ = ["graded_template", "graded_fit_template", "graded_fit_surface", "graded_budget", "mesh_graded",
           "bisection_quality",
           "refine_kuhn", "conformity_report", "GRADED_MARGIN", "GRADED_LEVELS"]

#: Default margin: a tet is refined while the fine boundary is within ``margin x its edge scale`` of it.
GRADED_MARGIN = 0.0
#: Default most levels: coarse cubes at most ``2^GRADED_LEVELS`` fine cells wide.
GRADED_LEVELS = 4
#: Adaptive surface of :func:`mesh_graded` when none is passed (keyword arguments of :func:`graded_template`'s
#: ``flat_tol`` / ``surface_levels``; ``None``: off, every boundary tet at the fine size).  Off: on the budget curve
#: it was not closer than the fine boundary (docs/session8_graded.md).
GRADED_ADAPTIVE: dict | None = None

# local edges (i, j) of a tet, i < j, as TET_EDGES
_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


def _kuhn_paths() -> np.ndarray:
    """(6, 4, 3) int64: the Kuhn tets of the unit cube as vertex paths 0 -> e_a -> e_a + e_b -> (1, 1, 1)."""
    out = []
    for perm in permutations(range(3)):
        p = np.zeros((4, 3), dtype=np.int64)
        for k in range(3):
            p[k + 1] = p[k]
            p[k + 1, perm[k]] = 1
        out.append(p)
    return np.array(out)


KUHN_PATHS = _kuhn_paths()


class _Lattice:
    """Linear ids of the points of an integer lattice ``[0, n_x] x [0, n_y] x [0, n_z]`` (fine-cell units)."""

    def __init__(self, dims):
        self.n = np.asarray(dims, dtype=np.int64) + 1
        self.size = int(np.prod(self.n))

    def key(self, c: np.ndarray) -> np.ndarray:
        return (c[..., 0] * self.n[1] + c[..., 1]) * self.n[2] + c[..., 2]

    def coords(self, k: np.ndarray) -> np.ndarray:
        z = k % self.n[2]
        y = (k // self.n[2]) % self.n[1]
        x = k // (self.n[1] * self.n[2])
        return np.stack([x, y, z], axis=-1)


def _bisect(tets: np.ndarray, tag: np.ndarray, gen: np.ndarray, which: np.ndarray, lat: _Lattice):
    """Maubach bisection of the tets ``which`` (bool (T,)); returns the new (tets, tag, gen) arrays.

    ``tets`` (T, 4) int64 lattice ids in Maubach order, ``tag`` (T,) int8 in {1, 2, 3}, ``gen`` (T,) int16.
    """
    idx = np.flatnonzero(which)
    if len(idx) == 0:
        return tets, tag, gen
    t, k = tets[idx], tag[idx].astype(np.int64)
    x0 = lat.coords(t[:, 0])
    xk = lat.coords(t[np.arange(len(t)), k])
    z = lat.key((x0 + xk) // 2)
    c1 = t.copy()
    c2 = np.empty_like(t)
    rows = np.arange(len(t))
    c1[rows, k] = z  # (x0 .. x_{k-1}, z, x_{k+1} .. x3)
    for j in range(4):  # (x1 .. xk, z, x_{k+1} .. x3)
        src = np.where(j < k, j + 1, j)
        c2[:, j] = t[rows, src]
    c2[rows, k] = z
    nk = np.where(k > 1, k - 1, 3).astype(np.int8)
    keep = ~which
    ng = gen[idx] + 1
    return (np.concatenate([tets[keep], c1, c2]), np.concatenate([tag[keep], nk, nk]),
            np.concatenate([gen[keep], ng, ng]))


def _edge_keys(tets: np.ndarray, lat: _Lattice) -> np.ndarray:
    a, b = tets[:, _EDGES[:, 0]], tets[:, _EDGES[:, 1]]
    return np.minimum(a, b) * lat.size + np.maximum(a, b)


def _ref_edge_keys(tets: np.ndarray, tag: np.ndarray, lat: _Lattice) -> np.ndarray:
    a = tets[:, 0]
    b = tets[np.arange(len(tets)), tag.astype(np.int64)]
    return np.minimum(a, b) * lat.size + np.maximum(a, b)


def refine_kuhn(coarse_shape, side: int, need, *, max_rounds: int = 64, max_tets: int = 5_000_000,
                stats: dict | None = None):
    """Conforming newest-vertex refinement of the Kuhn triangulation of a grid of cubes.

    Args:
        coarse_shape: Cubes along x, y, z of the coarse grid (3 ints).
        side: Cube side in fine cells, a power of two.
        need: ``need(coords (T, 4, 3) int64, gen (T,) int16) -> (T,) bool``: the tets to bisect this round.
        max_rounds: Most rounds of marking.
        max_tets: Raise :class:`~nvmg_warp.errors.NvmgError` above this many tets.
        stats: Filled with ``rounds``, ``closure_bisections`` (tets cut only to keep the mesh conforming).

    Returns:
        ``(coords (V, 3) int64 [fine cells], tets (T, 4) int64 in Maubach order, gen (T,) int16, lattice)``;
        orientation not fixed (see :func:`graded_template`).
    """
    cs = np.asarray(coarse_shape, dtype=np.int64)
    lat = _Lattice(cs * side)
    cubes = np.stack(np.meshgrid(*[np.arange(n) for n in cs], indexing="ij"), axis=-1).reshape(-1, 3) * side
    coords = cubes[:, None, None, :] + side * KUHN_PATHS[None]  # (C, 6, 4, 3)
    tets = lat.key(coords.reshape(-1, 4, 3))
    tag = np.full(len(tets), 3, dtype=np.int8)
    gen = np.zeros(len(tets), dtype=np.int16)
    closure = 0
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        mark = need(lat.coords(tets), gen)
        if not mark.any():
            break
        cut = np.unique(_ref_edge_keys(tets[mark], tag[mark], lat))
        tets, tag, gen = _bisect(tets, tag, gen, mark, lat)
        while True:  # closure: a tet holding a cut edge is cut at its own refinement edge
            hit = np.isin(_edge_keys(tets, lat), cut).any(axis=1)
            if not hit.any():
                break
            closure += int(hit.sum())
            cut = np.union1d(cut, _ref_edge_keys(tets[hit], tag[hit], lat))
            tets, tag, gen = _bisect(tets, tag, gen, hit, lat)
            if len(tets) > max_tets:
                raise NvmgError(f"graded refinement: more than {max_tets} tets")
    used, inv = np.unique(tets.ravel(), return_inverse=True)
    if stats is not None:
        stats.update(rounds=rounds, closure_bisections=closure)
    return lat.coords(used), inv.reshape(-1, 4), gen, lat


def _integral(a: np.ndarray) -> np.ndarray:
    s = np.zeros(tuple(n + 1 for n in a.shape), dtype=np.int64)
    s[1:, 1:, 1:] = a.astype(np.int64).cumsum(0).cumsum(1).cumsum(2)
    return s


def _box_sum(s: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Sum over voxels ``lo <= i < hi`` (per row, (T, 3) int64, clipped) from the integral image ``s``.

    Returns:
        (T,) of ``s``'s dtype (int64 counts or float64 moments).
    """
    n = np.array(s.shape) - 1
    lo = np.clip(lo, 0, n)
    hi = np.clip(hi, lo, n)
    out = np.zeros(len(lo), dtype=s.dtype)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                x = np.where(dx, hi[:, 0], lo[:, 0])
                y = np.where(dy, hi[:, 1], lo[:, 1])
                z = np.where(dz, hi[:, 2], lo[:, 2])
                sign = 1 if (3 - dx - dy - dz) % 2 == 0 else -1  # + when an even number of lo corners
                out += sign * s[x, y, z]
    return out


def boundary_voxels(occ: np.ndarray) -> np.ndarray:
    """(rx, ry, rz) bool: voxels with a face neighbour of the other occupancy (both sides; outside = empty)."""
    o = np.asarray(occ, dtype=bool)
    p = np.pad(o, 1)
    b = np.zeros_like(o)
    c = p[1:-1, 1:-1, 1:-1]
    for ax in range(3):
        for s in (-1, 1):
            sl = [slice(1, -1)] * 3
            sl[ax] = slice(1 + s, p.shape[ax] - 1 + s)
            b |= p[tuple(sl)] != c
    return b


def graded_template(grid: VoxelGrid, *, levels: int | None = None, margin: float = GRADED_MARGIN,
                    clean: bool = True, stats: dict | None = None, surface=None, flat_tol: float = 0.1,
                    surface_levels: int = 2) -> Template:
    """The graded Kuhn template of ``grid``: fine at the boundary, coarse (down to ``2^levels`` cells) inside.

    Args:
        grid: Fine occupancy grid (``voxelize_mesh`` at the fine pitch) and its placement [m].
        levels: Coarse cube side ``2^levels`` fine cells (``None``: the most, up to :data:`GRADED_LEVELS`, whose
            cube fits the grid's smallest side).  0 gives the uniform Kuhn template (the same tets as
            :func:`nvmg_warp.tetra.voxels_to_tets`, ordered otherwise).
        margin: A tet is bisected while a boundary voxel lies within ``margin x`` its edge scale (cube side of
            its generation, fine cells) of its bounding box: the width of each level's band, so the number of
            tets grows with it (0: only tets whose box holds a boundary voxel).
        clean: Run :func:`~nvmg_warp.tetra.make_manifold` first (as ``voxels_to_tets``).
        stats: Filled with ``levels``, ``rounds``, ``closure_bisections``, ``all_tets`` (before the inside test),
            ``seconds``.
        surface: ``(vertices [m] (n, 3), faces (m, 3))`` of the input: **adaptive surface**.  A tet at the boundary
            then stays coarse (at most ``2^surface_levels`` fine cells) where the input inside its box (one fine
            cell wider) is flat: the RMS distance of area-uniform samples from their least-squares plane below
            ``flat_tol`` fine cells (from 10 integral images of the samples' moments, O(1) a tet).  The kept tets
            are then those whose centroid's fine voxel is filled, and the boundary is made manifold by filling
            the stars of its non-manifold edges and vertices (:func:`manifold_tets`); the surface is no longer
            the voxel staircase, and its triangles are of several sizes.  ``None``: every boundary tet fine.
        flat_tol: See ``surface`` [fine cells].
        surface_levels: See ``surface``.

    Returns:
        A :class:`~nvmg_warp.tetra.Template`: positively oriented tets, ``cell_size`` = the fine pitch [m],
        ``grid`` = the cleaned fine grid, ``voxel_index`` (T, 3) int32 = the fine voxel of each tet's centroid.
        Its boundary is the boundary of the filled fine voxels (a closed 2-manifold).  The template also carries
        ``tet_level`` (T,) int16: the bisection generation of each tet (``3 levels`` at the fine size; its edge
        scale is ``2^(levels - gen / 3)`` cells), as an attribute.

    Raises:
        InvalidVoxelError: empty grid, or a non-manifold grid with ``clean=False``.
    """
    t0 = time.process_time()
    occ = np.asarray(grid.occupancy, dtype=bool)
    if not occ.any():
        raise InvalidVoxelError("voxel grid is empty: nothing to mesh")
    origin = np.asarray(grid.origin, dtype=np.float64)
    if clean:
        if occ[[0, -1]].any() or occ[:, [0, -1]].any() or occ[:, :, [0, -1]].any():
            occ = np.pad(occ, 1)
            origin = origin - grid.pitch
        occ = make_manifold(occ)
    else:
        from .tetra import nonmanifold_vertices

        if nonmanifold_vertices(occ).size:
            raise InvalidVoxelError("voxel grid has non-manifold vertices")
    if levels is None:
        levels = int(np.clip(np.floor(np.log2(max(min(occ.shape), 1))), 0, GRADED_LEVELS))
    levels = int(levels)
    if levels < 0:
        raise ValueError(f"levels must be >= 0, got {levels}")
    side = 1 << levels
    cs = -(-np.array(occ.shape) // side)
    full = np.zeros(tuple(cs * side), dtype=bool)
    full[:occ.shape[0], :occ.shape[1], :occ.shape[2]] = occ
    bsum = _integral(boundary_voxels(full))
    fine_gen = 3 * levels
    moments = None
    if surface is not None and levels > 0:
        moments = _sample_moments(surface, full.shape, origin, float(grid.pitch))
    max_surface_scale = float(1 << max(int(surface_levels), 0))

    def need(c: np.ndarray, gen: np.ndarray) -> np.ndarray:
        out = gen < fine_gen
        if not out.any():
            return out
        i = np.flatnonzero(out)
        scale = side / np.exp2(gen[i] // 3)  # cube side of the tet's generation [cells]
        m = np.ceil(margin * scale).astype(np.int64)
        lo = c[i].min(axis=1) - m[:, None]
        hi = c[i].max(axis=1) + m[:, None]
        near = _box_sum(bsum, lo, hi) > 0
        if moments is not None:
            lo1, hi1 = c[i].min(axis=1) - 1, c[i].max(axis=1) + 1
            flat = (scale <= max_surface_scale) & (_plane_rms(moments, lo1, hi1) < flat_tol)
            near &= ~flat
        out[i] = near
        return out

    st: dict = {}
    coords, tets, gen, _ = refine_kuhn(cs, side, need, stats=st)
    cen = coords[tets].sum(axis=1)  # 4 x centroid [cells]
    vox = cen // 4
    keep = full[vox[:, 0], vox[:, 1], vox[:, 2]]
    if moments is not None:
        # a coarse tet at the boundary: kept when most of it is filled (the filled share of 11 points in it)
        big = gen < fine_gen
        if big.any():
            w = np.array([[1, 1, 1, 1]] + [[5 if i == j else 1 for i in range(4)] for j in range(4)]
                         + [[3 if i in (a, b) else 1 for i in range(4)] for a, b in _EDGES], dtype=np.float64)
            w /= w.sum(axis=1, keepdims=True)
            pts = np.einsum("kj,tjd->tkd", w, coords[tets[big]].astype(np.float64))
            iv = np.clip(np.floor(pts).astype(np.int64), 0, np.array(full.shape) - 1)
            frac = keep.astype(np.float64)
            frac[big] = full[iv[..., 0], iv[..., 1], iv[..., 2]].mean(axis=1)
            keep[big] = frac[big] >= 0.5
        else:
            frac = None
        keep, st["manifold_added"] = manifold_tets(tets, keep, fill=frac)
    tets, gen, vox = tets[keep], gen[keep], vox[keep]
    used, inv = np.unique(tets.ravel(), return_inverse=True)
    tets = inv.reshape(-1, 4)
    points = origin + coords[used].astype(np.float64) * grid.pitch
    vol = signed_volumes(points, tets)
    neg = vol < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    faces = _boundary_faces(tets)
    mesh = TetMesh(points, tets, faces)
    tpl = Template(mesh=mesh, surface_vertices=np.unique(faces).astype(np.int64), surface_faces=mesh.surface_faces,
                   cell_size=float(grid.pitch), voxel_index=vox.astype(np.int32),
                   grid=VoxelGrid(full, origin, grid.pitch))
    tpl.tet_level = gen
    if stats is not None:
        stats.update(levels=levels, all_tets=int(len(keep)), seconds=time.process_time() - t0, **st)
    return tpl


def _sample_moments(surface, shape, origin, pitch: float, *, per_cell: float = 6.0, max_samples: int = 400_000):
    """Integral images (11 channels, float64) of area-uniform input samples binned into the fine voxels.

    Channels: count, sum of x, y, z, and of xx, yy, zz, xy, xz, yz [fine cells, relative to the grid origin].
    """
    from .quality import sample_surface

    v = np.asarray(surface[0], dtype=np.float64)
    f = np.asarray(surface[1], dtype=np.int64)
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum()
    n = int(np.clip(per_cell * area / pitch**2, 2000, max_samples))
    p = (sample_surface(v, f, n, seed=5) - origin) / pitch
    ijk = np.floor(p).astype(np.int64)
    ok = ((ijk >= 0) & (ijk < np.asarray(shape))).all(axis=1)
    p, ijk = p[ok], ijk[ok]
    cols = [np.ones(len(p)), p[:, 0], p[:, 1], p[:, 2], p[:, 0] ** 2, p[:, 1] ** 2, p[:, 2] ** 2,
            p[:, 0] * p[:, 1], p[:, 0] * p[:, 2], p[:, 1] * p[:, 2]]
    lin = np.ravel_multi_index(tuple(ijk.T), shape)
    out = []
    for c in cols:
        a = np.bincount(lin, weights=c, minlength=int(np.prod(shape))).reshape(shape)
        s = np.zeros(tuple(k + 1 for k in shape))
        s[1:, 1:, 1:] = a.cumsum(0).cumsum(1).cumsum(2)
        out.append(s)
    return out


def _plane_rms(moments, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """RMS distance [fine cells] of the samples in voxels ``lo <= i < hi`` from their least-squares plane (T,).

    0 where fewer than 3 samples fall in the box (nothing to resolve there).
    """
    m = [_box_sum(s, lo, hi) for s in moments]
    n = m[0]
    ok = n >= 3
    out = np.zeros(len(n))
    if not ok.any():
        return out
    nn = n[ok]
    mu = np.stack([m[1][ok], m[2][ok], m[3][ok]], axis=1) / nn[:, None]
    c = np.zeros((len(nn), 3, 3))
    c[:, 0, 0], c[:, 1, 1], c[:, 2, 2] = m[4][ok] / nn, m[5][ok] / nn, m[6][ok] / nn
    c[:, 0, 1] = c[:, 1, 0] = m[7][ok] / nn
    c[:, 0, 2] = c[:, 2, 0] = m[8][ok] / nn
    c[:, 1, 2] = c[:, 2, 1] = m[9][ok] / nn
    c -= mu[:, :, None] * mu[:, None, :]
    out[ok] = np.sqrt(np.maximum(np.linalg.eigvalsh(c)[:, 0], 0.0))
    return out


def nonmanifold_boundary(tets: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Vertices of the kept tets' boundary at a non-manifold edge (> 2 boundary faces) or vertex (> 1 fan), int64."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    kt = np.asarray(tets, dtype=np.int64)[keep]
    if len(kt) == 0:
        return np.zeros(0, dtype=np.int64)
    f = _boundary_faces(kt).astype(np.int64)
    e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)  # edge k of face j at 3 j + k
    nv = int(kt.max()) + 1
    key = e[:, 0] * nv + e[:, 1]
    order = np.argsort(key, kind="stable")
    sk = key[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    counts = np.diff(np.r_[starts, len(sk)])
    bad = set(e[order[starts[counts > 2]]].ravel().tolist())
    # fans: incidence (face j, corner k) nodes 3 j + k; faces across a manifold edge join both ends' incidences
    two = starts[counts == 2]
    fa, fb = order[two] // 3, order[two + 1] // 3
    ea = e[order[two]]
    rows, cols = [], []
    for end in (0, 1):
        vtx = ea[:, end]
        ka = np.argmax(f[fa] == vtx[:, None], axis=1)
        kb = np.argmax(f[fb] == vtx[:, None], axis=1)
        rows.append(3 * fa + ka)
        cols.append(3 * fb + kb)
    r, c = np.concatenate(rows), np.concatenate(cols)
    g = coo_matrix((np.ones(len(r)), (r, c)), shape=(3 * len(f), 3 * len(f)))
    _, lab = connected_components(g, directed=False)
    vert = f.ravel()
    pairs = np.unique(np.stack([vert, lab], axis=1), axis=0)
    fans = np.bincount(pairs[:, 0], minlength=nv)
    bad.update(np.flatnonzero(fans > 1).tolist())
    return np.array(sorted(bad), dtype=np.int64)


def manifold_tets(tets: np.ndarray, keep: np.ndarray, *, max_rounds: int = 32,
                  fill: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """Grow ``keep`` ((T,) bool) until its boundary is a 2-manifold: fill the stars of non-manifold vertices.

    The analogue of :func:`nvmg_warp.tetra.make_manifold` for a tet set of a conforming mesh (which only grows).
    With ``fill`` ((T,) float, the filled share of each tet) a round first adds only the partly filled tets of
    the stars, and the whole stars when there are none.

    Returns:
        ``(keep, added tets)``.
    """
    keep = np.asarray(keep, dtype=bool).copy()
    t = np.asarray(tets, dtype=np.int64)
    added = 0
    for _ in range(max_rounds):
        bad = nonmanifold_boundary(t, keep)
        if len(bad) == 0:
            return keep, added
        star = np.isin(t, bad).any(axis=1) & ~keep
        if not star.any():
            break
        if fill is not None and (star & (fill > 0)).any():
            star &= fill > 0
        keep |= star
        added += int(star.sum())
    raise InvalidVoxelError(f"graded template: boundary still non-manifold after {max_rounds} rounds")


def conformity_report(tets: np.ndarray) -> dict:
    """Face-sharing counts of a tet mesh: ``max_face_use`` (2 when conforming), ``boundary_faces``.

    A hanging vertex shows as a face held once that is not on the boundary of the meshed region; the tests
    compare the held-once faces against the voxel boundary.
    """
    t = np.sort(np.asarray(tets, dtype=np.int64)[:, TET_FACES].reshape(-1, 3), axis=1)
    _, cnt = np.unique(t, axis=0, return_counts=True)
    return {"max_face_use": int(cnt.max()), "boundary_faces": int((cnt == 1).sum())}


def bisection_quality() -> dict:
    """Aspect ratio and smallest dihedral [deg] of the tets of a cube refined uniformly over 3 generations.

    The similarity classes of Kuhn tets under Maubach bisection: the bound of a graded template before the
    deformation.
    """
    from .quality import dihedral_angles, tet_aspect_ratio

    out = {}
    for g in range(4):
        coords, tets, gen, _ = refine_kuhn((1, 1, 1), 8, lambda c, gg, g=g: gg < g)
        p = coords.astype(np.float64)
        t = tets.copy()
        neg = signed_volumes(p, t) < 0
        t[neg] = t[neg][:, [0, 2, 1, 3]]
        out[g] = (float(tet_aspect_ratio(p, t).max()), float(dihedral_angles(p, t).min()))
    return out


# ------------------------------------------------------------------------------------------ close fit


def graded_fit_template(grid: VoxelGrid, vertices, faces, *, levels: int | None = None, margin: float = GRADED_MARGIN,
                        device=None, angle_deg: float = 40.0, stats: dict | None = None, adaptive: dict | None = None):
    """:func:`nvmg_warp.targets.fit_template` on the graded template of ``grid``.

    The graded template (:func:`graded_template`), the feature-aware targets of its surface vertices
    (:class:`~nvmg_warp.targets.FeatureTargets`, cell size = the fine pitch: every surface vertex is at the fine
    size), the boundary tets whose four targets are flat peeled (:func:`~nvmg_warp.targets.flat_tets`).

    With ``adaptive`` (keyword arguments of :func:`graded_template`'s adaptive surface: ``flat_tol``,
    ``surface_levels``) the boundary stays coarse where the input is flat; a tet then counts as flat when the
    det of its four targets is below a quarter of its own template det (not of a fine cell's).

    Returns:
        ``(peeled template, targets, unpeeled template)``.
    """
    from .targets import FeatureTargets
    from .tetra import peel_template

    extra = {} if adaptive is None else dict(adaptive, surface=(vertices, faces))
    tpl = graded_template(grid, levels=levels, margin=margin, stats=stats, **extra)
    tg = FeatureTargets(vertices, faces, cell_size=tpl.cell_size, angle_deg=angle_deg, device=device).bind(tpl)
    xs = tpl.mesh.points[tpl.surface_vertices]
    peeled, _ = peel_template(tpl, _flat_tets(tpl, tg(xs)))
    tg.bind(peeled)
    return peeled, tg, tpl


def _flat_tets(template: Template, targets: np.ndarray, *, det_ratio: float = 0.25) -> np.ndarray:
    """:func:`nvmg_warp.targets.flat_tets` against each tet's own template det (fine or coarse), (T,) bool."""
    p0 = template.mesh.points
    p = p0.copy()
    p[template.surface_vertices] = targets
    on = np.zeros(len(p), dtype=bool)
    on[template.surface_vertices] = True
    t = template.mesh.tets

    def det(x):
        a = x[t[:, 0]]
        return np.einsum("ij,ij->i", x[t[:, 1]] - a, np.cross(x[t[:, 2]] - a, x[t[:, 3]] - a))

    return on[t].all(axis=1) & (np.abs(det(p)) < det_ratio * np.abs(det(p0)))


def graded_fit_surface(grid: VoxelGrid, vertices, faces, *, config=None, device=None, seed: int = 0, callback=None,
                       levels: int | None = None, margin: float = GRADED_MARGIN, retries: int = 1,
                       fallback: bool = True, stats: dict | None = None, adaptive: dict | None = None):
    """The close fit of :func:`nvmg_warp.targets.fit_surface` (``trim=False``) on a graded template.

    The same stages in the same order: main deformation (feature targets, tangential relaxation), the QEF stage
    (:data:`~nvmg_warp.targets.QEF_STAGE`) with its fold handling, the least-squares stage
    (:data:`~nvmg_warp.targets.LS_STAGE`), and, while the surface self-intersects, the plain deformation of the
    unpeeled graded template (``DeformConfig()``, closest points), the one with fewer pairs kept.  Flip-free as
    ``deform`` (the step bound is per tet; coarse tets only have larger dets in the fine-cell unit).

    Args:
        grid: Fine occupancy grid of the input (``voxelize_mesh`` at the fine pitch), in the input's frame.
        vertices: Input surface vertices [m], (n, 3) float.
        faces: Input triangles, (m, 3) int.
        config: Deformation settings (default :func:`nvmg_warp.targets.fit_config`).
        device: Warp device.
        seed: Seed of the deformation's noise.
        callback: Per-step callback of the deformation.
        levels: Coarse levels of :func:`graded_template`.
        margin: Band margin of :func:`graded_template`.
        retries: Re-runs of a folded fit (:func:`nvmg_warp.targets.deform_fitted`).
        fallback: Run the plain deformation when the fit self-intersects, keep the one with fewer pairs.
        stats: Filled with ``info``.
        adaptive: :func:`graded_fit_template` (``None``: the boundary at the fine size everywhere).

    Returns:
        ``(template, DeformResult, self_intersecting_pairs (k, 2) int64, info)``: ``info`` has ``runs``,
        ``fallback``, ``template_tets`` (before peeling) and the template's ``stats``.
    """
    from .closest import SurfaceClosestPoint
    from .config import DeformConfig
    from .optim import deform
    from .quality import self_intersections
    from .targets import LS_STAGE, QEF_STAGE, _fit_finish, fit_config, ls_stage

    st: dict = {}
    template, targets, full = graded_fit_template(grid, vertices, faces, levels=levels, margin=margin, device=device,
                                                  stats=st, adaptive=adaptive)
    cfg = config if config is not None else fit_config()
    ls = dict(LS_STAGE) if LS_STAGE is not None else None
    qef_snap = bool(ls.pop("qef_snap", True)) if ls is not None else True
    qargs = dict(QEF_STAGE) if QEF_STAGE is not None else None
    if qargs is not None:
        k = min(int(qargs.get("steps", 10)), cfg.steps // 6)
        qargs["steps"] = k
        main_steps = int(qargs.pop("main_steps", cfg.steps - k))
        r1 = deform(template, targets, config=cfg.replace(snap_final=False, steps=main_steps), device=device,
                    seed=seed, callback=callback)
        main = {"template": template, "targets": targets, "result": r1, "si": None, "runs": 1, "qef": qargs,
                "main_steps": main_steps}
    else:
        from .targets import deform_fitted

        r1, si1, runs1 = deform_fitted(template, targets, config=cfg, device=device, seed=seed, callback=callback,
                                       retries=retries)
        main = {"template": template, "targets": targets, "result": r1, "si": si1, "runs": runs1, "qef": None}
    template, res, si, runs = _fit_finish(main, vertices, faces, cfg=cfg, qef_snap=qef_snap, device=device, seed=seed,
                                          callback=callback, retries=retries, trimmed=False)
    if ls is not None and len(si) == 0:
        res, si = ls_stage(template, res, vertices, faces, config=cfg, device=device, seed=seed, callback=callback,
                           **ls)
        runs += 1
    info = {"runs": runs, "fallback": False, "template_tets": int(full.mesh.tet_count), "template": st}
    if len(si) and fallback:
        r0 = deform(full, SurfaceClosestPoint(vertices, faces, device=device), config=DeformConfig(), device=device,
                    seed=seed, callback=callback)
        si0 = self_intersections(r0.points, full.surface_faces)
        info["runs"] += 1
        if len(si0) < len(si):
            template, res, si = full, r0, si0
            info["fallback"] = True
    if stats is not None:
        stats.update(info)
    return template, res, si, info


# ------------------------------------------------------------------------------------------ tet budget


def graded_budget(vertices, faces, target_tets: int, *, levels: int | None = None, margin: float = GRADED_MARGIN,
                  tolerance: float = 0.10, device=None, max_iter: int = 14, adaptive: dict | None = None,
                  peeled: bool = True) -> dict:
    """The fine pitch whose peeled graded template (:func:`graded_fit_template`) has ``target_tets`` tets.

    The continuous cell-size search of :func:`nvmg_warp.pipeline.fit_tet_budget` (secant on ``log count`` vs
    ``log pitch``, bisection when it leaves the bracket, then sub-cell grid shifts at the nearest pitches),
    counting what the close fit meshes: the graded template less its flat boundary tets.

    Args:
        vertices: Surface vertices [m] in the frame it will be meshed in, (n, 3) float.
        faces: Triangles, (m, 3) int.
        target_tets: Desired tets (> 0).
        levels: Coarse levels of :func:`graded_template`.
        margin: Band margin of :func:`graded_template`.
        tolerance: Accepted relative error.
        device: Warp device of the voxelization and the BVH.
        max_iter: Most pitches of the secant search.
        adaptive: :func:`graded_fit_template`.
        peeled: Count the peeled template (what the close fit meshes); False: the graded template itself (what
            the plain deformation meshes).

    Returns:
        dict: ``pitch`` [m], ``phase``, ``tet_count``, ``tried`` (pitch -> count), ``grid`` (the fine grid found).

    Raises:
        NvmgError: no pitch comes within the tolerance.
    """
    from .pipeline import RESOLUTION_MAX, _secant_log, _voxelize, shift_scan
    from .targets import FeatureTargets
    from .tetra import peel_template

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    used = v[np.unique(f)]
    ext = float((used.max(0) - used.min(0)).max())
    tg = FeatureTargets(v, f, cell_size=ext / 32, device=device)
    grids: dict = {}

    def count(p: float, phase: float = 0.0) -> int:
        g = _voxelize(v, f, resolution=None, pitch=p, padding=1, device=device, phase=phase)
        grids[(p, phase)] = g
        extra = {} if adaptive is None else dict(adaptive, surface=(v, f))
        tpl = graded_template(g, levels=levels, margin=margin, **extra)
        if not peeled:
            return int(tpl.mesh.tet_count)
        tg.cell = float(tpl.cell_size)
        tg.bind(tpl)
        return int(peel_template(tpl, _flat_tets(tpl, tg(tpl.mesh.points[tpl.surface_vertices])))[0].mesh.tet_count)

    tri = v[f]
    vol = abs(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)
    vol = vol if vol > 1e-3 * ext**3 else 0.2 * ext**3
    x0 = 0.8 * (6.0 * vol / target_tets) ** (1.0 / 3.0)  # finer than the uniform grid's cell
    tried: dict[float, int] = {}
    best = _secant_log(tried, target_tets, x0, count, tolerance=tolerance, max_iter=max_iter, exponent=2.5,
                       lo=ext / RESOLUTION_MAX, hi=ext / 2.0)
    best, phase = shift_scan(tried, best, target_tets, count, tolerance)
    c = tried[best]
    if abs(c - target_tets) > tolerance * target_tets:
        shown = ", ".join(f"{k:.4g}: {n}" for k, n in sorted(tried.items()))
        raise NvmgError(f"graded: no cell size gives {target_tets} tets within {tolerance:.0%} "
                        f"(pitch -> tets: {shown})")
    return {"pitch": float(best), "phase": phase, "tet_count": int(c), "tried": dict(tried),
            "grid": grids[(best, phase)]}


def mesh_graded(vertices, faces, target_tets: int, *, config=None, device=None, seed: int = 0, callback=None,
                quality: bool = True, levels: int | None = None, margin: float = GRADED_MARGIN,
                coarsen: bool = False, coarsen_factor: float = 6.0, coarsen_max: int = 100_000,
                adaptive: dict | None = None, coarsen_args: dict | None = None):
    """Mesh a surface to a tet budget with the graded template (``budget_method="graded"``).

    In a local frame centred on the surface's bounding box (as :func:`nvmg_warp.pipeline.mesh_surface`):
    :func:`graded_budget` finds the fine pitch, :func:`graded_fit_surface` fits the template.  With ``coarsen``
    the graded fit is made at ``coarsen_factor x`` the budget (at most ``max(coarsen_max, 2 x budget)``, as
    :data:`nvmg_warp.pipeline.COARSEN_FINE_FACTOR` / ``COARSEN_FINE_MAX``; +-25 %) and reduced by
    :func:`nvmg_warp.coarsen.coarsen_to_budget` (``budget_method="graded_coarsen"``).

    Args:
        vertices: Input surface vertices [m], (V, 3) float.
        faces: Input triangles, (F, 3) int.
        target_tets: The budget (> 0).
        config: Deformation settings (default: the close-fit ones, :func:`nvmg_warp.pipeline.fit_deform_config`).
        device: Warp device.
        seed: Seed of the deformation's noise.
        callback: Per-step callback of the deformation.
        quality: Compute the quality report (Chamfer to the input).
        levels: Coarse levels of :func:`graded_template`.
        margin: Band margin of :func:`graded_template`.
        coarsen: Make the graded fit at ``coarsen_factor x`` the budget and coarsen it to the budget.
        coarsen_factor: See ``coarsen``.
        coarsen_max: See ``coarsen``.
        coarsen_args: Further keyword arguments of :func:`~nvmg_warp.coarsen.coarsen_to_budget` (``max_aspect``,
            ``min_dihedral``, ...).
        adaptive: Adaptive surface (:func:`graded_fit_template`); ``None``: :data:`GRADED_ADAPTIVE`.

    Returns:
        ``(MeshResult, info)``: ``info`` has ``budget_method``, ``pitch``, ``fine_resolution`` (cells along the
        longest side), ``template_tets``, ``budget_tries``, ``fit_fallback`` and with ``coarsen`` ``fine_tets``,
        ``coarsen`` (collapses, CPU s).

    Raises:
        NvmgError: the budget is missed by more than 10 % (the pipeline then meshes with the grid method).
    """
    from .pipeline import BUDGET_TOLERANCE, MeshResult, fit_deform_config
    from .quality import quality_report
    from .surface import validate_surface

    t0 = time.perf_counter()
    if adaptive is None:
        adaptive = GRADED_ADAPTIVE
    v, f = validate_surface(vertices, faces)
    used = v[np.unique(f)]
    offset = 0.5 * (used.min(0) + used.max(0))
    v = v - offset
    aim = int(target_tets)
    if coarsen:
        aim = int(round(min(coarsen_factor * target_tets, max(coarsen_max, 2 * target_tets))))
    t = time.perf_counter()
    fit = graded_budget(v, f, aim, levels=levels, margin=margin, device=device,
                        tolerance=0.25 if coarsen else BUDGET_TOLERANCE, adaptive=adaptive)
    timings = {"budget": time.perf_counter() - t}
    t = time.perf_counter()
    st: dict = {}
    template, res, si, finfo = graded_fit_surface(fit["grid"], v, f, config=fit_deform_config(config), device=device,
                                                  seed=seed, callback=callback, levels=levels, margin=margin, stats=st,
                                                  adaptive=adaptive)
    timings["template+deform"] = time.perf_counter() - t
    if finfo["fallback"] and not coarsen and abs(template.mesh.tet_count - aim) > BUDGET_TOLERANCE * aim:
        # the close fit folded and the plain deformation of the unpeeled template was kept: mesh plainly at the
        # pitch whose unpeeled graded template meets the budget (as the pipeline does for the grid method)
        from .closest import SurfaceClosestPoint
        from .config import DeformConfig
        from .optim import deform

        fit = graded_budget(v, f, aim, levels=levels, margin=margin, device=device, adaptive=adaptive, peeled=False)
        extra = {} if adaptive is None else dict(adaptive, surface=(v, f))
        template = graded_template(fit["grid"], levels=levels, margin=margin, **extra)
        res = deform(template, SurfaceClosestPoint(v, f, device=device), config=config or DeformConfig(),
                     device=device, seed=seed, callback=callback)
        finfo["template_tets"] = int(template.mesh.tet_count)
        timings["plain_rerun"] = time.perf_counter() - t
    mesh = TetMesh(res.points, template.mesh.tets, template.surface_faces)
    info = {"budget_method": "graded_coarsen" if coarsen else "graded", "pitch": fit["pitch"],
            "fine_resolution": int(max(fit["grid"].occupancy.shape)), "template_tets": finfo["template_tets"],
            "budget_tries": len(fit["tried"]), "fit_fallback": bool(finfo["fallback"]),
            "self_intersections": int(len(si))}
    if coarsen and mesh.tet_count > (1 + BUDGET_TOLERANCE) * target_tets:
        from .coarsen import coarsen_to_budget

        cst: dict = {}
        info["fine_tets"] = int(mesh.tet_count)
        mesh = coarsen_to_budget(mesh, int(target_tets), reference=(v, f), stats=cst, **(coarsen_args or {}))
        info["coarsen"] = {k: cst[k] for k in ("collapses", "cpu_s", "reached") if k in cst}
        timings["coarsen"] = cst.get("cpu_s", 0.0)
    if abs(mesh.tet_count - target_tets) > BUDGET_TOLERANCE * target_tets:
        raise NvmgError(f"graded: {mesh.tet_count} tets, not within {BUDGET_TOLERANCE:.0%} of {target_tets}")
    points = mesh.points + offset
    out = TetMesh(points, mesh.tets, mesh.surface_faces)
    out.validate()
    g = template.grid
    placed = VoxelGrid(g.occupancy, np.asarray(g.origin, dtype=np.float64) + offset, g.pitch)
    if coarsen:  # the template of the coarsened mesh is that mesh (as pipeline._mesh_coarsened)
        tpl = Template(mesh=out, surface_vertices=np.unique(out.surface_faces).astype(np.int64),
                       surface_faces=out.surface_faces, cell_size=template.cell_size,
                       voxel_index=np.zeros((out.tet_count, 3), dtype=np.int32), grid=placed)
    else:
        tpl = Template(mesh=TetMesh(template.mesh.points + offset, template.mesh.tets, template.surface_faces),
                       surface_vertices=template.surface_vertices, surface_faces=template.surface_faces,
                       cell_size=template.cell_size, voxel_index=template.voxel_index, grid=placed)
    report = None
    target = (v + offset, f)
    if quality:
        t = time.perf_counter()
        report = quality_report(out, reference=target, seed=seed)
        timings["quality"] = time.perf_counter() - t
        report.extra.update(resolution=list(g.resolution), graded=dict(info))
    timings["total"] = time.perf_counter() - t0
    if report is not None:
        report.extra["timings"] = dict(timings)
    return MeshResult(mesh=out, template=tpl, report=report, timings=timings, target=target), info

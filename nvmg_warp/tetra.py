"""Occupancy grid -> conforming tetrahedral template mesh (paper §3.1), numpy only.

Each filled voxel is split into the six Kuhn (Freudenthal) tets around its main diagonal. Every
cube uses the same split, so the diagonal a cube draws on a shared square face is the one its
neighbour draws: faces conform exactly, without per-cube parity bookkeeping.

Voxels meeting only along an edge or at a corner make the boundary non-manifold (and simulate as a
hinge or ball joint). Before splitting, :func:`make_manifold` fills every 2x2x2 block whose filled
or empty voxels are not face-connected ("well-composed" cleanup), repeating until none is left;
the grid only grows, by at most the blocks it fills, and the deformation later pulls the surface
back onto the true one.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np

from .errors import InvalidVoxelError
from .mesh import TET_FACES, TetMesh, boundary_faces, row_keys  # noqa: F401  (boundary_faces: re-export)
from .voxelize import VoxelGrid

#: Cube corner c = x + 2y + 4z has offset (x, y, z).
CUBE_CORNERS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=np.int64)


def _kuhn_tets() -> np.ndarray:
    tets = []
    for perm in permutations(range(3)):
        a = 0
        b = a + (1 << perm[0])
        c = b + (1 << perm[1])
        tet = [a, b, c, 7]
        p = CUBE_CORNERS[tet].astype(float)
        if np.linalg.det(np.stack([p[1] - p[0], p[2] - p[0], p[3] - p[0]])) < 0:
            tet[1], tet[2] = tet[2], tet[1]
        tets.append(tet)
    return np.array(tets, dtype=np.int64)


#: The six Kuhn tets of a unit cube as corner indices, each positively oriented.
KUHN_TETS = _kuhn_tets()


def _block_manifold_table() -> np.ndarray:
    # For each 8-bit pattern of a 2x2x2 block, True when the filled and the empty voxels are each
    # face-connected (or absent): then the voxel boundary is a disk around the block's centre vertex.
    adj = [[j for j in range(8) if bin(i ^ j).count("1") == 1] for i in range(8)]

    def connected(cells: list[int]) -> bool:
        if len(cells) <= 1:
            return True
        seen, stack = {cells[0]}, [cells[0]]
        s = set(cells)
        while stack:
            i = stack.pop()
            for j in adj[i]:
                if j in s and j not in seen:
                    seen.add(j)
                    stack.append(j)
        return len(seen) == len(s)

    table = np.zeros(256, dtype=bool)
    for code in range(256):
        filled = [i for i in range(8) if code >> i & 1]
        empty = [i for i in range(8) if not code >> i & 1]
        table[code] = connected(filled) and connected(empty)
    return table


_BLOCK_OK = _block_manifold_table()


def _block_codes(occ: np.ndarray) -> np.ndarray:
    # Code of the 2x2x2 block around every grid vertex (r+1)^3, with an empty border.
    p = np.pad(occ, 1)
    r = occ.shape
    code = np.zeros((r[0] + 1, r[1] + 1, r[2] + 1), dtype=np.int64)
    for c, (x, y, z) in enumerate(CUBE_CORNERS):
        code |= p[x:x + r[0] + 1, y:y + r[1] + 1, z:z + r[2] + 1].astype(np.int64) << c
    return code


def nonmanifold_vertices(occupancy: np.ndarray) -> np.ndarray:
    """Grid vertices where the voxel boundary is not a 2-manifold, shape (k, 3), int64.

    Vertex (i, j, k) is the corner shared by voxels (i-1..i, j-1..j, k-1..k).
    """
    return np.argwhere(~_BLOCK_OK[_block_codes(np.asarray(occupancy, dtype=bool))])


def make_manifold(occupancy: np.ndarray, *, max_rounds: int = 64) -> np.ndarray:
    """Fill the 2x2x2 blocks around non-manifold vertices until the boundary is a 2-manifold.

    Args:
        occupancy: (rx, ry, rz) bool. Blocks at the border may grow the grid by one voxel; to keep
            the shape, leave one empty voxel of padding.
        max_rounds: Give up (``InvalidVoxelError``) after this many fill rounds.

    Returns:
        A new (rx, ry, rz) bool grid, a superset of the input, with no non-manifold vertex.
    """
    occ = np.asarray(occupancy, dtype=bool).copy()
    r = np.array(occ.shape)
    for _ in range(max_rounds):
        bad = nonmanifold_vertices(occ)
        if bad.size == 0:
            return occ
        for off in CUBE_CORNERS:
            idx = bad - 1 + off
            ok = ((idx >= 0) & (idx < r)).all(axis=1)
            occ[tuple(idx[ok].T)] = True
    raise InvalidVoxelError(f"could not make the voxel boundary manifold in {max_rounds} rounds")


def peel_surface_tets(tets: np.ndarray, *, allowed: np.ndarray | None = None, max_rounds: int = 64) -> np.ndarray:
    """Remove the boundary tets whose four vertices all lie on the surface, keeping the boundary a 2-manifold.

    Once the surface is pulled onto a smooth target, four surface vertices of one tet come to lie on a
    nearly flat patch of it and the tet flattens into a sliver, whatever the energy (these were every
    tet of aspect ratio > 5 at a strong data term on the dev meshes).  Such a tet sits at a convex
    edge or corner of the voxel staircase; removing it cuts the corner, which is closer to the true
    surface anyway.  A tet is removed when it has

    - three boundary faces and its apex (the vertex they share) is in no other tet: the fourth face
      becomes boundary and the apex goes; or
    - two boundary faces (sharing edge ``e``) and the opposite edge ``e'`` is not a boundary edge yet:
      the two other faces become boundary, ``e`` goes.

    Both keep every vertex's umbrella a disk (no new non-manifold edge or vertex), and neither changes
    which remaining vertices are on the surface.  Each round removes a vertex-disjoint set (the
    so the conditions checked on the round's
    mesh still hold after the others' removal (greedy in index order); rounds repeat until nothing
    is removable.

    Args:
        tets: (T, 4) integer, a conforming tet mesh with a manifold boundary.
        allowed: (T,) bool, the tets that may be removed (``None``: all).  At a sharp edge of the target
            the four vertices do not end up coplanar, and removing the tet would cut the edge.
        max_rounds: Upper bound on the rounds.

    Returns:
        (T,) bool, True for the tets kept.
    """
    return _peel(tets, allowed=allowed, max_rounds=max_rounds)[0]


def _peel(tets: np.ndarray, *, allowed: np.ndarray | None = None, max_rounds: int = 64,
          surface_vertices: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`peel_surface_tets`, also returning the peeled mesh's boundary as ``4 * tet + face`` positions.

    ``surface_vertices`` (the boundary's vertices, when the caller knows them) saves computing the boundary
    of ``tets``.  The boundary of the result is read off the shell (faces held once by the kept shell tets,
    all three vertices on the surface; see the comment below), ascending: the order
    :func:`_boundary_faces` gives, without sorting the whole mesh's faces again.
    """
    t_all = np.asarray(tets, dtype=np.int64)
    keep_all = np.ones(len(t_all), dtype=bool)
    if len(t_all) == 0:
        return keep_all, np.zeros(0, dtype=np.int64)
    nv = int(t_all.max()) + 1
    # Removal never changes which vertices are on the surface, so that set is computed once; a boundary
    # face has three surface vertices, and so do both tets that could hold it: working on the tets with
    # >= 3 surface vertices (the shell, ~10% of a template) gives every boundary face and edge exactly.
    surf = np.zeros(nv, dtype=bool)
    if surface_vertices is not None:
        surf[np.asarray(surface_vertices, dtype=np.int64)] = True
    else:
        surf[_boundary_faces(t_all).ravel()] = True
    shell = np.flatnonzero(surf[t_all].sum(axis=1) >= 3)
    t = t_all[shell]
    may = np.ones(len(t), dtype=bool) if allowed is None else np.asarray(allowed, dtype=bool)[shell]
    keep = np.ones(len(t), dtype=bool)
    def shell_boundary():
        live = np.flatnonzero(keep)
        tl = t[live]
        faces = tl[:, TET_FACES].reshape(-1, 3)  # face k of a tet is opposite its vertex k
        bnd = (_held_once(row_keys(np.sort(faces, axis=1))) & surf[faces].all(axis=1)).reshape(-1, 4)
        return live, tl, faces, bnd

    stale = True
    for _ in range(max_rounds):
        live, tl, faces, bnd = shell_boundary()
        stale = False
        k = bnd.sum(axis=1)
        cand = np.flatnonzero(surf[tl].all(axis=1) & (k >= 2) & (k <= 3) & may[live])
        if len(cand) == 0:
            break
        ok = np.ones(len(cand), dtype=bool)
        b = bnd[cand]
        vs = tl[cand]
        three = k[cand] == 3
        if three.any():  # apex = the vertex opposite the one interior face; it must be in no other tet
            vcount = np.bincount(tl.ravel(), minlength=nv)
            apex = vs[three, np.argmin(b[three], axis=1)]
            ok[three] = vcount[apex] == 1
        two = ~three
        if two.any():  # e' = the two vertices opposite the boundary faces; it must not be a boundary edge yet
            bf = faces[bnd.ravel()]
            be = np.sort(bf[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
            bkeys = np.unique(be[:, 0] * nv + be[:, 1])
            idx = np.argsort(~b[two], axis=1, kind="stable")[:, :2]  # the two True columns first
            ends = np.sort(np.take_along_axis(vs[two], idx, axis=1), axis=1)
            ok[two] = ~np.isin(ends[:, 0] * nv + ends[:, 1], bkeys)
        cand, vs = cand[ok], vs[ok]
        if len(cand) == 0:
            break
        # greedy in index order: a candidate goes unless an earlier removed one shares a vertex (a
        # stricter rule, lowest index among all candidates at each vertex, strands ~7% of them at a
        # state where they are no longer removable)
        used: set[int] = set()
        chosen = []
        for c, (a, b_, c_, d) in zip(cand.tolist(), vs.tolist()):
            if a in used or b_ in used or c_ in used or d in used:
                continue
            used.update((a, b_, c_, d))
            chosen.append(c)
        keep[live[np.asarray(chosen, dtype=np.int64)]] = False
        stale = True
    if stale:  # the last round removed tets (or none ran): the boundary of what is left
        live, _, _, bnd = shell_boundary()
    keep_all[shell] = keep
    rows, cols = np.nonzero(bnd)  # row-major: ascending tet, then face
    return keep_all, shell[live[rows]] * 4 + cols


@dataclass
class Template:
    """The tet mesh made from a voxel grid, with its boundary.

    Attributes:
        mesh: Conforming, positively oriented tets; ``mesh.surface_faces`` is the boundary.
        surface_vertices: Indices of boundary vertices (the set V^s), shape (S,), int64, sorted.
        surface_faces: Outward boundary triangles, shape (F, 3), int32, indices into ``mesh.points``.
        cell_size: Voxel edge length [m].
        voxel_index: Grid index (i, j, k) of the voxel each tet came from, shape (T, 3), int32.
        grid: The (cleaned) voxel grid the template was made from.
    """

    mesh: TetMesh
    surface_vertices: np.ndarray
    surface_faces: np.ndarray
    cell_size: float
    voxel_index: np.ndarray
    grid: VoxelGrid


def _boundary_faces(tets: np.ndarray) -> np.ndarray:
    """:func:`nvmg_warp.mesh.boundary_faces` (same faces, same order), by one sort of the face keys.

    ``np.unique(..., return_inverse=True, return_counts=True)`` does a stable argsort of the 4T keys; a face is
    held once exactly when its key differs from both neighbours in sorted order, so one (SIMD) argsort and
    a re-sort of the boundary faces' positions (to keep the tets' order) give the same result several
    times faster at 128^3.  The key of a face is built from its sorted corners (min, mid, max) column by
    column, without (4T, 3) temporaries.
    """
    t = np.asarray(tets, dtype=np.int64)
    if len(t) == 0:
        return np.zeros((0, 3), dtype=np.int32)
    T = len(t)
    base = int(t.max()) + 1
    if base ** 3 >= 2**63:
        return boundary_faces(t)
    key = np.zeros((T, 4), dtype=np.int64)  # face k of tet i at row-major position 4 i + k, as TET_FACES orders
    for k, (i, j, m) in enumerate(TET_FACES):
        a, b, c = t[:, i], t[:, j], t[:, m]
        lo = np.minimum(np.minimum(a, b), c)
        hi = np.maximum(np.maximum(a, b), c)
        key[:, k] = (lo * base + (a + b + c - lo - hi)) * base + hi
    pos = np.flatnonzero(_held_once(key.ravel()))  # faces of one tet only, in tet order
    return t[pos // 4][np.arange(len(pos))[:, None], TET_FACES[pos % 4]].astype(np.int32)


def _kuhn_face_table() -> list[tuple[int, int, int, int, int]]:
    # (axis, side, kuhn tet j, local face k) of every Kuhn tet face lying on a cube face: two per cube face
    out = []
    for j, tet in enumerate(KUHN_TETS):
        for k, face in enumerate(TET_FACES):
            c = CUBE_CORNERS[tet[face]]
            for axis in range(3):
                for side in (0, 1):
                    if (c[:, axis] == side).all():
                        out.append((axis, side, j, k))
    return out


_KUHN_CUBE_FACES = _kuhn_face_table()


def _voxel_boundary_faces(occ: np.ndarray, vox: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Boundary faces of the Kuhn split of ``occ`` (voxel ``n`` = ``vox[n]`` owns tets ``6n .. 6n + 5``).

    The split conforms, so a face is held once exactly when it lies on a cube face whose neighbour voxel is
    empty: the same faces, in the same (tet, local face) order, as :func:`_boundary_faces`, without sorting
    the 4T face keys (the boundary is ~1 % of them at 128^3).
    """
    p = np.pad(np.asarray(occ, dtype=bool), 1)
    keys = []
    for axis, side, j, k in _KUHN_CUBE_FACES:
        nb = vox + 1  # index into the padded grid
        nb[:, axis] += 1 if side else -1
        empty = ~p[nb[:, 0], nb[:, 1], nb[:, 2]]
        keys.append((np.flatnonzero(empty) * 6 + j) * 4 + k)
    pos = np.sort(np.concatenate(keys)) if keys else np.zeros(0, dtype=np.int64)
    t = np.asarray(tets)
    return t[pos // 4][np.arange(len(pos))[:, None], TET_FACES[pos % 4]].astype(np.int32)


def _held_once(key: np.ndarray) -> np.ndarray:
    """``counts[inverse] == 1`` of ``np.unique(key, return_inverse=True, return_counts=True)``, by one argsort."""
    order = np.argsort(key)
    sk = key[order]
    single = np.ones(len(sk), dtype=bool)
    same = sk[1:] == sk[:-1]
    single[1:] &= ~same
    single[:-1] &= ~same
    out = np.zeros(len(key), dtype=bool)
    out[order] = single
    return out


def _compact_ids(lin: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(lin, return_inverse=True)`` for ids in ``[0, size)``, by a dense table instead of a sort."""
    mark = np.zeros(size, dtype=bool)
    mark[lin] = True
    used = np.flatnonzero(mark)
    remap = np.full(size, -1, dtype=np.int64)
    remap[used] = np.arange(len(used), dtype=np.int64)
    return used, remap[lin]


def voxels_to_tets(grid: VoxelGrid, *, clean: bool = True, peel: bool = False) -> Template:
    """Split every filled voxel into 6 Kuhn tets (paper §3.1) and extract the boundary surface.

    Args:
        grid: Occupancy grid and its placement.
        clean: Run :func:`make_manifold` first. With ``clean=False`` a non-manifold grid raises.
        peel: Remove the boundary tets with four surface vertices (:func:`peel_surface_tets`): they
            become slivers when the surface is fitted closely.  Unused vertices are dropped.

    Returns:
        The template: ``6 * filled`` tets (less the peeled ones), shared vertices deduplicated, all volumes > 0.

    Raises:
        InvalidVoxelError: empty grid, or a non-manifold grid with ``clean=False``.
    """
    occ = grid.occupancy
    if not occ.any():
        raise InvalidVoxelError("voxel grid is empty: nothing to mesh")
    origin = grid.origin
    if clean and (occ[[0, -1]].any() or occ[:, [0, -1]].any() or occ[:, :, [0, -1]].any()):
        # the cleanup may need to fill outside a full border: give it one empty layer
        occ = np.pad(occ, 1)
        origin = origin - grid.pitch
    if clean:
        occ = make_manifold(occ)
    else:
        bad = nonmanifold_vertices(occ)
        if bad.size:
            raise InvalidVoxelError(f"voxel grid has {len(bad)} non-manifold vertices (edge/corner-only "
                                    f"contacts), first at grid vertex {tuple(int(x) for x in bad[0])}")
    r = np.array(occ.shape, dtype=np.int64)
    vox = np.argwhere(occ)  # (N, 3), C order
    # linear grid-vertex id of each voxel's 8 corners: its corner 0 plus the corner's offset (no (N, 8, 3) temporary)
    stride = np.array([(r[1] + 1) * (r[2] + 1), r[2] + 1, 1], dtype=np.int64)
    lin = (vox @ stride)[:, None] + (CUBE_CORNERS @ stride)[None, :]
    used, inverse = _compact_ids(lin.ravel(), int(np.prod(r + 1)))
    local = inverse.reshape(-1, 8)
    tets = local[:, KUHN_TETS].reshape(-1, 4)
    gi = np.stack(np.unravel_index(used, tuple(r + 1)), axis=1)
    points = origin + gi * grid.pitch
    voxel_index = np.repeat(vox, 6, axis=0).astype(np.int32)
    faces = _voxel_boundary_faces(occ, vox, tets)
    mesh = TetMesh(points, tets, faces)
    template = Template(
        mesh=mesh,
        surface_vertices=np.unique(faces).astype(np.int64),
        surface_faces=mesh.surface_faces,
        cell_size=grid.pitch,
        voxel_index=voxel_index,
        grid=VoxelGrid(occ, origin, grid.pitch),
    )
    return peel_template(template)[0] if peel else template


def peel_template(template: Template, allowed: np.ndarray | None = None) -> tuple[Template, np.ndarray]:
    """The template less the tets :func:`peel_surface_tets` removes, unused vertices dropped.

    Args:
        template: A template (e.g. from :func:`voxels_to_tets`).
        allowed: (T,) bool, tets that may be removed (``None``: all).

    Returns:
        ``(template, old_to_new)``: the peeled template and, per old vertex, its new index or -1, (V,) int64.
    """
    mesh = template.mesh
    kept, bpos = _peel(mesh.tets, allowed=allowed, surface_vertices=template.surface_vertices)
    alive, tets = _compact_ids(np.asarray(mesh.tets, dtype=np.int64)[kept].ravel(), len(mesh.points))
    tets = tets.reshape(-1, 4)
    old_to_new = np.full(len(mesh.points), -1, dtype=np.int64)
    old_to_new[alive] = np.arange(len(alive))
    rank = np.cumsum(kept) - 1  # old tet -> new tet (order kept)
    faces = tets[rank[bpos // 4]][np.arange(len(bpos))[:, None], TET_FACES[bpos % 4]].astype(np.int32)
    out = TetMesh(mesh.points[alive], tets, faces)
    return Template(mesh=out, surface_vertices=np.unique(faces).astype(np.int64), surface_faces=out.surface_faces,
                    cell_size=template.cell_size, voxel_index=template.voxel_index[kept],
                    grid=template.grid), old_to_new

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
from .mesh import TetMesh, boundary_faces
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


def voxels_to_tets(grid: VoxelGrid, *, clean: bool = True) -> Template:
    """Split every filled voxel into 6 Kuhn tets (paper §3.1) and extract the boundary surface.

    Args:
        grid: Occupancy grid and its placement.
        clean: Run :func:`make_manifold` first. With ``clean=False`` a non-manifold grid raises.

    Returns:
        The template: ``6 * filled`` tets, shared vertices deduplicated, all volumes > 0.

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
    corners = vox[:, None, :] + CUBE_CORNERS[None, :, :]  # (N, 8, 3)
    lin = (corners[..., 0] * (r[1] + 1) + corners[..., 1]) * (r[2] + 1) + corners[..., 2]
    used, inverse = np.unique(lin.ravel(), return_inverse=True)
    local = inverse.reshape(-1, 8)
    tets = local[:, KUHN_TETS].reshape(-1, 4)
    gi = np.stack(np.unravel_index(used, tuple(r + 1)), axis=1)
    points = origin + gi * grid.pitch
    faces = boundary_faces(tets)
    mesh = TetMesh(points, tets, faces)
    return Template(
        mesh=mesh,
        surface_vertices=np.unique(faces).astype(np.int64),
        surface_faces=mesh.surface_faces,
        cell_size=grid.pitch,
        voxel_index=np.repeat(vox, 6, axis=0).astype(np.int32),
        grid=VoxelGrid(occ, origin, grid.pitch),
    )

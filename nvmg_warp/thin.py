"""Thin parts at least two voxels thick, so they come out as solids two tets thick (issue 13).

The voxelizer keeps a part thinner than a voxel through its distance band, but as a single layer of
voxels: every vertex of it is a surface vertex, both sides are pulled onto the same thin sheet and its
tets flatten (where tets invert in a simulator).  :func:`thicken_thin_parts` adds, next to every filled
voxel with empty voxels on both sides along an axis, the neighbour whose centre is nearer the input
surface: the layer becomes two voxels thick with a layer of interior vertices between, and the
deformation then squeezes it onto the part.  numpy + the Warp BVH; the grid only grows.
"""

from __future__ import annotations

import numpy as np

from .voxelize import VoxelGrid


def one_voxel_thin(occupancy: np.ndarray) -> np.ndarray:
    """Filled voxels with empty neighbours on both sides along some axis, (r, r, r) bool."""
    occ = np.asarray(occupancy, dtype=bool)
    p = np.pad(occ, 1)
    out = np.zeros_like(occ)
    n = occ.shape
    for ax in range(3):
        lo = [slice(1, n[0] + 1), slice(1, n[1] + 1), slice(1, n[2] + 1)]
        hi = list(lo)
        lo[ax] = slice(0, n[ax])
        hi[ax] = slice(2, n[ax] + 2)
        out |= occ & ~p[tuple(lo)] & ~p[tuple(hi)]
    return out


def thicken_thin_parts(grid: VoxelGrid, vertices, faces, *, device=None, rounds: int = 1) -> VoxelGrid:
    """Make every one-voxel-thin part of ``grid`` two voxels thick (call between voxelizing and meshing).

    For each filled voxel thin along an axis (empty on both sides), the side neighbour along that axis
    whose centre is nearer the surface ``(vertices, faces)`` is filled.

    Args:
        grid: Occupancy from :func:`nvmg_warp.voxelize.voxelize_mesh`.
        vertices: Input surface vertices [m], (n, 3).
        faces: Input triangles, (m, 3).
        device: Warp device of the BVH.
        rounds: Repeat this many times (1 suffices for sheets; rods thin along two axes get both).

    Returns:
        A new grid with the same placement, a superset of ``grid``.
    """
    from .closest import SurfaceClosestPoint

    occ = grid.occupancy.copy()
    cp = SurfaceClosestPoint(vertices, faces, device=device)
    n = np.array(occ.shape)
    for _ in range(max(int(rounds), 1)):
        added = False
        for ax in range(3):
            thin = one_voxel_thin(occ)
            idx = np.argwhere(thin)
            if len(idx) == 0:
                continue
            # only voxels thin along this axis
            up, dn = idx.copy(), idx.copy()
            up[:, ax] += 1
            dn[:, ax] -= 1
            inside_up = (up[:, ax] < n[ax])
            inside_dn = (dn[:, ax] >= 0)
            e_up = np.zeros(len(idx), bool)
            e_dn = np.zeros(len(idx), bool)
            e_up[inside_up] = ~occ[tuple(up[inside_up].T)]
            e_dn[inside_dn] = ~occ[tuple(dn[inside_dn].T)]
            sel = e_up & e_dn
            if not sel.any():
                continue
            up, dn = up[sel], dn[sel]
            cu = grid.origin + (up + 0.5) * grid.pitch
            cd = grid.origin + (dn + 0.5) * grid.pitch
            du = np.linalg.norm(cp(cu) - cu, axis=1)
            dd = np.linalg.norm(cp(cd) - cd, axis=1)
            pick = np.where((du <= dd)[:, None], up, dn)
            occ[tuple(pick.T)] = True
            added = True
        if not added:
            break
    return VoxelGrid(occ, grid.origin.copy(), grid.pitch)

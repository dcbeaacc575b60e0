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


def inside_voxels(grid: VoxelGrid, vertices, faces, *, device=None) -> np.ndarray:
    """Filled voxels of ``grid`` whose centre is inside the surface (generalized winding number > 0.5), (r,r,r) bool.

    The voxelizer's distance band also fills voxels whose centre is outside but within half a voxel of
    the surface; this tells them apart (only the filled voxels are queried).
    """
    from ._warp import init_warp
    from .kernels.winding import launch_point_occupancy
    from .surface import orient_consistently

    wp = init_warp()
    occ = np.asarray(grid.occupancy, dtype=bool)
    idx = np.argwhere(occ)
    out = np.zeros_like(occ)
    if len(idx) == 0:
        return out
    v = np.asarray(vertices, dtype=np.float64)
    f = orient_consistently(v, np.asarray(faces, dtype=np.int64))
    center = 0.5 * (v.min(axis=0) + v.max(axis=0))
    with wp.ScopedDevice(device):
        mesh = wp.Mesh(points=wp.array(v - center, dtype=wp.vec3),
                       indices=wp.array(f.astype(np.int32).ravel(), dtype=wp.int32), support_winding_number=True)
        pts = wp.array((grid.origin + (idx + 0.5) * grid.pitch - center).astype(np.float32), dtype=wp.vec3)
        inside = wp.zeros(len(idx), dtype=wp.int32)
        dist = wp.zeros(len(idx), dtype=float)
        launch_point_occupancy(mesh, pts, float(grid.pitch * max(occ.shape) * 4.0), inside, dist, accuracy=1.0)
        out[tuple(idx.T)] = inside.numpy().astype(bool)
    return out


def _shift_or(a: np.ndarray, ax: int) -> np.ndarray:
    """``a`` or'ed with its two neighbours along axis ``ax`` (a 3-wide dilation along one axis)."""
    out = a.copy()
    lo = [slice(None)] * 3
    hi = [slice(None)] * 3
    lo[ax], hi[ax] = slice(1, None), slice(None, -1)
    out[tuple(lo)] |= a[tuple(hi)]
    out[tuple(hi)] |= a[tuple(lo)]
    return out


def _dilate26(a: np.ndarray) -> np.ndarray:
    """Dilation of a boolean grid by its 3x3x3 neighbourhood (separable: one axis after the other)."""
    return _shift_or(_shift_or(_shift_or(a, 0), 1), 2)


def _dilate6(a: np.ndarray) -> np.ndarray:
    """Dilation of a boolean grid by its 6 face neighbours."""
    return _shift_or(a, 0) | _shift_or(a, 1) | _shift_or(a, 2)


def trim_band(grid: VoxelGrid, vertices, faces, *, device=None, keep_thickness: int = 26) -> VoxelGrid:
    """Empty the band voxels next to inside voxels, keeping those of thin parts and their junctions.

    The distance band of :func:`~nvmg_warp.voxelize.voxelize_mesh` fills a voxel whose centre is outside
    the surface but within half a voxel of it: that keeps parts thinner than a voxel, but it also
    dilates every solid part, closes grooves and the gaps between studs, and the fitted surface then
    bridges them a cell above their floor.  A band-only voxel (centre outside) with an inside voxel
    among its 26 neighbours only dilates a solid part: emptied.  One with none belongs to a part
    thinner than a voxel: kept, and so are the emptied ones next to it (the junction of a thin rod with
    its block).  With ``keep_thickness`` (26 or 6) the emptied voxels next to inside voxels that the
    trim would leave one voxel thin come back (a leg two voxels thick stays two thick).

    Returns:
        A new grid with the same placement, a subset of ``grid`` (``grid`` itself if nothing is emptied).
    """
    occ = np.asarray(grid.occupancy, dtype=bool)
    inside = inside_voxels(grid, vertices, faces, device=device)
    band = occ & ~inside
    near = _dilate26(inside)
    drop = band & near
    keep = band & ~near
    drop &= ~_dilate26(keep)
    if not drop.any():
        return grid
    out = occ & ~drop
    if keep_thickness:  # inside voxels the trim would leave one voxel thin get their band neighbours back
        newly = one_voxel_thin(out) & ~one_voxel_thin(occ)
        out |= drop & (_dilate6(newly) if keep_thickness == 6 else _dilate26(newly))
    return VoxelGrid(out, grid.origin.copy(), grid.pitch)


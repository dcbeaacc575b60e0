"""Fast occupancy grids of watertight meshes, and ready-made voxel datasets of the procedural shapes.

:func:`parity_voxelize` casts one ray per voxel column along +z through the voxel centres and fills
by crossing parity: exact for closed, consistently oriented surfaces (every procedural shape), and a
few milliseconds per shape at 32^3 in numpy. For arbitrary real meshes (holes, self-intersections,
overlapping parts) the dataset builder uses the foundation's winding-number voxelizer
``nvmg_warp.voxelize.voxelize_mesh``; both follow the same grid convention (see
:func:`grid_frame`), so they agree on watertight input.
"""

from __future__ import annotations

import numpy as np

from nvmg_warp.errors import InvalidMeshError, NvmgError

#: Tiny irrational offsets of the ray origins so that rays never pass exactly through mesh edges or
#: vertices of axis-aligned parts (which would make the crossing count ambiguous).
_RAY_JITTER = (1.2345e-7 * np.sqrt(2.0), 2.3456e-7 * np.sqrt(3.0))


def grid_frame(vertices: np.ndarray, resolution: int, padding: int = 1) -> tuple[np.ndarray, float]:
    """Origin and pitch of the grid convention shared with ``nvmg_warp.voxelize.voxelize_mesh``.

    The mesh bounding box is fitted in ``resolution - 2 * padding`` voxels along its longest side
    and centred in the grid.

    Args:
        vertices: Vertex positions, shape (V, 3), float64 (any unit).
        resolution: Grid size r (voxels per side).
        padding: Empty voxels kept on each side along the longest axis.

    Returns:
        ``(origin, pitch)``: min corner of voxel (0,0,0), shape (3,) float64, and voxel edge length
        (same unit as ``vertices``).
    """
    lo = vertices.min(axis=0)
    hi = vertices.max(axis=0)
    extent = float((hi - lo).max())
    inner = resolution - 2 * padding
    if inner < 1:
        raise NvmgError(f"resolution {resolution} too small for padding {padding}")
    if extent <= 0 or not np.isfinite(extent):
        raise InvalidMeshError("mesh has a degenerate bounding box")
    pitch = extent / inner
    center = 0.5 * (lo + hi)
    origin = center - 0.5 * resolution * pitch
    return origin, pitch


def parity_voxelize(
    vertices: np.ndarray, faces: np.ndarray, resolution: int = 32, *, padding: int = 1, band: float = 0.0
) -> tuple[np.ndarray, np.ndarray, float]:
    """Occupancy of voxel centres inside a closed mesh, by ray-crossing parity along +z.

    With ``band > 0`` a voxel is also filled when the surface passes within ``band * pitch`` of its
    centre, as ``nvmg_warp.voxelize.voxelize_mesh(..., band=band)`` does (keeps thin parts).

    Args:
        vertices: Vertex positions, shape (V, 3), float64.
        faces: Triangles, shape (F, 3), integer. The surface must be closed (watertight); the
            orientation does not matter.
        resolution: Grid size r.
        padding: See :func:`grid_frame`.
        band: Surface band half-width in voxels (0: pure inside test).

    Returns:
        ``(occupancy, origin, pitch)``: occupancy shape (r, r, r) bool indexed [i, j, k] = (x, y, z);
        origin (3,) float64 (min corner of voxel (0,0,0)); pitch float.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InvalidMeshError(
            f"expected vertices (V, 3) and faces (F, 3), got {vertices.shape} {faces.shape}"
        )
    r = int(resolution)
    origin, pitch = grid_frame(vertices, r, padding)
    # grid coordinates: voxel centre (i, j) is at i + 0.5
    g = (vertices - origin) / pitch
    tri = g[faces]  # (F, 3, 3)
    ax, ay = tri[:, :, 0] - 0.5 - _RAY_JITTER[0], tri[:, :, 1] - 0.5 - _RAY_JITTER[1]
    # candidate columns per triangle (integer centres inside the triangle's xy bounding box)
    i0 = np.clip(np.ceil(ax.min(axis=1)), 0, r).astype(np.int64)
    i1 = np.clip(np.floor(ax.max(axis=1)), -1, r - 1).astype(np.int64)
    j0 = np.clip(np.ceil(ay.min(axis=1)), 0, r).astype(np.int64)
    j1 = np.clip(np.floor(ay.max(axis=1)), -1, r - 1).astype(np.int64)
    ni = np.maximum(i1 - i0 + 1, 0)
    nj = np.maximum(j1 - j0 + 1, 0)
    counts = ni * nj
    total = int(counts.sum())
    crossings = np.zeros((r, r, r + 1), dtype=np.int32)
    if total:
        tid = np.repeat(np.arange(len(faces)), counts)
        local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
        ci = i0[tid] + local // nj[tid]
        cj = j0[tid] + local % nj[tid]
        px, py = ci.astype(np.float64), cj.astype(np.float64)
        x0, x1, x2 = ax[tid, 0], ax[tid, 1], ax[tid, 2]
        y0, y1, y2 = ay[tid, 0], ay[tid, 1], ay[tid, 2]
        d0 = (x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)
        d1 = (x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)
        d2 = (x0 - px) * (y1 - py) - (x1 - px) * (y0 - py)
        inside = ((d0 > 0) & (d1 > 0) & (d2 > 0)) | ((d0 < 0) & (d1 < 0) & (d2 < 0))
        area = d0 + d1 + d2
        sel = inside & (area != 0)
        w0, w1, w2 = d0[sel] / area[sel], d1[sel] / area[sel], d2[sel] / area[sel]
        t = tid[sel]
        z = w0 * tri[t, 0, 2] + w1 * tri[t, 1, 2] + w2 * tri[t, 2, 2] - 0.5
        # crossing at z affects voxel centres k > z: the first such is ceil(z)
        k = np.clip(np.ceil(z), 0, r).astype(np.int64)
        np.add.at(crossings, (ci[sel], cj[sel], k), 1)
    occupancy = (np.cumsum(crossings[:, :, :r], axis=2) % 2).astype(bool)
    if band > 0:
        occupancy |= _surface_band(g, faces, r, float(band))
    return occupancy, origin, pitch


def _surface_band(g: np.ndarray, faces: np.ndarray, r: int, band: float) -> np.ndarray:
    """Voxels whose centre lies within ``band`` (grid units) of a triangle; ``g`` in grid units (V, 3)."""
    out = np.zeros((r, r, r), dtype=bool)
    tri = g[faces] - 0.5  # voxel centre (i, j, k) at integer coordinates
    lo = np.clip(np.ceil(tri.min(axis=1) - band - 1e-6), 0, r).astype(np.int64)
    hi = np.clip(np.floor(tri.max(axis=1) + band + 1e-6), -1, r - 1).astype(np.int64)
    ext = np.maximum(hi - lo + 1, 0)
    counts = ext[:, 0] * ext[:, 1] * ext[:, 2]
    total = int(counts.sum())
    if total == 0:
        return out
    tid = np.repeat(np.arange(len(faces)), counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    ey, ez = ext[tid, 1], ext[tid, 2]
    idx = np.stack([local // (ey * ez), (local // ez) % ey, local % ez], axis=1) + lo[tid]
    d2 = point_triangle_distance_sq(idx.astype(np.float64), tri[tid])
    # exact ties (the bbox-extreme faces lie exactly half a voxel from the padding layer) do not count,
    # so the padding stays empty; float32 Warp resolves these ties either way
    hit = d2 <= band * band * (1.0 - 1e-6)
    out[tuple(idx[hit].T)] = True
    return out


def point_triangle_distance_sq(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Squared distance from each point (N, 3) to its triangle (N, 3, 3); float64, vectorised."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]

    def seg(p, s0, s1):
        d = s1 - s0
        t = np.einsum("ij,ij->i", p - s0, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
        q = s0 + np.clip(t, 0.0, 1.0)[:, None] * d
        return np.einsum("ij,ij->i", p - q, p - q)

    best = np.minimum(np.minimum(seg(points, a, b), seg(points, b, c)), seg(points, c, a))
    n = np.cross(b - a, c - a)
    nn = np.einsum("ij,ij->i", n, n)
    ok = nn > 1e-300
    h = np.einsum("ij,ij->i", points - a, n)
    proj = points - (h / np.where(ok, nn, 1.0))[:, None] * n
    s0 = np.einsum("ij,ij->i", np.cross(b - a, proj - a), n)
    s1 = np.einsum("ij,ij->i", np.cross(c - b, proj - b), n)
    s2 = np.einsum("ij,ij->i", np.cross(a - c, proj - c), n)
    inside = ok & (s0 >= 0) & (s1 >= 0) & (s2 >= 0)
    plane = np.where(inside, h * h / np.where(ok, nn, 1.0), np.inf)
    return np.minimum(best, plane)


def generate_voxel_dataset(
    category: str | list[str],
    n: int,
    seed: int = 0,
    resolution: int = 32,
    *,
    padding: int = 1,
    band: float = 0.5,
    workers: int = 1,
) -> np.ndarray:
    """Occupancy grids of ``n`` procedural shapes per category, for training the voxel diffusion model.

    Shape ``i`` of a category is ``generate_shape(category, seed + i)``; the grid follows the
    foundation's voxelizer convention and fill rule (``voxelize_mesh``: bounding box fitted in
    ``resolution - 2*padding`` voxels along its longest side, centred; a voxel is filled when its
    centre is inside, or within ``band`` voxels of the surface), computed by crossing parity plus an
    exact point-triangle band test (exact for these watertight shapes, no Warp needed). About
    10-60 ms per shape at 32^3 on one core, mostly shape generation.

    Args:
        category: A category name, ``"all"``, a comma list, or a list of names; with several
            categories the result stacks ``n`` shapes of each, in category order.
        n: Shapes per category, >= 1.
        seed: First seed.
        resolution: Grid size r (32 in the paper; 64 optional).
        padding: Empty voxels per side along the longest axis.
        band: Surface band in voxels (0.5 = ``voxelize_mesh`` default; 0 = pure inside test).
        workers: Processes to use (1 = in this process).

    Returns:
        Occupancy, shape (n * categories, r, r, r), bool, indexed [shape, x, y, z] with y up.

    Raises:
        NvmgError: Unknown category or ``n < 1``.
    """
    from .procedural import check_count, resolve_categories

    cats = resolve_categories(category)
    check_count(n)
    jobs = [(c, seed + i, int(resolution), int(padding), float(band)) for c in cats for i in range(n)]
    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            grids = pool.starmap(_voxel_job, jobs, chunksize=max(1, len(jobs) // (8 * workers)))
    else:
        grids = [_voxel_job(*j) for j in jobs]
    return np.stack(grids).astype(bool)


def _voxel_job(category: str, seed: int, resolution: int, padding: int, band: float) -> np.ndarray:
    from .procedural import generate_shape

    mesh = generate_shape(category, seed)
    occ, _, _ = parity_voxelize(mesh.vertices, mesh.faces, resolution, padding=padding, band=band)
    return occ

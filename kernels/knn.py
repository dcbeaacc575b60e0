"""The one or two nearest points within a radius, one thread per query (warp only; no scipy on the mesh path).

``cKDTree(points).query(queries, k, distance_upper_bound=radius)`` for ``k`` in (1, 2): a Warp hash grid
of the points (float32, cell = radius) lists the candidates near each query, and the distances are
compared in float64 on the float64 coordinates; a query with fewer than ``k`` points within ``radius``
gets ``inf`` and index ``len(points)`` in the missing places, as the KD-tree answers.  Ties keep the point
met first.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def nearest2_kernel(grid: wp.uint64, points32: wp.array(dtype=wp.vec3), points: wp.array(dtype=wp.vec3d),
                    queries32: wp.array(dtype=wp.vec3), queries: wp.array(dtype=wp.vec3d), radius32: float,
                    radius: wp.float64, missing: int, dist: wp.array(dtype=wp.float64, ndim=2),
                    index: wp.array(dtype=wp.int32, ndim=2)):
    """Query ``i``: the two nearest points within ``radius`` (float64 distances), ``inf`` / ``missing`` if none."""
    i = wp.tid()
    q = queries[i]
    inf = wp.float64(1.0e300) * wp.float64(1.0e300)
    d0 = inf
    d1 = inf
    j0 = missing
    j1 = missing
    query = wp.hash_grid_query(grid, queries32[i], radius32)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        d = wp.length(points[j] - q)
        if d <= radius:
            if d < d0:
                d1 = d0
                j1 = j0
                d0 = d
                j0 = j
            elif d < d1:
                d1 = d
                j1 = j
    dist[i, 0] = d0
    dist[i, 1] = d1
    index[i, 0] = j0
    index[i, 1] = j1


def nearest_within(points: np.ndarray, queries: np.ndarray, radius: float, *, k: int = 1,
                   device="cpu") -> tuple[np.ndarray, np.ndarray]:
    """Distances and indices of the ``k`` (1 or 2) nearest ``points`` of each query within ``radius``.

    Returns ``(dist, index)``: (N,) float64 and int64 for ``k == 1``, (N, 2) for ``k == 2``; ``inf`` and
    ``len(points)`` where there is none (``scipy.spatial.cKDTree.query(..., distance_upper_bound=radius)``,
    but a point at exactly ``radius`` counts).
    """
    if k not in (1, 2):
        raise ValueError(f"nearest_within: k must be 1 or 2, got {k}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    n, m = len(p), len(q)
    dist = np.full((m, 2), np.inf)
    idx = np.full((m, 2), n, dtype=np.int64)
    r = float(radius)
    if n and m and r > 0 and np.isfinite(r):
        dev = wp.get_device(device)
        c0 = 0.5 * (p.min(axis=0) + p.max(axis=0))
        ext = float(np.abs(np.concatenate([p, q]) - c0).max())
        r32 = r * (1.0 + 1e-5) + 1e-6 * ext  # the float32 grid lists a superset of the float64 ball
        # dims: about one cell a radius over the points' box, capped (the grid hashes beyond)
        box = np.ptp(p, axis=0)
        dims = [int(min(max(np.ceil(b / r32), 1), 128)) for b in box]
        grid = wp.HashGrid(dims[0], dims[1], dims[2], device=dev)
        p32 = wp.array((p - c0).astype(np.float32), dtype=wp.vec3, device=dev)
        grid.build(p32, r32)
        d_out = wp.empty((m, 2), dtype=wp.float64, device=dev)
        i_out = wp.empty((m, 2), dtype=wp.int32, device=dev)
        wp.launch(nearest2_kernel, dim=m,
                  inputs=[grid.id, p32, wp.array(p, dtype=wp.vec3d, device=dev),
                          wp.array((q - c0).astype(np.float32), dtype=wp.vec3, device=dev),
                          wp.array(q, dtype=wp.vec3d, device=dev), float(r32), r, n],
                  outputs=[d_out, i_out], device=dev)
        dist = d_out.numpy().copy()
        idx = i_out.numpy().astype(np.int64)
    if k == 1:
        return dist[:, 0].copy(), idx[:, 0].copy()
    return dist, idx

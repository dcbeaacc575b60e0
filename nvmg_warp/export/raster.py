"""Orthographic z-buffer rasterisation of triangles in numpy (the preview pictures; no plotting library).

Every triangle's pixel candidates (its bounding box) are enumerated at once, tested with edge functions at
the pixel centres, and the nearest fragment of each pixel is kept by one sort: about 20-60 ms for 10-20k
triangles at 360 px, where matplotlib's 3-D polygons took 0.4-0.8 s and a 0.3-0.5 s import.
"""

from __future__ import annotations

import numpy as np

__all__ = ["view_basis", "rasterize", "VIRIDIS"]

#: viridis sampled at 0, 1/8, ..., 1 (RGB in [0, 1]); linear in between
VIRIDIS = np.array([
    [0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530], [0.207, 0.372, 0.553],
    [0.164, 0.471, 0.558], [0.128, 0.567, 0.551], [0.135, 0.659, 0.518], [0.267, 0.749, 0.441],
    [0.478, 0.821, 0.318], [0.741, 0.873, 0.150], [0.993, 0.906, 0.144],
])


def colormap(values: np.ndarray, table: np.ndarray = VIRIDIS) -> np.ndarray:
    """RGB of ``values`` in [0, 1] (clipped), (N,) -> (N, 3) float64, by linear interpolation in ``table``."""
    v = np.clip(np.asarray(values, np.float64), 0.0, 1.0) * (len(table) - 1)
    i = np.minimum(v.astype(np.int64), len(table) - 2)
    f = (v - i)[:, None]
    return table[i] * (1.0 - f) + table[i + 1] * f


def view_basis(elev: float, azim: float) -> np.ndarray:
    """Rows: screen right, screen up, towards the camera, (3, 3) float64, for a z-up scene.

    ``elev``/``azim`` [deg] as matplotlib's ``view_init``: the camera looks at the centre from direction
    ``(cos e cos a, cos e sin a, sin e)``.
    """
    e, a = np.radians(elev), np.radians(azim)
    toward = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    up = np.cross(toward, right)
    return np.stack([right, up, toward])


def rasterize(tris: np.ndarray, colors: np.ndarray, *, basis: np.ndarray, center: np.ndarray, half: float,
              size: int, edge_darken: float = 0.15, background=(1.0, 1.0, 1.0)) -> np.ndarray:
    """Draw triangles, nearest in front, into a square image.

    Args:
        tris: Triangle corners, shape (F, 3, 3), float [m].
        colors: RGB per triangle in [0, 1], shape (F, 3).
        basis: :func:`view_basis` rows (screen right, screen up, towards the camera).
        center: Scene point at the image centre, shape (3,) [m].
        half: Half of the image side in scene units [m].
        size: Image side [px].
        edge_darken: Pixels within half a pixel of their triangle's edge are darkened by this share (a
            light wireframe, as the previews had).
        background: RGB where no triangle is.

    Returns:
        Image, shape (size, size, 3), float64 in [0, 1]; row 0 at the top.
    """
    tris = np.asarray(tris, np.float64)
    colors = np.asarray(colors, np.float64)
    img = np.zeros((size, size, 3))
    img[:] = background
    if len(tris) == 0:
        return img
    q = (tris - np.asarray(center, np.float64)) @ np.asarray(basis, np.float64).T  # (F, 3, 3): right, up, depth
    scale = size / (2.0 * half)
    u = (q[..., 0] + half) * scale  # pixel x, left to right
    v = (half - q[..., 1]) * scale  # pixel y, top to bottom
    d = q[..., 2]
    x0 = np.clip(np.floor(u.min(1)), 0, size).astype(np.int64)
    x1 = np.clip(np.ceil(u.max(1)), 0, size).astype(np.int64)
    y0 = np.clip(np.floor(v.min(1)), 0, size).astype(np.int64)
    y1 = np.clip(np.ceil(v.max(1)), 0, size).astype(np.int64)
    w, h = x1 - x0, y1 - y0
    area2 = (u[:, 1] - u[:, 0]) * (v[:, 2] - v[:, 0]) - (u[:, 2] - u[:, 0]) * (v[:, 1] - v[:, 0])
    ok = (w > 0) & (h > 0) & (np.abs(area2) > 1e-12)
    idx = np.flatnonzero(ok)
    counts = (w * h)[idx]
    total = int(counts.sum())
    if total == 0:
        return img
    tri = np.repeat(idx, counts)
    local = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    px = x0[tri] + local % w[tri]
    py = y0[tri] + local // w[tri]
    cx, cy = px + 0.5, py + 0.5
    uu, vv = u[tri], v[tri]
    # edge functions of the three edges opposite corners 0, 1, 2, signed by the triangle's area
    sgn = np.sign(area2[tri])
    e = np.zeros((total, 3))
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        e[:, k] = sgn * ((uu[:, j] - uu[:, i]) * (cy - vv[:, i]) - (vv[:, j] - vv[:, i]) * (cx - uu[:, i]))
    inside = (e >= 0).all(1)
    tri, px, py, e = tri[inside], px[inside], py[inside], e[inside]
    if tri.size == 0:
        return img
    bary = e / np.abs(area2[tri])[:, None]
    depth = (bary * d[tri]).sum(1)
    pix = py * size + px
    order = np.lexsort((-depth, pix))  # per pixel, nearest (largest depth towards the camera) first
    first = np.ones(order.size, bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    win = order[first]
    shade = colors[tri[win]].copy()
    if edge_darken > 0:
        # distance [px] to the nearest edge: edge function / edge length
        t = tri[win]
        lengths = np.stack([np.hypot(u[t, (k + 2) % 3] - u[t, (k + 1) % 3], v[t, (k + 2) % 3] - v[t, (k + 1) % 3])
                            for k in range(3)], axis=1)
        dist = (e[win] / np.maximum(lengths, 1e-12)).min(1)
        shade[dist < 0.5] *= 1.0 - edge_darken
    img.reshape(-1, 3)[pix[win]] = shade
    return img

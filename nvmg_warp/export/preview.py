"""Preview picture of a tet mesh (numpy rasteriser and Pillow; no display and no plotting library needed).

Colouring follows the paper's figure 7: red = flipped tets (non-positive signed volume), black =
surface triangles with aspect ratio above 2.6; other surface triangles are grey, Lambert-shaded. A
second panel shows the tets cut by the mid plane x = const coloured by tet aspect ratio, and a third
the aspect-ratio histogram.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["render_preview", "triangle_aspect_ratios", "TRI_AR_DISTORTED"]

#: Surface triangles with aspect ratio above this are drawn black (paper figure 7).
TRI_AR_DISTORTED = 2.6


def triangle_aspect_ratios(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle aspect ratio ``R_circ / (2 r_in)`` (1 for an equilateral triangle), (F,) float64."""
    p = np.asarray(points, dtype=np.float64)[np.asarray(faces)]
    a = np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    b = np.linalg.norm(p[:, 0] - p[:, 2], axis=1)
    c = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    s = 0.5 * (a + b + c)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((s - a) * (s - b) * (s - c) > 0, a * b * c / (8 * (s - a) * (s - b) * (s - c)), np.inf)


def _shade(tris: np.ndarray, light=(0.3, -0.5, 0.8)) -> np.ndarray:
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    lv = np.asarray(light, dtype=np.float64)
    lv /= np.linalg.norm(lv)
    return 0.35 + 0.65 * np.clip(n @ lv, 0.0, 1.0)


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _histogram_panel(values: np.ndarray, width: int, height: int, caption: str) -> np.ndarray:
    """Bars of ``values`` (40 bins) with an axis and three tick labels, (height, width, 3) uint8."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), "white")
    draw = ImageDraw.Draw(img)
    font = _font(12)
    left, right, top, bottom = 46, width - 12, 34, height - 40
    draw.text((8, 8), caption, fill="black", font=font)
    if values.size:
        lo, hi = float(values.min()) - 0.05, float(values.max()) + 0.05
        counts, edges = np.histogram(values, bins=40, range=(lo, hi))
        peak = max(int(counts.max()), 1)
        bw = (right - left) / len(counts)
        for k, c in enumerate(counts):
            if c:
                x = left + k * bw
                draw.rectangle([x, bottom - (bottom - top) * c / peak, x + bw - 1, bottom], fill=(68, 119, 170))
        for frac in (0.0, 0.5, 1.0):
            x = left + frac * (right - left)
            draw.line([x, bottom, x, bottom + 4], fill="black")
            draw.text((x - 12, bottom + 6), f"{lo + frac * (hi - lo):.2f}", fill="black", font=font)
        draw.text((left - 40, top - 4), str(peak), fill="black", font=font)
    draw.line([left, top, left, bottom, right, bottom], fill="black")
    draw.text((left + (right - left) // 2 - 45, height - 18), "tet aspect ratio", fill="black", font=font)
    return np.asarray(img)


def render_preview(mesh, path: str | os.PathLike, *, title: str | None = None, size: int = 360,
                   elev: float = 22.0, azim: float = -60.0) -> Path:
    """Write a PNG preview (shaded surface + aspect-ratio cut + histogram) atomically.

    Drawn by :func:`nvmg_warp.export.raster.rasterize` (numpy z-buffer) and Pillow: no plotting library.

    Args:
        mesh: TetMesh-like with ``points`` (V,3) [m], ``tets`` (T,4), ``surface_faces`` (F,3).
        path: Destination .png.
        title: Figure title.
        size: Side of each of the three panels [px].
        elev: Camera elevation [deg] (matplotlib's ``view_init`` convention, z up).
        azim: Camera azimuth [deg].

    Returns:
        ``Path(path)``.
    """
    from PIL import Image, ImageDraw

    from nvmg_warp._io import write_atomic
    from nvmg_warp.mesh import TET_FACES, signed_volumes
    from nvmg_warp.quality import tet_aspect_ratio

    from .meshio_io import as_tetmesh
    from .raster import colormap, rasterize, view_basis

    tm = as_tetmesh(mesh)
    p, t, f = tm.points, tm.tets, tm.surface_faces
    vol = signed_volumes(p, t)
    ar = tet_aspect_ratio(p, t)
    tri = p[f]
    colors = _shade(tri)[:, None] * np.array([0.75, 0.78, 0.85])
    colors[triangle_aspect_ratios(p, f) > TRI_AR_DISTORTED] = 0.0
    flipped = np.flatnonzero(vol <= 0)
    if flipped.size:  # faces owned by flipped tets -> red
        n = np.int64(len(p))

        def key(faces):
            s_ = np.sort(faces, axis=1).astype(np.int64)
            return (s_[:, 0] * n + s_[:, 1]) * n + s_[:, 2]

        colors[np.isin(key(f), key(t[flipped][:, TET_FACES].reshape(-1, 3)))] = (0.9, 0.05, 0.05)
    lo, hi = p.min(0), p.max(0)
    c = 0.5 * (lo + hi)
    basis = view_basis(elev, azim)
    # the projected extent of the bounding box: the whole body fits every view direction
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    half = 0.52 * float(np.abs((corners - c) @ basis[:2].T).max()) * 2.0 + 1e-12
    panels = [rasterize(tri, colors, basis=basis, center=c, half=half, size=size)]
    cent = p[t].mean(axis=1)
    keep = cent[:, 0] <= c[0]
    cut = np.ones((size, size, 3))
    if keep.any():
        sub = t[keep]
        faces = sub[:, TET_FACES].reshape(-1, 3)
        _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
        bnd = cnt[inv.ravel()] == 1
        owner = np.repeat(np.flatnonzero(keep), 4)[bnd]
        ctri = p[faces[bnd]]
        fc = colormap((ar[owner] - 1.0) / 2.0) * _shade(ctri)[:, None]
        fc[vol[owner] <= 0] = (0.9, 0.05, 0.05)
        cut = rasterize(ctri, fc, basis=basis, center=c, half=half, size=size)
        bar = colormap(np.linspace(1.0, 0.0, size // 2))  # colour bar: AR 3 at the top, 1 at the bottom
        cut[size // 4: size // 4 + len(bar), size - 14: size - 6] = bar[:, None, :]
    panels.append(cut)
    fin = ar[np.isfinite(ar)]
    caption = f"{len(t)} tets, {flipped.size} flipped, AR mean {fin.mean():.2f} max {fin.max():.2f}" \
        if fin.size else f"{len(t)} tets"
    hist = _histogram_panel(fin, size, size, caption)
    band = 26 if title else 0
    sheet = np.full((size + band + 22, 3 * size, 3), 255, np.uint8)
    sheet[band + 22:, :2 * size] = (np.concatenate(panels, axis=1) * 255).round().astype(np.uint8)
    sheet[band + 22:, 2 * size:] = hist
    img = Image.fromarray(sheet)
    draw = ImageDraw.Draw(img)
    if title:
        draw.text((8, 4), title, fill="black", font=_font(16))
    small = _font(12)
    draw.text((8, band + 4), "surface (black: tri AR > 2.6, red: flipped)", fill="black", font=small)
    draw.text((size + 8, band + 4), "cut x < mid: tet AR (bar: 1 to 3)", fill="black", font=small)
    return write_atomic(Path(path), lambda tmp: img.save(tmp, format="PNG"))

"""Preview picture of a tet mesh (matplotlib, Agg backend; no display needed).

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


def render_preview(mesh, path: str | os.PathLike, *, title: str | None = None, dpi: int = 90,
                   elev: float = 22.0, azim: float = -60.0) -> Path:
    """Write a PNG preview (shaded surface + aspect-ratio cut + histogram) atomically.

    Args:
        mesh: TetMesh-like with ``points`` (V,3) [m], ``tets`` (T,4), ``surface_faces`` (F,3).
        path: Destination .png.
        title: Figure title.
        dpi: Resolution.
        elev, azim: View angles [deg].

    Returns:
        ``Path(path)``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from nvmg_warp._io import atomic_path
    from nvmg_warp.mesh import TET_FACES, signed_volumes
    from nvmg_warp.quality import tet_aspect_ratio

    from .meshio_io import as_tetmesh

    tm = as_tetmesh(mesh)
    p, t, f = tm.points, tm.tets, tm.surface_faces
    vol = signed_volumes(p, t)
    ar = tet_aspect_ratio(p, t)
    tri = p[f]
    shade = _shade(tri)
    colors = np.stack([shade * 0.75, shade * 0.78, shade * 0.85, np.ones_like(shade)], axis=1)
    tri_ar = triangle_aspect_ratios(p, f)
    colors[tri_ar > TRI_AR_DISTORTED] = (0.0, 0.0, 0.0, 1.0)
    # faces owned by flipped tets -> red
    flipped = np.flatnonzero(vol <= 0)
    if flipped.size:
        fk = {tuple(sorted(x)) for x in t[flipped][:, TET_FACES].reshape(-1, 3).tolist()}
        red = np.array([tuple(sorted(x)) in fk for x in f.tolist()])
        colors[red] = (0.9, 0.05, 0.05, 1.0)
    lo, hi = p.min(0), p.max(0)
    c, half = 0.5 * (lo + hi), 0.5 * float((hi - lo).max()) * 1.05 + 1e-12

    fig = plt.figure(figsize=(12, 4.2))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colors, edgecolors=(0, 0, 0, 0.15), linewidths=0.2))
    ax2 = fig.add_subplot(1, 3, 2, projection="3d")
    cent = p[t].mean(axis=1)
    keep = cent[:, 0] <= c[0]
    if keep.any():
        sub = t[keep]
        faces = sub[:, TET_FACES].reshape(-1, 3)
        key = np.sort(faces, axis=1)
        _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        bnd = cnt[inv.ravel()] == 1
        owner = np.repeat(np.flatnonzero(keep), 4)[bnd]
        ctri = p[faces[bnd]]
        cmap = plt.get_cmap("viridis")
        val = np.clip((ar[owner] - 1.0) / 2.0, 0, 1)
        fc = cmap(val)
        fc[:, :3] *= _shade(ctri)[:, None]
        fc[vol[owner] <= 0] = (0.9, 0.05, 0.05, 1.0)
        ax2.add_collection3d(Poly3DCollection(ctri, facecolors=fc, edgecolors=(0, 0, 0, 0.1), linewidths=0.2))
        sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(1.0, 3.0))
        fig.colorbar(sm, ax=ax2, shrink=0.6, label="tet aspect ratio")
    for a, ttl in ((ax, "surface (black: tri AR > 2.6, red: flipped)"), (ax2, "cut x < mid: tet AR")):
        a.set_xlim(c[0] - half, c[0] + half)
        a.set_ylim(c[1] - half, c[1] + half)
        a.set_zlim(c[2] - half, c[2] + half)
        a.set_box_aspect((1, 1, 1))
        a.view_init(elev=elev, azim=azim)
        a.set_title(ttl, fontsize=9)
        a.set_axis_off()
    ax3 = fig.add_subplot(1, 3, 3)
    fin = ar[np.isfinite(ar)]
    ax3.hist(fin, bins=40, range=(float(fin.min()) - 0.05, float(fin.max()) + 0.05), color="#4477aa")
    ax3.set_xlabel("tet aspect ratio")
    ax3.set_ylabel("count")
    ax3.set_title(f"{len(t)} tets, {flipped.size} flipped, AR mean {fin.mean():.2f} max {fin.max():.2f}",
                  fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)
    return path

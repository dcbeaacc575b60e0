"""Picture grids of meshes: flat-shaded ``Poly3DCollection`` renders with matplotlib's Agg backend.

matplotlib is imported on first use, so importing :mod:`nvmg_warp.data` does not load it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nvmg_warp._io import write_atomic


def render_grid(
    meshes: Sequence,
    path: str | os.PathLike,
    *,
    columns: int = 4,
    titles: Sequence[str] | None = None,
    cell_inches: float = 2.4,
    elev: float = 20.0,
    azim: float = -55.0,
    dpi: int = 110,
    face_colors: Sequence | None = None,
) -> Path:
    """Render meshes (objects with ``vertices`` (V, 3) and ``faces`` (F, 3), y-up) into a PNG grid.

    Faces are shaded by a fixed directional light (Lambert + ambient); written atomically.
    ``face_colors``: per mesh ``None`` (the default blue) or base RGB in [0, 1] per face, shape (F, 3).

    Returns:
        The written path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    count = len(meshes)
    rows = max(1, int(np.ceil(count / columns)))
    fig = plt.figure(figsize=(columns * cell_inches, rows * cell_inches))
    light = np.array([0.4, 0.8, 0.45])
    light /= np.linalg.norm(light)
    base = np.array([0.55, 0.68, 0.85])
    for idx, mesh in enumerate(meshes):
        ax = fig.add_subplot(rows, columns, idx + 1, projection="3d")
        v = np.asarray(mesh.vertices, dtype=float)
        f = np.asarray(mesh.faces)
        # y-up model -> matplotlib z-up: (x, y, z) -> (x, -z, y)
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        light_m = np.array([light[0], -light[2], light[1]])
        shade = 0.3 + 0.7 * np.clip(n @ light_m, 0.0, 1.0)
        fc = None if face_colors is None else face_colors[idx]
        rgb = base[None, :] if fc is None else np.asarray(fc, dtype=float).reshape(-1, 3)
        colors = np.clip(shade[:, None] * rgb, 0, 1)
        # back-face culling: the painter's sort of Poly3DCollection then rarely misorders faces
        e, a = np.radians(elev), np.radians(azim)
        eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
        front = n @ eye > 0
        tri, colors = tri[front], colors[front]
        coll = Poly3DCollection(tri, facecolors=colors, edgecolors=colors, linewidths=0.3)
        ax.add_collection3d(coll)
        lo, hi = v.min(axis=0), v.max(axis=0)
        c = 0.5 * (lo + hi)
        h = 0.5 * float((hi - lo).max())
        ax.set_xlim(c[0] - h, c[0] + h)
        ax.set_ylim(c[1] - h, c[1] + h)
        ax.set_zlim(c[2] - h, c[2] + h)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=elev, azim=azim)
        ax.set_axis_off()
        if titles is not None:
            ax.set_title(titles[idx], fontsize=8)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.95 if titles else 1, wspace=0, hspace=0.05)

    def _save(tmp: Path) -> None:
        fig.savefig(tmp, dpi=dpi, format="png")

    try:
        return write_atomic(path, _save)
    finally:
        plt.close(fig)


class _Surface:
    def __init__(self, vertices, faces):
        self.vertices, self.faces = vertices, faces


def voxel_surface(occupancy: np.ndarray, labels: np.ndarray | None = None):
    """Exposed voxel faces of a grid as a triangle mesh in the unit cube (y up), with a label per face.

    Args:
        occupancy: Grid (rx, ry, rz), bool, indexed [x, y, z].
        labels: Integer label per voxel (same shape), e.g. which source an edited voxel came from.

    Returns:
        ``(mesh with .vertices (V, 3) float64 and .faces (F, 3) int64, face_labels (F,) int64)``.
    """
    occ = np.asarray(occupancy, bool)
    lab = np.zeros(occ.shape, np.int64) if labels is None else np.asarray(labels, np.int64)
    pad = np.pad(occ, 1)
    pitch = 1.0 / max(occ.shape)
    verts, faces, flabels = [], [], []
    corners = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    for axis in range(3):
        for side in (0, 1):
            shift = [0, 0, 0]
            shift[axis] = 1 if side else -1
            nb = pad[tuple(slice(1 + s, pad.shape[i] - 1 + s) for i, s in enumerate(shift))]
            idx = np.argwhere(occ & ~nb)
            if not len(idx):
                continue
            # the unit square of this face, oriented outward: permute the corner axes
            perm = [(axis + 1) % 3, (axis + 2) % 3, axis]
            quad = np.zeros((4, 3))
            for k in range(3):
                quad[:, perm[k]] = corners[:, k]
            quad[:, axis] = side
            if not side:
                quad = quad[::-1]
            base = len(verts) and sum(len(v) for v in verts)
            v = (idx[:, None, :] + quad[None]) * pitch
            verts.append(v.reshape(-1, 3))
            q = base + 4 * np.arange(len(idx))[:, None]
            faces.append(np.concatenate([q + [0, 1, 2], q + [0, 2, 3]]))
            flabels.append(np.tile(lab[tuple(idx.T)], 2))
    if not verts:
        return _Surface(np.zeros((0, 3)), np.zeros((0, 3), np.int64)), np.zeros(0, np.int64)
    return _Surface(np.concatenate(verts), np.concatenate(faces)), np.concatenate(flabels)

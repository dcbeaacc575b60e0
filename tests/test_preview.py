"""The tet-mesh preview: a real PNG with the surface, the cut and the histogram, flipped tets in red."""

from __future__ import annotations

import numpy as np
from PIL import Image

from nvmg_warp.export.preview import render_preview
from nvmg_warp.export.raster import rasterize, view_basis
from nvmg_warp.mesh import TetMesh
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid


def _block(n=4):
    occ = np.ones((n, n, n), bool)
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 1.0 / n))
    return tpl.mesh


def test_rasterize_nearest_triangle_wins_and_covers_its_area():
    # two screen-filling squares seen from +z: the nearer (z = 1) is red, the farther (z = 0) blue
    sq = np.array([[[-1, -1, 0], [1, -1, 0], [1, 1, 0]], [[-1, -1, 0], [1, 1, 0], [-1, 1, 0]]], float)
    tris = np.concatenate([sq, sq + [0, 0, 1]])
    colors = np.array([[0, 0, 1], [0, 0, 1], [1, 0, 0], [1, 0, 0]], float)
    basis = view_basis(90.0, -90.0)  # looking down -z, screen right = +x
    for order in (slice(None), slice(None, None, -1)):  # the answer must not depend on the drawing order
        img = rasterize(tris[order], colors[order], basis=basis, center=np.array([0, 0, 0.5]), half=2.0, size=40,
                        edge_darken=0.0)
        inner = img[12:28, 12:28]
        assert np.allclose(inner, [1, 0, 0]), inner.reshape(-1, 3)[:3]
        assert np.allclose(img[:8], 1.0) and np.allclose(img[:, :8], 1.0)  # outside the squares: background
        painted = (img != 1.0).any(-1).sum()
        assert abs(painted - 20 * 20) <= 2 * 20, painted  # the 2x2 square is 20x20 px at 10 px per unit


def test_preview_png_panels_and_flipped_red(tmp_path):
    mesh = _block()
    ok = render_preview(mesh, tmp_path / "ok.png", title="block")
    img = np.asarray(Image.open(ok).convert("RGB")).astype(int)
    h, w, _ = img.shape
    assert w == 3 * (w // 3) and h > w // 3
    for k in range(3):  # each panel draws something besides the white background
        assert ((img[:, k * w // 3:(k + 1) * w // 3] < 200).any(-1)).sum() > 500
    red = lambda im: ((im[..., 0] > 180) & (im[..., 1] < 60) & (im[..., 2] < 60)).sum()  # noqa: E731
    assert red(img) == 0
    bad = TetMesh(mesh.points, mesh.tets.copy())
    corner = int(np.argmin(np.abs(bad.points - bad.points.min(0)).sum(1)))  # a surface corner's tets
    owners = np.flatnonzero((bad.tets == corner).any(1))
    bad.tets[owners] = bad.tets[owners][:, [1, 0, 2, 3]]  # the corner's tets mirrored: negative volumes
    flipped = render_preview(bad, tmp_path / "bad.png")
    assert red(np.asarray(Image.open(flipped).convert("RGB")).astype(int)) > 0
    assert sorted(q.name for q in tmp_path.iterdir()) == ["bad.png", "ok.png"]  # no temporary left

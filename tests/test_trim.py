"""The distance band's dilation taken off solid parts, thin parts kept (nvmg_warp.thin.trim_band)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import label

from nvmg_warp.thin import _dilate6, _dilate26, inside_voxels, one_voxel_thin, trim_band
from nvmg_warp.voxelize import voxelize_mesh
from tests.test_fidelity import _BOX_F, box


def _cuboid(lo, hi):
    c = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float)
    return np.asarray(lo) + c * (np.asarray(hi) - np.asarray(lo)), _BOX_F.copy()


def _union(*parts):
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def test_dilations():
    a = np.zeros((5, 5, 5), bool)
    a[2, 2, 2] = True
    assert _dilate26(a).sum() == 27 and _dilate6(a).sum() == 7 and _dilate6(a)[1, 2, 2] and not _dilate6(a)[1, 1, 2]


def test_trim_takes_the_band_off_a_box_and_keeps_its_inside():
    v, f = box()
    grid = voxelize_mesh(v, f, 16, device="cpu")
    inside = inside_voxels(grid, v, f, device="cpu")
    assert inside.any() and (inside <= grid.occupancy).all() and inside.sum() < grid.occupancy.sum()
    out = trim_band(grid, v, f, device="cpu")
    occ = out.occupancy
    assert (occ <= grid.occupancy).all() and (inside <= occ).all()
    assert occ.sum() < grid.occupancy.sum()
    np.testing.assert_array_equal(out.origin, grid.origin)
    assert out.pitch == grid.pitch


def test_trim_keeps_a_thin_plate_and_a_rod_on_its_block():
    """A plate a third of a voxel thick has no inside voxel: untouched.  A rod thinner than a voxel on a
    block stays attached (one connected part)."""
    plate = _cuboid([-0.5, -0.4, -0.005], [0.5, 0.4, 0.005])
    grid = voxelize_mesh(*plate, 24, device="cpu")
    out = trim_band(grid, *plate, device="cpu")
    np.testing.assert_array_equal(out.occupancy, grid.occupancy)
    block = _cuboid([-0.5, -0.15, -0.15], [-0.2, 0.15, 0.15])
    rod = _cuboid([-0.2, -0.01, -0.01], [0.5, 0.01, 0.01])
    v, f = _union(block, rod)
    grid = voxelize_mesh(v, f, 24, device="cpu")
    out = trim_band(grid, v, f, device="cpu")
    assert out.occupancy.sum() < grid.occupancy.sum()
    _, parts = label(out.occupancy, structure=np.ones((3, 3, 3)))
    assert parts == 1
    # the rod's far end is still there
    ijk = np.floor((np.array([0.45, 0.0, 0.0]) - out.origin) / out.pitch).astype(int)
    assert out.occupancy[max(ijk[0] - 1, 0):ijk[0] + 2].any()


def test_trim_keeps_two_voxel_thickness():
    """A slab with one layer of inside voxels and the band's layer beside it is not trimmed to one voxel
    (without ``keep_thickness`` it would be)."""
    slab = _cuboid([-0.5, -0.5, -0.015], [0.5, 0.5, 0.015])  # 0.66 voxel thick at 24^3
    grid = voxelize_mesh(*slab, 24, device="cpu")
    inside = inside_voxels(grid, *slab, device="cpu")
    assert 0 < inside.sum() < grid.occupancy.sum()
    bare = trim_band(grid, *slab, device="cpu", keep_thickness=0)
    assert one_voxel_thin(bare.occupancy).sum() > one_voxel_thin(grid.occupancy).sum()
    out = trim_band(grid, *slab, device="cpu")
    assert not (one_voxel_thin(out.occupancy) & ~one_voxel_thin(grid.occupancy)).any()


def test_fit_surface_with_trim_is_flip_free_and_keeps_the_plain_fallback_grid():
    from nvmg_warp.quality import self_intersections
    from nvmg_warp.targets import fit_config, fit_surface

    v, f = box()
    grid = voxelize_mesh(v, f, 16, device="cpu")
    tpl, res, si, info = fit_surface(grid, v, f, config=fit_config(steps=20), device="cpu", trim=True,
                                     qef={"steps": 5, "samples_per_vertex": 10})
    assert res.min_det_ratio > 0 and info["runs"] >= 2
    np.testing.assert_array_equal(si, self_intersections(res.points, tpl.surface_faces))
    # the trimmed template has fewer tets than the untrimmed one (every filled voxel gives Kuhn tets)
    from nvmg_warp.tetra import voxels_to_tets

    assert len(tpl.mesh.tets) < len(voxels_to_tets(grid).mesh.tets)

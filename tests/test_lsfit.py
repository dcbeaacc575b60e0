"""Least-squares surface placement (nvmg_warp.lsfit) and the close fit's least-squares stage (targets.ls_stage)."""

from __future__ import annotations

import numpy as np
import pytest

from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.lsfit import LSFit, closest_faces
from nvmg_warp.quality import chamfer_distance, self_intersections, tet_aspect_ratio
from tests.test_fidelity import box


def _icosphere(subdiv: int, radius: float = 1.0):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def test_closest_faces_gives_the_closest_point():
    v, f = box()
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.0, 1.0, (300, 3))
    face, bary = closest_faces(v, f, q, device="cpu")
    assert (face >= 0).all()
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-5)
    assert (bary > -1e-5).all()
    p = np.einsum("nk,nkj->nj", bary, v[f[face]])
    np.testing.assert_allclose(p, SurfaceClosestPoint(v, f, device="cpu")(q), atol=1e-5)
    far, _ = closest_faces(v, f, np.array([[10.0, 0, 0]]), device="cpu", max_dist=1.0)
    assert far[0] == -1


def test_chords_of_a_sphere_move_outward_and_fit_closer():
    """A coarse polyhedron inscribed in a sphere: its least-squares vertices sit outside the sphere (the
    chords then cut it), and both directions of the Chamfer distance shrink."""
    v, f = _icosphere(4)            # the input: a fine sphere
    xs, sf = _icosphere(1)          # the output: 42 vertices on it, edges ~0.6
    cell = 0.6
    out = LSFit(v, f, cell_size=cell, samples_per_vertex=200, trust=0.5, device="cpu").solve(xs, sf)
    r = np.linalg.norm(out, axis=1)
    assert np.median(r) > 1.0 + 0.01, np.median(r)
    assert r.max() < 1.0 + 0.25 * cell + 1e-9  # the move cap
    c0 = chamfer_distance((xs, sf), (v, f), samples=6000)
    c1 = chamfer_distance((out, sf), (v, f), samples=6000)
    assert c1 < 0.7 * c0, (c0, c1)


def test_fixed_vertices_stay():
    v, f = _icosphere(3)
    xs, sf = _icosphere(1)
    movable = np.arange(len(xs)) % 2 == 0
    out = LSFit(v, f, cell_size=0.6, device="cpu").solve(xs, sf, movable=movable)
    np.testing.assert_array_equal(out[~movable], xs[~movable])
    assert np.linalg.norm(out[movable] - xs[movable], axis=1).max() > 1e-3


@pytest.fixture(scope="module")
def sphere_fits():
    from nvmg_warp.targets import fit_config, fit_surface
    from nvmg_warp.voxelize import voxelize_mesh

    v, f = _icosphere(3, radius=0.5)
    grid = voxelize_mesh(v, f, 12, device="cpu")
    cfg = fit_config()
    return v, f, cfg, fit_surface(grid, v, f, config=cfg, device="cpu", ls=None), \
        fit_surface(grid, v, f, config=cfg, device="cpu")


def test_ls_stage_fits_closer_flip_free_and_keeps_quality(sphere_fits):
    """The default close fit (with the least-squares stage) against the same fit without it on a sphere at
    12^3: closer, every tet positive, no self-intersection, no tet above the snap's aspect-ratio limit
    unless it was there before."""
    v, f, cfg, (t0, r0, si0, _), (t1, r1, si1, info) = sphere_fits
    assert len(t0.mesh.tets) == len(t1.mesh.tets)
    assert r1.min_det_ratio > 0 and len(si1) == 0
    np.testing.assert_array_equal(si1, self_intersections(r1.points, t1.surface_faces))
    p, t = r1.points, t1.mesh.tets
    det = np.einsum("ij,ij->i", p[t[:, 1]] - p[t[:, 0]], np.cross(p[t[:, 2]] - p[t[:, 0]], p[t[:, 3]] - p[t[:, 0]]))
    assert (det > 0).all()
    c0 = chamfer_distance((r0.points, t0.surface_faces), (v, f), samples=8000)
    c1 = chamfer_distance((r1.points, t1.surface_faces), (v, f), samples=8000)
    assert c1 < 0.95 * c0, (c0, c1)
    ar0 = tet_aspect_ratio(r0.points, t0.mesh.tets).max()
    assert tet_aspect_ratio(p, t).max() <= max(cfg.snap_max_aspect, ar0) + 1e-6
    assert info["runs"] == 3  # fit, QEF stage, least-squares stage (no fold)


def test_auto_trim_only_where_the_fit_bridges_a_groove(sphere_fits):
    """trim='auto': a sphere (nothing bridged) keeps the untrimmed fit; a block with a slot one cell wide
    (the band fills it) tries the trimmed one, keeps the nearer, flip-free either way."""
    from manifold3d import Manifold

    from nvmg_warp.targets import TRIM_GATE, bridged_share, fit_config, fit_surface
    from nvmg_warp.voxelize import voxelize_mesh

    v, f, cfg, (t0, r0, _, _), _ = sphere_fits
    assert bridged_share(r0.points, t0.surface_faces, v, f, t0.cell_size) <= TRIM_GATE
    grid = voxelize_mesh(v, f, 12, device="cpu")
    _, _, _, info = fit_surface(grid, v, f, config=cfg, device="cpu", trim="auto")
    assert info["trimmed"] is False and info["bridged"] <= TRIM_GATE
    m = Manifold.cube([1.0, 0.6, 0.5]) - Manifold.cube([0.1, 0.8, 0.3]).translate([0.45, -0.1, 0.25])
    mm = m.to_mesh()
    bv, bf = np.asarray(mm.vert_properties[:, :3], np.float64), np.asarray(mm.tri_verts, np.int64)
    grid = voxelize_mesh(bv, bf, 14, device="cpu")
    tu, ru, _, _ = fit_surface(grid, bv, bf, config=fit_config(), device="cpu", trim=False)
    tp, rp, sip, info = fit_surface(grid, bv, bf, config=fit_config(), device="cpu", trim="auto")
    assert info["bridged"] > TRIM_GATE and info["trimmed"] is True
    assert rp.min_det_ratio > 0 and len(sip) == 0
    assert len(tp.mesh.tets) < len(tu.mesh.tets)
    cu = chamfer_distance((ru.points, tu.surface_faces), (bv, bf), samples=4000)
    cp = chamfer_distance((rp.points, tp.surface_faces), (bv, bf), samples=4000)
    assert cp < 0.3 * cu, (cu, cp)  # the slot is cut, not bridged
    with pytest.raises(ValueError):
        fit_surface(grid, bv, bf, config=fit_config(), device="cpu", trim="sometimes")


def test_ls_targets_stay_in_the_input_box_so_a_flat_base_stays_flat():
    """The least-squares place of a vertex next to a rounded rim overshoots past the input's extreme planes;
    the stage clamps its targets to the input's bounding box (targets.LS_CLAMP_BOX), so a cylinder's base
    comes out flat (no vertex below it: a body resting on its base touches the floor at the whole face).
    Without the clamp the same fit pokes vertices out of the box."""
    import trimesh

    from nvmg_warp.targets import LS_STAGE, fit_config, fit_surface
    from nvmg_warp.voxelize import voxelize_mesh

    m = trimesh.creation.cylinder(radius=0.5, height=1.2, sections=48)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    grid = voxelize_mesh(v, f, 12, device="cpu")
    lo, hi = v.min(0), v.max(0)
    out = {}
    for clamp in (True, False):
        t, r, si, _ = fit_surface(grid, v, f, config=fit_config(), device="cpu", trim=False,
                                  ls={**LS_STAGE, "clamp_box": clamp})
        assert r.min_det_ratio > 0 and len(si) == 0
        out[clamp] = float(np.maximum(lo - r.points, r.points - hi).max())
    assert out[True] <= 1e-6 * np.ptp(v, axis=0).max(), out
    assert out[False] > 1e-4 * np.ptp(v, axis=0).max(), out

"""Feature-aware targets (nvmg_warp.targets): sharp edges found and kept, flat tets peeled, no flips."""

from __future__ import annotations

import numpy as np
import pytest

from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.config import DeformConfig
from nvmg_warp.optim import deform
from nvmg_warp.quality import surface_topology
from nvmg_warp.targets import FeatureTargets, feature_lines, fit_template, flat_tets, weld
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import voxelize_mesh

_BOX_F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                   [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])


def _rot(deg):
    a, b, c = np.radians(deg)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


def box(size=(1.0, 0.8, 0.6), deg=(23.0, 31.0, 17.0)):
    """A rotated box, (8, 3) float64 and (12, 3) int64 (outward)."""
    c = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float) - 0.5
    return (c * np.asarray(size)) @ _rot(deg).T, _BOX_F.copy()


def _edge_error(segments, p, faces):
    t = np.linspace(0, 1, 21)[:, None]
    q = np.concatenate([a + t * (b - a) for a, b in segments])
    c = SurfaceClosestPoint(p, faces, device="cpu")(q)
    return float(np.linalg.norm(c - q, axis=1).max())


def test_feature_lines_of_a_box_and_weld():
    v, f = box()
    seg, corners = feature_lines(v, f)
    assert len(seg) == 12 and len(corners) == 8
    # a seam (duplicated vertices) is welded: the same 12 edges
    v2 = np.concatenate([v, v[:4]])
    f2 = f.copy()
    f2[:2] = f2[:2] + 8 * (f2[:2] < 4)
    assert len(weld(v2, f2)[0]) == 8
    assert len(feature_lines(v2, f2)[0]) == 12
    # a flat-shaded icosahedron-like smooth shape below the threshold has none
    seg_none, _ = feature_lines(v, f, angle_deg=95.0)
    assert len(seg_none) == 0


@pytest.fixture(scope="module")
def fitted_box():
    v, f = box()
    grid = voxelize_mesh(v, f, 16, device="cpu")
    return v, f, grid


def test_fit_template_peels_only_flat_tets_and_pins_features(fitted_box):
    v, f, grid = fitted_box
    tpl, tg = fit_template(grid, v, f, device="cpu")
    topo = surface_topology(tpl.surface_faces)
    assert topo["watertight"] and topo["manifold"] and topo["euler_characteristic"] == 2
    assert isinstance(tg, FeatureTargets) and tg.fixed.any() and not tg.fixed.all()
    assert len(tg.relaxation_weights) == len(tpl.surface_vertices)
    # pinned targets lie on the box's edges
    pins = tg.fixed_points[tg.fixed]
    assert _edge_error(tg.segments, *box()) < 1e-6  # the segments are the box's edges (float32 BVH)
    d_face = np.linalg.norm(SurfaceClosestPoint(v, f, device="cpu")(pins) - pins, axis=1)
    assert d_face.max() < 1e-6
    # the tets that would flatten (four surface vertices, coplanar targets) are peeled
    tpl0 = voxels_to_tets(grid)
    tg0 = FeatureTargets(v, f, cell_size=tpl0.cell_size, device="cpu").bind(tpl0)
    before = int(flat_tets(tpl0, tg0(tpl0.mesh.points[tpl0.surface_vertices])).sum())
    after = int(flat_tets(tpl, tg(tpl.mesh.points[tpl.surface_vertices])).sum())
    assert before > 0 and after < 0.2 * before, (before, after)


def test_feature_targets_follow_sharp_edges_better_without_flips(fitted_box):
    """On a rotated box at 16^3 the output surface follows the box's edges closer with feature targets than
    with closest points, with every tet positive."""
    v, f, grid = fitted_box
    cfg = DeformConfig(steps=40, relaxation=1.0)
    tpl0 = voxels_to_tets(grid)
    r0 = deform(tpl0, SurfaceClosestPoint(v, f, device="cpu"), config=cfg, device="cpu")
    tpl, tg = fit_template(grid, v, f, device="cpu")
    r1 = deform(tpl, tg, config=cfg, device="cpu")
    for r, t in ((r0, tpl0), (r1, tpl)):
        a = r.points[t.mesh.tets[:, 0]]
        det = np.einsum("ij,ij->i", r.points[t.mesh.tets[:, 1]] - a,
                        np.cross(r.points[t.mesh.tets[:, 2]] - a, r.points[t.mesh.tets[:, 3]] - a))
        assert (det > 0).all()
    seg = tg.segments
    e0 = _edge_error(seg, r0.points, tpl0.surface_faces) / grid.pitch
    e1 = _edge_error(seg, r1.points, tpl.surface_faces) / grid.pitch
    assert e1 < 0.8 * e0, (e0, e1)


def test_deform_fitted_reports_a_clean_surface_and_releases_pins(fitted_box):
    """deform_fitted returns a flip-free result with the self-intersections of its surface (re-running
    without the pins of folded triangles), and pins never grow."""
    from nvmg_warp.quality import self_intersections
    from nvmg_warp.targets import deform_fitted

    v, f, grid = fitted_box
    tpl, tg = fit_template(grid, v, f, device="cpu")
    pinned = int(tg.fixed.sum())
    relaxed = tg.relaxation_weights.copy()
    res, si, runs = deform_fitted(tpl, tg, config=DeformConfig(steps=30, relaxation=1.0), device="cpu")
    assert 1 <= runs <= 3 and int(tg.fixed.sum()) <= pinned
    assert (tg.relaxation_weights <= relaxed).all()  # a fold only ever turns relaxation off
    np.testing.assert_array_equal(si, self_intersections(res.points, tpl.surface_faces))
    assert res.min_det_ratio > 0


def test_fit_config_sets_the_measured_levers():
    from nvmg_warp.targets import fit_config

    c = fit_config()
    assert c.relaxation == 1.0 and c.snap_final and c.snap_max_aspect == 4.5 and c.snap_min_dihedral == 12.0
    assert fit_config(DeformConfig(steps=7), weight_projection_final=9.0).steps == 7
    assert fit_config(weight_projection_final=9.0).weight_projection_final == 9.0


def test_device_targets_match_the_host_path(fitted_box):
    """FeatureTargets on the device (BVH query + pinned rows scattered by a kernel) = the host call."""
    import warp as wp

    v, f, grid = fitted_box
    tpl, tg = fit_template(grid, v, f, device="cpu")
    xs = tpl.mesh.points[tpl.surface_vertices] + 0.1 * grid.pitch
    scale, origin = grid.pitch, xs.mean(axis=0)
    local = wp.array(((xs - origin) / scale).astype(np.float32), dtype=wp.vec3, device="cpu")
    ids = wp.array(np.arange(len(xs), dtype=np.int32), dtype=wp.int32, device="cpu")
    out = wp.zeros(len(xs), dtype=wp.vec3, device="cpu")
    tg.device_targets(local, ids, scale, origin, out, hinted=False)
    dev = out.numpy().astype(np.float64) * scale + origin
    host = tg(local.numpy().astype(np.float64) * scale + origin)
    np.testing.assert_allclose(dev, host, atol=1e-5 * grid.pitch * 30)
    assert tg.fixed.any() and np.allclose(dev[tg.fixed], tg.fixed_points[tg.fixed], atol=1e-5)


def test_fit_surface_composes_the_stage(fitted_box):
    """fit_surface: peeled template + feature targets + deform_fitted (fit_config); a flip-free result whose
    reported self-intersections are those of its surface, and a closer fit than the plain stage."""
    from nvmg_warp.quality import chamfer_distance, self_intersections
    from nvmg_warp.targets import fit_config, fit_surface

    v, f, grid = fitted_box
    tpl, res, si, info = fit_surface(grid, v, f, config=fit_config(steps=40), device="cpu")
    assert info["runs"] >= 1 and isinstance(info["fallback"], bool)
    assert res.min_det_ratio > 0 and len(res.points) == len(tpl.mesh.points)
    np.testing.assert_array_equal(si, self_intersections(res.points, tpl.surface_faces))
    plain = voxels_to_tets(grid)
    r0 = deform(plain, SurfaceClosestPoint(v, f, device="cpu"), config=DeformConfig(steps=40), device="cpu")
    c_fit = chamfer_distance((res.points, tpl.surface_faces), (v, f), samples=4000)
    c_plain = chamfer_distance((r0.points, plain.surface_faces), (v, f), samples=4000)
    assert c_fit < 0.7 * c_plain, (c_fit, c_plain)

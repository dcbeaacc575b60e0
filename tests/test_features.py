"""Tangent-plane (QEF) targets (nvmg_warp.features) and the QEF stage of the close fit (targets.qef_stage)."""

from __future__ import annotations

import numpy as np
import pytest

from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.features import QEFTargets, vertex_normals
from nvmg_warp.quality import chamfer_distance, self_intersections
from nvmg_warp.targets import fit_surface
from nvmg_warp.voxelize import voxelize_mesh
from tests.test_fidelity import box


class _Sheet:
    """Stand-in template: a flat square grid of surface vertices (what QEFTargets.bind reads)."""

    def __init__(self, xs, faces, cell):
        from types import SimpleNamespace

        self.mesh = SimpleNamespace(points=xs)
        self.surface_vertices = np.arange(len(xs))
        self.surface_faces = faces
        self.cell_size = cell


def _grid_sheet(n, cell, z):
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    xs = np.column_stack([ij * cell, np.full(len(ij), z)]).astype(np.float64)
    k = lambda i, j: i * n + j  # noqa: E731
    f = [[k(i, j), k(i + 1, j), k(i + 1, j + 1)] for i in range(n - 1) for j in range(n - 1)]
    f += [[k(i, j), k(i + 1, j + 1), k(i, j + 1)] for i in range(n - 1) for j in range(n - 1)]
    return xs, np.array(f)


def test_vertex_normals_of_a_box_point_outward():
    v, f = box()
    n = vertex_normals(v, f, np.arange(len(v)))
    outward = v - v.mean(axis=0)
    assert (np.einsum("ij,ij->i", n, outward) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


def test_flat_region_is_a_point_to_plane_pull():
    """Above a flat face the target is straight below the vertex (the tangential place is kept)."""
    v = np.array([[-1.0, -1, 0], [3, -1, 0], [3, 3, 0], [-1, 3, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    cell = 0.25
    xs, sf = _grid_sheet(6, cell, 0.1)
    xs[:, :2] += 0.03 * np.sin(np.arange(len(xs)))[:, None]  # off the grid: no tangential snapping
    q = QEFTargets(v, f, cell_size=cell, device="cpu").bind(_Sheet(xs, sf, cell))
    t = q(xs)
    np.testing.assert_allclose(t[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(t[:, :2], xs[:, :2], atol=1e-6)


def test_vertex_near_a_sharp_edge_goes_onto_it():
    """A vertex whose Voronoi cell holds both faces of a 90 deg edge is placed on the edge, where the
    closest point (on one face) is not; with the eigenvalue cutoff at 1 (rank 1) it is not."""
    v, f = box(size=(1.0, 1.0, 1.0), deg=(0.0, 0.0, 0.0))  # the unit cube centred at 0
    cell = 0.1
    # a row of vertices just outside the edge x = y = 0.5, shifted so that the closest point is on x = 0.5
    z = np.linspace(-0.3, 0.3, 7)
    xs = np.column_stack([np.full(7, 0.53), np.full(7, 0.47), z])
    ring = np.concatenate([xs + [0.0, -0.1, 0.0], xs + [-0.1, 0.0, 0.0]])
    pts = np.concatenate([xs, ring])
    # faces: strips joining the row to each ring (outward normals ~ +x / +y)
    faces = []
    for i in range(6):
        a, b, c, d = i, i + 1, 7 + i, 8 + i
        faces += [[a, c, b], [b, c, d]]
        a2, c2, d2 = i, 14 + i, 15 + i
        faces += [[a2, b, c2], [b, d2, c2]]
    faces = np.array(faces)
    nrm = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
    faces[nrm @ np.array([1.0, 1.0, 0.0]) < 0] = faces[nrm @ np.array([1.0, 1.0, 0.0]) < 0][:, ::-1]  # outward
    q = QEFTargets(v, f, cell_size=cell, radius=1.0, samples_per_vertex=400, device="cpu")
    q.bind(_Sheet(pts, faces, cell))
    t = q(pts)[:7]
    c = SurfaceClosestPoint(v, f, device="cpu")(xs)
    d_edge = np.linalg.norm(t[:, :2] - 0.5, axis=1)
    d_edge_closest = np.linalg.norm(c[:, :2] - 0.5, axis=1)
    assert d_edge.max() < 0.2 * cell, d_edge
    assert d_edge_closest.min() > 0.2 * cell
    q.cutoff = 0.99  # only the strongest direction kept: a point-to-plane pull, not onto the edge
    q._last = None
    t1 = q(pts)[:7]
    assert np.linalg.norm(t1[:, :2] - 0.5, axis=1).min() > 0.2 * cell


@pytest.fixture(scope="module")
def fitted():
    v, f = box()
    grid = voxelize_mesh(v, f, 16, device="cpu")
    from nvmg_warp.targets import fit_config

    cfg = fit_config()  # the stage takes its 10 steps out of the 60 (a 30-step schedule leaves too few)
    # the QEF stage alone (the least-squares stage after it is tested in test_lsfit.py)
    return v, f, grid, cfg, fit_surface(grid, v, f, config=cfg, device="cpu", qef=None, ls=None), \
        fit_surface(grid, v, f, config=cfg, device="cpu", qef={"steps": 10, "samples_per_vertex": 20}, ls=None)


def test_qef_stage_fits_closer_without_flips(fitted):
    """The QEF stage on a rotated box at 16^3: closer to the input than the fit without it, every tet
    positive, the reported self-intersections those of the surface, tet quality within the snap's limit."""
    from nvmg_warp.quality import tet_aspect_ratio

    v, f, grid, cfg, (t0, r0, si0, _), (t1, r1, si1, info) = fitted
    assert r1.min_det_ratio > 0 and info["runs"] >= 2
    np.testing.assert_array_equal(si1, self_intersections(r1.points, t1.surface_faces))
    c0 = chamfer_distance((r0.points, t0.surface_faces), (v, f), samples=4000)
    c1 = chamfer_distance((r1.points, t1.surface_faces), (v, f), samples=4000)
    assert c1 < 0.7 * c0, (c0, c1)
    ar0 = tet_aspect_ratio(r0.points, t0.mesh.tets).max()
    ar1 = tet_aspect_ratio(r1.points, t1.mesh.tets).max()
    assert ar1 <= max(cfg.snap_max_aspect, ar0) + 0.5, (ar0, ar1)


def test_release_gives_the_plain_closest_point():
    v = np.array([[-1.0, -1, 0], [3, -1, 0], [3, 3, 0], [-1, 3, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    cell = 0.25
    xs, sf = _grid_sheet(4, cell, 0.1)
    q = QEFTargets(v, f, cell_size=cell, device="cpu").bind(_Sheet(xs, sf, cell))
    assert q.release(np.array([0])) > 0 and q.plain[sf[0]].all()
    assert q.release(np.array([0])) == 0  # nothing new
    t = q(xs)
    np.testing.assert_allclose(t[:, 2], 0.0, atol=1e-6)


def test_targets_are_continuous_in_the_vertex_positions():
    """Soft assignment and smooth truncation: a round-off-sized move of the vertices moves the targets by
    round-off too (a hard Voronoi split or eigenvalue cutoff would jump), here on a sphere's cap."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    cell = 0.15
    xs, sf = _grid_sheet(8, cell, 1.05)
    xs[:, :2] -= 3.5 * cell  # a sheet over the north pole
    q = QEFTargets(s.vertices, s.faces, cell_size=cell, device="cpu", refresh=0.0).bind(_Sheet(xs, sf, cell))
    t0 = q(xs)
    rng = np.random.default_rng(1)
    t1 = q(xs + 1e-9 * cell * rng.standard_normal(xs.shape))
    assert np.abs(t1 - t0).max() < 1e-5 * cell
    assert np.abs(t0 - xs).max() > 0.01 * cell  # the targets are not the points themselves

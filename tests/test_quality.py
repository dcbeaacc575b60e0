"""Quality metrics on cells whose answer is known in closed form."""

import json

import numpy as np
import pytest

from nvmg_warp.mesh import TetMesh
from nvmg_warp.quality import (
    chamfer_distance,
    dihedral_angles,
    flipped_triangles,
    quality_report,
    self_intersections,
    surface_topology,
    tet_aspect_ratio,
    tri_aspect_ratio,
)
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid

REG = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)  # regular tet
KUHN = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 1, 1]], dtype=np.float64)


def _pos(p):
    t = np.array([[0, 1, 2, 3]])
    v = np.linalg.det(np.stack([p[1] - p[0], p[2] - p[0], p[3] - p[0]]))
    return t if v > 0 else np.array([[0, 2, 1, 3]])


def test_regular_cells_have_ratio_one():
    np.testing.assert_allclose(tet_aspect_ratio(REG, _pos(REG)), [1.0], rtol=1e-12)
    eq = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    np.testing.assert_allclose(tri_aspect_ratio(eq, [[0, 1, 2]]), [1.0], rtol=1e-12)
    d = dihedral_angles(REG, _pos(REG))
    np.testing.assert_allclose(d, np.degrees(np.arccos(1 / 3)), rtol=1e-12)


def test_kuhn_tet_exact_values():
    # h_max = sqrt(3); faces: two of area 1/2, two of area sqrt(2)/2; V = 1/6
    # r_in = 3V / A = 0.5 / (1 + sqrt 2); ratio = sqrt(3) / (2 sqrt(6) r_in) = (1 + sqrt 2) / sqrt(2)
    np.testing.assert_allclose(tet_aspect_ratio(KUHN, _pos(KUHN)), [(1 + np.sqrt(2)) / np.sqrt(2)], rtol=1e-12)
    d = np.sort(dihedral_angles(KUHN, _pos(KUHN)).ravel())
    np.testing.assert_allclose(d, [45, 45, 60, 90, 90, 90], atol=1e-9)  # an orthoscheme: three right angles
    # right isosceles triangle: R = sqrt(2)/2, r = (2 - sqrt 2)/2 -> R/(2r) = (1 + sqrt 2)/2
    np.testing.assert_allclose(tri_aspect_ratio(KUHN, [[0, 1, 2]]), [(1 + np.sqrt(2)) / 2], rtol=1e-12)


def test_sliver_and_degenerate_cells():
    eps = 1e-4
    sliver = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, eps], [0.5, 0.5, -eps]], float)
    t = _pos(sliver)
    assert tet_aspect_ratio(sliver, t)[0] > 1e3
    dih = dihedral_angles(sliver, t)
    assert dih.min() < 0.1 and dih.max() > 179.9
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    assert np.isinf(tet_aspect_ratio(flat, [[0, 1, 2, 3]])[0])
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float)
    assert np.isinf(tri_aspect_ratio(line, [[0, 1, 2]])[0])


def test_inverted_tet_is_counted_not_hidden():
    inv = REG[[0, 2, 1, 3]] if np.linalg.det(np.stack([REG[1] - REG[0], REG[2] - REG[0], REG[3] - REG[0]])) > 0 else REG
    m = TetMesh(inv, [[0, 1, 2, 3]])
    r = quality_report(m)
    assert r.inverted_tets == 1 and r.min_volume < 0
    # aspect ratio is orientation-blind
    assert r.tet_aspect_ratio["max"] == pytest.approx(1.0)


def test_flipped_triangles_relative_to_template():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    q = p.copy()
    q[2] = [0, -1, 0]
    assert flipped_triangles(q, np.array([[0, 1, 2]]), p).tolist() == [True]
    assert flipped_triangles(p, np.array([[0, 1, 2]]), p).tolist() == [False]


def _two_triangles(offset):
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],
                  [0.2, 0.2, -1 + offset], [0.3, 0.2, 1 + offset], [0.2, 0.3, 1 + offset]], float)
    return p, np.array([[0, 1, 2], [3, 4, 5]])


def test_self_intersection_crossing_touching_and_apart():
    p, f = _two_triangles(0.0)
    assert len(self_intersections(p, f)) == 1
    p, f = _two_triangles(2.0)  # far above
    assert len(self_intersections(p, f)) == 0
    # touching: a vertex of one triangle lies exactly on the other
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 0], [0.3, 0.2, 1], [0.2, 0.3, 1]], float)
    assert len(self_intersections(p, np.array([[0, 1, 2], [3, 4, 5]]))) == 1
    # coplanar overlapping
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.1, 0.1, 0], [1.1, 0.1, 0], [0.1, 1.1, 0]], float)
    assert len(self_intersections(p, np.array([[0, 1, 2], [3, 4, 5]]))) == 1


def test_closed_template_surface_has_no_self_intersections():
    occ = np.zeros((8, 8, 8), bool)
    occ[2:6, 2:6, 2:6] = True
    occ[3, 3, 5] = False
    tp = voxels_to_tets(VoxelGrid.unit(occ))
    assert len(self_intersections(tp.mesh.points, tp.surface_faces)) == 0
    # push one surface vertex through the opposite wall: now there must be intersections
    p = tp.mesh.points.copy()
    top = np.flatnonzero(np.isclose(p[:, 2], 6 / 8))
    v = top[len(top) // 2]
    p[v, 2] = 1.0 / 8
    assert len(self_intersections(p, tp.surface_faces)) > 0


def test_surface_topology_open_and_nonmanifold():
    open_tri = np.array([[0, 1, 2]])
    t = surface_topology(open_tri)
    assert not t["watertight"] and t["boundary_edges"] == 3
    # two tetrahedra surfaces sharing one vertex: watertight but not vertex-manifold
    f1 = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    f2 = f1.copy() + 3
    f2[f2 == 3] = 0  # glue vertex 3 of the second onto vertex 0? use 0 as the shared vertex
    faces = np.concatenate([f1, np.where(f1 == 0, 0, f1 + 3)])
    t = surface_topology(faces)
    assert t["watertight"] and not t["vertex_manifold"] and t["nonmanifold_vertices"] == 1


def test_chamfer_zero_for_same_surface_and_offset_for_shifted():
    occ = np.zeros((4, 4, 4), bool)
    occ[1:3, 1:3, 1:3] = True
    tp = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 1.0))
    a = (tp.mesh.points, tp.surface_faces)
    assert chamfer_distance(a, a, samples=2000, normalize=False) < 1e-6
    # a cube of side 2 and the same cube scaled about its centre by 1.1: the distance is between
    # 0.1 (faces) and 0.1*sqrt(3) (corners), so the mean lies in that range
    c = tp.mesh.points.mean(0)
    b = ((tp.mesh.points - c) * 1.1 + c, tp.surface_faces)
    d = chamfer_distance(a, b, samples=4000, normalize=False)
    assert 0.09 < d < 0.12


def test_report_json_has_required_keys():
    occ = np.zeros((5, 5, 5), bool)
    occ[1:4, 1:3, 1:4] = True
    tp = voxels_to_tets(VoxelGrid.unit(occ))
    r = quality_report(tp.mesh, reference=(tp.mesh.points, tp.surface_faces))
    d = json.loads(r.to_json())
    for k in ("vertex_count", "tet_count", "inverted_tets", "tet_aspect_ratio", "tri_aspect_ratio",
              "dihedral_deg", "self_intersections", "watertight", "manifold"):
        assert k in d
    for k in ("mean", "median", "min", "max"):
        assert k in d["tet_aspect_ratio"] and k in d["tri_aspect_ratio"]
    assert d["watertight"] and d["manifold"] and d["inverted_tets"] == 0
    assert d["dihedral_deg"]["min"] == pytest.approx(45.0) and d["dihedral_deg"]["max"] == pytest.approx(90.0)


def test_chamfer_ignores_faces_buried_inside_overlapping_parts():
    import trimesh

    from nvmg_warp.quality import buried_faces, sample_surface

    a = trimesh.creation.box(extents=[1, 1, 1])
    b = a.copy()
    b.apply_translation([0.5, 0, 0])
    parts = trimesh.util.concatenate([a, b])  # two overlapping boxes, not unioned
    pts, fi = sample_surface(parts.vertices, parts.faces, 4000, seed=1, return_faces=True)
    keep = ~buried_faces(parts.vertices, parts.faces)[fi]
    # buried: a's +x face (x = 0.5) and b's -x face (x = 0)
    interior = np.isclose(pts[:, 0], 0.5) | np.isclose(pts[:, 0], 0.0)
    np.testing.assert_array_equal(keep, ~interior)
    union = trimesh.creation.box(extents=[1.5, 1, 1])
    union.apply_translation([0.25, 0, 0])
    ua = (union.vertices, union.faces)
    pb = (parts.vertices, parts.faces)
    assert chamfer_distance(ua, pb, samples=4000) < 1e-6
    assert chamfer_distance(ua, pb, samples=4000, outer_only=False) > 1e-3
    # on a closed single-part mesh every sample is on the outer surface
    s = trimesh.creation.icosphere(subdivisions=3)
    assert not buried_faces(s.vertices, s.faces).any()

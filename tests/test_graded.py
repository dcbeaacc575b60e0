"""Graded template (nvmg_warp.graded): conforming newest-vertex bisection, manifold boundary, tet budget."""

import numpy as np
import pytest

from nvmg_warp import quality as q
from nvmg_warp.graded import bisection_quality, boundary_voxels, graded_template, mesh_graded, refine_kuhn
from nvmg_warp.mesh import TET_EDGES, TET_FACES, signed_volumes
from nvmg_warp.options import MeshOptions
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid


def _face_counts(tets):
    f = np.sort(np.asarray(tets)[:, TET_FACES].reshape(-1, 3), axis=1)
    u, c = np.unique(f, axis=0, return_counts=True)
    return u, c


def _no_hanging_vertex(coords, tets) -> bool:
    """No vertex lies at the midpoint of a tet edge (the only place bisection puts one): no hanging node."""
    e = np.asarray(tets)[:, TET_EDGES].reshape(-1, 2)
    s = coords[e[:, 0]] + coords[e[:, 1]]
    even = (s % 2 == 0).all(axis=1)
    mid = s[even] // 2
    verts = {tuple(x) for x in coords.tolist()}
    return not any(tuple(m) in verts for m in mid.tolist())


def _ball(n=20, r=0.42):
    x = (np.arange(n) + 0.5) / n - 0.5
    X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
    return VoxelGrid(X**2 + Y**2 + Z**2 < r * r, np.zeros(3), 1.0 / n)


def test_uniform_bisection_is_conforming_and_has_the_kuhn_shapes():
    coords, tets, gen, _ = refine_kuhn((2, 2, 2), 4, lambda c, g: g < 6)
    assert len(tets) == 8 * 6 * 4 ** 3 and (gen == 6).all()  # 2 cube levels: 8^2 sub-cubes of 6 tets
    u, c = _face_counts(tets)
    assert c.max() == 2
    # faces held once are exactly the box's: 6 sides x 8 x 8 squares x 2 triangles
    b = coords[u[c == 1]]
    assert (c == 1).sum() == 6 * 64 * 2
    assert ((b == 0).all(axis=1) | (b == 8).all(axis=1)).any(axis=1).all()
    assert _no_hanging_vertex(coords, tets)
    # three similarity classes at every depth: bounded quality (a Kuhn tet: AR 1.71, 45 deg)
    for ar, dih in bisection_quality().values():
        assert ar < 1.81 and dih > 44.99


def test_local_refinement_closure_is_conforming():
    # refine toward one corner only: the closure must cut neighbours, and no face may hang
    st = {}
    coords, tets, gen, _ = refine_kuhn((3, 3, 3), 8, lambda c, g: (g < 9) & (c.min(axis=1) < 2).all(axis=1), stats=st)
    assert st["closure_bisections"] > 0 and gen.min() < gen.max()
    u, c = _face_counts(tets)
    assert c.max() == 2
    b = coords[u[c == 1]]
    assert ((b == 0).all(axis=1) | (b == 24).all(axis=1)).any(axis=1).all()  # only box faces are held once
    assert _no_hanging_vertex(coords, tets)
    p = coords.astype(float)
    vol = np.abs(signed_volumes(p, tets))
    assert abs(vol.sum() - 24.0 ** 3) < 1e-9  # the cubes are tiled exactly


def test_hanging_vertex_check_can_fail():
    # bisect one tet without its neighbours: the helper must see the hanging midpoint
    coords, tets, gen, _ = refine_kuhn((1, 1, 1), 2, lambda c, g: np.zeros(len(g), bool))
    from nvmg_warp.graded import _bisect, _Lattice

    lat = _Lattice((2, 2, 2))
    keys = lat.key(coords[tets])
    which = np.zeros(len(tets), bool)
    which[0] = True
    t2, _, _ = _bisect(keys, np.full(len(tets), 3, np.int8), np.zeros(len(tets), np.int16), which, lat)
    # the cube diagonal is shared by all six tets: five now hold the cut edge whole
    used, inv = np.unique(t2.ravel(), return_inverse=True)
    assert not _no_hanging_vertex(lat.coords(used), inv.reshape(-1, 4))


def test_graded_template_is_the_voxel_solid_with_fewer_tets():
    grid = _ball(24)
    st = {}
    tpl = graded_template(grid, stats=st)
    uni = voxels_to_tets(grid)
    tpl.mesh.validate()
    p, t = tpl.mesh.points, tpl.mesh.tets
    vol = signed_volumes(p, t)
    assert (vol > 0).all()
    # the same solid: volume and boundary area of the filled voxels
    assert abs(vol.sum() - uni.mesh.volumes().sum()) < 1e-12
    def area(pts, f):
        return 0.5 * np.linalg.norm(np.cross(pts[f[:, 1]] - pts[f[:, 0]], pts[f[:, 2]] - pts[f[:, 0]]), axis=1).sum()

    assert abs(area(p, tpl.surface_faces) - area(uni.mesh.points, uni.surface_faces)) < 1e-9
    # every interior face in exactly two tets, boundary faces once; boundary = a closed 2-manifold
    _, c = _face_counts(t)
    assert c.max() == 2 and (c == 1).sum() == len(tpl.surface_faces)
    topo = q.surface_topology(tpl.surface_faces)
    assert topo["manifold"] and topo["watertight"] and topo["components"] == 1
    coords = np.rint((p - tpl.grid.origin) / tpl.grid.pitch).astype(np.int64)
    assert _no_hanging_vertex(coords, t)
    # surface vertices at the fine size; far fewer tets than the uniform template; coarse tets inside
    assert len(tpl.surface_vertices) == len(uni.surface_vertices)
    assert tpl.mesh.tet_count < 0.8 * uni.mesh.tet_count
    assert tpl.tet_level.min() < 3 * st["levels"] and st["levels"] >= 2
    assert q.tet_aspect_ratio(p, t).max() < 1.81 and q.dihedral_angles(p, t).min() > 44.99


def test_levels_zero_is_the_uniform_template_and_margin_grows_the_band():
    grid = _ball(16)
    uni = voxels_to_tets(grid)
    t0 = graded_template(grid, levels=0)
    assert t0.mesh.tet_count == uni.mesh.tet_count
    counts = [graded_template(grid, levels=3, margin=m).mesh.tet_count for m in (0.0, 1.0, 2.0)]
    assert counts[0] < counts[1] <= counts[2] <= uni.mesh.tet_count


def test_boundary_voxels_both_sides():
    occ = np.zeros((5, 5, 5), bool)
    occ[2, 2, 2] = True
    b = boundary_voxels(occ)
    assert b[2, 2, 2] and b.sum() == 7  # the voxel and its 6 face neighbours


def test_nonmanifold_grid_is_cleaned():
    occ = np.zeros((6, 6, 6), bool)
    occ[1:3, 1:3, 1:3] = True
    occ[3:5, 3:5, 3:5] = True  # touches the first block at one vertex only
    tpl = graded_template(VoxelGrid(occ, np.zeros(3), 1.0), levels=2)
    assert q.surface_topology(tpl.surface_faces)["manifold"]
    assert (tpl.mesh.volumes() > 0).all()


def _sphere_surface():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    return np.asarray(m.vertices), np.asarray(m.faces)


@pytest.mark.parametrize("target", [1000, 3000])
def test_mesh_graded_meets_the_budget_flip_free(target):
    v, f = _sphere_surface()
    res, info = mesh_graded(v, f, target, quality=True)
    res.mesh.validate()
    assert abs(res.mesh.tet_count - target) <= 0.1 * target, info
    assert (res.mesh.volumes() > 0).all()
    assert info["budget_method"] == "graded"
    rep = res.report.to_dict()
    assert rep["tet_aspect_ratio"]["max"] <= 5.0 + 1e-9
    assert rep["dihedral_deg"]["min"] >= 10.0 - 1e-9
    assert q.surface_topology(res.mesh.surface_faces)["manifold"]
    assert len(q.self_intersections(res.mesh.points, res.mesh.surface_faces)) == 0
    assert rep["chamfer"] < 0.02  # relative to the box: a sphere


def test_graded_option_and_pipeline():
    from nvmg_warp.errors import ConfigError
    from nvmg_warp.pipeline import generate_sim_body

    MeshOptions(target_tets=800, budget_method="graded").validate()
    with pytest.raises(ConfigError):
        MeshOptions(target_tets=800, budget_method="graded-ish").validate()
    v, f = _sphere_surface()
    body = generate_sim_body((v, f), MeshOptions(target_tets=2000, budget_method="graded"), check=False)
    assert body.meta["budget_method"] == "graded", body.meta.get("graded_failed")
    assert abs(len(body.tets) - 2000) <= 200
    assert (signed_volumes(body.points, body.tets) > 0).all()
    # the graded body spends fewer tets inside: a finer surface than the grid method at the same budget
    grid_body = generate_sim_body((v, f), MeshOptions(target_tets=2000), check=False)
    assert len(np.unique(body.surface_faces)) > len(np.unique(grid_body.surface_faces))


def test_adaptive_surface_keeps_flat_faces_coarse_and_stays_manifold():
    # a box surface (flat faces, sharp edges) in a 24^3 grid: the faces' boundary tets may stay coarse
    from nvmg_warp.voxelize import voxelize_mesh

    occ = np.zeros((8, 8, 8), bool)
    occ[1:7, 1:7, 1:7] = True
    box = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 1.0))
    v, f = box.mesh.points * 0.01 + 0.0013, box.surface_faces  # not aligned with the fine grid
    grid = voxelize_mesh(v, f, None, pitch=0.06 / 20, padding=1)
    plain = graded_template(grid)
    st = {}
    ad = graded_template(grid, surface=(v, f), flat_tol=0.1, surface_levels=2, stats=st)
    assert ad.mesh.tet_count < plain.mesh.tet_count
    assert len(ad.surface_vertices) < len(plain.surface_vertices)
    p, t = ad.mesh.points, ad.mesh.tets
    assert (signed_volumes(p, t) > 0).all()
    _, c = _face_counts(t)
    assert c.max() == 2 and (c == 1).sum() == len(ad.surface_faces)
    assert q.surface_topology(ad.surface_faces)["manifold"]
    coords = np.rint((p - ad.grid.origin) / ad.grid.pitch).astype(np.int64)
    assert _no_hanging_vertex(coords, t)
    # and it deforms flip-free onto the box
    from nvmg_warp.graded import graded_fit_surface

    tpl, res, si, info = graded_fit_surface(grid, v, f, adaptive={"flat_tol": 0.1, "surface_levels": 2})
    assert (signed_volumes(res.points, tpl.mesh.tets) > 0).all()
    assert q.chamfer_distance((res.points, tpl.surface_faces), (v, f), samples=4000) < 0.02

"""Tet budget by coarsening (nvmg_warp.coarsen): flip-free, in budget, quality kept, features and thickness kept."""

import numpy as np
import pytest

from nvmg_warp import quality as q
from nvmg_warp.coarsen import coarsen_to_budget, spanning_tets, tet_measures
from nvmg_warp.errors import ConfigError, InvalidMeshError, InvertedTetError
from nvmg_warp.mesh import TetMesh, boundary_faces, signed_volumes
from nvmg_warp.options import MeshOptions, load_options, options_to_toml
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.topology import face_components
from nvmg_warp.voxelize import VoxelGrid


def _grid_mesh(occ, pitch=1.0) -> TetMesh:
    return voxels_to_tets(VoxelGrid(np.asarray(occ, bool), np.zeros(3), pitch)).mesh


def _box(n=6):
    occ = np.zeros((n + 2,) * 3, bool)
    occ[1:-1, 1:-1, 1:-1] = True
    return _grid_mesh(occ)


def _closed_manifold(faces) -> bool:
    e = np.sort(np.asarray(faces)[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return bool((counts == 2).all())


def test_tet_measures_match_quality_module():
    rng = np.random.default_rng(3)
    p = rng.random((40, 3))
    t = np.array([rng.choice(40, 4, replace=False) for _ in range(100)])
    vol, ar, dih = tet_measures(p[t])
    np.testing.assert_allclose(vol, signed_volumes(p, t), atol=1e-15)
    np.testing.assert_allclose(ar, q.tet_aspect_ratio(p, t), rtol=1e-10)
    np.testing.assert_allclose(dih, q.dihedral_angles(p, t).min(axis=1), atol=1e-9)


def test_box_coarsened_flip_free_in_budget_with_quality_and_corners():
    fine = _box(6)  # 1296 Kuhn tets
    st = {}
    out = coarsen_to_budget(fine, 300, stats=st)
    out.validate()
    assert 270 <= out.tet_count <= 300
    assert st["reached"] and st["collapses"] > 0
    vol = out.volumes()
    assert (vol > 0).all()
    assert q.tet_aspect_ratio(out.points, out.tets).max() <= 5.0 + 1e-9
    assert q.dihedral_angles(out.points, out.tets).min() >= 10.0 - 1e-9
    # the volume and the box are kept exactly: corners and sharp edges never move off, faces stay planar
    assert abs(vol.sum() - 216.0) < 1e-9
    np.testing.assert_allclose(out.points.min(0), 1.0)
    np.testing.assert_allclose(out.points.max(0), 7.0)
    corners = np.array([[x, y, z] for x in (1, 7) for y in (1, 7) for z in (1, 7)], float)
    assert all(np.isclose(out.points, c).all(axis=1).any() for c in corners)
    sf = out.surface_faces
    assert _closed_manifold(sf)
    assert len(q.self_intersections(out.points, sf)) == 0
    # Chamfer to the box (12 triangles) ~ 0
    bf = boundary_faces(_grid_mesh(np.ones((1, 1, 1), bool)).tets)  # faces of a unit cube's Kuhn split
    cube = _grid_mesh(np.ones((1, 1, 1), bool))
    ref = (cube.points * 6.0 + 1.0, bf)
    assert q.chamfer_distance((out.points, sf), ref, samples=4000) < 1e-6
    assert len(np.unique(sf)) < len(np.unique(fine.surface_faces))  # the surface coarsened too


def test_thin_plate_stays_two_tets_thick():
    occ = np.zeros((12, 12, 4), bool)
    occ[1:11, 1:11, 1:3] = True  # a plate two voxels thick: a layer of interior vertices
    fine = _grid_mesh(occ)
    before = len(spanning_tets(fine.tets))  # the rim's Kuhn tets span already
    st = {}
    out = coarsen_to_budget(fine, 500, stats=st)
    out.validate()
    assert 450 <= out.tet_count <= 500 and not st["thickness_relaxed"]
    assert len(spanning_tets(out.tets)) <= before
    # without the rule the same budget makes spanning tets where the plate was two thick
    loose = coarsen_to_budget(fine, 500, keep_thickness=False)
    assert len(spanning_tets(loose.tets)) > len(spanning_tets(out.tets))


def test_plate_at_a_tenth_of_its_tets_still_two_thick():
    occ = np.zeros((12, 12, 4), bool)
    occ[1:11, 1:11, 1:3] = True
    fine = _grid_mesh(occ)
    st = {}
    out = coarsen_to_budget(fine, 100, stats=st)
    out.validate()
    assert 90 <= out.tet_count <= 100 and not st["thickness_relaxed"]
    assert len(spanning_tets(out.tets)) <= len(spanning_tets(fine.tets)) // 10
    interior = np.setdiff1d(np.arange(len(out.points)), np.unique(out.surface_faces))
    assert len(interior) > 0  # the mid layer keeps vertices
    assert abs(out.volumes().sum() - 200.0) < 1e-9


def test_parts_are_kept():
    occ = np.zeros((14, 7, 7), bool)
    occ[1:6, 1:6, 1:6] = True
    occ[8:13, 1:6, 1:6] = True
    fine = _grid_mesh(occ)
    out = coarsen_to_budget(fine, fine.tet_count // 4)
    out.validate()
    assert int(face_components(out.tets).max()) + 1 == 2
    assert abs(out.volumes().sum() - 250.0) < 1e-9


def test_bad_input():
    fine = _box(3)
    with pytest.raises(ConfigError, match="not below"):
        coarsen_to_budget(fine, fine.tet_count)
    with pytest.raises(ConfigError, match="positive integer"):
        coarsen_to_budget(fine, 0)
    with pytest.raises(ConfigError, match="positive integer"):
        coarsen_to_budget(fine, 10.5)
    with pytest.raises(InvalidMeshError, match="TetMesh"):
        coarsen_to_budget((fine.points, fine.tets), 10)
    bad = TetMesh(fine.points, fine.tets[:, [0, 2, 1, 3]])
    with pytest.raises(InvertedTetError):
        coarsen_to_budget(bad, 10)


def test_budget_method_option_and_toml():
    opts = MeshOptions(target_tets=3000, budget_method="coarsen").validate(check_device=False)
    assert load_options(text=options_to_toml(opts)).budget_method == "coarsen"
    with pytest.raises(ConfigError, match="budget_method"):
        MeshOptions(budget_method="voxels").validate(check_device=False)
    with pytest.raises(ConfigError, match="budget_method"):
        load_options(text='[mesh]\nbudget_method = "fine"\n').validate(check_device=False)


def test_cli_flag_parses():
    import argparse

    from nvmg_warp.cli._options import add_mesh_args, options_from_args

    ap = argparse.ArgumentParser()
    add_mesh_args(ap)
    args = ap.parse_args(["--target-tets", "800", "--budget-method", "coarsen"])
    assert options_from_args(args).budget_method == "coarsen"


def test_sim_body_through_the_pipeline():
    from nvmg_warp.pipeline import generate_sim_body

    # an L-shaped block (a concave sharp edge) as a surface
    occ = np.zeros((6, 6, 4), bool)
    occ[1:5, 1:3, 1:3] = True
    occ[1:3, 3:5, 1:3] = True
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 0.01))
    v, f = tpl.mesh.points, tpl.surface_faces
    body = generate_sim_body((v, f), MeshOptions(target_tets=600, budget_method="coarsen"), check=False)
    assert body.meta["budget_method"] == "coarsen", body.meta.get("coarsen_failed")
    assert abs(len(body.tets) - 600) <= 60
    assert body.meta["fine_tets"] > 660
    assert (signed_volumes(body.points, body.tets) > 0).all()
    assert body.quality["tet_aspect_ratio"]["max"] <= 5.0 + 1e-9
    assert body.quality["dihedral_deg"]["min"] >= 10.0 - 1e-9
    assert body.quality["chamfer"] < 0.01  # relative to the box: the L's faces and edges are kept

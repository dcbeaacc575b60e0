"""Voxel -> Kuhn tets: conforming, deduplicated, positively oriented, manifold boundary."""

import numpy as np
import pytest

from nvmg_warp.errors import InvalidVoxelError
from nvmg_warp.mesh import TET_FACES
from nvmg_warp.quality import surface_topology
from nvmg_warp.tetra import KUHN_TETS, make_manifold, nonmanifold_vertices, voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid


def check_conforming(template):
    """Every interior face is shared by exactly two tets with opposite orientation; the faces held by
    one tet are exactly the extracted surface; the surface is closed, manifold and oriented."""
    tets = template.mesh.tets.astype(np.int64)
    faces = tets[:, TET_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    uniq, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    assert counts.max() <= 2, "a face is shared by more than two tets"
    # opposite orientation: the cyclic order of a shared face differs between its two tets
    # orientation class of a triple: the Vandermonde sign, invariant under cyclic rotation,
    # flipped by a swap
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    par = np.sign((b - a) * (c - a) * (c - b))
    for fi in np.flatnonzero(counts == 2)[:2000]:
        two = np.flatnonzero(inv == fi)
        assert par[two[0]] == -par[two[1]], "interior face with the same orientation twice"
    surf = np.sort(template.surface_faces, axis=1)
    boundary = uniq[counts == 1]
    np.testing.assert_array_equal(np.unique(surf, axis=0), boundary)
    topo = surface_topology(template.surface_faces)
    assert topo["watertight"] and topo["manifold"] and topo["consistently_oriented"]
    assert (template.mesh.volumes() > 0).all()
    template.mesh.validate()
    return topo


def test_kuhn_split_is_a_partition_of_the_cube():
    from itertools import product

    corners = np.array(list(product([0, 1], repeat=3)))[:, ::-1]  # index c = x + 2y + 4z
    vol = 0.0
    for t in KUHN_TETS:
        p = corners[t].astype(float)
        v = np.linalg.det(np.stack([p[1] - p[0], p[2] - p[0], p[3] - p[0]])) / 6
        assert v > 0
        vol += v
    assert vol == pytest.approx(1.0)


def test_single_voxel_and_block_counts():
    occ = np.zeros((3, 3, 3), bool)
    occ[1, 1, 1] = True
    tp = voxels_to_tets(VoxelGrid.unit(occ))
    assert tp.mesh.tet_count == 6 and tp.mesh.vertex_count == 8
    topo = check_conforming(tp)
    assert topo["euler_characteristic"] == 2
    assert len(tp.surface_faces) == 12 and len(tp.surface_vertices) == 8


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_random_grids_conforming_and_six_tets_per_voxel(seed):
    rng = np.random.default_rng(seed)
    occ = rng.random((7, 6, 5)) < 0.45
    occ[0] = occ[-1] = False
    tp = voxels_to_tets(VoxelGrid(occ, np.array([0.5, -1.0, 2.0]), 0.25))
    assert tp.mesh.tet_count == 6 * tp.grid.occupancy.sum()
    grown = tp.grid.occupancy
    if grown.shape != occ.shape:  # a filled border gets one layer of padding first
        occ = np.pad(occ, 1)
    assert grown[occ].all(), "cleanup only adds voxels"
    assert nonmanifold_vertices(tp.grid.occupancy).size == 0
    check_conforming(tp)
    # shared vertices are deduplicated: each point appears once
    assert len(np.unique(tp.mesh.points.round(9), axis=0)) == tp.mesh.vertex_count


def _edge_contact():
    occ = np.zeros((4, 4, 4), bool)
    occ[1, 1, 1] = occ[2, 2, 1] = True
    return occ


def _corner_contact():
    occ = np.zeros((4, 4, 4), bool)
    occ[1, 1, 1] = occ[2, 2, 2] = True
    return occ


def _empty_pinch():
    # a 2x2x2 block with two diagonally opposite empty voxels: the empty side is pinched
    occ = np.zeros((4, 4, 4), bool)
    occ[1:3, 1:3, 1:3] = True
    occ[1, 1, 1] = occ[2, 2, 2] = False
    return occ


@pytest.mark.parametrize("make", [_edge_contact, _corner_contact, _empty_pinch])
def test_pinched_contacts_are_detected_and_cleaned(make):
    occ = make()
    assert nonmanifold_vertices(occ).size > 0
    with pytest.raises(InvalidVoxelError, match="non-manifold"):
        voxels_to_tets(VoxelGrid.unit(occ), clean=False)
    tp = voxels_to_tets(VoxelGrid.unit(occ))
    topo = check_conforming(tp)
    assert topo["components"] == 1 and topo["euler_characteristic"] == 2


def test_make_manifold_is_superset_and_idempotent():
    rng = np.random.default_rng(7)
    occ = rng.random((10, 10, 10)) < 0.3
    a = make_manifold(occ)
    assert a[occ].all()
    np.testing.assert_array_equal(make_manifold(a), a)


def test_torus_euler_characteristic_zero():
    occ = np.zeros((7, 7, 3), bool)
    occ[1:6, 1:6, 1] = True
    occ[3, 3, 1] = False
    tp = voxels_to_tets(VoxelGrid.unit(occ))
    assert check_conforming(tp)["euler_characteristic"] == 0


def test_empty_grid_raises():
    with pytest.raises(InvalidVoxelError, match="empty"):
        voxels_to_tets(VoxelGrid.unit(np.zeros((4, 4, 4), bool)))


def test_placement_in_space():
    occ = np.zeros((3, 3, 3), bool)
    occ[1, 1, 1] = True
    tp = voxels_to_tets(VoxelGrid(occ, np.array([10.0, 20.0, 30.0]), 0.5))
    np.testing.assert_allclose(tp.mesh.points.min(0), [10.5, 20.5, 30.5])
    np.testing.assert_allclose(tp.mesh.points.max(0), [11.0, 21.0, 31.0])
    assert tp.cell_size == 0.5


def _ball_grid(n=14, r=5.3):
    c = (np.indices((n, n, n)) + 0.5 - n / 2)
    return (c ** 2).sum(axis=0) < r * r


def test_peel_removes_four_surface_vertex_tets_and_keeps_a_manifold_boundary():
    """Peeling a voxel ball leaves no tet with four surface vertices, a closed manifold boundary of the same
    Euler characteristic, the same surface vertices, positive tets, and conforming faces."""
    from nvmg_warp.tetra import peel_template

    grid = VoxelGrid(_ball_grid(), np.zeros(3), 1.0)
    tpl = voxels_to_tets(grid)
    on = np.zeros(len(tpl.mesh.points), bool)
    on[tpl.surface_vertices] = True
    before = int(on[tpl.mesh.tets].all(axis=1).sum())
    assert before > 0
    peeled, old_to_new = peel_template(tpl)
    topo = check_conforming(peeled)
    assert topo["euler_characteristic"] == 2
    on2 = np.zeros(len(peeled.mesh.points), bool)
    on2[peeled.surface_vertices] = True
    assert int(on2[peeled.mesh.tets].all(axis=1).sum()) == 0
    assert len(tpl.mesh.tets) - len(peeled.mesh.tets) == before
    # no remaining vertex changed side (spike apexes of three-face tets go away entirely)
    alive = old_to_new >= 0
    np.testing.assert_array_equal(on[alive], on2[old_to_new[alive]])
    np.testing.assert_array_equal(peeled.mesh.points, tpl.mesh.points[alive])
    assert len(peeled.voxel_index) == len(peeled.mesh.tets)


def test_peel_respects_allowed_and_the_flag():
    from nvmg_warp.tetra import peel_surface_tets

    grid = VoxelGrid(_ball_grid(10, 3.9), np.zeros(3), 1.0)
    tpl = voxels_to_tets(grid)
    assert peel_surface_tets(tpl.mesh.tets, allowed=np.zeros(len(tpl.mesh.tets), bool)).all()
    assert len(voxels_to_tets(grid, peel=True).mesh.tets) < len(tpl.mesh.tets)
    box = voxels_to_tets(VoxelGrid(box_grid_local(), np.zeros(3), 1.0), peel=True)
    check_conforming(box)


def box_grid_local():
    occ = np.zeros((7, 7, 7), bool)
    occ[1:6, 1:5, 1:4] = True
    return occ


def test_fast_topology_matches_numpy_unique():
    """The sort-based boundary faces / vertex compaction give exactly np.unique's results (same order)."""
    from nvmg_warp.mesh import boundary_faces
    from nvmg_warp.tetra import _boundary_faces, _compact_ids

    rng = np.random.default_rng(3)
    occ = rng.random((9, 8, 7)) > 0.4
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 1.0))
    assert np.array_equal(_boundary_faces(tpl.mesh.tets), boundary_faces(tpl.mesh.tets))
    assert np.array_equal(tpl.surface_faces, boundary_faces(tpl.mesh.tets))
    sub = tpl.mesh.tets[rng.random(len(tpl.mesh.tets)) > 0.3]  # holes: faces held by one tet inside too
    assert np.array_equal(_boundary_faces(sub), boundary_faces(sub))
    ids = rng.integers(0, 50, 200)
    used, inv = _compact_ids(ids, 50)
    ref_used, ref_inv = np.unique(ids, return_inverse=True)
    assert np.array_equal(used, ref_used) and np.array_equal(inv, ref_inv)


def test_peeled_boundary_from_shell_matches_full_mesh():
    """peel_template reads the peeled boundary off the shell: the same faces, same order, as the whole mesh's."""
    from nvmg_warp.mesh import boundary_faces
    from nvmg_warp.tetra import peel_surface_tets, peel_template

    rng = np.random.default_rng(5)
    occ = np.zeros((12, 11, 10), dtype=bool)
    occ[2:10, 2:9, 2:8] = rng.random((8, 7, 6)) > 0.2
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 1.0))
    allowed = rng.random(len(tpl.mesh.tets)) > 0.3
    peeled, old_to_new = peel_template(tpl, allowed)
    kept = peel_surface_tets(tpl.mesh.tets, allowed=allowed)
    assert 0 < (~kept).sum() and len(peeled.mesh.tets) == kept.sum()
    assert np.array_equal(peeled.surface_faces, boundary_faces(peeled.mesh.tets))
    assert np.array_equal(peeled.mesh.tets, old_to_new[tpl.mesh.tets[kept]])

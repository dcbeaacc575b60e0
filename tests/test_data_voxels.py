"""Fast parity voxelization and the voxel dataset used to train the diffusion model."""

import numpy as np
import pytest

from nvmg_warp.data.procedural import generate_shape
from nvmg_warp.data.voxels import generate_voxel_dataset, parity_voxelize, point_triangle_distance_sq


def test_parity_voxelize_matches_trimesh_contains():
    """Crossing parity along +z gives exactly trimesh's inside test at every voxel centre."""
    mesh = generate_shape("table", 3)
    occ, origin, pitch = parity_voxelize(mesh.vertices, mesh.faces, 16)
    idx = np.indices((16, 16, 16)).reshape(3, -1).T
    ref = mesh.contains(origin + (idx + 0.5) * pitch).reshape(16, 16, 16)
    np.testing.assert_array_equal(occ, ref)
    # grid convention: bbox fitted in r - 2 voxels, centred
    np.testing.assert_allclose(pitch, 1.0 / 14)
    np.testing.assert_allclose(origin + 8 * pitch, 0.5)


def test_point_triangle_distance_against_brute_force():
    """Vectorised point-triangle distance equals the minimum over a dense barycentric sampling."""
    rng = np.random.default_rng(0)
    tri = rng.normal(size=(20, 3, 3))
    pts = rng.normal(size=(20, 3)) * 2
    d = np.sqrt(point_triangle_distance_sq(pts, tri))
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    keep = (u + v) <= 1
    w = np.stack([1 - u[keep] - v[keep], u[keep], v[keep]], axis=1)
    for k in range(20):
        samples = w @ tri[k]
        brute = np.linalg.norm(samples - pts[k], axis=1).min()
        assert d[k] <= brute + 1e-12
        assert brute - d[k] < 0.02 * max(1.0, np.abs(tri[k]).max())


def test_band_voxelization_agrees_with_foundation_voxelizer():
    """With band=0.5 the fast path reproduces nvmg_warp.voxelize.voxelize_mesh, up to float32 ties.

    Voxels may differ only where the surface is exactly half a voxel from the centre (the
    bounding-box faces and the padding layer), which float32 Warp resolves either way.
    """
    pytest.importorskip("warp")
    import trimesh

    from nvmg_warp.voxelize import voxelize_mesh

    for cat in ("chair", "lamp", "airplane"):
        mesh = generate_shape(cat, 1)
        occ, origin, pitch = parity_voxelize(mesh.vertices, mesh.faces, 32, band=0.5)
        grid = voxelize_mesh(mesh.vertices, mesh.faces, 32, device="cpu")
        np.testing.assert_allclose(grid.origin, origin, atol=1e-12)
        diff = np.argwhere(grid.occupancy != occ)
        if len(diff):
            _, dist, _ = trimesh.proximity.closest_point(mesh, origin + (diff + 0.5) * pitch)
            np.testing.assert_allclose(dist / pitch, 0.5, atol=1e-4)


def test_generate_voxel_dataset_shapes_and_determinism():
    """(n * categories, r, r, r) bool, non-empty grids, same seeds -> same grids."""
    a = generate_voxel_dataset(["chair", "bench"], 2, seed=5, resolution=16)
    b = generate_voxel_dataset("chair,bench", 2, seed=5, resolution=16)
    assert a.shape == (4, 16, 16, 16) and a.dtype == bool
    np.testing.assert_array_equal(a, b)
    assert a.reshape(4, -1).any(axis=1).all()
    single = generate_voxel_dataset("bench", 1, seed=6, resolution=16)
    np.testing.assert_array_equal(single[0], a[3])

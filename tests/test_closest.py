"""SurfaceClosestPoint (Warp BVH) vs brute force and trimesh.proximity."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import warp as wp

from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.errors import InvalidMeshError

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def _brute_force(points, v, f):
    """Closest point on every triangle (trimesh's vectorised per-triangle routine), then the min."""
    tris = v[f]
    best = np.zeros_like(points)
    for i, p in enumerate(points):
        c = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(tris), 0))
        best[i] = c[np.argmin(np.linalg.norm(c - p, axis=1))]
    return best


@pytest.mark.parametrize("device", DEVICES)
def test_matches_trimesh_on_icosphere_far_offset(device):
    """Exact closest points on a sphere placed far from the origin (float32 BVH in a centred frame)."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    v = np.asarray(s.vertices) + np.array([1000.0, -500.0, 20.0])
    cp = SurfaceClosestPoint(v, s.faces, device=device)
    rng = np.random.default_rng(0)
    q = v.mean(0) + rng.normal(0, 0.4, (200, 3))
    got = cp(q)
    want, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, s.faces, process=False), q)
    np.testing.assert_allclose(np.linalg.norm(got - q, axis=1), dist, atol=1e-5)
    np.testing.assert_allclose(got, want, atol=1e-4)


@pytest.mark.parametrize("device", DEVICES)
def test_open_multipart_surface_vs_brute_force(device):
    """An open, self-intersecting, two-part surface: unsigned query still exact."""
    rng = np.random.default_rng(1)
    box = trimesh.creation.box()
    v1, f1 = np.asarray(box.vertices), np.asarray(box.faces)[:-2]  # open box
    v2 = v1 * 0.7 + 0.3  # overlapping second part
    v = np.vstack([v1, v2])
    f = np.vstack([f1, np.asarray(box.faces) + len(v1)])
    q = rng.uniform(-1.5, 1.5, (60, 3))
    got = SurfaceClosestPoint(v, f, device=device)(q)
    want = _brute_force(q, v, f)
    np.testing.assert_allclose(np.linalg.norm(got - q, axis=1), np.linalg.norm(want - q, axis=1), atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_outer_only_drops_buried_faces_and_stays_exact(device):
    """Two overlapping closed boxes: ``outer_only`` drops the faces inside the other box, and the
    query is exact on the remaining (outer) faces; a repeated query (warm start) gives the same points."""
    box = trimesh.creation.box()
    v1, f1 = np.asarray(box.vertices), np.asarray(box.faces)
    v = np.vstack([v1, v1 + 0.5])
    f = np.vstack([f1, f1 + len(v1)])
    cp = SurfaceClosestPoint(v, f, device=device, outer_only=True)
    assert 0 < cp.face_count < len(f)
    kept = np.asarray(cp._indices.numpy()).reshape(-1, 3)
    c = v[kept].mean(axis=1)
    inside_other = np.where(kept[:, :1] < 8, np.all(np.abs(c - 0.5) < 0.5 - 1e-9, axis=1, keepdims=True),
                            np.all(np.abs(c) < 0.5 - 1e-9, axis=1, keepdims=True))[:, 0]
    assert not inside_other.any()
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.0, 1.5, (50, 3))
    got = cp(q)
    want = _brute_force(q, v, kept)
    np.testing.assert_allclose(np.linalg.norm(got - q, axis=1), np.linalg.norm(want - q, axis=1), atol=1e-5)
    again = cp(q + 1e-3)
    want2 = _brute_force(q + 1e-3, v, kept)
    np.testing.assert_allclose(np.linalg.norm(again - q - 1e-3, axis=1),
                               np.linalg.norm(want2 - q - 1e-3, axis=1), atol=1e-5)


def test_rejects_bad_input_and_handles_empty_query():
    with pytest.raises(InvalidMeshError):
        SurfaceClosestPoint(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(InvalidMeshError):
        SurfaceClosestPoint(np.eye(3), np.array([[0, 1, 5]]))
    cp = SurfaceClosestPoint(np.eye(3), np.array([[0, 1, 2]]), device="cpu")
    assert cp(np.zeros((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError):
        cp(np.zeros((4, 2)))


@pytest.mark.parametrize("device", DEVICES)
def test_device_targets_match_host_query_in_a_scaled_frame(device):
    """``device_targets`` (the optimiser's on-device path) == the host call, cold and warm-started."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    v = np.asarray(s.vertices) + np.array([5.0, -2.0, 1.0])
    cp = SurfaceClosestPoint(v, s.faces, device=device)
    rng = np.random.default_rng(1)
    scale, origin = 0.02, np.array([5.1, -2.0, 0.9])
    x = rng.normal(0.0, 20.0, (300, 3))  # optimiser frame: world = scale * x + origin
    sv = np.arange(0, 300, 2)
    xw = wp.array(x.astype(np.float32), dtype=wp.vec3, device=device)
    svw = wp.array(sv.astype(np.int32), dtype=wp.int32, device=device)
    out = wp.zeros(len(sv), dtype=wp.vec3, device=device)
    cp.device_targets(xw, svw, scale, origin, out, hinted=False)
    want = cp(scale * x[sv] + origin)
    np.testing.assert_allclose(scale * out.numpy() + origin, want, atol=2e-5)
    # warm start from the answers of slightly different points: same exact answer
    x2 = x + rng.normal(0.0, 0.5, x.shape)
    xw.assign(x2.astype(np.float32))
    cp.device_targets(xw, svw, scale, origin, out, hinted=True)
    np.testing.assert_allclose(scale * out.numpy() + origin, cp(scale * x2[sv] + origin), atol=2e-5)


def test_device_noise_is_standard_normal_and_seeded():
    from nvmg_warp.kernels.projection import launch_gaussian_noise

    a = wp.zeros(20000, dtype=wp.vec3, device="cpu")
    b = wp.zeros(20000, dtype=wp.vec3, device="cpu")
    launch_gaussian_noise(7, a)
    launch_gaussian_noise(7, b)
    na, nb = a.numpy(), b.numpy()
    np.testing.assert_array_equal(na, nb)
    assert abs(na.mean()) < 0.02 and abs(na.std() - 1.0) < 0.02
    assert abs(np.corrcoef(na[:, 0], na[:, 1])[0, 1]) < 0.03  # components independent
    launch_gaussian_noise(8, b)
    assert not np.allclose(na, b.numpy())

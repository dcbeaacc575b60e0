"""Robust voxelization and voxel files."""

import numpy as np
import pytest
import trimesh

from nvmg_warp.errors import InvalidMeshError, InvalidVoxelError
from nvmg_warp.surface import load_surface
from nvmg_warp.voxelize import VoxelGrid, load_voxels, save_voxels, voxelize_mesh


def test_closed_sphere_volume_matches():
    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    g = voxelize_mesh(s.vertices, s.faces, 24, band=0.0)
    vol = g.filled_count * g.pitch**3
    assert vol == pytest.approx(4 / 3 * np.pi, rel=0.06)


def test_open_and_overlapping_meshes():
    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    # punch a hole: remove faces near the top. The winding number still calls the inside inside
    keep = s.triangles_center[:, 2] < 0.9
    g_open = voxelize_mesh(s.vertices, s.faces[keep], 20, band=0.0)
    g_closed = voxelize_mesh(s.vertices, s.faces, 20, band=0.0)
    agree = (g_open.occupancy == g_closed.occupancy).mean()
    assert agree > 0.97
    # two overlapping spheres: a parity test would hollow the overlap; the winding number fills it
    a = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    b = a.copy()
    b.apply_translation([0.8, 0, 0])
    both = trimesh.util.concatenate([a, b])
    g = voxelize_mesh(both.vertices, both.faces, 24, band=0.0)
    c = g.origin + (np.array(g.resolution) // 2 + 0.5) * g.pitch
    idx = np.floor((np.array([0.4, 0.0, 0.0]) - g.origin) / g.pitch).astype(int)
    assert g.occupancy[tuple(idx)], "overlap region must be filled"
    assert c is not None


def test_thin_sheet_kept_by_band():
    plane = trimesh.creation.box(extents=[1.0, 1.0, 0.001])
    with pytest.raises(InvalidVoxelError, match="empty"):
        voxelize_mesh(plane.vertices, plane.faces, 16, band=0.0)  # no voxel centre is inside
    g1 = voxelize_mesh(plane.vertices, plane.faces, 16)
    assert g1.filled_count == 14 * 14, "one layer of voxels"
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    assert voxelize_mesh(flat.vertices, flat.faces, 16).filled_count == 14 * 14


def test_real_meshes_with_defects(data_dir):
    for name in ("teddy2_VHACD_CHs.obj", "tray_tray_textured.obj", "random_urdfs_001_001.obj"):
        v, f = load_surface(data_dir / name)
        g = voxelize_mesh(v, f, 16)
        assert g.filled_count > 0 and g.occupancy.shape == (16, 16, 16)
        # padding: the outer layer is empty along the longest axis
        ax = int(np.argmax(v.max(0) - v.min(0)))
        assert not np.take(g.occupancy, 0, axis=ax).any()


def test_bad_surface_inputs(tmp_path):
    with pytest.raises(InvalidMeshError, match="empty"):
        voxelize_mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(InvalidMeshError, match="NaN"):
        voxelize_mesh(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]])
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"\x00\x01garbage\nf 1 2 3\n")
    with pytest.raises(InvalidMeshError):
        load_surface(bad)
    with pytest.raises(InvalidMeshError, match="no such file"):
        load_surface(tmp_path / "missing.obj")


@pytest.mark.parametrize("suffix", [".npy", ".binvox"])
def test_voxel_file_roundtrip(tmp_path, suffix):
    rng = np.random.default_rng(3)
    occ = rng.random((9, 7, 5)) < 0.4
    g = VoxelGrid(occ, np.array([1.0, 2.0, 3.0]), 0.5)
    path = save_voxels(tmp_path / f"g{suffix}", g)
    back = load_voxels(path)
    np.testing.assert_array_equal(back.occupancy, occ)
    if suffix == ".binvox":
        np.testing.assert_allclose(back.origin, g.origin)
        assert back.pitch == pytest.approx(g.pitch)
    assert not list(tmp_path.glob("*.tmp*")), "no temp file left behind"


def test_bad_voxel_files(tmp_path):
    np.save(tmp_path / "flat.npy", np.zeros((4, 4)))
    with pytest.raises(InvalidVoxelError, match="3-D"):
        load_voxels(tmp_path / "flat.npy")
    np.save(tmp_path / "empty.npy", np.zeros((4, 4, 4), bool))
    with pytest.raises(InvalidVoxelError, match="empty"):
        load_voxels(tmp_path / "empty.npy")
    np.save(tmp_path / "nan.npy", np.full((4, 4, 4), np.nan))
    with pytest.raises(InvalidVoxelError, match="NaN"):
        load_voxels(tmp_path / "nan.npy")
    (tmp_path / "trunc.binvox").write_bytes(b"#binvox 1\ndim 4 4 4\ndata\n\x01")
    with pytest.raises(InvalidVoxelError):
        load_voxels(tmp_path / "trunc.binvox")
    (tmp_path / "junk.npy").write_bytes(b"not a numpy file")
    with pytest.raises(InvalidVoxelError):
        load_voxels(tmp_path / "junk.npy")

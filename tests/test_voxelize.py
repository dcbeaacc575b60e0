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


@pytest.mark.parametrize("offset", [[1e9, -5e8, 3e8], [-3e9, 0.0, 7.5e8]])
def test_far_from_origin_voxelizes_like_at_origin(offset):
    """A local float64 frame: 1e9 m away (float32 spacing there: 64 m), the same occupancy, shifted origin."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    near = voxelize_mesh(s.vertices, s.faces, 24, device="cpu")
    far = voxelize_mesh(np.asarray(s.vertices) + np.array(offset), s.faces, 24, device="cpu")
    np.testing.assert_array_equal(far.occupancy, near.occupancy)
    np.testing.assert_allclose(far.origin - np.array(offset), near.origin, atol=1e-6)
    assert far.pitch == pytest.approx(near.pitch, rel=1e-12)
    # the same with a pitch-sized grid (the tet-budget search's mode)
    near_p = voxelize_mesh(s.vertices, s.faces, pitch=0.13, device="cpu")
    far_p = voxelize_mesh(np.asarray(s.vertices) + np.array(offset), s.faces, pitch=0.13, device="cpu")
    np.testing.assert_array_equal(far_p.occupancy, near_p.occupancy)


@pytest.mark.parametrize("pitch", [0.1, 0.137, 0.31])
def test_pitch_gives_ceil_extent_plus_padding_cells(pitch):
    box = trimesh.creation.box(extents=[2.0, 1.0, 0.5])
    box.apply_translation([3.0, -1.0, 0.25])
    for padding in (0, 1, 2):
        g = voxelize_mesh(box.vertices, box.faces, pitch=pitch, padding=padding, device="cpu")
        want = tuple(int(np.ceil(e / pitch - 1e-9)) + 2 * padding for e in (2.0, 1.0, 0.5))
        assert g.resolution == want
        assert g.pitch == pitch
        # centred per axis: the grid's centre is the box's centre
        np.testing.assert_allclose(g.origin + g.pitch * np.array(g.resolution) / 2, [3.0, -1.0, 0.25], atol=1e-12)
        # every filled voxel centre is within half a voxel of the box, and the padding layers are empty
        c = g.centers()[g.occupancy.ravel()]
        assert (np.abs(c - [3.0, -1.0, 0.25]) <= np.array([1.0, 0.5, 0.25]) + 0.5 * pitch).all()
        if padding:
            for ax in range(3):
                assert not np.take(g.occupancy, 0, axis=ax).any()
                assert not np.take(g.occupancy, -1, axis=ax).any()


def test_pitch_is_continuous_in_cell_count():
    """Cell count is monotone in the pitch and steps by far less than a cubic resolution step."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    pitches = np.linspace(0.2, 0.1, 11)
    filled = [voxelize_mesh(s.vertices, s.faces, pitch=float(p), device="cpu").filled_count for p in pitches]
    assert all(b >= a for a, b in zip(filled, filled[1:]))
    steps = np.diff(filled) / np.array(filled[:-1])
    # resolution 16 -> 17 alone changes the count by ~20 %; pitch steps of ~7 % stay well below it
    assert steps.max() < 0.35 and len(set(filled)) >= 8


def test_resolution_and_pitch_arguments_are_validated():
    s = trimesh.creation.icosphere(subdivisions=1)
    assert voxelize_mesh(s.vertices, s.faces, device="cpu").resolution == (32, 32, 32)  # default unchanged
    for kwargs, pattern in [
        (dict(resolution=8, pitch=0.1), "not both"),
        (dict(pitch=0.0), "pitch must be"),
        (dict(pitch=-1.0), "pitch must be"),
        (dict(pitch=float("nan")), "pitch must be"),
        (dict(pitch=1e-9), "at most"),
        (dict(resolution=0), "resolution must be"),
        (dict(resolution=8.5), "resolution must be"),
        (dict(resolution=100000), "at most"),
        (dict(resolution=8, padding=-1), "padding"),
    ]:
        with pytest.raises(InvalidVoxelError, match=pattern):
            voxelize_mesh(s.vertices, s.faces, device="cpu", **kwargs)


def test_template_memory_estimate_scales_and_refuses_absurd_sizes():
    from nvmg_warp.voxelize import template_memory_bytes

    small, big = template_memory_bytes(16), template_memory_bytes(64)
    assert small < big and template_memory_bytes((16, 16, 16)) == small
    assert template_memory_bytes((64, 32, 16)) < template_memory_bytes(64)
    # cubic growth once the fixed part is small against the grid
    assert template_memory_bytes(2000) / template_memory_bytes(1000) == pytest.approx(8, rel=1e-3)
    assert template_memory_bytes(100000) > 1e18  # --resolution 100000 must be refused, not allocated
    for bad in (0, -3, 2.5, "32", (4, 4), True):
        with pytest.raises(InvalidVoxelError):
            template_memory_bytes(bad)


def test_phase_shifts_the_pitch_grid_and_is_validated():
    s = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    base = voxelize_mesh(s.vertices, s.faces, pitch=0.25, device="cpu")
    shifted = voxelize_mesh(s.vertices, s.faces, pitch=0.25, phase=0.4, device="cpu")
    golden = (1 + 5**0.5) / 2
    np.testing.assert_allclose(base.origin - shifted.origin, 0.25 * 0.4 * np.array([1, 1 / golden, 1 / golden**2]))
    assert shifted.resolution == tuple(n + 1 for n in base.resolution)
    # the same shape, sampled elsewhere: similar volume, different voxels
    assert shifted.filled_count == pytest.approx(base.filled_count, rel=0.15)
    assert not np.array_equal(shifted.occupancy[:-1, :-1, :-1], base.occupancy)
    for phase in (1.0, -0.1, float("nan")):
        with pytest.raises(InvalidVoxelError, match="phase must be in"):
            voxelize_mesh(s.vertices, s.faces, pitch=0.25, phase=phase, device="cpu")
    with pytest.raises(InvalidVoxelError, match="needs pitch"):
        voxelize_mesh(s.vertices, s.faces, 16, phase=0.3, device="cpu")

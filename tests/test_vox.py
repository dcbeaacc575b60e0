"""MagicaVoxel .vox reading and writing: exact round trips, the real chunk layout, z-up, corrupt files."""

import struct

import numpy as np
import pytest

from nvmg_warp.errors import InvalidVoxelError
from nvmg_warp.vox import DEFAULT_PALETTE, encode_vox, parse_vox, read_vox, write_vox
from nvmg_warp.voxelize import VoxelGrid, load_voxels, save_voxels


def chunk(cid: bytes, content: bytes, children: bytes = b"") -> bytes:
    return cid + struct.pack("<ii", len(content), len(children)) + content + children


def vox_file(*children: bytes, version: int = 150) -> bytes:
    return b"VOX " + struct.pack("<i", version) + chunk(b"MAIN", b"", b"".join(children))


def model(size, voxels) -> bytes:
    xyzi = b"".join(struct.pack("<BBBB", *v) for v in voxels)
    return chunk(b"SIZE", struct.pack("<iii", *size)) + chunk(b"XYZI", struct.pack("<i", len(voxels)) + xyzi)


def test_roundtrip_exact_with_colours_and_palette():
    rng = np.random.default_rng(3)
    colors = np.where(rng.random((7, 11, 5)) < 0.3, rng.integers(1, 256, (7, 11, 5)), 0).astype(np.uint8)
    palette = rng.integers(0, 256, (256, 4)).astype(np.uint8)
    for frame in ("y-up", "z-up"):
        back = parse_vox(encode_vox(colors, palette=palette, frame=frame), frame=frame)
        assert len(back) == 1
        assert back[0].colors.shape == colors.shape
        assert np.array_equal(back[0].colors, colors)
        assert np.array_equal(back[0].palette, palette)


def test_written_layout_is_magicavoxel_150_z_up():
    occ = np.zeros((3, 4, 5), bool)  # y up: one voxel at the top, one at the front (+z)
    occ[1, 3, 0] = True
    occ[2, 0, 4] = True
    data = encode_vox(occ)
    assert data[:4] == b"VOX " and struct.unpack_from("<i", data, 4)[0] == 150
    assert data[8:12] == b"MAIN" and struct.unpack_from("<ii", data, 12) == (0, len(data) - 20)
    assert data[20:24] == b"SIZE" and struct.unpack_from("<iii", data, 32) == (3, 5, 4)  # z-up (x, -z, y)
    assert data[44:48] == b"XYZI"
    n = struct.unpack_from("<i", data, 56)[0]
    xyzi = {tuple(data[60 + 4 * i:64 + 4 * i]) for i in range(n)}
    # y-up (1, 3, 0) -> z-up (1, 5-1-0, 3); (2, 0, 4) -> (2, 0, 0); colour index 1
    assert xyzi == {(1, 4, 3, 1), (2, 0, 0, 1)}
    assert data[60 + 4 * n:64 + 4 * n] == b"RGBA"
    z_up = parse_vox(data, frame="z-up")[0].occupancy
    assert z_up.shape == (3, 5, 4) and z_up[1, 4, 3] and z_up[2, 0, 0] and z_up.sum() == 2


def test_reads_hand_built_file_with_scene_chunks_pack_and_version_200():
    extra = chunk(b"nTRN", b"\x00" * 28) + chunk(b"MATL", b"\x01\x00\x00\x00" + b"\x00" * 4)
    data = vox_file(chunk(b"PACK", struct.pack("<i", 2)), model((2, 2, 2), [(0, 0, 0, 5), (1, 1, 1, 7)]),
                    model((1, 1, 3), [(0, 0, 2, 9)]), extra, version=200)
    models = parse_vox(data, frame="z-up")
    assert [m.colors.shape for m in models] == [(2, 2, 2), (1, 1, 3)]
    assert models[0].colors[0, 0, 0] == 5 and models[0].colors[1, 1, 1] == 7 and models[0].colors.sum() == 12
    assert models[1].colors[0, 0, 2] == 9
    assert np.array_equal(models[0].palette, DEFAULT_PALETTE)  # no RGBA chunk: the default palette


def test_load_save_voxels_vox_branch(tmp_path):
    occ = np.zeros((6, 9, 4), bool)
    occ[1:5, 2:8, 1:3] = True
    occ[0, 0, 0] = True
    path = save_voxels(tmp_path / "shape.vox", VoxelGrid.unit(occ))
    grid = load_voxels(path)
    assert np.array_equal(grid.occupancy, occ)
    assert np.array_equal(read_vox(path)[0].occupancy, occ)
    two = tmp_path / "two.vox"
    two.write_bytes(vox_file(model((1, 1, 1), [(0, 0, 0, 1)]), model((1, 1, 1), [(0, 0, 0, 1)])))
    with pytest.raises(InvalidVoxelError, match="2 models"):
        load_voxels(two)
    empty = tmp_path / "empty.vox"
    empty.write_bytes(vox_file(model((2, 2, 2), [])))
    with pytest.raises(InvalidVoxelError, match="empty"):
        load_voxels(empty)


GOOD = vox_file(model((2, 2, 2), [(0, 0, 0, 1)]))


@pytest.mark.parametrize("data, message", [
    (b"RIFF" + GOOD[4:], "magic"),
    (GOOD[:4] + struct.pack("<i", 99) + GOOD[8:], "version 99"),
    (GOOD[:-3], "truncated|past the end"),
    (GOOD + b"junk" * 4, "after the MAIN"),
    (vox_file(), "no model"),
    (vox_file(model((2, 2, 2), [(2, 0, 0, 1)])), "outside its size"),
    (vox_file(model((2, 2, 2), [(0, 0, 0, 0)])), "colour index 0"),
    (vox_file(model((0, 2, 2), [])), "size"),
    (vox_file(model((300, 2, 2), [])), "size"),
    (vox_file(chunk(b"SIZE", struct.pack("<iii", 2, 2, 2))), "no XYZI"),
    (vox_file(chunk(b"XYZI", struct.pack("<i", 0))), "without a SIZE"),
    (vox_file(chunk(b"SIZE", struct.pack("<iii", 2, 2, 2)) + chunk(b"XYZI", struct.pack("<i", 3) + b"\0" * 4)),
     "says 3 voxels"),
    (vox_file(model((1, 1, 1), [(0, 0, 0, 1)]), chunk(b"RGBA", b"\0" * 10)), "RGBA"),
    (vox_file(chunk(b"PACK", struct.pack("<i", 3)), model((1, 1, 1), [(0, 0, 0, 1)])), "PACK says 3"),
])
def test_corrupt_files_name_the_problem(tmp_path, data, message):
    path = tmp_path / "bad.vox"
    path.write_bytes(data)
    with pytest.raises(InvalidVoxelError, match=message):
        read_vox(path)
    with pytest.raises(InvalidVoxelError, match="bad.vox"):
        load_voxels(path)


def test_write_rejects_what_vox_cannot_hold(tmp_path):
    with pytest.raises(InvalidVoxelError, match="1..256"):
        write_vox(tmp_path / "big.vox", np.ones((257, 1, 1), bool))
    with pytest.raises(InvalidVoxelError, match="0..255"):
        encode_vox(np.full((2, 2, 2), 300))
    with pytest.raises(InvalidVoxelError, match="3-D"):
        encode_vox(np.ones((2, 2), bool))
    with pytest.raises(InvalidVoxelError, match="frame"):
        encode_vox(np.ones((2, 2, 2), bool), frame="x-up")
    assert not (tmp_path / "big.vox").exists()

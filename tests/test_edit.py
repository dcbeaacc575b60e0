"""Voxel editing: regions, add/remove/take/mix on procedural chairs, meshing the result, the CLI."""

import importlib
import json

import numpy as np
import pytest

from nvmg_warp import edit
from nvmg_warp.errors import InvalidVoxelError


@pytest.fixture(scope="module")
def chairs():
    from nvmg_warp.data.voxels import generate_voxel_dataset

    return generate_voxel_dataset("chair", 3, seed=0)


def test_half_space_box_and_parts():
    occ = np.zeros((10, 10, 10), bool)
    occ[1:4, 1:4, 1:4] = True  # 27 voxels
    occ[6:9, 6:8, 6:9] = True  # 18 voxels, separate
    assert edit.region_mask(occ, "x<0.5").sum() == 500
    assert not edit.remove(occ, "y>0.5")[:, 5:].any() and edit.remove(occ, "y>0.5").sum() == 27
    box = edit.region_mask(occ, "box:0,0,0,0.4,0.4,0.4")
    assert box.sum() == 4 ** 3 and box[3, 3, 3] and not box[4, 0, 0]
    assert edit.region_mask(occ, "part:0").sum() == 27 and edit.region_mask(occ, "part:1").sum() == 18
    lab, sizes = edit.components(occ)
    assert sizes.tolist() == [27, 18] and lab.max() == 2
    for bad, msg in [("part:2", "2 6-connected parts"), ("x<1.5", r"\[0, 1\]"), ("box:0,0,1", "6 numbers"),
                     ("wings", "unknown region"), ("q<0.3", "unknown region")]:
        with pytest.raises(InvalidVoxelError, match=msg):
            edit.region_mask(occ, bad)


def test_add_resamples_donor_and_mix_endpoints():
    a = np.zeros((8, 8, 8), bool)
    a[2:6, 2:6, 2:6] = True
    b = np.zeros((4, 4, 4), bool)
    b[0, 0, 0] = True  # one coarse voxel = a 2x2x2 block at 8^3
    assert (edit.add(a, b) & ~a).sum() == 8
    c = np.zeros((8, 8, 8), bool)
    c[1:7, 3:5, 1:7] = True
    assert np.array_equal(edit.mix(a, c, 0.0), a)
    assert np.array_equal(edit.mix(a, c, 1.0), c)
    half = edit.mix(a, c, 0.5)
    assert half.sum() > 0 and not np.array_equal(half, a) and not np.array_equal(half, c)
    with pytest.raises(InvalidVoxelError, match="weight"):
        edit.mix(a, c, 1.5)


def test_take_legs_and_back_keeps_base_and_fits_donor(chairs):
    a, b, c = chairs
    lo, hi = edit.seat_slab(a)
    legs, donated = edit.take_part(a, b, "legs")
    # the seat and everything above it are the base's, untouched
    assert np.array_equal(legs[:, lo:], a[:, lo:])
    # everything below the seat came from the donor, and reaches from the base's floor to its seat
    below = legs[:, :lo]
    assert below.any() and np.array_equal(below, donated[:, :lo])
    floor = np.flatnonzero(a.any(axis=(0, 2)))[0]
    assert below[:, floor].any() and below[:, lo - 1].any()
    assert not np.array_equal(below, a[:, :lo])
    back, donated = edit.take_part(a, c, "back")
    assert np.array_equal(back[:, :hi + 1], a[:, :hi + 1])
    assert back[:, hi + 1].any() and np.array_equal(back[:, hi + 1:], donated[:, hi + 1:])
    assert len(edit.components(back)[1]) == 1


def test_edited_chair_meshes_without_inverted_tets(chairs):
    from nvmg_warp.pipeline import mesh_voxels
    from nvmg_warp.voxelize import VoxelGrid

    a, b, c = chairs
    occ = edit.keep_largest(edit.take(edit.take(a, b, "legs"), c, "back"))
    res = mesh_voxels(VoxelGrid.unit(occ), device="cpu", seed=0)
    p, t = res.mesh.points, res.mesh.tets
    vol = np.einsum("ij,ij->i", np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), p[t[:, 3]] - p[t[:, 0]])
    assert res.report.inverted_tets == 0 and (vol > 0).all()
    assert res.mesh.tet_count >= 5 * occ.sum()  # one Kuhn cell (6 tets, fewer after cleanup) per voxel


def _cli():
    """The ``voxels`` subcommand module (the lead registers it in the ``nvmg_warp.cli`` package)."""
    import argparse

    mod = importlib.import_module("nvmg_warp.cli.voxels")
    parser = argparse.ArgumentParser(prog="nvmg-warp voxels")
    mod.add_args(parser)
    return mod, parser


def test_cli_edit_writes_vox_with_colours_and_mesh(chairs, tmp_path, capsys):
    from nvmg_warp.vox import read_vox

    mod, parser = _cli()
    for i, g in enumerate(chairs):
        np.save(tmp_path / f"c{i}.npy", g)
    out = tmp_path / "mixed.vox"
    args = parser.parse_args(["edit", str(tmp_path / "c0.npy"), "--take", "legs", str(tmp_path / "c1.npy"),
                              "--remove", "z>0.9", "-o", str(out), "--mesh", str(tmp_path / "mixed.vtu"),
                              "--json", "--device", "cpu"])
    assert [op for op, _ in args.ops] == ["take", "remove"]
    assert mod.run(args) == 0
    summary = json.loads(capsys.readouterr().out)
    model = read_vox(out)[0]
    assert set(np.unique(model.colors)) == {0, 1, 2}  # base voxels 1, donated legs 2
    assert (model.colors == 2).sum() == summary["donated_voxels"] > 0
    assert summary["mesh"]["inverted_tets"] == 0 and summary["mesh"]["tet_count"] > 0
    import meshio

    assert len(meshio.read(tmp_path / "mixed.vtu").cells_dict["tetra"]) == summary["mesh"]["tet_count"]
    conv = parser.parse_args(["convert", str(out), str(tmp_path / "mixed.binvox")])
    assert mod.run(conv) == 0
    from nvmg_warp.voxelize import load_voxels

    assert np.array_equal(load_voxels(tmp_path / "mixed.binvox").occupancy, model.occupancy)


def test_cli_edit_errors(tmp_path):
    from nvmg_warp.errors import NvmgError

    mod, parser = _cli()
    np.save(tmp_path / "a.npy", np.ones((4, 4, 4), bool))
    with pytest.raises(NvmgError, match="at least one"):
        mod.run(parser.parse_args(["edit", str(tmp_path / "a.npy"), "-o", str(tmp_path / "o.npy")]))
    with pytest.raises(InvalidVoxelError, match="empty grid"):
        mod.run(parser.parse_args(["edit", str(tmp_path / "a.npy"), "--remove", "all", "-o", str(tmp_path / "o.npy")]))
    with pytest.raises(InvalidVoxelError, match="no such file"):
        mod.run(parser.parse_args(["edit", str(tmp_path / "a.npy"), "--take", "legs", "nope.vox",
                                   "-o", str(tmp_path / "o.npy")]))
    assert not (tmp_path / "o.npy").exists()


def test_registered_subcommand_info_and_bad_file_exit_codes(tmp_path, capsys):
    from nvmg_warp.cli import main
    from nvmg_warp.vox import write_vox

    occ = np.zeros((6, 6, 6), bool)
    occ[1:5, 1:3, 1:5] = True
    write_vox(tmp_path / "s.vox", occ)
    assert main(["voxels", "info", str(tmp_path / "s.vox"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["filled_voxels"] == 32 and info["parts_6_connected"] == 1 and info["shape"] == [6, 6, 6]
    (tmp_path / "bad.vox").write_bytes(b"VOX \x96\x00\x00\x00MAIN")
    assert main(["voxels", "info", str(tmp_path / "bad.vox")]) == 2
    assert "bad.vox" in capsys.readouterr().err

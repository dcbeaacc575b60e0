"""``nvmg-warp data`` through ``main([...])``: files written, bad input -> exit code 2."""

import json

import numpy as np
import pytest
import trimesh

from nvmg_warp.cli import main
from nvmg_warp.data.real import load_mesh_folder


def test_cli_shapes_writes_obj_files(tmp_path):
    """`data shapes` writes DIR/<category>_<i>.obj that read back as watertight meshes."""
    assert (
        main(
            ["data", "shapes", "--category", "lamp", "-n", "2", "--seed", "3", "-o", str(tmp_path), "--quiet"]
        )
        == 0
    )
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["lamp_0.obj", "lamp_1.obj"]
    mesh = trimesh.load(tmp_path / "lamp_1.obj", force="mesh")
    assert mesh.is_watertight


def test_cli_shapes_all_categories(tmp_path):
    """`--category all` writes one file per category and index."""
    assert main(["data", "shapes", "--category", "all", "-n", "1", "-o", str(tmp_path), "--quiet"]) == 0
    assert len(list(tmp_path.glob("*.obj"))) == 5


@pytest.mark.parametrize(
    "argv",
    [
        ["data", "shapes", "--category", "sofa", "-n", "2"],
        ["data", "shapes", "--category", "chair", "-n", "0"],
        ["data", "build", "--categories", "chair", "-n", "0"],
        ["data", "collect", "--package", "surely_not_installed_pkg"],
        ["data", "check"],
    ],
)
def test_cli_bad_input_exit_code_2(argv, tmp_path, capsys):
    """Unknown category, n < 1, an absent package, a missing folder: one stderr line, exit 2."""
    if argv[-1] == "check":
        argv = argv + [str(tmp_path / "missing")]
    else:
        argv = argv + ["-o", str(tmp_path / "o")]
    assert main(argv) == 2
    assert "error" in capsys.readouterr().err


def test_cli_build_and_voxels(tmp_path):
    """`data build` writes shards + manifest; `data voxels` writes a packed grid file."""
    out = tmp_path / "ds"
    argv = [
        "data",
        "build",
        "--categories",
        "bench",
        "-n",
        "3",
        "--resolution",
        "16",
        "--samples",
        "100",
        "--surface-points",
        "32",
        "--workers",
        "1",
        "--voxelizer",
        "parity",
        "-o",
        str(out),
        "--quiet",
    ]
    assert main(argv) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["item_count"] == 3 and not manifest["failed"]
    assert (
        main(
            [
                "data",
                "voxels",
                "--category",
                "chair",
                "-n",
                "2",
                "--resolution",
                "16",
                "-o",
                str(tmp_path / "v.npz"),
                "--quiet",
            ]
        )
        == 0
    )
    with np.load(tmp_path / "v.npz") as z:
        grids = np.unpackbits(z["voxels"], axis=1).reshape(-1, 16, 16, 16)
    assert grids.shape == (2, 16, 16, 16) and grids.any()


def test_mesh_folder_reports_unreadable_files(tmp_path, capsys):
    """load_mesh_folder lists bad files in `failed`; `data check` prints them and exits 1."""
    trimesh.creation.box().export(tmp_path / "a.stl")
    (tmp_path / "b.obj").write_text("garbage\n")
    res = load_mesh_folder(tmp_path)
    assert [p.name for p in res.paths] == ["a.stl"]
    assert [p.name for p, _ in res.failed] == ["b.obj"]
    assert main(["data", "check", str(tmp_path)]) == 1
    assert "b.obj" in capsys.readouterr().err

"""The ``mesh`` and ``quality`` subcommands, called through ``main([...])``."""

import json

import numpy as np
import pytest

from nvmg_warp.cli import main


def test_help_lists_subcommands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for cmd in ("mesh", "quality", "generate", "scene", "voxels"):
        assert cmd in out


def test_mesh_writes_vtu_and_quality(tmp_path, data_dir, capsys):
    out = tmp_path / "out"
    rc = main(["mesh", str(data_dir / "racecar_meshes_cone.obj"), "-o", str(out), "--resolution", "12",
               "--steps", "10", "--json", "--quiet"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["failures"] == []
    q = json.loads((out / "racecar_meshes_cone.quality.json").read_text())
    assert q["inverted_tets"] == 0 and q["tet_count"] > 0
    assert q["chamfer"] is not None and q["wall_time_s"] > 0
    import meshio

    m = meshio.read(out / "racecar_meshes_cone.vtu")
    assert m.cells_dict["tetra"].shape[0] == q["tet_count"]
    # the tet mesh is in the input's frame: its bbox matches the cone's within a voxel and a half
    # (the cone's tip, thinner than a voxel, is cut off at 12^3)
    import trimesh

    cone = trimesh.load(data_dir / "racecar_meshes_cone.obj", force="mesh")
    pitch = cone.extents.max() / 10
    np.testing.assert_allclose(m.points.min(0), cone.bounds[0], atol=1.5 * pitch)
    np.testing.assert_allclose(m.points.max(0), cone.bounds[1], atol=1.5 * pitch)

    # quality FILE reads it back; --json has the documented keys
    assert main(["quality", str(out / "racecar_meshes_cone.vtu"), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for k in ("vertex_count", "tet_count", "inverted_tets", "tet_aspect_ratio", "tri_aspect_ratio",
              "dihedral_deg", "self_intersections", "watertight", "manifold"):
        assert k in d
    assert d["tet_count"] == q["tet_count"] and d["watertight"] and d["manifold"]


def test_mesh_voxel_input(tmp_path, capsys):
    occ = np.zeros((10, 10, 10), bool)
    occ[2:8, 3:7, 2:6] = True
    np.save(tmp_path / "blob.npy", occ)
    rc = main(["mesh", str(tmp_path / "blob.npy"), "-o", str(tmp_path / "o"), "--steps", "5", "--quiet"])
    assert rc == 0
    q = json.loads((tmp_path / "o" / "blob.quality.json").read_text())
    assert q["tet_count"] == 6 * occ.sum() and q["inverted_tets"] == 0


def test_mesh_voxel_input_with_the_shipped_neural_predictor(tmp_path):
    """``--closest neural`` runs the shipped network (32^3 grid) and still never flips a tet."""
    occ = np.zeros((32, 32, 32), bool)
    occ[8:24, 6:26, 10:22] = True
    np.save(tmp_path / "box.npy", occ)
    rc = main(["mesh", str(tmp_path / "box.npy"), "-o", str(tmp_path / "o"), "--steps", "8", "--quiet",
               "--closest", "neural"])
    assert rc == 0
    q = json.loads((tmp_path / "o" / "box.quality.json").read_text())
    assert q["tet_count"] == 6 * occ.sum() and q["inverted_tets"] == 0


@pytest.mark.parametrize("content, match", [
    (b"", "no triangles|cannot read|empty"),
    (b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN|not finite"),
    (b"\x00\xff\x13garbage", "cannot read|no triangles|not a text"),
])
def test_bad_input_exit_2_and_no_output(tmp_path, capsys, content, match):
    bad = tmp_path / "bad.obj"
    bad.write_bytes(content)
    out = tmp_path / "out"
    rc = main(["mesh", str(bad), "-o", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and "error" in err
    import re

    assert re.search(match, err), err
    assert not out.exists() or not any(out.iterdir()), "no partial output"


def test_quality_bad_files_exit_2(tmp_path, capsys):
    (tmp_path / "junk.vtu").write_text("<VTKFile> truncated")
    assert main(["quality", str(tmp_path / "junk.vtu")]) == 2
    assert main(["quality", str(tmp_path / "missing.msh")]) == 2
    import meshio

    meshio.write_points_cells(tmp_path / "tri.vtu", np.eye(3), [("triangle", np.array([[0, 1, 2]]))])
    assert main(["quality", str(tmp_path / "tri.vtu")]) == 2
    err = capsys.readouterr().err
    assert "no tetrahedra" in err


def test_print_config_roundtrip(tmp_path, capsys):
    assert main(["mesh", "x.obj", "-o", str(tmp_path), "--print-config", "--steps", "7"]) == 0
    text = capsys.readouterr().out
    assert "[deform]" in text and "steps = 7" in text
    (tmp_path / "c.toml").write_text(text)
    assert main(["mesh", "x.obj", "-o", str(tmp_path), "--print-config", "--config", str(tmp_path / "c.toml")]) == 0
    assert "steps = 7" in capsys.readouterr().out
    (tmp_path / "bad.toml").write_text("[deform]\nno_such_key = 1\n")
    assert main(["mesh", "x.obj", "-o", str(tmp_path), "--config", str(tmp_path / "bad.toml")]) == 2


def test_atomic_write_leaves_nothing_on_failure_and_normal_mode(tmp_path):
    import os
    import stat

    from nvmg_warp._io import write_atomic, write_text_atomic

    p = write_text_atomic(tmp_path / "a.txt", "hello")
    assert p.read_text() == "hello"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask

    def boom(path):
        path.write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(tmp_path / "b.txt", boom)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["a.txt"]


def _batch_dir(tmp_path, data_dir):
    import shutil

    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(data_dir / "racecar_meshes_cone.obj", d / "cone.obj")
    shutil.copy(data_dir / "cube.obj", d / "cube.obj")
    (d / "broken.obj").write_bytes(b"\x00garbage")
    return d


def _reports(out):
    reps = {}
    for p in sorted(out.glob("*.quality.json")):
        q = json.loads(p.read_text())
        for k in ("wall_time_s", "input", "extra"):
            q.pop(k, None)
        reps[p.name] = q
    return reps


def test_batch_folder_reports_failures_and_skips_on_rerun(tmp_path, data_dir, capsys):
    d = _batch_dir(tmp_path, data_dir)
    out = tmp_path / "out"
    args = ["mesh", str(d), "-o", str(out), "--resolution", "8", "--steps", "3", "--json", "--quiet"]
    rc = main(args + ["--workers", "1"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 1, "a failed item makes the exit code 1"
    assert [f["input"].endswith("broken.obj") for f in res["failures"]] == [True]
    assert res["failures"][0]["attempts"] == 2, "failed items are retried once"
    assert sorted(r["name"] for r in res["results"]) == ["cone", "cube"]
    assert main(args + ["--workers", "1"]) == 1
    res2 = json.loads(capsys.readouterr().out)
    assert all(r.get("skipped") for r in res2["results"]) and len(res2["results"]) == 2


def test_batch_on_dask_cluster_matches_local_processes(tmp_path, data_dir, capsys):
    distributed = pytest.importorskip("dask.distributed")
    d = _batch_dir(tmp_path, data_dir)
    (d / "broken.obj").unlink()
    base = ["--resolution", "8", "--steps", "3", "--quiet"]
    assert main(["mesh", str(d), "-o", str(tmp_path / "local"), "--workers", "2"] + base) == 0
    with distributed.LocalCluster(n_workers=2, processes=False, dashboard_address=None) as cluster:
        assert main(["mesh", str(d), "-o", str(tmp_path / "dask"), "--scheduler", cluster.scheduler_address]
                    + base) == 0
    local, dask_ = _reports(tmp_path / "local"), _reports(tmp_path / "dask")
    assert sorted(local) == ["cone.quality.json", "cube.quality.json"]
    assert local == dask_


def test_for_sim_up_axis_rotates_onto_z(tmp_path, data_dir, capsys):
    import meshio
    import trimesh

    out = tmp_path / "sim"
    rc = main(["mesh", str(data_dir / "racecar_meshes_cone.obj"), "-o", str(out), "--for-sim", "--up", "y",
               "--target-tets", "400", "--steps", "10", "--quiet"])
    assert rc == 0
    for suffix in (".msh", ".xml", ".body.xml", ".vtu", "_surface.obj", ".quality.json", ".png"):
        assert (out / f"racecar_meshes_cone{suffix}").is_file(), suffix
    src = trimesh.load(data_dir / "racecar_meshes_cone.obj", force="mesh").extents
    got = np.ptp(meshio.read(out / "racecar_meshes_cone.vtu").points, axis=0)
    # the input's y extent is now along z (proportions kept; the mesh is within a voxel of the input)
    np.testing.assert_allclose(got / got.max(), src[[0, 2, 1]] / src.max(), atol=0.12)

"""The error contract, as a user meets it: every bad input is one stderr line and exit 2, nothing written.

Each case is a command line a user could type (issue 12's list, plus the README's promise: missing,
empty, corrupt or non-finite input). The values are validated before any work starts, so these run in
well under a second each. The second half checks the behaviours that used to be silently wrong.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from nvmg_warp.cli import main

DATA = Path(__file__).parent / "data"
CUBE = str(DATA / "cube.obj")


def _no_gpu() -> bool:
    import warp as wp

    from nvmg_warp._warp import init_warp

    init_warp()
    return wp.get_cuda_device_count() == 0


def _toml(tmp: Path, text: str) -> str:
    p = tmp / "cfg.toml"
    p.write_text(text)
    return str(p)


def _file(tmp: Path, name: str, content: bytes) -> str:
    p = tmp / name
    p.write_bytes(content)
    return str(p)


def _npy(tmp: Path, arr) -> str:
    p = tmp / "grid.npy"
    np.save(p, arr)
    return str(p)


def _corrupt_weights(tmp: Path) -> str:
    from nvmg_warp.generate import default_weights_path

    data = bytearray(default_weights_path().read_bytes())
    rng = np.random.default_rng(0)
    for i in rng.choice(np.arange(len(data) // 2, len(data)), 400, replace=False):
        data[i] ^= 0xFF  # flip 400 bytes in the tensor payload
    p = tmp / "corrupt.pt"
    p.write_bytes(bytes(data))
    return str(p)


def _big_box(tmp: Path) -> str:
    import trimesh

    p = tmp / "box_mm.stl"
    trimesh.creation.box(extents=(90_000.0, 40_000.0, 15_000.0)).export(p)  # a 90 m "part" (mm read as m)
    return str(p)


def _existing_file(tmp: Path) -> str:
    p = tmp / "taken"
    p.write_text("x")
    return str(p)


#: (id, argv builder (tmp, out) -> list, stderr pattern). ``out`` must stay empty or absent.
CASES = [
    ("for-sim scale 0", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--scale", "0"], r"scale"),
    ("for-sim scale -1", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--scale", "-1"], r"scale"),
    ("for-sim scale nan", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--scale", "nan"], r"scale"),
    ("scale inf", lambda t, o: ["mesh", CUBE, "-o", o, "--scale", "inf"], r"scale"),
    ("size 0", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--size", "0"], r"size"),
    ("target-tets -5", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--target-tets", "-5"], r"target-tets"),
    ("target-tets 0", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--target-tets", "0"], r"target-tets"),
    ("target-tets 10", lambda t, o: ["mesh", CUBE, "-o", o, "--target-tets", "10"], r"target_tets"),
    ("resolution and target", lambda t, o: ["mesh", CUBE, "-o", o, "--resolution", "16", "--target-tets", "900"],
     r"not both"),
    ("seed -1", lambda t, o: ["mesh", CUBE, "-o", o, "--seed", "-1"], r"seed"),
    ("seed 2^32", lambda t, o: ["mesh", CUBE, "-o", o, "--seed", str(2**32)], r"seed"),
    ("device bogus", lambda t, o: ["mesh", CUBE, "-o", o, "--device", "bogus"], r"bogus"),
    ("device cuda:7", lambda t, o: ["mesh", CUBE, "-o", o, "--device", "cuda:7"], r"cuda"),
    ("resolution 0", lambda t, o: ["mesh", CUBE, "-o", o, "--resolution", "0"], r"resolution"),
    ("resolution 3", lambda t, o: ["mesh", CUBE, "-o", o, "--resolution", "3"], r"resolution"),
    ("resolution 100000", lambda t, o: ["mesh", CUBE, "-o", o, "--resolution", "100000"], r"GiB"),
    ("steps -1", lambda t, o: ["mesh", CUBE, "-o", o, "--steps", "-1"], r"steps"),
    ("unknown format", lambda t, o: ["mesh", CUBE, "-o", o, "--format", "xyz"], r"xyz"),
    ("unknown format for-sim", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--format", "xyz"], r"xyz"),
    ("toml [deformm]", lambda t, o: ["mesh", CUBE, "-o", o, "--config", _toml(t, "[deformm]\nsteps = 3\n")],
     r"deformm"),
    ("toml unknown key", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim",
                                       "--config", _toml(t, "[material]\nyoungs = 1e5\n")], r"youngs"),
    ("toml wrong type", lambda t, o: ["mesh", CUBE, "-o", o, "--config", _toml(t, "[mesh]\nresolution = 'a'\n")],
     r"resolution"),
    ("toml syntax", lambda t, o: ["mesh", CUBE, "-o", o, "--config", _toml(t, "[mesh\n")], r"TOML"),
    ("toml missing", lambda t, o: ["mesh", CUBE, "-o", o, "--config", str(t / "none.toml")], r"none.toml"),
    ("toml placement both", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--config",
                                          _toml(t, "[placement]\neuler = [0, 0, 90]\nquat = [1, 0, 0, 0]\n")],
     r"euler or quat"),
    ("material flag without --for-sim", lambda t, o: ["mesh", CUBE, "-o", o, "--young", "1e5"], r"--for-sim"),
    ("placement flag without --for-sim", lambda t, o: ["mesh", CUBE, "-o", o, "--pos", "0", "0", "1"],
     r"--for-sim"),
    ("poisson 0.5", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--poisson", "0.5"], r"poisson"),
    ("young -1", lambda t, o: ["mesh", CUBE, "-o", o, "--for-sim", "--young", "-1"], r"young"),
    ("output is a file", lambda t, o: ["mesh", CUBE, "-o", _existing_file(t), "--for-sim"], r"not a folder"),
    ("output under a file", lambda t, o: ["mesh", CUBE, "-o", str(Path(_existing_file(t)) / "sub")],
     r"taken|folder|directory"),
    ("missing input", lambda t, o: ["mesh", str(t / "none.obj"), "-o", o], r"no such file"),
    ("empty folder", lambda t, o: ["mesh", str((t / "empty").mkdir() or t / "empty"), "-o", o], r"no surface"),
    ("unsupported suffix", lambda t, o: ["mesh", _file(t, "a.xyz", b"1 2 3"), "-o", o], r"xyz"),
    ("obj empty", lambda t, o: ["mesh", _file(t, "e.obj", b""), "-o", o], r"empty|no triangles|cannot read"),
    ("obj nan", lambda t, o: ["mesh", _file(t, "n.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n"), "-o", o],
     r"NaN|finite"),
    ("obj face index 0", lambda t, o: ["mesh", _file(t, "z.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"
                                                     b"f 0 1 2\nf 1 2 3\n"), "-o", o], r"index|0"),
    ("obj index out of range", lambda t, o: ["mesh", _file(t, "r.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n"),
                                             "-o", o], r"range|index"),
    ("obj binary garbage", lambda t, o: ["mesh", _file(t, "g.obj", b"\x00\xff\x13garbage"), "-o", o],
     r"cannot read|no triangles|not a text"),
    ("stl truncated", lambda t, o: ["mesh", _file(t, "t.stl", b"solid x\nfacet normal 0 0 1\n"), "-o", o],
     r"t.stl"),
    ("npy float grid", lambda t, o: ["mesh", _npy(t, np.full((4, 4, 4), 0.5)), "-o", o], r"grid|0/1|bool"),
    ("npy empty grid", lambda t, o: ["mesh", _npy(t, np.zeros((6, 6, 6), bool)), "-o", o], r"empty|no filled"),
    ("npy 2-d", lambda t, o: ["mesh", _npy(t, np.ones((4, 4), bool)), "-o", o], r"3-D|shape"),
    ("npy corrupt", lambda t, o: ["mesh", _file(t, "c.npy", b"\x93NUMPY garbage"), "-o", o], r"c.npy"),
    ("huge body without scale", lambda t, o: ["mesh", _big_box(t), "-o", o, "--for-sim", "--resolution", "6",
                                              "--steps", "0"], r"--scale"),
    ("quality missing file", lambda t, o: ["quality", str(t / "none.vtu")], r"none.vtu"),
    ("generate batch-size 0", lambda t, o: ["generate", "--category", "chair", "-n", "1", "-o", o,
                                            "--batch-size", "0"], r"batch-size"),
    ("generate n 0", lambda t, o: ["generate", "--category", "chair", "-n", "0", "-o", o], r"-n"),
    ("generate seed -1", lambda t, o: ["generate", "--category", "chair", "-n", "1", "-o", o, "--seed", "-1"],
     r"seed"),
    ("generate device bogus", lambda t, o: ["generate", "--category", "chair", "-n", "1", "-o", o,
                                            "--device", "bogus"], r"bogus"),
    ("generate unknown category", lambda t, o: ["generate", "--category", "sofa", "-n", "1", "-o", o], r"sofa"),
    ("generate output is a file", lambda t, o: ["generate", "--category", "chair", "-n", "1",
                                                "-o", _existing_file(t)], r"not a folder"),
    ("generate sim flag without --for-sim", lambda t, o: ["generate", "--category", "chair", "-n", "1", "-o", o,
                                                          "--young", "1e5"], r"--for-sim"),
    ("generate corrupt weights", lambda t, o: ["generate", "--category", "chair", "-n", "1", "-o", o,
                                               "--weights", _corrupt_weights(t)], r"corrupt.pt"),
    ("unknown subcommand flag", lambda t, o: ["mesh", CUBE, "-o", o, "--no-such-flag"], r"no-such-flag"),
]


@pytest.mark.parametrize("argv_of, pattern", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, argv_of, pattern):
    out = tmp_path / "out"
    argv = [str(a) for a in argv_of(tmp_path, str(out))]
    if "cuda:7" in argv and not _no_gpu():
        pytest.skip("this machine has a GPU; cuda:7 may exist")
    t0 = time.perf_counter()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, (argv, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], err
    assert "Traceback" not in err
    assert re.search(pattern, lines[0]), lines[0]
    assert not out.exists() or not any(out.iterdir()), sorted(p.name for p in out.iterdir())
    assert not list(tmp_path.rglob("*.tmp*")) and not list(tmp_path.rglob(".*.partial.*"))
    assert time.perf_counter() - t0 < 60, "bad input must be refused before the work starts"


def test_cuda_without_a_gpu_is_refused(tmp_path, capsys):
    if not _no_gpu():
        pytest.skip("this machine has a GPU")  # CI has none: the refusal is what runs there
    assert main(["mesh", CUBE, "-o", str(tmp_path / "o"), "--device", "cuda:0"]) == 2
    err = capsys.readouterr().err
    assert "cuda:0" in err and "cpu" in err, err


def test_subprocess_errors_are_one_line_on_stderr_and_nothing_on_stdout(tmp_path):
    """As a shell user sees it: no Warp banner or driver notice, no traceback, exit 2."""
    r = subprocess.run([sys.executable, "-m", "nvmg_warp.cli", "mesh", str(tmp_path / "none.obj"), "-o",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r
    assert r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and "no such file" in r.stderr, r.stderr


# ------------------------------------------------------------------------------- formerly silent behaviours


def _mesh(argv, capsys):
    rc = main(argv + ["--json", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    return json.loads(out)["results"]


def test_target_tets_without_for_sim_is_honoured(tmp_path, capsys):
    res = _mesh(["mesh", CUBE, "-o", str(tmp_path), "--target-tets", "1500", "--steps", "3"], capsys)
    assert abs(res[0]["tet_count"] - 1500) <= 150, res[0]


def test_format_with_for_sim_adds_the_file(tmp_path, capsys):
    import meshio

    res = _mesh(["mesh", CUBE, "-o", str(tmp_path), "--for-sim", "--scale", "0.1", "--target-tets", "400",
                 "--steps", "3", "--format", "gmsh22", "--format", "abaqus"], capsys)
    files = res[0]["files"]
    for key, suffix in (("gmsh22", ".v22.msh"), ("abaqus", ".inp"), ("msh", ".msh")):
        assert files[key].endswith("cube" + suffix)
        assert len(meshio.read(files[key]).cells_dict["tetra"]) == res[0]["tet_count"]


def test_scale_and_up_work_without_for_sim(tmp_path, capsys):
    import meshio

    res = _mesh(["mesh", str(DATA / "racecar_meshes_cone.obj"), "-o", str(tmp_path), "--resolution", "10",
                 "--steps", "3", "--scale", "0.5", "--up", "y"], capsys)
    import trimesh

    ext = trimesh.load(DATA / "racecar_meshes_cone.obj", force="mesh").extents
    got = np.ptp(meshio.read(res[0]["files"]["vtu"]).points, axis=0)
    np.testing.assert_allclose(got, 0.5 * ext[[0, 2, 1]], rtol=0.15)


def test_rerun_skips_only_when_inputs_and_options_match(tmp_path, capsys):
    import shutil

    d = tmp_path / "in"
    d.mkdir()
    shutil.copy(DATA / "cube.obj", d / "cube.obj")
    out = tmp_path / "out"
    base = ["mesh", str(d), "-o", str(out), "--resolution", "6", "--workers", "1"]
    assert not _mesh(base + ["--steps", "2"], capsys)[0].get("skipped")
    assert _mesh(base + ["--steps", "2"], capsys)[0].get("skipped"), "same input and options: skipped"
    assert not _mesh(base + ["--steps", "3"], capsys)[0].get("skipped"), "changed options: redone"
    assert not _mesh(base + ["--steps", "3", "--force"], capsys)[0].get("skipped"), "--force: redone"
    (d / "cube.obj").write_text((d / "cube.obj").read_text() + "\n# edited\n")
    assert not _mesh(base + ["--steps", "3"], capsys)[0].get("skipped"), "changed input: redone"


def test_quality_reference_and_eval_quality_on_a_for_sim_set(tmp_path, capsys):
    """The for-sim set is scaled, rotated and placed; quality --reference maps the input into its frame."""
    src = DATA / "racecar_meshes_cone.obj"
    res = _mesh(["mesh", str(src), "-o", str(tmp_path), "--for-sim", "--target-tets", "1200", "--steps", "20",
                 "--scale", "0.3", "--up", "y", "--pos", "1", "2", "0.5"], capsys)
    chamfer = res[0]["chamfer"]
    assert main(["quality", res[0]["files"]["msh"], "--reference", str(src), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["chamfer"] == pytest.approx(chamfer, rel=0.5, abs=2e-3), (rep["chamfer"], chamfer)
    assert rep["chamfer"] < 0.02
    assert main(["eval", "quality", str(tmp_path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["T"] == res[0]["tet_count"] and rows[0]["inverted"] == 0 and rows[0]["chamfer"] is not None


def test_shape_far_from_the_origin_meshes_like_at_the_origin():
    import trimesh

    from nvmg_warp.pipeline import mesh_surface

    s = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    # the plain deformation: the same mesh up to float64 round-off of the 1e9 offset
    near = mesh_surface(s.vertices, s.faces, resolution=12, device="cpu", quality=False, fit=False)
    far = mesh_surface(s.vertices + 1e9, s.faces, resolution=12, device="cpu", quality=False, fit=False)
    assert far.mesh.tet_count == near.mesh.tet_count
    np.testing.assert_allclose(far.mesh.volumes().sum(), near.mesh.volumes().sum(), rtol=1e-6)
    np.testing.assert_allclose(far.mesh.points - 1e9, near.mesh.points, atol=1e-5)
    # the close fit takes discrete decisions (pins, held-back snaps) and its QEF stage weighs input samples
    # whose float64 coordinates at 1e9 carry ~1e-7 of round-off: the same mesh within 5e-3 cell (3.5e-3 seen)
    near = mesh_surface(s.vertices, s.faces, resolution=12, device="cpu", quality=False)
    far = mesh_surface(s.vertices + 1e9, s.faces, resolution=12, device="cpu", quality=False)
    assert far.mesh.tet_count == near.mesh.tet_count
    np.testing.assert_allclose(far.mesh.volumes().sum(), near.mesh.volumes().sum(), rtol=1e-4)
    np.testing.assert_allclose(far.mesh.points - 1e9, near.mesh.points, atol=5e-3 * near.template.cell_size)


def test_sigterm_leaves_no_temporary_files_and_no_half_set(tmp_path):
    """SIGTERM mid-run cleans up like Ctrl-C: no ``.NAME.*.tmp.*`` files, no staging folder, no half set."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "nvmg_warp.cli", "mesh", str(DATA / "teddy2_VHACD_CHs.obj"), "-o", str(out),
           "--for-sim", "--target-tets", "3000", "--quiet"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.time() + 120
    while time.time() < deadline and not (out.exists() and any(out.iterdir())):
        if p.poll() is not None:
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode in (143, 0), err  # 0: it finished before the signal came
    left = sorted(x.name for x in out.iterdir()) if out.exists() else []
    assert not [n for n in left if ".tmp" in n or ".partial." in n], left
    if p.returncode == 143:
        assert not any(n.endswith(".quality.json") for n in left) or len(left) == 7, left
        assert len(err.decode().strip().splitlines()) <= 1, err


@pytest.mark.parametrize("fast_exit", ["1", "0"])
def test_console_exit_keeps_stdout_and_files_whole(tmp_path, fast_exit):
    """``console_main`` ends the process with ``os._exit`` (no interpreter teardown): the JSON summary
    on a pipe is whole, the files are committed and the exit code is main's, as with a normal exit."""
    import json
    import os

    out = tmp_path / "o"
    env = dict(os.environ, NVMG_FAST_EXIT=fast_exit)
    r = subprocess.run([sys.executable, "-m", "nvmg_warp.cli", "mesh", CUBE, "-o", str(out), "--resolution", "8",
                        "--json"], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    written = sorted(p.name for p in out.iterdir())
    assert written and not any(n.startswith(".") for n in written), written  # nothing staged is left
    (res,) = summary["results"]
    assert json.loads((out / "cube.quality.json").read_text())["tet_count"] == res["tet_count"] > 0, summary
    bad = subprocess.run([sys.executable, "-m", "nvmg_warp.cli", "mesh", CUBE, "-o", str(out), "--resolution",
                          "1"], capture_output=True, text=True, timeout=300, env=env)
    assert bad.returncode == 2 and bad.stdout == "" and "resolution" in bad.stderr, bad

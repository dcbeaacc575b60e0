"""Integrity and input validation below the pipeline (issue 12): checkpoints' digests, SIGTERM cleanup,
bad surface files, the local frame of closest-point queries, Warp's silence on stdout, device names."""

from __future__ import annotations

import re
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from nvmg_warp.errors import CheckpointError, ConfigError, InvalidMeshError
from nvmg_warp.surface import load_surface, validate_surface

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "nvmg_warp" / "assets"
SHIPPED = ("diffusion_voxels32_fp16.pt", "closest_fp16.pt", "closest_trajectory_fp16.pt")


# ------------------------------------------------------------------------------------ checkpoints


def _loader(name: str):
    if name.startswith("diffusion"):
        from nvmg_warp.networks.checkpoint import load_denoiser

        return load_denoiser
    from nvmg_warp.networks.closest_net import load_closest_net

    return load_closest_net


def _copy_shipped(name: str, dst: Path) -> Path:
    from nvmg_warp.networks.checkpoint import checksum_path

    out = dst / name
    shutil.copyfile(ASSETS / name, out)
    shutil.copyfile(checksum_path(ASSETS / name), checksum_path(out))
    return out


def test_every_shipped_checkpoint_carries_both_digests_and_they_match():
    torch = pytest.importorskip("torch")
    from nvmg_warp.networks.checkpoint import payload_digest, verify_checksum, verify_payload_digest

    found = sorted(p.name for p in ASSETS.glob("*.pt"))
    assert set(SHIPPED) <= set(found)
    for name in found:
        path = ASSETS / name
        assert verify_checksum(path, path.read_bytes()), f"{name}: no sidecar"
        ckpt = torch.load(path, weights_only=True)
        assert verify_payload_digest(ckpt, where=name), f"{name}: no embedded digest"
        assert ckpt["sha256"] == payload_digest(ckpt)


@pytest.mark.parametrize("name", SHIPPED)
def test_copy_of_shipped_checkpoint_with_400_bytes_flipped_is_refused(name, tmp_path):
    pytest.importorskip("torch")
    from nvmg_warp.networks.checkpoint import checksum_path

    bad = _copy_shipped(name, tmp_path)
    data = bytearray(bad.read_bytes())
    rng = np.random.default_rng(12)
    for i in rng.choice(len(data), 400, replace=False):
        data[i] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=re.escape(f"{bad}: SHA-256 mismatch: the file hashes to")):
        _loader(name)(bad)
    # the same copy without its sidecar: the digest inside (or the zip/pickle parser) still refuses it
    checksum_path(bad).unlink()
    with pytest.raises(CheckpointError) as info:
        _loader(name)(bad)
    assert str(bad) in str(info.value)


@pytest.mark.parametrize("name", SHIPPED)
def test_flips_inside_the_tensor_data_of_a_bare_copy_hit_the_embedded_digest(name, tmp_path):
    """No sidecar, the zip and pickle intact, 400 bytes of the largest tensor flipped: torch reads it
    fine, so only the digest inside the dict can tell."""
    pytest.importorskip("torch")
    bad = tmp_path / name
    shutil.copyfile(ASSETS / name, bad)
    data = bytearray(bad.read_bytes())
    with zipfile.ZipFile(bad) as zf:
        info = max((i for i in zf.infolist() if "/data/" in i.filename), key=lambda i: i.file_size)
    # local file header: 30 bytes + name + extra field, then the stored (uncompressed) tensor bytes
    name_len, extra_len = struct.unpack("<HH", data[info.header_offset + 26: info.header_offset + 30])
    start = info.header_offset + 30 + name_len + extra_len
    for i in np.random.default_rng(3).choice(info.file_size, 400, replace=False):
        data[start + int(i)] ^= 0x55
    bad.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=re.escape(f"{bad}: SHA-256 mismatch of the weights")):
        _loader(name)(bad)


def test_shipped_checkpoint_without_sidecar_is_an_error(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    from nvmg_warp.networks import checkpoint

    shutil.copyfile(ASSETS / SHIPPED[1], tmp_path / SHIPPED[1])
    monkeypatch.setattr(checkpoint, "ASSETS_DIR", tmp_path.resolve())  # treat tmp_path as the package's assets
    with pytest.raises(CheckpointError, match="shipped checkpoint has no checksum file"):
        _loader(SHIPPED[1])(tmp_path / SHIPPED[1])
    checkpoint.write_checksum(tmp_path / SHIPPED[1])
    _loader(SHIPPED[1])(tmp_path / SHIPPED[1])
    (tmp_path / (SHIPPED[1] + ".sha256")).write_text("not-a-digest  x\n")
    with pytest.raises(CheckpointError, match="malformed"):
        _loader(SHIPPED[1])(tmp_path / SHIPPED[1])


# ----------------------------------------------------------------------------------------- SIGTERM

WRITER = """
import sys, threading, time
from pathlib import Path
from nvmg_warp._io import atomic_path, install_signal_cleanup

install_signal_cleanup()
out = Path(sys.argv[1])

def other_thread():
    with atomic_path(out / "side.npy") as tmp:
        tmp.write_bytes(b"half")
        print(tmp, flush=True)
        time.sleep(60)

threading.Thread(target=other_thread, daemon=True).start()
time.sleep(0.2)
with atomic_path(out / "result.txt") as tmp:
    tmp.write_text("partial")
    print(tmp, flush=True)
    time.sleep(60)
    tmp.write_text("complete")
print("not reached", flush=True)
"""


def test_sigterm_removes_temporary_files_and_exits_143(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    out = tmp_path / "out"
    out.mkdir()
    (out / "result.txt").write_text("previous run")  # must survive untouched
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        tmps = [Path(proc.stdout.readline().strip()) for _ in range(2)]
        assert all(t.is_file() and re.fullmatch(r"\.(side|result)\..+\.tmp\.(npy|txt)", t.name) for t in tmps), tmps
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert stderr.strip().splitlines() == ["nvmg-warp: terminated by SIGTERM; temporary files removed"]
    assert "not reached" not in stdout
    assert sorted(p.name for p in out.iterdir()) == ["result.txt"], "no .NAME.*.tmp.* file left"
    assert (out / "result.txt").read_text() == "previous run"


SWALLOWER = """
import sys, time
from pathlib import Path
from nvmg_warp._io import atomic_path, install_signal_cleanup, track_temporary

install_signal_cleanup(grace_s=1.0)
out = Path(sys.argv[1])
staged = out / ".staged.vtu"  # made by other means than atomic_path, registered for the cleanup
staged.write_text("staged")
with track_temporary(staged), atomic_path(out / "result.txt") as tmp:
    tmp.write_text("partial")
    print(tmp, flush=True)
    for _ in range(600):
        try:
            time.sleep(0.1)
        except BaseException:  # as trimesh's optional imports do: the Terminated is swallowed
            pass
    tmp.write_text("complete")
print("finished", flush=True)
"""


def test_sigterm_swallowed_by_library_code_still_exits_143_after_the_grace_period(tmp_path):
    import time

    script = tmp_path / "swallower.py"
    script.write_text(SWALLOWER)
    out = tmp_path / "out"
    out.mkdir()
    proc = subprocess.Popen([sys.executable, str(script), str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        tmp = Path(proc.stdout.readline().strip())
        assert tmp.is_file() and (out / ".staged.vtu").is_file()
        time.sleep(0.5)  # let the child reach its swallowing loop
        t0 = time.perf_counter()
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=60)
        waited = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert 0.9 < waited < 20, waited  # the watchdog's grace period, not the script's 60 s
    assert stderr.strip().splitlines() == ["nvmg-warp: terminated by SIGTERM; temporary files removed"]
    assert "finished" not in stdout
    assert list(out.iterdir()) == [], "temporary and tracked files removed, no final file"


CONVERTER = """
import sys, time
from pathlib import Path
from nvmg_warp._io import atomic_path, install_signal_cleanup, sigterm_received

install_signal_cleanup(grace_s=60.0)
try:
    with atomic_path(Path(sys.argv[1]) / "result.txt") as tmp:
        tmp.write_text("partial")
        print(tmp, flush=True)
        time.sleep(60)
except BaseException:  # a library turning the Terminated into its own error, a CLI into exit 1
    sys.stderr.write(f"converted, sigterm_received={sigterm_received()}\\n")
    sys.exit(1)
"""


def test_sigterm_turned_into_another_exit_status_still_exits_143(tmp_path):
    script = tmp_path / "converter.py"
    script.write_text(CONVERTER)
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        tmp = Path(proc.stdout.readline().strip())
        assert tmp.is_file()
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=30)  # well before the 60 s grace period
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, stderr
    assert stderr.strip().splitlines()[-1] == "converted, sigterm_received=True"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["converter.py"]


def test_signal_cleanup_outside_the_main_thread_changes_nothing():
    import threading

    from nvmg_warp._io import install_signal_cleanup

    before = signal.getsignal(signal.SIGTERM)
    got = []
    t = threading.Thread(target=lambda: got.append(install_signal_cleanup()))
    t.start()
    t.join()
    assert got == [False] and signal.getsignal(signal.SIGTERM) is before


def test_remove_temporary_files_only_touches_writes_in_progress(tmp_path):
    from nvmg_warp._io import atomic_path, remove_temporary_files

    keep = tmp_path / ".keep.abc.tmp.txt"
    keep.write_text("not ours")
    with atomic_path(tmp_path / "a.txt") as tmp:
        tmp.write_text("x")
        assert remove_temporary_files() == [tmp] and not tmp.exists()
        tmp.write_text("rewritten")  # the writer may go on (e.g. a caught signal): the rename still works
    assert (tmp_path / "a.txt").read_text() == "rewritten" and keep.exists()
    assert remove_temporary_files() == []


# ---------------------------------------------------------------------------------- surface files

_TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n"


def _binary_stl(tris: int, *, truncate: int = 0) -> bytes:
    body = b"".join(struct.pack("<12fH", *([0.0] * 3 + [0, 0, 0, 1, 0, 0, 0, 1, 0]), 0) for _ in range(tris))
    data = b"\0" * 80 + struct.pack("<I", tris) + body
    return data[: len(data) - truncate]


BAD_SURFACES = [
    ("zero_index.obj", _TRI + "f 0 1 2\nf 1 2 3\n", r"line 5: face vertex index 0 \(OBJ indices start at 1"),
    ("out_of_range.obj", _TRI + "f 1 2 9\n", r"line 5: face vertex index 9 is out of range \(the file defines 4"),
    ("relative_before_first.obj", "v 0 0 0\nv 1 0 0\nf -1 -2 -3\nv 0 1 0\n", r"line 3: relative face vertex index -3"),
    ("nan.obj", "v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", r"line 3: vertex coordinates nan 1 0 are not finite"),
    ("inf.obj", "v 0 0 0\nv 1 0 0\nv 0 -inf 0\nf 1 2 3\n", r"line 3: vertex coordinates 0 -inf 0 are not finite"),
    ("two_coords.obj", "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"line 1: vertex has 2 coordinates, needs 3"),
    ("word_coords.obj", "v 0 zero 0\nf 1 1 1\n", r"line 1: vertex coordinates '0 zero 0' are not numbers"),
    ("two_vertex_face.obj", _TRI + "f 1 2 3\nf 1 2\n", r"line 6: face has 2 vertices, needs at least 3"),
    ("word_index.obj", _TRI + "f 1 2 x\n", r"line 5: face vertex 'x' is not an integer index"),
    ("inline_comment.obj", _TRI + "f 1 2 3 # top\n", r"line 5: comment after the data"),
    ("binary_junk.obj", b"\x00\x01garbage\nf 1 2 3\n", r"NUL bytes"),
    ("empty.obj", "", r"file is empty"),
    ("blank.obj", "\n  \n", r"file is empty"),
    ("no_faces.obj", _TRI, r"file holds no triangles"),
    ("degenerate.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", r"no face of positive area"),
    ("truncated.stl", _binary_stl(4, truncate=30), r"corrupt binary STL: the header announces 4 triangles"),
    ("zero.stl", _binary_stl(0), r"binary STL holds 0 triangles"),
    ("tiny.stl", b"xyz", r"not an STL file"),
    ("out_of_range.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", r"cannot read mesh|out of range"),
    ("out_of_range.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n"
     "0 1 0\n3 0 1 7\n", r"vertex index out of range \[0, 3\)"),
    ("nan.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
     "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 nan 0\n"
     "0 1 0\n3 0 1 2\n", r"NaN/inf coordinates"),
    ("mesh.xyz", _TRI, r"unsupported surface format '\.xyz'"),
]


@pytest.mark.parametrize(("name", "content", "pattern"), BAD_SURFACES, ids=[c[0] for c in BAD_SURFACES])
def test_bad_surface_file_names_file_and_problem(tmp_path, name, content, pattern):
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(InvalidMeshError, match=pattern) as info:
        load_surface(path)
    assert str(info.value).startswith(f"{path}: ")


def test_missing_and_directory_paths(tmp_path):
    with pytest.raises(InvalidMeshError, match="no such file"):
        load_surface(tmp_path / "missing.obj")
    (tmp_path / "dir.obj").mkdir()
    with pytest.raises(InvalidMeshError, match="dir.obj: not a regular file"):
        load_surface(tmp_path / "dir.obj")
    from nvmg_warp.mesh_io import load_tet_mesh

    (tmp_path / "dir.msh").mkdir()
    with pytest.raises(InvalidMeshError, match="dir.msh: not a regular file"):
        load_tet_mesh(tmp_path / "dir.msh")
    with pytest.raises(InvalidMeshError, match="no such file"):
        load_tet_mesh(tmp_path / "missing.msh")


@pytest.mark.parametrize(("records", "faces"), [
    ("f -4 -3 -2\n", [[0, 1, 2]]),                      # relative indices are legal OBJ
    ("f 1/1 2/2 3/3\nvt 0 0\n", [[0, 1, 2]]),           # texture references
    ("f 1//1 2//1 4//1\nvn 0 0 1\n", [[0, 1, 3]]),      # normal references
    ("f 1 2 3 4\n", [[0, 1, 2], [2, 3, 0]]),           # a quad is triangulated
    ("# f 0 0 0\nf 1 2 3\n", [[0, 1, 2]]),              # a comment line
])
def test_valid_obj_variants_still_load(tmp_path, records, faces):
    path = tmp_path / "ok.obj"
    path.write_text(_TRI + records)
    v, f = load_surface(path)
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    np.testing.assert_array_equal(v[f], corners[np.array(faces)])  # same triangles (unused vertices may go)


@pytest.mark.parametrize(("vertices", "faces", "pattern"), [
    (np.zeros((3, 2)), [[0, 1, 2]], r"expected shape \(N, 3\)"),
    (np.eye(3), [[0, 1, 2, 0]], r"expected shape \(K, 3\)"),
    (np.eye(3), np.array([[0, 1, 1.5]]), "integer dtype"),
    (np.eye(3), [[-1, 0, 1]], "out of range"),
    (np.eye(3), [[0, 1, 3]], "out of range"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, np.inf, 0]]), [[0, 1, 2]], "NaN/inf"),
    (np.zeros((0, 3)), np.zeros((0, 3), int), "empty"),
])
def test_bad_surface_arrays(vertices, faces, pattern):
    with pytest.raises(InvalidMeshError, match=pattern):
        validate_surface(vertices, faces)


def test_corrupt_tet_file_is_reported_without_stdout(tmp_path, capsys):
    meshio = pytest.importorskip("meshio")
    from nvmg_warp.mesh_io import load_tet_mesh

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    good = tmp_path / "good.vtu"
    meshio.write(good, meshio.Mesh(pts, [("tetra", np.array([[0, 1, 2, 3]]))]))
    (tmp_path / "trunc.vtu").write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InvalidMeshError, match="trunc.vtu: cannot read mesh"):
        load_tet_mesh(tmp_path / "trunc.vtu")
    (tmp_path / "empty.msh").write_bytes(b"")
    with pytest.raises(InvalidMeshError, match="empty.msh: file is empty"):
        load_tet_mesh(tmp_path / "empty.msh")
    assert capsys.readouterr().out == "", "meshio's parse errors must not reach stdout"


# --------------------------------------------------------------------------------- local frame


def test_closest_points_far_from_origin_match_those_at_origin():
    """1e9 m away (float32 spacing 64 m there) the answers equal the origin's to float64 round-off."""
    from nvmg_warp.closest import SurfaceClosestPoint

    s = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    offset = np.array([1e9, -4e8, 2.5e8])
    q = np.random.default_rng(0).normal(0.0, 0.8, (300, 3))
    near = SurfaceClosestPoint(s.vertices, s.faces, device="cpu")(q)
    far = SurfaceClosestPoint(np.asarray(s.vertices) + offset, s.faces, device="cpu")(q + offset)
    # float64 spacing at 1e9 is 1.2e-7: the input's own vertices are rounded that much
    np.testing.assert_allclose(far - offset, near, atol=1e-6, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(near, axis=1), 1.0, atol=2e-2)  # on the sphere


# ------------------------------------------------------------------------------------------- Warp

QUIET = """
import sys
import numpy as np
import nvmg_warp
from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.pipeline import mesh_surface
from nvmg_warp.voxelize import voxelize_mesh

v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
              [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
grid = voxelize_mesh(v, f, 6, device="cpu")
cp = SurfaceClosestPoint(v, f, device="cpu")(np.array([[0.5, 0.5, 2.0]]))
res = mesh_surface(v, f, resolution=6, device="cpu")
sys.stderr.write(f"filled {grid.filled_count} closest {cp.tolist()} tets {len(res.mesh.tets)}\\n")
"""


def test_python_api_prints_nothing_to_stdout(tmp_path):
    """Warp's banner and 'Module ... load' lines go to stdout at its default log level."""
    script = tmp_path / "quiet.py"
    script.write_text(textwrap.dedent(QUIET))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "", f"stdout must stay empty, got:\n{r.stdout}"
    m = re.search(r"filled (\d+) closest \[\[([-\d.e]+), ([-\d.e]+), ([-\d.e]+)\]\] tets (\d+)", r.stderr)
    assert m, r.stderr
    assert int(m.group(1)) == 64 and float(m.group(4)) == pytest.approx(1.0) and int(m.group(5)) > 0


@pytest.mark.parametrize(("name", "pattern"), [
    ("bogus", r"device 'bogus' is not a device name \(expected 'cpu', 'cuda' or 'cuda:N'\)"),
    ("cuda:", "is not a device name"),
    ("cuda:-1", "is not a device name"),
    ("gpu", "is not a device name"),
    ("", "is not a device name"),
    ("cpu:1", "the CPU device takes no index"),
    (3, "device must be a string"),
])
def test_bad_device_names(name, pattern):
    from nvmg_warp._warp import resolve_device

    with pytest.raises(ConfigError, match=pattern):
        resolve_device(name)


def test_device_resolution_against_the_machine():
    import warp as wp

    from nvmg_warp._warp import check_device_name, resolve_device

    assert resolve_device("cpu") == resolve_device(" CPU ") == "cpu"
    assert resolve_device(None) == wp.get_device().alias
    count = wp.get_cuda_device_count() if wp.is_cuda_available() else 0
    if count == 0:
        with pytest.raises(ConfigError, match=re.escape("cuda:0 requested but no CUDA device is available; "
                                                        "use --device cpu")):
            resolve_device("cuda:0")
    else:
        assert resolve_device("cuda") == resolve_device("cuda:0") == "cuda:0"
    with pytest.raises(ConfigError, match=rf"cuda:{count} requested but"):
        resolve_device(f"cuda:{count}")
    # the index check itself, for GPU counts this machine does not have
    assert check_device_name("cuda:3", 4) == "cuda:3"
    with pytest.raises(ConfigError, match=r"cuda:7 requested but only 1 CUDA device\(s\) exist \(cuda:0\)"):
        check_device_name("cuda:7", 1)

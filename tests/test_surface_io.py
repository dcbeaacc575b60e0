"""The numpy surface readers, face orientation and surface writer against trimesh's results.

``nvmg_warp.surface`` reads OBJ/STL/PLY/OFF without trimesh (start-up time of the ``mesh`` command);
each reader must return exactly what ``trimesh.load(..., force="mesh", process=False)`` returns, or
hand the file to trimesh. ``orient_consistently`` must equal ``trimesh.repair.fix_normals(multibody=True)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from nvmg_warp.surface import load_surface, orient_consistently, read_surface_arrays

DATA = Path(__file__).parent / "data"
OBJS = sorted(p.name for p in DATA.glob("*.obj"))


def _trimesh_arrays(path: Path):
    m = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _assert_same(path: Path, *, fast: bool = True):
    v, f = load_surface(path)
    tv, tf = _trimesh_arrays(path)
    assert v.dtype == np.float64 and f.dtype == np.int64
    np.testing.assert_array_equal(v, tv)
    np.testing.assert_array_equal(f, tf)
    taken = read_surface_arrays(path.suffix.lower(), path.read_bytes()) is not None
    assert taken == fast, f"{path.name}: numpy reader {'declined' if fast else 'took'} it"


@pytest.mark.parametrize("name", OBJS)
def test_obj_test_meshes_read_like_trimesh(name):
    _assert_same(DATA / name)


def _teddy() -> trimesh.Trimesh:
    v, f = _trimesh_arrays(DATA / "teddy2_VHACD_CHs.obj")
    return trimesh.Trimesh(v, f, process=False)


@pytest.mark.parametrize(("suffix", "export"), [
    (".stl", lambda m: trimesh.exchange.stl.export_stl(m)),                       # binary
    (".stl", lambda m: trimesh.exchange.stl.export_stl_ascii(m).encode()),
    (".stl", lambda m: b"solid name" + trimesh.exchange.stl.export_stl(m)[10:]),  # binary saying "solid"
    (".ply", lambda m: trimesh.exchange.ply.export_ply(m, encoding="ascii")),
    (".ply", lambda m: trimesh.exchange.ply.export_ply(m, encoding="binary")),
    (".off", lambda m: trimesh.exchange.off.export_off(m).encode()),
], ids=["stl-binary", "stl-ascii", "stl-binary-solid-header", "ply-ascii", "ply-binary", "off"])
def test_other_formats_read_like_trimesh(tmp_path, suffix, export):
    path = tmp_path / f"teddy{suffix}"
    path.write_bytes(export(_teddy()))
    _assert_same(path)


def test_big_endian_ply_with_extra_vertex_properties(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.random((5, 3)).astype(">f4")
    f = np.array([[0, 1, 2], [1, 3, 4], [0, 2, 4]])
    head = ("ply\nformat binary_big_endian 1.0\ncomment x\nelement vertex 5\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nelement face 3\nproperty list uchar int vertex_indices\n"
            "end_header\n").encode()
    vert = np.zeros(5, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1")])
    vert["x"], vert["y"], vert["z"], vert["red"] = v[:, 0], v[:, 1], v[:, 2], 7
    face = np.zeros(3, dtype=[("n", "u1"), ("i", ">i4", (3,))])
    face["n"], face["i"] = 3, f
    path = tmp_path / "be.ply"
    path.write_bytes(head + vert.tobytes() + face.tobytes())
    _assert_same(path)


T4 = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nv 5 5 5\nv 7 7 6\n"
OBJ_FAST = {
    "unused_vertices": "v 9 9 9\n" + T4 + "f 2 3 4\nf 2 3 5\n",
    "quad": T4 + "f 1 2 3 4\n",
    "hexagon": T4 + "f 1 2 3 4 5 6\n",
    "negative": T4 + "f -6 -5 -4\nf -1 1 2\n",
    "texture_refs": T4 + "vt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\nf 4/1 5/2 6/3\n",
    "normal_refs": T4 + "vn 0 0 1\nf 1//1 2//1 3//1\nf 1//1 2//1 4//1\n",
    "blender": "# Blender\nmtllib a.mtl\no Cube\n" + T4 + "vt 0 0\nvn 0 0 1\ns 0\nusemtl Mat\n"
               "f 1/1/1 2/1/1 3/1/1\nf 1/1/1 2/1/1 4/1/1\n",
    "crlf": (T4 + "f 1 2 3\nf 3 4 5\n").replace("\n", "\r\n"),
    "duplicate_faces": T4 + "f 1 2 3\nf 1 2 3\n",
    "extra_vertex_columns": "v 0 0 0 1 0 0\nv 1 0 0 1 0 0\nv 0 1 0 1 0 0\nf 1 2 3\n",
}
OBJ_TRIMESH = {  # variants the numpy reader leaves to trimesh (it would not reproduce them)
    "two_materials": T4 + "usemtl a\nf 1 2 3\nusemtl b\nf 1 2 4\n",
    "two_objects": T4 + "o a\nf 1 2 3\no b\nf 1 2 4\nf 3 4 5\n",
    "texture_seam": T4 + "vt 0 0\nvt 1 0\nvt 0 1\nvt .5 .5\nf 1/1 2/2 3/3\nf 1/4 2/2 4/3\n",
    "tabs": T4.replace(" ", "\t") + "f\t1\t2\t3\n",
    # trimesh counts relative indices back from the file's last vertex, OBJ from the last one so far
    "negative_then_vertices": T4 + "f -6 -5 -4\nv 3 3 3\nf -1 1 2\n",
}


@pytest.mark.parametrize("name", sorted(OBJ_FAST))
def test_obj_variants_read_like_trimesh(tmp_path, name):
    path = tmp_path / f"{name}.obj"
    path.write_bytes(OBJ_FAST[name].encode())
    _assert_same(path)


@pytest.mark.parametrize("name", sorted(OBJ_TRIMESH))
def test_obj_variants_left_to_trimesh(tmp_path, name):
    path = tmp_path / f"{name}.obj"
    path.write_bytes(OBJ_TRIMESH[name].encode())
    assert read_surface_arrays(".obj", path.read_bytes()) is None
    try:
        tv, tf = _trimesh_arrays(path)
    except Exception:  # noqa: BLE001 - trimesh refuses it: so must load_surface
        tv = tf = None
    if tv is None or len(tf) == 0:
        with pytest.raises(Exception):  # noqa: B017 - the InvalidMeshError trimesh's result gives
            load_surface(path)
        return
    v, f = load_surface(path)
    np.testing.assert_array_equal(v, tv)
    np.testing.assert_array_equal(f, tf)


def test_glb_still_loads_through_trimesh(tmp_path):
    path = tmp_path / "box.glb"
    trimesh.creation.box().export(path)
    v, f = load_surface(path)
    assert read_surface_arrays(".glb", path.read_bytes()) is None
    assert f.shape == (12, 3) and np.allclose(np.ptp(v, axis=0), 1.0)


# ----------------------------------------------------------------------------------------- orientation


def _fix_normals(v, f):
    m = trimesh.Trimesh(np.asarray(v), np.array(f), process=False)
    trimesh.repair.fix_normals(m, multibody=True)
    return np.asarray(m.faces, dtype=np.int64)


def _orientation_cases():
    rng = np.random.default_rng(1)
    cases = []
    for name in OBJS:
        v, f = _trimesh_arrays(DATA / name)
        cases.append((name, v, f))
    two = trimesh.util.concatenate([trimesh.creation.icosphere(2), trimesh.creation.box().apply_translation([3, 0, 0])])
    cases.append(("two_parts", np.asarray(two.vertices), np.asarray(two.faces)))
    box = trimesh.creation.box()
    cases.append(("inside_out_box", np.asarray(box.vertices), np.asarray(box.faces)[:, ::-1].copy()))
    s = trimesh.creation.icosphere(3)
    cases.append(("open_hemisphere", np.asarray(s.vertices), np.asarray(s.faces)[s.triangles_center[:, 2] > 0]))
    out = []
    for name, v, f in cases:
        out.append((name, v, f))
        scrambled = f.copy()
        flip = rng.random(len(f)) < 0.3
        scrambled[flip] = scrambled[flip, ::-1]
        out.append((name + "_scrambled", v, scrambled))
    return out


@pytest.mark.parametrize(("name", "v", "f"), _orientation_cases(), ids=[c[0] for c in _orientation_cases()])
def test_orient_consistently_equals_trimesh_fix_normals(name, v, f):
    before = f.copy()
    ours = orient_consistently(v, f)
    np.testing.assert_array_equal(f, before)  # the input is not modified
    np.testing.assert_array_equal(ours, _fix_normals(v, f))


def test_orientation_fixes_scrambled_closed_parts_outward():
    box = trimesh.creation.box()
    f = np.asarray(box.faces).copy()
    f[::3] = f[::3, ::-1]
    out = orient_consistently(box.vertices, f)
    np.testing.assert_array_equal(out, box.faces)


def test_orientation_leaves_a_triangle_soup_alone():
    tri = np.random.default_rng(2).random((20, 3, 3))
    v, f = tri.reshape(-1, 3), np.arange(60).reshape(20, 3)
    np.testing.assert_array_equal(orient_consistently(v, f), f)


# ------------------------------------------------------------------------------------------- writing


@pytest.mark.parametrize("fmt", ["obj", "stl", "ply"])
def test_surface_writer_reads_back_in_trimesh_and_numpy(tmp_path, fmt):
    from nvmg_warp.export.meshio_io import surface_bytes

    v, f = _trimesh_arrays(DATA / "teddy2_VHACD_CHs.obj")
    v = v * 0.37 + 1e3  # far from the origin: digits matter
    path = tmp_path / f"s.{fmt}"
    path.write_bytes(surface_bytes(v, f, fmt))
    tol = 1e-4 if fmt == "stl" else 0.0  # binary STL is float32
    tv, tf = _trimesh_arrays(path)
    np.testing.assert_allclose(tv[tf], v[f], rtol=0, atol=tol * 1e3)
    ov, of = load_surface(path)
    np.testing.assert_array_equal(ov[of], tv[tf])
    if fmt != "stl":  # indexed formats keep the vertices as given
        np.testing.assert_array_equal(of, f)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_connected_components_partition_equals_scipy(seed):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as scipy_cc

    from nvmg_warp.surface import connected_components

    rng = np.random.default_rng(seed)
    n = 500
    m = [0, 200, 700][seed]
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    count, labels = connected_components(n, a, b)
    ref_count, ref = scipy_cc(coo_matrix((np.ones(m), (a, b)), shape=(n, n)), directed=False)
    assert count == ref_count and labels.shape == (n,)
    # the same partition: a one-to-one map between the two labelings
    pairs = np.unique(np.stack([labels, ref], axis=1), axis=0)
    assert len(pairs) == count


@pytest.mark.parametrize(("n", "r"), [(1, 0.1), (400, 0.05), (2000, 0.02), (300, 0.3)])
def test_close_pairs_equal_kdtree_query_pairs(n, r):
    from scipy.spatial import cKDTree

    from nvmg_warp.surface import close_pairs

    rng = np.random.default_rng(n)
    p = rng.random((n, 3)) * [1.0, 0.5, 0.2]
    p[: n // 4] = np.round(p[: n // 4], 1)  # duplicates and points on cell boundaries
    ours = close_pairs(p, r)
    ref = cKDTree(p).query_pairs(r=r, output_type="ndarray") if n > 1 else np.zeros((0, 2), int)
    assert len(ours) == len(ref)
    assert {tuple(x) for x in ours.tolist()} == {tuple(sorted(x)) for x in ref.tolist()}

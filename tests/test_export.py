"""Exporters: every FEM file round-trips through meshio, the MuJoCo-bound gmsh file loads in MuJoCo."""

from __future__ import annotations

import numpy as np
import pytest

from nvmg_warp.errors import ExportError
from nvmg_warp.export import export, exporters, format_for_path, register_exporter
from nvmg_warp.export.meshio_io import roundtrip
from nvmg_warp.export.mjcf import check_msh_for_mujoco
from nvmg_warp.mesh import TetMesh
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.voxelize import VoxelGrid

mujoco = pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def box_mesh() -> TetMesh:
    """An L-shaped voxel block (3x3x2 minus a corner column), jittered so no coordinate is round."""
    occ = np.zeros((5, 5, 4), dtype=bool)
    occ[1:4, 1:4, 1:3] = True
    occ[3, 3, 1:3] = False
    tpl = voxels_to_tets(VoxelGrid(occ, np.array([0.1, -0.2, 0.0]), 0.0123))
    rng = np.random.default_rng(0)
    pts = tpl.mesh.points + rng.uniform(-1e-4, 1e-4, tpl.mesh.points.shape)
    return TetMesh(pts, tpl.mesh.tets, tpl.mesh.surface_faces).validate()


FEM_FORMATS = [("gmsh", ".msh"), ("gmsh22", ".v22.msh"), ("vtu", ".vtu"), ("abaqus", ".inp"), ("medit", ".mesh")]


@pytest.mark.parametrize("fmt,suffix", FEM_FORMATS)
def test_fem_format_roundtrip_identical(tmp_path, box_mesh, fmt, suffix):
    """Each FEM format is read back by meshio with bit-identical points and identical tet cells."""
    path = export(box_mesh, tmp_path / f"m{suffix}", fmt)
    m = roundtrip(path, box_mesh)
    np.testing.assert_array_equal(m.points, box_mesh.points)
    tets = [c.data for c in m.cells if c.type == "tetra"]
    assert len(tets) == 1
    np.testing.assert_array_equal(tets[0], box_mesh.tets)
    if fmt in ("gmsh22", "vtu", "medit"):
        tris = [c.data for c in m.cells if c.type == "triangle"]
        np.testing.assert_array_equal(np.concatenate(tris), box_mesh.surface_faces)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "temporary file left behind"


def test_physical_groups_present(tmp_path, box_mesh):
    """gmsh 2.2 carries volume and surface physical groups; 4.1 the volume group; Abaqus the sets."""
    m22 = roundtrip(export(box_mesh, tmp_path / "a.msh", "gmsh22"))
    assert set(m22.field_data) == {"volume", "surface"}
    phys = {c.type: np.unique(d) for c, d in zip(m22.cells, m22.cell_data["gmsh:physical"])}
    assert phys["tetra"].tolist() == [1] and phys["triangle"].tolist() == [2]
    m41 = roundtrip(export(box_mesh, tmp_path / "b.msh"))
    assert "volume" in m41.field_data
    inp = roundtrip(export(box_mesh, tmp_path / "c.inp"))
    assert "VOLUME" in inp.cell_sets and "SURFACE" in inp.point_sets
    np.testing.assert_array_equal(np.sort(inp.point_sets["SURFACE"]), np.unique(box_mesh.surface_faces))


def test_gmsh41_is_one_block_with_tags_1_to_n_and_loads_in_mujoco(tmp_path, box_mesh):
    """The default .msh has one node block, one tetra block, node tags 1..N, and MuJoCo reads it as is."""
    path = export(box_mesh, tmp_path / "body.msh")
    assert format_for_path(path) == "gmsh"
    text = path.read_text().split("\n")
    assert text[1].split()[0] == "4.1" and text[1].split()[1] == "0"
    i = text.index("$Nodes")
    assert text[i + 1].split() == ["1", str(box_mesh.vertex_count), "1", str(box_mesh.vertex_count)]
    j = text.index("$Elements")
    assert text[j + 1].split()[0] == "1"
    check_msh_for_mujoco(path)
    xml = (f'<mujoco><option integrator="discrete" solver="CG"/><worldbody>'
           f'<flexcomp name="b" type="gmsh" dim="3" file="{path}" mass="1">'
           f'<elasticity young="1e5" poisson="0.3" damping="0.002"/></flexcomp></worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    assert int(model.flex_vertnum[0]) == box_mesh.vertex_count
    assert int(model.flex_elemnum[0]) == box_mesh.tet_count
    assert np.isfinite(model.flex_stiffness).all()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # vertex order preserved: MuJoCo's vertex i is our point i
    np.testing.assert_allclose(data.flexvert_xpos, box_mesh.points, atol=1e-12)


def test_gmsh22_ascii_mujoco_only_without_triangles(tmp_path, box_mesh):
    """MSH 2.2 ascii with tets only loads in MuJoCo; with the surface triangles MuJoCo fails and we refuse it."""
    path = export(box_mesh, tmp_path / "b.msh", "gmsh22", surface=False)
    check_msh_for_mujoco(path)
    xml = (f'<mujoco><option integrator="discrete"/><worldbody><flexcomp name="b" type="gmsh" dim="3" '
           f'file="{path}" mass="1"><elasticity young="1e5" damping="0.002"/></flexcomp></worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    assert int(model.flex_elemnum[0]) == box_mesh.tet_count
    full = export(box_mesh, tmp_path / "full.msh", "gmsh22")
    with pytest.raises(ExportError, match="only 4-node tets"):
        check_msh_for_mujoco(full)
    with pytest.raises(ValueError, match="Invalid node tag"):
        mujoco.MjModel.from_xml_string(xml.replace(str(path), str(full)))


def test_gmsh22_binary_refused_for_mujoco(tmp_path, box_mesh):
    """2.2 binary is refused by the exporter, and check_msh_for_mujoco refuses such a file (MuJoCo can't load it)."""
    import meshio

    with pytest.raises(ExportError, match="binary"):
        export(box_mesh, tmp_path / "b.msh", "gmsh22", binary=True)
    assert not (tmp_path / "b.msh").exists()
    raw = tmp_path / "raw.msh"
    meshio.write(str(raw), meshio.Mesh(box_mesh.points, [("tetra", box_mesh.tets)]), file_format="gmsh22",
                 binary=True)
    with pytest.raises(ExportError, match="2.2 binary"):
        check_msh_for_mujoco(raw)
    xml = (f'<mujoco><option integrator="discrete"/><worldbody><flexcomp name="b" type="gmsh" dim="3" '
           f'file="{raw}" mass="1"/></worldbody></mujoco>')
    with pytest.raises(ValueError):  # the fact the refusal is based on
        mujoco.MjModel.from_xml_string(xml)


def test_check_msh_refuses_multi_block(tmp_path, box_mesh):
    """A 4.1 file with several node/element blocks (surface + volume entities) is refused."""
    import meshio

    f = box_mesh.surface_faces
    dim_tags = np.tile([3, 1], (box_mesh.vertex_count, 1))
    dim_tags[np.unique(f)] = [2, 1]
    m = meshio.Mesh(box_mesh.points, [("triangle", f), ("tetra", box_mesh.tets)],
                    cell_data={"gmsh:physical": [np.full(len(f), 2), np.full(box_mesh.tet_count, 1)],
                               "gmsh:geometrical": [np.full(len(f), 1), np.full(box_mesh.tet_count, 1)]},
                    point_data={"gmsh:dim_tags": dim_tags})
    path = tmp_path / "two.msh"
    meshio.write(str(path), m, file_format="gmsh", binary=False)
    with pytest.raises(ExportError, match="one node block and one element block"):
        check_msh_for_mujoco(path)


@pytest.mark.parametrize("fmt", ["obj", "stl", "ply"])
def test_surface_formats(tmp_path, box_mesh, fmt):
    """Surface OBJ/STL/PLY hold exactly the boundary triangles (STL: float32 precision)."""
    import trimesh

    path = export(box_mesh, tmp_path / f"s.{fmt}")
    loaded = trimesh.load(str(path), process=False, force="mesh")
    assert len(loaded.faces) == len(box_mesh.surface_faces)
    expected = box_mesh.points[box_mesh.surface_faces]
    np.testing.assert_allclose(np.asarray(loaded.vertices)[loaded.faces], expected, atol=1e-6)


def test_mjcf_exporter_compiles(tmp_path, box_mesh):
    """The registry's mjcf format writes a direct (inline) scene that MuJoCo compiles with finite stiffness."""
    path = export(box_mesh, tmp_path / "scene.xml")
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nflex == 1 and int(model.flex_elemnum[0]) == box_mesh.tet_count
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE


def test_unknown_suffix_and_format(tmp_path, box_mesh):
    """An unknown suffix or format name raises ExportError and writes nothing."""
    with pytest.raises(ExportError, match="suffix"):
        export(box_mesh, tmp_path / "m.xyz")
    with pytest.raises(ExportError, match="unknown export format"):
        export(box_mesh, tmp_path / "m.msh", "nope")
    assert list(tmp_path.iterdir()) == []


def test_failed_writer_leaves_nothing(tmp_path, box_mesh):
    """A writer that fails (or a failed read-back check) leaves neither the target nor a temp file."""

    def bad_writer(mesh, path):
        path.write_text("half a file")
        raise OSError("disk full")

    def bad_check(mesh, path):
        raise ExportError("read-back mismatch")

    register_exporter("test-bad", ".bad1", bad_writer, overwrite=True)
    register_exporter("test-badcheck", ".bad2", lambda m, p: p.write_text("x"), check=bad_check, overwrite=True)
    target = tmp_path / "m.msh"
    target.write_text("old")
    with pytest.raises(ExportError, match="disk full"):
        export(box_mesh, target, "test-bad")
    with pytest.raises(ExportError, match="mismatch"):
        export(box_mesh, target, "test-badcheck")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.msh"]
    assert "test-bad" in exporters()


def test_export_accepts_pair_and_computes_surface(tmp_path, box_mesh):
    """export() takes a (points, tets) pair; the surface is the tet boundary."""
    path = export((box_mesh.points, box_mesh.tets), tmp_path / "p.vtu")
    m = roundtrip(path)
    tri = [c.data for c in m.cells if c.type == "triangle"][0]
    assert len(tri) == len(box_mesh.surface_faces)

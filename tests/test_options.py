"""MeshOptions: TOML tables and flags reach the files (material, contact, placement), and round-trip."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from nvmg_warp.cli import main
from nvmg_warp.errors import ConfigError
from nvmg_warp.options import MeshOptions, Placement, load_options, options_to_toml

DATA = Path(__file__).parent / "data"


def test_toml_tables_and_round_trip():
    text = """
[mesh]
target_tets = 900
trim = "off"
up = "y"
scale = 0.05
formats = ["gmsh22"]
[deform]
steps = 7
[material]
young = 2.5e5
poisson = 0.4
density = 1100.0
dof = "trilinear"
[contact]
friction = 1.2
solref = [0.004, 1.0]
[placement]
origin = "centroid"
pos = [0.1, 0.2, 0.3]
euler = [0, 0, 90]
"""
    o = load_options(text=text).validate(check_device=False)
    assert (o.target_tets, o.up, o.scale, o.formats, o.deform.steps) == (900, "y", 0.05, ("gmsh22",), 7)
    assert o.trim == "off" and MeshOptions().trim == "auto"
    m = o.material
    assert (m.young, m.poisson, m.density, m.dof, m.friction, m.solref) == (2.5e5, 0.4, 1100.0, "trilinear", 1.2,
                                                                          (0.004, 1.0))
    assert o.placement == Placement(origin="centroid", pos=(0.1, 0.2, 0.3), euler=(0.0, 0.0, 90.0))
    again = load_options(text=options_to_toml(o)).validate(check_device=False)
    assert again == o


@pytest.mark.parametrize("text, match", [
    ("[materials]\nyoung = 1.0\n", r"\[materials\]"),
    ("[material]\nfriction = 1.0\n", r"material.friction"),  # a contact key in the material table
    ("[contact]\nyoung = 1.0\n", r"contact.young"),
    ("[placement]\norigin = 'top'\n", r"origin"),
    ("[placement]\npos = [1, 2]\n", r"pos"),
    ("[mesh]\nformats = 'vtu'\n", r"formats"),
    ("[mesh]\nscale = true\n", r"scale"),
    ("[mesh]\ntrim = 'yes'\n", r"trim must be one of auto, on, off"),
    ("[mesh]\ntrim = 'on'\ntarget_tets = 900\n", r"trim 'on' cannot hold a tet budget"),
])
def test_toml_errors_name_the_key(text, match):
    with pytest.raises(ConfigError, match=match):
        load_options(text=text).validate(check_device=False)


def test_placement_rotations_are_proper():
    for pl in (Placement(euler=(10.0, -20.0, 30.0)), Placement(quat=(0.3, 0.1, -0.5, 0.2))):
        r = pl.rotation()
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(Placement(euler=(0, 0, 90)).rotation() @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(Placement(quat=(np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))).rotation(),
                               Placement(euler=(0, 0, 90)).rotation(), atol=1e-12)


def test_material_contact_and_placement_flags_reach_mujoco(tmp_path, capsys):
    """Flags -> MeshOptions -> body files; MuJoCo loads the written scene and body as they are."""
    mujoco = pytest.importorskip("mujoco")
    out = tmp_path / "o"
    rc = main(["mesh", str(DATA / "racecar_meshes_cone.obj"), "-o", str(out), "--for-sim", "--scale", "0.2",
               "--target-tets", "500", "--steps", "5", "--young", "3e5", "--poisson", "0.35", "--mass", "0.25",
               "--friction", "1.1", "--pos", "0.5", "-0.25", "1.0", "--euler", "0", "0", "90", "--quiet", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)["results"][0]
    body = ET.parse(res["files"]["body_xml"]).getroot().find(".//flexcomp")
    assert [float(x) for x in body.get("pos").split()] == [0.5, -0.25, 1.0]
    assert float(body.get("mass")) == pytest.approx(0.25)
    assert float(body.find("elasticity").get("young")) == 3e5
    assert float(body.find("elasticity").get("poisson")) == 0.35
    assert float(body.find("contact").get("friction").split()[0]) == 1.1
    # the body frame's origin is the bottom centre: lowest point at z = 0 in the body frame
    model = mujoco.MjModel.from_xml_path(res["files"]["body_xml"])
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    x = data.flexvert_xpos
    assert x[:, 2].min() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(0.5 * (x.min(0) + x.max(0))[:2], [0.5, -0.25], atol=1e-6)
    q = json.loads(Path(res["files"]["quality"]).read_text())
    frame = np.asarray(q["frame"])
    assert frame.shape == (4, 4) and np.linalg.det(frame[:3, :3]) > 0
    assert q["sim"]["mass_kg"] == pytest.approx(0.25)


def test_generate_sim_body_keywords_override_options():
    import trimesh

    from nvmg_warp.pipeline import generate_sim_body

    box = trimesh.creation.box(extents=(0.1, 0.06, 0.04))
    opts = MeshOptions(resolution=6, placement=Placement(origin="input"))
    b = generate_sim_body(box, opts, deform=False, check=False, young=5e5, density=500.0)
    assert b.material.young == 5e5 and b.material.density == 500.0
    np.testing.assert_allclose(0.5 * (b.points.min(0) + b.points.max(0)), 0.0, atol=0.02)
    with pytest.raises(TypeError, match="colour"):
        generate_sim_body(box, opts, deform=False, check=False, colour="red")


def test_closest_neural_reaches_the_for_sim_pipeline(tmp_path, capsys):
    """``mesh X.npy --for-sim --closest neural`` runs the neural predictor (it used to run smooth silently)."""
    occ = np.zeros((32, 32, 32), bool)
    occ[10:22, 6:26, 8:20] = True
    np.save(tmp_path / "blk.npy", occ)
    points = {}
    for kind in ("neural", "smooth"):
        out = tmp_path / kind
        assert main(["mesh", str(tmp_path / "blk.npy"), "-o", str(out), "--for-sim", "--closest", kind,
                     "--scale", "0.1", "--steps", "8", "--resolution", "32", "--quiet"]) == 0
        q = json.loads((out / "blk.quality.json").read_text())
        assert q["sim"]["meta"]["closest"] == kind
        import meshio

        points[kind] = meshio.read(out / "blk.msh").points
    assert points["neural"].shape == points["smooth"].shape  # same template: the grid as given
    assert not np.allclose(points["neural"], points["smooth"])


def test_generate_from_an_image_to_a_sim_body_and_bad_images(tmp_path, capsys):
    """``generate --image PHOTO --for-sim``: picture -> voxels -> neural closest points -> MuJoCo body."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (128, 128), "white")
    d = ImageDraw.Draw(img)
    d.rectangle([40, 30, 52, 100], fill=(90, 60, 40))   # a back
    d.rectangle([40, 64, 92, 74], fill=(90, 60, 40))    # a seat
    d.rectangle([84, 74, 92, 104], fill=(90, 60, 40))   # a leg
    img.save(tmp_path / "photo.png")
    out = tmp_path / "o"
    rc = main(["generate", "--image", str(tmp_path / "photo.png"), "-o", str(out), "--for-sim", "--size", "0.3",
               "--deform-steps", "10", "--json", "--quiet"])
    assert rc == 0
    entry = json.loads(capsys.readouterr().out)
    q = json.loads((out / "photo.quality.json").read_text())
    assert q["inverted_tets"] == 0 and entry["tet_count"] == q["tet_count"] > 0
    assert q["sim"]["meta"]["closest"] == "neural"
    (tmp_path / "blank.png").write_bytes(b"")
    assert main(["generate", "--image", str(tmp_path / "blank.png"), "-o", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "blank.png" in err
    assert main(["generate", "--image", str(tmp_path / "photo.png"), "--category", "chair", "-o", str(out)]) == 2


def test_vox_input_meshes_upright(tmp_path):
    """A MagicaVoxel file (z up) meshes standing: its tall axis stays MuJoCo's z."""
    from nvmg_warp.pipeline import generate_sim_body
    from nvmg_warp.vox import write_vox

    occ = np.zeros((8, 8, 8), bool)
    occ[2:6, 1:7, 2:4] = True   # y up in the array (the project's grids): tall along y
    write_vox(tmp_path / "tower.vox", occ.astype(np.uint8))
    b = generate_sim_body(tmp_path / "tower.vox", resolution=8, scale=0.1, deform=False, check=False)
    ext = np.ptp(b.points, axis=0)
    assert ext[2] == ext.max(), ext


def test_trim_keeps_a_narrow_slot_open(tmp_path, capsys):
    """``--trim auto`` (the default) keeps a slot narrower than a cell open where ``--trim off`` bridges it.

    Two 1 x 1 x 0.455 slabs 0.09 apart (1.3 cells at 16^3): the untrimmed grid's half-cell band fills the
    slot, the trimmed fit leaves it open, so the surface comes far nearer to the input.
    """
    import trimesh

    gap, h = 0.09, 0.455
    a = trimesh.creation.box((1.0, 1.0, h))
    a.apply_translation((0, 0, (gap + h) / 2))
    b = trimesh.creation.box((1.0, 1.0, h))
    b.apply_translation((0, 0, -(gap + h) / 2))
    m = trimesh.util.concatenate([a, b])
    src = tmp_path / "slot.obj"
    m.export(src)
    cd = {}
    for mode in ("off", "auto"):
        assert main(["mesh", str(src), "-o", str(tmp_path / mode), "--resolution", "16", "--trim", mode]) == 0
        rep = json.loads((tmp_path / mode / "slot.quality.json").read_text())
        cd[mode] = rep["chamfer"]
        assert rep["inverted_tets"] == 0
    assert cd["auto"] < 0.01 * cd["off"], cd
    capsys.readouterr()


def test_material_model_and_contact_priority_flags_reach_the_body(tmp_path, capsys):
    """--material-model snh asks for Stable Neo-Hookean (applied by mjcf.load_model), --contact-priority sets
    the flex contact's priority; MuJoCo compiles the body with both."""
    mujoco = pytest.importorskip("mujoco")
    from nvmg_warp.export.mjcf import load_model

    out = tmp_path / "o"
    rc = main(["mesh", str(DATA / "racecar_meshes_cone.obj"), "-o", str(out), "--for-sim", "--scale", "0.2",
               "--target-tets", "400", "--steps", "5", "--material-model", "snh", "--contact-priority", "2",
               "--quiet", "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)["results"][0]
    root = ET.parse(res["files"]["body_xml"]).getroot()
    assert root.find(".//flexcomp/contact").get("priority") == "2"
    assert any(t.get("name", "").startswith("nvmg_elastic3d_") and t.get("data") == "1"
               for t in root.iter("text"))  # the request load_model carries out
    model = load_model(res["files"]["body_xml"])
    assert int(model.flex_priority[0]) == 2
    if hasattr(model, "flex_elastic3d"):  # the compiled material, where this MuJoCo exposes it
        assert int(model.flex_elastic3d[0]) == 1
    plain = mujoco.MjModel.from_xml_path(res["files"]["body_xml"])
    assert plain.nflex == 1
    with pytest.raises(ConfigError, match="elastic3d|material"):
        load_options(text="[material]\nelastic3d = 2\n").validate(check_device=False)

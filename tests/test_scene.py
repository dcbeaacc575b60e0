"""Scenes of several soft bodies and rigid objects: one MJCF that MuJoCo loads unedited and steps."""

from __future__ import annotations

import numpy as np
import pytest

from nvmg_warp.errors import NvmgError
from nvmg_warp.export.scene import ParallelGripper, Scene, SceneError, euler_to_quat, load_scene_toml, quat_to_matrix

mujoco = pytest.importorskip("mujoco")


def _cube_body(name: str, n: int = 3, pitch: float = 0.01, shape=None):
    """A voxel-template soft body of n x n x n voxels (162 tets at n = 3), no deformation, fast."""
    from nvmg_warp.pipeline import generate_sim_body
    from nvmg_warp.voxelize import VoxelGrid

    dims = shape or (n, n, n)
    occ = np.zeros(tuple(d + 2 for d in dims), dtype=bool)
    occ[1:-1, 1:-1, 1:-1] = True
    return generate_sim_body(VoxelGrid(occ, np.zeros(3), pitch), resolution=max(occ.shape), deform=False,
                             check=False, name=name)


@pytest.fixture(scope="module")
def cube():
    return _cube_body("cube")


@pytest.fixture(scope="module")
def bar():
    return _cube_body("bar", shape=(4, 2, 2))


def test_euler_to_quat_matches_rotation_about_each_axis():
    for axis in range(3):
        r = quat_to_matrix(euler_to_quat(np.eye(3)[axis] * 90.0))
        e = np.eye(3)
        # a quarter turn about `axis` keeps it and turns the next axis onto the one after
        np.testing.assert_allclose(r @ e[axis], e[axis], atol=1e-12)
        np.testing.assert_allclose(r @ e[(axis + 1) % 3], e[(axis + 2) % 3], atol=1e-12)


def test_scene_with_every_part_kind_loads_from_disk_and_steps(tmp_path, cube, bar):
    import trimesh

    scene = Scene("all")
    a = scene.add_soft(cube, pos=(0.0, 0.0, 0.0))
    b = scene.add_soft(bar, name="bar_up", pos=(0.1, 0.0, 0.01), euler=(0.0, 90.0, 0.0))
    scene.add_box("box", (0.01, 0.02, 0.01), pos=(-0.1, 0.0, 0.012))
    scene.add_sphere("ball", 0.01, pos=(-0.1, 0.1, 0.012), mass=0.05)
    scene.add_capsule("post", 0.005, 0.02, pos=(0.0, 0.1, 0.03), joint="fixed")
    tm = trimesh.creation.box(extents=(0.02, 0.02, 0.02))
    scene.add_mesh("block", (tm.vertices, tm.faces), pos=(0.1, 0.1, 0.012))
    scene.add_box("plate", (0.03, 0.03, 0.003), pos=(0.0, -0.1, 0.05), joint="slide", kp=500.0,
                  force_limit=5.0, ctrlrange=(-0.04, 0.0), damping=10.0, gravcomp=True)
    g = scene.add_gripper(pos=(0.0, -0.25, 0.03), opening=0.05, pad_size=(0.01, 0.02, 0.03))
    paths = scene.write(tmp_path, check_steps=5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["all.xml", "bar_up.msh", "block.stl", "cube.msh"]
    model = mujoco.MjModel.from_xml_path(str(paths["xml"]))
    assert model.nflex == 2
    assert [int(model.flex_vertnum[i]) for i in range(2)] == [len(cube.points), len(bar.points)]
    assert model.nu == 4  # plate + gripper lift, left, right
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    # placement: the bottom centre goes to pos, lifted by the contact radius
    x = Scene.flex_vertices(model, data, "cube")
    r = float(model.flex_radius[0])
    np.testing.assert_allclose(x[:, 2].min(), r, atol=1e-9)
    np.testing.assert_allclose(0.5 * (x.min(0) + x.max(0))[:2], [0.0, 0.0], atol=1e-9)
    # the 4 cm long bar turned by 90 deg about y stands upright
    xb = Scene.flex_vertices(model, data, "bar_up")
    np.testing.assert_allclose(np.ptp(xb, axis=0), [0.02, 0.02, 0.04], atol=1e-9)
    np.testing.assert_allclose(xb, b.world_points(), atol=1e-9)
    np.testing.assert_allclose(x, a.world_points(), atol=1e-9)
    ctl = g and scene.grippers[0]
    assert ctl.actuators == ("gripper_lift", "gripper_left", "gripper_right")
    for _ in range(200):
        mujoco.mj_step(model, data)
    assert np.isfinite(data.qpos).all() and np.isfinite(data.flexvert_xpos).all()
    # the free box rests on the floor, the fixed post stays where it was put
    assert abs(data.xpos[model.body("box").id][2] - 0.01) < 2e-3
    np.testing.assert_allclose(data.geom_xpos[model.geom("post").id], [0.0, 0.1, 0.03], atol=1e-12)


def test_to_xml_inlines_everything_and_compiles(cube):
    scene = Scene("inline")
    scene.add_soft(cube)
    scene.add_sphere("ball", 0.01, pos=(0.1, 0.0, 0.02))
    model = mujoco.MjModel.from_xml_string(scene.to_xml())
    assert model.nflex == 1 and int(model.flex_elemnum[0]) == cube.tet_count
    # the time step is the flex contact rule's, its contact made for it
    assert model.opt.timestep == pytest.approx(scene.timestep())
    np.testing.assert_allclose(model.flex_solref[0][0], 2 * scene.timestep())


def test_gripper_actuators_reach_their_targets_within_force_limits():
    from nvmg_warp.export.scene import GripperControl

    scene = Scene("g")
    g = scene.add_gripper(ParallelGripper(pos=(0, 0, 0.05), opening=0.06, finger_force=4.0, lift_force=9.0))
    model = scene.compile()
    np.testing.assert_allclose(model.actuator_forcerange[model.actuator("gripper_left").id], [-4.0, 4.0])
    np.testing.assert_allclose(model.actuator_forcerange[model.actuator("gripper_lift").id], [-9.0, 9.0])
    data = mujoco.MjData(model)
    ctl = GripperControl(model, g)
    assert ctl.width(data) == pytest.approx(0.06)
    for _ in range(1000):
        ctl.set(data, width=0.03, lift=0.04)
        mujoco.mj_step(model, data)
    assert ctl.width(data) == pytest.approx(0.03, abs=1e-3)
    assert ctl.lift(data) == pytest.approx(0.04, abs=1e-3)
    # a point between the pads is outside both; a point at a pad's centre is inside by half its thickness
    pad = data.geom_xpos[ctl.pads[0]]
    depth = ctl.pad_penetration(model, data, np.array([[0.0, 0.0, 0.09], pad]))
    assert depth[0, 0] < 0 and depth[1, 0] < 0
    assert depth[0, 1] == pytest.approx(0.5 * g.pad_size[0])


def test_duplicate_names_are_refused(cube):
    scene = Scene()
    scene.add_soft(cube)
    with pytest.raises(SceneError, match="duplicate name 'cube'"):
        scene.add_soft(cube, pos=(0.2, 0, 0))
    with pytest.raises(SceneError, match="duplicate name 'cube'"):
        scene.add_box("cube", (0.01, 0.01, 0.01), pos=(0.3, 0, 0.01))
    scene.add_box("gripper_left_pad", (0.01, 0.01, 0.01), pos=(0.5, 0, 0.01))
    with pytest.raises(SceneError, match="gripper_left_pad"):
        scene.add_gripper(pos=(0, 0.5, 0.05))
    with pytest.raises(SceneError, match="floor"):
        scene.add_sphere("floor", 0.01, pos=(0, 0, 1))
    # MuJoCo names the vertex bodies of flexcomp "cube" cube_0, cube_1, ...
    with pytest.raises(SceneError, match="vertex body of soft body 'cube'"):
        scene.add_box("cube_7", (0.01, 0.01, 0.01), pos=(0.7, 0, 0.01))
    scene.add_box("ball_3", (0.01, 0.01, 0.01), pos=(0.9, 0, 0.01))
    with pytest.raises(SceneError, match="would clash with 'ball_3'"):
        scene.add_soft(cube, name="ball", pos=(0.2, 0.2, 0))
    with pytest.raises(SceneError, match="expected a SimBody"):
        scene.add_soft("not a body", name="x")


@pytest.mark.parametrize("call, message", [
    (lambda s: s.add_rigid("cone", name="c", size=[0.01]), "unknown kind 'cone'"),
    (lambda s: s.add_box("b", (0.01, 0.01)), "needs size = 3 positive numbers"),
    (lambda s: s.add_sphere("b", -0.01), "needs size = 1 positive"),
    (lambda s: s.add_box("b", (0.01,) * 3, joint="hinge"), "joint must be one of free, fixed, slide"),
    (lambda s: s.add_box("b", (0.01,) * 3, kp=100.0), "needs joint='slide'"),
    (lambda s: s.add_box("b", (0.01,) * 3, quat=(0, 0, 0, 0)), "quat must be 4 finite numbers"),
    (lambda s: s.add_box("b", (0.01,) * 3, quat=(1, 0, 0, 0), euler=(0, 0, 0)), "not both"),
    (lambda s: s.add_box("bad name", (0.01,) * 3), "name must be"),
    (lambda s: s.add_mesh("m", ([[0, 0, 0]], [[0, 0, 0]])), ">= 4 vertices"),
    (lambda s: s.add_gripper(opening=-1.0), "opening must be > 0"),
    (lambda s: s.add_gripper(spread=1.0), "unexpected keyword"),
])
def test_bad_parts_raise_scene_errors_naming_the_value(call, message):
    with pytest.raises(SceneError, match=message) as info:
        call(Scene())
    assert isinstance(info.value, NvmgError)


def test_overlapping_or_buried_parts_are_refused_unless_allowed(tmp_path, cube):
    scene = Scene("ov")
    scene.add_soft(cube, pos=(0.0, 0.0, 0.0))
    scene.add_box("box", (0.01, 0.01, 0.01), pos=(0.02, 0.0, 0.02))
    with pytest.raises(SceneError, match="cube and box overlap"):
        scene.write(tmp_path)
    assert not list(tmp_path.iterdir())
    scene.check_overlap = False
    assert scene.write(tmp_path, check_steps=0)["xml"].exists()
    low = Scene("low")
    low.add_sphere("ball", 0.01, pos=(0.0, 0.0, 0.005))
    with pytest.raises(SceneError, match="ball starts below the floor"):
        low.validate()
    with pytest.raises(SceneError, match="no bodies"):
        Scene("empty").validate()


def test_a_scene_mujoco_rejects_leaves_no_file(tmp_path, cube):
    scene = Scene("flat")
    scene.add_soft(cube)
    # four coplanar points: MuJoCo cannot compute the mesh's inertia and refuses the model
    flat = (np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0.02, 0.02, 0]], dtype=float),
            np.array([[0, 1, 2], [1, 3, 2], [0, 2, 1], [1, 2, 3]]))
    scene.add_mesh("flat", flat, pos=(0.1, 0.0, 0.01))
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(NvmgError, match="MuJoCo rejects"):
        scene.write(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def _spec(tmp_path, text: str):
    from nvmg_warp.voxelize import VoxelGrid, save_voxels

    occ = np.zeros((5, 5, 5), dtype=bool)
    occ[1:4, 1:4, 1:4] = True
    save_voxels(tmp_path / "cube.npy", VoxelGrid(occ, np.zeros(3), 0.2))
    p = tmp_path / "scene.toml"
    p.write_text(text)
    return p


SPEC = """
[scene]
name = "spec"
solver = "Newton"
[[soft]]
source = "cube.npy"
size = 0.03
resolution = 5
deform = false
pos = [0, 0, 0]
material = {young = 2e5, density = 500}
contact = {friction = 1.1}
[[soft]]
name = "cube2"
source = "cube.npy"
size = 0.03
resolution = 5
deform = false
pos = [0.1, 0, 0.01]
euler = [0, 0, 45]
material = {elastic3d = 1}
contact = {priority = 2}
[[rigid]]
name = "pusher"
type = "box"
size = [0.01, 0.01, 0.01]
pos = [-0.1, 0, 0.011]
joint = "slide"
axis = [1, 0, 0]
kp = 200.0
force_limit = 3.0
[[gripper]]
pos = [0, -0.2, 0.03]
finger_force = 6.0
"""


def test_toml_spec_builds_the_scene(tmp_path):
    scene = load_scene_toml(_spec(tmp_path, SPEC))
    assert [s.name for s in scene.soft] == ["cube", "cube2"]
    assert scene.soft[0].material.young == 2e5 and scene.soft[0].material.friction == 1.1
    np.testing.assert_allclose(np.ptp(scene.soft[0].points, axis=0), [0.03, 0.03, 0.03], atol=1e-12)
    # turned 45 deg about z: the diagonal is the new width
    assert np.ptp(scene.soft[1].points[:, 0]) == pytest.approx(0.03 * np.sqrt(2), rel=1e-9)
    paths = scene.write(tmp_path / "out")
    model = mujoco.MjModel.from_xml_path(str(paths["xml"]))
    assert model.nflex == 2 and model.nu == 4
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert model.flex_friction[0][0] == pytest.approx(1.1)
    # contact priority (1 by default: the flex's contact wins against priority-0 geoms) and the Stable
    # Neo-Hookean request of cube2 (carried out by nvmg_warp.export.mjcf.load_model)
    assert list(model.flex_priority) == [1, 2]
    assert "nvmg_elastic3d_cube2" in paths["xml"].read_text() and scene.soft[1].material.elastic3d == 1
    # mass = density x volume (500 kg/m^3 x 27 cm^3)
    vadr, vnum = int(model.flex_vertadr[0]), int(model.flex_vertnum[0])
    mass = sum(model.body_mass[model.flex_vertbodyid[vadr: vadr + vnum]])
    assert mass == pytest.approx(500 * 0.03 ** 3, rel=1e-6)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t + "\n[extra]\nx = 1\n", "unknown key 'extra'"),
    (lambda t: t.replace('name = "spec"', 'name = "spec"\ntimestpe = 0.001'), "unknown key 'timestpe'"),
    (lambda t: t.replace("density = 500", "density = 500, stiffness = 3"), "unknown key 'stiffness'"),
    (lambda t: t.replace("friction = 1.1", "friction = 1.1, grip = 2"), "unknown key 'grip'"),
    (lambda t: t.replace('type = "box"', 'type = "cone"'), "unknown kind 'cone'"),
    (lambda t: t.replace("finger_force = 6.0", "finger_force = 6.0\nfingers = 3"), "unknown key 'fingers'"),
    (lambda t: t.replace('name = "cube2"', 'name = "cube"'), "duplicate name 'cube'"),
    (lambda t: t.replace("pos = [0.1, 0, 0.01]", "pos = [0.01, 0, 0.01]"), "overlap"),
    (lambda t: t.replace("size = 0.03\nresolution", "size = 0.03\nscale = 2\nresolution", 1), "not both"),
    (lambda t: t.replace("young = 2e5", "young = -1"), "young must be > 0"),
    (lambda t: t.replace('source = "cube.npy"\nsize', 'source = "missing.obj"\nsize', 1), "missing.obj"),
    (lambda t: t + "\n[[soft]]\nname = 'x'\n", "needs source"),
    (lambda t: t.replace("[scene]", "[scene\n"), "not valid TOML"),
    (lambda t: t.replace('solver = "Newton"', 'solver = "PGS"'), "solver must be one of CG, Newton"),
])
def test_bad_toml_specs_raise_scene_errors(tmp_path, edit, message):
    path = _spec(tmp_path, edit(SPEC))
    with pytest.raises(NvmgError, match=message):
        load_scene_toml(path)


def test_cli_scene_writes_and_reports(tmp_path, capsys):
    from nvmg_warp.cli import main

    spec = _spec(tmp_path, SPEC)
    out = tmp_path / "out"
    assert main(["scene", str(spec), "-o", str(out), "--quiet", "--check-steps", "3"]) == 0
    text = capsys.readouterr().out
    assert "soft   cube:" in text and "spec.xml" in text
    assert sorted(p.name for p in out.iterdir()) == ["cube.msh", "cube2.msh", "spec.xml"]
    assert mujoco.MjModel.from_xml_path(str(out / "spec.xml")).nflex == 2
    bad = _spec(tmp_path, SPEC.replace('type = "box"', 'type = "cone"'))
    assert main(["scene", str(bad), "-o", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown kind 'cone'" in err[0]
    assert not (tmp_path / "bad").exists()


def test_cli_help_example_is_a_valid_scene(tmp_path):
    """The SPEC.toml printed by ``nvmg-warp scene --help`` builds and writes (bunny at 300 tets)."""
    from pathlib import Path

    from nvmg_warp.cli.scene import EPILOG

    bunny = Path(__file__).resolve().parents[1] / "nvmg_warp" / "assets" / "meshes" / "bunny.obj"
    text = "\n".join(line[2:] for line in EPILOG.splitlines()[1:])
    text = text.replace('"bunny.obj"', f'"{bunny.as_posix()}"').replace("target_tets = 1500", "target_tets = 300")
    (tmp_path / "s.toml").write_text(text)
    scene = load_scene_toml(tmp_path / "s.toml")
    paths = scene.write(tmp_path / "out", check_steps=5)
    model = mujoco.MjModel.from_xml_path(str(paths["xml"]))
    assert model.nflex == 1 and model.nu == 3 and model.body("block").id > 0


def test_tet_mesh_sources_are_used_as_they_are(tmp_path, cube):
    """A finished .msh (e.g. ``mesh --for-sim`` output) is placed without remeshing; inverted order is flipped."""
    from nvmg_warp.export import export
    from nvmg_warp.export.scene import load_tet_body
    from nvmg_warp.mesh import TetMesh

    export(TetMesh(cube.points, cube.tets, cube.surface_faces), tmp_path / "c.msh", "gmsh")
    export(TetMesh(cube.points * 100.0, cube.tets[:, [0, 2, 1, 3]], None), tmp_path / "flipped_cm.vtu", "vtu")
    spec = tmp_path / "s.toml"
    spec.write_text('[[soft]]\nsource = "c.msh"\n[[soft]]\nsource = "flipped_cm.vtu"\nscale = 0.01\n'
                    'pos = [0.1, 0, 0]\n')
    scene = load_scene_toml(spec)
    assert [len(s.tets) for s in scene.soft] == [cube.tet_count, cube.tet_count]
    np.testing.assert_allclose(np.ptp(scene.soft[1].points, axis=0), np.ptp(cube.points, axis=0), rtol=1e-12)
    model = mujoco.MjModel.from_xml_path(str(scene.write(tmp_path / "out")["xml"]))
    assert model.nflex == 2
    spec.write_text('[[soft]]\nsource = "c.msh"\ntarget_tets = 100\n')
    with pytest.raises(SceneError, match="target_tets: a tet mesh source is used as it is"):
        load_scene_toml(spec)
    with pytest.raises(NvmgError, match="no such file"):
        load_tet_body(tmp_path / "none.msh")

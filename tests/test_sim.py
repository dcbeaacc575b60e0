"""Simulation checks: bodies we write load in MuJoCo, rest on the floor without inverting a tet."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nvmg_warp.errors import InvalidMeshError, InvertedTetError
from nvmg_warp.export.bundle import write_sim_outputs
from nvmg_warp.export.mujoco_check import check_in_mujoco
from nvmg_warp.mesh import signed_volumes
from nvmg_warp.pipeline import fit_tet_budget, generate_sim_body, load_source
from nvmg_warp.sim import SimBody
from nvmg_warp.tetra import voxels_to_tets
from nvmg_warp.topology import prepare_sim_mesh, weld_vertices
from nvmg_warp.voxelize import VoxelGrid

mujoco = pytest.importorskip("mujoco")

#: Rest volume must stay within this fraction of the exported volume (measured: < 0.5 % sag at defaults).
VOLUME_TOL = 0.03


def _box_grid(n=(4, 4, 3), pitch=0.02) -> VoxelGrid:
    occ = np.zeros(tuple(k + 2 for k in n), dtype=bool)
    occ[1:-1, 1:-1, 1:-1] = True
    return VoxelGrid(occ, np.zeros(3), pitch)


@pytest.fixture(scope="module")
def box_body() -> SimBody:
    """288-tet voxel box, 8 x 8 x 6 cm (no deformation: fast and exact)."""
    return generate_sim_body(_box_grid(), resolution=6, deform=False, check=False, name="box")


@pytest.fixture(scope="module")
def sphere_body() -> SimBody:
    """A deformed (NVMG pipeline) sphere of 0.1 m, a few hundred tets."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    return generate_sim_body(s, target_tets=400, device="cpu", name="sphere")


def _assert_sim_ok(rep: dict, body: SimBody):
    assert rep["loaded"], rep["error"]
    assert rep["stiffness_finite"]
    assert rep["finite"], rep
    assert not any(rep["warnings"].values()), rep["warnings"]
    assert rep["inverted_tets_max"] == 0 and rep["min_volume_ratio"] > 0.2, rep
    assert rep["above_floor"] and rep["rest_height_m"] > -rep["radius_m"], rep
    assert rep["final_speed_m_s"] < 0.05, "body has not come to rest"
    assert abs(rep["rest_volume_ratio"] - 1) < 1e-9
    assert abs(rep["volume_ratio"] - 1) < VOLUME_TOL, rep
    assert rep["tet_count"] == body.tet_count


def test_box_scene_1000_steps(box_body):
    """The inline (direct) scene of a box: 1000 steps, finite, resting above the floor, no inversion."""
    rep = check_in_mujoco(box_body, steps=1000)
    _assert_sim_ok(rep, box_body)
    assert rep["rest_height_m"] < 0.02, "body did not fall to the floor"


def test_deformed_sphere_written_files_2000_steps(tmp_path, sphere_body):
    """Files from write_sim_outputs: NAME.xml loaded from disk (gmsh 4.1 file), 2000 steps, all checks.

    2000 steps (4 s): the dropped sphere rolls on its facets for a while with the flex contact winning by
    priority. Saint Venant-Kirchhoff (the default until session 6): 0.022 m/s at step 1000, 0.0001 at 1500;
    Stable Neo-Hookean (the default now): 0.139 at 1000, 0.076 at 1500, 0.004 at 2000 (MuJoCo 4.1.0).
    """
    assert sphere_body.meta["method"] == "nvmg"
    assert abs(sphere_body.tet_count - 400) <= 0.2 * 400
    paths = write_sim_outputs(sphere_body, tmp_path, "sphere", check_steps=2000)
    for key in ("msh", "xml", "body_xml", "vtu", "surface", "quality", "png"):
        assert paths[key].is_file() and paths[key].stat().st_size > 0, key
    q = json.loads(paths["quality"].read_text())
    _assert_sim_ok(q["sim"]["mujoco_check"], sphere_body)
    assert q["inverted_tets"] == 0 and q["tet_count"] == sphere_body.tet_count


def test_body_xml_includable(tmp_path, box_body):
    """NAME.body.xml is included into a user's own scene and compiles; two copies don't clash by name."""
    paths = write_sim_outputs(box_body, tmp_path, "box", preview=False)
    user = tmp_path / "user.xml"
    user.write_text('<mujoco><option integrator="discrete" solver="CG" iterations="500"/>'
                    '<worldbody><geom type="plane" size="1 1 .1"/></worldbody>'
                    f'<include file="{paths["body_xml"].name}"/></mujoco>')
    model = mujoco.MjModel.from_xml_path(str(user))
    assert model.nflex == 1 and int(model.flex_elemnum[0]) == box_body.tet_count


def test_sliver_refused():
    """A tet flattened below the volume floor raises InvertedTetError naming it."""
    tpl = voxels_to_tets(_box_grid((2, 2, 2)))
    p = tpl.mesh.points.copy()
    t = tpl.mesh.tets
    vol = signed_volumes(p, t)
    # move one boundary corner vertex onto the plane of its tet's opposite face -> zero volume
    corner = int(np.argmin(p.sum(1)))
    k = int(np.flatnonzero((t == corner).any(1))[0])
    others = [v for v in t[k] if v != corner]
    a, b, c = p[others]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    p[corner] -= np.dot(p[corner] - a, n) * n * (1 - 1e-6)
    with pytest.raises(InvertedTetError) as exc:
        prepare_sim_mesh(p, t)
    assert k in exc.value.indices
    assert "floor" in str(exc.value)
    # the floor is stated relative to the mean volume: with a tiny ratio the same mesh passes
    prepare_sim_mesh(tpl.mesh.points, t, min_volume_ratio=0.5)
    assert vol.min() > 0


def test_inverted_refused():
    """A mirrored tet is refused."""
    tpl = voxels_to_tets(_box_grid((2, 1, 1)))
    t = tpl.mesh.tets.copy()
    t[0] = t[0, [1, 0, 2, 3]]
    with pytest.raises(InvertedTetError, match="inverted"):
        prepare_sim_mesh(tpl.mesh.points, t)


def test_duplicate_vertices_welded():
    """Vertices duplicated per tet (a 'tet soup') are welded back to a conforming mesh."""
    tpl = voxels_to_tets(_box_grid((2, 2, 2)))
    soup_p = tpl.mesh.points[tpl.mesh.tets.ravel()]
    soup_t = np.arange(len(soup_p)).reshape(-1, 4)
    mesh, info = prepare_sim_mesh(soup_p, soup_t)
    assert mesh.vertex_count == tpl.mesh.vertex_count
    assert info["welded_vertices"] == len(soup_p) - tpl.mesh.vertex_count
    assert info["components"] == 1
    p2, t2, _, merged = weld_vertices(tpl.mesh.points, tpl.mesh.tets)
    assert merged == 0 and len(p2) == tpl.mesh.vertex_count


def test_disconnected_parts():
    """Two separate blocks: the larger is kept (or refused with keep_largest=False)."""
    occ = np.zeros((8, 4, 4), dtype=bool)
    occ[1:4, 1:3, 1:3] = True
    occ[5:6, 1:2, 1:2] = True
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), 0.01))
    mesh, info = prepare_sim_mesh(tpl.mesh.points, tpl.mesh.tets)
    assert info["components"] == 2 and info["dropped_tets"] == 6 and mesh.tet_count == 6 * 12
    with pytest.raises(InvalidMeshError, match="parts"):
        prepare_sim_mesh(tpl.mesh.points, tpl.mesh.tets, keep_largest=False)


def test_fit_tet_budget_within_10_percent():
    """A continuous cell size meets every budget within +-10 % (surfaces and voxel grids), even where
    integer resolutions jump past it."""
    import trimesh

    s = trimesh.creation.box(extents=(1.0, 0.6, 0.4))
    for target in (300, 1000, 3000):
        fit = fit_tet_budget(load_source((s.vertices, s.faces)), target, device="cpu")
        assert abs(fit["tet_count"] - target) <= 0.1 * target, (target, fit["tried"])
    # a cube's count jumps in whole layers (162 -> 384 at 300): the grid shift lands between them
    c = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    for target in (100, 300):
        fit = fit_tet_budget(load_source((c.vertices, c.faces)), target, device="cpu")
        assert abs(fit["tet_count"] - target) <= 0.1 * target, (target, fit["tried"])
    for target in (700, 1500):
        fit = fit_tet_budget(load_source(np.ones((10, 10, 10), bool)), target)
        assert abs(fit["tet_count"] - target) <= 0.1 * target, (target, fit["tried"])


def test_sources_and_scale(tmp_path):
    """Path, (V, F) pair, bool array and scale/size/mass options; SimBody converts to meshio and MJCF."""
    import trimesh

    box = trimesh.creation.box(extents=(100.0, 60.0, 40.0))  # millimetres
    f = tmp_path / "box.obj"
    box.export(f)
    b = generate_sim_body(f, resolution=8, scale=1e-3, deform=False, mass=0.3)
    ext = b.points.max(0) - b.points.min(0)
    assert 0.09 < ext.max() < 0.11
    assert b.mass == pytest.approx(0.3)
    assert b.name == "box"
    b2 = generate_sim_body((box.vertices, box.faces), resolution=8, size=0.2, deform=False, check=False)
    assert np.ptp(b2.points, axis=0).max() == pytest.approx(0.2)
    occ = np.zeros((6, 6, 6), bool)
    occ[1:5, 1:5, 1:3] = True
    b3 = generate_sim_body(occ, resolution=6, scale=0.1, deform=False)
    assert b3.tet_count == 6 * 32
    m = b3.to_meshio()
    assert {c.type for c in m.cells} == {"tetra", "triangle"}
    body_xml = b3.to_mjcf(scene=False)
    # the include-able body carries the one option its flex needs (tests/test_physics.py: default options)
    assert "<flexcomp" in body_xml and '<option integrator="discrete"' in body_xml and "<floor" not in body_xml
    with pytest.raises(InvalidMeshError):
        generate_sim_body(tmp_path / "missing.obj")


def test_sliver_makes_mujoco_stiffness_nan():
    """The fact behind the volume floor: MuJoCo loads a zero-volume tet silently with NaN stiffness."""
    tpl = voxels_to_tets(_box_grid((1, 1, 1)))
    p = tpl.mesh.points.copy()
    t = tpl.mesh.tets
    extra = np.array([[0.0, 0.0, 0.0]])  # a flat tet on three collinear-ish points + one coplanar
    p = np.vstack([p, p[t[0, :3]].mean(0, keepdims=True) + extra])
    t = np.vstack([t, [[t[0, 0], t[0, 1], t[0, 2], len(p) - 1]]])
    body = SimBody(p, t, tpl.surface_faces)
    model = mujoco.MjModel.from_xml_string(body.to_mjcf())
    assert not np.isfinite(model.flex_stiffness).all()
    rep = check_in_mujoco(body, steps=5)
    assert rep["loaded"] and not rep["stiffness_finite"] and not rep["ok"]


@pytest.mark.parametrize("name", ["tray_tray_textured", "teddy2_VHACD_CHs", "racecar_meshes_cone"])
def test_tet_budget_holds_for_the_close_fit_body(data_dir, name):
    """The close fit peels boundary tets (half of a thin tray's): the budget counts the peeled template,
    and a body whose fit fell back to the plain stage is remeshed at the plain budget."""
    for target in (1000, 3000):
        b = generate_sim_body(data_dir / f"{name}.obj", target_tets=target, scale=0.1, check=False)
        assert abs(b.tet_count - target) <= 0.1 * target, (name, target, b.tet_count, b.meta)

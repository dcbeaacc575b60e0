"""Issue 11 item 3 (session 6): the default material keeps tets from inverting where we load the body.

MuJoCo's MJCF flex is Saint Venant-Kirchhoff (SVK), whose energy depends on the Green strain
(F^T F - I) / 2 alone: a tet mirrored through one of its faces (det F = -1) has zero energy and feels no
force, so a tip pushed through its base stays inverted at rest (the ``dm_dog_skin`` drop of the sim table:
one tip tet ends at -1.00 of its volume). MuJoCo's Stable Neo-Hookean (SNH, mjSpec only) has a volume
term that pushes it back. ``FlexMaterial()`` now asks for SNH (full dofs); the body files carry the
request and :func:`nvmg_warp.export.mjcf.load_model` carries it out.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from nvmg_warp.export.mjcf import (  # noqa: E402
    ELASTIC3D_TEXT,
    FlexMaterial,
    SceneOptions,
    body_mjcf,
    load_model,
    scene_mjcf,
)
from nvmg_warp.export.mujoco_check import flex_elements  # noqa: E402
from nvmg_warp.mesh import signed_volumes  # noqa: E402

TET = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, 0.01]])


def _pushed_through(material: FlexMaterial, frac: float, steps: int = 500):
    """One free 1 cm tet (0.1 kg, no gravity) whose first vertex starts ``frac`` of the way to its mirror
    image through the opposite face (frac 1: the mirrored tet). Returns (volume ratio at the start, force on
    the vertex at the start [N], volume ratio after ``steps`` steps, MuJoCo warnings)."""
    xml = scene_mjcf("tet", TET, np.array([[0, 1, 2, 3]]), material=material.with_(mass=0.1),
                     options=SceneOptions(gravity=(0.0, 0.0, 0.0)), pos=(0.0, 0.0, 0.5))
    model = load_model(xml=xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    elems = flex_elements(model)
    x0 = data.flexvert_xpos.copy()
    vol0 = signed_volumes(x0, elems)
    a, b, c, d = elems[0]
    n = np.cross(x0[c] - x0[b], x0[d] - x0[b])
    n /= np.linalg.norm(n)
    mirror = x0[a] - 2.0 * np.dot(x0[a] - x0[b], n) * n
    adr = model.jnt_qposadr[model.body_jntadr[model.flex_vertbodyid[a]]]
    data.qpos[adr: adr + 3] = frac * (mirror - x0[a])  # the vertex's slide joints: displacement from rest
    mujoco.mj_forward(model, data)
    start = float((signed_volumes(data.flexvert_xpos, elems) / vol0).min())
    force = float(np.linalg.norm(data.qfrc_passive[adr: adr + 3]))
    for _ in range(steps):
        mujoco.mj_step(model, data)
    end = float((signed_volumes(data.flexvert_xpos, elems) / vol0).min())
    warnings = sum(int(w.number) for w in data.warning)
    return start, force, end, warnings


def test_svk_keeps_a_mirrored_tet_snh_restores_it():
    """The mechanism behind the drop inversion: under SVK a mirrored tet is a rest state (no force) and a tet
    pushed 60 % of the way through falls into it; under SNH both come back to a positive volume."""
    svk, snh = FlexMaterial(elastic3d=0), FlexMaterial(elastic3d=1)
    start, f_svk, end, warn = _pushed_through(svk, 1.0)
    assert start == pytest.approx(-1.0, abs=1e-6)
    assert f_svk < 1e-9 and end < -0.99 and warn == 0  # SVK: the mirror image has zero energy
    _, f_snh, end, warn = _pushed_through(snh, 1.0)
    assert f_snh > 1.0 and end > 0.5 and warn == 0
    start, _, end, warn = _pushed_through(svk, 0.6)
    assert start == pytest.approx(-0.2, abs=1e-6) and end < -0.99 and warn == 0  # past J = 0 SVK snaps to the mirror
    _, _, end, warn = _pushed_through(snh, 0.6)
    assert end > 0.5 and warn == 0


def test_default_material_is_stable_neo_hookean_where_we_load():
    """FlexMaterial() asks for SNH (full dofs) in the scene and the body file; load_model gives it, a plain
    MjModel.from_xml_string gives SVK (the file's comment says so); interpolated dofs default to SVK."""
    from nvmg_warp.export.physics_check import box_tets

    mat = FlexMaterial().validate()
    assert mat.elastic3d is None and mat.material_model == 1
    assert FlexMaterial(dof="trilinear").validate().material_model == 0  # MuJoCo refuses SNH there
    assert FlexMaterial(elastic3d=0).material_model == 0
    with pytest.raises(ValueError, match="elastic3d"):
        FlexMaterial(elastic3d=1, dof="quadratic").validate()
    with pytest.raises(ValueError, match="elastic3d"):
        FlexMaterial(elastic3d=True).validate()
    p, t = box_tets((2, 2, 2), 0.02)
    scene = scene_mjcf("cube", p, t)
    body = body_mjcf("cube", p, t)
    for text in (scene, body):
        assert ET.fromstring(text).find(f"custom/text[@name='{ELASTIC3D_TEXT}cube']").get("data") == "1"
    assert "MjModel.from_xml_path simulates Saint Venant-Kirchhoff" in body
    assert ELASTIC3D_TEXT not in scene_mjcf("cube", p, t, material=FlexMaterial(elastic3d=0))
    assert ELASTIC3D_TEXT not in scene_mjcf("cube", p, t, material=FlexMaterial(dof="trilinear"))

    def force(model):  # passive force at a 40 % squash: SNH and SVK differ there
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        x0 = data.flexvert_xpos.copy()
        data.qpos[2::3] = -0.4 * (x0[:, 2] - x0[:, 2].min())
        mujoco.mj_forward(model, data)
        return data.qfrc_passive.copy()

    f_default = force(load_model(xml=scene))
    f_snh = force(load_model(xml=scene_mjcf("cube", p, t, material=FlexMaterial(elastic3d=1))))
    f_svk = force(load_model(xml=scene_mjcf("cube", p, t, material=FlexMaterial(elastic3d=0))))
    f_plain = force(mujoco.MjModel.from_xml_string(scene))
    np.testing.assert_allclose(f_default, f_snh, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f_plain, f_svk, rtol=1e-9, atol=1e-12)
    assert np.abs(f_snh - f_svk).max() > 0.05 * np.abs(f_svk).max()

"""Physics checks of a flexcomp soft body in MuJoCo: a plate pressing it, compression, a cantilever.

Used by ``benchmarks/press.py``, ``benchmarks/stiffness.py`` and ``tests/test_physics.py``.

Every check builds a complete scene with :func:`nvmg_warp.export.mjcf.scene_mjcf`, so the flexcomp is
exactly the one the body files carry (contact, material, time step from
:func:`nvmg_warp.export.mjcf.contact_for_body`).
"""

from __future__ import annotations

import time
import xml.etree.ElementTree as ET

import numpy as np

from nvmg_warp.errors import NvmgError
from nvmg_warp.mesh import signed_volumes

from .mjcf import FlexMaterial, SceneOptions, _fmt, _vec, contact_for_body, scene_mjcf

__all__ = ["press_force", "press_mjcf", "run_press", "run_compression", "run_cantilever", "box_tets", "GRAVITY"]

GRAVITY = 9.81


def _mujoco():
    try:
        import mujoco
    except ModuleNotFoundError as exc:
        raise NvmgError("the physics checks need the mujoco package: pip install 'nvmg-warp[mujoco]'") from exc
    return mujoco


def _elements(model, flex_id: int = 0) -> np.ndarray:
    adr = int(model.flex_elemdataadr[flex_id])
    n = int(model.flex_elemnum[flex_id])
    return model.flex_elem[adr: adr + 4 * n].reshape(n, 4).astype(np.int64) + int(model.flex_vertadr[flex_id])


def _compile(xml: str, elastic3d: int = 0):
    """Compile MJCF text into a model.

    ``elastic3d=1`` switches every 3D flex to MuJoCo's experimental Stable Neo-Hookean model
    (``mjsFlex.elastic3d``, reachable through mjSpec only, not MJCF).
    """
    mujoco = _mujoco()
    if not elastic3d:
        from .mjcf import load_model

        return load_model(xml=xml)  # honours a body's own Stable Neo-Hookean request
    spec = mujoco.MjSpec.from_string(xml)
    for flex in spec.flexes:
        flex.elastic3d = int(elastic3d)
    return spec.compile()


def _mass(points, tets, mat: FlexMaterial) -> float:
    return float(mat.mass if mat.mass is not None else mat.density * signed_volumes(points, tets).sum())


def press_force(mass: float) -> float:
    """Force limit [N] of the light gripper of issue 11: ``max(3 body weights, 5 N)``."""
    return float(max(3.0 * mass * GRAVITY, 5.0))


def press_mjcf(name: str, points: np.ndarray, tets: np.ndarray, *, material: FlexMaterial | None = None,
               options: SceneOptions | None = None, force: float | None = None, gap: float = 0.05,
               approach_time: float = 0.15, plate_mass: float | None = None) -> tuple[str, dict]:
    """A scene with the body resting on the floor and a rigid plate above it on a vertical slide.

    The plate (a box 1.5x the body's footprint, 20 % of its height thick, gravity-compensated) is driven
    by a position actuator whose target starts ``gap * height`` above the body and moves down through the
    floor in ``approach_time`` s, so the actuator force saturates at ``force`` (default
    :func:`press_force`) and the plate keeps pressing with that force.

    Args:
        name: Flexcomp name.
        points: Rest vertex positions [m], (V,3) float64.
        tets: (T,4) int.
        material: Material (``None``: defaults).
        options: Scene options (``None``: defaults, with the time step of
            :func:`~nvmg_warp.export.mjcf.contact_for_body`).
        force: Actuator force limit [N].
        gap: Initial gap between body top and plate as a fraction of the body height.
        approach_time: Time [s] for the actuator target to travel from the start to the floor.
        plate_mass: Plate mass [kg]; default the body's mass.

    Returns:
        ``(xml, info)``: MJCF text and a dict with ``height_m``, ``force_n``, ``mass_kg``,
        ``plate_half_thickness_m``.
    """
    mat = (material or FlexMaterial()).validate()
    p = np.asarray(points, dtype=np.float64)
    mass = _mass(p, tets, mat)
    f = press_force(mass) if force is None else float(force)
    lo, hi = p.min(0), p.max(0)
    ext = hi - lo
    h = float(ext[2])
    opt = options or SceneOptions(timestep=contact_for_body(p, tets, mat).timestep)
    from dataclasses import replace

    opt = replace(opt, drop_height=0.0)
    c = contact_for_body(p, tets, mat)
    radius = c.radius if mat.radius is None else mat.radius
    # body rests with its lowest point `radius` above the floor: top at h + 2 radius (contact surface)
    top = h + radius
    half_t = 0.1 * h
    half_xy = 0.75 * float(max(ext[0], ext[1]))
    z0 = top + radius + gap * h + half_t
    mp = mass if plate_mass is None else float(plate_mass)
    # stiff enough that a 5 % of height lag saturates the force; critically damped on the plate mass
    travel = z0 - half_t  # to the floor
    kp = f / (0.05 * h)
    damp = 2.0 * np.sqrt(kp * mp)
    plate = ET.Element("body", {"name": "plate", "pos": _vec([0, 0, z0]), "gravcomp": "1"})
    ET.SubElement(plate, "joint", {"name": "lift", "type": "slide", "axis": "0 0 1", "damping": _fmt(damp)})
    ET.SubElement(plate, "geom", {"name": "plate", "type": "box", "size": _vec([half_xy, half_xy, half_t]),
                                  "mass": _fmt(mp), "rgba": "0.6 0.6 0.65 0.5"})
    xml = scene_mjcf(name, p, tets, material=mat, options=opt, extra_bodies=[plate])
    root = ET.fromstring(xml)
    act = ET.SubElement(root, "actuator")
    ET.SubElement(act, "position", {"name": "press", "joint": "lift", "kp": _fmt(kp),
                                    "forcelimited": "true", "forcerange": _vec([-f, f]),
                                    "ctrllimited": "false"})
    ET.indent(root, space="  ")
    info = {"height_m": h, "force_n": f, "mass_kg": mass, "plate_half_thickness_m": half_t,
            "plate_half_size_m": half_xy,
            "plate_z0_m": z0, "travel_m": travel, "approach_time_s": approach_time, "timestep_s": opt.timestep,
            "radius_m": radius}
    return ET.tostring(root, encoding="unicode") + "\n", info


def run_press(points: np.ndarray, tets: np.ndarray, *, material: FlexMaterial | None = None,
              options: SceneOptions | None = None, duration: float = 0.5, name: str = "body",
              sample_every: int = 5, elastic3d: int = 0, **press_kwargs) -> dict:
    """Press the body with the plate of :func:`press_mjcf` for ``duration`` s and report.

    Returns:
        dict with ``passes`` (bool: finite, no vertex under the plate above its lower face by more
        than 2 % of the height, sinking into the floor less than 2 % of the height, no tet inverted),
        ``above_plate_frac`` (max over time of (highest vertex within the plate's footprint - plate
        face) / height; < 0 means below the plate: a part that buckles out from under the plate has
        not passed through it), ``above_plate_any_frac`` (the same over all vertices, the check
        before session 5), ``floor_sink_frac`` (max over time of -lowest vertex z / height),
        ``squeeze`` (1 - final vertical extent / rest extent), ``min_volume_ratio``,
        ``inverted_tets_max``, ``finite``, ``steps``, ``ms_per_step`` (wall), ``cpu_ms_per_step`` (this
        process's CPU time), ``solver_iterations_mean``, ``plate_force_n`` (final
        actuator force), ``warnings`` plus the :func:`press_mjcf` info.
    """
    mujoco = _mujoco()
    xml, info = press_mjcf(name, points, tets, material=material, options=options, **press_kwargs)
    model = _compile(xml, elastic3d)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    elems = _elements(model)
    x0 = data.flexvert_xpos.copy()
    vol0 = signed_volumes(x0, elems)
    h = info["height_m"]
    ext0 = float(np.ptp(x0[:, 2]))
    pid = model.body("plate").id
    half_t = info["plate_half_thickness_m"]
    steps = int(round(duration / model.opt.timestep))
    v = info["travel_m"] / info["approach_time_s"]
    above, above_all, sink, min_ratio, inv_max, finite = -np.inf, -np.inf, -np.inf, 1.0, 0, True
    half_xy = info["plate_half_size_m"]
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    niter = 0
    for i in range(steps):
        data.ctrl[0] = -v * data.time  # slide target relative to the start position
        mujoco.mj_step(model, data)
        niter += int(data.solver_niter[0])
        n = i + 1
        if n % sample_every == 0 or n == steps:
            x = data.flexvert_xpos
            if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
                finite = False
                break
            face = float(data.xpos[pid, 2]) - half_t
            above_all = max(above_all, (float(x[:, 2].max()) - face) / h)
            # only vertices under the plate can pass through it (a buckled part may lie beside it)
            px, py = float(data.xpos[pid, 0]), float(data.xpos[pid, 1])
            under = (np.abs(x[:, 0] - px) <= half_xy) & (np.abs(x[:, 1] - py) <= half_xy)
            if under.any():
                above = max(above, (float(x[under, 2].max()) - face) / h)
            sink = max(sink, -float(x[:, 2].min()) / h)
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = signed_volumes(x, elems) / vol0
            min_ratio = min(min_ratio, float(ratio.min()))
            inv_max = max(inv_max, int((ratio <= 0).sum()))
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    names = [k for k in dir(mujoco.mjtWarning) if k.startswith("mjWARN_")]
    warnings = {k[7:].lower(): int(data.warning[int(getattr(mujoco.mjtWarning, k))].number) for k in names}
    x = data.flexvert_xpos
    out = dict(info)
    out.update({
        "finite": bool(finite), "steps": n, "ms_per_step": 1e3 * dt / max(n, 1),
        "cpu_ms_per_step": 1e3 * cpu / max(n, 1),
        "solver_iterations_mean": niter / max(n, 1), "contacts_final": int(data.ncon),
        "above_plate_frac": float(above), "above_plate_any_frac": float(above_all),
        "floor_sink_frac": float(sink),
        "squeeze": float(1.0 - np.ptp(x[:, 2]) / ext0) if finite else float("nan"),
        "min_volume_ratio": float(min_ratio), "inverted_tets_max": int(inv_max),
        "plate_force_n": float(-data.actuator_force[0]) if finite else float("nan"),
        "warnings": {k: c for k, c in warnings.items() if c},
    })
    out["passes"] = bool(finite and above <= 0.02 and sink < 0.02 and inv_max == 0)
    return out


def box_tets(cells: tuple[int, int, int], pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """A voxel box of ``cells`` (nx, ny, nz) cubes of side ``pitch`` [m], Kuhn-split into tets.

    Returns:
        ``(points (V,3) float64 [m] with the minimum corner at the origin, tets (T,4) int32)``.
    """
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import VoxelGrid

    occ = np.zeros(tuple(int(c) + 2 for c in cells), dtype=bool)
    occ[1:-1, 1:-1, 1:-1] = True
    tpl = voxels_to_tets(VoxelGrid(occ, np.zeros(3), float(pitch)))
    p = tpl.mesh.points - tpl.mesh.points.min(0)
    return p, np.asarray(tpl.mesh.tets)


def _tributary(points: np.ndarray, ids: np.ndarray, axes: tuple[int, int]) -> np.ndarray:
    """Weights (sum 1) of the grid vertices ``ids`` of a flat face: 1 inside, 1/2 on edges, 1/4 at corners."""
    w = np.ones(len(ids))
    for k in axes:
        c = points[ids, k]
        w *= np.where(np.isclose(c, c.min()) | np.isclose(c, c.max()), 0.5, 1.0)
    return w / w.sum()


def run_compression(*, cells: int = 4, side: float = 0.1, strain: float = 0.01, young: float = 1e6,
                    poisson: float = 0.3, duration: float = 0.4, timestep: float = 0.002, dof: str = "full",
                    cellcount: tuple[int, int, int] | None = None) -> dict:
    """Uniaxial compression of a meshed cube against linear elasticity.

    The cube (``cells`` voxels a side, 6 Kuhn tets each) stands on a frictionless floor with gravity
    off; its top face carries a dead load ``strain * young * side^2`` [N] spread over the top vertices by
    tributary area and ramped up over the first third of ``duration``. Uniaxial stress
    ``sigma = strain * young`` gives the analytic axial strain ``strain`` and lateral strain
    ``poisson * strain``. Strains are measured between vertex layers (top minus bottom mean z, side
    minus side mean x), so floor penetration does not enter. ``dof`` / ``cellcount``: the flex
    parametrisation (:class:`~nvmg_warp.export.mjcf.FlexMaterial`), to measure the reduced ones.

    Returns:
        dict with ``axial_strain``, ``axial_analytic``, ``axial_ratio`` (measured / analytic),
        ``lateral_strain``, ``lateral_analytic``, ``tets``, ``finite``.
    """
    mujoco = _mujoco()
    p, t = box_tets((cells, cells, cells), side / cells)
    # overdamped Rayleigh damping (beta * omega_1 >> 2) settles every mode in a few beta
    mat = FlexMaterial(young=young, poisson=poisson, damping=0.02, density=1000.0, condim=1, friction=0.0,
                       dof=dof, cellcount=cellcount)
    xml = scene_mjcf("cube", p, t, material=mat,
                     options=SceneOptions(gravity=(0.0, 0.0, 0.0), timestep=timestep, drop_height=0.0))
    root = ET.fromstring(xml)
    root.find(".//geom[@name='floor']").set("condim", "1")  # frictionless: the base may spread
    model = _compile(ET.tostring(root, encoding="unicode"))  # the body's material (SNH by default)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    vb = model.flex_vertbodyid.copy()
    top = np.flatnonzero(np.isclose(p[:, 2], side))
    bot = np.flatnonzero(np.isclose(p[:, 2], 0.0))
    right = np.flatnonzero(np.isclose(p[:, 0], side))
    left = np.flatnonzero(np.isclose(p[:, 0], 0.0))
    load = strain * young * side * side * _tributary(p, top, (0, 1))
    steps = int(round(duration / model.opt.timestep))
    for i in range(steps):
        data.xfrc_applied[vb[top], 2] = -load * min(1.0, 3.0 * (i + 1) / steps)
        mujoco.mj_step(model, data)
    x = data.flexvert_xpos
    h = x[top, 2].mean() - x[bot, 2].mean()
    w = x[right, 0].mean() - x[left, 0].mean()
    axial = (side - h) / side
    return {"axial_strain": float(axial), "axial_analytic": float(strain), "axial_ratio": float(axial / strain),
            "lateral_strain": float((w - side) / side), "lateral_analytic": float(poisson * strain),
            "tets": int(len(t)), "finite": bool(np.isfinite(x).all()), "young": young, "poisson": poisson,
            "dof": dof}


def run_cantilever(*, cells: int = 4, width: float = 0.02, aspect: int = 5, young: float = 1e6,
                   poisson: float = 0.3, density: float = 1000.0, duration: float = 0.4,
                   timestep: float = 0.002) -> dict:
    """A square cantilever clamped at x=0 sagging under its own weight, against beam theory.

    The beam is ``aspect * width`` long with ``cells`` voxels through its ``width`` (square section);
    every vertex of the root face is pinned (full dofs only: with the interpolated ones flexcomp's ``<pin
    id>`` names grid nodes, not vertices). Analytic tip deflection under the distributed weight
    ``w = density g width^2``: Euler-Bernoulli ``w L^4 / (8 E I)`` plus the Timoshenko shear term
    ``w L^2 / (2 kappa G A)`` (kappa 5/6).

    Returns:
        dict with ``tip_deflection_m`` (mean over the tip face), ``analytic_m`` (Timoshenko),
        ``euler_bernoulli_m``, ``ratio`` (measured / analytic), ``tets``, ``finite``.
    """
    mujoco = _mujoco()
    p, t = box_tets((cells * aspect, cells, cells), width / cells)
    length = width * aspect
    mat = FlexMaterial(young=young, poisson=poisson, damping=0.05, density=density)
    xml = scene_mjcf("beam", p, t, material=mat, options=SceneOptions(timestep=timestep), pos=(0.0, 0.0, 1.0))
    root = ET.fromstring(xml)
    fc = root.find(".//flexcomp")
    ET.SubElement(fc, "pin", {"id": " ".join(str(int(i)) for i in np.flatnonzero(np.isclose(p[:, 0], 0.0)))})
    model = _compile(ET.tostring(root, encoding="unicode"))  # the body's material (SNH by default)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    x0 = data.flexvert_xpos.copy()
    tip = np.flatnonzero(np.isclose(p[:, 0], length))
    for _ in range(int(round(duration / model.opt.timestep))):
        mujoco.mj_step(model, data)
    x = data.flexvert_xpos
    delta = -float((x[tip, 2] - x0[tip, 2]).mean())
    g = float(np.linalg.norm(model.opt.gravity))
    area, inertia = width * width, width ** 4 / 12.0
    w = density * g * area
    shear = young / (2 * (1 + poisson))
    eb = w * length ** 4 / (8 * young * inertia)
    timo = eb + w * length ** 2 / (2 * (5.0 / 6.0) * shear * area)
    return {"tip_deflection_m": delta, "analytic_m": timo, "euler_bernoulli_m": eb, "ratio": delta / timo,
            "tets": int(len(t)), "cells_through_width": int(cells), "finite": bool(np.isfinite(x).all())}

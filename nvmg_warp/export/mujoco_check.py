"""The MuJoCo check of an exported soft body: compile the MJCF, step it, report what happened.

Loads exactly the files that were written (``xml_path``), so what is checked is what the user gets.
"""

from __future__ import annotations

import os
import time

import numpy as np

from nvmg_warp.errors import ExportError
from nvmg_warp.mesh import signed_volumes

from .mjcf import SceneOptions

__all__ = ["COMPILE_CHECK_STEPS", "check_in_mujoco", "compile_check", "flex_elements"]


def _mujoco():
    import mujoco  # a core dependency

    return mujoco


def flex_elements(model, flex_id: int = 0) -> np.ndarray:
    """Tets of flex ``flex_id`` as indices into ``data.flexvert_xpos``, (T, 4) int64."""
    adr = int(model.flex_elemdataadr[flex_id])
    n = int(model.flex_elemnum[flex_id])
    vadr = int(model.flex_vertadr[flex_id])
    return model.flex_elem[adr: adr + 4 * n].reshape(n, 4).astype(np.int64) + vadr


def check_in_mujoco(body, *, steps: int = 1000, xml: str | None = None, xml_path: str | os.PathLike | None = None,
                    options: SceneOptions | None = None, sample_every: int = 10, flex_id: int = 0) -> dict:
    """Compile the body's scene with MuJoCo, step it under gravity and report what happened.

    Args:
        body: A :class:`SimBody` (its :meth:`~SimBody.to_mjcf` scene is used) or ``None`` with
            ``xml``/``xml_path``.
        steps: Number of ``mj_step`` calls.
        xml: MJCF text to load instead of the body's scene.
        xml_path: MJCF file to load instead (relative .msh references resolve beside it).
        options: Scene options when the scene is built from ``body``.
        sample_every: Tet volumes are checked every this many steps (and at the end).
        flex_id: Which flex of the model to watch.

    Returns:
        dict with ``loaded`` (bool), ``error`` (str | None), ``stiffness_finite``, ``steps``,
        ``finite`` (qpos/qvel finite throughout), ``warnings`` (name -> count), ``rest_height_m``
        (lowest vertex z at the end), ``com_height_m``, ``above_floor`` (lowest vertex > -radius),
        ``min_volume_ratio`` (min over samples and tets of current / rest signed volume),
        ``inverted_tets_max``, ``volume_ratio`` (final total / exported volume),
        ``rest_volume_ratio`` (t=0 total MuJoCo volume / exported volume), ``final_speed_m_s``
        (max vertex speed at the end), ``time_per_step_ms`` (wall), ``cpu_per_step_ms`` (this process's CPU
        time, includes the volume sampling), ``tet_count`` and ``ok`` (all of: loaded,
        finite, stiffness finite, no warnings, above floor, no inversion).
    """
    mujoco = _mujoco()
    out = {"loaded": False, "error": None, "steps": 0}
    try:
        from .mjcf import load_model

        if xml_path is not None:
            model = load_model(xml_path)
        else:
            model = load_model(xml=xml if xml is not None else body.to_mjcf(options=options))
    except ValueError as exc:
        out["error"] = str(exc).strip()
        out["ok"] = False
        return out
    out["loaded"] = True
    data = mujoco.MjData(model)
    out["stiffness_finite"] = bool(np.isfinite(model.flex_stiffness).all())
    elems = flex_elements(model, flex_id)
    out["tet_count"] = int(len(elems))
    mujoco.mj_forward(model, data)
    x0 = data.flexvert_xpos.copy()
    vol0 = signed_volumes(x0, elems)
    exported = abs(float(body.volume)) if body is not None else abs(float(vol0.sum()))
    # MuJoCo may store the elements with the opposite vertex order: compare magnitudes / ratios
    sign = 1.0 if vol0.sum() >= 0 else -1.0
    out["rest_volume_ratio"] = float(sign * vol0.sum() / exported) if exported > 0 else float("nan")
    radius = float(model.flex_radius[flex_id])
    min_ratio, inv_max, finite = 1.0, 0, True
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(int(steps)):
        mujoco.mj_step(model, data)
        last = i == steps - 1
        if (i + 1) % sample_every == 0 or last:
            if not (np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all()):
                finite = False
                out["steps"] = i + 1
                break
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = signed_volumes(data.flexvert_xpos, elems) / vol0
            min_ratio = min(min_ratio, float(ratio.min()))
            inv_max = max(inv_max, int((ratio <= 0).sum()))
    else:
        out["steps"] = int(steps)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    names = [n for n in dir(mujoco.mjtWarning) if n.startswith("mjWARN_")]
    warnings = {n[7:].lower(): int(data.warning[int(getattr(mujoco.mjtWarning, n))].number) for n in names}
    x = data.flexvert_xpos
    vadr, vnum = int(model.flex_vertadr[flex_id]), int(model.flex_vertnum[flex_id])
    xv = x[vadr: vadr + vnum]
    vel = np.zeros_like(xv)
    if finite:
        # vertex speed from the flex vertex bodies' velocity
        bodies = model.flex_vertbodyid[vadr: vadr + vnum]
        cvel = np.zeros((len(bodies), 6))
        for j, b in enumerate(bodies):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, int(b), cvel[j], 0)
        vel = cvel[:, 3:]
    out.update({
        "finite": bool(finite),
        "warnings": warnings,
        "rest_height_m": float(xv[:, 2].min()) if finite else float("nan"),
        "com_height_m": float(xv[:, 2].mean()) if finite else float("nan"),
        "radius_m": radius,
        "above_floor": bool(finite and xv[:, 2].min() > -radius),
        "min_volume_ratio": float(min_ratio) if finite else float("nan"),
        "inverted_tets_max": int(inv_max),
        "volume_ratio": float(sign * signed_volumes(x, elems).sum() / exported) if finite else float("nan"),
        "final_speed_m_s": float(np.linalg.norm(vel, axis=1).max()) if finite else float("nan"),
        "time_per_step_ms": 1e3 * dt / max(out["steps"], 1),
        # CPU time of this process: on a shared machine wall time counts other processes' load
        "cpu_per_step_ms": 1e3 * cpu / max(out["steps"], 1),
    })
    out["ok"] = bool(out["loaded"] and out["stiffness_finite"] and finite and not any(warnings.values())
                     and out["above_floor"] and inv_max == 0)
    return out


#: Steps of :func:`compile_check`: 0.02 s of the 5 cm drop at the scenes' 2 ms, so the body is still in free
#: fall (it lands after about 50 steps; ``check_steps`` / ``--check-steps N`` runs the drop through landing with
#: the floor and inversion criteria). Measured (session 8, a 600-tet ball, 200 steps each): of seven stiff or
#: nearly incompressible materials (E 1e8-1e12 Pa, nu up to 0.4999, no damping) the one MuJoCo could not step
#: failed at step 1 and the other six stayed finite for all 200, so 50 steps caught nothing 10 do not, and cost
#: 2.1 s more on a 15k-tet generated chair (42 ms a step).
COMPILE_CHECK_STEPS = 10


def compile_check(body, *, steps: int = COMPILE_CHECK_STEPS) -> dict:
    """Compile + a few steps; raise :class:`ExportError` if MuJoCo rejects or destabilises the body."""
    rep = check_in_mujoco(body, steps=steps, sample_every=max(1, steps // 5))
    if not rep["loaded"]:
        raise ExportError(f"MuJoCo rejects the body: {rep['error']}")
    if not rep["stiffness_finite"]:
        raise ExportError("MuJoCo computed non-finite flex stiffness (degenerate tets)")
    if not rep["finite"] or any(rep["warnings"].values()):
        raise ExportError(f"MuJoCo simulation unstable in {steps} steps: warnings {rep['warnings']}")
    return rep


"""Simulation-ready soft bodies: ``generate_sim_body()`` -> :class:`SimBody` -> MuJoCo / FEM files.

A :class:`SimBody` is a tet mesh that has passed the simulator checks MuJoCo 4.0 does not do itself
(issue 4): duplicate vertices welded (unwelded ones make the body fall apart silently), only the
largest face-connected part kept, every tet above a volume floor (slivers make ``flex_stiffness``
NaN and the body freezes or explodes silently; refused with :class:`InvertedTetError`), and, with
``check=True``, the flexcomp compiled with finite stiffness and stepped without MuJoCo warnings.

Units are SI: points in metres (``scale`` converts the input unit), density kg/m^3, Young's modulus Pa.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, ExportError, InvalidMeshError, InvertedTetError, NvmgError
from .export.mjcf import FlexMaterial, SceneOptions, body_mjcf, scene_mjcf
from .mesh import TET_FACES, TetMesh, boundary_faces, signed_volumes

__all__ = ["SimBody", "generate_sim_body", "write_sim_outputs", "check_in_mujoco", "prepare_sim_mesh",
           "resolution_for_target_tets", "weld_vertices", "tet_aspect_ratios", "DEFAULT_TARGET_TETS",
           "DEFAULT_MIN_VOLUME_RATIO"]

#: Tet count aimed at when neither ``resolution`` nor ``target_tets`` is given: MuJoCo steps a
#: 3k-tet body in about 5 ms on one CPU core.
DEFAULT_TARGET_TETS = 3000

#: Volume floor as a fraction of the mean tet volume: tets below it are refused as slivers.
DEFAULT_MIN_VOLUME_RATIO = 1e-3


# ----------------------------------------------------------------------------------------- geometry


def tet_aspect_ratios(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Tet aspect ratio ``h_max / (2 sqrt(6) r)``, (T,) float64: :func:`nvmg_warp.quality.tet_aspect_ratio`."""
    from .quality import tet_aspect_ratio

    return tet_aspect_ratio(points, tets)


def weld_vertices(points: np.ndarray, tets: np.ndarray, *, tol: float | None = None,
                  surface_faces: np.ndarray | None = None):
    """Merge vertices closer than ``tol`` (grid snapping) and drop unused vertices.

    Args:
        points: (V,3) float64 [m].
        tets: (T,4) int.
        tol: Merge distance [m]; default ``1e-9 *`` bounding-box diagonal.
        surface_faces: Optional (F,3) int remapped alongside.

    Returns:
        ``(points (V',3) f64, tets (T,4) int32, surface_faces (F,3) int32 | None, merged_count)``.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    if tol is None:
        tol = 1e-9 * max(float(np.linalg.norm(p.max(0) - p.min(0))), 1e-300)
    key = np.round((p - p.min(0)) / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    merged = len(p) - len(first)
    t = inv[t]
    f = None if surface_faces is None else inv[np.asarray(surface_faces, dtype=np.int64)]
    used, remap = np.unique(t.ravel(), return_inverse=True)
    new_p = p[first][used]
    lookup = np.full(len(first), -1, dtype=np.int64)
    lookup[used] = np.arange(len(used))
    t = remap.reshape(-1, 4)
    if f is not None:
        f = lookup[f]
        f = f[(f >= 0).all(axis=1)]
    return new_p, t.astype(np.int32), None if f is None else f.astype(np.int32), int(merged)


def _face_components(tets: np.ndarray) -> np.ndarray:
    """Label of the face-connected component of each tet, (T,) int64."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(tets, dtype=np.int64)
    faces = np.sort(t[:, TET_FACES].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(len(t)), 4)
    _, inv = np.unique(faces, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    inv_s, own_s = inv[order], owner[order]
    pair = inv_s[1:] == inv_s[:-1]
    a, b = own_s[:-1][pair], own_s[1:][pair]
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(t), len(t)))
    return connected_components(g, directed=False)[1]


def prepare_sim_mesh(points: np.ndarray, tets: np.ndarray, *, min_volume_ratio: float = DEFAULT_MIN_VOLUME_RATIO,
                     min_volume: float | None = None, keep_largest: bool = True) -> tuple[TetMesh, dict]:
    """Weld, keep the largest face-connected part, and refuse slivers: the MuJoCo-safe tet mesh.

    Args:
        points: (V,3) float64 [m].
        tets: (T,4) int, positively oriented.
        min_volume_ratio: Volume floor as a fraction of the mean tet volume.
        min_volume: Absolute volume floor [m^3]; overrides ``min_volume_ratio``.
        keep_largest: Drop face-disconnected parts other than the largest (by volume); parts joined
            only at an edge or a corner are separate parts (MuJoCo would simulate them as a hinge or
            ball joint). With ``False`` several parts raise :class:`InvalidMeshError`.

    Returns:
        ``(mesh, info)``: the mesh (surface faces = its boundary) and a dict with ``welded_vertices``,
        ``dropped_tets``, ``components``, ``volume_floor`` [m^3], ``min_volume`` [m^3].

    Raises:
        InvertedTetError: Tets with signed volume at or below the floor (``indices`` = offenders).
        InvalidMeshError: Empty mesh, or several parts with ``keep_largest=False``.
    """
    p, t, _, merged = weld_vertices(points, tets)
    if len(t) == 0:
        raise InvalidMeshError("mesh has no tetrahedra")
    vol = signed_volumes(p, t)
    mean = float(np.abs(vol).mean())
    floor = float(min_volume) if min_volume is not None else float(min_volume_ratio) * mean
    bad = np.flatnonzero(~(vol > floor))
    if bad.size:
        kind = "inverted" if (vol[bad] < 0).any() else "slivers"
        raise InvertedTetError(
            f"{bad.size} of {len(t)} tets are {kind}: signed volume <= floor {floor:.3g} m^3 "
            f"({min_volume_ratio:g} x mean volume {mean:.3g}); smallest {vol[bad].min():.3g} at tet {int(bad[0])}. "
            f"MuJoCo would compute NaN stiffness for them.", indices=bad)
    labels = _face_components(t)
    n_comp = int(labels.max()) + 1
    dropped = 0
    if n_comp > 1:
        if not keep_largest:
            raise InvalidMeshError(f"mesh has {n_comp} face-connected parts; MuJoCo would simulate edge/corner "
                                   "contacts as joints (pass keep_largest=True to keep the largest part)")
        comp_vol = np.bincount(labels, weights=vol)
        keep = labels == int(np.argmax(comp_vol))
        dropped = int((~keep).sum())
        p, t, _, _ = weld_vertices(p, t[keep])
        vol = vol[keep]
    mesh = TetMesh(p, t, boundary_faces(t))
    info = {"welded_vertices": merged, "components": n_comp, "dropped_tets": dropped,
            "volume_floor": floor, "min_volume": float(vol.min()), "mean_volume": float(vol.mean())}
    return mesh, info


def sim_quality(mesh: TetMesh, *, reference=None) -> dict:
    """Quality figures: counts, volumes, tet aspect ratio (min/mean/max), flipped tets.

    Merges :func:`nvmg_warp.quality.quality_report` when that module is available.
    """
    vol = mesh.volumes()
    ar = tet_aspect_ratios(mesh.points, mesh.tets)
    q = {"tet_count": mesh.tet_count, "vertex_count": mesh.vertex_count,
         "surface_face_count": int(len(mesh.surface_faces)) if mesh.surface_faces is not None else 0,
         "volume_m3": float(vol.sum()), "min_tet_volume_m3": float(vol.min()),
         "flipped_tets": int((vol <= 0).sum()),
         "tet_aspect_ratio_min": float(ar.min()), "tet_aspect_ratio_mean": float(ar[np.isfinite(ar)].mean()),
         "tet_aspect_ratio_max": float(ar.max()),
         "bbox_min_m": mesh.points.min(0).tolist(), "bbox_max_m": mesh.points.max(0).tolist()}
    try:
        from .quality import quality_report
    except ImportError:
        return q
    try:
        rep = quality_report(mesh, reference=reference).to_dict()
    except Exception as exc:  # noqa: BLE001 - the extra report is informative, never blocks export
        q["quality_report_error"] = f"{type(exc).__name__}: {exc}"
        return q
    q["report"] = rep
    return q


# ----------------------------------------------------------------------------------------- SimBody


@dataclass
class SimBody:
    """A simulation-ready soft body.

    Attributes:
        points: Rest vertex positions [m], shape (V,3), float64.
        tets: Tets, shape (T,4), int32, positively oriented, all above the volume floor.
        surface_faces: Outward boundary triangles, shape (F,3), int32 (indices into ``points``).
        quality: Quality figures (see :func:`sim_quality`) plus the preparation info.
        material: MuJoCo material and contact parameters.
        name: Name used for files and the flexcomp.
        meta: Provenance (source, resolution, method, timings).
    """

    points: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray
    quality: dict = field(default_factory=dict)
    material: FlexMaterial = field(default_factory=FlexMaterial)
    name: str = "body"
    meta: dict = field(default_factory=dict)

    @property
    def tet_count(self) -> int:
        """Number of tets."""
        return int(len(self.tets))

    @property
    def volume(self) -> float:
        """Total volume [m^3]."""
        return float(signed_volumes(self.points, self.tets).sum())

    @property
    def mass(self) -> float:
        """Total mass [kg] given to MuJoCo."""
        return float(self.material.mass if self.material.mass is not None else self.material.density * self.volume)

    def to_tetmesh(self) -> TetMesh:
        """The mesh as a :class:`TetMesh`."""
        return TetMesh(self.points, self.tets, self.surface_faces)

    def to_meshio(self, *, surface: bool = True):
        """A ``meshio.Mesh`` (``tetra`` + optionally boundary ``triangle`` block, physical groups)."""
        from .export.meshio_io import to_meshio

        return to_meshio(self.to_tetmesh(), surface=surface)

    def to_mjcf(self, *, scene: bool = True, msh_file: str | None = None,
                options: SceneOptions | None = None, pos=None) -> str:
        """MJCF text: a stand-alone scene (default) or the flexcomp alone.

        Args:
            scene: Scene with floor and light, or body only (for ``<include>``).
            msh_file: Reference this .msh (``type="gmsh"``) instead of inlining the mesh
                (``type="direct"``). Bodies above :data:`~nvmg_warp.export.mjcf.DIRECT_MAX_TETS` tets
                are still inlined when no file is given.
            options: Scene options (timestep, drop height).
            pos: Flexcomp position [m] (scene default: resting ``drop_height`` above the floor).
        """
        if scene:
            return scene_mjcf(self.name, self.points, self.tets, file=msh_file, material=self.material,
                              options=options, pos=pos)
        return body_mjcf(self.name, self.points, self.tets, file=msh_file, material=self.material,
                         pos=(0.0, 0.0, 0.0) if pos is None else pos)

    def save(self, directory: str | os.PathLike, name: str | None = None, **kwargs) -> dict[str, Path]:
        """Write all simulation outputs; see :func:`write_sim_outputs`."""
        return write_sim_outputs(self, directory, name, **kwargs)


# ----------------------------------------------------------------------------------------- MuJoCo


def _mujoco():
    try:
        import mujoco
    except ModuleNotFoundError as exc:
        raise NvmgError("the MuJoCo check needs the mujoco package: pip install 'nvmg-warp[mujoco]'") from exc
    return mujoco


def _flex_elements(model, flex_id: int = 0) -> np.ndarray:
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
        (max vertex speed at the end), ``time_per_step_ms``, ``tet_count`` and ``ok`` (all of: loaded,
        finite, stiffness finite, no warnings, above floor, no inversion).
    """
    mujoco = _mujoco()
    out = {"loaded": False, "error": None, "steps": 0}
    try:
        if xml_path is not None:
            model = mujoco.MjModel.from_xml_path(str(xml_path))
        else:
            model = mujoco.MjModel.from_xml_string(xml if xml is not None else body.to_mjcf(options=options))
    except ValueError as exc:
        out["error"] = str(exc).strip()
        out["ok"] = False
        return out
    out["loaded"] = True
    data = mujoco.MjData(model)
    out["stiffness_finite"] = bool(np.isfinite(model.flex_stiffness).all())
    elems = _flex_elements(model, flex_id)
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
    t0 = time.perf_counter()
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
    dt = time.perf_counter() - t0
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
    })
    out["ok"] = bool(out["loaded"] and out["stiffness_finite"] and finite and not any(warnings.values())
                     and out["above_floor"] and inv_max == 0)
    return out


def compile_check(body: SimBody, *, steps: int = 50) -> dict:
    """Compile + a few steps; raise :class:`ExportError` if MuJoCo rejects or destabilises the body."""
    rep = check_in_mujoco(body, steps=steps, sample_every=max(1, steps // 5))
    if not rep["loaded"]:
        raise ExportError(f"MuJoCo rejects the body: {rep['error']}")
    if not rep["stiffness_finite"]:
        raise ExportError("MuJoCo computed non-finite flex stiffness (degenerate tets)")
    if not rep["finite"] or any(rep["warnings"].values()):
        raise ExportError(f"MuJoCo simulation unstable in {steps} steps: warnings {rep['warnings']}")
    return rep


# ----------------------------------------------------------------------------------------- generation


def _grid_type():
    from .voxelize import VoxelGrid

    return VoxelGrid


def _as_grid(obj):
    VoxelGrid = _grid_type()
    if isinstance(obj, VoxelGrid):
        return obj
    occ = np.asarray(obj)
    if occ.ndim != 3:
        raise InvalidMeshError(f"voxel grid: expected a 3-D array, got shape {occ.shape}")
    return VoxelGrid.unit(occ.astype(bool))


def _resample_grid(grid, factor: float):
    """Nearest-neighbour resampling of a voxel grid by ``factor`` along every axis."""
    from scipy.ndimage import zoom

    VoxelGrid = _grid_type()
    occ = zoom(grid.occupancy.astype(np.float32), factor, order=0) > 0.5
    shape = np.array(grid.occupancy.shape)
    pitch = float(grid.pitch) * float(shape.max()) / float(max(occ.shape))
    return VoxelGrid(occ, np.asarray(grid.origin, dtype=np.float64), pitch)


def _tet_count_of_grid(grid) -> int:
    from .tetra import make_manifold

    return 6 * int(make_manifold(grid.occupancy).sum())


def resolution_for_target_tets(source, target_tets: int, *, tolerance: float = 0.2, device: str | None = None,
                               max_iter: int = 10, start: int | None = None) -> tuple[int, int]:
    """Voxel resolution whose Kuhn split gives a tet count within ``tolerance`` of ``target_tets``.

    The tet count is ``6 x`` filled voxels (after manifold cleaning) and grows like ``r^3``; a secant
    search on ``log(count)`` vs ``log(r)`` settles in 2-5 voxelizations.

    Args:
        source: ``(vertices, faces)`` of a surface, or a voxel grid (resampled by ``r / r0``).
        target_tets: Desired tet count (> 0).
        tolerance: Accepted relative error (0.2: within +-20%).
        device: Warp device for voxelization.
        max_iter: Most resolutions tried.
        start: First resolution tried (default from a surface-area heuristic: 16).

    Returns:
        ``(resolution, tet_count)``: the best resolution found and its tet count. For a voxel grid
        the resolution is the longest side of the resampled grid.

    Raises:
        NvmgError: No resolution in [4, 256] comes within the tolerance.
    """
    if not target_tets > 0:
        raise ValueError(f"target_tets must be > 0, got {target_tets}")
    is_grid = not (isinstance(source, tuple) and len(source) == 2)
    if is_grid:
        grid0 = _as_grid(source)
        r0 = int(max(grid0.occupancy.shape))

        def count(r: int) -> int:
            return _tet_count_of_grid(grid0 if r == r0 else _resample_grid(grid0, r / r0))
    else:
        from .voxelize import voxelize_mesh

        v, f = source

        def count(r: int) -> int:
            return _tet_count_of_grid(voxelize_mesh(v, f, r, device=device))
    seen: dict[int, int] = {}
    r = int(start or (r0 if is_grid else 16))
    for _ in range(max_iter):
        r = int(np.clip(r, 4, 256))
        if r in seen:
            break
        seen[r] = c = count(r)
        if abs(c - target_tets) <= 0.5 * tolerance * target_tets:
            break
        rs = sorted(seen)
        if len(rs) >= 2:
            # local exponent from the two tried resolutions closest to the target
            near = sorted(seen, key=lambda k: abs(np.log(max(seen[k], 1) / target_tets)))[:2]
            a, b = near
            ca, cb = max(seen[a], 1), max(seen[b], 1)
            k = np.log(cb / ca) / np.log(b / a) if a != b and cb != ca else 3.0
            k = float(np.clip(k, 1.0, 4.0))
            base = near[0]
            r_new = base * (target_tets / max(seen[base], 1)) ** (1.0 / k)
        else:
            r_new = r * (target_tets / max(c, 1)) ** (1.0 / 3.0)
        r_new = int(round(r_new))
        if r_new in seen:
            # try the neighbour on the right side
            r_new = r_new + (1 if seen[r_new] < target_tets else -1)
            if r_new in seen:
                break
        r = r_new
    best = min(seen, key=lambda k: abs(seen[k] - target_tets))
    if abs(seen[best] - target_tets) > tolerance * target_tets:
        raise NvmgError(f"no voxel resolution gives {target_tets} tets within {tolerance:.0%} "
                        f"(tried {dict(sorted(seen.items()))})")
    return best, seen[best]


def _load_source(source):
    """Normalize a source into ('surface', (v, f), name) or ('grid', VoxelGrid, name)."""
    VoxelGrid = _grid_type()
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if p.is_file():
            if p.suffix.lower() in (".npy", ".binvox"):
                from .voxelize import load_voxels

                return "grid", load_voxels(p), p.stem
            from .surface import load_surface

            return "surface", load_surface(p), p.stem
        if isinstance(source, str) and os.sep not in source and "." not in source:
            try:
                from .generate import generate_voxels
            except ImportError as exc:
                raise InvalidMeshError(f"{source!r} is not a file, and category generation "
                                       "(nvmg_warp.generate) is not available") from exc
            grids = generate_voxels(source, 1, seed=0)
            g = grids[0] if isinstance(grids, (list, tuple)) else grids
            if not isinstance(g, VoxelGrid):
                g = _as_grid(np.asarray(g)[0] if np.asarray(g).ndim == 4 else g)
            return "grid", g, source
        raise InvalidMeshError(f"{source}: no such file")
    if isinstance(source, VoxelGrid):
        return "grid", source, "voxels"
    if isinstance(source, np.ndarray) and source.ndim == 3:
        return "grid", _as_grid(source), "voxels"
    if hasattr(source, "vertices") and hasattr(source, "faces"):  # trimesh.Trimesh
        return "surface", (np.asarray(source.vertices, dtype=np.float64), np.asarray(source.faces)), "mesh"
    if isinstance(source, (tuple, list)) and len(source) == 2:
        return "surface", (np.asarray(source[0], dtype=np.float64), np.asarray(source[1])), "mesh"
    raise InvalidMeshError(f"unsupported source of type {type(source).__name__}: expected a mesh path, "
                           "trimesh.Trimesh, (vertices, faces), voxel grid or category name")


def _mesh_it(kind: str, data, resolution: int, *, device, seed, config, deform: bool, closest: str = "smooth",
             closest_rotation=None):
    """Tet mesh of the source at ``resolution``; returns (points, tets, method, report-or-None, timings)."""
    if deform:
        try:
            from . import pipeline
        except ImportError:
            pipeline = None
        if pipeline is not None:
            if kind == "surface":
                res = pipeline.mesh_surface(data[0], data[1], resolution=resolution, config=config,
                                            device=device, seed=seed, quality=False)
            else:
                res = pipeline.mesh_voxels(data, config=config, device=device, seed=seed, quality=False,
                                           closest=closest, closest_rotation=closest_rotation)
            return res.mesh.points, res.mesh.tets, "nvmg", getattr(res, "report", None), dict(res.timings)
    from .tetra import voxels_to_tets

    t0 = time.perf_counter()
    if kind == "surface":
        from .voxelize import voxelize_mesh

        grid = voxelize_mesh(data[0], data[1], resolution, device=device)
    else:
        grid = data
    tpl = voxels_to_tets(grid)
    return tpl.mesh.points, tpl.mesh.tets, "voxel", None, {"tetra_s": time.perf_counter() - t0}


def generate_sim_body(source, *, resolution: int | None = None, target_tets: int | None = None,
                      device: str | None = None, seed: int = 0, scale: float = 1.0,
                      density: float = 1000.0, mass: float | None = None, young: float = 1e6,
                      poisson: float = 0.3, damping: float = 1e-3,
                      min_volume_ratio: float = DEFAULT_MIN_VOLUME_RATIO, name: str | None = None,
                      config=None, deform: bool = True, check: bool = True,
                      material: FlexMaterial | None = None, size: float | None = None,
                      closest: str = "smooth", closest_rotation=None) -> SimBody:
    """Mesh ``source`` into a simulation-ready :class:`SimBody`.

    Args:
        source: A surface file path (OBJ/STL/PLY/OFF/GLB), a voxel file (.npy/.binvox), a
            ``trimesh.Trimesh``, a ``(vertices (V,3), faces (F,3))`` pair, a voxel grid (3-D bool
            array in the unit cube or :class:`~nvmg_warp.voxelize.VoxelGrid`), or a category name
            (uses ``nvmg_warp.generate.generate_voxels(category, 1, seed=seed)``).
        resolution: Voxel resolution of the template. Default: chosen for ``target_tets``.
        target_tets: Desired tet count, met within +-20% (:func:`resolution_for_target_tets`);
            default :data:`DEFAULT_TARGET_TETS` when ``resolution`` is also None.
        device: Warp device (``"cpu"``, ``"cuda:0"``); default Warp's.
        seed: Random seed of the deformation.
        scale: Multiplies the input coordinates to give metres (e.g. 0.001 for millimetres).
            Voxel grids without placement are in the unit cube, i.e. 1 m across before scaling.
        density: [kg/m^3] (1000: water, soft rubber ~1100).
        mass: Total mass [kg]; overrides ``density``.
        young: Young's modulus [Pa]; see :class:`~nvmg_warp.export.mjcf.FlexMaterial` for the effect.
        poisson: Poisson ratio in [0, 0.5).
        damping: Elastic damping [s], > 0.
        min_volume_ratio: Volume floor as a fraction of the mean tet volume; tets below it raise
            :class:`~nvmg_warp.errors.InvertedTetError`.
        name: Body name (files, flexcomp); default from the source.
        config: :class:`~nvmg_warp.config.DeformConfig` for the pipeline.
        deform: Run the NVMG deformation (``pipeline``); ``False`` keeps the voxel template
            (staircase surface, perfect tets).
        check: Compile the body in MuJoCo and step it 50 times; raise
            :class:`~nvmg_warp.errors.ExportError` if the stiffness is not finite or it goes unstable.
        material: Full material (contact parameters too); the scalar arguments above override it.
        size: If given, the body is rescaled (after ``scale``) so that its longest bounding-box side
            is ``size`` metres; the bounding-box minimum corner stays put.
        closest: Voxel sources: closest points of the deformation, ``"smooth"`` (a smoothed voxel
            surface) or ``"neural"`` (the shipped predictor; needs the grid at the model's 32^3, so
            ``resolution`` must keep it: :func:`~nvmg_warp.pipeline.mesh_voxels`).
        closest_rotation: ``"neural"`` only: signed permutation from the grid's frame to the y-up
            frame the network was trained in (:class:`~nvmg_warp.neural_closest.NeuralClosestPoint`).

    Returns:
        The :class:`SimBody` (points in metres, in the source's frame times ``scale``).

    Raises:
        InvalidMeshError: Unreadable or unsupported source.
        InvertedTetError: Inverted or sliver tets survive meshing.
        ExportError: MuJoCo rejects the body (``check=True``).
    """
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    mat = (material or FlexMaterial()).with_(young=young, poisson=poisson, damping=damping,
                                             density=density, mass=mass).validate()
    t_start = time.perf_counter()
    kind, data, default_name = _load_source(source)
    target = None
    if resolution is None:
        target = int(target_tets or DEFAULT_TARGET_TETS)
        resolution, _ = resolution_for_target_tets(data, target, device=device)
    if kind == "grid":
        r0 = int(max(data.occupancy.shape))
        if int(resolution) != r0:
            if closest == "neural":
                raise ConfigError(f"closest='neural' needs the grid as given ({r0}^3), not resampled to "
                                  f"{int(resolution)}^3 for the tet target; use closest='smooth' or resolution={r0}")
            data = _resample_grid(data, int(resolution) / r0)
    points, tets, method, report, timings = _mesh_it(kind, data, int(resolution), device=device, seed=seed,
                                                     config=config, deform=deform, closest=closest,
                                                     closest_rotation=closest_rotation)
    points = np.asarray(points, dtype=np.float64) * float(scale)
    lo, factor = points.min(0), 1.0
    if size is not None:
        if not size > 0:
            raise ValueError(f"size must be > 0 m, got {size}")
        factor = float(size) / float((points.max(0) - lo).max())

    def to_metres(x: np.ndarray) -> np.ndarray:
        return lo + (np.asarray(x, dtype=np.float64) * float(scale) - lo) * factor

    points = lo + (points - lo) * factor
    mesh, info = prepare_sim_mesh(points, tets, min_volume_ratio=min_volume_ratio)
    reference = (to_metres(data[0]), data[1]) if kind == "surface" else None
    quality = sim_quality(mesh, reference=reference)
    quality["preparation"] = info
    body = SimBody(mesh.points, mesh.tets, mesh.surface_faces, quality=quality, material=mat,
                   name=name or default_name,
                   meta={"source_kind": kind, "resolution": int(resolution), "method": method,
                         "target_tets": target,
                         "scale": float(scale) * factor, "seed": int(seed), "timings": timings})
    if check:
        rep = compile_check(body)
        body.meta["compile_check"] = {k: rep[k] for k in ("time_per_step_ms", "stiffness_finite", "finite")}
    body.meta["timings"]["generate_sim_body_s"] = time.perf_counter() - t_start
    return body


# ----------------------------------------------------------------------------------------- outputs


def write_sim_outputs(body: SimBody, outdir: str | os.PathLike, name: str | None = None, *,
                      formats: tuple[str, ...] | None = None, check_steps: int = 0,
                      preview: bool = True) -> dict[str, Path]:
    """Write the simulation files of ``body`` into ``outdir`` (every file atomically).

    Files: ``NAME.msh`` (gmsh 4.1, MuJoCo-loadable), ``NAME.xml`` (stand-alone scene referencing
    ``NAME.msh``), ``NAME.body.xml`` (the flexcomp alone, for ``<include>``), ``NAME.vtu``,
    ``NAME_surface.obj``, ``NAME.quality.json``, ``NAME.png`` (preview), plus any extra formats
    (``"gmsh22"``, ``"abaqus"``, ``"medit"``, ``"stl"``, ``"ply"``) as ``NAME.<suffix>``
    (gmsh22 as ``NAME.v22.msh``).

    Args:
        body: The body.
        outdir: Output folder (created).
        name: Base name; default ``body.name``.
        formats: Extra formats besides the standard set.
        check_steps: If > 0, load ``NAME.xml`` from disk with MuJoCo, step it that many times, store
            the report under ``"mujoco_check"`` in the quality JSON, and raise
            :class:`~nvmg_warp.errors.ExportError` if it is not ``ok``.
        preview: Write ``NAME.png``.

    Returns:
        Mapping kind -> path (``msh``, ``xml``, ``body_xml``, ``vtu``, ``surface``, ``quality``,
        ``png`` and the extra formats).
    """
    from ._io import write_text_atomic
    from .export import export

    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    name = name or body.name
    mesh = body.to_tetmesh()
    paths: dict[str, Path] = {}
    paths["msh"] = export(mesh, outdir / f"{name}.msh", "gmsh")
    from .export.mjcf import check_msh_for_mujoco

    check_msh_for_mujoco(paths["msh"])
    paths["xml"] = write_text_atomic(outdir / f"{name}.xml", body.to_mjcf(scene=True, msh_file=f"{name}.msh"))
    paths["body_xml"] = write_text_atomic(outdir / f"{name}.body.xml",
                                          body.to_mjcf(scene=False, msh_file=f"{name}.msh"))
    paths["vtu"] = export(mesh, outdir / f"{name}.vtu", "vtu")
    paths["surface"] = export(mesh, outdir / f"{name}_surface.obj", "obj")
    extra_suffix = {"gmsh22": ".v22.msh", "abaqus": ".inp", "medit": ".mesh", "stl": "_surface.stl",
                    "ply": "_surface.ply", "mjcf": ".direct.xml"}
    for fmt in formats or ():
        if fmt not in extra_suffix:
            raise ExportError(f"unknown extra format {fmt!r}; choose from {', '.join(extra_suffix)}")
        paths[fmt] = export(mesh, outdir / f"{name}{extra_suffix[fmt]}", fmt)
    quality = dict(body.quality)
    quality["material"] = body.material.to_dict()
    quality["mass_kg"] = body.mass
    quality["meta"] = body.meta
    if check_steps > 0:
        rep = check_in_mujoco(body, steps=check_steps, xml_path=paths["xml"])
        quality["mujoco_check"] = rep
        if not rep["ok"]:
            raise ExportError(f"{paths['xml']} fails the MuJoCo check: {rep}")
    paths["quality"] = write_text_atomic(outdir / f"{name}.quality.json",
                                         json.dumps(quality, indent=2, default=_json_default) + "\n")
    if preview:
        from .export.preview import render_preview

        paths["png"] = render_preview(mesh, outdir / f"{name}.png", title=name)
    return paths


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)

"""The one place that composes the stages: source -> template -> deformation -> quality -> soft body.

* :func:`mesh_surface` meshes a given surface with exact closest points (BVH);
* :func:`mesh_voxels` meshes an occupancy grid (e.g. from the diffusion model) with closest points
  from the neural predictor or a smoothed surface of the voxels;
* :func:`fit_tet_budget` finds the continuous cell size that gives a tet budget (within +-10 %);
* :func:`generate_sim_body` goes from any source (file, mesh, grid, category) to a
  :class:`~nvmg_warp.sim.SimBody` in metres, placed, with its material, checked in MuJoCo;
* :func:`load_source` reads what a user hands over.

Every setting travels in one :class:`~nvmg_warp.options.MeshOptions`; files are written by
:mod:`nvmg_warp.export.bundle`, jobs over files by :mod:`nvmg_warp.jobs`.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._warp import init_warp
from .config import DeformConfig
from .errors import ConfigError, InvalidMeshError, InvalidVoxelError, NvmgError
from .mesh import TetMesh
from .options import UP_ROTATIONS, MeshOptions
from .quality import QualityReport, quality_report
from .surface import SURFACE_SUFFIXES, validate_surface
from .tetra import Template, voxels_to_tets
from .topology import DEFAULT_MIN_VOLUME_RATIO, prepare_sim_mesh, resample_grid, tet_count_of_grid
from .voxelize import VoxelGrid, voxelize_mesh

__all__ = ["MeshResult", "Source", "mesh_source", "mesh_surface", "mesh_voxels", "smooth_voxel_surface",
           "fit_tet_budget", "load_source", "generate_sim_body", "generate_sim_bodies", "generate_batch_size",
           "sim_quality", "VOXEL_SUFFIXES", "BUDGET_TOLERANCE", "MAX_BODY_EXTENT_M", "MAX_BODY_MASS_KG"]

#: Voxel-grid file suffixes (everything else a source file may be is a surface).
VOXEL_SUFFIXES = (".npy", ".binvox", ".vox")
#: Relative tolerance of :func:`fit_tet_budget`.
BUDGET_TOLERANCE = 0.10
#: Without an explicit scale a body larger or heavier than this is taken for a unit error.
MAX_BODY_EXTENT_M = 10.0
MAX_BODY_MASS_KG = 1000.0


@dataclass
class MeshResult:
    """Output of the mesher.

    Attributes:
        mesh: The deformed tet mesh in the input's frame; ``mesh.surface_faces`` is its boundary.
        template: The voxel template it was deformed from.
        report: Quality report (Chamfer to the target surface when one was given).
        timings: Wall time of each stage [s] (``voxelize, template, deform, quality, total``).
        target: The surface the mesh was fitted to, ``(vertices, faces)``.
    """

    mesh: TetMesh
    template: Template
    report: QualityReport | None
    timings: dict = field(default_factory=dict)
    target: tuple[np.ndarray, np.ndarray] | None = None


def _deform_template(template: Template, closest_point, target, *, config, device, seed, callback,
                     quality: bool, timings: dict, t0: float, offset=None, result=None) -> MeshResult:
    from .optim import deform

    if result is None:
        t = time.perf_counter()
        result = deform(template, closest_point, config=config or DeformConfig(), device=device, seed=seed,
                        callback=callback)
        timings["deform"] = time.perf_counter() - t
    res = result
    points = res.points
    if offset is not None:
        # back from the local frame the stages ran in (float64 throughout)
        points = points + offset
        grid = template.grid
        template = dataclasses.replace(
            template, mesh=TetMesh(template.mesh.points + offset, template.mesh.tets, template.mesh.surface_faces),
            grid=VoxelGrid(grid.occupancy, np.asarray(grid.origin, dtype=np.float64) + offset, grid.pitch))
        if target is not None:
            target = (target[0] + offset, target[1])
    mesh = TetMesh(points, template.mesh.tets, template.surface_faces)
    mesh.validate()
    report = None
    if quality:
        t = time.perf_counter()
        report = quality_report(mesh, reference=target, template_points=template.mesh.points, seed=seed)
        timings["quality"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    if report is not None:
        report.extra["timings"] = dict(timings)
        report.extra["resolution"] = list(template.grid.resolution)
    return MeshResult(mesh=mesh, template=template, report=report, timings=timings, target=target)


def _budget_range(target: int) -> tuple[int, int]:
    """The tet counts within :data:`BUDGET_TOLERANCE` of ``target``."""
    return int(np.ceil((1 - BUDGET_TOLERANCE) * target)), int(np.floor((1 + BUDGET_TOLERANCE) * target))


def mesh_surface(vertices, faces, *, resolution: int | None = 32, pitch: float | None = None,
                 phase: float = 0.0, config: DeformConfig | None = None, device: str | None = None,
                 seed: int = 0, padding: int = 1, callback: Callable | None = None, quality: bool = True,
                 fit: bool = True, thin_parts: bool = False, trim: bool | str = False,
                 tet_range: tuple[int, int] | None = None) -> MeshResult:
    """Mesh a given triangle surface into a flip-free tet mesh (no network involved).

    Voxelize (generalized winding number), split into Kuhn tets, deform with exact closest points
    from a BVH over the input, measure. With ``fit`` (default) the close-fit stage of issue 13 runs
    instead of the plain deformation (:func:`nvmg_warp.targets.fit_surface`: boundary tets that
    would flatten peeled, sharp edges and corners of the input pinned, tangential relaxation, a final
    snap that keeps every tet's quality; 2.2x closer to the input on 77 real meshes, see the README).
    Every stage runs in a local frame centred on the surface's
    bounding box (subtracted in float64), so a shape far from the origin meshes like the same shape
    at the origin.

    Args:
        vertices: Surface vertices [m], (V, 3) float.
        faces: Triangles, (F, 3) int. Open, self-intersecting and multi-part meshes are accepted.
        resolution: Voxels along the longest bounding-box side (plus ``2*padding``).
        pitch: Cell size [m] instead of ``resolution`` (a continuous knob: :func:`fit_tet_budget`).
        phase: With ``pitch``: sub-cell shift of the grid (:func:`~nvmg_warp.voxelize.voxelize_mesh`).
        config: Deformation weights and schedule.
        device: Warp device ("cpu", "cuda:0"; default Warp's default).
        seed: Seed of the robust-projection noise.
        padding: Empty voxels around the shape.
        callback: Per-step progress callback (``nvmg_warp.optim.IterLog``).
        quality: Compute the quality report (with Chamfer distance to the input).
        fit: Run the close-fit stage (``False``: the plain deformation of the paper, as before issue 13).
        thin_parts: Make one-voxel-thin parts two voxels thick first (:func:`nvmg_warp.thin.thicken_thin_parts`).
        tet_range: With ``fit``: ``(lo, hi)`` tets the crease flips (:mod:`nvmg_warp.creases`) keep the count
            within (a tet budget's tolerance); ``None``: no limit.
        trim: With ``fit``: ``"auto"``, ``True`` or ``False`` (:func:`nvmg_warp.targets.fit_surface`): keep
            grooves and gaps narrower than a cell open.
    """
    from .closest import SurfaceClosestPoint

    init_warp()
    t0 = time.perf_counter()
    v, f = validate_surface(vertices, faces)
    used = v[np.unique(f)]
    offset = 0.5 * (used.min(0) + used.max(0))
    v = v - offset
    timings: dict[str, float] = {}
    t = time.perf_counter()
    grid = _voxelize(v, f, resolution=resolution, pitch=pitch, padding=padding, device=device, phase=phase)
    if thin_parts:
        from .thin import thicken_thin_parts

        grid = thicken_thin_parts(grid, v, f, device=device)
    timings["voxelize"] = time.perf_counter() - t
    if fit:
        from .targets import fit_surface

        t = time.perf_counter()
        template, res, _, info = fit_surface(grid, v, f, config=fit_deform_config(config), device=device, seed=seed,
                                             callback=callback, trim=trim)
        timings["template+deform"] = time.perf_counter() - t
        from . import creases

        t = time.perf_counter()  # surface edges across input creases: one tet each
        template, res, flips = creases.after_fit(template, res, info, v, f, device=device, tet_range=tet_range)
        if flips is not None:
            timings["crease_flips"] = time.perf_counter() - t
            timings["crease_tets_added"], timings["crease_tets_removed"] = flips.added, flips.removed
        timings["fit_trimmed"] = bool(info.get("trimmed", trim is True and not info.get("untrimmed", False)))
        timings["deform_runs"] = info["runs"]
        timings["fit_fallback"] = bool(info["fallback"])
        return _deform_template(template, None, (v, f), config=config, device=device, seed=seed, callback=callback,
                                quality=quality, timings=timings, t0=t0, offset=offset, result=res)
    t = time.perf_counter()
    template = voxels_to_tets(grid)
    timings["template"] = time.perf_counter() - t
    closest = SurfaceClosestPoint(v, f, device=device)
    return _deform_template(template, closest, (v, f), config=config, device=device, seed=seed,
                            callback=callback, quality=quality, timings=timings, t0=t0, offset=offset)


def fit_deform_config(config: DeformConfig | None) -> DeformConfig:
    """The close-fit settings (:func:`nvmg_warp.targets.fit_config`) on top of ``config``.

    A field the user changed from its default keeps the user's value; the others take the close-fit
    value, so nothing set in ``[deform]`` is silently overridden.
    """
    from dataclasses import fields as dc_fields

    from .targets import fit_config

    cfg = config or DeformConfig()
    base, fitted = DeformConfig(), fit_config()
    changes = {f.name: getattr(fitted, f.name) for f in dc_fields(DeformConfig)
               if getattr(cfg, f.name) == getattr(base, f.name) and getattr(fitted, f.name) != getattr(base, f.name)}
    return cfg.replace(**changes) if changes else cfg


def _voxelize(v, f, *, resolution, pitch, padding, device, phase: float = 0.0) -> VoxelGrid:
    if pitch is not None:
        return voxelize_mesh(v, f, None, pitch=float(pitch), phase=phase, padding=padding, device=device)
    return voxelize_mesh(v, f, 32 if resolution is None else int(resolution), padding=padding, device=device)


def smooth_voxel_surface(grid: VoxelGrid, *, sigma: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth surface of an occupancy grid: marching cubes at 0.5 of the Gaussian-blurred occupancy.

    Returns:
        ``(vertices [m] (V,3) float64, faces (F,3) int64)`` in the grid's frame.
    """
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes

    occ = np.pad(grid.occupancy.astype(np.float64), 2)
    field_ = gaussian_filter(occ, sigma=sigma) if sigma > 0 else occ
    if field_.max() <= 0.5:
        field_ = occ  # a shape thinner than the blur: fall back to the raw grid
    verts, faces, _, _ = marching_cubes(field_, level=0.5)
    # voxel centre (i, j, k) of the padded grid sits at origin + (i - 2 + 0.5) * pitch
    verts = grid.origin + (verts - 2 + 0.5) * grid.pitch
    return verts.astype(np.float64), faces.astype(np.int64)


def mesh_voxels(grid: VoxelGrid, closest_point: Callable[[np.ndarray], np.ndarray] | None = None, *,
                config: DeformConfig | None = None, device: str | None = None, seed: int = 0,
                callback: Callable | None = None, quality: bool = True, sigma: float = 1.0,
                closest: str = "smooth", closest_weights=None, closest_rotation=None) -> MeshResult:
    """Mesh an occupancy grid (paper pipeline, with a pluggable closest-point predictor).

    Args:
        grid: The voxels (e.g. sampled by the diffusion model), placed in space.
        closest_point: ``(S,3) -> (S,3)`` target of each surface vertex; overrides ``closest``.
        config: Deformation weights and schedule.
        device: Warp device.
        seed: Seed of the robust-projection noise.
        callback: Per-step progress callback.
        quality: Compute the quality report.
        sigma: Blur of the stand-in surface [voxels].
        closest: Predictor used when ``closest_point`` is ``None``: ``"smooth"`` (exact closest
            points on :func:`smooth_voxel_surface`) or ``"neural"`` (the voxel-conditional network,
            :class:`~nvmg_warp.neural_closest.NeuralClosestPoint`, on the torch twin of ``device``).
        closest_weights: Checkpoint of the neural predictor (``None``: the shipped
            ``nvmg_warp/assets/closest_fp16.pt``; a missing file raises ``CheckpointError``).
        closest_rotation: ``"neural"`` only: signed permutation (3, 3) from the grid's frame to the
            network's training frame (y up); ``None`` when the grid is already in it.
    """
    from .closest import SurfaceClosestPoint

    if not isinstance(grid, VoxelGrid):
        raise InvalidVoxelError(f"expected a VoxelGrid, got {type(grid).__name__}")
    init_warp()
    if closest not in ("smooth", "neural"):
        raise ConfigError(f"closest must be 'smooth' or 'neural', got {closest!r}")
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    t = time.perf_counter()
    template = voxels_to_tets(grid)
    timings["template"] = time.perf_counter() - t
    target = None
    if closest_point is None and closest == "neural":
        from .neural_closest import NeuralClosestPoint, torch_device_for

        t = time.perf_counter()
        # conditioned on the grid as given (the diffusion model's kind), not the cleaned template grid
        closest_point = NeuralClosestPoint.from_grid(grid, closest_weights, device=torch_device_for(device),
                                                     rotation=closest_rotation)
        timings["closest_encode"] = time.perf_counter() - t
    if closest_point is None:
        target = smooth_voxel_surface(template.grid, sigma=sigma)
        closest_point = SurfaceClosestPoint(*target, device=device)
    return _deform_template(template, closest_point, target, config=config, device=device, seed=seed,
                            callback=callback, quality=quality, timings=timings, t0=t0)


# ------------------------------------------------------------------------------------------ sources


@dataclass
class Source:
    """What the user handed over, read: a surface or a voxel grid.

    Attributes:
        kind: ``"surface"`` or ``"grid"``.
        name: Base name for files (the file stem, ``"mesh"``, ``"voxels"`` or the category).
        surface: ``(vertices (V,3) float64 [input unit], faces (F,3) int64)`` for a surface.
        grid: The occupancy grid for a grid.
        closest_rotation: For a grid in a frame other than the neural predictor's (y up): the signed
            permutation (3,3) from the grid's frame to it (:class:`~nvmg_warp.neural_closest.NeuralClosestPoint`).
        path: The file it came from, if any.
    """

    kind: str
    name: str
    surface: tuple[np.ndarray, np.ndarray] | None = None
    grid: VoxelGrid | None = None
    closest_rotation: tuple | None = None
    path: Path | None = None


#: Directions of a z-up grid -> the y-up frame of the shape data (inverse of (x, y, z) -> (x, -z, y)).
Z_UP_TO_Y_UP = ((1, 0, 0), (0, 0, 1), (0, -1, 0))


def y_up_to_z_up(occupancy: np.ndarray) -> np.ndarray:
    """A y-up occupancy grid (the shape data's frame) turned z-up (MuJoCo's): (x, y, z) -> (x, -z, y)."""
    return np.ascontiguousarray(np.flip(np.swapaxes(np.asarray(occupancy, dtype=bool), 1, 2), axis=1))


def _as_grid(obj) -> VoxelGrid:
    if isinstance(obj, VoxelGrid):
        return obj
    occ = np.asarray(obj)
    if occ.ndim != 3:
        raise InvalidVoxelError(f"voxel grid: expected a 3-D array, got shape {occ.shape}")
    if occ.dtype != bool:
        if not np.isfinite(occ).all() or not np.isin(occ, (0, 1)).all():
            raise InvalidVoxelError("voxel grid: expected booleans or 0/1 values")
    return VoxelGrid.unit(occ.astype(bool))


def load_source(source, *, seed: int = 0, device: str | None = None) -> Source:
    """Read a source: a surface or voxel file, a mesh, a grid, or a category name to generate.

    Args:
        source: A surface file (OBJ/STL/PLY/OFF/GLB), a voxel file (.npy/.binvox/.vox), an image
            (.png/.jpg/...: one shape is generated from it, :func:`nvmg_warp.image_gen.generate_image_voxels`), a
            ``trimesh.Trimesh``, a ``(vertices, faces)`` pair, a voxel grid (3-D bool array in the
            unit cube, or a :class:`~nvmg_warp.voxelize.VoxelGrid`) or a category name of the shipped
            diffusion model (one shape is generated with ``seed`` and turned z-up).
        seed: Seed of the generation (category names only).
        device: Device of the generation (category names only).

    Raises:
        InvalidMeshError, InvalidVoxelError: Unreadable, empty or malformed input.
    """
    if isinstance(source, (str, os.PathLike)):
        p = Path(source)
        if p.is_file():
            suffix = p.suffix.lower()
            if suffix == ".vox":
                from .voxelize import load_voxels

                # MagicaVoxel files are z up; load_voxels turns them y up like the generated grids: back to z up
                grid = VoxelGrid.unit(y_up_to_z_up(load_voxels(p).occupancy))
                return Source("grid", p.stem, grid=grid, path=p, closest_rotation=Z_UP_TO_Y_UP)
            if suffix in VOXEL_SUFFIXES:
                from .voxelize import load_voxels

                return Source("grid", p.stem, grid=load_voxels(p), path=p)
            from .image_gen import IMAGE_SUFFIXES

            if suffix in IMAGE_SUFFIXES:
                from .image_gen import generate_image_voxels

                occ = generate_image_voxels(p, seed=seed, device=_torch_device(device))
                return Source("grid", p.stem, grid=VoxelGrid.unit(y_up_to_z_up(occ)), path=p,
                              closest_rotation=Z_UP_TO_Y_UP)
            if suffix in SURFACE_SUFFIXES:
                from .surface import load_surface

                return Source("surface", p.stem, surface=load_surface(p), path=p)
            raise InvalidMeshError(f"{p}: unsupported input format {p.suffix!r} (surfaces: "
                                   f"{', '.join(SURFACE_SUFFIXES)}; voxels: {', '.join(VOXEL_SUFFIXES)})")
        if p.is_dir():
            raise InvalidMeshError(f"{p}: is a folder; give one file (the CLI meshes folders item by item)")
        if isinstance(source, str) and os.sep not in source and "." not in source:
            from .generate import available_categories, generate_voxels

            known = available_categories()
            if source not in known:
                raise InvalidMeshError(f"{source!r} is neither a file nor a category of the diffusion model "
                                       f"({', '.join(known)})")
            occ = np.asarray(generate_voxels(source, 1, seed=seed, device=_torch_device(device))[0])
            return Source("grid", source, grid=VoxelGrid.unit(y_up_to_z_up(occ)), closest_rotation=Z_UP_TO_Y_UP)
        raise InvalidMeshError(f"{source}: no such file")
    if isinstance(source, VoxelGrid) or (isinstance(source, np.ndarray) and source.ndim == 3):
        return Source("grid", "voxels", grid=_as_grid(source))
    if hasattr(source, "vertices") and hasattr(source, "faces"):  # trimesh.Trimesh
        return Source("surface", "mesh", surface=validate_surface(source.vertices, source.faces))
    if isinstance(source, (tuple, list)) and len(source) == 2:
        return Source("surface", "mesh", surface=validate_surface(source[0], source[1]))
    raise InvalidMeshError(f"unsupported source of type {type(source).__name__}: expected a mesh path, "
                           "trimesh.Trimesh, (vertices, faces), voxel grid or category name")


def _torch_device(device: str | None) -> str:
    return "cpu" if device is None else ("cuda" if str(device).startswith("cuda") else str(device))


# ------------------------------------------------------------------------------------------ tet budget


def _secant_log(tried: dict[float, int], target: int, x0: float, count, *, tolerance: float, max_iter: int,
                exponent: float, lo: float, hi: float) -> float:
    """Search ``x`` with ``count(x)`` within ``tolerance`` of ``target``; ``count ~ x^-exponent``.

    A secant step on ``log count`` vs ``log x`` inside the bracket of the tried values, bisection
    (geometric) when the secant leaves it. Returns the best ``x`` tried.
    """
    x = float(np.clip(x0, lo, hi))
    for _ in range(max_iter):
        if x not in tried:
            tried[x] = count(x)
        c = tried[x]
        if abs(c - target) <= tolerance * target:
            return x
        above = [k for k, v in tried.items() if v > target]   # too many tets: cells too small
        below = [k for k, v in tried.items() if v < target]
        b_lo = max(above) if above else lo                     # largest x still above target
        b_hi = min(below) if below else hi
        pts = sorted(tried, key=lambda k: abs(np.log(max(tried[k], 1) / target)))[:2]
        k = exponent
        if len(pts) == 2 and pts[0] != pts[1] and tried[pts[0]] != tried[pts[1]] and min(tried[p] for p in pts) > 0:
            k = -np.log(tried[pts[1]] / tried[pts[0]]) / np.log(pts[1] / pts[0])
            k = float(np.clip(k, 0.5 * exponent, 2.0 * exponent))
        base = pts[0]
        x_new = base * (max(tried[base], 1) / target) ** (1.0 / k)
        if not (b_lo < x_new < b_hi) or x_new in tried:
            x_new = float(np.sqrt(b_lo * b_hi))
        if x_new in tried or abs(np.log(x_new / x)) < 1e-6:
            break
        x = float(x_new)
    return min(tried, key=lambda k: abs(tried[k] - target))


def shift_scan(tried: dict, best: float, target_tets: int, count, tolerance: float) -> tuple[float, float]:
    """Grid shifts across a pitch jump when the cell-size search missed the budget; ``(pitch, phase)``.

    A small or symmetric shape fills whole shells of voxels at one pitch step: shift the grid against the
    shape (:data:`PHASES` of a cell) at the pitches nearest the target and across the jump near them, until a
    count lands within ``tolerance``. ``count(pitch, phase)`` -> tets; ``tried`` (pitch -> tets at phase 0)
    gets the winner's count if it is closer than ``tried[best]``. Returns ``(best, 0.0)`` when no shift helps.
    """
    if abs(tried[best] - target_tets) <= tolerance * target_tets:
        return best, 0.0
    shifted: dict[tuple[float, float], int] = {}
    near = sorted(tried, key=lambda k: abs(tried[k] - target_tets))[:3]
    span = np.geomspace(0.85 * min(near), 1.2 * max(near), 7)
    for p in list(near) + [float(x) for x in span]:
        for ph in PHASES:
            shifted[(p, ph)] = count(p, ph)
            if abs(shifted[(p, ph)] - target_tets) <= tolerance * target_tets:
                break
        else:
            continue
        break
    p, ph = min(shifted, key=lambda k: abs(shifted[k] - target_tets))
    if abs(shifted[(p, ph)] - target_tets) < abs(tried[best] - target_tets):
        tried[p] = shifted[(p, ph)]
        return p, ph
    return best, 0.0


def fit_tet_budget(source: Source, target_tets: int, *, tolerance: float = BUDGET_TOLERANCE,
                   device: str | None = None, max_iter: int = 14, peeled: bool = False) -> dict:
    """The template cell size whose Kuhn split gives ``target_tets`` tets within ``tolerance``.

    The tet count is 6 x filled voxels (after manifold cleaning) and falls like ``pitch^-3``; the
    cell size is continuous (not an integer resolution), so every budget can be met closely.

    Args:
        source: A surface (searches the voxel pitch) or a grid (searches a resampling factor).
        target_tets: Desired tet count (> 0).
        tolerance: Accepted relative error.
        device: Warp device of the voxelization.
        max_iter: Most templates tried.
        peeled: Count the tets of the close fit's peeled template (:func:`nvmg_warp.targets.fit_template`,
            which drops boundary tets that would flatten: 5-50 % of a thin shape's tets) instead of the
            plain Kuhn split, so the budget holds for what ``mesh_surface(fit=True)`` makes.

    Returns:
        dict with ``pitch`` [input unit] and ``phase`` (:func:`~nvmg_warp.voxelize.voxelize_mesh`),
        ``tet_count``, ``tried`` (pitch -> count), ``grid`` (the grid found) and, for grids,
        ``factor`` (old pitch / new pitch).

    Raises:
        NvmgError: No cell size comes within the tolerance (named with what was tried).
    """
    if not target_tets > 0:
        raise ConfigError(f"target_tets must be > 0, got {target_tets}")
    if source.kind != "surface":
        # a grid is resampled by voxelizing its own (staircase, watertight) boundary at the pitch found
        # for it: the same continuous search as a surface, with no integer-factor jumps
        tpl = voxels_to_tets(source.grid)
        staircase = Source("surface", source.name, surface=(tpl.mesh.points, tpl.surface_faces.astype(np.int64)))
        fit = fit_tet_budget(staircase, target_tets, tolerance=tolerance, device=device, max_iter=max_iter,
                             peeled=False)  # a grid is meshed by mesh_voxels: no peeling there
        fit["factor"] = float(source.grid.pitch) / fit["pitch"]
        return fit
    tried: dict[float, int] = {}
    grids: dict[tuple[float, float], VoxelGrid] = {}
    v, f = source.surface
    used = v[np.unique(f)]
    offset = 0.5 * (used.min(0) + used.max(0))
    v = v - offset  # the local frame of mesh_surface
    ext = float((used.max(0) - used.min(0)).max())

    def count(p: float, phase: float = 0.0) -> int:
        grids[(p, phase)] = g = _voxelize(v, f, resolution=None, pitch=p, padding=1, device=device, phase=phase)
        if peeled:
            from .targets import fit_template

            return int(fit_template(g, v, f, device=device)[0].mesh.tet_count)
        return tet_count_of_grid(g)

    tri = v[f]
    vol = abs(float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)
    vol = vol if vol > 1e-3 * ext**3 else 0.2 * ext**3  # open or flat surfaces: a guess to start from
    x0 = (6.0 * vol / target_tets) ** (1.0 / 3.0)
    best = _secant_log(tried, target_tets, x0, count, tolerance=tolerance, max_iter=max_iter, exponent=3.0,
                       lo=ext / RESOLUTION_MAX, hi=ext / 2.0)
    best, phase = shift_scan(tried, best, target_tets, count, tolerance)
    c = tried[best]
    if abs(c - target_tets) > tolerance * target_tets:
        shown = ", ".join(f"{k:.4g}: {v}" for k, v in sorted(tried.items()))
        raise NvmgError(f"no cell size gives {target_tets} tets within {tolerance:.0%} (tried pitch -> tets: {shown})")
    g = grids[(best, phase)]
    grid = VoxelGrid(g.occupancy, np.asarray(g.origin, dtype=np.float64) + offset, g.pitch)
    return {"pitch": float(best), "phase": phase, "tet_count": int(c), "tried": dict(tried), "grid": grid}


#: Sub-cell grid shifts tried by :func:`fit_tet_budget` when no pitch alone lands a budget.
PHASES = (0.5, 0.25, 0.75, 0.125, 0.375, 0.625, 0.875)


RESOLUTION_MAX = 512


# ------------------------------------------------------------------------------------------ sim bodies


def sim_quality(mesh: TetMesh, *, reference=None, seed: int = 0) -> dict:
    """Quality figures of a sim mesh: the :func:`~nvmg_warp.quality.quality_report` dict plus volumes [m^3]."""
    rep = quality_report(mesh, reference=reference, seed=seed).to_dict()
    vol = mesh.volumes()
    rep.update({"volume_m3": float(vol.sum()), "min_tet_volume_m3": float(vol.min()),
                "bbox_min_m": mesh.points.min(0).tolist(), "bbox_max_m": mesh.points.max(0).tolist()})
    return rep


def mesh_source(src: Source, opts: MeshOptions, *, target: int | None, deform: bool, quality: bool,
                 callback=None, closest_point=None) -> tuple[MeshResult | None, Template, dict]:
    """Mesh a read source under ``opts`` (budget search included); returns (result | None, template, info)."""
    info: dict = {}
    res = None
    if target is not None and deform and src.kind == "surface" and opts.budget_method in ("graded", "graded_coarsen"):
        from .graded import mesh_graded  # graded template (nvmg_warp.graded), optionally coarsened

        try:
            res, ginfo = mesh_graded(*src.surface, target, config=opts.deform, device=opts.device, seed=opts.seed,
                                     callback=callback, quality=quality, coarsen=opts.budget_method == "graded_coarsen")
            info.update(ginfo)
            info["resolution"] = int(max(res.template.grid.occupancy.shape))
            return res, res.template, info
        except NvmgError as exc:  # missed the budget: the grid method below holds it
            info["graded_failed"] = str(exc)[:300]
    if target is not None and deform and budget_method(src, opts) == "coarsen":
        try:
            res, cinfo = _mesh_coarsened(src, opts, target, quality=quality, callback=callback,
                                         closest_point=closest_point)
            info.update(cinfo)
            info["resolution"] = int(max(res.template.grid.occupancy.shape))
            return res, res.template, info
        except NvmgError as exc:  # stalled above the budget: the grid method below holds it
            info["coarsen_failed"] = str(exc)[:300]
    if target is not None:
        info["budget_method"] = "grid"
    if src.kind == "surface":
        v, f = src.surface
        pitch, phase, resolution = None, 0.0, opts.resolution
        if target is not None:
            fit = fit_tet_budget(src, target, device=opts.device, peeled=deform and opts.fit)
            pitch, phase = fit["pitch"], fit["phase"]
            info.update(pitch=pitch, phase=phase, budget_tries=len(fit["tried"]))
        if deform:
            def run(pitch, phase, fit):
                return mesh_surface(v, f, resolution=resolution, pitch=pitch, phase=phase, config=opts.deform,
                                    device=opts.device, seed=opts.seed, callback=callback, quality=quality,
                                    fit=fit, thin_parts=opts.thin_parts,
                                    trim={"on": True, "off": False}.get(opts.trim, "auto" if target is None else False),
                                    tet_range=None if target is None else _budget_range(target))

            res = run(pitch, phase, opts.fit)
            if (target is not None and res.timings.get("fit_fallback")
                    and abs(res.mesh.tet_count - target) > BUDGET_TOLERANCE * target):
                # the close fit kept the plain stage (fewer self-intersections), whose template is not
                # peeled: mesh it plainly at the plain budget's cell size
                fit = fit_tet_budget(src, target, device=opts.device)
                pitch, phase = fit["pitch"], fit["phase"]
                res = run(pitch, phase, False)
                info.update(pitch=pitch, phase=phase, fit_fallback=True)
            template = res.template
        else:
            template = voxels_to_tets(_voxelize(v, f, resolution=resolution, pitch=pitch, padding=1,
                                                device=opts.device, phase=phase))
    else:
        grid = src.grid
        r0 = int(max(grid.occupancy.shape))
        native = tet_count_of_grid(grid) if target is not None else None
        neural_on_given = False
        if target is not None and abs(native - target) > BUDGET_TOLERANCE * target:
            if opts.closest == "neural" and closest_point is None:
                # the network reads the grid as given: condition it on that grid, query it on the surface of
                # the resampled template
                closest_point, neural_on_given = _neural_on_given_grid(src, opts), True
            fit = fit_tet_budget(src, target, device=opts.device)
            grid = fit["grid"]
            info.update(resample_factor=fit["factor"], budget_tries=len(fit["tried"]))
        elif opts.resolution is not None and int(opts.resolution) != r0:
            if opts.closest == "neural" and closest_point is None:
                closest_point, neural_on_given = _neural_on_given_grid(src, opts), True
            grid = resample_grid(grid, int(opts.resolution) / r0)
        if deform:
            res = mesh_voxels(grid, closest_point, config=opts.deform, device=opts.device, seed=opts.seed,
                              callback=callback, quality=quality, closest=opts.closest,
                              closest_weights=opts.closest_weights, closest_rotation=src.closest_rotation)
            template = res.template
        else:
            template = voxels_to_tets(grid)
    info["resolution"] = int(max(template.grid.occupancy.shape))
    if src.kind == "grid":
        info["closest"] = "callable" if closest_point is not None and not neural_on_given else opts.closest
    return res, template, info


#: Fine mesh of the coarsen budget method: about this many times the budget's tets, at most
#: max(COARSEN_FINE_MAX, 2 x budget) (the collapses cost ~0.3 ms of CPU each, ~5 tets removed per collapse).
COARSEN_FINE_FACTOR = 6.0
COARSEN_FINE_MAX = 100_000


def budget_method(src: Source, opts: MeshOptions) -> str:
    """``"grid"`` or ``"coarsen"``: how :func:`mesh_source` meets a tet budget under ``opts.budget_method``."""
    if opts.budget_method in ("graded", "graded_coarsen"):
        return "grid"  # graded: surfaces only (mesh_source); a grid source, or a miss, meshes with the grid
    if opts.budget_method != "auto":
        return opts.budget_method
    return "coarsen" if src.kind == "surface" else "grid"


def _mesh_coarsened(src: Source, opts: MeshOptions, target: int, *, quality: bool, callback,
                    closest_point) -> tuple[MeshResult, dict]:
    """A fine mesh (about :data:`COARSEN_FINE_FACTOR` x the budget) coarsened to ``target`` tets.

    Checked edge collapses (:func:`nvmg_warp.coarsen.coarsen_to_budget`); raises NvmgError when the result
    misses the budget.
    """
    from .coarsen import coarsen_to_budget

    t0 = time.perf_counter()
    want = min(COARSEN_FINE_FACTOR * target, max(COARSEN_FINE_MAX, 2.0 * target))
    if src.kind == "surface":
        v, f = src.surface
        n16 = tet_count_of_grid(_voxelize(v, f, resolution=16, pitch=None, padding=1, device=opts.device))
        r = int(np.clip(round(16 * (want / max(n16, 1)) ** (1 / 3)), 12, 160))
        for _ in range(3):
            fine = mesh_surface(v, f, resolution=r, config=opts.deform, device=opts.device, seed=opts.seed,
                                callback=callback, quality=False, fit=opts.fit, thin_parts=opts.thin_parts,
                                trim={"on": True}.get(opts.trim, False))
            n = fine.mesh.tet_count
            if n > (1 + BUDGET_TOLERANCE) * target or r >= 160:
                break
            r = int(min(160, np.ceil(r * (want / n) ** (1 / 3)) + 1))
        reference = (v, f)
    else:
        grid = src.grid
        if tet_count_of_grid(grid) < want / 2:
            if opts.closest == "neural" and closest_point is None:
                closest_point = _neural_on_given_grid(src, opts)
            grid = fit_tet_budget(src, int(want), device=opts.device)["grid"]
        fine = mesh_voxels(grid, closest_point, config=opts.deform, device=opts.device, seed=opts.seed,
                           callback=callback, quality=False, closest=opts.closest,
                           closest_weights=opts.closest_weights, closest_rotation=src.closest_rotation)
        reference = fine.target  # the smoothed voxel surface, or None: the fine mesh's own boundary
        r = int(max(grid.occupancy.shape))
    timings = dict(fine.timings)
    n = fine.mesh.tet_count
    stats: dict = {}
    if n > (1 + BUDGET_TOLERANCE) * target:
        mesh = coarsen_to_budget(fine.mesh, target, reference=reference, stats=stats)
    else:
        mesh = fine.mesh
    if abs(mesh.tet_count - target) > BUDGET_TOLERANCE * target:
        raise NvmgError(f"coarsening from {n} tets (resolution {r}) stopped at {mesh.tet_count} tets, not within "
                        f"{BUDGET_TOLERANCE:.0%} of {target}")
    timings["coarsen"] = stats.get("cpu_s", 0.0)
    tpl = fine.template
    template = Template(mesh=mesh, surface_vertices=np.unique(mesh.surface_faces).astype(np.int64),
                        surface_faces=mesh.surface_faces, cell_size=tpl.cell_size,
                        voxel_index=np.zeros((mesh.tet_count, 3), dtype=np.int32), grid=tpl.grid)
    report = None
    if quality:
        report = quality_report(mesh, reference=reference, seed=opts.seed)
    timings["total"] = time.perf_counter() - t0
    if report is not None:
        report.extra.update(timings=dict(timings), resolution=list(tpl.grid.resolution))
    info = {"budget_method": "coarsen", "fine_tets": int(n), "fine_resolution": r,
            "coarsen": {k: stats[k] for k in ("collapses", "cpu_s", "reached") if k in stats}}
    return MeshResult(mesh=mesh, template=template, report=report, timings=timings, target=reference), info


def _neural_on_given_grid(src: Source, opts: MeshOptions):
    """The neural closest-point predictor conditioned on ``src.grid`` as given (for a template resampled from it)."""
    from .neural_closest import NeuralClosestPoint, torch_device_for

    return NeuralClosestPoint.from_grid(src.grid, opts.closest_weights, device=torch_device_for(opts.device),
                                        rotation=src.closest_rotation)


def frame_transform(points: np.ndarray, opts: MeshOptions, *, sim: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The map from the input's coordinates to the body's: ``x -> A @ x + b`` (A (3,3), b (3,)).

    ``A = size_factor * scale * R_placement @ R_up``; ``b`` puts the placement origin (bottom centre,
    volume centroid or the input's origin; default bottom for ``sim``, else the input's) at the
    body frame's origin.
    """
    r = opts.placement.rotation() @ UP_ROTATIONS[opts.up]
    a = opts.scale_value * r
    p = points @ a.T
    if opts.size is not None:
        a = a * (float(opts.size) / float((p.max(0) - p.min(0)).max()))
        p = points @ a.T
    origin = opts.placement.origin or ("bottom" if sim else "input")
    if origin == "bottom":
        lo, hi = p.min(0), p.max(0)
        o = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    elif origin == "centroid":
        o = p.mean(0)  # replaced by the volume centroid by the caller when tets are known
    else:
        o = np.zeros(3)
    return a, -o


def _volume_centroid(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    from .mesh import signed_volumes

    vol = signed_volumes(points, tets)
    c = points[tets].mean(axis=1)
    return (c * vol[:, None]).sum(0) / vol.sum()


def generate_sim_body(source, options: MeshOptions | None = None, *, name: str | None = None,
                      check: bool = True, deform: bool = True,
                      min_volume_ratio: float = DEFAULT_MIN_VOLUME_RATIO, callback=None,
                      closest_point=None, **overrides):
    """Mesh ``source`` into a simulation-ready :class:`~nvmg_warp.sim.SimBody`.

    Args:
        source: Anything :func:`load_source` reads (a surface/voxel file path, a mesh, a grid, a
            category name), or a :class:`Source` already read.
        options: Every setting (:class:`~nvmg_warp.options.MeshOptions`); default ``MeshOptions()``.
            Without ``resolution`` or ``target_tets`` it aims at
            :data:`~nvmg_warp.sim.DEFAULT_TARGET_TETS` tets (within +-10 %), except for a grid with
            ``closest="neural"``, which is meshed as given.
        name: Body name (files, flexcomp); default from the source.
        check: Compile the body in MuJoCo and step it 50 times; raise
            :class:`~nvmg_warp.errors.ExportError` if MuJoCo rejects it or it goes unstable.
        deform: Run the NVMG deformation; ``False`` keeps the voxel template (staircase surface).
        min_volume_ratio: Volume floor as a fraction of the mean tet volume; tets below it raise
            :class:`~nvmg_warp.errors.InvertedTetError`.
        callback: Per-step callback of the deformation.
        closest_point: Voxel sources: a ``(S,3) -> (S,3)`` closest-point callable to use instead.
        **overrides: Shorthands that replace fields of ``options``: ``resolution``, ``target_tets``,
            ``device``, ``seed``, ``scale``, ``size``, ``closest``, ``closest_weights``, ``up``,
            ``config`` (the DeformConfig), ``material`` (a FlexMaterial), and the material fields
            ``young`` [Pa], ``poisson``, ``damping`` [s], ``density`` [kg/m^3], ``mass`` [kg], ``dof``.

    Returns:
        The body: points in metres, in the body frame set by ``options.placement`` (default: origin
        at the bottom centre), ``pos`` = the placement's position; ``meta["frame"]`` maps the
        input's coordinates onto ``points``.

    Raises:
        ConfigError: A bad option (before any work), or a body over 10 m / 1 t without a scale.
        InvalidMeshError, InvalidVoxelError: Unreadable or unsupported source.
        InvertedTetError: Inverted or sliver tets survive meshing.
        ExportError: MuJoCo rejects the body (``check=True``).
    """
    from .sim import DEFAULT_TARGET_TETS

    opts = _apply_overrides(options or MeshOptions(), overrides).validate()
    t_start = time.perf_counter()
    src = source if isinstance(source, Source) else load_source(source, seed=opts.seed, device=opts.device)
    target = opts.target_tets
    if target is None and opts.resolution is None and not (src.kind == "grid" and opts.closest == "neural"):
        # (the neural predictor reads the grid as given: no default budget resamples it)
        target = DEFAULT_TARGET_TETS
    res, template, info = mesh_source(src, opts, target=target, deform=deform, quality=False,
                                       callback=callback, closest_point=closest_point)
    return _assemble_sim_body(src, opts, res, template, info, target=target, name=name, deform=deform,
                              min_volume_ratio=min_volume_ratio, check=check, t_start=t_start)


#: Shapes per batched neural deformation in :func:`generate_sim_bodies` on a CUDA device (``NVMG_GEN_BATCH``
#: overrides it on any device; 1 meshes shape by shape). On a CPU the default is 1: 8 generated grids on 2
#: cores took 7.9-8.6 s shape by shape (two threads a step) against 10.2-12.1 s batched (one thread, padded
#: decodes; benchmarks/gen_batch_cpu.py).
GPU_GENERATE_BATCH = 16


def generate_batch_size(device: str | None) -> int:
    """Shapes per batched neural deformation on ``device`` (see :data:`GPU_GENERATE_BATCH`)."""
    from ._env import env_int

    n = env_int("NVMG_GEN_BATCH", minimum=1, meaning=": shapes per batch")
    if n is not None:
        return n
    return GPU_GENERATE_BATCH if str(device or "cpu").startswith("cuda") else 1


def _batchable(src: Source, opts: MeshOptions, deform: bool) -> bool:
    """A grid meshed as given with the neural closest points: what :func:`mesh_source` sends to ``mesh_voxels``."""
    if not (deform and src.kind == "grid" and opts.closest == "neural" and opts.target_tets is None):
        return False
    return opts.resolution is None or int(opts.resolution) == int(max(src.grid.occupancy.shape))


def generate_sim_bodies(sources, options: MeshOptions | None = None, *, names=None, check: bool = True,
                        deform: bool = True, min_volume_ratio: float = DEFAULT_MIN_VOLUME_RATIO,
                        batch: int | None = None, **overrides) -> list:
    """:func:`generate_sim_body` of many sources; grids for the neural closest points meshed in batches.

    Grids meshed as given with ``closest="neural"`` (generated shapes) go through one
    :func:`~nvmg_warp.batch.mesh_voxels_batch` per ``batch`` shapes: one deformation of all their templates, one
    network call a step for all of them. Every other source is meshed alone. Each body is what
    :func:`generate_sim_body` gives for its source: on the CPU backend byte for byte that of the one-thread
    deformation loop; on a GPU every surface point is predicted each step (see
    :func:`~nvmg_warp.batch.mesh_voxels_batch`).

    Args:
        sources: Sources as :func:`generate_sim_body` takes them.
        options: As :func:`generate_sim_body`, for every body.
        check: As :func:`generate_sim_body` (MuJoCo compile check of each body).
        deform: As :func:`generate_sim_body`.
        min_volume_ratio: As :func:`generate_sim_body`.
        **overrides: As :func:`generate_sim_body`.
        names: Body names (default: each source's).
        batch: Shapes per batch (``None``: :func:`generate_batch_size` of the device; 1: shape by shape).

    Returns:
        The bodies, in the order of ``sources``.
    """
    opts = _apply_overrides(options or MeshOptions(), overrides).validate()
    sources = list(sources)
    names = [None] * len(sources) if names is None else list(names)
    if len(names) != len(sources):
        raise ConfigError(f"generate_sim_bodies: {len(sources)} sources but {len(names)} names")
    size = generate_batch_size(opts.device) if batch is None else int(batch)
    if size < 1:
        raise ConfigError(f"batch must be >= 1, got {batch!r}")
    t_start = time.perf_counter()
    srcs = [s if isinstance(s, Source) else load_source(s, seed=opts.seed, device=opts.device) for s in sources]
    bodies: list = [None] * len(srcs)
    # batches of grids in one frame (a batch shares the network's rotation), in source order
    frames: dict = {}
    for i, s in enumerate(srcs):
        if size > 1 and _batchable(s, opts, deform):
            frames.setdefault(_rotation_key(s.closest_rotation), []).append(i)
    chunks = [g[lo:lo + size] for g in frames.values() for lo in range(0, len(g), size)]
    for idx in chunks:
        if len(idx) == 1:
            continue  # alone below
        from .batch import mesh_voxels_batch

        results = mesh_voxels_batch([srcs[i].grid for i in idx], config=opts.deform, device=opts.device,
                                    seeds=opts.seed, closest_weights=opts.closest_weights,
                                    closest_rotation=srcs[idx[0]].closest_rotation)
        def assemble(k: int, res: MeshResult):
            i = idx[k]
            info = {"resolution": int(max(res.template.grid.occupancy.shape)), "closest": "neural"}
            return _assemble_sim_body(srcs[i], opts, res, res.template, info, target=None, name=names[i],
                                      deform=True, min_volume_ratio=min_volume_ratio, check=check, t_start=t_start)

        # the bodies' assembly (weld, parts, quality: numpy sorts and Warp CPU launches, which release the GIL)
        # on a few threads: 8 bodies on 2 cores 0.31-0.45 -> 0.24-0.28 s, the same bodies
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=max(1, min(len(idx), os.cpu_count() or 1, 8)),
                                thread_name_prefix="nvmg-assemble") as ex:
            for i, body in zip(idx, ex.map(assemble, range(len(idx)), results)):
                bodies[i] = body
    for i, src in enumerate(srcs):
        if bodies[i] is None:
            bodies[i] = generate_sim_body(src, opts, name=names[i], check=check, deform=deform,
                                          min_volume_ratio=min_volume_ratio)
    return bodies


def _rotation_key(rotation) -> tuple | None:
    """A hashable form of a grid's ``closest_rotation`` (a signed permutation, or ``None``)."""
    if rotation is None:
        return None
    return tuple(map(tuple, np.rint(np.asarray(rotation, dtype=np.float64)).astype(int)))


def _assemble_sim_body(src: Source, opts: MeshOptions, res: MeshResult | None, template: Template, info: dict, *,
                       target: int | None, name: str | None, deform: bool, min_volume_ratio: float, check: bool,
                       t_start: float):
    """The :class:`~nvmg_warp.sim.SimBody` of a meshed source: placement, units check, sim preparation, quality."""
    from .sim import SimBody

    points_in = res.mesh.points if res is not None else template.mesh.points
    tets = template.mesh.tets
    a, b = frame_transform(points_in, opts)
    if opts.placement.origin == "centroid":
        b = -_volume_centroid(points_in @ a.T, tets)
    points = points_in @ a.T + b
    _check_units(points, tets, opts)
    mesh, prep = prepare_sim_mesh(points, tets, min_volume_ratio=min_volume_ratio)
    if prep["dropped_tets"]:
        import warnings

        from .errors import PartsDroppedWarning

        warnings.warn(f"{name or src.name}: the body keeps the largest of {prep['components']} face-connected parts "
                      f"(dropped {prep['dropped_tets']} tets, {100 * prep['dropped_volume_share']:.1f} % of the "
                      "volume)", PartsDroppedWarning, stacklevel=2)
    reference = None
    if src.kind == "surface":
        reference = (src.surface[0] @ a.T + b, src.surface[1])
    elif res is not None and res.target is not None:
        reference = (res.target[0] @ a.T + b, res.target[1])
    quality = sim_quality(mesh, reference=reference, seed=opts.seed)
    quality["preparation"] = prep
    frame = np.eye(4)
    frame[:3, :3], frame[:3, 3] = a, b
    timings = dict(res.timings) if res is not None else {}
    body = SimBody(mesh.points, mesh.tets, mesh.surface_faces, quality=quality, material=opts.material,
                   name=name or src.name, pos=tuple(float(x) for x in opts.placement.pos),
                   meta={"source_kind": src.kind, "source": str(src.path) if src.path else src.name,
                         "method": "nvmg" if deform else "voxel", "target_tets": target, **info,
                         "scale": opts.scale_value, "up": opts.up, "seed": int(opts.seed),
                         "frame": frame.tolist(), "timings": timings})
    if check:
        from .export.mujoco_check import compile_check

        rep = compile_check(body)
        body.meta["compile_check"] = {k: rep[k] for k in ("time_per_step_ms", "stiffness_finite", "finite")}
    body.meta["timings"]["generate_sim_body_s"] = time.perf_counter() - t_start
    return body


_OPTION_OVERRIDES = ("resolution", "target_tets", "device", "seed", "scale", "size", "closest", "closest_weights",
                     "up")
_MATERIAL_OVERRIDES = ("young", "poisson", "damping", "density", "mass", "dof")


def _apply_overrides(opts: MeshOptions, overrides: dict) -> MeshOptions:
    changes = {}
    for k in list(overrides):
        if k in _OPTION_OVERRIDES:
            changes[k] = overrides.pop(k)
    if "config" in overrides:
        cfg = overrides.pop("config")
        if cfg is not None:
            changes["deform"] = cfg
    material = overrides.pop("material", None) or opts.material
    mat = {k: overrides.pop(k) for k in _MATERIAL_OVERRIDES if k in overrides}
    if overrides:
        raise TypeError(f"generate_sim_body() got unexpected keyword arguments: {', '.join(sorted(overrides))}")
    mat = {k: v for k, v in mat.items() if v is not None}
    if mat:
        try:
            material = dataclasses.replace(material, **mat)
        except TypeError as exc:
            raise ConfigError(f"material: {exc}") from None
    changes["material"] = material
    return opts.replace(**changes)


def _check_units(points: np.ndarray, tets: np.ndarray, opts: MeshOptions) -> None:
    if opts.scale is not None or opts.size is not None:
        return
    from .mesh import signed_volumes

    extent = float((points.max(0) - points.min(0)).max())
    mat = opts.material
    mass = mat.mass if mat.mass is not None else mat.density * float(signed_volumes(points, tets).sum())
    if extent > MAX_BODY_EXTENT_M or mass > MAX_BODY_MASS_KG:
        raise ConfigError(f"the body would be {extent:.3g} m across and weigh {mass:.3g} kg: the input looks like it "
                          f"is not in metres (millimetres? pass --scale 0.001; centimetres: --scale 0.01), or give "
                          f"--size; pass --scale 1 to keep these units")

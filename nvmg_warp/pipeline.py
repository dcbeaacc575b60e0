"""The one place that composes the stages: surface/voxels -> template -> deformation -> quality.

``mesh_surface`` meshes a given surface with exact closest points (BVH); ``mesh_voxels`` meshes an
occupancy grid (e.g. from the diffusion model) with closest points to a smoothed surface of the
voxels, or to any ``closest_point`` callable (the neural predictor's interface).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .config import DeformConfig
from .errors import ConfigError, InvalidVoxelError
from .mesh import TetMesh
from .quality import QualityReport, quality_report
from .surface import validate_surface
from .tetra import Template, voxels_to_tets
from .voxelize import VoxelGrid, voxelize_mesh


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
                     quality: bool, timings: dict, t0: float) -> MeshResult:
    from .optim import deform

    t = time.perf_counter()
    res = deform(template, closest_point, config=config or DeformConfig(), device=device, seed=seed,
                 callback=callback)
    timings["deform"] = time.perf_counter() - t
    mesh = TetMesh(res.points, template.mesh.tets, template.surface_faces)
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


def mesh_surface(vertices, faces, *, resolution: int = 32, config: DeformConfig | None = None,
                 device: str | None = None, seed: int = 0, padding: int = 1,
                 callback: Callable | None = None, quality: bool = True) -> MeshResult:
    """Mesh a given triangle surface into a flip-free tet mesh (no network involved).

    Voxelize at ``resolution`` (generalized winding number), split into Kuhn tets, deform with exact
    closest points from a BVH over the input, measure.

    Args:
        vertices: Surface vertices [m], (V, 3) float.
        faces: Triangles, (F, 3) int. Open, self-intersecting and multi-part meshes are accepted.
        resolution: Voxels along the longest bounding-box side (plus ``2*padding``).
        config: Deformation weights and schedule.
        device: Warp device ("cpu", "cuda:0"; default Warp's default).
        seed: Seed of the robust-projection noise.
        padding: Empty voxels around the shape.
        callback: Per-step progress callback (``nvmg_warp.optim.IterLog``).
        quality: Compute the quality report (with Chamfer distance to the input).
    """
    from .closest import SurfaceClosestPoint

    t0 = time.perf_counter()
    v, f = validate_surface(vertices, faces)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    grid = voxelize_mesh(v, f, resolution, padding=padding, device=device)
    timings["voxelize"] = time.perf_counter() - t
    t = time.perf_counter()
    template = voxels_to_tets(grid)
    timings["template"] = time.perf_counter() - t
    closest = SurfaceClosestPoint(v, f, device=device)
    return _deform_template(template, closest, (v, f), config=config, device=device, seed=seed,
                            callback=callback, quality=quality, timings=timings, t0=t0)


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

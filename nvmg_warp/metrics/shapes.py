"""Generated voxel grids -> surfaces -> point clouds, and the held-out reference clouds they are compared with.

This is the model-driven half of ``nvmg-warp eval generation --category chair``:

* **Samples** are occupancy grids of the shipped diffusion model (:func:`sample_grids`, i.e.
  :func:`nvmg_warp.generate.generate_voxels`) or grids made elsewhere (:func:`load_sample_grids`).
  Each grid becomes a surface by one of :data:`METHODS`:

  - ``"nvmg"``: the NVMG mesh, :func:`nvmg_warp.pipeline.mesh_voxels` (Kuhn template deformed onto the
    smoothed voxel surface), and its boundary triangles;
  - ``"vox"``: marching cubes at level 0.5 of the raw generated occupancy (the paper's "Vox-diffusion"
    baseline).

* **References** are the held-out procedural shapes of the class, the *real meshes*
  (``generate_shape(category, VAL_SEED + j)``), the split ``scripts/build_diffusion_dataset.py``
  voxelized for validation (seeds 1 000 000 .. 1 000 099; training used 0 .. 1199). Beyond
  :data:`VAL_COUNT` references the seeds simply continue (more unseen shapes of the same generator).

**Frames.** The diffusion data voxelize each mesh with :func:`nvmg_warp.data.voxels.grid_frame`
(bounding box fitted in ``r - 2`` voxels along its longest side, centred in the ``r^3`` grid). Both
sets are first put in that grid's *unit frame* (voxel ``(i, j, k)`` spans ``[i, i+1]/r`` etc., the
frame of :meth:`nvmg_warp.voxelize.VoxelGrid.unit`): a generated grid is placed there directly, a
reference mesh is mapped there by the same ``grid_frame`` the training data used. Then every surface
is normalized the same way before its points are sampled (:data:`NORMALIZATIONS`):

* ``"box"`` (default): its own bounding box (of the surface vertices) centred at 0, longest side 2,
  i.e. inside ``[-1, 1]^3`` -- the per-shape normalization of the point-cloud generation literature;
* ``"grid"``: the unit frame mapped affinely to ``[-1, 1]^3`` (``2u - 1``), no per-shape refit, so a
  generated shape that is too small or off-centre in its grid is penalised.

Point sampling is uniform by area and seeded: generated cloud ``i`` uses ``seed + i``, reference
``j`` uses ``seed + REFERENCE_SEED_OFFSET + j`` (the convention of :func:`.io.load_point_sets`).
Per-shape clouds are cached on disk (``cache_dir/clouds/*.npy``, content-hashed) so reruns are cheap,
and the meshing runs in ``workers`` spawned processes.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nvmg_warp.errors import NvmgError

from .distances import MetricInputError
from .io import REFERENCE_SEED_OFFSET, sample_surface_points

#: First seed of the held-out split (``scripts/build_diffusion_dataset.py`` ``VAL_SEED``).
VAL_SEED = 1_000_000
#: Shapes per class in the held-out split the diffusion model was validated on.
VAL_COUNT = 100
#: Grid size and padding of the diffusion training data (``build_diffusion_dataset.py``).
RESOLUTION = 32
PADDING = 1
#: Voxelization band of the training data (``generate_voxel_dataset`` default).
BAND = 0.5
#: Surface extraction per generated grid.
METHODS = ("nvmg", "vox")
#: Cloud normalizations (see the module docstring).
NORMALIZATIONS = ("box", "grid")
#: Array names accepted by :func:`load_sample_grids` when a file holds one class only.
SINGLE_CLASS_KEYS = ("voxels", "occupancy", "grids")
#: Bump when the sample -> surface -> cloud path changes, so stale cached clouds are not reused.
CLOUD_CACHE_VERSION = 1


# --------------------------------------------------------------------------- grids


def check_grids(grids, name: str = "grids") -> np.ndarray:
    """Return ``grids`` as (K, r, r, r) bool, or raise :class:`MetricInputError`.

    Accepts bool, or numbers that are all 0 or 1.
    """
    g = np.asarray(grids)
    if g.ndim != 4 or g.shape[0] == 0 or not (g.shape[1] == g.shape[2] == g.shape[3] >= 2):
        raise MetricInputError(f"{name}: expected occupancy grids of shape (K>0, r, r, r), got {g.shape}")
    if g.dtype != bool:
        if not np.issubdtype(g.dtype, np.number) or not np.isin(g, (0, 1)).all():
            raise MetricInputError(f"{name}: expected bool or 0/1 occupancy, got dtype {g.dtype} with other values")
        g = g.astype(bool)
    return g


def sample_grids(category: str, n: int, *, seed: int = 0, device: str | None = None,
                 batch_size: int = 16, steps: int | None = None, sampler: str | None = None,
                 callback: Callable[[int, int], None] | None = None) -> np.ndarray:
    """``n`` occupancy grids of ``category`` from the shipped diffusion model (``generate_voxels`` defaults).

    The default sampler (DPM-Solver++ from the data prior, see :func:`nvmg_warp.generate.generate_voxels`),
    or ``sampler`` with ``steps``; implausible samples redrawn, largest component kept.

    Returns:
        Occupancy, shape (n, 32, 32, 32), bool, indexed [x, y, z], y up.
    """
    from nvmg_warp.generate import generate_voxels

    kw = {} if steps is None else {"steps": int(steps)}
    if sampler is not None:
        kw["sampler"] = sampler
    return generate_voxels(category, int(n), seed=seed, device=device or "cpu", batch_size=batch_size,
                           callback=callback, **kw)


def model_categories() -> list[str]:
    """Classes of the shipped diffusion model."""
    from nvmg_warp.generate import available_categories

    return available_categories()


def check_category(category: str) -> None:
    """Raise :class:`MetricInputError` unless ``category`` is a class of the model and of the procedural data."""
    from nvmg_warp.data.procedural import CATEGORIES

    known = [c for c in model_categories() if c in CATEGORIES]
    if category not in known:
        raise MetricInputError(f"unknown category {category!r}; expected one of {', '.join(known)}")


def load_sample_grids(path: str | os.PathLike, category: str) -> np.ndarray:
    """Generated grids of ``category`` made elsewhere (e.g. sampled on a GPU).

    Accepted files:

    * an ``.npz`` with one array per class, named by the class (``chair``, ``table``, ...), each of
      shape (K, r, r, r), bool or 0/1 -- e.g. ``np.savez_compressed(f, chair=g1, table=g2)``, what
      ``benchmarks/generation.py --save-samples`` writes;
    * an ``.npz`` (or ``.npy``) with a single array named one of :data:`SINGLE_CLASS_KEYS` (``.npy``:
      any), taken to be grids of ``category``;
    * a folder written by ``nvmg-warp generate --category C -o DIR``: files ``C_<i>.npy`` (r, r, r),
      read in order of ``i``.

    Returns:
        Occupancy, shape (K, r, r, r), bool.

    Raises:
        MetricInputError: Missing file, no array for ``category``, wrong shapes or values.
    """
    p = Path(path)
    if not p.exists():
        raise MetricInputError(f"{p}: no such file or folder")
    if p.is_dir():
        files = [f for f in p.glob(f"{category}_*.npy") if f.stem[len(category) + 1:].isdigit()]
        if not files:
            raise MetricInputError(f"{p}: no {category}_<i>.npy grids (as written by nvmg-warp generate)")
        files.sort(key=lambda f: int(f.stem[len(category) + 1:]))
        try:
            return check_grids(np.stack([np.load(f, allow_pickle=False) for f in files]), str(p))
        except ValueError as exc:
            raise MetricInputError(f"{p}: grids of different shapes ({exc})") from None
    try:
        if p.suffix.lower() == ".npy":
            return check_grids(np.load(p, allow_pickle=False), str(p))
        with np.load(p, allow_pickle=False) as z:
            keys = list(z.files)
            if category in keys:
                return check_grids(z[category], f"{p}[{category!r}]")
            single = [k for k in SINGLE_CLASS_KEYS if k in keys]
            if single and len(keys) == 1:
                return check_grids(z[single[0]], f"{p}[{single[0]!r}]")
    except (OSError, ValueError) as exc:
        raise MetricInputError(f"{p}: cannot read ({exc})") from None
    raise MetricInputError(f"{p}: no array {category!r} (keys: {', '.join(keys) or 'none'}); expected one array "
                           f"per class named by the class, or a single array named "
                           f"{' / '.join(SINGLE_CLASS_KEYS)}")


# --------------------------------------------------------------------------- surfaces


def grid_surface(occupancy, method: str = "nvmg", *, device: str | None = None, seed: int = 0,
                 closest: str = "smooth") -> tuple[np.ndarray, np.ndarray]:
    """Surface of one generated grid in its unit frame (voxel ``(i, j, k)`` spans ``[i, i+1]/r``...).

    Args:
        occupancy: Grid, shape (r, r, r), bool.
        method: ``"nvmg"`` (boundary of the NVMG tet mesh) or ``"vox"`` (marching cubes at 0.5 of the
            raw occupancy).
        device: Warp device of the NVMG mesher (``None``: Warp's default).
        seed: Seed of the mesher's robust-projection noise.
        closest: Closest-point predictor of the mesher, ``"smooth"`` (exact closest points on the
            smoothed voxel surface, ``mesh_voxels``' default) or ``"neural"`` (the shipped network).

    Returns:
        ``(vertices (V, 3) float64, faces (F, 3) int64)``.

    Raises:
        InvalidVoxelError: Empty grid; NvmgError: the mesher failed (CheckpointError: no neural weights).
    """
    from nvmg_warp.errors import InvalidVoxelError
    from nvmg_warp.voxelize import VoxelGrid

    if method not in METHODS:
        raise MetricInputError(f"unknown method {method!r}; expected one of {METHODS}")
    occ = np.asarray(occupancy, bool)
    if not occ.any():
        raise InvalidVoxelError("empty grid: no surface")
    grid = VoxelGrid.unit(occ)
    if method == "vox":
        from skimage.measure import marching_cubes

        verts, faces, _, _ = marching_cubes(np.pad(occ.astype(np.float64), 1), level=0.5)
        # index i of the padded grid is the centre of voxel i - 1, at (i - 1 + 0.5) * pitch
        return grid.origin + (verts - 0.5) * grid.pitch, faces.astype(np.int64)
    from nvmg_warp.pipeline import mesh_voxels

    mesh = mesh_voxels(grid, device=device, seed=seed, quality=False, closest=closest).mesh
    faces = mesh.surface_faces if mesh.surface_faces is not None else mesh.boundary_faces()
    return np.asarray(mesh.points, np.float64), np.asarray(faces, np.int64)


def reference_surface(category: str, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Held-out procedural mesh ``index`` of ``category`` in the unit frame of its training-style 32^3 grid.

    Returns:
        ``(vertices (V, 3) float64, faces (F, 3) int64)``.
    """
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.data.voxels import grid_frame

    mesh = generate_shape(category, VAL_SEED + int(index))
    v = np.asarray(mesh.vertices, np.float64)
    origin, pitch = grid_frame(v, RESOLUTION, PADDING)
    return (v - origin) / (pitch * RESOLUTION), np.asarray(mesh.faces, np.int64)


def reference_grids(category: str, count: int, *, start: int = 0) -> np.ndarray:
    """Held-out shapes ``start .. start+count-1`` as 32^3 grids, voxelized exactly as the training data.

    (Crossing parity plus the 0.5-voxel surface band, ``generate_voxel_dataset`` defaults.)

    Returns:
        Occupancy, shape (count, 32, 32, 32), bool.
    """
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.data.voxels import parity_voxelize

    out = np.zeros((count, RESOLUTION, RESOLUTION, RESOLUTION), bool)
    for j in range(count):
        mesh = generate_shape(category, VAL_SEED + start + j)
        out[j] = parity_voxelize(mesh.vertices, mesh.faces, RESOLUTION, padding=PADDING, band=BAND)[0]
    return out


def normalize_surface(vertices: np.ndarray, faces: np.ndarray, mode: str = "box") -> np.ndarray:
    """Vertices of a unit-frame surface normalized by ``mode`` (see :data:`NORMALIZATIONS`), (V, 3) float64."""
    if mode not in NORMALIZATIONS:
        raise MetricInputError(f"unknown normalization {mode!r}; expected one of {NORMALIZATIONS}")
    v = np.asarray(vertices, np.float64)
    if mode == "grid":
        return 2.0 * v - 1.0
    used = v[np.unique(np.asarray(faces))]  # tet meshes also carry interior vertices
    lo, hi = used.min(0), used.max(0)
    scale = float((hi - lo).max())
    if not scale > 0.0:
        raise MetricInputError("surface of zero extent: cannot normalize")
    return (v - 0.5 * (lo + hi)) * (2.0 / scale)


# --------------------------------------------------------------------------- clouds


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(repr((p.shape, p.dtype.str)).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:24]


def file_digest(path: str | os.PathLike) -> str:
    """First 16 hex digits of the SHA-256 of a file (model weights in cache keys); ``"missing"`` if absent."""
    p = Path(path)
    if not p.is_file():
        return "missing"
    return hashlib.sha256(p.read_bytes()).hexdigest()[:16]


def _mesher_tag(closest: str) -> str:
    from nvmg_warp.config import DeformConfig

    tag = f"{DeformConfig()!r} closest={closest}"
    if closest == "neural":
        from nvmg_warp.neural_closest import DEFAULT_WEIGHTS

        tag += f" weights={file_digest(DEFAULT_WEIGHTS)}"
    return tag


def _init_worker() -> None:
    try:  # one torch thread per process (the neural predictor), the processes are the parallelism
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    try:  # Warp's module-load lines would otherwise go to the parent's stdout (and break --json)
        import warp

        warp.config.quiet = True
        if hasattr(warp.config, "log_level"):
            warp.config.log_level = 30
    except ImportError:  # pragma: no cover
        pass


def _cloud_job(job: dict) -> tuple[np.ndarray | None, str | None]:
    """One shape -> cloud (or ``(None, reason)``); runs in a worker process. Reads/writes the cache."""
    path = job.get("cache")
    if path is not None and Path(path).is_file():
        try:
            return np.load(path, allow_pickle=False), None
        except (OSError, ValueError):
            pass  # unreadable cache entry: recompute
    try:
        if job["kind"] == "reference":
            v, f = reference_surface(job["category"], job["index"])
        else:
            occ = np.unpackbits(job["packed"])[: int(np.prod(job["shape"]))].reshape(job["shape"]).astype(bool)
            v, f = grid_surface(occ, job["method"], device=job["device"], seed=job["mesh_seed"],
                                closest=job.get("closest", "smooth"))
        v = normalize_surface(v, f, job["normalize"])
        cloud = sample_surface_points(v, f, job["points"], seed=job["sample_seed"])
    except (NvmgError, ValueError, RuntimeError) as exc:  # one bad sample must not end a long run
        return None, f"{type(exc).__name__}: {exc}"
    if path is not None:
        from nvmg_warp._io import write_atomic

        write_atomic(path, lambda p: np.save(p, cloud))
    return cloud, None


def _run_jobs(jobs: list[dict], workers: int,
              progress: Callable[[int, int], None] | None) -> list[tuple[np.ndarray | None, str | None]]:
    out: list = [None] * len(jobs)
    cached = [bool(j.get("cache")) and Path(j["cache"]).is_file() for j in jobs]
    todo = [i for i, c in enumerate(cached) if not c]
    done = 0
    for i in (i for i, c in enumerate(cached) if c):  # cache hits: read here, no process start
        out[i] = _cloud_job(jobs[i])
        done += 1
    if progress is not None:
        progress(done, len(jobs))
    if workers > 1 and len(todo) >= 4:  # fewer: not worth starting processes (each loads Warp)
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # an executor, not mp.Pool: a worker that dies (out of memory) raises BrokenProcessPool, not a hang
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                 initializer=_init_worker) as pool:
            for i, res in zip(todo, pool.map(_cloud_job, [jobs[i] for i in todo])):
                out[i] = res
                done += 1
                if progress is not None:
                    progress(done, len(jobs))
    else:
        for i in todo:
            out[i] = _cloud_job(jobs[i])
            done += 1
            if progress is not None:
                progress(done, len(jobs))
    return out


def _collect(results, name: str) -> tuple[np.ndarray, dict[int, str]]:
    failed = {i: msg for i, (c, msg) in enumerate(results) if c is None}
    clouds = [c for c, _ in results if c is not None]
    if not clouds:
        first = next(iter(failed.values()), "no shapes")
        raise MetricInputError(f"{name}: no shape could be turned into a point cloud (first error: {first})")
    return np.stack(clouds), failed


def _cache_file(cache_dir, tag: str, digest: str) -> str | None:
    return None if cache_dir is None else str(Path(cache_dir) / "clouds" / f"{tag}-{digest}.npy")


def grid_clouds(grids, method: str = "nvmg", *, points: int = 2048, seed: int = 0, normalize: str = "box",
                device: str | None = None, closest: str = "smooth", workers: int = 1,
                cache_dir: str | os.PathLike | None = None,
                progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, dict[int, str]]:
    """Point clouds of the surfaces of generated grids (``method`` per :func:`grid_surface`).

    Args:
        grids: Occupancy grids, shape (K, r, r, r), bool.
        method: ``"nvmg"`` or ``"vox"``.
        points: Points per cloud.
        seed: Cloud ``i`` is sampled with ``seed + i``; the mesher uses ``seed``.
        normalize: ``"box"`` or ``"grid"`` (see the module docstring).
        device: Warp device of the mesher.
        closest: Closest-point predictor of the NVMG mesher (``"smooth"`` or ``"neural"``).
        workers: Processes (1: this process).
        cache_dir: Folder for cached clouds (``clouds/<method>-<hash>.npy``).
        progress: Called as ``progress(done, total)``.

    Returns:
        ``(clouds (K', points, 3) float64, failed {index: reason})``: grids whose surface could not be
        made (empty, mesher error) are left out and listed in ``failed``.
    """
    if method not in METHODS:
        raise MetricInputError(f"unknown method {method!r}; expected one of {METHODS}")
    if normalize not in NORMALIZATIONS:
        raise MetricInputError(f"unknown normalization {normalize!r}; expected one of {NORMALIZATIONS}")
    if points < 1:
        raise MetricInputError(f"points must be >= 1, got {points}")
    if closest not in ("smooth", "neural"):
        raise MetricInputError(f"closest must be 'smooth' or 'neural', got {closest!r}")
    grids = check_grids(grids)
    tag = _mesher_tag(closest) if method == "nvmg" else ""
    jobs = []
    for i, g in enumerate(grids):
        packed = np.packbits(g.ravel())
        job = {"kind": "grid", "packed": packed, "shape": g.shape, "method": method, "points": int(points),
               "sample_seed": int(seed) + i, "mesh_seed": int(seed), "normalize": normalize, "device": device,
               "closest": closest}
        key = _digest(packed, list(g.shape), method, int(points), int(seed) + i, int(seed), normalize, tag,
                      CLOUD_CACHE_VERSION)
        job["cache"] = _cache_file(cache_dir, method, key)
        jobs.append(job)
    return _collect(_run_jobs(jobs, workers, progress), f"{method} clouds")


def reference_clouds(category: str, count: int, *, start: int = 0, points: int = 2048, seed: int = 0,
                     normalize: str = "box", workers: int = 1, cache_dir: str | os.PathLike | None = None,
                     progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Clouds of the held-out procedural meshes ``start .. start+count-1`` of ``category`` (the real meshes).

    Reference ``j`` is ``generate_shape(category, VAL_SEED + j)`` mapped into its grid's unit frame,
    normalized by ``normalize`` and sampled with ``seed + REFERENCE_SEED_OFFSET + j``.

    Returns:
        Clouds, shape (count, points, 3), float64.
    """
    from nvmg_warp.data.procedural import CATEGORIES

    if category not in CATEGORIES:
        raise MetricInputError(f"unknown category {category!r}; expected one of {', '.join(CATEGORIES)}")
    if count < 1 or points < 1:
        raise MetricInputError(f"need count >= 1 and points >= 1, got {count}, {points}")
    if normalize not in NORMALIZATIONS:
        raise MetricInputError(f"unknown normalization {normalize!r}; expected one of {NORMALIZATIONS}")
    jobs = []
    for j in range(int(start), int(start) + count):
        s = int(seed) + REFERENCE_SEED_OFFSET + j
        key = _digest("reference", category, VAL_SEED + j, RESOLUTION, PADDING, int(points), s, normalize,
                      CLOUD_CACHE_VERSION)
        jobs.append({"kind": "reference", "category": category, "index": j, "points": int(points),
                     "sample_seed": s, "normalize": normalize, "cache": _cache_file(cache_dir, f"ref-{category}", key)})
    clouds, failed = _collect(_run_jobs(jobs, workers, progress), f"{category} references")
    if failed:  # procedural shapes are watertight by construction: a failure here is a bug
        raise MetricInputError(f"{category} references failed: {failed}")
    return clouds


__all__ = ["VAL_SEED", "VAL_COUNT", "METHODS", "NORMALIZATIONS", "SINGLE_CLASS_KEYS", "check_grids",
           "sample_grids", "check_category", "model_categories", "load_sample_grids", "grid_surface", "file_digest",
           "reference_surface", "reference_grids", "normalize_surface", "grid_clouds", "reference_clouds"]

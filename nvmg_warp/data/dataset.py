"""Dataset builder: shapes -> unit cube -> voxels -> closest-point training samples -> ``.npz`` shards.

For every shape (procedural ``category/seed`` or a mesh file) one *item* is computed
(:func:`process_item`, a pure function of its arguments, so it gives identical results inline, on
local processes or on a Dask cluster):

1. normalise the surface to the unit cube (bounding box centred in [0,1]^3, longest side 1);
2. voxelize at ``r`` with the foundation's robust ``nvmg_warp.voxelize.voxelize_mesh``;
3. build the tet template (``nvmg_warp.tetra.voxels_to_tets``) and, for each template surface vertex
   ``v^s``, its exact closest point ``p^s`` on the true surface (paper §3.2);
4. draw training query points along the segments ``(1-a) p^s + a v^s`` (``a ~ U[0,1]``, jittered by
   ``segment_sigma`` voxels) plus a Gaussian band of ``band_sigma`` voxels around the ``p^s``, and
   store their exact closest points (75,000 per shape by default);
5. sample ``surface_points`` points on the surface for evaluation metrics.

Items are split train/val/test by a seeded permutation (disjoint by construction) and written as
shards ``<split>_<k:05d>.npz`` of ``shard_size`` items, each atomically and only when all its items
succeeded; ``manifest.json`` lists shards, parameters and failures. A failed item is retried once;
items still failing are reported (``Manifest["failed"]``) and their shard is not written, so a rerun
retries exactly those, and skips every shard already on disk.

Shard arrays (m items, r = resolution, N = samples, P = surface points):

=================  ===================  ==============================================================
``keys``           (m,) str             item id (``chair/17`` or the file's path relative to the source)
``categories``     (m,) str             category (procedural family, or the file's top folder)
``voxels``         (m, ceil(r^3/8)) u8  occupancy packed with ``np.packbits`` (C order, [x, y, z])
``resolution``     () int64             r
``origin``         (m, 3) f64           grid min corner in the unit-cube frame
``pitch``          (m,) f64             voxel edge in the unit-cube frame
``center, scale``  (m, 3), (m,) f64     normalisation: ``unit = (original - center) / scale + 0.5``
``points``         (m, N, 3) f32        query points (unit-cube frame)
``closest``        (m, N, 3) f32        exact closest surface point of each query
``surface``        (m, P, 3) f32        points sampled uniformly on the surface
=================  ===================  ==============================================================
"""

from __future__ import annotations

import json
import os
import time
import traceback
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nvmg_warp._io import write_atomic, write_text_atomic
from nvmg_warp.errors import NvmgError

SPLITS = ("train", "val", "test")
MANIFEST = "manifest.json"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class SampleConfig:
    """Per-item sampling parameters (all lengths in voxels of the item's grid).

    Attributes:
        resolution: Grid size r (32 in the paper, 64 optional).
        padding: Empty voxels around the shape along its longest axis.
        samples: Closest-point training queries per shape (75,000 in the paper).
        segment_fraction: Share of queries drawn along the ``p^s -> v^s`` segments; the rest form the
            Gaussian band around ``p^s``.
        segment_sigma: Gaussian jitter around the segments [voxels].
        band_sigma: Standard deviation of the band around the closest points [voxels].
        surface_points: Points sampled on the surface for metrics.
        voxelizer: ``"foundation"`` (``voxelize_mesh``, winding number + band, any mesh) or
            ``"parity"`` (:func:`~nvmg_warp.data.voxels.parity_voxelize`, watertight meshes only,
            same result on them, no Warp).
        closest: ``"warp"`` (``nvmg_warp.closest.SurfaceClosestPoint`` on CPU) or ``"trimesh"``.
    """

    resolution: int = 32
    padding: int = 1
    samples: int = 75_000
    segment_fraction: float = 0.5
    segment_sigma: float = 0.1
    band_sigma: float = 0.5
    surface_points: int = 2048
    voxelizer: str = "foundation"
    closest: str = "warp"

    def validate(self) -> None:
        """Raise :class:`NvmgError` on out-of-range values."""
        if self.resolution < 4:
            raise NvmgError(f"resolution must be >= 4, got {self.resolution}")
        if self.samples < 1 or self.surface_points < 1:
            raise NvmgError("samples and surface_points must be >= 1")
        if not 0.0 <= self.segment_fraction <= 1.0:
            raise NvmgError(f"segment_fraction must be in [0, 1], got {self.segment_fraction}")
        if self.voxelizer not in ("foundation", "parity"):
            raise NvmgError(f"voxelizer must be 'foundation' or 'parity', got {self.voxelizer!r}")
        if self.closest not in ("warp", "trimesh"):
            raise NvmgError(f"closest must be 'warp' or 'trimesh', got {self.closest!r}")


@dataclass(frozen=True)
class ItemSpec:
    """One shape to process: procedural (``category``, ``seed``) or a mesh file (``path``)."""

    key: str
    category: str
    seed: int | None = None
    path: str | None = None


@dataclass
class BuildResult:
    """What :func:`build_dataset` did.

    Attributes:
        manifest: The manifest written to ``out/manifest.json``.
        written: Shard files written in this run.
        skipped: Shard files already complete on disk (not recomputed).
        failed: ``{"key", "error"}`` for every item that failed twice; empty on success.
        seconds: Wall time of the run [s].
    """

    manifest: dict
    written: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[dict] = field(default_factory=list)
    seconds: float = 0.0


# ------------------------------------------------------------------------------------------- items


def procedural_items(categories: list[str], n: int, seed: int = 0) -> list[ItemSpec]:
    """``n`` procedural items per category: key ``<category>/<seed + i>``."""
    from .procedural import check_count, resolve_categories

    check_count(n)
    return [
        ItemSpec(f"{c}/{seed + i}", c, seed=seed + i)
        for c in resolve_categories(categories)
        for i in range(n)
    ]


def folder_items(root: str | os.PathLike, *, limit: int | None = None) -> list[ItemSpec]:
    """One item per mesh file under ``root`` (recursive); category = first folder below ``root``."""
    from .real import list_mesh_files

    root = Path(root)
    files = list_mesh_files(root)
    if limit is not None:
        files = files[:limit]
    items = []
    for f in files:
        rel = f.relative_to(root)
        category = rel.parts[0] if len(rel.parts) > 1 else "mesh"
        items.append(ItemSpec(rel.as_posix(), category, path=str(f)))
    return items


def split_items(
    items: list[ItemSpec], seed: int, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
) -> dict[str, list[ItemSpec]]:
    """Disjoint train/val/test split by a permutation seeded with ``seed``, stratified per category.

    Every category with at least 3 items gets one val and one test item at least; order inside a
    split follows the original item order (stable shard contents when ``n`` grows is not promised).
    """
    f = np.asarray(fractions, dtype=float)
    if f.shape != (3,) or (f < 0).any() or f.sum() <= 0:
        raise NvmgError(f"split fractions must be 3 non-negative numbers, got {fractions}")
    f = f / f.sum()
    out: dict[str, list[ItemSpec]] = {s: [] for s in SPLITS}
    by_cat: dict[str, list[int]] = {}
    for i, it in enumerate(items):
        by_cat.setdefault(it.category, []).append(i)
    assign = {}
    for cat, idx in by_cat.items():
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(cat.encode())]))
        perm = rng.permutation(len(idx))
        n = len(idx)
        n_val = int(round(f[1] * n))
        n_test = int(round(f[2] * n))
        if n >= 3:
            n_val = max(n_val, 1 if f[1] > 0 else 0)
            n_test = max(n_test, 1 if f[2] > 0 else 0)
        n_train = max(n - n_val - n_test, 0)
        for rank, p in enumerate(perm):
            assign[idx[p]] = "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")
    for i, it in enumerate(items):
        out[assign[i]].append(it)
    return out


def _item_rng(key: str, seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(key.encode())]))


def _load_item_surface(spec: ItemSpec) -> tuple[np.ndarray, np.ndarray]:
    if spec.path is not None:
        from nvmg_warp.surface import load_surface

        return load_surface(spec.path)
    from .procedural import generate_shape

    mesh = generate_shape(spec.category, int(spec.seed))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _closest_fn(vertices: np.ndarray, faces: np.ndarray, method: str) -> Callable[[np.ndarray], np.ndarray]:
    if method == "warp":
        from nvmg_warp.closest import SurfaceClosestPoint

        return SurfaceClosestPoint(vertices, faces, device="cpu")
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return lambda q: trimesh.proximity.closest_point(mesh, q)[0]


def process_item(spec: ItemSpec, config: SampleConfig, seed: int) -> dict[str, Any]:
    """Compute one dataset item (see the module docstring); deterministic in ``(spec, config, seed)``.

    Returns:
        Dict with ``key``, ``category``, ``voxels`` (r^3/8,) uint8 packed, ``origin`` (3,),
        ``pitch``, ``center`` (3,), ``scale``, ``points``/``closest`` (N, 3) float32, ``surface``
        (P, 3) float32, ``filled`` (int), ``seconds`` (float).
    """
    import trimesh

    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import VoxelGrid, normalize_unit_cube, voxelize_mesh

    t0 = time.perf_counter()
    v, f = _load_item_surface(spec)
    v01, center, scale = normalize_unit_cube(v)
    r = int(config.resolution)
    if config.voxelizer == "parity":
        from .voxels import parity_voxelize

        occ, origin, pitch = parity_voxelize(v01, f, r, padding=config.padding, band=0.5)
        grid = VoxelGrid(occ, origin, pitch)
    else:
        grid = voxelize_mesh(v01, f, r, padding=config.padding, device="cpu")
    template = voxels_to_tets(grid)
    grid = template.grid  # the cleaned (manifold) grid the template was made from
    cp = _closest_fn(v01, f, config.closest)
    vs = template.mesh.points[template.surface_vertices]
    ps = np.asarray(cp(vs), dtype=np.float64)
    rng = _item_rng(spec.key, seed)
    n_seg = int(round(config.segment_fraction * config.samples))
    n_band = config.samples - n_seg
    pitch = float(grid.pitch)
    i_seg = rng.integers(0, len(vs), n_seg)
    alpha = rng.random((n_seg, 1))
    q_seg = (
        (1 - alpha) * ps[i_seg]
        + alpha * vs[i_seg]
        + rng.normal(0.0, config.segment_sigma * pitch, (n_seg, 3))
    )
    i_band = rng.integers(0, len(vs), n_band)
    q_band = ps[i_band] + rng.normal(0.0, config.band_sigma * pitch, (n_band, 3))
    queries = np.concatenate([q_seg, q_band])
    closest = np.asarray(cp(queries), dtype=np.float64)
    mesh = trimesh.Trimesh(v01, f, process=False)
    surface, _ = trimesh.sample.sample_surface(mesh, config.surface_points, seed=rng)
    return {
        "key": spec.key,
        "category": spec.category,
        "voxels": np.packbits(grid.occupancy.ravel()),
        "origin": np.asarray(grid.origin, dtype=np.float64),
        "pitch": pitch,
        "center": np.asarray(center, dtype=np.float64),
        "scale": float(scale),
        "points": queries.astype(np.float32),
        "closest": closest.astype(np.float32),
        "surface": np.asarray(surface, dtype=np.float32),
        "filled": int(grid.occupancy.sum()),
        "seconds": time.perf_counter() - t0,
    }


def _safe_process(spec: ItemSpec, config: SampleConfig, seed: int) -> dict[str, Any]:
    """:func:`process_item` that returns ``{"key", "error"}`` instead of raising (for pools)."""
    try:
        return process_item(spec, config, seed)
    except Exception as exc:  # reported, retried once, listed in the manifest
        return {"key": spec.key, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


# ------------------------------------------------------------------------------------------ shards


def unpack_voxels(packed: np.ndarray, resolution: int) -> np.ndarray:
    """Inverse of the shard packing: (m, ceil(r^3/8)) uint8 -> (m, r, r, r) bool."""
    packed = np.asarray(packed, dtype=np.uint8)
    r = int(resolution)
    flat = np.unpackbits(packed, axis=-1, count=r**3)
    return flat.reshape(*packed.shape[:-1], r, r, r).astype(bool)


def _write_shard(path: Path, results: list[dict], resolution: int) -> None:
    arrays = {
        "keys": np.array([x["key"] for x in results]),
        "categories": np.array([x["category"] for x in results]),
        "voxels": np.stack([x["voxels"] for x in results]),
        "resolution": np.int64(resolution),
        "origin": np.stack([x["origin"] for x in results]),
        "pitch": np.array([x["pitch"] for x in results]),
        "center": np.stack([x["center"] for x in results]),
        "scale": np.array([x["scale"] for x in results]),
        "points": np.stack([x["points"] for x in results]),
        "closest": np.stack([x["closest"] for x in results]),
        "surface": np.stack([x["surface"] for x in results]),
        "format_version": np.int64(FORMAT_VERSION),
    }

    def _save(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)

    write_atomic(path, _save)


def _shard_complete(path: Path, keys: list[str]) -> bool:
    if not path.exists():
        return False
    try:
        with np.load(path) as z:
            return [str(k) for k in z["keys"]] == keys
    except Exception:  # unreadable / truncated file: rebuild it
        return False


def plan_shards(splits: dict[str, list[ItemSpec]], shard_size: int) -> list[tuple[str, str, list[ItemSpec]]]:
    """``[(file name, split, items)]``: each split chunked into shards of ``shard_size`` items."""
    if shard_size < 1:
        raise NvmgError(f"shard_size must be >= 1, got {shard_size}")
    plan = []
    for split in SPLITS:
        items = splits[split]
        for k in range(0, len(items), shard_size):
            plan.append((f"{split}_{k // shard_size:05d}.npz", split, items[k : k + shard_size]))
    return plan


def build_dataset(
    items: list[ItemSpec],
    out_dir: str | os.PathLike,
    *,
    config: SampleConfig | None = None,
    seed: int = 0,
    shard_size: int = 32,
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
    workers: int | None = None,
    scheduler: Any = None,
    callback: Callable[[dict], None] | None = None,
    source: str = "",
) -> BuildResult:
    """Build (or complete) a sharded dataset in ``out_dir``.

    Args:
        items: Shapes to process (:func:`procedural_items` or :func:`folder_items`).
        out_dir: Output folder (created); holds the shards and ``manifest.json``.
        config: Sampling parameters (default :class:`SampleConfig`).
        seed: Seeds the split and every item's sampling.
        shard_size: Items per shard.
        fractions: Train/val/test fractions.
        workers: Local processes (``None``: all cores, 1: inline). Ignored with ``scheduler``.
        scheduler: Dask scheduler address or client: items run on that cluster.
        callback: Called once per finished or skipped item with
            ``{"key", "ok", "retry", "done", "total", "error"}`` (progress bars live in the CLI).
        source: Free-text description of the source, stored in the manifest.

    Returns:
        :class:`BuildResult`. Failures do not raise: they are listed in ``result.failed`` and in the
        manifest, and their shards are not written.
    """
    from .distributed import Runner

    config = config or SampleConfig()
    config.validate()
    if not items:
        raise NvmgError("no items to build")
    keys = [it.key for it in items]
    if len(set(keys)) != len(keys):
        raise NvmgError("item keys must be unique")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    splits = split_items(items, seed, fractions)
    plan = plan_shards(splits, shard_size)
    total = len(items)
    result = BuildResult(manifest={})
    done = 0
    pending: list[tuple[str, str, list[ItemSpec]]] = []
    for name, split, shard_items in plan:
        if _shard_complete(out / name, [it.key for it in shard_items]):
            result.skipped.append(name)
            done += len(shard_items)
            if callback:
                callback(
                    {
                        "key": None,
                        "ok": True,
                        "retry": False,
                        "done": done,
                        "total": total,
                        "error": None,
                        "skipped": len(shard_items),
                    }
                )
        else:
            pending.append((name, split, shard_items))
    item_to_shard = {it.key: name for name, _, shard_items in pending for it in shard_items}
    shard_results: dict[str, dict[str, dict]] = {name: {} for name, _, _ in pending}
    shard_items_by_name = {name: shard_items for name, _, shard_items in pending}
    spec_by_key = {it.key: it for _, _, shard_items in pending for it in shard_items}
    failed: dict[str, str] = {}
    with Runner(workers, scheduler) as runner:
        todo = list(spec_by_key)
        for attempt in (0, 1):  # one retry round for failed items
            futures = {runner.submit(_safe_process, spec_by_key[k], config, seed): k for k in todo}
            retry: list[str] = []
            for fut in runner.as_completed(list(futures)):
                key = futures[fut]
                try:
                    res = fut.result()
                except Exception as exc:  # worker died / serialization error
                    res = {"key": key, "error": f"{type(exc).__name__}: {exc}"}
                if "error" in res:
                    final = attempt == 1
                    if final:
                        failed[key] = res["error"]
                        done += 1
                    else:
                        retry.append(key)
                    if callback:
                        callback(
                            {
                                "key": key,
                                "ok": False,
                                "retry": not final,
                                "done": done,
                                "total": total,
                                "error": res["error"],
                            }
                        )
                    continue
                name = item_to_shard[key]
                shard_results[name][key] = res
                done += 1
                if callback:
                    callback(
                        {"key": key, "ok": True, "retry": False, "done": done, "total": total, "error": None}
                    )
                members = shard_items_by_name[name]
                if len(shard_results[name]) == len(members):
                    _write_shard(
                        out / name, [shard_results[name][it.key] for it in members], config.resolution
                    )
                    result.written.append(name)
                    shard_results[name] = {}
            todo = retry
            if not todo:
                break
    result.failed = [{"key": k, "error": e} for k, e in sorted(failed.items())]
    manifest = {
        "format_version": FORMAT_VERSION,
        "source": source,
        "seed": int(seed),
        "config": asdict(config),
        "shard_size": int(shard_size),
        "fractions": list(map(float, fractions)),
        "categories": sorted({it.category for it in items}),
        "item_count": total,
        "splits": {s: len(splits[s]) for s in SPLITS},
        "shards": [
            {
                "file": name,
                "split": split,
                "count": len(shard_items),
                "keys": [it.key for it in shard_items],
                "categories": [it.category for it in shard_items],
                "complete": (out / name).exists() and name not in {item_to_shard.get(k) for k in failed},
            }
            for name, split, shard_items in plan
        ],
        "failed": result.failed,
    }
    write_text_atomic(out / MANIFEST, json.dumps(manifest, indent=1))
    result.manifest = manifest
    result.seconds = time.perf_counter() - t0
    return result


def load_manifest(root: str | os.PathLike) -> dict:
    """Read ``root/manifest.json``; raises :class:`NvmgError` when missing or invalid."""
    path = Path(root) / MANIFEST
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise NvmgError(f"no dataset manifest at {path}: run 'nvmg-warp data build' first") from exc
    except json.JSONDecodeError as exc:
        raise NvmgError(f"corrupt dataset manifest {path}: {exc}") from exc


def read_shard(path: str | os.PathLike, *, unpack: bool = True) -> dict[str, np.ndarray]:
    """Load every array of a shard; with ``unpack`` the ``voxels`` become (m, r, r, r) bool."""
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    if unpack:
        data["voxels"] = unpack_voxels(data["voxels"], int(data["resolution"]))
    return data

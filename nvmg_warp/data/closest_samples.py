"""Training data of the neural closest-point predictor: query-point strategies and the split builder.

Three sampling strategies for the query points ``x`` (paper appendix, ablation "sampling strategy"),
each returning ``(queries, exact closest points)``:

* ``trajectory`` (the paper's): ``x = (1 - a) p^s + a v^s``, ``a ~ U[0, 1]``, on the segment from a
  template surface vertex ``v^s`` to its exact closest point ``p^s`` on the true surface. The
  closest point of every point of that segment is ``p^s`` itself (the ball around ``x`` through
  ``p^s`` lies inside the one around ``v^s``), so trajectory samples need no new query and are
  drawn on the fly in training from the stored ``(v^s, p^s)`` pairs;
* ``uniform``: uniform in the voxel box;
* ``gaussian``: surface points plus ``N(0, sigma^2)`` noise, half with sigma 0.1 and half 0.01 of the
  unit box (IF-Net's mixture).

A fourth pool, ``band``, follows the project's §3.2 sample builder (:mod:`nvmg_warp.data.dataset`,
:class:`~nvmg_warp.data.dataset.SampleConfig`): segment points jittered by ``segment_sigma`` voxels
plus a Gaussian band of ``band_sigma`` voxels around the ``p^s``. Off the segments, it is the
validation proxy for where the deformation queries once vertices slide along the surface.

Each shape is the procedural ``generate_shape(category, seed)`` normalised to the unit cube and
voxelized exactly as the diffusion training set (``parity_voxelize``, padding 1, band 0.5: the grids
equal ``generate_voxel_dataset``'s), so the predictor is conditioned on the kind of grid the
diffusion model makes; the template is ``voxels_to_tets`` of that grid, as in ``mesh_voxels``.

Split file ``<split>.npz`` (compressed; n shapes, r = resolution, S = total pairs, K = pool size).
Lengths are in *grid units* (voxels from the grid's ``origin``), so that float16 keeps ~1e-3 voxel:

=======================  ==================  ====================================================
``keys``                 (n,) str            ``category/seed``
``labels``               (n,) int64          index into ``classes``
``classes``              (c,) str            class names
``voxels``               (n, r^3/8) uint8    occupancy, ``np.packbits`` (C order, [x, y, z])
``resolution``           () int64            r
``origin, pitch``        (n, 3), (n,) f64    grid placement in the unit-cube frame
``pair_offsets``         (n + 1,) int64      pairs of shape i are ``[off[i], off[i+1])``
``pair_vertex``          (S, 3) int8         ``v^s`` (exact: template vertices are grid corners)
``pair_delta``           (S, 3) f16          ``p^s - v^s``
``<pool>_points``        (n, K, 3) f16       queries (rounded to float16 *before* their closest
                                             points were computed, so the pairs are exact)
``<pool>_delta``         (n, K, 3) f16       exact closest point minus query
=======================  ==================  ====================================================

with ``<pool>`` in ``uniform, gaussian, band``.
"""

from __future__ import annotations

import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nvmg_warp._io import write_atomic, write_text_atomic
from nvmg_warp.errors import NvmgError

from .dataset import ItemSpec, SampleConfig, _closest_fn, _item_rng, _load_item_surface, unpack_voxels

FORMAT_VERSION = 1
POOLS = ("uniform", "gaussian", "band")
STRATEGIES = ("trajectory", "uniform", "gaussian")
#: IF-Net's noise levels [unit box] and their shares.
GAUSSIAN_SIGMAS = (0.1, 0.01)
#: Seeds of the diffusion training set: train 0.., val from here (nvmg_warp/data/voxels.py users).
VAL_SEED0 = 1_000_000

ClosestFn = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------------- strategies


def trajectory_samples(vs: np.ndarray, ps: np.ndarray, n: int, rng: np.random.Generator
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Points on the segments ``(1 - a) p^s + a v^s``, ``a ~ U[0, 1]``, and their closest points ``p^s``.

    Args:
        vs: Template surface vertices, shape (S, 3), float64 (any length unit).
        ps: Their exact closest points on the true surface, shape (S, 3), float64.
        n: Number of samples.
        rng: Random generator.

    Returns:
        ``(queries (n, 3), closest (n, 3))``, float64, same unit as the input.
    """
    vs, ps = np.asarray(vs, dtype=np.float64), np.asarray(ps, dtype=np.float64)
    if vs.shape != ps.shape or vs.ndim != 2 or vs.shape[1] != 3 or len(vs) == 0:
        raise ValueError(f"expected two equal non-empty (S, 3) arrays, got {vs.shape} {ps.shape}")
    i = rng.integers(0, len(vs), n)
    a = rng.random((n, 1))
    return (1.0 - a) * ps[i] + a * vs[i], ps[i].copy()


def uniform_samples(lo: np.ndarray, hi: np.ndarray, n: int, rng: np.random.Generator,
                    closest: ClosestFn, *, quantize: Callable[[np.ndarray], np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform in the box ``[lo, hi]`` and their exact closest points.

    Args:
        lo: Box min corner, shape (3,), float64.
        hi: Box max corner, shape (3,), float64.
        n: Number of samples.
        rng: Random generator.
        closest: Exact closest point on the true surface, ``(N, 3) -> (N, 3)`` float64.
        quantize: Applied to the queries before ``closest`` (e.g. the float16 storage rounding).

    Returns:
        ``(queries (n, 3), closest (n, 3))``, float64.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    q = lo + rng.random((n, 3)) * (hi - lo)
    return _with_closest(q, closest, quantize)


def gaussian_samples(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator,
                     closest: ClosestFn, *, sigmas: tuple[float, ...] = GAUSSIAN_SIGMAS, scale: float = 1.0,
                     quantize: Callable[[np.ndarray], np.ndarray] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Surface points (area-uniform) plus ``N(0, sigma^2 I)`` noise, equal shares of each sigma.

    Args:
        vertices: Vertices of the true surface, (V, 3) float64.
        faces: Its triangles, (F, 3) int.
        n: Number of samples.
        rng: Random generator.
        closest: Exact closest point on that surface.
        sigmas: Noise levels in units of ``scale`` (IF-Net: 0.1 and 0.01 of the unit box).
        scale: Length of the unit box in the vertices' unit (1 for unit-cube-normalised shapes).
        quantize: See :func:`uniform_samples`.

    Returns:
        ``(queries (n, 3), closest (n, 3))``, float64.
    """
    import trimesh

    mesh = trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(faces), process=False)
    surf, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
    sig = np.repeat(np.asarray(sigmas, dtype=np.float64), -(-n // len(sigmas)))[:n]
    q = np.asarray(surf, dtype=np.float64) + rng.standard_normal((n, 3)) * (sig * scale)[:, None]
    return _with_closest(q, closest, quantize)


def band_samples(vs: np.ndarray, ps: np.ndarray, n: int, rng: np.random.Generator, closest: ClosestFn,
                 *, pitch: float, config: SampleConfig | None = None,
                 quantize: Callable[[np.ndarray], np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The §3.2 builder's queries (:mod:`nvmg_warp.data.dataset`): jittered segments + band around ``p^s``.

    ``config.segment_fraction`` of the points lie on the ``p^s -> v^s`` segments plus
    ``N(0, segment_sigma^2)`` jitter, the rest at ``p^s + N(0, band_sigma^2)`` (sigmas in voxels).

    Returns:
        ``(queries (n, 3), closest (n, 3))``, float64.
    """
    cfg = config or SampleConfig()
    n_seg = int(round(cfg.segment_fraction * n))
    i_seg = rng.integers(0, len(vs), n_seg)
    a = rng.random((n_seg, 1))
    q_seg = (1 - a) * ps[i_seg] + a * vs[i_seg] + rng.normal(0.0, cfg.segment_sigma * pitch, (n_seg, 3))
    i_band = rng.integers(0, len(vs), n - n_seg)
    q_band = ps[i_band] + rng.normal(0.0, cfg.band_sigma * pitch, (n - n_seg, 3))
    return _with_closest(np.concatenate([q_seg, q_band]), closest, quantize)


def _with_closest(q: np.ndarray, closest: ClosestFn, quantize) -> tuple[np.ndarray, np.ndarray]:
    if quantize is not None:
        q = quantize(q)
    return q, np.asarray(closest(q), dtype=np.float64)


# ------------------------------------------------------------------------------------------ items


@dataclass(frozen=True)
class ClosestDataConfig:
    """Per-shape parameters of the closest-point data.

    Attributes:
        resolution: Grid size r (32, as the diffusion model).
        padding: Empty voxels along the longest axis (diffusion set: 1).
        band: Thin-part band of the voxelizer [voxels] (diffusion set: 0.5).
        points: Size K of each precomputed pool (``uniform``, ``gaussian``, ``band``).
        sample: Parameters of the ``band`` pool (segment/band sigmas of the §3.2 builder).
        closest: ``"warp"`` (``SurfaceClosestPoint``) or ``"trimesh"``.
    """

    resolution: int = 32
    padding: int = 1
    band: float = 0.5
    points: int = 1024
    sample: SampleConfig = field(default_factory=SampleConfig)
    closest: str = "warp"

    def validate(self) -> None:
        """Raise :class:`NvmgError` on out-of-range values."""
        if not 8 <= self.resolution <= 120:
            raise NvmgError(f"resolution must be in [8, 120] (int8 vertex indices), got {self.resolution}")
        if self.points < 1:
            raise NvmgError(f"points must be >= 1, got {self.points}")
        if self.closest not in ("warp", "trimesh"):
            raise NvmgError(f"closest must be 'warp' or 'trimesh', got {self.closest!r}")


def closest_item(spec: ItemSpec, config: ClosestDataConfig, seed: int = 0) -> dict:
    """One shape's data (see the module docstring); deterministic in ``(spec, config, seed)``.

    Returns:
        Dict: ``key``, ``category``, ``voxels`` packed (r^3/8,) uint8, ``origin`` (3,) f64,
        ``pitch``, ``pair_vertex`` (S, 3) int8, ``pair_delta`` (S, 3) f16, ``<pool>_points`` and
        ``<pool>_delta`` (K, 3) f16, ``seconds``.
    """
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import VoxelGrid, normalize_unit_cube

    from .voxels import parity_voxelize

    t0 = time.perf_counter()
    v, f = _load_item_surface(spec)
    v01, _, _ = normalize_unit_cube(v)
    r = int(config.resolution)
    occ, origin, pitch = parity_voxelize(v01, f, r, padding=config.padding, band=config.band)
    if not occ.any():
        raise NvmgError(f"{spec.key}: empty voxel grid")
    template = voxels_to_tets(VoxelGrid(occ, origin, pitch))
    cp = _closest_fn(v01, f, config.closest)
    vs = template.mesh.points[template.surface_vertices]
    ps = np.asarray(cp(vs), dtype=np.float64)
    gv = np.rint((vs - origin) / pitch)
    rng = _item_rng(spec.key, seed)

    def quantize(q: np.ndarray) -> np.ndarray:  # the float16 storage rounding, in grid units
        return origin + ((q - origin) / pitch).astype(np.float16).astype(np.float64) * pitch

    k = int(config.points)
    pools = {
        "uniform": uniform_samples(origin, origin + r * pitch, k, rng, cp, quantize=quantize),
        "gaussian": gaussian_samples(v01, f, k, rng, cp, quantize=quantize),
        "band": band_samples(vs, ps, k, rng, cp, pitch=pitch, config=config.sample, quantize=quantize),
    }
    out = {
        "key": spec.key,
        "category": spec.category,
        "voxels": np.packbits(occ.ravel()),
        "origin": np.asarray(origin, dtype=np.float64),
        "pitch": float(pitch),
        "pair_vertex": gv.astype(np.int8),
        "pair_delta": ((ps - vs) / pitch).astype(np.float16),
    }
    for name, (q, c) in pools.items():
        out[f"{name}_points"] = ((q - origin) / pitch).astype(np.float16)
        out[f"{name}_delta"] = ((c - q) / pitch).astype(np.float16)
    out["seconds"] = time.perf_counter() - t0
    return out


def _item_job(args: tuple) -> dict:
    spec, config, seed = args
    return closest_item(spec, config, seed)


# ------------------------------------------------------------------------------------------ splits


def _stack(items: list[dict], classes: list[str], resolution: int) -> dict[str, np.ndarray]:
    counts = np.array([len(x["pair_vertex"]) for x in items], dtype=np.int64)
    arrays = {
        "format_version": np.int64(FORMAT_VERSION),
        "keys": np.array([x["key"] for x in items]),
        "labels": np.array([classes.index(x["category"]) for x in items], dtype=np.int64),
        "classes": np.array(classes),
        "voxels": np.stack([x["voxels"] for x in items]),
        "resolution": np.int64(resolution),
        "origin": np.stack([x["origin"] for x in items]),
        "pitch": np.array([x["pitch"] for x in items], dtype=np.float64),
        "pair_offsets": np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        "pair_vertex": np.concatenate([x["pair_vertex"] for x in items]),
        "pair_delta": np.concatenate([x["pair_delta"] for x in items]),
    }
    for name in POOLS:
        arrays[f"{name}_points"] = np.stack([x[f"{name}_points"] for x in items])
        arrays[f"{name}_delta"] = np.stack([x[f"{name}_delta"] for x in items])
    return arrays


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def _subset(items_by_class: dict[str, list[dict]], per_class: int) -> list[dict]:
    return [x for c in items_by_class for x in items_by_class[c][:per_class]]


@dataclass
class ClosestBuildResult:
    """What :func:`build_closest_dataset` wrote.

    Attributes:
        files: Split name -> written file.
        sizes: Split name -> file size [bytes].
        counts: Split name -> shapes per class kept (train may be cut by the size cap).
        failed: ``{"key", "error"}`` of shapes that raised (left out).
        seconds: Wall time [s].
        item_seconds: Mean compute time of one shape [s].
    """

    files: dict[str, str] = field(default_factory=dict)
    sizes: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    failed: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    item_seconds: float = 0.0


def build_closest_dataset(out_dir: str | os.PathLike, classes: list[str] | str = "all", *, per_class: int = 100,
                          val_per_class: int = 20, config: ClosestDataConfig | None = None, seed: int = 0,
                          train_seed0: int = 0, val_seed0: int = VAL_SEED0, workers: int = 1,
                          max_bytes: int = 45_000_000, callback: Callable[[dict], None] | None = None
                          ) -> ClosestBuildResult:
    """Build ``train.npz`` and ``val.npz`` (+ ``manifest.json``) under ``out_dir``.

    Shape seeds follow the diffusion set: ``train_seed0 + i`` for train, ``val_seed0 + i`` for val.
    The hard cap ``max_bytes`` bounds train + val together: val is kept whole and train loses
    shapes (equally per class, highest seeds first) until both fit.

    Args:
        out_dir: Output folder (created).
        classes: Procedural categories (``"all"``, a comma list or a list).
        per_class: Train shapes per class.
        val_per_class: Val shapes per class.
        config: Per-shape parameters.
        seed: Seed of the sampling (with each shape's key).
        train_seed0: First shape seed of train.
        val_seed0: First shape seed of val.
        workers: Processes (1 = this one).
        max_bytes: Cap on the two files together [bytes].
        callback: Called with ``{"key", "done", "total", "ok", "error"}`` after every shape.

    Raises:
        NvmgError: Bad arguments, or val alone over the cap.
    """
    from .procedural import check_count, resolve_categories

    cfg = config or ClosestDataConfig()
    cfg.validate()
    cats = list(resolve_categories(classes))
    check_count(per_class)
    check_count(val_per_class)
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    splits = {
        "val": [ItemSpec(f"{c}/{val_seed0 + i}", c, seed=val_seed0 + i) for c in cats for i in range(val_per_class)],
        "train": [ItemSpec(f"{c}/{train_seed0 + i}", c, seed=train_seed0 + i) for c in cats for i in range(per_class)],
    }
    jobs = [(spec, cfg, seed) for name in ("val", "train") for spec in splits[name]]
    total = len(jobs)
    res = ClosestBuildResult()
    done: dict[str, dict] = {}

    def record(spec: ItemSpec, item: dict | None, err: str | None) -> None:
        if item is not None:
            done[spec.key] = item
        else:
            res.failed.append({"key": spec.key, "error": err})
        if callback:
            callback({"key": spec.key, "done": len(done) + len(res.failed), "total": total,
                      "ok": item is not None, "error": err})

    if workers > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            it = pool.imap(_safe_job, jobs, chunksize=4)
            for (spec, _, _), r in zip(jobs, it):
                record(spec, r if "error" not in r else None, r.get("error"))
    else:
        for job in jobs:
            r = _safe_job(job)
            record(job[0], r if "error" not in r else None, r.get("error"))
    res.item_seconds = float(np.mean([x["seconds"] for x in done.values()])) if done else 0.0
    blobs: dict[str, bytes] = {}
    kept: dict[str, int] = {}
    by_split: dict[str, dict[str, list[dict]]] = {}
    for name, specs in splits.items():
        by_split[name] = {c: [done[s.key] for s in specs if s.category == c and s.key in done] for c in cats}
        kept[name] = max((len(v) for v in by_split[name].values()), default=0)
        items = _subset(by_split[name], kept[name])
        if not items:
            raise NvmgError(f"no shape of the {name} split could be built ({len(res.failed)} failed)")
        blobs[name] = _npz_bytes(_stack(items, cats, cfg.resolution))
    if len(blobs["val"]) >= max_bytes:
        raise NvmgError(f"val alone is {len(blobs['val']) / 1e6:.1f} MB, over the cap {max_bytes / 1e6:.1f} MB")
    while len(blobs["val"]) + len(blobs["train"]) > max_bytes:
        per_shape = len(blobs["train"]) / max(1, len(_subset(by_split["train"], kept["train"])))
        fit = int((max_bytes - len(blobs["val"])) / per_shape / len(cats) * 0.99)
        kept["train"] = max(1, min(kept["train"] - 1, fit))
        blobs["train"] = _npz_bytes(_stack(_subset(by_split["train"], kept["train"]), cats, cfg.resolution))
    for name, blob in blobs.items():
        path = out / f"{name}.npz"
        write_atomic(path, lambda p, b=blob: p.write_bytes(b))
        res.files[name] = str(path)
        res.sizes[name] = len(blob)
        res.counts[name] = kept[name]
    res.seconds = time.perf_counter() - t0
    manifest = {
        "format_version": FORMAT_VERSION,
        "classes": cats,
        "config": asdict(cfg),
        "seed": int(seed),
        "requested_per_class": {"train": per_class, "val": val_per_class},
        "per_class": kept,
        "seed0": {"train": train_seed0, "val": val_seed0},
        "sizes_bytes": res.sizes,
        "max_bytes": int(max_bytes),
        "failed": res.failed,
        "seconds": res.seconds,
        "item_seconds": res.item_seconds,
        "workers": int(workers),
    }
    write_text_atomic(out / "manifest.json", json.dumps(manifest, indent=1))
    return res


def _safe_job(args: tuple) -> dict:
    try:
        return _item_job(args)
    except Exception as exc:  # reported in the manifest, the shape is left out
        return {"key": args[0].key, "error": f"{type(exc).__name__}: {exc}"}


# ------------------------------------------------------------------------------------------ reading


@dataclass
class ClosestSplit:
    """A loaded split, lengths in grid units (voxels from each grid's origin), float32.

    Attributes:
        keys: ``category/seed``, (n,) str.
        labels: Class index, (n,) int64; ``classes`` names them.
        occupancy: (n, r, r, r) bool.
        origin, pitch: Placement in the unit-cube frame, (n, 3) and (n,) float64.
        pair_offsets: (n + 1,) int64; pairs of shape i are ``[pair_offsets[i], pair_offsets[i+1])``.
        pair_vertex, pair_closest: ``v^s`` and ``p^s``, (S, 3) float32 [grid units].
        pools: Name -> ``(points, closest)``, each (n, K, 3) float32 [grid units].
    """

    keys: np.ndarray
    labels: np.ndarray
    classes: list[str]
    occupancy: np.ndarray
    origin: np.ndarray
    pitch: np.ndarray
    pair_offsets: np.ndarray
    pair_vertex: np.ndarray
    pair_closest: np.ndarray
    pools: dict[str, tuple[np.ndarray, np.ndarray]]

    @property
    def resolution(self) -> int:
        """Grid size r."""
        return int(self.occupancy.shape[1])

    def __len__(self) -> int:
        return len(self.keys)

    def subset(self, indices) -> ClosestSplit:
        """The shapes ``indices`` (in that order), pairs renumbered."""
        keep = np.asarray(indices, dtype=np.int64)
        off = self.pair_offsets
        pairs = np.concatenate([np.arange(off[i], off[i + 1]) for i in keep]) if len(keep) else np.zeros(0, np.int64)
        return ClosestSplit(
            keys=self.keys[keep], labels=self.labels[keep], classes=self.classes, occupancy=self.occupancy[keep],
            origin=self.origin[keep], pitch=self.pitch[keep],
            pair_offsets=np.concatenate([[0], np.cumsum(np.diff(off)[keep])]).astype(np.int64),
            pair_vertex=self.pair_vertex[pairs], pair_closest=self.pair_closest[pairs],
            pools={k: (q[keep], c[keep]) for k, (q, c) in self.pools.items()})


def load_closest_split(path: str | os.PathLike) -> ClosestSplit:
    """Read a split file written by :func:`build_closest_dataset`.

    Raises:
        NvmgError: Missing, unreadable, or of another format version.
    """
    path = Path(path)
    try:
        with np.load(path) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError as exc:
        raise NvmgError(f"no closest-point split at {path}: run scripts/build_closest_dataset.py") from exc
    except Exception as exc:  # zip/format errors
        raise NvmgError(f"{path}: unreadable closest-point split: {exc}") from exc
    if int(d.get("format_version", -1)) != FORMAT_VERSION:
        raise NvmgError(f"{path}: format version {d.get('format_version')} is not {FORMAT_VERSION}")
    vtx = d["pair_vertex"].astype(np.float32)
    return ClosestSplit(
        keys=d["keys"], labels=d["labels"], classes=[str(c) for c in d["classes"]],
        occupancy=unpack_voxels(d["voxels"], int(d["resolution"])), origin=d["origin"], pitch=d["pitch"],
        pair_offsets=d["pair_offsets"], pair_vertex=vtx, pair_closest=vtx + d["pair_delta"].astype(np.float32),
        pools={n: (d[f"{n}_points"].astype(np.float32),
                   d[f"{n}_points"].astype(np.float32) + d[f"{n}_delta"].astype(np.float32)) for n in POOLS},
    )


#: Evaluation query sets of :func:`eval_queries`.
EVAL_SETS = ("trajectory", "vertex") + POOLS


def eval_queries(split: ClosestSplit, i: int, kind: str, *, n: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Fixed evaluation queries of shape ``i`` and their exact closest points [grid units], float32.

    ``kind``: ``"trajectory"`` (``n`` segment points, seeded by ``i`` so every model and baseline
    sees the same ones), ``"vertex"`` (every template surface vertex ``v^s``: what the deformation
    queries first) or a pool name (the whole pool).

    Returns:
        ``(queries (m, 3), closest (m, 3))``.
    """
    a, b = int(split.pair_offsets[i]), int(split.pair_offsets[i + 1])
    vs, ps = split.pair_vertex[a:b], split.pair_closest[a:b]
    if kind == "trajectory":
        q, c = trajectory_samples(vs, ps, n, np.random.default_rng([int(i), 20240601]))
        return q.astype(np.float32), c.astype(np.float32)
    if kind == "vertex":
        return vs, ps
    if kind in split.pools:
        return split.pools[kind][0][i], split.pools[kind][1][i]
    raise NvmgError(f"unknown evaluation set {kind!r} (known: {EVAL_SETS})")

"""Distance matrices on many CPU processes, and the generation metrics from them.

:func:`nvmg_warp.metrics.distances.pairwise_distances` runs in one process (torch for CD, one scipy
call after another for the exact EMD). For the benchmark tables, hundreds of clouds per set, this
module spreads the pairs over ``workers`` spawned processes:

* **CD** through scipy ``cKDTree`` nearest-neighbour queries (one tree per cloud, built once per
  worker): the same value as :func:`~.distances.chamfer_distance` (exact nearest neighbours, float64;
  they agree to round-off), about 8x faster than the torch path on a CPU (measured, 2048 points:
  6 ms vs 49 ms per pair on one core).
* **Exact EMD** through :func:`~.distances.emd_exact` (scipy Hungarian), pairs dealt out in blocks.
  Measured on one core of a shared 2-CPU VM: 0.04 s at 512 points, 0.15 s at 1024, 0.9 s at 2048.
* **Approximate EMD** is a torch batch job (meant for CUDA) and is handed to ``pairwise_distances``.

Matrices are cached under the same name and key as ``pairwise_distances`` uses
(``<metric>-<sha256[:20]>.npz`` of :func:`~.distances.cache_key`), so either function reuses the
other's files.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .distances import (
    METRICS,
    MetricInputError,
    as_point_sets,
    cache_key,
    emd_exact,
    pairwise_distances,
    validated_pair_sets,
)
from .generation import GenerationMetrics, metrics_from_distances

# per-worker state: the two sets and their (lazily built) KD-trees
_STATE: dict = {}
#: Below these pair counts a matrix is computed in this process whatever ``workers`` says.
_MIN_POOL_PAIRS_CD = 400
_MIN_POOL_PAIRS_EMD = 16


def _init(a: np.ndarray, b: np.ndarray) -> None:
    _STATE.clear()
    _STATE.update(a=a, b=b, trees_a={}, trees_b={})


def _tree(side: str, i: int):
    from scipy.spatial import cKDTree

    trees = _STATE[f"trees_{side}"]
    if i not in trees:
        trees[i] = cKDTree(_STATE[side][i])
    return trees[i]


def _block(metric: str, pairs: np.ndarray) -> np.ndarray:
    a, b = _STATE["a"], _STATE["b"]
    out = np.zeros(len(pairs))
    for k, (i, j) in enumerate(pairs):
        if metric == "cd":
            d_ab = _tree("b", j).query(a[i])[0]
            d_ba = _tree("a", i).query(b[j])[0]
            out[k] = float(np.mean(d_ab * d_ab) + np.mean(d_ba * d_ba))
        else:
            out[k] = emd_exact(a[i], b[j])
    return out


def distance_matrix(a, b, *, metric: str = "cd", symmetric: bool = False, workers: int = 1,
                    cache_dir: str | os.PathLike | None = None, device=None,
                    progress: Callable[[int, int], None] | None = None,
                    emd_kwargs: dict | None = None) -> np.ndarray:
    """Distance matrix between two sets of clouds, pairs spread over ``workers`` processes.

    Args:
        a: First set, shape (K, N, 3).
        b: Second set, shape (L, N, 3).
        metric: ``"cd"``, ``"emd_exact"`` or ``"emd_approx"`` (the last runs in this process, on
            ``device``, through :func:`~.distances.pairwise_distances`).
        symmetric: ``a`` and ``b`` are the same set: compute the upper triangle, zero diagonal.
        workers: Processes (1: this process).
        cache_dir: Load / save ``cache_dir/<metric>-<key>.npz`` (shared with ``pairwise_distances``).
        device: torch device of the approximate EMD.
        progress: Called as ``progress(done, total)`` in cloud pairs.
        emd_kwargs: Keywords of the approximate EMD.

    Returns:
        Distances, shape (K, L), float64.
    """
    if metric not in METRICS:
        raise MetricInputError(f"unknown metric {metric!r}; expected one of {METRICS}")
    if metric == "emd_approx":
        return pairwise_distances(a, b, metric=metric, symmetric=symmetric, device=device, cache_dir=cache_dir,
                                  progress=progress, emd_kwargs=emd_kwargs)
    a, b = validated_pair_sets(a, b, metric, symmetric)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{metric}-{cache_key(a, b, metric, {})[:20]}.npz"
        if path.is_file():
            with np.load(path) as z:
                return np.array(z["distances"], dtype=np.float64)
    k, n_b = len(a), len(b)
    out = np.zeros((k, n_b))
    if symmetric:
        ii, jj = np.triu_indices(k, 1)
    else:
        ii, jj = np.divmod(np.arange(k * n_b), n_b)
    pairs = np.stack([ii, jj], 1)
    total = len(pairs)
    workers = max(1, min(int(workers), total))
    if total < (_MIN_POOL_PAIRS_CD if metric == "cd" else _MIN_POOL_PAIRS_EMD):
        workers = 1  # starting processes (~1 s each) would cost more than the pairs
    # blocks of consecutive pairs share rows (KD-trees, cache lines); a few blocks per worker balance load
    per = max(1, min(512 if metric == "cd" else 64, -(-total // (4 * workers))))
    blocks = [pairs[s:s + per] for s in range(0, total, per)]
    done = 0
    if workers == 1:
        _init(a, b)
        try:
            for blk in blocks:
                out[blk[:, 0], blk[:, 1]] = _block(metric, blk)
                done += len(blk)
                if progress is not None:
                    progress(done, total)
        finally:
            _STATE.clear()
    elif total:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init,
                                 initargs=(a, b)) as pool:
            futures = {pool.submit(_block, metric, blk): blk for blk in blocks}
            for fut in as_completed(futures):
                blk = futures[fut]
                out[blk[:, 0], blk[:, 1]] = fut.result()
                done += len(blk)
                if progress is not None:
                    progress(done, total)
    if symmetric:
        out[jj, ii] = out[ii, jj]
    if path is not None:
        from nvmg_warp._io import write_atomic

        write_atomic(path, lambda p: np.savez(p, distances=out, metric=metric))
    return out


def subsample(clouds: np.ndarray, points: int | None, *, seed: int = 0) -> np.ndarray:
    """Each cloud reduced to ``points`` of its points, without replacement, cloud ``i`` seeded ``seed + i``.

    Points sampled uniformly on a surface stay a uniform sample; ``None`` or a count >= N keeps all.
    """
    clouds = as_point_sets(clouds, "clouds")
    if points is None or points >= clouds.shape[1]:
        return clouds
    if points < 1:
        raise MetricInputError(f"points must be >= 1, got {points}")
    idx = [np.random.default_rng(seed + i).choice(clouds.shape[1], points, replace=False)
           for i in range(len(clouds))]
    return np.stack([c[ix] for c, ix in zip(clouds, idx)])


def evaluate_clouds(samples, reference, *, emd: str | None = "exact", cd: bool = True,
                    emd_points: int | None = None, seed: int = 0, workers: int = 1,
                    cache_dir: str | os.PathLike | None = None, device=None, ties: str = "fractional",
                    progress: Callable[[str, int, int], None] | None = None,
                    emd_kwargs: dict | None = None) -> GenerationMetrics:
    """1-NN, MMD and COV under CD and EMD, the matrices computed by :func:`distance_matrix`.

    The same numbers as :func:`~.generation.evaluate_generation` on the same clouds (CD to
    round-off), but on ``workers`` processes, and with the EMD optionally on fewer points.

    Args:
        samples: Generated clouds, shape (S, N, 3).
        reference: Reference clouds, shape (R, N, 3).
        emd: ``"exact"``, ``"approx"`` or None (no EMD).
        cd: Compute the CD metrics.
        emd_points: Points per cloud for the EMD (a seeded subset; None: all N). EMD values at
            different point counts are not comparable (fewer points: larger EMD).
        seed: Seed of the EMD subsets (references use ``seed + 1_000_003``).
        workers: Processes for CD and exact EMD.
        cache_dir: Folder of cached matrices.
        device: torch device of the approximate EMD.
        ties: 1-NN tie rule.
        progress: ``progress(stage, done, total)``, stage ``"cd"`` / ``"emd_exact"`` / ``"emd_approx"``.
        emd_kwargs: Keywords of the approximate EMD.

    Returns:
        :class:`GenerationMetrics`; ``meta`` has samples, references, points, emd, emd_points, ties.
    """
    if emd not in (None, "approx", "exact"):
        raise MetricInputError(f"emd must be 'approx', 'exact' or None, got {emd!r}")
    samples = as_point_sets(samples, "samples")
    reference = as_point_sets(reference, "reference")
    if samples.shape[1] != reference.shape[1]:
        raise MetricInputError(f"samples have {samples.shape[1]} points per cloud, references "
                               f"{reference.shape[1]}")
    n_pts = int(samples.shape[1])
    e_pts = n_pts if emd_points is None else min(int(emd_points), n_pts)
    result = GenerationMetrics(meta={"samples": len(samples), "references": len(reference), "points": n_pts,
                                     "emd": emd, "emd_points": e_pts if emd else None, "ties": ties})
    for stage in (["cd"] if cd else []) + ([f"emd_{emd}"] if emd else []):
        s, r = samples, reference
        if stage != "cd":
            s, r = subsample(s, e_pts, seed=seed), subsample(r, e_pts, seed=seed + 1_000_003)
        cb = None if progress is None else (lambda done, total, _s=stage: progress(_s, done, total))
        kw = {"metric": stage, "workers": workers, "cache_dir": cache_dir, "device": device,
              "progress": cb, "emd_kwargs": emd_kwargs}
        m = metrics_from_distances(distance_matrix(s, s, symmetric=True, **kw),
                                   distance_matrix(r, r, symmetric=True, **kw),
                                   distance_matrix(s, r, **kw), ties=ties)
        tag = "cd" if stage == "cd" else "emd"
        setattr(result, f"one_nn_{tag}", m["1nn"])
        setattr(result, f"mmd_{tag}", m["mmd"])
        setattr(result, f"cov_{tag}", m["cov"])
    return result


__all__ = ["distance_matrix", "subsample", "evaluate_clouds"]

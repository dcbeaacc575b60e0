"""Distance matrices and generation metrics that finish on a CPU (``nvmg-warp eval generation``'s engine).

* **CD**: exact, on all points, by scipy ``cKDTree`` (:func:`chamfer_matrix`): one tree per cloud answers
  the queries of every cloud it is compared with in one threaded call; the same values as
  :func:`~.distances.chamfer_distance` to round-off.
* **Exact EMD** (:func:`pruned_emd_matrices`): the optimal assignment (scipy Hungarian) of seeded
  ``emd_points``-point subsets (farthest-point by default, :func:`subsample`), and only for the matrix
  entries that 1-NN, MMD and COV can depend on -- they read minima only, and an entry whose lower bound
  (largest 1-D EMD over 27 projections, or the centroid distance, :func:`emd_lower_bounds`) is above
  every minimum it takes part in can be neither a minimum nor tied with one. The metrics are exactly
  those of the full matrices (tested). The subset's error against the EMD of the full clouds is
  measured on a few pairs (``emd_check``) and reported with the results. Measured per pair on one core
  of a shared 2-CPU VM: 0.01-0.03 s at 256 points, 2-12 s at 2048 points.
* **Approximate EMD** is a torch batch job (meant for CUDA) and is handed to ``pairwise_distances``.

:func:`distance_matrix` computes one full matrix on ``workers`` spawned processes (the older path, used
by the tests and cached under the same names as ``pairwise_distances``).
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
_MIN_POOL_PAIRS_PRUNED = 1000
#: Default points per cloud of the exact EMD (a seeded subset): the EMD of 2048-point clouds costs 2-6 s
#: a pair on one core, 256 points 0.01-0.03 s; the subset error is measured by ``emd_check``.
DEFAULT_EMD_POINTS = 256
#: Ways of drawing the EMD subset (see :func:`subsample`).
EMD_SUBSETS = ("fps", "random")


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


def subsample(clouds: np.ndarray, points: int | None, *, seed: int = 0, method: str = "random") -> np.ndarray:
    """Each cloud reduced to ``points`` of its points, cloud ``i`` seeded ``seed + i``.

    Args:
        clouds: Clouds, shape (K, N, 3).
        points: Points to keep (``None`` or a count >= N keeps all).
        seed: Seed of cloud 0.
        method: ``"random"`` (uniform without replacement: a uniform sample of a surface stays one) or
            ``"fps"`` (farthest-point sampling from a seeded start point: evenly spread points, a
            lower-variance stand-in for the full cloud in the EMD; see :data:`EMD_SUBSETS`).

    Returns:
        Clouds, shape (K, points, 3), float64.
    """
    clouds = as_point_sets(clouds, "clouds")
    if method not in EMD_SUBSETS:
        raise MetricInputError(f"unknown subset method {method!r}; expected one of {EMD_SUBSETS}")
    if points is None or points >= clouds.shape[1]:
        return clouds
    if points < 1:
        raise MetricInputError(f"points must be >= 1, got {points}")
    if method == "random":
        idx = [np.random.default_rng(seed + i).choice(clouds.shape[1], points, replace=False)
               for i in range(len(clouds))]
        return np.stack([c[ix] for c, ix in zip(clouds, idx)])
    k, n = clouds.shape[:2]
    rows = np.arange(k)
    pick = np.zeros((k, points), np.int64)
    pick[:, 0] = [np.random.default_rng(seed + i).integers(n) for i in range(k)]
    d = ((clouds - clouds[rows, pick[:, 0]][:, None]) ** 2).sum(-1)  # (K, N) squared distance to the subset
    for j in range(1, points):  # all clouds advance together: points iterations of (K, N) work
        pick[:, j] = d.argmax(1)
        d = np.minimum(d, ((clouds - clouds[rows, pick[:, j]][:, None]) ** 2).sum(-1))
    return clouds[rows[:, None], pick]


# ----------------------------------------------------------------------------- fast exact CD


def chamfer_matrix(a, b, *, symmetric: bool = False, threads: int = 1,
                   progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """Chamfer distances (:func:`~.distances.chamfer_distance`) of every cloud pair, exact, KD-trees.

    One tree per cloud; each tree answers the nearest-neighbour queries of all the clouds it is
    compared with in one call, on ``threads`` threads (scipy releases the GIL there), so no process
    is started. Same values as ``chamfer_distance`` to round-off.

    Args:
        a: First set, shape (K, N, 3).
        b: Second set, shape (L, M, 3).
        symmetric: ``a`` and ``b`` are the same set (upper triangle computed, mirrored, zero diagonal).
        threads: Query threads.
        progress: Called as ``progress(done, total)`` in trees queried.

    Returns:
        CD [squared units], shape (K, L), float64.
    """
    from scipy.spatial import cKDTree

    a = as_point_sets(a, "a")
    b = a if symmetric else as_point_sets(b, "b")
    k, n_b = len(a), len(b)
    ab = np.zeros((k, n_b))  # mean squared NN distance a_i -> b_j
    ba = np.zeros((k, n_b))  # b_j -> a_i
    total = n_b + (0 if symmetric else k)
    done = 0
    # leafsize 32: ~15 % faster than scipy's 16 for 2048-point clouds queried by other shapes (measured)
    for j in range(n_b):
        # symmetric: every other cloud, both directions of a pair come from the two trees
        rows = np.delete(np.arange(k), j) if symmetric else np.arange(k)
        d, _ = cKDTree(b[j], leafsize=32).query(a[rows].reshape(-1, 3), workers=threads)
        ab[rows, j] = (d.reshape(len(rows), -1) ** 2).mean(1)
        done += 1
        if progress is not None:
            progress(done, total)
    if symmetric:
        out = ab + ab.T  # D[i, j] = ab[i, j] + ab[j, i] = mean(a_i -> a_j) + mean(a_j -> a_i)
        np.fill_diagonal(out, 0.0)
        return out
    for i in range(k):
        d, _ = cKDTree(a[i], leafsize=32).query(b.reshape(-1, 3), workers=threads)
        ba[i] = (d.reshape(n_b, -1) ** 2).mean(1)
        done += 1
        if progress is not None:
            progress(done, total)
    return ab + ba


# ----------------------------------------------------------------------------- pruned exact EMD


def emd_lower_bounds(x: np.ndarray, *, directions: int = 24, seed: int = 0) -> np.ndarray:
    """Lower bounds of the exact EMD between every two clouds of ``x`` (K, N, 3): (K, K) float64.

    ``W1(a, b) >= W1(a.u, b.u)`` for every unit vector ``u`` (projection is 1-Lipschitz), and the 1-D
    W1 of two equal-size samples is the mean gap of their sorted values; also ``W1 >= |mean a - mean
    b|``. The bound is the largest of these over ``directions`` fixed directions and the centroids.
    """
    k = len(x)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(directions, 3))
    u = np.concatenate([np.eye(3), u / np.linalg.norm(u, axis=1, keepdims=True)])
    proj = np.sort(np.einsum("knc,dc->kdn", x, u), axis=2)  # (K, D, N)
    cen = x.mean(1)
    out = np.zeros((k, k))
    for i in range(k):
        out[i] = np.abs(proj[i][None] - proj).mean(2).max(1)
    cd = np.linalg.norm(cen[:, None] - cen[None], axis=2)
    return np.maximum(out, cd)


def _emd_pairs(pairs: np.ndarray) -> np.ndarray:
    x = _STATE["a"]
    return np.array([emd_exact(x[i], x[j]) for i, j in pairs])


def pruned_emd_matrices(samples, reference, *, workers: int = 1, directions: int = 24,
                        progress: Callable[[int, int], None] | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Exact-EMD matrices with only the entries the generation metrics can depend on computed.

    1-NN accuracy, MMD and COV read only minima: of each cloud's row over all others (1-NN), of each
    reference's column over the samples (MMD) and of each sample's row over the references (COV).
    An entry whose lower bound (:func:`emd_lower_bounds`) exceeds every such minimum it takes part in
    cannot be one of them nor tie with one, so it is not computed (left at +inf). Pairs are computed
    in rounds in increasing order of their bound, each round tightening the minima; the metrics are
    exactly those of the full matrices.

    Args:
        samples: Clouds, shape (S, N, 3).
        reference: Clouds, shape (R, N, 3).
        workers: Processes for the assignments.
        directions: Random projection directions of the lower bound (plus the three axes).
        progress: ``progress(done, total)``: exact pairs computed, out of all S(S-1)/2 + R(R-1)/2 + SR.

    Returns:
        ``({"ss", "rr", "sr"}, stats)``: matrices (+inf where skipped, 0 on the diagonals) and
        ``{"pairs_total", "pairs_computed", "rounds"}``.
    """
    s_set = as_point_sets(samples, "samples")
    r_set = as_point_sets(reference, "reference")
    x = np.concatenate([s_set, r_set])
    n_s, n = len(s_set), len(s_set) + len(r_set)
    lab = np.r_[np.zeros(n_s, int), np.ones(n - n_s, int)]  # 0 sample, 1 reference
    lb = emd_lower_bounds(x, directions=directions)
    np.fill_diagonal(lb, np.inf)
    d = np.full((n, n), np.inf)
    known = np.zeros((n, n), bool)
    np.fill_diagonal(known, True)
    iu, ju = np.triu_indices(n, 1)
    total = len(iu)
    pool = None
    rounds = 0
    if workers > 1 and total >= _MIN_POOL_PAIRS_PRUNED:  # below that, starting processes costs more
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init,
                                   initargs=(x, x))

    def compute(pairs: np.ndarray) -> None:
        if pool is None or len(pairs) < _MIN_POOL_PAIRS_EMD:
            _init(x, x)
            vals = _emd_pairs(pairs)
        else:
            per = max(1, -(-len(pairs) // (4 * workers)))
            futs = [pool.submit(_emd_pairs, pairs[s:s + per]) for s in range(0, len(pairs), per)]
            vals = np.concatenate([f.result() for f in futs])
        d[pairs[:, 0], pairs[:, 1]] = d[pairs[:, 1], pairs[:, 0]] = vals
        known[pairs[:, 0], pairs[:, 1]] = known[pairs[:, 1], pairs[:, 0]] = True

    try:
        # seed: each cloud's lowest-bound partner in each set
        seed_pairs = set()
        for side in (0, 1):
            cols = np.flatnonzero(lab == side)
            if len(cols):
                best = cols[np.argmin(lb[:, cols], axis=1)]
                for i, j in zip(range(n), best):
                    if i != j:
                        seed_pairs.add((min(i, j), max(i, j)))
        pending = np.array(sorted(seed_pairs), np.int64).reshape(-1, 2)
        while len(pending):
            rounds += 1
            compute(pending)
            if progress is not None:
                progress(int(known[iu, ju].sum()), total)
            # minima each cloud must know: per side, and over both (1-NN)
            side_min = np.stack([np.where(lab[None] == side, d, np.inf).min(1) for side in (0, 1)], 1)  # (n, 2)
            row_min = side_min.min(1)
            # threshold of (u, side v): the side minimum where MMD / COV need it (other set), else the row minimum
            thr = np.where(lab[:, None] != np.arange(2)[None], side_min, row_min[:, None])  # (n, 2)
            need = (lb <= thr[:, lab]) | (lb <= thr[:, lab].T)
            cand = need & ~known
            ci, cj = np.nonzero(np.triu(cand, 1))
            if not len(ci):
                break
            order = np.argsort(lb[ci, cj], kind="stable")
            # the lowest bounds first: a round of about a quarter of the candidates (at least a few per
            # worker) tightens the minima before the rest is judged again
            take = order[: max(8 * max(workers, 1), len(order) // 4)]
            pending = np.stack([ci[take], cj[take]], 1)
    finally:
        if pool is not None:
            pool.shutdown()
    np.fill_diagonal(d, 0.0)
    mats = {"ss": d[:n_s, :n_s].copy(), "rr": d[n_s:, n_s:].copy(), "sr": d[:n_s, n_s:].copy()}
    return mats, {"pairs_total": int(total), "pairs_computed": int(known[iu, ju].sum()), "rounds": rounds}


def emd_subset_error(samples, reference, sub_s, sub_r, d_sr: np.ndarray, pairs: int) -> dict | None:
    """Relative error of the subset EMD against the exact EMD of the full clouds, on a few pairs.

    The pairs are the nearest reference of the first ``pairs`` samples (the entries the metrics read).

    Returns:
        ``{"pairs", "mean_rel_error", "max_abs_rel_error", "full_points", "seconds_per_full_pair"}``
        (relative error = subset / full - 1), or None when ``pairs`` is 0.
    """
    import time

    if pairs <= 0:
        return None
    errs = []
    t = time.perf_counter()
    for i in range(min(pairs, len(samples))):
        j = int(np.argmin(d_sr[i]))
        full = emd_exact(samples[i], reference[j])
        sub = d_sr[i, j] if np.isfinite(d_sr[i, j]) else emd_exact(sub_s[i], sub_r[j])
        errs.append(sub / full - 1.0 if full > 0 else 0.0)
    errs = np.asarray(errs)
    return {"pairs": len(errs), "mean_rel_error": float(errs.mean()), "max_abs_rel_error": float(np.abs(errs).max()),
            "full_points": int(samples.shape[1]), "seconds_per_full_pair": (time.perf_counter() - t) / len(errs)}


def evaluate_clouds(samples, reference, *, emd: str | None = "exact", cd: bool = True,
                    emd_points: int | None = None, emd_subset: str = "fps", prune: bool = True,
                    emd_check: int = 0, seed: int = 0, workers: int = 1,
                    cache_dir: str | os.PathLike | None = None, device=None, ties: str = "fractional",
                    progress: Callable[[str, int, int], None] | None = None,
                    emd_kwargs: dict | None = None) -> GenerationMetrics:
    """1-NN, MMD and COV under CD and EMD between two sets of clouds, fast on CPUs.

    * CD: exact, on all points, by KD-trees (:func:`chamfer_matrix`, ``workers`` threads).
    * ``emd="exact"``: the exact EMD of seeded ``emd_points``-point subsets of each cloud (default
      :data:`DEFAULT_EMD_POINTS`; ``emd_subset`` "fps" = farthest-point, or "random"), only the
      entries the metrics depend on (``prune``, :func:`pruned_emd_matrices`; same metrics as the
      full matrices). ``emd_check`` pairs are also solved at all N points and the relative error of
      the subset EMD against them is returned in ``meta["emd_check"]``.
    * ``emd="approx"``: the Sinkhorn dual bound on ``emd_points`` (default all) points, on ``device``.

    Args:
        samples: Generated clouds, shape (S, N, 3).
        reference: Reference clouds, shape (R, N, 3).
        emd: ``"exact"``, ``"approx"`` or None (no EMD).
        cd: Compute the CD metrics.
        emd_points: Points per cloud for the EMD (None: the default of the kind). EMD values at
            different point counts are not comparable (fewer points: usually larger EMD).
        emd_subset: How the EMD subset is drawn, ``"fps"`` (default) or ``"random"``.
        prune: Skip the exact-EMD entries no metric can depend on.
        emd_check: Pairs also solved exactly at all N points to measure the subset error (each costs
            ~2-6 s at 2048 points on one core).
        seed: Seed of the EMD subsets (references use ``seed + 1_000_003``).
        workers: Processes for the exact EMD, threads for the CD.
        cache_dir: Folder of cached matrices.
        device: torch device of the approximate EMD.
        ties: 1-NN tie rule.
        progress: ``progress(stage, done, total)``, stage ``"cd"`` / ``"emd_exact"`` / ``"emd_approx"``.
        emd_kwargs: Keywords of the approximate EMD.

    Returns:
        :class:`GenerationMetrics`; ``meta`` has samples, references, points, emd, emd_points,
        emd_kind (a sentence), emd_pairs (computed / total), emd_check, ties.
    """
    if emd not in (None, "approx", "exact"):
        raise MetricInputError(f"emd must be 'approx', 'exact' or None, got {emd!r}")
    if emd_subset not in EMD_SUBSETS:
        raise MetricInputError(f"emd_subset must be one of {EMD_SUBSETS}, got {emd_subset!r}")
    samples = as_point_sets(samples, "samples")
    reference = as_point_sets(reference, "reference")
    if samples.shape[1] != reference.shape[1]:
        raise MetricInputError(f"samples have {samples.shape[1]} points per cloud, references "
                               f"{reference.shape[1]}")
    if emd_points is not None and emd_points < 1:
        raise MetricInputError(f"emd_points must be >= 1, got {emd_points}")
    workers = max(1, int(workers))
    n_pts = int(samples.shape[1])
    if emd_points is None:
        emd_points = DEFAULT_EMD_POINTS if emd == "exact" else n_pts
    e_pts = min(int(emd_points), n_pts)
    meta = {"samples": len(samples), "references": len(reference), "points": n_pts, "emd": emd,
            "emd_points": e_pts if emd else None, "ties": ties}
    result = GenerationMetrics(meta=meta)

    def cb(stage):
        return None if progress is None else (lambda done, total: progress(stage, done, total))

    if cd:
        mats = _cached(cache_dir, "cd", samples, reference, {}, lambda: {
            "sr": chamfer_matrix(samples, reference, threads=workers, progress=cb("cd")),
            "ss": chamfer_matrix(samples, samples, symmetric=True, threads=workers, progress=cb("cd")),
            "rr": chamfer_matrix(reference, reference, symmetric=True, threads=workers, progress=cb("cd"))})
        _set(result, "cd", metrics_from_distances(mats["ss"], mats["rr"], mats["sr"], ties=ties))
    if emd:
        method = emd_subset if e_pts < n_pts else "random"
        s = subsample(samples, e_pts, seed=seed, method=method)
        r = subsample(reference, e_pts, seed=seed + 1_000_003, method=method)
        if emd == "exact":
            stats = {}

            def run():
                if prune:
                    m, st = pruned_emd_matrices(s, r, workers=workers, progress=cb("emd_exact"))
                    stats.update(st)
                    return m
                kw = {"metric": "emd_exact", "workers": workers, "progress": cb("emd_exact")}
                return {"ss": distance_matrix(s, s, symmetric=True, **kw),
                        "rr": distance_matrix(r, r, symmetric=True, **kw), "sr": distance_matrix(s, r, **kw)}

            mats = _cached(cache_dir, f"emd_exact{'_pruned' if prune else ''}", s, r, {}, run)
            sub = f"{e_pts}-point {'farthest-point' if method == 'fps' else 'random'} subsets" if e_pts < n_pts \
                else f"all {n_pts} points"
            meta["emd_kind"] = (f"exact EMD (optimal assignment, scipy) on {sub}"
                                + (", only the entries the metrics read" if prune else ""))
            if stats:
                meta["emd_pairs"] = {"computed": stats["pairs_computed"], "total": stats["pairs_total"]}
            if emd_check and e_pts < n_pts:
                meta["emd_check"] = emd_subset_error(samples, reference, s, r, mats["sr"], emd_check)
        else:
            kw = {"metric": "emd_approx", "device": device, "cache_dir": cache_dir, "emd_kwargs": emd_kwargs,
                  "progress": cb("emd_approx")}
            mats = {"ss": distance_matrix(s, s, symmetric=True, **kw),
                    "rr": distance_matrix(r, r, symmetric=True, **kw), "sr": distance_matrix(s, r, **kw)}
            meta["emd_kind"] = (f"Sinkhorn lower bound of the EMD (torch, {device or 'cpu'}) on "
                                + (f"{e_pts}-point random subsets" if e_pts < n_pts else f"all {n_pts} points"))
        _set(result, "emd", metrics_from_distances(mats["ss"], mats["rr"], mats["sr"], ties=ties))
    return result


def _set(result: GenerationMetrics, tag: str, m: dict) -> None:
    setattr(result, f"one_nn_{tag}", m["1nn"])
    setattr(result, f"mmd_{tag}", m["mmd"])
    setattr(result, f"cov_{tag}", m["cov"])


def _cached(cache_dir, metric: str, a: np.ndarray, b: np.ndarray, params: dict, make) -> dict[str, np.ndarray]:
    """The three matrices from ``cache_dir/<metric>-set-<key>.npz``, or ``make()`` them and store them."""
    if cache_dir is None:
        return make()
    path = Path(cache_dir) / f"{metric}-set-{cache_key(a, b, metric, params)[:20]}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: np.array(z[k], dtype=np.float64) for k in ("ss", "rr", "sr")}
    mats = make()
    from nvmg_warp._io import write_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, lambda p: np.savez(p, **mats))
    return mats


__all__ = ["DEFAULT_EMD_POINTS", "EMD_SUBSETS", "distance_matrix", "subsample", "chamfer_matrix", "emd_lower_bounds",
           "pruned_emd_matrices", "emd_subset_error", "evaluate_clouds"]

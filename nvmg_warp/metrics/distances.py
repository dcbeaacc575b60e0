"""Distances between point clouds: Chamfer, exact EMD, approximate EMD, batched pairwise matrices.

Conventions follow the point-cloud generation literature (PointFlow, PVD), so that numbers are
comparable with their tables:

* **Chamfer distance (CD)** is the sum of the two *mean squared* nearest-neighbour distances,
  ``mean_i min_j |a_i - b_j|^2 + mean_j min_i |a_i - b_j|^2`` (squared, not square-rooted).
* **Earth mover's distance (EMD)** is the mean *Euclidean* (not squared) distance under the optimal
  one-to-one matching of two equal-size clouds, ``min_pi mean_i |a_i - b_pi(i)|``.

Two EMDs are implemented, and **their numbers are not interchangeable** (report which one you used):

* ``"exact"``: :func:`emd_exact`, the optimal assignment by the Hungarian-type solver
  :func:`scipy.optimize.linear_sum_assignment` (CPU, float64). About 0.2-1 s per pair of
  2048-point clouds: fine for tests and small sets, slow for 500 x 500 matrices.
* ``"approx"``: :func:`emd_approx`, entropic optimal transport (log-domain Sinkhorn with
  epsilon-scaling) in torch, batched, **meant for the GPU**: a 2048-point pair costs ~250 sweeps
  over a 2048 x 2048 matrix, which on a CPU is far slower than the exact solver (measured on a
  loaded 2-CPU VM, one thread: 141 s vs 4.2 s per 2048-point pair). The final potentials are
  c-transformed into a feasible dual solution of the *unregularised* problem, so the value is a
  certified **lower bound**: ``emd_approx <= emd_exact`` up to round-off, 0.1-1.5 % below at the
  default settings (measured: 0.2 % at 256-512 points, 1.1-1.4 % at 2048; tests require 2 %).
  PointFlow/PVD use a third one (the CUDA ``approxmatch`` of Fan et al. 2017), an *upper* bound
  usually a few percent above exact; none of the three give identical numbers.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from nvmg_warp.errors import NvmgError

#: Bump when a distance definition changes so that stale cache files are not reused.
CACHE_VERSION = 1

#: Metric names accepted by :func:`pairwise_distances`.
METRICS = ("cd", "emd_exact", "emd_approx")


class MetricInputError(NvmgError, ValueError):
    """Point sets for a metric are malformed: wrong shape, empty, non-finite, unequal sizes."""


def _as_cloud(a, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise MetricInputError(f"{name}: expected a point cloud of shape (N>0, 3), got {a.shape}")
    a = a.astype(np.float64, copy=False)
    if not np.isfinite(a).all():
        raise MetricInputError(f"{name}: contains NaN/inf coordinates")
    return a


def as_point_sets(x, name: str = "points") -> np.ndarray:
    """Return ``x`` as a batch of clouds, shape (K, N, 3), float64, or raise :class:`MetricInputError`.

    Args:
        x: Array-like of shape (K, N, 3), or a sequence of K arrays of shape (N, 3).
        name: Name used in error messages.
    """
    try:
        a = np.asarray(x, dtype=np.float64)
    except ValueError as exc:  # ragged sequence
        raise MetricInputError(f"{name}: clouds must all have the same point count ({exc})") from None
    if a.ndim != 3 or a.shape[2] != 3:
        raise MetricInputError(f"{name}: expected shape (K, N, 3), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise MetricInputError(f"{name}: empty set, shape {a.shape}")
    if not np.isfinite(a).all():
        raise MetricInputError(f"{name}: contains NaN/inf coordinates")
    return a


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances, shape (N, M), float64 (direct differences, no cancellation)."""
    return ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)


def chamfer_distance(a, b) -> float:
    """Chamfer distance between two clouds (PointFlow convention: sum of mean *squared* NN distances).

    Args:
        a: Points [m], shape (N, 3).
        b: Points [m], shape (M, 3); M may differ from N.

    Returns:
        ``mean_i min_j |a_i-b_j|^2 + mean_j min_i |a_i-b_j|^2`` [m^2], float.

    >>> chamfer_distance([[0.0, 0, 0]], [[0.0, 0, 2]])
    8.0
    """
    a, b = _as_cloud(a, "a"), _as_cloud(b, "b")
    d = np.full(len(a), np.inf)
    e = np.full(len(b), np.inf)
    for s in range(0, len(a), 1024):  # bounded memory
        blk = _sq_dists(a[s:s + 1024], b)
        d[s:s + 1024] = blk.min(1)
        e = np.minimum(e, blk.min(0))
    return float(d.mean() + e.mean())


def hausdorff_distance(a, b) -> float:
    """Symmetric Hausdorff distance [m] between two clouds: ``max(max_i min_j, max_j min_i) |a_i-b_j|``."""
    from scipy.spatial import cKDTree

    a, b = _as_cloud(a, "a"), _as_cloud(b, "b")
    return float(max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max()))


def emd_exact(a, b) -> float:
    """Exact EMD: mean Euclidean distance under the optimal bijection (scipy ``linear_sum_assignment``).

    Args:
        a: Points [m], shape (N, 3).
        b: Points [m], shape (N, 3) (same N: EMD is a matching).

    Returns:
        ``min_pi mean_i |a_i - b_pi(i)|`` [m], float64.

    >>> emd_exact([[0.0, 0, 0], [1, 0, 0]], [[1.0, 0, 1], [0, 0, 1]])
    1.0
    """
    from scipy.optimize import linear_sum_assignment

    a, b = _as_cloud(a, "a"), _as_cloud(b, "b")
    if len(a) != len(b):
        raise MetricInputError(f"EMD needs clouds of equal size, got {len(a)} and {len(b)}")
    cost = np.sqrt(_sq_dists(a, b))
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def _torch_device(device):
    import torch

    if device is None or device == "":
        return torch.device("cpu")
    return torch.device(device)


def _logsumexp(x, dim: int, floor: float):
    """``logsumexp`` with the exponents floored at ``-floor`` below the maximum.

    Terms below ``exp(-floor)`` relative to the largest are negligible at this precision; the floor
    keeps ``exp`` out of the subnormal range, which is 5-20x slower on CPUs.
    """
    m = x.amax(dim, keepdim=True)
    return (m + (x - m).clamp_min(-floor).exp().sum(dim, keepdim=True).log()).squeeze(dim)


def emd_approx_batch(a, b, *, eps: float = 1e-3, scaling: float = 0.7, iters_per_eps: int = 10,
                     final_iters: int = 50, device=None, dtype=None, bounds: bool = False):
    """Approximate EMD of B cloud pairs at once (entropic OT, log-domain Sinkhorn, rounded plan).

    Uniform weights ``1/N`` on both sides. The regularisation starts at the cloud diameter and is
    multiplied by ``scaling`` down to ``eps * diameter`` (epsilon-scaling), with ``iters_per_eps``
    Sinkhorn sweeps per level and ``final_iters`` at the last one. The final potentials are
    c-transformed into a feasible solution of the *unregularised* dual, whose value is returned: a
    certified lower bound of the exact EMD (``<= emd_exact``), 0.1-1.5 % below it at the defaults.

    Args:
        a: Points [m], shape (B, N, 3), torch tensor or array.
        b: Points [m], shape (B, N, 3).
        eps: Final regularisation relative to the diameter of the pair.
        scaling: Epsilon-scaling factor in (0, 1).
        iters_per_eps: Sinkhorn sweeps per intermediate level.
        final_iters: Sinkhorn sweeps at the final level.
        device: torch device (``"cpu"``, ``"cuda"``, ...); default cpu.
        dtype: torch dtype; default float64 on CPU, float32 on CUDA.
        bounds: Also return an upper bound: the cost of the Sinkhorn plan rounded onto the
            transport polytope (a feasible plan, so ``>= emd_exact``; looser, a few percent).

    Returns:
        Approximate EMD [m] per pair (the dual lower bound), torch tensor of shape (B,), on
        ``device``; with ``bounds=True`` the pair ``(lower, upper)``.
    """
    import torch

    dev = _torch_device(device)
    if dtype is None:
        dtype = torch.float32 if dev.type == "cuda" else torch.float64
    a = torch.as_tensor(a, dtype=dtype, device=dev)
    b = torch.as_tensor(b, dtype=dtype, device=dev)
    if a.ndim != 3 or a.shape != b.shape or a.shape[-1] != 3:
        raise MetricInputError(f"emd_approx: expected two (B, N, 3) batches of equal shape, "
                               f"got {tuple(a.shape)} and {tuple(b.shape)}")
    if not 0.0 < scaling < 1.0 or eps <= 0.0:
        raise MetricInputError(f"emd_approx: need eps > 0 and 0 < scaling < 1, got {eps}, {scaling}")
    n = a.shape[1]
    cost = torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")  # (B, N, N) Euclidean
    diam = cost.amax(dim=(1, 2), keepdim=True).clamp_min(torch.finfo(dtype).tiny)  # (B,1,1)
    log_w = -float(np.log(n))
    f = torch.zeros(a.shape[:2], dtype=dtype, device=dev)  # (B, N) potentials of a
    g = torch.zeros_like(f)
    levels = []
    e = 1.0
    while e > eps:
        levels.append(e)
        e *= scaling
    levels.append(eps)
    floor = 80.0 if dtype in (torch.float32, torch.float16, torch.bfloat16) else 500.0
    for li, e in enumerate(levels):
        ee = e * diam  # (B,1,1)
        sweeps = final_iters if li == len(levels) - 1 else iters_per_eps
        for _ in range(sweeps):
            f = -ee[..., 0] * _logsumexp((g[:, None, :] - cost) / ee + log_w, 2, floor)
            g = -ee[..., 0] * _logsumexp((f[:, :, None] - cost) / ee + log_w, 1, floor)
    # c-transform the potentials into a feasible pair of the unregularised dual (f_i + g_j <= C_ij):
    # its value is a lower bound of the exact EMD (weak duality) and tight as Sinkhorn converges.
    g = (cost - f[:, :, None]).amin(1)
    f = (cost - g[:, None, :]).amin(2)
    lower = f.mean(1) + g.mean(1)
    if not bounds:
        return lower
    # the Sinkhorn plan rounded onto {P >= 0, P 1 = 1/N, P^T 1 = 1/N} (Altschuler, Weed, Rigollet
    # 2017, Alg. 2) is feasible, so its cost is an upper bound of the exact EMD.
    ee = levels[-1] * diam
    plan = torch.exp((f[:, :, None] + g[:, None, :] - cost) / ee + 2 * log_w)
    r = 1.0 / n
    plan = plan * torch.clamp(r / plan.sum(2, keepdim=True).clamp_min(1e-300), max=1.0)
    plan = plan * torch.clamp(r / plan.sum(1, keepdim=True).clamp_min(1e-300), max=1.0)
    err_r = r - plan.sum(2)
    err_c = r - plan.sum(1)
    mass = err_r.sum(1).clamp_min(1e-300)[:, None, None]
    plan = plan + err_r[:, :, None] * err_c[:, None, :] / mass
    return lower, (plan * cost).sum(dim=(1, 2))


def emd_approx(a, b, **kwargs) -> float:
    """Approximate EMD of one pair (see :func:`emd_approx_batch` for the method and keywords).

    Args:
        a: Points [m], shape (N, 3).
        b: Points [m], shape (N, 3).
        **kwargs: Passed to :func:`emd_approx_batch` (``eps``, ``device``, ...).

    Returns:
        Approximate EMD [m], float; ``<= emd_exact(a, b)`` up to round-off.
    """
    a, b = _as_cloud(a, "a"), _as_cloud(b, "b")
    if len(a) != len(b):
        raise MetricInputError(f"EMD needs clouds of equal size, got {len(a)} and {len(b)}")
    return float(emd_approx_batch(a[None], b[None], **kwargs)[0])


def _chamfer_batch(x, ys):
    """CD of one cloud ``x`` (N,3) against a batch ``ys`` (B,M,3), torch tensors -> (B,)."""
    import torch

    d = torch.cdist(x[None].expand(ys.shape[0], -1, -1), ys,
                    compute_mode="donot_use_mm_for_euclid_dist") ** 2
    return d.amin(2).mean(1) + d.amin(1).mean(1)


def cache_key(a: np.ndarray, b: np.ndarray, metric: str, params: dict) -> str:
    """SHA-256 hex digest of the two point sets (bytes and shapes), the metric and its parameters."""
    h = hashlib.sha256()
    for x in (a, b):
        x = np.ascontiguousarray(x, dtype=np.float64)
        h.update(repr(x.shape).encode())
        h.update(x.tobytes())
    h.update(json.dumps({"metric": metric, "params": params, "version": CACHE_VERSION},
                        sort_keys=True, default=str).encode())
    return h.hexdigest()


def validated_pair_sets(a, b, metric: str, symmetric: bool) -> tuple[np.ndarray, np.ndarray]:
    """Both point-set stacks as ``(n, P, 3)`` float arrays, checked for what ``metric`` needs."""
    a = as_point_sets(a, "a")
    b = as_point_sets(b, "b")
    if metric != "cd" and a.shape[1] != b.shape[1]:
        raise MetricInputError(f"EMD needs equal point counts, got {a.shape[1]} and {b.shape[1]}")
    if symmetric and a.shape != b.shape:
        raise MetricInputError("symmetric=True needs two sets of the same shape")
    return a, b


def pairwise_distances(a, b, *, metric: str = "cd", batch_size: int = 32, device=None,
                       cache_dir: str | Path | None = None, symmetric: bool | None = None,
                       progress: Callable[[int, int], None] | None = None,
                       emd_kwargs: dict | None = None) -> np.ndarray:
    """Distance matrix between two sets of clouds, batched, optionally cached on disk.

    Args:
        a: First set, shape (K, N, 3) or a sequence of (N, 3) arrays.
        b: Second set, shape (L, N, 3).
        metric: ``"cd"`` (:func:`chamfer_distance`), ``"emd_exact"`` (:func:`emd_exact`) or
            ``"emd_approx"`` (:func:`emd_approx_batch`).
        batch_size: Clouds of ``b`` per torch call (CD), cloud pairs per call (EMD).
        device: torch device for CD and approximate EMD (default cpu); exact EMD is always CPU.
        cache_dir: If given, the matrix is loaded from / saved to
            ``cache_dir/<metric>-<sha256[:20]>.npz`` keyed by :func:`cache_key`.
        symmetric: Compute only the upper triangle and mirror it (default: when ``a is b``).
            CD and exact EMD are symmetric; the approximate EMD is symmetric up to its tolerance.
        progress: Called as ``progress(done, total)`` with counts of cloud pairs.
        emd_kwargs: Keywords for :func:`emd_approx_batch`.

    Returns:
        Distances, shape (K, L), float64 ([m^2] for CD, [m] for EMD).
    """
    import torch

    if metric not in METRICS:
        raise MetricInputError(f"unknown metric {metric!r}; expected one of {METRICS}")
    if symmetric is None:
        symmetric = a is b
    a, b = validated_pair_sets(a, b, metric, symmetric)
    emd_kwargs = dict(emd_kwargs or {})
    params = {"emd": emd_kwargs} if metric == "emd_approx" else {}
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{metric}-{cache_key(a, b, metric, params)[:20]}.npz"
        if path.is_file():
            with np.load(path) as z:
                return np.array(z["distances"], dtype=np.float64)

    k, n_b = len(a), len(b)
    out = np.full((k, n_b), np.nan)
    if symmetric:
        ii, jj = np.triu_indices(k)
    else:
        ii, jj = np.divmod(np.arange(k * n_b), n_b)
    total = len(ii)
    dev = _torch_device(device)
    dtype = torch.float32 if dev.type == "cuda" else torch.float64
    if metric == "cd":  # one cloud of a against a batch of b: rows, then columns
        bt = torch.as_tensor(b, dtype=dtype, device=dev)
        done = 0
        for i in range(k):
            xi = torch.as_tensor(a[i], dtype=dtype, device=dev)
            start = i if symmetric else 0
            for s in range(start, n_b, batch_size):
                e = min(s + batch_size, n_b)
                out[i, s:e] = _chamfer_batch(xi, bt[s:e]).double().cpu().numpy()
                done += e - s
                if progress is not None:
                    progress(done, total)
    else:  # EMD: any batch of (i, j) pairs at once
        if metric == "emd_approx":
            at = torch.as_tensor(a, dtype=dtype, device=dev)
            bt = at if symmetric else torch.as_tensor(b, dtype=dtype, device=dev)
        for s in range(0, total, batch_size):
            bi, bj = ii[s:s + batch_size], jj[s:s + batch_size]
            if metric == "emd_exact":
                vals = np.array([emd_exact(a[i], b[j]) for i, j in zip(bi, bj)])
            else:
                xa = at[torch.as_tensor(bi, device=dev)]
                xb = bt[torch.as_tensor(bj, device=dev)]
                vals = emd_approx_batch(xa, xb, device=dev, dtype=dtype, **emd_kwargs).double().cpu().numpy()
            out[bi, bj] = vals
            if progress is not None:
                progress(s + len(bi), total)
    if symmetric:
        iu = np.triu_indices(k, 1)
        out[iu[1], iu[0]] = out[iu]
    if path is not None:
        from nvmg_warp._io import write_atomic

        def _write(p: Path) -> None:
            np.savez(p, distances=out, metric=metric)

        write_atomic(path, _write)
    return out


def pairwise_distance_sets(samples, reference, *, metric: str, **kwargs) -> dict[str, np.ndarray]:
    """The three matrices the generation metrics need: ``ss`` (S,S), ``rr`` (R,R), ``sr`` (S,R).

    Args:
        samples: Generated clouds, shape (S, N, 3).
        reference: Reference clouds, shape (R, N, 3).
        metric: See :func:`pairwise_distances`.
        **kwargs: Passed to :func:`pairwise_distances` (``device``, ``cache_dir``, ``progress``...).
    """
    samples = as_point_sets(samples, "samples")
    reference = as_point_sets(reference, "reference")
    return {
        "sr": pairwise_distances(samples, reference, metric=metric, symmetric=False, **kwargs),
        "ss": pairwise_distances(samples, samples, metric=metric, symmetric=True, **kwargs),
        "rr": pairwise_distances(reference, reference, metric=metric, symmetric=True, **kwargs),
    }


__all__: Sequence[str] = [
    "METRICS", "MetricInputError", "as_point_sets", "chamfer_distance", "hausdorff_distance", "emd_exact",
    "emd_approx", "emd_approx_batch", "pairwise_distances", "pairwise_distance_sets", "cache_key",
]

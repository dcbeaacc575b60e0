"""Generation metrics between a generated and a reference set of point clouds (paper §4.1, appendix).

1-NN accuracy, MMD and COV, computed from distance matrices exactly as PointFlow
(``metrics/evaluation_metrics.py``: ``knn`` with k=1, ``lgan_mmd_cov``) and PVD compute them:

* **1-NN accuracy** (lower is better, 50 % is ideal): stack samples S and references R into one set
  of ``|S| + |R|`` clouds, set the diagonal of their distance matrix to +inf, and count the share of
  clouds whose nearest neighbour carries the same label (sample/reference). Two independent draws
  of one distribution give about 50 %; a generator that copies the references gives 0 % (each copy's
  nearest neighbour is its original); well separated sets give 100 %.

  *Ties* (several nearest neighbours at the same distance, e.g. duplicate clouds):
  ``ties="fractional"`` (default) credits the share of same-label clouds among all tied nearest
  neighbours, i.e. the expectation under a uniformly random tie-break, so the value does not depend
  on the order of the clouds; a set whose clouds are all identical scores ``(n-1)/(2n-1) ~ 50 %``.
  ``ties="first"`` takes the lowest index in the stacked order [R, S] (PointFlow puts references
  first; its ``torch.topk`` leaves the order of ties unspecified). Distances within ``tie_rtol``
  relative of the minimum count as tied.
* **MMD** (minimum matching distance, lower is better): mean over references of the distance to the
  nearest sample, ``mean_r min_s D[s, r]``.
* **COV** (coverage, higher is better): share of references that are the nearest reference of at
  least one sample, ``|{argmin_r D[s, r] : s}| / |R|`` (ties: the lowest reference index).

Low-level functions return fractions in [0, 1]; :func:`evaluate_generation` reports accuracies and
coverages in percent, the convention of the paper's tables.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .distances import MetricInputError, as_point_sets, pairwise_distance_sets

#: Keys of :meth:`GenerationMetrics.to_dict` (JSON output of ``nvmg-warp eval generation``): the six
#: metrics, then the kind of EMD that was run (a sentence, or None) and its points per cloud.
RESULT_KEYS = ("1nn_cd", "1nn_emd", "mmd_cd", "mmd_emd", "cov_cd", "cov_emd", "emd", "emd_points")


def _check_matrix(d, name: str, shape: tuple[int | None, int | None] = (None, None)) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise MetricInputError(f"{name}: expected a non-empty 2-D distance matrix, got shape {d.shape}")
    for ax, want in enumerate(shape):
        if want is not None and d.shape[ax] != want:
            raise MetricInputError(f"{name}: expected {want} along axis {ax}, got shape {d.shape}")
    if np.isnan(d).any():
        raise MetricInputError(f"{name}: contains NaN")
    return d


def one_nn_accuracy(d_ss, d_rr, d_sr, *, ties: str = "fractional", tie_rtol: float = 0.0) -> float:
    """Leave-one-out 1-nearest-neighbour two-sample classifier accuracy, in [0, 1].

    Args:
        d_ss: Sample-sample distances, shape (S, S).
        d_rr: Reference-reference distances, shape (R, R).
        d_sr: Sample-reference distances, shape (S, R).
        ties: ``"fractional"`` (expected accuracy under a uniform random tie-break) or ``"first"``
            (lowest index in the stacked order [references, samples], as PointFlow stacks them).
        tie_rtol: Distances ``<= min * (1 + tie_rtol)`` count as tied (default exact equality).

    Returns:
        Share of the ``S + R`` clouds whose nearest other cloud has the same label.

    >>> one_nn_accuracy([[0, 1], [1, 0]], [[0, 2], [2, 0]], [[5, 5], [5, 5]])
    1.0
    """
    if ties not in ("fractional", "first"):
        raise MetricInputError(f"ties must be 'fractional' or 'first', got {ties!r}")
    d_sr = _check_matrix(d_sr, "d_sr")
    s, r = d_sr.shape
    d_ss = _check_matrix(d_ss, "d_ss", (s, s))
    d_rr = _check_matrix(d_rr, "d_rr", (r, r))
    m = np.block([[d_rr, d_sr.T], [d_sr, d_ss]])  # references first, as PointFlow's knn(Mxx=rr)
    np.fill_diagonal(m, np.inf)
    label = np.concatenate([np.ones(r, bool), np.zeros(s, bool)])
    if ties == "first":
        nn = np.argmin(m, axis=1)
        return float(np.mean(label[nn] == label))
    mins = m.min(axis=1, keepdims=True)
    tied = m <= mins * (1.0 + tie_rtol) if tie_rtol else m == mins
    same = (tied & (label[None, :] == label[:, None])).sum(1)
    return float(np.mean(same / tied.sum(1)))


def minimum_matching_distance(d_sr) -> float:
    """MMD: mean over references of the distance to the nearest sample, ``mean_r min_s D[s, r]``.

    Args:
        d_sr: Sample-reference distances, shape (S, R).
    """
    d = _check_matrix(d_sr, "d_sr")
    return float(d.min(axis=0).mean())


def coverage(d_sr) -> float:
    """COV: share of references that are the nearest reference of some sample, in [0, 1].

    Args:
        d_sr: Sample-reference distances, shape (S, R). Ties go to the lowest reference index.
    """
    d = _check_matrix(d_sr, "d_sr")
    return float(len(np.unique(np.argmin(d, axis=1))) / d.shape[1])


@dataclass
class GenerationMetrics:
    """Generation metrics of one sample set against one reference set.

    Attributes:
        one_nn_cd: 1-NN accuracy under CD [%] (50 ideal), or None if CD was not computed.
        one_nn_emd: 1-NN accuracy under EMD [%].
        mmd_cd: MMD under CD [m^2] (PointFlow tables often print it x 10^3).
        mmd_emd: MMD under EMD [m] (often printed x 10^2).
        cov_cd: Coverage under CD [%].
        cov_emd: Coverage under EMD [%].
        meta: sample/reference counts, point count, EMD method, tie rule.
    """

    one_nn_cd: float | None = None
    one_nn_emd: float | None = None
    mmd_cd: float | None = None
    mmd_emd: float | None = None
    cov_cd: float | None = None
    cov_emd: float | None = None
    meta: dict = field(default_factory=dict)

    def to_dict(self, *, meta: bool = False) -> dict:
        """The six metrics, the EMD kind and point count under :data:`RESULT_KEYS` (plus ``meta`` if asked)."""
        d = asdict(self)
        m = self.meta
        kind = m.get("emd_kind") or m.get("emd")
        out = {"1nn_cd": d["one_nn_cd"], "1nn_emd": d["one_nn_emd"], "mmd_cd": d["mmd_cd"],
               "mmd_emd": d["mmd_emd"], "cov_cd": d["cov_cd"], "cov_emd": d["cov_emd"],
               "emd": kind, "emd_points": m.get("emd_points") if kind else None}
        if meta:
            out["meta"] = dict(self.meta)
        return out


def metrics_from_distances(d_ss, d_rr, d_sr, *, ties: str = "fractional") -> dict[str, float]:
    """1-NN accuracy [%], MMD and COV [%] from the three distance matrices of one metric.

    Args:
        d_ss: (S, S) sample-sample distances.
        d_rr: (R, R) reference-reference distances.
        d_sr: (S, R) sample-reference distances.
        ties: Tie rule of :func:`one_nn_accuracy`.

    Returns:
        ``{"1nn": %, "mmd": distance, "cov": %}``.
    """
    return {"1nn": 100.0 * one_nn_accuracy(d_ss, d_rr, d_sr, ties=ties),
            "mmd": minimum_matching_distance(d_sr),
            "cov": 100.0 * coverage(d_sr)}


def evaluate_generation(samples, reference, *, emd: str | None = "auto", cd: bool = True,
                        points: int = 2048, seed: int = 0, device=None, batch_size: int = 32,
                        cache_dir: str | Path | None = None, ties: str = "fractional",
                        progress: Callable[[str, int, int], None] | None = None,
                        emd_kwargs: dict | None = None, emd_points: int | None = None,
                        emd_subset: str = "fps", emd_check: int = 3, workers: int | None = None,
                        prune: bool = True) -> GenerationMetrics:
    """1-NN, MMD and COV under CD and EMD between generated samples and references.

    This is the one entry point behind ``nvmg-warp eval generation``; the model-driven variant
    (``--category chair --n 500``) only has to produce ``samples`` (e.g. surface points of the
    generated meshes, shape (n, 2048, 3)) and the held-out ``reference`` set, then call this.

    On a CPU (``emd`` "exact") the work is :func:`nvmg_warp.metrics.parallel.evaluate_clouds`: CD
    exact on all points by KD-trees, and the exact EMD of ``emd_points``-point farthest-point subsets
    (default 256) for only the matrix entries the minima can depend on, plus ``emd_check`` pairs
    solved on all points to measure the subset's error (``meta["emd_check"]``). 100 vs 100 clouds of
    2048 points: about 3 CPU-minutes (see ``benchmarks/generation.py --eval-timing``). The
    approximate EMD (Sinkhorn, for CUDA devices) keeps the torch path.

    Args:
        samples: Generated clouds: array (S, N, 3), a sequence of (N, 3) arrays, or a path (folder
            of meshes / ``.npy`` / ``.npz``, or one ``.npz``) read by
            :func:`nvmg_warp.metrics.io.load_point_sets`.
        reference: Reference clouds, same forms, same point count N.
        emd: ``"approx"`` (Sinkhorn dual bound, torch, for CUDA devices), ``"exact"`` (scipy
            Hungarian, CPU), ``"auto"`` (approx on a CUDA ``device``, else exact) or None (skip EMD).
            The two are not comparable (see :mod:`.distances`); ``meta["emd_kind"]`` says what ran.
        cd: Compute the Chamfer-distance metrics.
        points: Points sampled per shape when loading from a path.
        seed: Sampling seed when loading from a path (references use ``seed + REFERENCE_SEED_OFFSET``),
            and seed of the EMD subsets.
        device: torch device for CD / approximate EMD.
        batch_size: Clouds per torch call (approximate EMD).
        cache_dir: Folder for cached distance matrices (``.npz`` keyed by content hash).
        ties: Tie rule of :func:`one_nn_accuracy`.
        progress: Called as ``progress(stage, done, total)``, stage in
            ``{"cd", "emd_approx", "emd_exact"}``.
        emd_kwargs: Keywords for :func:`~nvmg_warp.metrics.distances.emd_approx_batch`.
        emd_points: Points per cloud for the EMD (exact: default 256; approx: default all).
        emd_subset: ``"fps"`` (farthest-point, default) or ``"random"`` subsets for the EMD.
        emd_check: Pairs also solved exactly on all points to measure the subset EMD's error.
        workers: CPU processes / threads (default: all cores).
        prune: Exact EMD only for the entries the metrics can depend on (same results).

    Returns:
        :class:`GenerationMetrics` (accuracies and coverages in percent).
    """
    import os

    from .io import REFERENCE_SEED_OFFSET, load_point_sets
    from .parallel import evaluate_clouds

    if emd not in (None, "auto", "approx", "exact"):
        raise MetricInputError(f"emd must be 'auto', 'approx', 'exact' or None, got {emd!r}")
    if emd == "auto":
        emd = "approx" if str(device or "cpu").startswith("cuda") else "exact"
    if isinstance(samples, (str, Path)):
        samples = load_point_sets(samples, points=points, seed=seed)
    if isinstance(reference, (str, Path)):
        reference = load_point_sets(reference, points=points, seed=seed + REFERENCE_SEED_OFFSET)
    samples = as_point_sets(samples, "samples")
    reference = as_point_sets(reference, "reference")
    if samples.shape[1] != reference.shape[1]:
        raise MetricInputError(f"samples have {samples.shape[1]} points per cloud, references "
                               f"{reference.shape[1]}: resample them to the same count")
    if emd != "approx":
        res = evaluate_clouds(samples, reference, emd=emd, cd=cd, emd_points=emd_points, emd_subset=emd_subset,
                              prune=prune, emd_check=emd_check, seed=seed,
                              workers=workers or os.cpu_count() or 1, cache_dir=cache_dir, ties=ties,
                              progress=progress)
        return res
    n_pts = int(samples.shape[1])
    e_pts = n_pts if emd_points is None else min(int(emd_points), n_pts)
    result = GenerationMetrics(meta={"samples": len(samples), "references": len(reference),
                                     "points": n_pts, "emd": emd, "emd_points": e_pts, "ties": ties})
    stages = (["cd"] if cd else []) + ["emd_approx"]
    for stage in stages:
        cb = None if progress is None else (lambda done, total, _s=stage: progress(_s, done, total))
        s, r = samples, reference
        if stage != "cd" and e_pts < n_pts:
            from .parallel import subsample

            s, r = subsample(s, e_pts, seed=seed), subsample(r, e_pts, seed=seed + REFERENCE_SEED_OFFSET)
        mats = pairwise_distance_sets(s, r, metric=stage, device=device, batch_size=batch_size,
                                      cache_dir=cache_dir, progress=cb, emd_kwargs=emd_kwargs)
        m = metrics_from_distances(mats["ss"], mats["rr"], mats["sr"], ties=ties)
        tag = "cd" if stage == "cd" else "emd"
        setattr(result, f"one_nn_{tag}", m["1nn"])
        setattr(result, f"mmd_{tag}", m["mmd"])
        setattr(result, f"cov_{tag}", m["cov"])
    result.meta["emd_kind"] = (f"Sinkhorn lower bound of the EMD (torch, {device or 'cpu'}) on "
                               + (f"{e_pts}-point random subsets" if e_pts < n_pts else f"all {n_pts} points"))
    return result


__all__ = ["RESULT_KEYS", "GenerationMetrics", "one_nn_accuracy", "minimum_matching_distance", "coverage",
           "metrics_from_distances", "evaluate_generation"]

"""Evaluation metrics: point-cloud distances (CD, EMD) and generation metrics (1-NN, MMD, COV).

Submodules load lazily (torch is imported only when a torch-backed distance runs):

* :mod:`.distances`: ``chamfer_distance``, ``emd_exact`` (scipy), ``emd_approx`` (Sinkhorn, torch),
  ``hausdorff_distance``, ``pairwise_distances`` (batched, cached).
* :mod:`.generation`: ``one_nn_accuracy``, ``minimum_matching_distance``, ``coverage``,
  ``evaluate_generation``.
* :mod:`.io`: ``load_point_sets``, ``sample_surface_points``.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "chamfer_distance": "distances", "emd_exact": "distances", "emd_approx": "distances",
    "emd_approx_batch": "distances", "hausdorff_distance": "distances", "pairwise_distances": "distances",
    "MetricInputError": "distances",
    "one_nn_accuracy": "generation", "minimum_matching_distance": "generation", "coverage": "generation",
    "evaluate_generation": "generation", "GenerationMetrics": "generation",
    "load_point_sets": "io", "sample_surface_points": "io",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'nvmg_warp.metrics' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{mod}"), name)

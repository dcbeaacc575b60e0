"""Generation metrics of one class: sample (or load) grids, turn them into surfaces, sample clouds.

What ``nvmg-warp eval generation --category C`` evaluates; the frames and normalisation are those of
:mod:`nvmg_warp.metrics.shapes`.
"""

from __future__ import annotations

from nvmg_warp.errors import EvalInputError

__all__ = ["category_clouds"]


def category_clouds(category: str, n: int, *, method: str = "nvmg", references: int | None = None,
                    samples_npz: str | None = None, steps: int | None = None, sampler: str | None = None,
                    closest: str = "smooth",
                    normalize: str = "box", points: int = 2048, seed: int = 0, device: str | None = None,
                    workers: int = 1, cache_dir: str | None = None, progress=None) -> tuple:
    """Sample (or load) ``n`` grids of ``category``, mesh them, sample clouds; build the references.

    Args:
        category: Shape class of the shipped diffusion model.
        n: Grids to sample (or the first ``n`` of ``samples_npz``).
        method: Surface of a grid: ``"nvmg"`` (the tet mesh) or ``"vox"`` (marching cubes).
        references: Held-out shapes to compare with (default ``n``).
        samples_npz: Grids to evaluate instead of sampling.
        steps: Sampler steps (``None``: the generator's default).
        sampler: ``"dpm"``, ``"ddim"`` or ``"ddpm"`` (``None``: the generator's default).
        closest: Closest-point source of the mesher (``"smooth"`` or ``"neural"``).
        normalize: ``"box"`` or ``"grid"`` (:mod:`nvmg_warp.metrics.shapes`).
        points: Points per cloud.
        seed: Seed of the sampling and of the point clouds.
        device: Device of sampling and meshing.
        workers: Processes for meshing.
        cache_dir: Cache of the clouds.
        progress: ``progress(stage, done, total)`` or ``None``.

    Returns:
        ``(samples (S, P, 3), references (R, P, 3), meta dict)``.
    """
    from nvmg_warp.metrics import shapes

    cat = category
    shapes.check_category(cat)
    if n < 1:
        raise EvalInputError(f"--n must be >= 1, got {n}")
    meta = {"category": cat, "method": method if method == "vox" else f"nvmg ({closest} closest)",
            "normalize": normalize}
    if samples_npz:
        grids = shapes.load_sample_grids(samples_npz, cat)
        if len(grids) < n:
            raise EvalInputError(f"{samples_npz}: {len(grids)} {cat} grids, fewer than --n {n}")
        grids = grids[: n]
        meta["grids"] = f"file {samples_npz}"
    else:
        def cb(done, total):
            if progress is not None:
                progress("sample", done, total)

        grids = shapes.sample_grids(cat, n, seed=seed, device=device, steps=steps, sampler=sampler,
                                    callback=cb)
        meta["grids"] = (f"shipped model, {sampler or 'default'} sampler, {steps or 'default'} steps "
                         "(redraw, largest component)")
    count = references if references is not None else len(grids)
    if count < 1:
        raise EvalInputError(f"--references must be >= 1, got {count}")
    mesher_device = device if method == "nvmg" else None
    samples, failed = shapes.grid_clouds(
        grids, method, points=points, seed=seed, normalize=normalize, device=mesher_device,
        closest=closest, workers=workers, cache_dir=cache_dir,
        progress=None if progress is None else (lambda d, t: progress(method, d, t)))
    reference = shapes.reference_clouds(
        cat, count, points=points, seed=seed, normalize=normalize, workers=workers,
        cache_dir=cache_dir, progress=None if progress is None else (lambda d, t: progress("reference", d, t)))
    meta["failed"] = {str(k): v for k, v in failed.items()}
    meta["reference_seeds"] = [shapes.VAL_SEED, shapes.VAL_SEED + count - 1]
    return samples, reference, meta

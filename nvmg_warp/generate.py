"""Voxel shapes from the shipped diffusion model: ``generate_voxels`` and a fast preview renderer.

The default weights (``nvmg_warp/assets/diffusion_voxels32_fp16.pt``) are a class-conditional 3D UNet
trained on the procedural datasets of :mod:`nvmg_warp.data` (see ``assets/TRAINING.md``). Grids are
indexed ``[x, y, z]`` with y up, like the training data.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from .errors import CheckpointError, ConfigError

#: The shipped default checkpoint.
DEFAULT_WEIGHTS = Path(__file__).parent / "assets" / "diffusion_voxels32_fp16.pt"
SAMPLERS = ("dpm", "ddim", "ddpm")
#: Default sampler and its network calls (see ``assets/TRAINING.md``, "Samplers"). 15: at n = 100 per class
#: 10 steps gave the same 1-NN-CD in four classes but a worse 1-NN-EMD on benches (+10.5 points) and airplanes
#: (+7.5; CD +4) (``docs/session7_gen``), so the two thirds of the network calls are not taken by default.
DEFAULT_SAMPLER = "dpm"
DEFAULT_STEPS = 15
# No guidance by default (``generate_voxels(guidance=1)``). Session 11 measured the trade (shipped weights,
# n = 500 a class on an H200, no redraws; 1-NN-CD at n = 100, neural closest points; docs/session11_gen.md):
# guidance 3 on the first 5 of 15 calls makes 98.4 % of the grids plausible against 96.0 % unguided and brings
# chairs and tables nearer the data (1-NN-CD 61.5 -> 57, 67.5 -> 62.5), but narrows lamps, benches and
# airplanes (65 -> 75, 59.5 -> 73, 62.5 -> 73; COV 50-57 -> 41-52). The redraws catch the 4 % of grids in
# several parts; ``--guidance 3 --guidance-calls 5`` buys the plausibility at that price.
#: Grid size returned by :func:`generate_voxels` (models trained coarser are upsampled to it).
OUTPUT_RESOLUTION = 32


def default_weights_path() -> Path:
    """Path of the shipped weights; raises :class:`CheckpointError` if the package lacks them."""
    if not DEFAULT_WEIGHTS.is_file():
        raise CheckpointError(f"shipped diffusion weights missing: {DEFAULT_WEIGHTS} (broken install?)")
    return DEFAULT_WEIGHTS


@functools.lru_cache(maxsize=4)
def _load(path: str, device: str):
    """``(model, diffusion, config)`` of a checkpoint, cached per path and device."""
    model, diffusion, config, _ = _load_full(path, device)
    return model, diffusion, config


@functools.lru_cache(maxsize=4)
def _load_full(path: str, device: str):
    """``(model, diffusion, config, prior_mean (C, R, R, R) float32 or None)`` of a checkpoint."""
    from .networks.checkpoint import build_from_checkpoint, load_checkpoint

    ckpt = load_checkpoint(path)
    model, diffusion = build_from_checkpoint(ckpt, where=path)
    prior = (ckpt.get("extra") or {}).get("prior_mean")
    if prior is not None:
        import torch

        r = int(ckpt["config"]["resolution"])
        want = (len(ckpt["config"]["classes"]), r, r, r)
        if not torch.is_tensor(prior) or tuple(prior.shape) != want:
            raise CheckpointError(f"{path}: prior_mean must be a tensor of shape {want}, got "
                                  f"{getattr(prior, 'shape', type(prior).__name__)}")
        prior = prior.float()
    model = model.to(device)
    if str(device) == "cpu":
        import torch

        from .networks.unet3d import prefer_onednn_convs

        prefer_onednn_convs(model)  # batch-1 convolutions: ~1 CPU-s less a shape, the same grids
        # oneDNN's own (channel-last) layout: no reorder of the weights and activations around every 3x3x3
        # convolution; ~20 % less CPU a shape, the same grids (benchmarks/gen_speed.py --layout-check)
        model = model.to(memory_format=torch.channels_last_3d)
    return model, diffusion, ckpt["config"], prior


def class_prior_mean(occupancy: np.ndarray, labels: np.ndarray, class_count: int) -> np.ndarray:
    """Per-class mean of the ±1-encoded training grids, (C, R, R, R) float32 (the ``prior_mean`` of a checkpoint).

    Args:
        occupancy: Training grids, (N, R, R, R) bool.
        labels: Their classes, (N,) int in [0, C).
        class_count: C.
    """
    occ = np.asarray(occupancy, bool)
    lab = np.asarray(labels)
    out = np.zeros((class_count, *occ.shape[1:]), np.float32)
    for k in range(class_count):
        sel = occ[lab == k]
        if len(sel) == 0:
            raise ConfigError(f"class {k} has no training grids: cannot form its prior mean")
        out[k] = 2.0 * sel.mean(0) - 1.0
    return out


def available_categories(weights: str | os.PathLike | None = None) -> list[str]:
    """Class names the model was trained on (e.g. chair, table, lamp, bench, airplane)."""
    _, _, config = _load(str(weights or default_weights_path()), "cpu")
    return list(config["classes"])


#: Plausibility bounds of a generated grid (the training data: occupancy 0.7 %..34 %, one component,
#: at most 47 % of filled voxels with fewer than 10 of 26 filled neighbours, 99th percentile 18 %).
PLAUSIBLE_OCCUPANCY = (0.002, 0.35)
PLAUSIBLE_LARGEST_SHARE = 0.9
PLAUSIBLE_SPECKLE = 0.35
#: Redraws of an implausible sample before it is returned as it is (with a warning).
MAX_TRIES = 8


def grid_plausibility(occupancy: np.ndarray) -> dict[str, float]:
    """Occupancy fraction, largest-component share and speckle share of one grid (R, R, R), bool.

    ``speckle`` is the share of filled voxels with fewer than 10 of their 26 neighbours filled: near 0
    for solid parts, about 0.5 and above for the sign pattern of a noise grid.
    """
    from scipy import ndimage

    g = np.asarray(occupancy, bool)
    filled = int(g.sum())
    if filled == 0:
        return {"occupancy": 0.0, "largest_share": 0.0, "speckle": 0.0}
    lab, count = ndimage.label(g, structure=np.ones((3, 3, 3), bool))
    largest = int(np.bincount(lab.ravel())[1:].max())
    nb = ndimage.convolve(g.astype(np.int8), np.ones((3, 3, 3), np.int8), mode="constant") - g
    return {"occupancy": filled / g.size, "largest_share": largest / filled, "speckle": float((nb[g] < 10).mean())}


def is_plausible(occupancy: np.ndarray) -> bool:
    """Whether a generated grid looks like a shape rather than a noise cube (see :func:`grid_plausibility`)."""
    s = grid_plausibility(occupancy)
    lo, hi = PLAUSIBLE_OCCUPANCY
    return lo <= s["occupancy"] <= hi and s["largest_share"] >= PLAUSIBLE_LARGEST_SHARE and (
        s["speckle"] <= PLAUSIBLE_SPECKLE)


def keep_largest_component(occupancy: np.ndarray) -> np.ndarray:
    """The largest 26-connected component of a grid, shape (R, R, R), bool (empty stays empty)."""
    from scipy import ndimage

    lab, count = ndimage.label(occupancy, structure=np.ones((3, 3, 3), bool))
    if count <= 1:
        return occupancy.copy()
    sizes = np.bincount(lab.ravel())[1:]
    return lab == (1 + int(np.argmax(sizes)))


def sample_generator(seed: int, index: int, attempt: int = 0):
    """The CPU ``torch.Generator`` of draw ``attempt`` of sample ``index`` under ``seed``.

    torch's CPU generator keeps only the low 32 bits of its seed, so the attempts must differ there:
    the first draw keeps the seed ``seed * 1_000_003 + index`` (the samples every table was measured on),
    each redraw takes 32 bits of a hash of ``(seed, index, attempt)``. (Until session 5 the redraws added
    ``attempt << 40``, which torch dropped: every redraw repeated the first draw's noise, and with the
    deterministic DPM sampler a redraw could never change the grid.)
    """
    import torch

    if attempt == 0:
        value = int(seed) * 1_000_003 + int(index)
    else:
        value = int(np.random.SeedSequence([int(seed), int(index), int(attempt)]).generate_state(1)[0])
    return torch.Generator().manual_seed(value)


def generate_voxels(
    category: str,
    n: int,
    *,
    steps: int = DEFAULT_STEPS,
    sampler: str = DEFAULT_SAMPLER,
    seed: int = 0,
    device: str = "cpu",
    weights: str | os.PathLike | None = None,
    guidance: float = 1.0,
    guidance_calls: int | None = None,
    batch_size: int = 16,
    clean: bool = True,
    eta: float = 1.0,
    redraw: bool = True,
    prior: bool = True,
    amp: bool | None = None,
    callback: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """Sample occupancy grids of one category from the diffusion model.

    Sample ``i`` depends only on ``(seed, i)`` and the settings, not on ``n`` or ``batch_size`` -- up to the
    float rounding of a batched convolution: at very few steps with guidance that can move a few voxels
    (3 steps: 27 of 3,640 between a batch of 2 and of 1); at the default 15 steps the grids checked were
    identical.

    Args:
        category: A class of the model (see :func:`available_categories`).
        n: Number of grids, >= 1.
        steps: Network calls of "dpm" and "ddim" (ignored by "ddpm", which runs all T=1000).
        sampler: "dpm" (DPM-Solver++(2M), deterministic, made for 10-20 steps; the default),
            "ddim" (``eta`` sets its noise) or "ddpm" (ancestral, 1000 steps, the paper's).
        seed: Random seed.
        device: Torch device ("cpu", "cuda", "cuda:0").
        weights: Checkpoint path; default the shipped weights.
        guidance: Classifier-free guidance scale (1 = plain class-conditional; the comment at
            :data:`DEFAULT_STEPS` gives what guidance 3 on 5 calls gains and costs).
        guidance_calls: "dpm" only: guidance on the first this many of the ``steps`` calls (the noisiest),
            none after; None: on all. Costs ``steps + guidance_calls`` network calls instead of ``2 * steps``.
        batch_size: Grids denoised together.
        clean: Keep only the largest 26-connected component of each grid (sim meshes need one body).
        eta: DDIM stochasticity: 1 (default) re-injects noise like DDPM, 0 is deterministic DDIM.
            The shipped model gives 3 plausible grids in 4 at eta=1 and 1 in 4 at eta=0 (DDIM-20, CPU).
        redraw: Redraw (new noise, up to :data:`MAX_TRIES` times) each sample that
            :func:`is_plausible` rejects (see ``assets/TRAINING.md`` for how rarely that happens with
            each sampler). Try ``k`` of sample ``i`` depends only on ``(seed, i, k)``.
        prior: Start from the data's marginal at ``t = T`` (``sqrt(abar_T)`` times the class mean
            grid stored in the checkpoint, plus noise; see :mod:`nvmg_warp.networks.diffusion`) rather
            than from pure noise, whose mean the model reads as "filled" (near-solid blocks). No
            effect for a checkpoint without ``extra["prior_mean"]``.
        amp: bfloat16 autocast of the network (default: on CUDA devices, off on the CPU).
        callback: Called as ``callback(grids_done, n)``.

    Returns:
        Occupancy, shape (n, 32, 32, 32), bool (a model trained at r < 32 is upsampled by voxel
        repetition; one trained at r > 32 returns (n, r, r, r)).

    Raises:
        ConfigError: Unknown category or sampler, bad ``n``/``steps``.
        CheckpointError: Weights missing, corrupt or mismatched.
    """
    import torch

    if sampler not in SAMPLERS:
        raise ConfigError(f"unknown sampler {sampler!r}; choose from {SAMPLERS}")
    if n < 1:
        raise ConfigError(f"n must be >= 1, got {n}")
    path = str(weights or default_weights_path())
    model, diffusion, config, prior_mean = _load_full(path, str(device))
    classes = list(config["classes"])
    if category not in classes:
        raise ConfigError(f"unknown category {category!r}; this model knows {', '.join(classes)}")
    if sampler != "ddpm" and not 1 <= steps <= diffusion.timesteps:
        raise ConfigError(f"steps must be in [1, {diffusion.timesteps}], got {steps}")
    if guidance_calls is not None and guidance == 1.0:
        raise ConfigError(f"guidance_calls={guidance_calls} does nothing without a guidance other than 1 "
                          f"(e.g. guidance=3, --guidance 3)")
    if guidance_calls is not None and (sampler != "dpm" or not 0 <= int(guidance_calls) <= steps):
        raise ConfigError(f"guidance_calls needs sampler 'dpm' and 0..steps ({steps}), got {guidance_calls!r} "
                          f"with {sampler!r}")
    r = int(config["resolution"])
    label = classes.index(category)
    class_count = int(config["model"].get("class_count", 0))
    use_amp = str(device).startswith("cuda") if amp is None else bool(amp)
    dev_type = "cuda" if str(device).startswith("cuda") else "cpu"

    def net(x, t, y):
        with torch.autocast(dev_type, dtype=torch.bfloat16, enabled=use_amp):
            return model(x, t, y)

    def draw(index: list[int], tries: list[int]) -> np.ndarray:
        count = len(index)
        gens = [sample_generator(seed, i, k) for i, k in zip(index, tries)]
        y = torch.full((count,), label, dtype=torch.long) if class_count else None
        shape = (count, 1, r, r, r)
        mean = prior_mean[label].expand(count, 1, r, r, r) if prior and prior_mean is not None else None
        kw = {"y": y, "generator": gens, "device": device, "guidance": guidance, "class_count": class_count,
              "prior_mean": mean}
        if sampler == "dpm":
            x = diffusion.dpm_sample(net, shape, steps=steps, guidance_calls=guidance_calls, **kw)
        elif sampler == "ddim":
            x = diffusion.ddim_sample(net, shape, steps=steps, eta=eta, **kw)
        else:
            x = diffusion.ddpm_sample(net, shape, **kw)
        return (x[:, 0] > 0).cpu().numpy()

    grids = np.zeros((n, r, r, r), bool)
    pending = [(i, 0) for i in range(n)]
    done = 0
    while pending:
        batch, pending = pending[:batch_size], pending[batch_size:]
        result = draw([i for i, _ in batch], [k for _, k in batch])
        retry = []
        for (i, k), g in zip(batch, result):
            grids[i] = g
            bad = redraw and not is_plausible(g)  # checked once a draw
            if bad and k + 1 < MAX_TRIES:
                retry.append((i, k + 1))
            else:
                if bad:
                    warnings.warn(f"{category} sample {i}: still implausible after {MAX_TRIES} draws",
                                  RuntimeWarning, stacklevel=2)
                done += 1
        pending = retry + pending
        if callback is not None:
            callback(done, n)
    if r < OUTPUT_RESOLUTION:  # a coarse model (the interim CPU default): repeat voxels up to 32³
        f = OUTPUT_RESOLUTION // r
        grids = grids.repeat(f, axis=1).repeat(f, axis=2).repeat(f, axis=3)
    if clean:
        grids = np.stack([keep_largest_component(g) for g in grids])
    return grids


#: Modules the ``--for-sim`` path imports after sampling (meshing, MuJoCo check, writing, previews).
SIM_MODULES = ("scipy.ndimage", "scipy.spatial", "nvmg_warp.pipeline", "nvmg_warp.optim", "nvmg_warp.neural_closest",
               "nvmg_warp.networks.closest_net", "nvmg_warp.sim", "nvmg_warp.export.bundle",
               "nvmg_warp.export.mujoco_check", "mujoco", "meshio", "nvmg_warp.export.preview",
               "nvmg_warp.export.raster", "PIL.ImageDraw", "warp")


#: Warp kernel modules of the CPU ``--for-sim`` path from a generated grid (deformation, quality): loaded (on a
#: fresh install: compiled, 6.4 s of CPU) by the prefetch thread while the model samples.
SIM_KERNELS = tuple(f"nvmg_warp.kernels.{m}" for m in ("barrier", "distortion", "projection", "smoothness", "update",
                                                       "tetquality", "selfint"))


def prefetch_modules(modules: Sequence[str] = SIM_MODULES, *, kernels: Sequence[str] = (),
                     kernel_device: str | None = "cpu"):
    """Import ``modules`` on a background thread (returned, started; ``join()`` it before using them).

    While the diffusion model samples on one core the import of the meshing and export stack (about
    1-2 s of CPU: scipy, mujoco, meshio) runs on the other one (the convolutions release the
    GIL), and Warp is initialised there; see :func:`nvmg_warp._prefetch.prefetch_imports`, which this
    calls. ``kernels``: Warp kernel modules loaded (compiled on a cold cache) there too, when
    ``kernel_device`` is the CPU (e.g. :data:`SIM_KERNELS`). ``None`` when there is nothing to do or
    ``NVMG_PREFETCH=0``.
    """
    from ._prefetch import prefetch_imports

    return prefetch_imports(modules, name="nvmg-prefetch", kernels=kernels, kernel_device=kernel_device)


def render_voxels(
    occupancy: np.ndarray,
    *,
    size: int = 128,
    azim: float = 35.0,
    elev: float = 25.0,
    color: Sequence[float] = (0.55, 0.68, 0.9),
) -> np.ndarray:
    """Orthographic ray-cast picture of an occupancy grid (y up), voxel faces flat-shaded.

    Args:
        occupancy: Grid, shape (R, R, R), bool, indexed [x, y, z].
        size: Image side [px].
        azim: Camera azimuth about +y [deg] (0 looks along -z).
        elev: Camera elevation [deg].
        color: Base RGB in [0, 1].

    Returns:
        Image, shape (size, size, 3), uint8, white background.
    """
    occ = np.asarray(occupancy, bool)
    r = occ.shape[0]
    az, el = np.radians(azim), np.radians(elev)
    c = np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    right = np.cross([0.0, 1.0, 0.0], c)
    right /= np.linalg.norm(right)
    up = np.cross(c, right)
    h = 0.5 * np.sqrt(3.0)
    lin = np.linspace(-h, h, size)
    depth_n = int(2 * h * r * 2.5)
    s = np.linspace(h, -h, depth_n)
    pts = (0.5 + lin[None, :, None, None] * right + lin[::-1][:, None, None, None] * up
           + s[None, None, :, None] * c).astype(np.float32)
    idx = np.floor(pts * r).astype(np.int32)
    inside = ((idx >= 0) & (idx < r)).all(-1)
    ic = np.clip(idx, 0, r - 1)
    hit = inside & occ[ic[..., 0], ic[..., 1], ic[..., 2]]
    any_hit = hit.any(-1)
    k = np.argmax(hit, axis=-1)
    prev = np.clip(k - 1, 0, depth_n - 1)
    rows, cols = np.indices((size, size))
    step = idx[rows, cols, k] - idx[rows, cols, prev]
    normal = -np.sign(step).astype(np.float64)
    norm = np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(norm > 0, normal / np.maximum(norm, 1e-12), c)
    light = 0.35 * c + 0.8 * up + 0.45 * right
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(normal @ light, 0.0, 1.0)
    img = np.ones((size, size, 3))
    img[any_hit] = shade[any_hit, None] * np.asarray(color)[None]
    return (img * 255).round().astype(np.uint8)


def save_preview(
    grids: np.ndarray | Sequence[np.ndarray],
    path: str | os.PathLike,
    *,
    columns: int = 4,
    size: int = 128,
) -> Path:
    """Tile :func:`render_voxels` pictures of ``grids`` (each (R, R, R) bool) into a PNG, atomically."""
    from PIL import Image

    from ._io import write_atomic

    tiles = [render_voxels(g, size=size) for g in grids]
    if not tiles:
        raise ConfigError("no grids to preview")
    columns = max(1, min(columns, len(tiles)))
    rows = -(-len(tiles) // columns)
    sheet = np.full((rows * size, columns * size, 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        rr, cc = divmod(i, columns)
        sheet[rr * size : (rr + 1) * size, cc * size : (cc + 1) * size] = t
    return write_atomic(path, lambda p: Image.fromarray(sheet).save(p, format="PNG"))

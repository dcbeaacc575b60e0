"""One image -> voxel shape (paper §4.2): ``generate_image_voxels("photo.png")``.

Two kinds of weights are read (see ``assets/IMAGE_TRAINING.md``), both with a ResNet-18 trained from
scratch on MuJoCo renders of the procedural shapes (:mod:`nvmg_warp.data.renders`):

* ``nvmg-warp/image-voxels`` (the shipped ``nvmg_warp/assets/image_decoder_fp16.pt``): the ResNet's
  feature is decoded into a 32^3 occupancy and a class; the shipped class-conditional diffusion model
  then refines that grid (SDEdit: noised to ``strength * T``, denoised with the predicted class);
* ``nvmg-warp/image-diffusion``: the ResNet's features condition the diffusion UNet directly (FiLM, or
  FiLM + cross-attention; :class:`~nvmg_warp.networks.image_cond.ImageConditionedUNet`), sampled by DDIM.

The grid it returns is indexed ``[x, y, z]`` with y up, like :func:`nvmg_warp.generate.generate_voxels`,
so it goes on through the same mesher (``pipeline.mesh_voxels`` / ``generate_sim_body``).

Input images: any file PIL reads (PNG, JPEG, BMP, WebP, ...), RGB, grey or with alpha (composited on
white). The object is found as the pixels that differ from the border colour, cropped to a square
around it so that it fills :data:`OBJECT_FILL` of the side (the training renders' median; an image
whose object already fills a share within the renders' range is only padded to a square), the
background painted white, and resized to the model's input size. The model has seen only renders of
its five classes on white; photos of other things, or cluttered backgrounds, give a shape of one of
those classes at best.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

from .errors import CheckpointError, ConfigError, NvmgError

#: The shipped image-conditional weights.
DEFAULT_IMAGE_WEIGHTS = Path(__file__).parent / "assets" / "image_decoder_fp16.pt"
#: Longest side of the object's bounding box as a fraction of the image side: median of the training
#: renders (``foreground_box`` over every 5th image of ``.train/img/train.npz``), and their 5th..100th
#: percentile range. An image whose object already fills a share in the range is only padded to a
#: square; any other is cropped around the object to the median share.
OBJECT_FILL = 0.84
FILL_RANGE = (0.59, 1.0)
#: A pixel is foreground when its colour differs from the background estimate by more than this
#: (max over RGB, in 0..255).
FOREGROUND_THRESHOLD = 24
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff", ".webp")


class InvalidImageError(NvmgError, ValueError):
    """An input image is missing, unreadable, empty or shows nothing."""


def _as_rgb(image) -> np.ndarray:
    """An image path or array -> (H, W, 3) uint8 (alpha composited on white)."""
    if isinstance(image, (str, os.PathLike)):
        from PIL import Image, UnidentifiedImageError

        path = Path(image)
        if not path.is_file():
            raise InvalidImageError(f"{path}: no such image file")
        if path.stat().st_size == 0:
            raise InvalidImageError(f"{path}: empty file (0 bytes)")
        try:
            with Image.open(path) as im:
                im.load()
                im = im.convert("RGBA")
                arr = np.asarray(im)
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise InvalidImageError(f"{path}: not a readable image ({exc})") from None
    else:
        arr = np.asarray(image)
        if arr.dtype != np.uint8:
            if not np.issubdtype(arr.dtype, np.floating) or not np.isfinite(arr).all():
                raise InvalidImageError(f"image array must be uint8 or finite floats in [0, 1], got {arr.dtype}")
            arr = (np.clip(arr, 0.0, 1.0) * 255).round().astype(np.uint8)
        if arr.ndim == 2:
            arr = np.repeat(arr[:, :, None], 3, axis=2)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4):
            raise InvalidImageError(f"image array must be (H, W), (H, W, 3) or (H, W, 4), got {arr.shape}")
        if arr.shape[2] == 3:
            arr = np.concatenate([arr, np.full(arr.shape[:2] + (1,), 255, np.uint8)], axis=2)
    if arr.shape[0] < 8 or arr.shape[1] < 8:
        raise InvalidImageError(f"image is {arr.shape[1]}x{arr.shape[0]} px; need at least 8x8")
    alpha = arr[:, :, 3:4].astype(np.float32) / 255.0
    rgb = arr[:, :, :3].astype(np.float32) * alpha + 255.0 * (1.0 - alpha)
    return rgb.round().astype(np.uint8)


def foreground_box(rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int]] | None:
    """Foreground mask (H, W) bool and its bounding box ``(r0, r1, c0, c1)`` (exclusive ends), or None.

    The background colour is the median of the border pixels.
    """
    border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]]).astype(np.int16)
    bg = np.median(border, axis=0)
    mask = (np.abs(rgb.astype(np.int16) - bg).max(axis=2) > FOREGROUND_THRESHOLD)
    if mask.sum() < 4:
        return None
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    return mask, (int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1)


def prepare_image(image, size: int = 96) -> np.ndarray:
    """Crop, clean and resize an image for the model (see the module docstring).

    Args:
        image: Path of an image file, or an array (H, W[, 3|4]) uint8 (or floats in [0, 1]).
        size: Output side [px].

    Returns:
        RGB, shape (size, size, 3), uint8, object centred on white.

    Raises:
        InvalidImageError: Missing, unreadable, zero-byte, tiny, or blank image (nothing differs from
            the background).
    """
    from PIL import Image

    rgb = _as_rgb(image)
    found = foreground_box(rgb)
    if found is None:
        where = f"{image}: " if isinstance(image, (str, os.PathLike)) else ""
        raise InvalidImageError(f"{where}image is blank: no pixel differs from the background colour by more "
                                f"than {FOREGROUND_THRESHOLD}/255")
    mask, (r0, r1, c0, c1) = found
    clean = np.where(mask[:, :, None], rgb, 255).astype(np.uint8)
    h, w = rgb.shape[:2]
    fill = max(r1 - r0, c1 - c0) / max(h, w)
    if FILL_RANGE[0] <= fill <= FILL_RANGE[1]:  # already framed like the renders: pad to a square
        side, cr, cc = max(h, w), h // 2, w // 2
    else:
        side = int(np.ceil(max(r1 - r0, c1 - c0) / OBJECT_FILL))
        cr, cc = (r0 + r1) // 2, (c0 + c1) // 2
    canvas = np.full((side, side, 3), 255, np.uint8)
    top, left = cr - side // 2, cc - side // 2
    sr0, sc0 = max(top, 0), max(left, 0)
    sr1, sc1 = min(top + side, rgb.shape[0]), min(left + side, rgb.shape[1])
    canvas[sr0 - top:sr1 - top, sc0 - left:sc1 - left] = clean[sr0:sr1, sc0:sc1]
    return np.array(Image.fromarray(canvas).resize((size, size), Image.BILINEAR))


def default_image_weights() -> Path:
    """Path of the shipped image weights; :class:`CheckpointError` if the package lacks them."""
    if not DEFAULT_IMAGE_WEIGHTS.is_file():
        raise CheckpointError(f"shipped image-diffusion weights missing: {DEFAULT_IMAGE_WEIGHTS} (broken install?)")
    return DEFAULT_IMAGE_WEIGHTS


@functools.lru_cache(maxsize=2)
def _load(path: str, device: str):
    """``(kind, model, diffusion, config)``; kind "decoder" (SDEdit) or "diffusion" (conditioned UNet)."""
    import torch

    from .networks.image_cond import DECODER_FORMAT, FORMAT, load_decoder, load_image_model

    try:
        fmt = torch.load(path, map_location="cpu", weights_only=True).get("format")
    except Exception as exc:  # zip/pickle errors vary by torch version
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or truncated?): {exc}") from exc
    if fmt == DECODER_FORMAT:
        from .generate import _load as load_voxel_model
        from .generate import default_weights_path

        model, config = load_decoder(path, device=device)
        unet, diffusion, _ = load_voxel_model(str(default_weights_path()), device)
        return "decoder", (model, unet), diffusion, config
    if fmt == FORMAT:
        model, diffusion, config = load_image_model(path, device=device)
        return "diffusion", model, diffusion, config
    raise CheckpointError(f"{path}: format {fmt!r} is not {DECODER_FORMAT!r} or {FORMAT!r}")


def generate_image_voxels(
    image,
    *,
    steps: int = 10,
    strength: float | None = None,
    guidance: float = 1.0,
    seed: int = 0,
    device: str = "cpu",
    weights: str | os.PathLike | None = None,
    eta: float = 0.0,
    clean: bool = True,
    redraw: bool = True,
    return_info: bool = False,
):
    """Reconstruct a voxel shape from one image.

    Args:
        image: Image file path (PNG, JPEG, ...) or array (H, W[, 3|4]) uint8.
        steps: DDIM denoising steps (of the refinement for the decoder weights, from ``strength * T``).
        strength: Decoder weights: share of the diffusion chain re-run on the decoded grid (0 = the
            decoder's grid as it is); default the checkpoint's.
        guidance: Conditioned-UNet weights: classifier-free guidance on the image (1 = plain).
        seed: Seed of the starting noise (try ``k`` of a redraw uses ``seed`` and ``k``).
        device: Torch device ("cpu", "cuda").
        weights: Checkpoint; default the shipped weights.
        eta: DDIM stochasticity (0 = deterministic given the seed; 1 = DDPM-like).
        clean: Keep the largest 26-connected component.
        redraw: Redraw (new noise, up to :data:`nvmg_warp.generate.MAX_TRIES` times) a grid that
            :func:`~nvmg_warp.generate.is_plausible` rejects.
        return_info: Also return ``{"category", "class_probabilities", "tries", "image"}``.

    Returns:
        Occupancy (32, 32, 32) bool, [x, y, z], y up (and the info dict with ``return_info``).

    Raises:
        InvalidImageError: Unreadable, empty or blank image.
        ConfigError: Bad ``steps``.
        CheckpointError: Weights missing or corrupt.
    """
    import torch

    from .generate import MAX_TRIES, is_plausible, keep_largest_component

    path = weights or default_image_weights()
    if not Path(path).is_file():
        raise CheckpointError(f"image checkpoint not found: {path}")
    kind, model, diffusion, config = _load(str(path), str(device))
    if not 1 <= int(steps) <= diffusion.timesteps:
        raise ConfigError(f"steps must be in [1, {diffusion.timesteps}], got {steps}")
    size = int(config["image_size"])
    img = prepare_image(image, size)
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float().div(255.0).to(device)
    r = int(config["resolution"])
    grid, tries = None, 0
    with torch.no_grad():
        if kind == "decoder":
            from .networks.image_cond import sdedit_refine

            decoder, unet = model
            logits, cls = decoder(x)
            probs = torch.softmax(cls, dim=1)[0].cpu().numpy()
            prob = torch.sigmoid(logits)
            y = torch.tensor([int(np.argmax(probs))], device=device)
            sd = config.get("sdedit", {})
            strength = float(sd.get("strength", 0.5)) if strength is None else float(strength)
        else:
            pooled, tokens = model.encode(x)
            probs = torch.softmax(model.class_head(pooled), dim=1)[0].cpu().numpy()
            denoise = model.denoiser((pooled, tokens), guidance=guidance)
        for k in range(MAX_TRIES if redraw else 1):
            gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + k * (1 << 40))
            if kind == "decoder":
                out = sdedit_refine(unet, diffusion, prob, strength=strength, steps=int(steps), y=y,
                                    generator=[gen], eta=eta)
            else:
                out = diffusion.ddim_sample(denoise, (1, 1, r, r, r), steps=int(steps), eta=eta, generator=[gen],
                                            device=device)
            grid = (out[0, 0] > 0).cpu().numpy()
            tries = k + 1
            if is_plausible(grid):
                break
    if clean:
        grid = keep_largest_component(grid)
    if not grid.any():
        raise NvmgError("the model returned an empty grid for this image")
    if not return_info:
        return grid
    classes = list(config["classes"])
    info = {"category": classes[int(np.argmax(probs))],
            "class_probabilities": {c: float(p) for c, p in zip(classes, probs)}, "tries": tries, "image": img}
    return grid, info


#: Directions of the z-up grid handed to the sim path -> the y-up frame of the data (as cli generate).
Z_UP_TO_Y_UP = ((1, 0, 0), (0, 0, 1), (0, -1, 0))


def image_sim_grid(image, **kwargs) -> tuple[np.ndarray, tuple]:
    """:func:`generate_image_voxels` turned z up for ``generate_sim_body`` / MuJoCo.

    Returns:
        ``(grid (32, 32, 32) bool z up, closest_rotation)``; pass both on as
        ``generate_sim_body(grid, resolution=32, closest="neural", closest_rotation=closest_rotation)``.
    """
    grid = generate_image_voxels(image, **kwargs)
    return np.ascontiguousarray(np.flip(np.swapaxes(grid, 1, 2), axis=1)), Z_UP_TO_Y_UP


def is_image_path(source) -> bool:
    """Whether ``source`` is a path with an image suffix (for ``generate_sim_body``'s source dispatch)."""
    return isinstance(source, (str, os.PathLike)) and Path(source).suffix.lower() in IMAGE_SUFFIXES

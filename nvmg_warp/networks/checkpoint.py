"""Diffusion checkpoints: a versioned header + weights, strict validation, fp16 export.

A checkpoint is a ``torch.save`` dict (loaded with ``weights_only=True``: plain containers and tensors
only, no pickled code)::

    {"format": "nvmg-warp/diffusion", "version": 1,
     "config": {"model": {...build_model config...}, "diffusion": {...}, "classes": [...],
                "resolution": 32},
     "dtype": "float32" | "float16", "step": int,
     "model": state_dict, "ema": state_dict | None,          # weights
     "optimizer": ... | None, "scaler": ... | None, "ema_updates": int, "extra": {...}}

Anything unreadable, truncated, of another format or version, with missing keys, or whose weights do
not fit the model its config describes raises :class:`nvmg_warp.errors.CheckpointError` naming the file
and the reason.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import torch
from torch import nn

from nvmg_warp.errors import CheckpointError

from .diffusion import GaussianDiffusion
from .unet3d import build_model

FORMAT = "nvmg-warp/diffusion"
VERSION = 1
REQUIRED_KEYS = ("format", "version", "config", "dtype", "step", "model")
REQUIRED_CONFIG_KEYS = ("model", "diffusion", "classes", "resolution")


def save_checkpoint(
    path: str | os.PathLike,
    *,
    config: dict,
    model_state: dict,
    ema_state: dict | None = None,
    optimizer_state: dict | None = None,
    scaler_state: dict | None = None,
    step: int = 0,
    ema_updates: int = 0,
    extra: dict | None = None,
) -> Path:
    """Write a checkpoint atomically (temporary file + rename).

    Args:
        path: Destination ``.pt`` file.
        config: ``{"model", "diffusion", "classes", "resolution"}`` (see module docstring).
        model_state: Model ``state_dict`` (float32 or float16 tensors).
        ema_state: EMA ``state_dict`` or None.
        optimizer_state: Optimizer ``state_dict`` (for resuming) or None.
        scaler_state: AMP grad-scaler ``state_dict`` or None.
        step: Optimizer steps done.
        ema_updates: EMA update count.
        extra: Free-form plain data (loss history, command line, ...).

    Returns:
        ``Path(path)``.
    """
    _check_config(config, where=str(path))
    dtype = next(iter(model_state.values())).dtype if model_state else torch.float32
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": config,
        "dtype": "float16" if dtype == torch.float16 else "float32",
        "step": int(step),
        "model": model_state,
        "ema": ema_state,
        "optimizer": optimizer_state,
        "scaler": scaler_state,
        "ema_updates": int(ema_updates),
        "extra": extra or {},
    }
    from nvmg_warp._io import write_atomic

    return write_atomic(path, lambda p: torch.save(payload, p))


def _check_config(config, *, where: str) -> None:
    if not isinstance(config, dict):
        raise CheckpointError(f"{where}: config must be a dict, got {type(config).__name__}")
    missing = [k for k in REQUIRED_CONFIG_KEYS if k not in config]
    if missing:
        raise CheckpointError(f"{where}: config lacks {missing}")


def read_checkpoint_header(path: Path, *, fmt: str, version: int, required, map_location="cpu",
                           kind: str = "checkpoint") -> dict:
    """``torch.load`` a checkpoint of format ``fmt`` (weights only) and check its header keys and version.

    Raises:
        CheckpointError: Missing, unreadable/truncated, another format, a newer version, missing keys.
    """
    if not path.is_file():
        raise CheckpointError(f"{kind} not found: {path}")
    try:
        ckpt = torch.load(io.BytesIO(path.read_bytes()), map_location=map_location, weights_only=True)
    except Exception as exc:  # zip/pickle errors vary by torch version
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or truncated?): {exc}") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict, got {type(ckpt).__name__}")
    if ckpt.get("format") != fmt:
        raise CheckpointError(f"{path}: format {ckpt.get('format')!r} is not {fmt!r}")
    missing = [k for k in required if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks keys {missing}")
    if not isinstance(ckpt["version"], int) or ckpt["version"] > version:
        raise CheckpointError(f"{path}: checkpoint version {ckpt['version']!r}; this nvmg-warp reads up to {version}")
    return ckpt


def load_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device = "cpu") -> dict:
    """Read and validate a checkpoint's header (not yet the weights against a model).

    Args:
        path: The ``.pt`` file.
        map_location: Where tensors are loaded.

    Returns:
        The checkpoint dict.

    Raises:
        CheckpointError: Missing, unreadable/truncated, wrong format or version, missing keys.
    """
    path = Path(path)
    ckpt = read_checkpoint_header(path, fmt=FORMAT, version=VERSION, required=REQUIRED_KEYS,
                                  map_location=map_location)
    _check_config(ckpt["config"], where=str(path))
    return ckpt


def _load_state(model: nn.Module, state: dict, *, where: str) -> None:
    if not isinstance(state, dict):
        raise CheckpointError(f"{where}: weights are not a state_dict")
    ref = model.state_dict()
    state = {k: (v.to(ref[k].dtype) if k in ref and torch.is_tensor(v) else v) for k, v in state.items()}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0:3]
        raise CheckpointError(f"{where}: weights do not match the model config: {' '.join(first)}") from exc


def build_from_checkpoint(
    ckpt: dict, *, weights: str = "ema", where: str = "checkpoint"
) -> tuple[nn.Module, GaussianDiffusion]:
    """Make the model its config describes and load ``weights`` ("ema" if present, else "model").

    Returns:
        ``(model in float32 eval mode on the CPU, diffusion)``.

    Raises:
        CheckpointError: Config cannot build a model, or the weights do not fit it.
    """
    config = ckpt["config"]
    try:
        model = build_model(config["model"])
        diffusion = GaussianDiffusion(**config["diffusion"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{where}: bad config: {exc}") from exc
    state = ckpt.get("ema") if weights == "ema" and ckpt.get("ema") is not None else ckpt["model"]
    _load_state(model, state, where=where)
    return model.eval(), diffusion


def load_denoiser(
    path: str | os.PathLike, *, device: str | torch.device = "cpu", weights: str = "ema"
) -> tuple[nn.Module, GaussianDiffusion, dict]:
    """Load a checkpoint into a ready-to-sample model.

    Args:
        path: Checkpoint file.
        device: Target device.
        weights: "ema" (default, falls back to "model") or "model".

    Returns:
        ``(model float32 eval on device, diffusion, config dict)``.

    Raises:
        CheckpointError: See :func:`load_checkpoint` and :func:`build_from_checkpoint`.
    """
    ckpt = load_checkpoint(path)
    model, diffusion = build_from_checkpoint(ckpt, weights=weights, where=str(path))
    return model.to(device), diffusion, ckpt["config"]


def check_compatible(ckpt: dict, config: dict, *, where: str = "checkpoint") -> None:
    """Raise :class:`CheckpointError` unless ``ckpt``'s model/diffusion/classes equal ``config``'s."""
    for key in ("model", "diffusion", "classes", "resolution"):
        if ckpt["config"].get(key) != config.get(key):
            raise CheckpointError(
                f"{where}: {key} mismatch: checkpoint has {ckpt['config'].get(key)!r}, "
                f"run asks for {config.get(key)!r}"
            )


def export_fp16(src: str | os.PathLike, dst: str | os.PathLike, *, weights: str = "ema") -> Path:
    """Write a small inference-only copy: one set of weights in float16, no optimizer state.

    Args:
        src: Training checkpoint.
        dst: Output file.
        weights: Which weights to keep ("ema" or "model").

    Returns:
        ``Path(dst)``.
    """
    ckpt = load_checkpoint(src)
    model, _ = build_from_checkpoint(ckpt, weights=weights, where=str(src))  # validates the weights
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    extra = dict(ckpt.get("extra") or {})
    extra["exported_from_step"] = ckpt["step"]
    return save_checkpoint(dst, config=ckpt["config"], model_state=state, step=ckpt["step"], extra=extra)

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

Integrity, two SHA-256 digests written by :func:`save_torch_checkpoint` (so by :func:`save_checkpoint`,
:func:`export_fp16` and the training loop) and checked by :func:`read_checkpoint_header` (every loader,
diffusion and closest-point), before any weight is used:

* ``"sha256"`` inside the dict: the digest of :func:`payload_digest` (every tensor's dtype, shape and
  bytes, every key and plain value, in sorted key order).  It travels with the file, so a copy
  corrupted anywhere in its tensor data is refused wherever it lies.  Checked right after
  ``torch.load``.
* a sidecar ``NAME.pt.sha256`` with the digest of the whole file in ``sha256sum`` format
  (``sha256sum -c NAME.pt.sha256`` checks it by hand): checked *before* ``torch.load`` parses a byte,
  so it also catches flips in the zip and pickle structure.  It is written first, then the
  checkpoint, both atomically, so an interrupted save leaves a mismatch (an error), never a silently
  unchecked file.  The shipped checkpoints under ``nvmg_warp/assets/`` must have theirs.

A mismatch raises :class:`CheckpointError` naming the file and both digests.  Older checkpoints
without the embedded digest or the sidecar load without that check.  To ship re-trained weights:
``export_fp16(src, "nvmg_warp/assets/NAME.pt")`` writes both; commit the ``.pt`` and its ``.pt.sha256``.
"""

from __future__ import annotations

import hashlib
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
#: Suffix appended to a checkpoint's file name for its SHA-256 sidecar.
CHECKSUM_SUFFIX = ".sha256"
#: Folder of the shipped checkpoints; each one there must have a checksum sidecar.
ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"


def checksum_path(path: str | os.PathLike) -> Path:
    """The sidecar of ``path``: ``NAME.pt`` -> ``NAME.pt.sha256`` in the same folder."""
    path = Path(path)
    return path.with_name(path.name + CHECKSUM_SUFFIX)


def write_checksum(path: str | os.PathLike, data: bytes | None = None) -> Path:
    """Write the sidecar of ``path`` (SHA-256 of ``data``, default the file's bytes) atomically.

    Returns:
        The sidecar path.
    """
    from nvmg_warp._io import write_text_atomic

    path = Path(path)
    digest = hashlib.sha256(path.read_bytes() if data is None else data).hexdigest()
    return write_text_atomic(checksum_path(path), f"{digest}  {path.name}\n")


def verify_checksum(path: str | os.PathLike, data: bytes) -> bool:
    """Check ``data`` (the bytes of ``path``) against the sidecar of ``path``.

    Returns:
        True when a sidecar exists and matches, False when there is none (allowed outside
        :data:`ASSETS_DIR`).

    Raises:
        CheckpointError: Mismatch, a malformed sidecar, or a shipped checkpoint without one.
    """
    path = Path(path)
    side = checksum_path(path)
    if not side.is_file():
        if _is_shipped(path):
            raise CheckpointError(f"{path}: shipped checkpoint has no checksum file {side.name}; the package "
                                  f"is incomplete (reinstall it; a maintainer who replaced the weights adds it "
                                  f"with nvmg_warp.networks.checkpoint.write_checksum)")
        return False
    try:
        fields = side.read_text(encoding="utf-8").split()
    except (OSError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: cannot read checksum file {side.name} ({exc})") from exc
    want = fields[0].lower() if fields else ""
    if len(want) != 64 or any(c not in "0123456789abcdef" for c in want):
        raise CheckpointError(f"{path}: checksum file {side.name} is malformed (expected a 64-digit SHA-256 hex "
                              f"digest, got {want[:70]!r})")
    got = hashlib.sha256(data).hexdigest()
    if got != want:
        raise CheckpointError(f"{path}: SHA-256 mismatch: the file hashes to {got[:16]}..., {side.name} "
                              f"records {want[:16]}... (corrupt or modified checkpoint; {len(data)} bytes)")
    return True


def _is_shipped(path: Path) -> bool:
    try:
        return path.resolve().parent == ASSETS_DIR
    except OSError:
        return False


def payload_digest(payload: dict) -> str:
    """SHA-256 hex digest of a checkpoint dict's content, without its ``"sha256"`` key.

    Canonical and independent of the zip/pickle layout: keys in sorted order, lists and tuples alike,
    tensors by dtype, shape and raw bytes (on the CPU), other values by type and ``repr``.
    """
    h = hashlib.sha256()
    _digest_into(h, {k: v for k, v in payload.items() if k != "sha256"})
    return h.hexdigest()


def _digest_into(h, obj) -> None:
    if torch.is_tensor(obj):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(b"{%d" % len(obj))
        for k in sorted(obj, key=lambda k: (type(k).__name__, str(k))):
            _digest_into(h, k)
            _digest_into(h, obj[k])
    elif isinstance(obj, (list, tuple)):
        h.update(b"[%d" % len(obj))
        for v in obj:
            _digest_into(h, v)
    elif isinstance(obj, str):
        b = obj.encode("utf-8", errors="surrogatepass")
        h.update(b"s%d:" % len(b) + b)
    else:
        h.update(f"{type(obj).__name__}:{obj!r};".encode())


def verify_payload_digest(ckpt: dict, *, where: str) -> bool:
    """Check the embedded ``"sha256"`` of a loaded checkpoint dict.

    Returns:
        True when present and matching, False when the checkpoint has none (written before it existed).

    Raises:
        CheckpointError: Present and not matching, or not a digest.
    """
    want = ckpt.get("sha256")
    if want is None:
        return False
    if not isinstance(want, str) or len(want) != 64:
        raise CheckpointError(f"{where}: embedded sha256 is not a 64-digit hex digest: {str(want)[:70]!r}")
    got = payload_digest(ckpt)
    if got != want.lower():
        raise CheckpointError(f"{where}: SHA-256 mismatch of the weights: they hash to {got[:16]}..., the "
                              f"checkpoint records {want[:16]}... (corrupt or modified checkpoint)")
    return True


def save_torch_checkpoint(path: str | os.PathLike, payload: dict) -> Path:
    """``torch.save(payload)`` to ``path`` with both digests (see module docstring), atomically.

    Adds ``payload["sha256"]`` (:func:`payload_digest`) to a copy of ``payload``, writes the whole-file
    sidecar ``path.sha256`` and then the file.

    Returns:
        ``Path(path)``.
    """
    from nvmg_warp._io import write_bytes_atomic

    payload = dict(payload)
    payload["sha256"] = payload_digest(payload)
    buf = io.BytesIO()
    torch.save(payload, buf)
    data = buf.getvalue()
    write_checksum(path, data)
    return write_bytes_atomic(path, data)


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
    return save_torch_checkpoint(path, payload)


def _check_config(config, *, where: str) -> None:
    if not isinstance(config, dict):
        raise CheckpointError(f"{where}: config must be a dict, got {type(config).__name__}")
    missing = [k for k in REQUIRED_CONFIG_KEYS if k not in config]
    if missing:
        raise CheckpointError(f"{where}: config lacks {missing}")


def read_checkpoint_header(path: Path, *, fmt: str, version: int, required, map_location="cpu",
                           kind: str = "checkpoint") -> dict:
    """Verify the SHA-256 sidecar, ``torch.load`` a checkpoint of format ``fmt`` (weights only), check its header.

    Raises:
        CheckpointError: Missing, checksum mismatch (see :func:`verify_checksum`), unreadable/truncated,
            another format, a newer version, missing keys.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{kind} not found: {path}")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read {kind} ({exc.strerror or exc})") from exc
    verify_checksum(path, data)  # before torch parses a single byte
    try:
        ckpt = torch.load(io.BytesIO(data), map_location=map_location, weights_only=True)
    except Exception as exc:  # zip/pickle errors vary by torch version
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt or truncated?): {exc}") from exc
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{path}: expected a dict, got {type(ckpt).__name__}")
    if ckpt.get("format") != fmt:
        raise CheckpointError(f"{path}: format {ckpt.get('format')!r} is not {fmt!r}")
    if "version" in ckpt and (not isinstance(ckpt["version"], int) or ckpt["version"] > version):
        raise CheckpointError(f"{path}: checkpoint version {ckpt['version']!r}; this nvmg-warp reads up to {version}")
    # format and version first: a file this reader cannot interpret is reported as such, not as corrupt
    verify_payload_digest(ckpt, where=str(path))
    missing = [k for k in required if k not in ckpt]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks keys {missing}")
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

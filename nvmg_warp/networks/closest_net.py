"""Voxel-conditional neural closest-point predictor ``h_theta(V, x)`` (paper §3.2), IF-Net style.

A 3-D conv encoder turns the occupancy grid into feature grids at several scales (Chibani et al.
2020, "IF-Net"); each query point samples every grid trilinearly (optionally at a small stencil of
displaced positions around it), the features are concatenated with the point's coordinates, and an
MLP predicts the offset from the point to its closest point on the surface.

Frames and the ``grid_sample`` axis convention (the classic bug, tested in tests/test_closest_net.py):

* Occupancy tensors are ``(B, 1, R, R, R)`` indexed ``[b, 0, i, j, k]`` with ``i, j, k`` the grid's
  x, y, z axes (as ``VoxelGrid.occupancy[i, j, k]``), so PyTorch's ``(D, H, W)`` are ``(x, y, z)``.
* Query points are ``(x, y, z)`` in *normalized grid coordinates* ``u = 2 (p - origin) / (R pitch) - 1``:
  the grid box is ``[-1, 1]^3`` and the centre of voxel ``i`` is at ``u = (2 i + 1) / R - 1``, which is
  ``F.grid_sample``'s ``align_corners=False`` convention.
* ``F.grid_sample`` reads the last axis of its ``grid`` argument as ``(W, H, D)``, i.e. ``(z, y, x)``:
  :func:`sample_features` (the only place that calls it) reverses the coordinates before sampling.
  Callers always pass ``(x, y, z)``.

Offsets are returned in normalized units; internally the last layer predicts voxel units
(``offset = raw * 2 / R``) so its outputs are O(1) for points within a few voxels of the surface.

Checkpoints (``torch.save`` dict, read with ``weights_only=True``)::

    {"format": "nvmg-warp/closest", "version": 1, "config": {...build_closest_net config...},
     "dtype": "float32" | "float16", "step": int, "model": state_dict, "extra": {...}}

This module imports torch only (no Warp, no other nvmg_warp module but the error types and the
atomic writer).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from nvmg_warp.errors import CheckpointError
from nvmg_warp.networks.checkpoint import _load_state, read_checkpoint_header

FORMAT = "nvmg-warp/closest"
VERSION = 1

#: Defaults of :func:`build_closest_net` (about 1.14 M parameters, 2.3 MB in float16).
DEFAULT_CONFIG: dict = {
    "arch": "ifnet",
    "resolution": 32,
    "widths": [16, 32, 64, 96],
    "convs_per_scale": 2,
    "hidden": 256,
    "mlp_layers": 3,
    "displacement": 1.0,
}
#: A small model for CPU smoke runs and tests (~40 k parameters).
TINY_CONFIG: dict = dict(DEFAULT_CONFIG, widths=[4, 8, 8, 16], convs_per_scale=1, hidden=32, mlp_layers=2)


def _groups(channels: int) -> int:
    """GroupNorm group count: a divisor of ``channels``, at most 8, with >= 4 channels a group."""
    g = math.gcd(channels, 8)
    while g > 1 and channels // g < 4:
        g //= 2
    return g


def resolve_config(config: dict | None) -> dict:
    """Fill defaults into ``config`` and validate it.

    Raises:
        ValueError: Unknown key, wrong type, or out-of-range value (the message names it).
    """
    cfg = dict(DEFAULT_CONFIG)
    unknown = sorted(set(config or {}) - set(DEFAULT_CONFIG))
    if unknown:
        raise ValueError(f"unknown closest-net config keys {unknown} (known: {sorted(DEFAULT_CONFIG)})")
    cfg.update(config or {})
    if cfg["arch"] != "ifnet":
        raise ValueError(f"arch must be 'ifnet', got {cfg['arch']!r}")
    widths = cfg["widths"]
    if not (isinstance(widths, (list, tuple)) and widths and all(isinstance(w, int) and w > 0 for w in widths)):
        raise ValueError(f"widths must be a non-empty list of positive ints, got {widths!r}")
    cfg["widths"] = [int(w) for w in widths]
    r = cfg["resolution"]
    levels = len(widths) - 1
    if not (isinstance(r, int) and r >= 2 ** levels and r % 2 ** levels == 0):
        raise ValueError(f"resolution must be a positive multiple of 2^{levels} (one pooling per extra "
                         f"scale), got {r!r}")
    for key in ("convs_per_scale", "hidden", "mlp_layers"):
        if not (isinstance(cfg[key], int) and cfg[key] >= 1):
            raise ValueError(f"{key} must be an int >= 1, got {cfg[key]!r}")
    if not (isinstance(cfg["displacement"], (int, float)) and cfg["displacement"] >= 0):
        raise ValueError(f"displacement must be a number >= 0 [voxels], got {cfg['displacement']!r}")
    cfg["displacement"] = float(cfg["displacement"])
    return cfg


def occupancy_to_input(occupancy: torch.Tensor) -> torch.Tensor:
    """Occupancy ``(B, R, R, R)`` or ``(B, 1, R, R, R)`` bool/0-1 -> network input ±1, ``(B, 1, R, R, R)`` float32."""
    x = occupancy.float()
    if x.dim() == 4:
        x = x[:, None]
    if x.dim() != 5 or x.shape[1] != 1:
        raise ValueError(f"expected occupancy (B, R, R, R) or (B, 1, R, R, R), got {tuple(occupancy.shape)}")
    return x * 2.0 - 1.0


def sample_features(grid: torch.Tensor | list[torch.Tensor], points: torch.Tensor) -> torch.Tensor:
    """Trilinear samples of feature grids at normalized points, border-clamped outside the box.

    Args:
        grid: Features, shape (B, C, Rx, Ry, Rz), float, axes (x, y, z) as in the module docstring;
            or a list of such grids (any sizes), sampled alike and concatenated along C.
        points: Query points ``(x, y, z)`` in normalized grid coordinates [-1, 1], shape (B, ..., 3).

    Returns:
        Features, shape (B, C, ...), float32 (C summed over the grids of a list).
    """
    grids = grid if isinstance(grid, (list, tuple)) else [grid]
    b = points.shape[0]
    rest = points.shape[1:-1]
    # grid_sample reads its grid's last axis as (W, H, D) = (z, y, x): reverse the coordinates.
    # Sampled in float32 even under autocast: bfloat16 coordinates would be off by ~0.06 voxel.
    g = points.reshape(b, -1, 1, 1, 3).flip(-1).float()
    # border padding: a point past the box sees the (empty) boundary layer rather than zeros, which
    # the ±1 encoding would read as "half filled"
    out = torch.cat([F.grid_sample(f.float(), g, mode="bilinear", padding_mode="border", align_corners=False)
                     for f in grids], 1)
    return out.reshape(b, out.shape[1], *rest)


class ClosestPointNet(nn.Module):
    """``h_theta(V, x) - x``: offset from each query point to its predicted closest surface point.

    Args:
        config: See :data:`DEFAULT_CONFIG`; ``widths[s]`` is the channel count of scale ``s`` at
            resolution ``R / 2^s``; ``displacement`` is the IF-Net stencil radius in voxels of the
            full grid (0: sample only at the point).
    """

    def __init__(self, config: dict | None = None):
        super().__init__()
        self.config = resolve_config(config)
        cfg = self.config
        blocks = []
        c_in = 1
        for w in cfg["widths"]:
            layers: list[nn.Module] = []
            for i in range(cfg["convs_per_scale"]):
                layers += [nn.Conv3d(c_in if i == 0 else w, w, 3, padding=1), nn.ReLU(inplace=True)]
            layers.append(nn.GroupNorm(_groups(w), w))
            blocks.append(nn.Sequential(*layers))
            c_in = w
        self.blocks = nn.ModuleList(blocks)
        d = cfg["displacement"] * 2.0 / cfg["resolution"]
        stencil = [[0.0, 0.0, 0.0]]
        if d > 0:
            for axis in range(3):
                for sign in (-1.0, 1.0):
                    e = [0.0, 0.0, 0.0]
                    e[axis] = sign * d
                    stencil.append(e)
        self.register_buffer("stencil", torch.tensor(stencil, dtype=torch.float32), persistent=False)
        feat = (1 + sum(cfg["widths"])) * len(stencil) + 3
        mlp: list[nn.Module] = []
        for i in range(cfg["mlp_layers"]):
            mlp += [nn.Linear(feat if i == 0 else cfg["hidden"], cfg["hidden"]), nn.ReLU(inplace=True)]
        self.mlp = nn.Sequential(*mlp)
        self.head = nn.Linear(cfg["hidden"], 3)
        # start from "the point is its own closest point": the loss starts at the mean distance
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    @property
    def resolution(self) -> int:
        """Grid size R the model was built for."""
        return int(self.config["resolution"])

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Feature grids of an occupancy input.

        Args:
            x: Occupancy as ±1 (:func:`occupancy_to_input`), shape (B, 1, R, R, R), float32.

        Returns:
            ``[x, f_0, ..., f_n]``: the input and one grid per scale, ``f_s`` of shape
            (B, widths[s], R / 2^s, ...), float.
        """
        if x.dim() != 5 or x.shape[1] != 1:
            raise ValueError(f"expected occupancy input (B, 1, R, R, R), got {tuple(x.shape)}")
        feats = [x]
        net = x
        for s, block in enumerate(self.blocks):
            if s > 0:
                net = F.max_pool3d(net, 2)
            net = block(net)
            feats.append(net)
        return feats

    def decode(self, feats: list[torch.Tensor], points: torch.Tensor) -> torch.Tensor:
        """Offsets from the feature grids of :meth:`encode`.

        Args:
            feats: Output of :meth:`encode` (batch B).
            points: Query points ``(x, y, z)``, normalized grid coordinates, shape (B, N, 3), float32.

        Returns:
            Offsets to the predicted closest points [normalized units], shape (B, N, 3), float32.
        """
        if points.dim() != 3 or points.shape[-1] != 3 or points.shape[0] != feats[0].shape[0]:
            raise ValueError(f"expected points (B={feats[0].shape[0]}, N, 3), got {tuple(points.shape)}")
        p = points.float()
        b, n = p.shape[:2]
        q = p[:, :, None, :] + self.stencil  # (B, N, K, 3)
        sampled = sample_features(feats, q).permute(0, 2, 1, 3).reshape(b, n, -1)  # (B, C, N, K) -> (B, N, C*K)
        h = self.mlp(torch.cat([sampled, p], dim=-1))
        return self.head(h).float() * (2.0 / self.resolution)

    def forward(self, x: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Offsets ``h_theta(V, x) - x`` [normalized], (B, N, 3) float32, for ±1 input x (B, 1, R, R, R)."""
        return self.decode(self.encode(x), points)


def build_closest_net(config: dict | None = None) -> ClosestPointNet:
    """Make a :class:`ClosestPointNet` from a plain config dict (stored in checkpoints).

    Raises:
        ValueError: Invalid config (see :func:`resolve_config`).
    """
    return ClosestPointNet(config)


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def closest_point_loss(model: ClosestPointNet, x: torch.Tensor, points: torch.Tensor,
                       closest: torch.Tensor, *, feats: list[torch.Tensor] | None = None) -> torch.Tensor:
    """Mean Euclidean error of the predicted closest points [normalized units], scalar float32.

    The (unsquared) distance weighs every query alike whatever its distance to the surface, and is
    the quantity the evaluation reports.

    Args:
        model: The network.
        x: Occupancy as ±1, (B, 1, R, R, R), float32.
        points: Queries, normalized, (B, N, 3), float32.
        closest: Their exact closest points, normalized, (B, N, 3), float32.
        feats: Precomputed ``model.encode(x)`` (skips the encoder).
    """
    offset = model.decode(feats if feats is not None else model.encode(x), points)
    err = offset - (closest.float() - points.float())
    # the epsilon keeps the gradient finite at zero error
    return torch.sqrt((err * err).sum(-1) + 1e-12).mean()


# ------------------------------------------------------------------------------------ checkpoints


def save_closest_checkpoint(path: str | os.PathLike, model: ClosestPointNet, *, step: int = 0,
                            extra: dict | None = None, half: bool = False) -> Path:
    """Write ``model`` atomically; ``half`` stores float16 weights (the shipped, inference-only form)."""
    from nvmg_warp._io import write_atomic

    state = {k: (v.detach().cpu().half() if half and v.is_floating_point() else v.detach().cpu())
             for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "version": VERSION, "config": dict(model.config),
               "dtype": "float16" if half else "float32", "step": int(step), "model": state,
               "extra": dict(extra or {})}
    return write_atomic(path, lambda p: torch.save(payload, p))


def load_closest_checkpoint(path: str | os.PathLike) -> dict:
    """Read and validate a checkpoint header.

    Raises:
        CheckpointError: Missing, unreadable/truncated, another format or a newer version, missing keys.
    """
    path = Path(path)
    ckpt = read_checkpoint_header(path, fmt=FORMAT, version=VERSION, required=("version", "config", "model"),
                                  kind="closest-point checkpoint")
    if not isinstance(ckpt["config"], dict):
        raise CheckpointError(f"{path}: config must be a dict, got {type(ckpt['config']).__name__}")
    return ckpt


def load_closest_net(path: str | os.PathLike, *, device: str | torch.device = "cpu") -> ClosestPointNet:
    """Load a checkpoint into a float32 model in eval mode on ``device``.

    Raises:
        CheckpointError: See :func:`load_closest_checkpoint`; also a config that builds no model,
            or weights that do not fit the model the config describes.
    """
    ckpt = load_closest_checkpoint(path)
    try:
        model = build_closest_net(ckpt["config"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: bad closest-net config: {exc}") from exc
    _load_state(model, ckpt["model"], where=str(path))
    return model.eval().to(device)


def export_closest_fp16(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Write a float16 inference copy of checkpoint ``src`` to ``dst`` (validates ``src`` first)."""
    ckpt = load_closest_checkpoint(src)
    model = load_closest_net(src)
    extra = dict(ckpt.get("extra") or {})
    extra["exported_from_step"] = int(ckpt.get("step", 0))
    return save_closest_checkpoint(dst, model, step=int(ckpt.get("step", 0)), extra=extra, half=True)

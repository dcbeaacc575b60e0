"""3D denoisers for 32³ occupancy diffusion: the paper's 8-layer encoder-decoder and a residual UNet.

Both map ``(x_t, t, y)`` to the predicted noise ``eps`` and share one calling convention:

* ``x``: noisy occupancy, shape (batch, 1, R, R, R), float32 (occupancy encoded as ±1 before noising);
* ``t``: integer timesteps in ``[0, T)``, shape (batch,), int64;
* ``y``: class labels in ``[0, class_count]``, shape (batch,), int64, or ``None``. Label ``class_count``
  is the "no class" token used for classifier-free guidance; ``None`` means "no class" too.

``build_model(config)`` makes either network from a plain ``dict`` (stored in checkpoints). This module
imports torch only.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

#: architectures known to :func:`build_model`
ARCHITECTURES = ("paper", "unet")


def _groups(channels: int) -> int:
    """GroupNorm group count: a divisor of ``channels``, at most 32, with >= 4 channels a group."""
    g = math.gcd(channels, 32)
    while g > 1 and channels // g < 4:
        g //= 2
    return g


def timestep_embedding(t: torch.Tensor, dim: int, *, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal timestep features (Vaswani et al.; Ho et al. 2020).

    Args:
        t: Timesteps, shape (batch,), any numeric dtype.
        dim: Feature size (even).
        max_period: Longest period of the sinusoids.

    Returns:
        Features, shape (batch, dim), float32.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=1)


class ConditionEmbedding(nn.Module):
    """Timestep (+ optional class) embedding: sinusoid -> MLP, plus a learned class vector.

    Args:
        dim: Output size.
        class_count: Number of classes; 0 for an unconditional model. One extra "no class" row is
            allocated at index ``class_count``.
    """

    def __init__(self, dim: int, class_count: int = 0):
        super().__init__()
        self.dim = dim
        self.class_count = class_count
        self.mlp = nn.Sequential(nn.Linear(dim, dim * 4), nn.SiLU(), nn.Linear(dim * 4, dim * 4))
        self.out_dim = dim * 4
        self.label = nn.Embedding(class_count + 1, dim * 4) if class_count > 0 else None

    def forward(self, t: torch.Tensor, y: torch.Tensor | None) -> torch.Tensor:
        """Embedding, shape (batch, 4*dim), float32."""
        emb = self.mlp(timestep_embedding(t, self.dim))
        if self.label is not None:
            if y is None:
                y = torch.full_like(t, self.class_count, dtype=torch.long)
            emb = emb + self.label(y.long())
        return emb


class PaperConvNet(nn.Module):
    """The NVMG appendix denoiser: 8 conv layers, widths 32, 64, 128, 256 | 256, 128, 64, 32.

    Encoder: a stride-1 conv at 32³, then three stride-2 convs 32 -> 16 -> 8 -> 4 (the paper's "from 32
    to 4" with four layers). Decoder: a stride-1 transposed conv at 4³, then three stride-2 transposed
    convs 4 -> 32. Each layer gets the timestep (and class) embedding as a per-channel bias; a final
    1x1x1 conv maps 32 channels to the noise.

    ``skips=True`` (default) adds each encoder output to the decoder output of the same resolution
    (the widths pair up exactly: 32|32, 64|64, 128|128, 256|256), as in the PVD-style network the
    paper cites. ``skips=False`` is the literal 8-layer reading; it cannot predict ε: white noise at
    32³ does not pass a 4³ bottleneck, and L_ddpm stays at ~1.0 (measured on CPU: 1.00 after 100
    steps, while the skip version falls at once).

    Args:
        resolution: Grid size R (divisible by 8).
        class_count: 0 for unconditional, else the number of classes.
        widths: The eight layer widths.
        emb_dim: Sinusoid size of the timestep embedding.
        skips: Add encoder outputs to the decoder outputs of the same resolution.
    """

    def __init__(
        self,
        resolution: int = 32,
        class_count: int = 0,
        widths: tuple[int, ...] = (32, 64, 128, 256, 256, 128, 64, 32),
        emb_dim: int = 64,
        skips: bool = True,
    ):
        super().__init__()
        if len(widths) != 8:
            raise ValueError(f"expected 8 widths, got {widths}")
        if resolution % 8:
            raise ValueError(f"resolution must be divisible by 8, got {resolution}")
        if skips and any(widths[i] != widths[7 - i] for i in range(4)):
            raise ValueError(f"skips need mirrored widths, got {widths}")
        self.skips = skips
        self.emb = ConditionEmbedding(emb_dim, class_count)
        w = list(widths)
        self.layers = nn.ModuleList()
        self.bias = nn.ModuleList()
        self.norms = nn.ModuleList()
        c_in = 1
        for i in range(8):
            if i < 4:
                stride = 1 if i == 0 else 2
                layer = nn.Conv3d(c_in, w[i], 3, stride=stride, padding=1)
            elif i == 4:
                layer = nn.ConvTranspose3d(c_in, w[i], 3, stride=1, padding=1)
            else:
                layer = nn.ConvTranspose3d(c_in, w[i], 4, stride=2, padding=1)
            self.layers.append(layer)
            self.bias.append(nn.Linear(self.emb.out_dim, w[i]))
            self.norms.append(nn.GroupNorm(min(8, w[i]), w[i]))
            c_in = w[i]
        self.out = nn.Conv3d(c_in, 1, 1)

    def forward(self, x: torch.Tensor, t: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise, shape of ``x``."""
        emb = F.silu(self.emb(t, y))
        h = x
        enc = []
        for i, (layer, bias, norm) in enumerate(zip(self.layers, self.bias, self.norms)):
            h = layer(h)
            h = F.silu(norm(h + bias(emb)[:, :, None, None, None].to(h.dtype)))
            if i < 4:
                enc.append(h)
            elif self.skips:
                h = h + enc[7 - i]
        return self.out(h)


class ResBlock3d(nn.Module):
    """GroupNorm -> SiLU -> conv3 -> (+ embedding) -> GroupNorm -> SiLU -> dropout -> conv3, plus skip.

    Args:
        c_in: Input channels.
        c_out: Output channels.
        emb_dim: Size of the conditioning embedding.
        dropout: Dropout probability before the second conv.
    """

    def __init__(self, c_in: int, c_out: int, emb_dim: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.GroupNorm(_groups(c_in), c_in)
        self.conv1 = nn.Conv3d(c_in, c_out, 3, padding=1)
        self.emb = nn.Linear(emb_dim, c_out * 2)
        self.norm2 = nn.GroupNorm(_groups(c_out), c_out)
        self.drop = nn.Dropout(dropout)
        self.conv2 = nn.Conv3d(c_out, c_out, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)
        self.skip = nn.Conv3d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """Output, shape (batch, c_out, D, H, W)."""
        h = self.conv1(F.silu(self.norm1(x)))
        scale, shift = self.emb(F.silu(emb))[:, :, None, None, None].to(h.dtype).chunk(2, dim=1)
        h = self.norm2(h) * (1 + scale) + shift
        h = self.conv2(self.drop(F.silu(h)))
        return self.skip(x) + h


class SelfAttention3d(nn.Module):
    """Multi-head self-attention over all voxels of a (small) feature grid, with a residual.

    Args:
        channels: Feature channels (divisible by ``heads``).
        heads: Attention heads.
    """

    def __init__(self, channels: int, heads: int = 4):
        super().__init__()
        self.norm = nn.GroupNorm(_groups(channels), channels)
        self.qkv = nn.Conv3d(channels, channels * 3, 1)
        self.proj = nn.Conv3d(channels, channels, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        self.heads = heads

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Output, shape of ``x``."""
        b, c, d, h, w = x.shape
        qkv = self.qkv(self.norm(x)).reshape(b, 3, self.heads, c // self.heads, d * h * w)
        q, k, v = (qkv[:, i].transpose(-1, -2) for i in range(3))  # (b, heads, n, c/heads)
        out = F.scaled_dot_product_attention(q, k, v)
        out = out.transpose(-1, -2).reshape(b, c, d, h, w)
        return x + self.proj(out)


class UNet3d(nn.Module):
    """Residual 3D UNet (DDPM style): GroupNorm, FiLM conditioning, concatenated skips.

    Resolution halves at each level after the first (32 -> 16 -> 8 -> 4 for four levels); optional
    self-attention at the coarsest level.

    Args:
        resolution: Grid size R (divisible by ``2 ** (len(channel_mult) - 1)``).
        class_count: 0 for unconditional, else the number of classes.
        base_channels: Channels at full resolution.
        channel_mult: Channel multiplier per level.
        blocks_per_level: Residual blocks per level in the encoder (decoder has one more).
        attention: Self-attention at the coarsest level.
        dropout: Dropout in the residual blocks.
    """

    def __init__(
        self,
        resolution: int = 32,
        class_count: int = 0,
        base_channels: int = 32,
        channel_mult: tuple[int, ...] = (1, 2, 4, 4),
        blocks_per_level: int = 1,
        attention: bool = True,
        dropout: float = 0.0,
    ):
        super().__init__()
        levels = len(channel_mult)
        if resolution % (2 ** (levels - 1)):
            raise ValueError(f"resolution {resolution} not divisible by 2**{levels - 1}")
        self.emb = ConditionEmbedding(base_channels, class_count)
        ed = self.emb.out_dim
        chans = [base_channels * m for m in channel_mult]
        self.inp = nn.Conv3d(1, chans[0], 3, padding=1)
        self.down = nn.ModuleList()
        self.downsample = nn.ModuleList()
        skip_ch = [chans[0]]
        c = chans[0]
        for lvl, co in enumerate(chans):
            blocks = nn.ModuleList()
            for _ in range(blocks_per_level):
                blocks.append(ResBlock3d(c, co, ed, dropout))
                c = co
                skip_ch.append(c)
            self.down.append(blocks)
            if lvl < levels - 1:
                self.downsample.append(nn.Conv3d(c, c, 3, stride=2, padding=1))
                skip_ch.append(c)
        self.mid1 = ResBlock3d(c, c, ed, dropout)
        self.mid_attn = SelfAttention3d(c) if attention else nn.Identity()
        self.mid2 = ResBlock3d(c, c, ed, dropout)
        self.up = nn.ModuleList()
        self.upsample = nn.ModuleList()
        for lvl in reversed(range(levels)):
            blocks = nn.ModuleList()
            for _ in range(blocks_per_level + 1):
                blocks.append(ResBlock3d(c + skip_ch.pop(), chans[lvl], ed, dropout))
                c = chans[lvl]
            self.up.append(blocks)
            if lvl > 0:
                self.upsample.append(nn.Conv3d(c, c, 3, padding=1))
        self.out_norm = nn.GroupNorm(_groups(c), c)
        self.out = nn.Conv3d(c, 1, 3, padding=1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, t: torch.Tensor, y: torch.Tensor | None = None) -> torch.Tensor:
        """Predicted noise, shape of ``x``."""
        emb = self.emb(t, y)
        h = self.inp(x)
        skips = [h]
        for lvl, blocks in enumerate(self.down):
            for block in blocks:
                h = block(h, emb)
                skips.append(h)
            if lvl < len(self.downsample):
                h = self.downsample[lvl](h)
                skips.append(h)
        h = self.mid2(self.mid_attn(self.mid1(h, emb)), emb)
        for i, blocks in enumerate(self.up):
            for block in blocks:
                h = block(torch.cat([h, skips.pop()], dim=1), emb)
            if i < len(self.upsample):
                h = self.upsample[i](F.interpolate(h, scale_factor=2, mode="nearest"))
        return self.out(F.silu(self.out_norm(h)))


def build_model(config: dict) -> nn.Module:
    """Make a denoiser from a plain config dict.

    Args:
        config: ``{"arch": "paper" | "unet", "resolution": int, "class_count": int, ...}``; the other
            keys are the keyword arguments of :class:`PaperConvNet` or :class:`UNet3d`.

    Returns:
        The (randomly initialised) module, float32, on the CPU.

    Raises:
        ValueError: Unknown architecture or argument.
    """
    cfg = dict(config)
    arch = cfg.pop("arch", "unet")
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {ARCHITECTURES}")
    for key in ("channel_mult", "widths"):
        if key in cfg:
            cfg[key] = tuple(cfg[key])
    cls = PaperConvNet if arch == "paper" else UNet3d
    try:
        return cls(**cfg)
    except TypeError as exc:
        raise ValueError(f"bad {arch} model config {config}: {exc}") from exc


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _onednn_conv3d_forward(self: nn.Conv3d, x: torch.Tensor) -> torch.Tensor:
    """``Conv3d.forward`` through oneDNN whenever it can run there (see :func:`prefer_onednn_convs`)."""
    if (x.device.type == "cpu" and x.dtype == torch.float32 and self.weight.dtype == torch.float32
            and torch.backends.mkldnn.enabled and not (torch.is_grad_enabled() and (
                x.requires_grad or self.weight.requires_grad))):
        return torch.mkldnn_convolution(x, self.weight, self.bias, self.padding, self.stride, self.dilation,
                                        self.groups)
    return nn.Conv3d.forward(self, x)


def prefer_onednn_convs(model: nn.Module) -> int:
    """Run the model's ``Conv3d`` layers through oneDNN on the CPU at every size, for inference.

    torch routes a float32 CPU convolution of batch 1 to its im2col fallback (``slow_conv3d_forward``)
    when ``channels * depth * height`` of the input is at most 20480: in the shipped UNet every 3x3x3
    layer at 16^3 and below. oneDNN runs them faster: one call of the UNet at batch 1 takes 0.28
    instead of 0.34-0.36 CPU-s (one thread, 2-core VM; ``benchmarks/gen_speed.py``), i.e. ~1 CPU-s of
    the 15 calls of a ``generate`` shape. The sums run in another order, so the network's outputs move
    in their last bits (~1e-6); the sampled grids were the same voxel for voxel: 100 of 100 at batch 1
    (20 per class, seed 0; ``benchmarks/gen_speed.py --onednn-check 20``, ``docs/session6_gen_onednn.json``),
    21-26 % less CPU a shape. Layers with another padding mode, other
    dtypes or devices, and anything that needs a gradient keep torch's own path.

    Returns:
        The number of layers switched (their instances' ``forward`` is replaced; weights untouched).
    """
    import types

    if not (torch.backends.mkldnn.is_available() and hasattr(torch, "mkldnn_convolution")):
        return 0
    count = 0
    for mod in model.modules():
        if (type(mod) is nn.Conv3d and mod.padding_mode == "zeros" and isinstance(mod.padding, tuple)
                and "forward" not in mod.__dict__):
            mod.forward = types.MethodType(_onednn_conv3d_forward, mod)
            count += 1
    return count

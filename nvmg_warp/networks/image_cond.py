"""Image-conditional voxel diffusion (paper §4.2): a ResNet-18 whose features condition the 3D UNet.

:class:`ImageConditionedUNet` wraps an unmodified :class:`~nvmg_warp.networks.unet3d.UNet3d` (usually
initialised from the shipped class-conditional weights) and injects the image in one or two ways,
without touching ``unet3d.py``:

* ``"film"``: the pooled image feature, through a zero-initialised linear map, is added to the UNet's
  timestep embedding, which every residual block turns into a per-channel scale and shift (FiLM);
* ``"film+xattn"``: in addition, a cross-attention block after the UNet's bottleneck self-attention
  lets each of the 4^3 bottleneck voxels attend to the ResNet's last feature map (3 x 3 tokens at 96 px);
  its output projection starts at zero, so training starts from the unconditional model.

Both hooks replace a submodule of the UNet (``unet.emb`` and ``unet.mid_attn``) by a wrapper that
calls the original, so the UNet's own weights load unchanged. The image is dropped (replaced by a
learned null feature) with probability ``p_uncond`` in training, for classifier-free guidance on the
image. A linear head on the pooled feature predicts the class (an auxiliary loss that speeds up the
encoder's training from scratch, and the class shown to the user).

Checkpoint (``torch.save`` dict, read with ``weights_only=True``)::

    {"format": "nvmg-warp/image-diffusion", "version": 1, "dtype": "float16" | "float32", "step": int,
     "config": {"unet": {...build_model config...}, "encoder": {"width": int}, "mode": str,
                "diffusion": {...}, "classes": [...], "resolution": 32, "image_size": 96},
     "model": state_dict, "extra": {...}}

This module imports torch only.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import torch
from torch import nn
from torch.nn import functional as F

from nvmg_warp.errors import CheckpointError

from .diffusion import GaussianDiffusion
from .image_encoder import ResNet18
from .unet3d import _groups, build_model

FORMAT = "nvmg-warp/image-diffusion"
VERSION = 1
MODES = ("film", "film+xattn")
REQUIRED_KEYS = ("format", "version", "config", "dtype", "step", "model")
REQUIRED_CONFIG_KEYS = ("unet", "encoder", "mode", "diffusion", "classes", "resolution", "image_size")


class _CondEmbedding(nn.Module):
    """The UNet's embedding plus the projected image feature set by the wrapper for this forward pass."""

    def __init__(self, base: nn.Module, feature_dim: int):
        super().__init__()
        self.base = base
        self.out_dim = base.out_dim
        dim = base.out_dim
        self.proj = nn.Sequential(nn.Linear(feature_dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        nn.init.zeros_(self.proj[2].weight)
        nn.init.zeros_(self.proj[2].bias)
        self.cond: torch.Tensor | None = None

    def forward(self, t: torch.Tensor, y: torch.Tensor | None) -> torch.Tensor:
        emb = self.base(t, y)
        return emb if self.cond is None else emb + self.proj(self.cond).to(emb.dtype)


class CrossAttention3d(nn.Module):
    """Voxels of a feature grid attend to image tokens (multi-head), with a residual, zero-initialised.

    Args:
        channels: Grid channels (divisible by ``heads``).
        token_dim: Size of each image token.
        heads: Attention heads.
    """

    def __init__(self, channels: int, token_dim: int, heads: int = 4):
        super().__init__()
        self.norm = nn.GroupNorm(_groups(channels), channels)
        self.q = nn.Linear(channels, channels)
        self.kv = nn.Linear(token_dim, 2 * channels)
        self.pos = nn.Parameter(torch.zeros(1, 64, token_dim))  # learned token positions (up to 64 tokens)
        self.out = nn.Linear(channels, channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.heads = heads

    def forward(self, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """``x`` (b, c, d, h, w) plus attention over ``tokens`` (b, n, token_dim); shape of ``x``."""
        b, c, d, h, w = x.shape
        n = tokens.shape[1]
        q = self.q(self.norm(x).flatten(2).transpose(1, 2))  # (b, dhw, c)
        k, v = self.kv(tokens + self.pos[:, :n].to(tokens.dtype)).to(q.dtype).chunk(2, dim=-1)

        def heads(z):
            return z.reshape(b, z.shape[1], self.heads, c // self.heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(heads(q), heads(k), heads(v))
        out = out.transpose(1, 2).reshape(b, d * h * w, c)
        return x + self.out(out).transpose(1, 2).reshape(b, c, d, h, w)


class _MidWithCross(nn.Module):
    """The UNet's bottleneck self-attention followed by cross-attention to the current image tokens."""

    def __init__(self, base: nn.Module, cross: CrossAttention3d):
        super().__init__()
        self.base = base
        self.cross = cross
        self.tokens: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.base(x)
        return h if self.tokens is None else self.cross(h, self.tokens)


class ImageConditionedUNet(nn.Module):
    """ResNet-18 + 3D UNet denoiser conditioned on one image per grid.

    Args:
        unet_config: :func:`~nvmg_warp.networks.unet3d.build_model` config (``arch`` must be ``"unet"``).
        encoder_width: First-stage width of the ResNet-18.
        mode: ``"film"`` or ``"film+xattn"`` (see the module docstring).
        class_count: Classes of the auxiliary head.
    """

    def __init__(self, unet_config: dict, *, encoder_width: int = 32, mode: str = "film", class_count: int = 5):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if unet_config.get("arch", "unet") != "unet":
            raise ValueError("image conditioning wraps the residual UNet (arch 'unet')")
        self.mode = mode
        self.unet = build_model(unet_config)
        self.encoder = ResNet18(encoder_width)
        fd = self.encoder.feature_dim
        self.unet.emb = _CondEmbedding(self.unet.emb, fd)
        if mode == "film+xattn":
            mid_ch = self.unet.mid1.conv2.out_channels
            self.unet.mid_attn = _MidWithCross(self.unet.mid_attn, CrossAttention3d(mid_ch, fd))
        self.null_feature = nn.Parameter(torch.zeros(fd))
        self.class_head = nn.Linear(fd, class_count)

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ResNet features ``(pooled (b, D), tokens (b, n, D))`` of images (b, 3, H, W) in [0, 1]."""
        return self.encoder(images)

    def drop(self, cond: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Replace the features of the samples where ``mask`` (b,) bool is set by the null condition."""
        pooled, tokens = cond
        m = mask[:, None].to(pooled.dtype)
        pooled = pooled * (1 - m) + self.null_feature.to(pooled.dtype)[None] * m
        return pooled, tokens * (1 - m[:, :, None])

    def null(self, batch: int, like: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The null (image-free) condition for ``batch`` samples, shaped like ``like``."""
        return self.drop(like, torch.ones(batch, dtype=torch.bool, device=like[0].device))

    def forward(self, x: torch.Tensor, t: torch.Tensor, y: torch.Tensor | None,
                cond: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Predicted noise, shape of ``x`` (b, 1, R, R, R); ``cond`` from :meth:`encode` (or :meth:`drop`)."""
        pooled, tokens = cond
        self.unet.emb.cond = pooled
        if self.mode == "film+xattn":
            self.unet.mid_attn.tokens = tokens
        try:
            return self.unet(x, t, y)
        finally:
            self.unet.emb.cond = None
            if self.mode == "film+xattn":
                self.unet.mid_attn.tokens = None

    def denoiser(self, cond: tuple[torch.Tensor, torch.Tensor], *, guidance: float = 1.0):
        """A ``(x_t, t, y) -> eps`` callable for the samplers of :class:`GaussianDiffusion`.

        ``guidance`` != 1 runs classifier-free guidance on the image:
        ``eps = eps_null + guidance * (eps_image - eps_null)``.
        """
        if guidance == 1.0:
            return lambda x, t, y: self(x, t, None, cond)
        null = self.null(cond[0].shape[0], cond)

        def eps(x, t, y):
            both = self(torch.cat([x, x]), torch.cat([t, t]), None,
                        (torch.cat([cond[0], null[0]]), torch.cat([cond[1], null[1]])))
            e_c, e_u = both.float().chunk(2)
            return e_u + guidance * (e_c - e_u)

        return eps


def load_unet_state(model: ImageConditionedUNet, state: dict) -> None:
    """Load a plain UNet ``state_dict`` (e.g. the shipped class-conditional weights) into ``model.unet``.

    The wrapped submodules keep the original weights under ``.base``; the new conditioning layers keep
    their initialisation (zero output maps: the model starts as the class-free UNet).

    Raises:
        CheckpointError: The weights do not fit the UNet.
    """
    remap = {}
    for k, v in state.items():
        if k.startswith("emb."):
            k = "emb.base." + k[4:]
        elif k.startswith("mid_attn.") and model.mode == "film+xattn":
            k = "mid_attn.base." + k[9:]
        remap[k] = v.float() if torch.is_tensor(v) and v.is_floating_point() else v
    result = model.unet.load_state_dict(remap, strict=False)
    new = [k for k in result.missing_keys if not (k.startswith("emb.proj.") or k.startswith("mid_attn.cross."))]
    if new or result.unexpected_keys:
        raise CheckpointError(f"UNet weights do not fit: missing {new[:4]}, unexpected {result.unexpected_keys[:4]}")


def _check_config(config, where: str) -> None:
    if not isinstance(config, dict):
        raise CheckpointError(f"{where}: config must be a dict")
    missing = [k for k in REQUIRED_CONFIG_KEYS if k not in config]
    if missing:
        raise CheckpointError(f"{where}: config lacks {missing}")


def build_image_model(config: dict) -> tuple[ImageConditionedUNet, GaussianDiffusion]:
    """Make the model and schedule a checkpoint config describes (random weights, CPU, float32)."""
    model = ImageConditionedUNet(config["unet"], encoder_width=int(config["encoder"]["width"]), mode=config["mode"],
                                 class_count=len(config["classes"]))
    return model, GaussianDiffusion(**config["diffusion"])


def save_image_checkpoint(path: str | os.PathLike, model: ImageConditionedUNet, config: dict, *, step: int = 0,
                          half: bool = True, extra: dict | None = None) -> Path:
    """Write the model's weights (float16 when ``half``) and config atomically; returns ``Path(path)``."""
    from nvmg_warp._io import write_atomic

    _check_config(config, str(path))
    state = {k: (v.detach().half() if half and v.is_floating_point() else v.detach()).cpu()
             for k, v in model.state_dict().items()}
    payload = {"format": FORMAT, "version": VERSION, "dtype": "float16" if half else "float32", "step": int(step),
               "config": config, "model": state, "extra": extra or {}}
    return write_atomic(path, lambda p: torch.save(payload, p))


def load_image_model(path: str | os.PathLike, *, device: str | torch.device = "cpu"
                     ) -> tuple[ImageConditionedUNet, GaussianDiffusion, dict]:
    """Load an image-diffusion checkpoint into an eval-mode float32 model on ``device``.

    Raises:
        CheckpointError: Missing, corrupt, another format or version, or weights that do not fit.
    """
    from .checkpoint import read_checkpoint_header

    path = Path(path)
    ckpt = read_checkpoint_header(path, fmt=FORMAT, version=VERSION, required=REQUIRED_KEYS,
                                  kind="image-diffusion checkpoint")
    config = ckpt["config"]
    _check_config(config, str(path))
    try:
        model, diffusion = build_image_model(config)
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{path}: bad config: {exc}") from exc
    state = {k: v.float() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in ckpt["model"].items()}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not match the config: {str(exc).splitlines()[0]}") from exc
    return model.eval().to(device), diffusion, config


# ----------------------------------------------------------------------------------------------------
# SDEdit conditioning: a ResNet-18 + 3D decoder predicts the grid, the diffusion model refines it.

DECODER_FORMAT = "nvmg-warp/image-voxels"
DECODER_VERSION = 1


class ImageToVoxels(nn.Module):
    """ResNet-18 features -> coarse occupancy logits (batch, R, R, R) and class logits.

    The decoder maps the pooled feature to a 4^3 grid of ``channels[0]`` channels, then doubles the
    resolution with transposed convolutions (GroupNorm, SiLU) up to ``resolution``.

    Args:
        encoder_width: First-stage width of the ResNet-18.
        class_count: Classes of the class head.
        resolution: Output grid side (4 * 2^k).
        channels: Decoder channels at 4^3, 8^3, ...; one entry per resolution step plus one.
    """

    def __init__(self, *, encoder_width: int = 32, class_count: int = 5, resolution: int = 32,
                 channels: tuple[int, ...] = (64, 48, 32, 16)):
        super().__init__()
        steps = int(round(math.log2(resolution / 4)))
        if 4 * 2 ** steps != resolution or len(channels) != steps + 1:
            raise ValueError(f"resolution {resolution} needs {steps + 1} decoder widths, got {channels}")
        self.encoder = ResNet18(encoder_width)
        fd = self.encoder.feature_dim
        self.class_head = nn.Linear(fd, class_count)
        self.fc = nn.Linear(fd, channels[0] * 64)
        self.c0 = channels[0]
        layers = []
        for a, b in zip(channels[:-1], channels[1:]):
            layers += [nn.GroupNorm(_groups(a), a), nn.SiLU(), nn.ConvTranspose3d(a, b, 4, stride=2, padding=1)]
        last = channels[-1]
        layers += [nn.GroupNorm(_groups(last), last), nn.SiLU(), nn.Conv3d(last, 1, 3, padding=1)]
        self.decoder = nn.Sequential(*layers)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(occupancy logits (b, R, R, R), class logits (b, classes))`` of images (b, 3, H, W) in [0, 1]."""
        pooled, _ = self.encoder(images)
        h = self.fc(pooled).view(-1, self.c0, 4, 4, 4)
        return self.decoder(h)[:, 0], self.class_head(pooled)


@torch.no_grad()
def sdedit_refine(denoiser, diffusion: GaussianDiffusion, occupancy_prob: torch.Tensor, *, strength: float = 0.5,
                  steps: int = 20, y: torch.Tensor | None = None, generator=None, eta: float = 0.0) -> torch.Tensor:
    """Refine predicted grids with the diffusion model (SDEdit, Meng et al. 2022).

    The ±1 encoding of ``occupancy_prob`` is noised to timestep ``strength * T`` in closed form and
    denoised by DDIM on ``steps`` evenly spaced timesteps: the image decides the shape's layout, the
    diffusion model its local structure. ``strength`` 0 returns the prediction unchanged.

    Args:
        denoiser: ``(x_t, t, y) -> eps`` (e.g. the shipped class-conditional UNet).
        diffusion: Its schedule.
        occupancy_prob: Predicted occupancy probabilities, shape (b, R, R, R), float in [0, 1].
        strength: Share of the diffusion chain re-run, in [0, 1].
        steps: DDIM steps from ``strength * T`` down to 0.
        y: Class labels (b,), int64, or None.
        generator: CPU generator, or one per sample (see ``GaussianDiffusion._randn``).
        eta: DDIM stochasticity.

    Returns:
        Refined grids in ±1 (b, 1, R, R, R), float32 (occupied where > 0).
    """
    x0 = (2.0 * occupancy_prob - 1.0).unsqueeze(1).float()
    if strength <= 0:
        return x0
    t0 = min(int(round(strength * (diffusion.timesteps - 1))), diffusion.timesteps - 1)
    ts = sorted({int(v) for v in torch.linspace(0, t0, max(1, steps)).round().long().tolist()}, reverse=True)
    noise = diffusion._randn(tuple(x0.shape), generator, x0.device)
    x = diffusion.q_sample(x0, torch.full((x0.shape[0],), t0, dtype=torch.long, device=x0.device), noise)
    for i, t in enumerate(ts):
        t_prev = ts[i + 1] if i + 1 < len(ts) else -1
        tt = torch.full((x.shape[0],), t, device=x.device, dtype=torch.long)
        eps = denoiser(x, tt, y).float()
        abar = float(diffusion.alphas_cumprod[t])
        abar_prev = float(diffusion.alphas_cumprod[t_prev]) if t_prev >= 0 else 1.0
        x0_hat = diffusion.predict_x0(x, t, eps).clamp(-1.0, 1.0)
        eps = (x - abar ** 0.5 * x0_hat) / (1.0 - abar) ** 0.5
        sigma = eta * ((1 - abar_prev) / (1 - abar) * (1 - abar / abar_prev)) ** 0.5
        x = abar_prev ** 0.5 * x0_hat + max(1 - abar_prev - sigma ** 2, 0.0) ** 0.5 * eps
        if sigma > 0 and t_prev >= 0:
            x = x + sigma * diffusion._randn(tuple(x.shape), generator, x.device)
    return x


def save_decoder_checkpoint(path: str | os.PathLike, model: ImageToVoxels, config: dict, *, step: int = 0,
                            extra: dict | None = None) -> Path:
    """Write an :class:`ImageToVoxels` (float16 weights) and its config atomically.

    ``config``: ``{"encoder": {"width"}, "classes", "resolution", "image_size", "channels",
    "sdedit": {"strength", "steps"}}``.
    """
    from nvmg_warp._io import write_atomic

    state = {k: (v.detach().half() if v.is_floating_point() else v.detach()).cpu()
             for k, v in model.state_dict().items()}
    payload = {"format": DECODER_FORMAT, "version": DECODER_VERSION, "dtype": "float16", "step": int(step),
               "config": config, "model": state, "extra": extra or {}}
    return write_atomic(path, lambda p: torch.save(payload, p))


def load_decoder(path: str | os.PathLike, *, device: str | torch.device = "cpu") -> tuple[ImageToVoxels, dict]:
    """Load an :class:`ImageToVoxels` checkpoint (eval mode, float32). Raises :class:`CheckpointError`."""
    from .checkpoint import read_checkpoint_header

    path = Path(path)
    ckpt = read_checkpoint_header(path, fmt=DECODER_FORMAT, version=DECODER_VERSION, required=REQUIRED_KEYS,
                                  kind="image-voxels checkpoint")
    cfg = ckpt["config"]
    try:
        model = ImageToVoxels(encoder_width=int(cfg["encoder"]["width"]), class_count=len(cfg["classes"]),
                              resolution=int(cfg["resolution"]), channels=tuple(cfg["channels"]))
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ckpt["model"].items()})
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: config or weights do not fit: {str(exc).splitlines()[0]}") from exc
    return model.eval().to(device), cfg

"""Training loop for the voxel diffusion denoiser: resumable, AMP on CUDA, seeded, DDP under torchrun.

One process per GPU under ``torchrun --nproc_per_node=K`` (``WORLD_SIZE`` set): each rank draws its
own share of the batch (``batch_size // world``), gradients are averaged by
``DistributedDataParallel``, and only rank 0 writes checkpoints and logs.

Files in ``out_dir`` (rank 0):

* ``last.pt``: full checkpoint (model, EMA, optimizer, scaler, step), written every
  ``ckpt_every`` steps and at the end, atomically;
* ``loss.csv``: ``step,loss,val_loss,lr,elapsed_s,samples_per_s``, one row per ``log_every`` steps.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from nvmg_warp.errors import CheckpointError

from .checkpoint import check_compatible, load_checkpoint, save_checkpoint
from .diffusion import GaussianDiffusion
from .ema import EMA
from .unet3d import build_model, parameter_count


@dataclass
class TrainConfig:
    """Optimisation settings.

    Attributes:
        steps: Optimizer steps in total (a resumed run continues up to this count).
        batch_size: Global batch size (split over DDP ranks).
        lr: Peak AdamW learning rate.
        min_lr_ratio: Final learning rate as a fraction of ``lr`` (cosine decay over the run).
        warmup_steps: Linear warm-up steps.
        weight_decay: AdamW weight decay.
        ema_decay: EMA decay of the sampling weights.
        p_uncond: Probability of replacing the label by "no class" (classifier-free guidance).
        grad_clip: Max gradient norm (0 = off).
        amp: "auto" (bf16 on CUDA, off on CPU), "bf16", "fp16" or "none".
        seed: Seed of the model init and the batch draws.
        log_every: Steps per log row / callback.
        val_every: Steps per validation loss (0 = only at log rows when val data exists).
        ckpt_every: Steps per checkpoint.
        time_budget_s: Stop after this much wall time (None = no limit); the cosine schedule then
            runs over ``max(step/steps, elapsed/time_budget_s)``.
        flip_axes: Grid axes (1..3 of (N,R,R,R)... given as 0..2 for x,y,z) mirrored at random.
        channels_last: Use the ``channels_last_3d`` memory format on CUDA.
    """

    steps: int = 20000
    batch_size: int = 64
    lr: float = 2e-4
    min_lr_ratio: float = 0.1
    warmup_steps: int = 200
    weight_decay: float = 0.0
    ema_decay: float = 0.999
    p_uncond: float = 0.1
    grad_clip: float = 1.0
    amp: str = "auto"
    seed: int = 0
    log_every: int = 50
    val_every: int = 0
    ckpt_every: int = 1000
    time_budget_s: float | None = None
    flip_axes: tuple[int, ...] = field(default_factory=tuple)
    channels_last: bool = False


@dataclass
class TrainLog:
    """One progress record, passed to the training callback.

    Attributes:
        step: Optimizer steps done.
        loss: Mean training loss since the previous record.
        val_loss: Validation loss (fixed noise and timesteps) or NaN.
        lr: Current learning rate.
        elapsed_s: Wall time since this run (not the resumed one) started [s].
        samples_per_s: Training throughput.
    """

    step: int
    loss: float
    val_loss: float
    lr: float
    elapsed_s: float
    samples_per_s: float


@dataclass
class TrainResult:
    """Outcome of :func:`train_diffusion`.

    Attributes:
        step: Final step.
        history: All log records of this run.
        checkpoint: Path of ``last.pt`` (None on ranks other than 0).
    """

    step: int
    history: list[TrainLog]
    checkpoint: Path | None


def _dist_info() -> tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def _amp_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    if amp not in ("auto", "bf16", "fp16", "none"):
        raise ValueError(f"amp must be auto|bf16|fp16|none, got {amp!r}")
    if device.type != "cuda" or amp == "none":
        return None
    return torch.float16 if amp == "fp16" else torch.bfloat16


def _lr_at(cfg: TrainConfig, step: int, elapsed: float) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = step / max(cfg.steps, 1)
    if cfg.time_budget_s:
        progress = max(progress, elapsed / cfg.time_budget_s)
    progress = min(max(progress, 0.0), 1.0)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def _to_pm1(occ_u8: torch.Tensor) -> torch.Tensor:
    """(B, R, R, R) uint8 {0,1} -> (B, 1, R, R, R) float32 {-1,+1}."""
    return occ_u8.float().mul_(2).sub_(1).unsqueeze(1)


@torch.no_grad()
def validation_loss(
    model,
    diffusion: GaussianDiffusion,
    occupancy: torch.Tensor,
    labels: torch.Tensor | None,
    *,
    seed: int = 1234,
    batch_size: int = 64,
    amp_dtype: torch.dtype | None = None,
) -> float:
    """L_ddpm on fixed data with fixed timesteps (evenly spread) and fixed noise: comparable across runs.

    Args:
        model: Denoiser.
        diffusion: Schedule.
        occupancy: Grids, shape (N, R, R, R), uint8 or bool, on the model's device.
        labels: Labels, shape (N,), int64, or None.
        seed: Seed of the fixed noise.
        batch_size: Evaluation batch.
        amp_dtype: Autocast dtype on CUDA, or None.

    Returns:
        Mean squared noise error, float.
    """
    device = occupancy.device
    n = occupancy.shape[0]
    gen = torch.Generator().manual_seed(seed)
    t_all = torch.linspace(0, diffusion.timesteps - 1, n).round().long()[torch.randperm(n, generator=gen)]
    total, count = 0.0, 0
    was_training = model.training
    model.eval()
    for i in range(0, n, batch_size):
        x0 = _to_pm1(occupancy[i : i + batch_size].to(torch.uint8))
        noise = torch.randn(x0.shape, generator=gen).to(device)
        t = t_all[i : i + batch_size].to(device)
        y = None if labels is None else labels[i : i + batch_size]
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            eps = model(diffusion.q_sample(x0, t, noise), t, y)
        total += F.mse_loss(eps.float(), noise, reduction="sum").item()
        count += noise.numel()
    model.train(was_training)
    return total / count


def train_diffusion(
    occupancy: np.ndarray,
    labels: np.ndarray | None,
    classes: list[str] | tuple[str, ...],
    *,
    model_config: dict,
    train_config: TrainConfig | None = None,
    diffusion_config: dict | None = None,
    out_dir: str | os.PathLike,
    resume: str | os.PathLike | None = None,
    init_weights: str | os.PathLike | None = None,
    device: str | torch.device | None = None,
    val_occupancy: np.ndarray | None = None,
    val_labels: np.ndarray | None = None,
    callback: Callable[[TrainLog], None] | None = None,
    extra: dict | None = None,
) -> TrainResult:
    """Train an ε-prediction denoiser on occupancy grids with L_ddpm.

    Args:
        occupancy: Training grids, shape (N, R, R, R), bool.
        labels: Class index per grid, shape (N,), int64, or None (unconditional).
        classes: Class names (``model_config["class_count"]`` must equal its length, or 0).
        model_config: :func:`~nvmg_warp.networks.unet3d.build_model` config.
        train_config: Optimisation settings.
        diffusion_config: :class:`GaussianDiffusion` arguments (default T=1000, 1e-4..0.02).
        out_dir: Folder for ``last.pt`` and ``loss.csv``.
        resume: Checkpoint to continue from (model, EMA, optimizer, step); must match the configs.
        init_weights: Checkpoint whose weights (EMA if present) initialise model and EMA (a fresh
            optimizer; for fine-tuning or continuing from an inference export).
        device: "cpu", "cuda", "cuda:0"...; default CUDA if available. Under DDP: ``cuda:LOCAL_RANK``.
        val_occupancy: Held-out grids for the validation loss, (M, R, R, R) bool, or None.
        val_labels: Their labels, (M,), int64.
        callback: Called with a :class:`TrainLog` every ``log_every`` steps (rank 0).
        extra: Plain data stored in the checkpoint (e.g. the command line).

    Returns:
        :class:`TrainResult`.

    Raises:
        CheckpointError: ``resume``/``init_weights`` unreadable or not matching the configs.
        ValueError: Bad shapes or settings.
    """
    cfg = train_config or TrainConfig()
    if occupancy.ndim != 4 or occupancy.dtype != bool:
        raise ValueError(f"expected (N, R, R, R) bool occupancy, got {occupancy.shape} {occupancy.dtype}")
    n, r = occupancy.shape[0], occupancy.shape[1]
    class_count = int(model_config.get("class_count", 0))
    if class_count and (labels is None or class_count != len(classes)):
        raise ValueError(f"class_count {class_count} needs labels and {class_count} class names")
    world, rank, local = _dist_info()
    ddp = world > 1
    if ddp:
        import torch.distributed as dist

        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if not dist.is_initialized():
            dist.init_process_group(backend)
        device = torch.device(f"cuda:{local}") if backend == "nccl" else torch.device("cpu")
        if device.type == "cuda":
            torch.cuda.set_device(device)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    amp_dtype = _amp_dtype(cfg.amp, device)
    full_config = {
        "model": dict(model_config),
        "diffusion": dict(diffusion_config or GaussianDiffusion().config()),
        "classes": list(classes),
        "resolution": int(r),
    }
    diffusion = GaussianDiffusion(**full_config["diffusion"])
    torch.manual_seed(cfg.seed)
    model = build_model(model_config).to(device)
    ema = EMA(model, cfg.ema_decay)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    step = 0
    if resume is not None:
        ckpt = load_checkpoint(resume, map_location=device)
        check_compatible(ckpt, full_config, where=str(resume))
        try:
            model.load_state_dict(ckpt["model"])
            if ckpt.get("ema") is not None:
                ema.load_state_dict(ckpt["ema"], ckpt.get("ema_updates", 0))
            if ckpt.get("optimizer") is not None:
                opt.load_state_dict(ckpt["optimizer"])
            if ckpt.get("scaler") is not None:
                scaler.load_state_dict(ckpt["scaler"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise CheckpointError(f"{resume}: cannot resume from it: {exc}") from exc
        step = int(ckpt["step"])
    elif init_weights is not None:
        from .checkpoint import build_from_checkpoint

        ckpt = load_checkpoint(init_weights)
        check_compatible(ckpt, full_config, where=str(init_weights))
        init_model, _ = build_from_checkpoint(ckpt, where=str(init_weights))
        model.load_state_dict(init_model.state_dict())
        ema = EMA(model, cfg.ema_decay)
    if cfg.channels_last and device.type == "cuda":
        model = model.to(memory_format=torch.channels_last_3d)
        ema.model = ema.model.to(memory_format=torch.channels_last_3d)
    train_model = model
    if ddp:
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        train_model = DistributedDataParallel(model, device_ids=ids)

    data = torch.from_numpy(occupancy.astype(np.uint8)).to(device)
    lab = torch.from_numpy(np.asarray(labels, np.int64)).to(device) if labels is not None else None
    val_data = val_lab = None
    if val_occupancy is not None:
        val_data = torch.from_numpy(val_occupancy.astype(np.uint8)).to(device)
        if val_labels is not None:
            val_lab = torch.from_numpy(np.asarray(val_labels, np.int64)).to(device)
    per_rank = max(1, cfg.batch_size // world)
    gen = torch.Generator(device=device).manual_seed(cfg.seed * 1000003 + rank * 7919 + step)
    out_dir = Path(out_dir)
    is_main = rank == 0
    if is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        log_path = out_dir / "loss.csv"
        if step == 0 or not log_path.exists():
            log_path.write_text("step,loss,val_loss,lr,elapsed_s,samples_per_s\n")
    extra = dict(extra or {})
    extra.update(train_config=asdict(cfg), parameters=parameter_count(model))
    history: list[TrainLog] = []

    def save():
        if not is_main:
            return None
        return save_checkpoint(
            out_dir / "last.pt",
            config=full_config,
            model_state=model.state_dict(),
            ema_state=ema.state_dict(),
            optimizer_state=opt.state_dict(),
            scaler_state=scaler.state_dict(),
            step=step,
            ema_updates=ema.updates,
            extra=extra,
        )

    model.train()
    t_start = time.perf_counter()
    t_log, loss_acc, loss_n, seen = t_start, 0.0, 0, 0
    path = None
    while step < cfg.steps:
        elapsed = time.perf_counter() - t_start
        if cfg.time_budget_s is not None and elapsed >= cfg.time_budget_s:
            break
        lr = _lr_at(cfg, step, elapsed)
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(0, n, (per_rank,), device=device, generator=gen)
        x0 = _to_pm1(data[idx])
        for ax in cfg.flip_axes:
            flip = torch.rand(per_rank, device=device, generator=gen) < 0.5
            x0 = torch.where(flip[:, None, None, None, None], x0.flip(ax + 2), x0)
        y = None
        if lab is not None:
            y = lab[idx]
            if cfg.p_uncond > 0:
                drop = torch.rand(per_rank, device=device, generator=gen) < cfg.p_uncond
                y = torch.where(drop, torch.full_like(y, class_count), y)
        if cfg.channels_last and device.type == "cuda":
            x0 = x0.contiguous(memory_format=torch.channels_last_3d)
        with torch.autocast(device.type, dtype=amp_dtype, enabled=amp_dtype is not None):
            loss = diffusion.loss(train_model, x0, y, generator=gen)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        if cfg.grad_clip > 0:
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        scaler.step(opt)
        scaler.update()
        ema.update(model)
        step += 1
        seen += per_rank * world
        loss_acc += loss.detach()
        loss_n += 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            mean_loss = float(loss_acc) / loss_n
            now = time.perf_counter()
            val = float("nan")
            want_val = cfg.val_every == 0 or step % cfg.val_every == 0
            if val_data is not None and want_val and is_main:
                val = validation_loss(ema.model, diffusion, val_data, val_lab, amp_dtype=amp_dtype)
            rec = TrainLog(step, mean_loss, val, lr, now - t_start, seen / max(now - t_log, 1e-9))
            history.append(rec)
            if is_main:
                with open(log_path, "a") as f:
                    f.write(f"{rec.step},{rec.loss:.6f},{rec.val_loss:.6f},{rec.lr:.3e},"
                            f"{rec.elapsed_s:.1f},{rec.samples_per_s:.1f}\n")
                if callback is not None:
                    callback(rec)
            t_log, loss_acc, loss_n, seen = time.perf_counter(), 0.0, 0, 0
        if step % cfg.ckpt_every == 0:
            path = save()
    path = save()
    if ddp:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return TrainResult(step, history, path)

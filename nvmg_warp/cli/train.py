"""``nvmg-warp train diffusion --data DIR|FILE.npz|procedural -o OUTDIR``: train the voxel diffusion model.

``--data`` is a packed dataset (``.npz`` from :func:`nvmg_warp.networks.dataset.save_dataset`), a
folder holding ``train.npz`` (and optionally ``val.npz``), a folder of ``<category>/*.npy`` grids, or
``procedural`` (builds ``--per-class`` shapes of each ``--categories`` with :mod:`nvmg_warp.data`).
Resumable (``--resume OUTDIR/last.pt``); mixed precision on CUDA; under ``torchrun
--nproc_per_node=K`` it trains with DistributedDataParallel. ``--export-fp16 FILE`` writes the small
inference copy (EMA weights in float16) at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from nvmg_warp.errors import NvmgError

from . import add_common_args


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register ``train diffusion`` and its flags."""
    sub = parser.add_subparsers(dest="network", metavar="NETWORK", required=True)
    p = sub.add_parser("diffusion", help="the voxel DDPM (paper §3.1)")
    p.add_argument("--data", required=True, help="DIR | FILE.npz | procedural")
    p.add_argument("-o", "--output", required=True, help="folder for last.pt and loss.csv")
    p.add_argument("--categories", default="all", help="procedural data: comma list or 'all'")
    p.add_argument("--per-class", type=int, default=200, help="procedural data: shapes per category")
    p.add_argument("--arch", choices=("unet", "paper"), default="unet",
                   help="unet: residual 3D UNet (default); paper: the appendix 8-layer conv net")
    p.add_argument("--base-channels", type=int, default=32)
    p.add_argument("--channel-mult", default="1,1,2,2", help="UNet channel multipliers per level")
    p.add_argument("--unconditional", action="store_true", help="ignore the class labels")
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--lr", type=float, default=2e-4)
    p.add_argument("--ema-decay", type=float, default=0.999)
    p.add_argument("--amp", choices=("auto", "bf16", "fp16", "none"), default="auto")
    p.add_argument("--time-budget", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--ckpt-every", type=int, default=1000)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--resume", default=None, help="checkpoint to continue from")
    p.add_argument("--export-fp16", default=None, help="write the float16 EMA weights here at the end")
    add_common_args(p)


def _load_data(spec: str, args):
    from nvmg_warp.networks.dataset import VoxelDataset, load_dataset

    if spec == "procedural":
        from nvmg_warp.data.procedural import resolve_categories
        from nvmg_warp.data.voxels import generate_voxel_dataset

        cats = resolve_categories(args.categories)
        occ = [generate_voxel_dataset(c, args.per_class, seed=args.seed) for c in cats]
        lab = [np.full(len(o), i, np.int64) for i, o in enumerate(occ)]
        return VoxelDataset(np.concatenate(occ), np.concatenate(lab), tuple(cats)), None
    path = Path(spec)
    if path.is_file():
        return load_dataset(path), None
    if not path.is_dir():
        raise NvmgError(f"--data {spec}: no such file or folder (or use 'procedural')")
    if (path / "train.npz").is_file():
        val = load_dataset(path / "val.npz") if (path / "val.npz").is_file() else None
        return load_dataset(path / "train.npz"), val
    cats = sorted(d.name for d in path.iterdir() if d.is_dir() and any(d.glob("*.npy")))
    if not cats:
        raise NvmgError(f"--data {spec}: no train.npz and no <category>/*.npy folders")
    occ, lab = [], []
    for i, c in enumerate(cats):
        for f in sorted((path / c).glob("*.npy")):
            occ.append(np.load(f).astype(bool))
            lab.append(i)
    return VoxelDataset(np.stack(occ), np.array(lab, np.int64), tuple(cats)), None


def run(args: argparse.Namespace) -> int:
    """Train; returns the exit code."""
    from nvmg_warp.networks.checkpoint import export_fp16
    from nvmg_warp.networks.train import TrainConfig, train_diffusion

    data, val = _load_data(args.data, args)
    classes = list(data.classes)
    cond = not args.unconditional
    class_count = len(classes) if cond else 0
    model_config = {"arch": args.arch, "resolution": data.resolution, "class_count": class_count}
    if args.arch == "unet":
        model_config.update(base_channels=args.base_channels,
                            channel_mult=[int(m) for m in args.channel_mult.split(",")])
    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, ema_decay=args.ema_decay,
                      amp=args.amp, seed=args.seed, log_every=args.log_every, ckpt_every=args.ckpt_every,
                      time_budget_s=args.time_budget, flip_axes=(0,))
    bar = None
    if not args.quiet and sys.stderr.isatty():
        from tqdm.auto import tqdm

        bar = tqdm(total=args.steps, desc="train diffusion", file=sys.stderr)

    def callback(rec):
        if bar is not None:
            bar.n = rec.step
            bar.set_postfix(loss=f"{rec.loss:.4f}", val=f"{rec.val_loss:.4f}")
        elif not args.quiet:
            print(f"step {rec.step} loss {rec.loss:.5f} val {rec.val_loss:.5f} lr {rec.lr:.2e}", flush=True)

    result = train_diffusion(
        data.occupancy, data.labels if cond else None, classes if cond else [], model_config=model_config,
        train_config=cfg, out_dir=args.output, resume=args.resume, device=args.device,
        val_occupancy=None if val is None else val.occupancy,
        val_labels=None if val is None or not cond else val.labels,
        callback=callback, extra={"argv": sys.argv[1:]},
    )
    if bar is not None:
        bar.close()
    if args.export_fp16 and result.checkpoint is not None:
        export_fp16(result.checkpoint, args.export_fp16)
    if not args.quiet and result.checkpoint is not None:
        last = result.history[-1] if result.history else None
        print(json.dumps({"step": result.step, "checkpoint": str(result.checkpoint),
                          "loss": None if last is None else last.loss}))
    return 0

"""Train the image-conditional voxel diffusion model (paper §4.2) on a GPU, compare conditioning modes.

For each ``--modes`` entry (``film``, ``film+xattn``) one run, each ``--budget-s`` seconds of training:
ResNet-18 (from scratch) + the shipped class-conditional UNet (fine-tuned; the image replaces the class),
L_ddpm + ``--ce-weight`` x cross-entropy of the class head, AdamW, bf16 autocast on CUDA, EMA weights.
Then, on the held-out renders (``val.npz``): DDIM samples for each image (guidance 1 and
``--guidance``), their IoU with the true grid; and the voxel-only baseline: the shipped class-
conditional model (told the true class, not shown the image), ``--baseline-k`` samples per shape.

Inputs (``--data``): ``train.npz`` and ``val.npz`` of :func:`nvmg_warp.data.renders.build_render_dataset`.
Mode ``decoder`` alone instead trains the SDEdit model (:class:`ImageToVoxels`: ResNet-18 + 3D decoder,
BCE + class cross-entropy; no diffusion training, so it fits a CPU) and reports its grid IoU.

Outputs (``--out``): ``image_<mode>_fp16.pt`` (inference weights, ``+`` written as ``-``),
``loss_<mode>.csv``, ``samples.npz`` (every sampled grid, bit-packed), ``summary.json``.

CPU smoke run (seconds)::

    python scripts/train_image_device.py --data .train/img --out /tmp/img_smoke --device cpu --steps 3 \\
        --batch 4 --eval-n 4 --ddim-steps 2 --baseline-k 1

Device run (the shipped weights; see nvmg_warp/assets/IMAGE_TRAINING.md)::

    PYTHONPATH=. python scripts/train_image_device.py --data .train/img --out $OUT --budget-s 120
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvmg_warp.data.renders import load_render_dataset  # noqa: E402
from nvmg_warp.networks.checkpoint import build_from_checkpoint, load_checkpoint  # noqa: E402
from nvmg_warp.networks.ema import EMA  # noqa: E402
from nvmg_warp.networks.image_cond import (  # noqa: E402
    ImageConditionedUNet,
    ImageToVoxels,
    load_unet_state,
    save_decoder_checkpoint,
    save_image_checkpoint,
)

DEFAULT_INIT = Path(__file__).resolve().parents[1] / "nvmg_warp" / "assets" / "diffusion_voxels32_fp16.pt"


def iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-grid IoU of two (n, R, R, R) bool tensors, (n,) float."""
    inter = (a & b).flatten(1).sum(1).float()
    union = (a | b).flatten(1).sum(1).float().clamp(min=1)
    return inter / union


def to_images(u8: torch.Tensor) -> torch.Tensor:
    """(b, H, W, 3) uint8 -> (b, 3, H, W) float in [0, 1]."""
    return u8.permute(0, 3, 1, 2).float().div_(255.0)


def augment(img: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random shift (up to 4 px, white fill) and per-image brightness/contrast jitter of (b, 3, H, W)."""
    b, _, h, w = img.shape
    dx, dy = (int(v) for v in torch.randint(-4, 5, (2,), generator=gen))
    padded = F.pad(img, (4, 4, 4, 4), value=1.0)
    img = padded[:, :, 4 + dy:4 + dy + h, 4 + dx:4 + dx + w]
    scale = 1.0 + 0.2 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    return (1.0 - (1.0 - img) * scale.to(img.device)).clamp(0.0, 1.0)


@torch.no_grad()
def sample_grids(denoise, diffusion, n: int, *, steps: int, seed: int, device, eta: float = 1.0) -> torch.Tensor:
    """DDIM samples (n, R, R, R) bool from ``denoise``; sample i's noise depends on (seed, i) only."""
    gens = [torch.Generator().manual_seed(seed * 1_000_003 + i) for i in range(n)]
    x = diffusion.ddim_sample(denoise, (n, 1, 32, 32, 32), steps=steps, eta=eta, generator=gens, device=device)
    return x[:, 0] > 0


def train_mode(mode: str, args, train: dict, init_state: dict, unet_config: dict, diffusion, device, amp) -> dict:
    torch.manual_seed(args.seed)
    classes = train["classes"]
    model = ImageConditionedUNet(unet_config, encoder_width=args.width, mode=mode, class_count=len(classes))
    load_unet_state(model, init_state)
    model.to(device).train()
    new = [p for n, p in model.named_parameters() if not n.startswith("unet.") or ".proj." in n or ".cross." in n]
    new_ids = {id(p) for p in new}
    old = [p for p in model.parameters() if id(p) not in new_ids]
    opt = torch.optim.AdamW([{"params": old, "lr": args.lr_unet}, {"params": new, "lr": args.lr_new}],
                            weight_decay=1e-4)
    base_lr = [args.lr_unet, args.lr_new]
    ema = EMA(model, args.ema)
    imgs = torch.from_numpy(train["images"]).to(device)
    grids = torch.from_numpy(train["occupancy"]).to(device)
    shape_of = torch.from_numpy(train["shape_index"]).to(device)
    labels = torch.from_numpy(train["labels"]).to(device)
    gen = torch.Generator().manual_seed(args.seed)
    dgen = torch.Generator(device=device).manual_seed(args.seed + 1)
    rows = ["step,loss,ddpm,ce,acc,lr,elapsed_s"]
    t0 = time.perf_counter()
    step = 0
    acc_sum = {"loss": 0.0, "ddpm": 0.0, "ce": 0.0, "acc": 0.0, "n": 0}
    while True:
        elapsed = time.perf_counter() - t0
        if (args.steps and step >= args.steps) or (not args.steps and elapsed >= args.budget_s):
            break
        progress = step / args.steps if args.steps else elapsed / args.budget_s
        warm = min(1.0, (step + 1) / args.warmup)
        cos = 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
        for g, lr in zip(opt.param_groups, base_lr):
            g["lr"] = lr * warm * cos
        idx = torch.randint(0, len(imgs), (args.batch,), generator=gen).to(device)
        image = augment(to_images(imgs[idx]), gen)
        sidx = shape_of[idx]
        x0 = grids[sidx].float().mul(2).sub(1).unsqueeze(1)
        drop = (torch.rand(args.batch, generator=gen) < args.p_uncond).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            cond = model.encode(image)
            logits = model.class_head(cond[0].float())
            ce = F.cross_entropy(logits.float(), labels[sidx])
            dropped = model.drop(cond, drop)
            ddpm = diffusion.loss(lambda x, t, y: model(x, t, None, dropped), x0, None, generator=dgen)
            loss = ddpm + args.ce_weight * ce
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        ema.update(model)
        step += 1
        acc_sum["loss"] += float(loss)
        acc_sum["ddpm"] += float(ddpm)
        acc_sum["ce"] += float(ce)
        acc_sum["acc"] += float((logits.argmax(1) == labels[sidx]).float().mean())
        acc_sum["n"] += 1
        if step % args.log_every == 0:
            n = acc_sum.pop("n")
            rows.append(f"{step},{acc_sum['loss'] / n:.5f},{acc_sum['ddpm'] / n:.5f},{acc_sum['ce'] / n:.4f},"
                        f"{acc_sum['acc'] / n:.3f},{opt.param_groups[1]['lr']:.2e},{time.perf_counter() - t0:.1f}")
            print(mode, rows[-1], flush=True)
            acc_sum = {"loss": 0.0, "ddpm": 0.0, "ce": 0.0, "acc": 0.0, "n": 0}
    train_s = time.perf_counter() - t0
    return {"model": ema.model.eval(), "steps": step, "train_s": train_s, "rows": rows}


def train_decoder(args, train: dict, val: dict, device, amp, out: Path) -> dict:
    """Mode ``decoder``: ResNet-18 + 3D decoder, BCE on the occupancy + CE on the class (SDEdit model)."""
    torch.manual_seed(args.seed)
    classes = train["classes"]
    model = ImageToVoxels(encoder_width=args.width, class_count=len(classes)).to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr_new, weight_decay=1e-4)
    ema = EMA(model, args.ema)
    imgs = torch.from_numpy(train["images"]).to(device)
    grids = torch.from_numpy(train["occupancy"]).to(device)
    shape_of = torch.from_numpy(train["shape_index"]).to(device)
    labels = torch.from_numpy(train["labels"]).to(device)
    pos_weight = torch.tensor(args.pos_weight, device=device)
    gen = torch.Generator().manual_seed(args.seed)
    rows = ["step,loss,bce,ce,acc,lr,elapsed_s"]
    t0 = time.perf_counter()
    step = 0
    acc = np.zeros(4)
    while True:
        elapsed = time.perf_counter() - t0
        if (args.steps and step >= args.steps) or (not args.steps and elapsed >= args.budget_s):
            break
        progress = step / args.steps if args.steps else elapsed / args.budget_s
        cos = 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(progress, 1)))
        lr = args.lr_new * min(1.0, (step + 1) / args.warmup) * cos
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(0, len(imgs), (args.batch,), generator=gen).to(device)
        sidx = shape_of[idx]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            logits, cls = model(augment(to_images(imgs[idx]), gen))
        bce = F.binary_cross_entropy_with_logits(logits.float(), grids[sidx].float(), pos_weight=pos_weight)
        ce = F.cross_entropy(cls.float(), labels[sidx])
        loss = bce + args.ce_weight * ce
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        ema.update(model)
        step += 1
        acc += [float(loss), float(bce), float(ce), float((cls.argmax(1) == labels[sidx]).float().mean())]
        if step % args.log_every == 0:
            a = acc / args.log_every
            rows.append(f"{step},{a[0]:.5f},{a[1]:.5f},{a[2]:.4f},{a[3]:.3f},{lr:.2e},{time.perf_counter() - t0:.1f}")
            print("decoder", rows[-1], flush=True)
            acc[:] = 0
            (out / "loss_decoder.csv").write_text("\n".join(rows) + "\n")
            save_decoder_checkpoint(out / "image_decoder_fp16.pt", ema.model, _decoder_config(args, train), step=step,
                                    extra={"train_s": time.perf_counter() - t0, "command": " ".join(sys.argv)})
    model = ema.model.eval()
    save_decoder_checkpoint(out / "image_decoder_fp16.pt", model, _decoder_config(args, train), step=step,
                            extra={"train_s": time.perf_counter() - t0, "command": " ".join(sys.argv)})
    (out / "loss_decoder.csv").write_text("\n".join(rows) + "\n")
    with torch.no_grad():
        image = to_images(torch.from_numpy(val["images"]).to(device))
        logits, cls = model(image)
    truth = torch.from_numpy(val["occupancy"][val["shape_index"]]).to(device)
    vlab = val["labels"][val["shape_index"]]
    ious = iou(logits > 0, truth).cpu().numpy()
    entry = {"steps": step, "train_s": round(time.perf_counter() - t0, 1),
             "class_accuracy": float((cls.argmax(1).cpu().numpy() == vlab).mean()),
             "iou_decoder": {c: float(ious[vlab == i].mean()) for i, c in enumerate(classes)}}
    entry["iou_decoder"]["all"] = float(ious.mean())
    return entry


def _decoder_config(args, train) -> dict:
    return {"encoder": {"width": args.width}, "classes": train["classes"], "resolution": 32,
            "image_size": int(train["images"].shape[1]), "channels": [64, 48, 32, 16],
            "sdedit": {"strength": args.sdedit_strength, "steps": args.sdedit_steps}}


@torch.no_grad()
def evaluate(model, diffusion, val: dict, args, device, amp) -> dict:
    n = args.eval_n or len(val["images"])
    image = to_images(torch.from_numpy(val["images"][:n]).to(device))
    truth = torch.from_numpy(val["occupancy"][val["shape_index"][:n]]).to(device)
    labels = torch.from_numpy(val["labels"][val["shape_index"][:n]]).to(device)
    out = {}
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
        cond = model.encode(image)
        out["class_accuracy"] = float((model.class_head(cond[0].float()).argmax(1) == labels).float().mean())
        cond = (cond[0].float(), cond[1].float())
        for g in sorted({1.0, args.guidance}):
            grids = sample_grids(model.denoiser(cond, guidance=g), diffusion, n, steps=args.ddim_steps,
                                 seed=args.seed, device=device)
            out[f"g{g:g}"] = {"iou": iou(grids, truth).cpu().numpy(), "grids": grids.cpu().numpy()}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="folder with train.npz and val.npz (renders)")
    p.add_argument("--out", required=True)
    p.add_argument("--init", default=str(DEFAULT_INIT), help="class-conditional UNet checkpoint to start from")
    p.add_argument("--modes", default="film,film+xattn")
    p.add_argument("--budget-s", type=float, default=120.0, help="training seconds per mode")
    p.add_argument("--steps", type=int, default=0, help="fixed step count instead of the time budget")
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--width", type=int, default=32, help="ResNet-18 first-stage width")
    p.add_argument("--lr-unet", type=float, default=1e-4)
    p.add_argument("--lr-new", type=float, default=5e-4)
    p.add_argument("--warmup", type=int, default=100)
    p.add_argument("--ema", type=float, default=0.995)
    p.add_argument("--p-uncond", type=float, default=0.1)
    p.add_argument("--ce-weight", type=float, default=0.1)
    p.add_argument("--guidance", type=float, default=2.0)
    p.add_argument("--ddim-steps", type=int, default=50)
    p.add_argument("--eval-n", type=int, default=0, help="held-out images to sample (0 = all)")
    p.add_argument("--baseline-k", type=int, default=8, help="baseline samples per held-out shape")
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pos-weight", type=float, default=2.0, help="decoder: BCE weight of filled voxels")
    p.add_argument("--sdedit-strength", type=float, default=0.5, help="decoder: share of the chain re-run")
    p.add_argument("--sdedit-steps", type=int, default=10, help="decoder: DDIM steps of the refinement")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    amp = device.type == "cuda"
    if amp:
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    train = load_render_dataset(Path(args.data) / "train.npz")
    val = load_render_dataset(Path(args.data) / "val.npz")
    ckpt = load_checkpoint(args.init)
    base, diffusion = build_from_checkpoint(ckpt, where=args.init)
    if list(ckpt["config"]["classes"]) != list(train["classes"]):
        raise SystemExit(f"class order differs: {ckpt['config']['classes']} vs {train['classes']}")
    unet_config = ckpt["config"]["model"]
    init_state = base.state_dict()
    print(f"data: {len(train['images'])} train images of {len(train['labels'])} shapes, {len(val['images'])} val; "
          f"device {device} {torch.cuda.get_device_name() if amp else ''}", flush=True)
    summary = {"args": vars(args), "classes": train["classes"], "modes": {}}
    samples = {}
    n = args.eval_n or len(val["images"])
    val_labels = val["labels"][val["shape_index"][:n]]
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if modes == ["decoder"]:  # the SDEdit model alone (cheap enough for a CPU): no diffusion training
        summary["modes"]["decoder"] = train_decoder(args, train, val, device, amp, out)
        (out / "summary.json").write_text(json.dumps(summary, indent=1))
        print("decoder", json.dumps(summary["modes"]["decoder"]), flush=True)
        return 0
    for mode in modes:
        res = train_mode(mode, args, train, init_state, unet_config, diffusion, device, amp)
        tag = mode.replace("+", "-")
        (out / f"loss_{tag}.csv").write_text("\n".join(res["rows"]) + "\n")
        config = {"unet": unet_config, "encoder": {"width": args.width}, "mode": mode,
                  "diffusion": diffusion.config(), "classes": train["classes"], "resolution": 32,
                  "image_size": int(train["images"].shape[1])}
        save_image_checkpoint(out / f"image_{tag}_fp16.pt", res["model"], config, step=res["steps"],
                              extra={"train_s": res["train_s"], "command": " ".join(sys.argv)})
        t = time.perf_counter()
        ev = evaluate(res["model"], diffusion, val, args, device, amp)
        entry = {"steps": res["steps"], "train_s": round(res["train_s"], 1),
                 "eval_s": round(time.perf_counter() - t, 1), "class_accuracy": ev["class_accuracy"]}
        for key, v in ev.items():
            if key.startswith("g"):
                samples[f"{tag}_{key}"] = np.packbits(v["grids"].reshape(n, -1), axis=1)
                entry[f"iou_{key}"] = {c: float(v["iou"][val_labels == i].mean())
                                       for i, c in enumerate(train["classes"])}
                entry[f"iou_{key}"]["all"] = float(v["iou"].mean())
        summary["modes"][mode] = entry
        print(mode, json.dumps(entry), flush=True)
        del res, ev
    # voxel-only baseline: the shipped class-conditional model, told the class, not shown the image
    base = base.to(device).eval()
    truth = torch.from_numpy(val["occupancy"][val["shape_index"][:n]]).to(device)
    k = args.baseline_k
    y = torch.from_numpy(np.repeat(val_labels, k)).to(device)
    gens = [torch.Generator().manual_seed(args.seed * 1_000_003 + i) for i in range(n * k)]
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
        x = diffusion.ddim_sample(base, (n * k, 1, 32, 32, 32), steps=args.ddim_steps, eta=1.0, y=y, generator=gens,
                                  device=device, class_count=len(train["classes"]))
    grids = (x[:, 0] > 0).reshape(n, k, 32, 32, 32)
    ious = torch.stack([iou(grids[:, j], truth) for j in range(k)], 1).cpu().numpy()
    samples["baseline"] = np.packbits(grids.cpu().numpy().reshape(n * k, -1), axis=1)
    summary["baseline"] = {"k": k, "iou_first": {c: float(ious[val_labels == i, 0].mean())
                                                 for i, c in enumerate(train["classes"])},
                           "iou_best_of_k": {c: float(ious[val_labels == i].max(1).mean())
                                             for i, c in enumerate(train["classes"])}}
    summary["baseline"]["iou_first"]["all"] = float(ious[:, 0].mean())
    summary["baseline"]["iou_best_of_k"]["all"] = float(ious.max(1).mean())
    summary["wall_s"] = round(time.perf_counter() - t_all, 1)
    np.savez_compressed(out / "samples.npz", val_labels=val_labels, **samples)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print("baseline", json.dumps(summary["baseline"]), flush=True)
    print("wall_s", summary["wall_s"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

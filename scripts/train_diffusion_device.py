"""One-call GPU job that trained the shipped voxel diffusion weights (see nvmg_warp/assets/TRAINING.md).

Run (device machine, repo root, data built by scripts/build_diffusion_dataset.py and carried):
    PYTHONPATH=. python scripts/train_diffusion_device.py --data .train --out $OUT --deadline 540

Phases, all within --deadline seconds of wall time:
  0. throughput check: channels_last_3d on/off (a few steps each), keeps the faster;
  1. paper 8-layer ConvNet baseline, class-conditional, --compare-s seconds  -> paper_loss.csv;
  2. per-class alternative: UNet on chairs only for main/5 seconds (the fair per-class share of the
     same total budget)                                                      -> chair_loss.csv;
  3. main run: class-conditional UNet on all classes for the remaining time  -> loss.csv,
     EMA fp16 export every ~60 s                                             -> diffusion_fp16.pt;
  4. sampling: per-shape time for DDIM-50 and DDPM-1000 (batch 1 and batch 40), samples per class,
     validation L_ddpm of every model (chair val for the per-class question) -> summary.json, samples.npz.
"""

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from nvmg_warp.networks.checkpoint import build_from_checkpoint, export_fp16, load_checkpoint, save_checkpoint
from nvmg_warp.networks.dataset import load_dataset
from nvmg_warp.networks.train import TrainConfig, _amp_dtype, train_diffusion, validation_loss
from nvmg_warp.networks.unet3d import build_model

UNET = {"arch": "unet", "resolution": 32, "class_count": 5, "base_channels": 32,
        "channel_mult": [1, 1, 2, 2], "blocks_per_level": 1, "attention": True}
PAPER = {"arch": "paper", "resolution": 32, "class_count": 5}
T0 = time.perf_counter()
DEV = "cuda" if torch.cuda.is_available() else "cpu"


def log(*a):
    print(f"[{time.perf_counter() - T0:6.1f}s]", *a, flush=True)


def throughput(cfg, data, channels_last, bs, steps=12):
    from nvmg_warp.networks.diffusion import GaussianDiffusion

    if DEV == "cpu":
        return 1.0
    torch.manual_seed(0)
    m = build_model(cfg).cuda()
    if channels_last:
        m = m.to(memory_format=torch.channels_last_3d)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-4)
    d = GaussianDiffusion()
    x = torch.from_numpy(data.occupancy[:bs].astype(np.float32) * 2 - 1)[:, None].cuda()
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    y = torch.from_numpy(data.labels[:bs]).cuda()
    for i in range(steps + 3):
        if i == 3:
            torch.cuda.synchronize()
            t0 = time.perf_counter()
        with torch.autocast("cuda", dtype=torch.bfloat16):
            loss = d.loss(m, x, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.cuda.synchronize()
    return bs * steps / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=".train")
    ap.add_argument("--out", default=os.environ.get("OUT", "out"))
    ap.add_argument("--deadline", type=float, default=540.0)
    ap.add_argument("--compare-s", type=float, default=50.0)
    ap.add_argument("--sample-reserve-s", type=float, default=75.0)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--tiny", action="store_true", help="CPU dry run: tiny models, few samples")
    ap.add_argument("--continue-from", default=None,
                    help="skip the comparison phases: initialise the main UNet from this checkpoint (weights, "
                         "EMA if present; fresh optimizer) and train it for the whole deadline")
    ap.add_argument("--eval-per-class", type=int, default=100,
                    help="grids per class sampled by nvmg_warp.generate.generate_voxels -> samples_eval.npz")
    ap.add_argument("--study-per-class", type=int, default=0,
                    help="--continue-from: instead of the old evaluation, the sampler study (DPM-Solver++ / DDIM / "
                         "DDPM, with and without the prior start) on this many grids per class -> study.json, "
                         "study_grids.npz")
    ap.add_argument("--ddpm-per-class", type=int, default=10, help="--study-per-class: grids per class for DDPM-1000")
    ap.add_argument("--class-repeat", default=None,
                    help="--continue-from: oversample classes, e.g. 'lamp:2,table:1.5' repeats every lamp grid twice "
                         "and half the tables once more in each epoch (the prior mean stays the data's own)")
    ap.add_argument("--study-names", default=None,
                    help="--study-per-class: comma list of STUDY / DDPM_STUDY names to run (default: all)")
    a = ap.parse_args()
    global UNET, PAPER
    n_ddim, n_ddpm = (1, 1) if a.tiny else (16, 8)
    if a.tiny:
        UNET = dict(UNET, base_channels=4, channel_mult=[1, 1, 1, 2])
        PAPER = dict(PAPER, widths=[4, 4, 4, 4, 4, 4, 4, 4], emb_dim=8)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path("/tmp/nvmg_run")
    work.mkdir(exist_ok=True)
    torch.backends.cudnn.benchmark = True
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    train, val = load_dataset(Path(a.data) / "train.npz"), load_dataset(Path(a.data) / "val.npz")
    classes = list(train.classes)
    if a.tiny:
        keep = np.concatenate([np.flatnonzero(val.labels == k)[:4] for k in range(len(val.classes))])
        val = val.subset(keep)
    gpu = torch.cuda.get_device_name() if DEV == "cuda" else "cpu"
    log("gpu", gpu, "torch", torch.__version__, "train", train.occupancy.shape,
        "val", val.occupancy.shape, classes)
    summary = {"device": gpu, "torch": torch.__version__, "classes": classes,
               "train_count": int(len(train.labels)), "val_count": int(len(val.labels))}

    # 0. memory format
    tp = {cl: throughput(UNET, train, cl, a.batch) for cl in (False, True)}
    channels_last = tp[True] > tp[False]
    summary["throughput_samples_per_s"] = {"contiguous": tp[False], "channels_last_3d": tp[True]}
    log("throughput", tp, "channels_last", channels_last)

    def cfg(budget, **kw):
        return TrainConfig(steps=10**7, batch_size=a.batch, lr=a.lr, warmup_steps=200, ema_decay=0.999,
                           p_uncond=0.1, amp="bf16", seed=0, log_every=100, val_every=500, ckpt_every=10**9,
                           time_budget_s=budget, flip_axes=(0,), channels_last=channels_last, **kw)

    chair = train.labels == 0
    vsub = np.random.default_rng(0).permutation(len(val.labels))[:250]
    if a.continue_from:
        return continue_main(a, cfg, tp, channels_last, train, val, vsub, classes, work, out, summary,
                             n_ddim, n_ddpm)
    # 1. paper baseline
    r = train_diffusion(train.occupancy, train.labels, classes, model_config=PAPER, train_config=cfg(a.compare_s),
                        out_dir=work / "paper", val_occupancy=val.occupancy[vsub], val_labels=val.labels[vsub],
                        callback=lambda rec: log("paper", rec))
    shutil.copy(work / "paper" / "loss.csv", out / "paper_loss.csv")
    summary["paper_steps"] = r.step
    # main budget
    remaining = a.deadline - (time.perf_counter() - T0) - a.sample_reserve_s
    main_s = remaining / 1.2  # main + per-class share (main/5)
    chair_s = main_s / 5
    # 2. per-class alternative (chairs only, the same class_count=5 model; labels all 0)
    r = train_diffusion(train.occupancy[chair], train.labels[chair], classes, model_config=UNET,
                        train_config=cfg(chair_s), out_dir=work / "chair",
                        val_occupancy=val.occupancy[val.labels == 0], val_labels=val.labels[val.labels == 0],
                        callback=lambda rec: log("chair-only", rec))
    shutil.copy(work / "chair" / "loss.csv", out / "chair_loss.csv")
    summary["chair_only"] = {"steps": r.step, "seconds": chair_s}
    # 3. main run, exporting every ~60 s

    def export_cb(rec):
        log("main", rec)

    ckpt_every = max(200, int(tp[channels_last] * 60 / a.batch))
    c = cfg(main_s)
    c.ckpt_every = ckpt_every

    cb = fp16_exporter(work / "main" / "last.pt", out / "diffusion_fp16.pt", export_cb)

    r = train_diffusion(train.occupancy, train.labels, classes, model_config=UNET, train_config=c,
                        out_dir=work / "main", val_occupancy=val.occupancy[vsub], val_labels=val.labels[vsub],
                        callback=cb, extra={"command": "scripts/train_diffusion_device.py " + json.dumps(vars(a))})
    shutil.copy(work / "main" / "loss.csv", out / "loss.csv")
    export_fp16(work / "main" / "last.pt", out / "diffusion_fp16.pt")
    ck = load_checkpoint(work / "main" / "last.pt")
    save_checkpoint(out / "resume_fp16.pt", config=ck["config"],
                    model_state={k: v.half() if v.is_floating_point() else v for k, v in ck["model"].items()},
                    ema_state={k: v.half() if v.is_floating_point() else v for k, v in ck["ema"].items()},
                    step=ck["step"], ema_updates=ck["ema_updates"], extra=ck["extra"])
    summary["main"] = {"steps": r.step, "seconds": main_s, "batch": a.batch, "lr": a.lr}
    log("main done", r.step)

    # 4. evaluation + sampling (a failure here still leaves the weights and curves under OUT)
    try:
        evaluate(work, val, channels_last, n_ddim, n_ddpm, summary, out)
    except Exception:  # noqa: BLE001 - report and keep what was trained
        import traceback

        traceback.print_exc()
    summary["wall_s"] = time.perf_counter() - T0
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    log("done", json.dumps(summary))


def fp16_exporter(ckpt: Path, dst: Path, log_cb):
    """Training callback: log, and export ``ckpt`` as fp16 to ``dst`` whenever it was rewritten (a killed
    run still returns its latest weights)."""
    last = [time.time()]

    def cb(rec):
        log_cb(rec)
        if ckpt.exists() and ckpt.stat().st_mtime > last[0]:
            export_fp16(ckpt, dst)
            last[0] = time.time()

    return cb


def oversample_index(labels, classes, spec):
    """Indices into the training set with the classes of ``spec`` ('name:factor,...') repeated: factor 2 takes
    every grid of the class twice, 1.5 every grid once and a fixed half of them again (seed 0)."""
    rng = np.random.default_rng(0)
    factors = {}
    for item in spec.split(","):
        name, _, f = item.partition(":")
        if name not in classes:
            raise SystemExit(f"--class-repeat: unknown class {name!r} (classes: {', '.join(classes)})")
        factors[classes.index(name)] = float(f)
    parts = []
    for k in range(len(classes)):
        own = np.flatnonzero(labels == k)
        f = factors.get(k, 1.0)
        if f < 1.0:
            raise SystemExit(f"--class-repeat: factor {f} below 1 for {classes[k]}")
        whole, frac = int(f), f - int(f)
        parts += [own] * whole + [rng.permutation(own)[: int(round(frac * len(own)))]]
    return np.concatenate(parts)


def continue_main(a, cfg, tp, channels_last, train, val, vsub, classes, work, out, summary, n_ddim, n_ddpm):
    """Longer main run from an earlier export (the comparison phases were run once already)."""
    from nvmg_warp.generate import class_prior_mean

    # the class means of the data go into the checkpoint: generate_voxels starts sampling from them
    prior = torch.from_numpy(class_prior_mean(train.occupancy, train.labels, len(classes))).half()
    budget = a.deadline - (time.perf_counter() - T0) - a.sample_reserve_s
    occ, lab = train.occupancy, train.labels
    if a.class_repeat:
        idx = oversample_index(lab, classes, a.class_repeat)
        occ, lab = occ[idx], lab[idx]
        summary["class_repeat"] = {"spec": a.class_repeat,
                                   "counts": {c: int((lab == k).sum()) for k, c in enumerate(classes)}}
        log("class repeat", summary["class_repeat"])
    c = cfg(budget)
    c.ckpt_every = max(200, int(tp[channels_last] * 60 / a.batch))
    c.warmup_steps = 100
    c.min_lr_ratio = 0.05
    cb = fp16_exporter(work / "main" / "last.pt", out / "diffusion_fp16.pt", lambda rec: log("main", rec))

    r = train_diffusion(occ, lab, classes, model_config=UNET, train_config=c,
                        out_dir=work / "main", val_occupancy=val.occupancy[vsub], val_labels=val.labels[vsub],
                        init_weights=a.continue_from, callback=cb,
                        extra={"command": "scripts/train_diffusion_device.py " + json.dumps(vars(a)),
                               "prior_mean": prior})
    shutil.copy(work / "main" / "loss.csv", out / "loss_continued.csv")
    export_fp16(work / "main" / "last.pt", out / "diffusion_fp16.pt")
    summary["continued"] = {"from": a.continue_from, "steps": r.step, "seconds": budget, "batch": a.batch,
                            "lr": a.lr}
    log("main done", r.step)
    try:
        if a.study_per_class:
            val_loss(work, val, summary)
            sampler_study(out, classes, a.study_per_class, a.ddpm_per_class, summary, names=a.study_names)
        else:
            evaluate(work, val, channels_last, n_ddim, n_ddpm, summary, out, names=("main",))
            sample_eval(out, classes, a.eval_per_class, summary)
    except Exception:  # noqa: BLE001 - report and keep what was trained
        import traceback

        traceback.print_exc()
    summary["wall_s"] = time.perf_counter() - T0
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    log("done", json.dumps(summary))


def val_loss(work, val, summary):
    """EMA validation L_ddpm of the main run on the whole validation set (all classes, chairs)."""
    amp = _amp_dtype("bf16", torch.device(DEV))
    m, diff = build_from_checkpoint(load_checkpoint(work / "main" / "last.pt"))
    m = m.to(DEV)
    occ = torch.from_numpy(val.occupancy.astype(np.uint8)).to(DEV)
    lab = torch.from_numpy(val.labels).to(DEV)
    summary["val_loss_ema_full_val"] = {"main": {
        "all": validation_loss(m, diff, occ, lab, amp_dtype=amp),
        "chair": validation_loss(m, diff, occ[lab == 0], lab[lab == 0], amp_dtype=amp)}}
    log("val", summary["val_loss_ema_full_val"])


#: The sampler study: name -> generate_voxels keywords (every one without redraws, without the clean-up).
STUDY = {
    "ddim50_eta1": {"sampler": "ddim", "steps": 50, "eta": 1.0, "prior": False},  # the old default
    "ddim50_eta1_prior": {"sampler": "ddim", "steps": 50, "eta": 1.0, "prior": True},
    "ddim50_eta0_prior": {"sampler": "ddim", "steps": 50, "eta": 0.0, "prior": True},
    "dpm10": {"sampler": "dpm", "steps": 10, "prior": False},
    "dpm10_prior": {"sampler": "dpm", "steps": 10, "prior": True},
    "dpm15_prior": {"sampler": "dpm", "steps": 15, "prior": True},
    "dpm20_prior": {"sampler": "dpm", "steps": 20, "prior": True},
    "dpm15_prior_g2": {"sampler": "dpm", "steps": 15, "prior": True, "guidance": 2.0},
    # guidance on the noisiest calls only (the layout of the shape), 20 network calls instead of 30
    "dpm15_prior_g2_k5": {"sampler": "dpm", "steps": 15, "prior": True, "guidance": 2.0, "guidance_calls": 5},
    "dpm15_prior_g3_k5": {"sampler": "dpm", "steps": 15, "prior": True, "guidance": 3.0, "guidance_calls": 5},
    "dpm15_prior_g4_k5": {"sampler": "dpm", "steps": 15, "prior": True, "guidance": 4.0, "guidance_calls": 5},
    "dpm15_prior_g3_k8": {"sampler": "dpm", "steps": 15, "prior": True, "guidance": 3.0, "guidance_calls": 8},
}
DDPM_STUDY = {"ddpm1000": {"sampler": "ddpm", "prior": False}, "ddpm1000_prior": {"sampler": "ddpm", "prior": True}}


def _plausible_many(grids):
    from nvmg_warp.generate import grid_plausibility, is_plausible

    return [(bool(is_plausible(g)), grid_plausibility(g)) for g in grids]


def sampler_study(out, classes, per_class, ddpm_per_class, summary, names=None):
    """Plausibility without redraws and GPU time per shape of each sampler, through generate_voxels."""
    from concurrent.futures import ProcessPoolExecutor

    from nvmg_warp.generate import generate_voxels

    weights = out / "diffusion_fp16.pt"
    try:  # the plausibility check needs scipy; without it the grids come back and are checked at home
        import scipy.ndimage  # noqa: F401
        check = True
    except ImportError:
        check = False

    def sync():
        if DEV == "cuda":
            torch.cuda.synchronize()

    generate_voxels(classes[0], 2, sampler="dpm", steps=3, device=DEV, weights=weights, redraw=False)  # warm-up
    study, packed = {}, {}
    pool = ProcessPoolExecutor(max(1, min(16, os.cpu_count() or 1)))
    try:
        wanted = set(names.split(",")) if names else None
        for name, kw in list(STUDY.items()) + list(DDPM_STUDY.items()):
            n = ddpm_per_class if name in DDPM_STUDY else per_class
            if n < 1 or (wanted is not None and name not in wanted):
                continue
            grids, t_total = [], 0.0
            for cat in classes:
                sync()
                t0 = time.perf_counter()
                g = generate_voxels(cat, n, device=DEV, weights=weights, redraw=False, clean=False, batch_size=n,
                                    seed=0, **kw)
                sync()
                t_total += time.perf_counter() - t0
                grids.append(g)
            grids = np.concatenate(grids)
            study[name] = {"settings": kw, "per_class": n, "gpu_s_per_shape": t_total / len(grids)}
            if check:
                chunks = [grids[i:i + 25] for i in range(0, len(grids), 25)]
                res = [r for part in pool.map(_plausible_many, chunks) for r in part]
                ok = np.array([r[0] for r in res]).reshape(len(classes), n)
                fill = np.array([r[1]["occupancy"] for r in res]).reshape(len(classes), n)
                study[name].update(plausible={c: int(ok[k].sum()) for k, c in enumerate(classes)},
                                   plausible_share=float(ok.mean()),
                                   fill_median={c: float(np.median(fill[k])) for k, c in enumerate(classes)},
                                   fill_over_035=int((fill > 0.35).sum()))
            packed[name] = np.packbits(grids.reshape(len(grids), -1), axis=1)
            log("study", name, json.dumps(study[name]))
    finally:
        pool.shutdown()
    summary["study"] = study
    np.savez_compressed(out / "study_grids.npz", classes=np.array(classes), resolution=np.array(32), **packed)
    # GPU time per shape at batch 1 and 16 (the "16 shapes <= 5 s on an H100")
    times = {}
    for name, kw in (("dpm15_prior", STUDY["dpm15_prior"]), ("ddim50_eta1", STUDY["ddim50_eta1"])):
        for b in (1, 16):
            sync()
            t0 = time.perf_counter()
            generate_voxels(classes[0], b, device=DEV, weights=weights, redraw=False, batch_size=b, seed=7, **kw)
            sync()
            times[f"{name}_batch{b}_s"] = time.perf_counter() - t0
    summary["study_times"] = times
    log("study times", times)


def sample_eval(out, classes, per_class, summary):
    """The evaluation samples, drawn exactly as users get them (generate_voxels defaults, exported fp16)."""
    from nvmg_warp.generate import generate_voxels

    grids, labels, t0 = [], [], time.perf_counter()
    for k, name in enumerate(classes):
        g = generate_voxels(name, per_class, device=DEV, weights=out / "diffusion_fp16.pt", seed=0, batch_size=100)
        grids.append(np.packbits(g.reshape(len(g), -1), axis=1))
        labels.append(np.full(len(g), k))
    summary["eval_sampling_s"] = time.perf_counter() - t0
    np.savez_compressed(out / "samples_eval.npz", packed=np.concatenate(grids), labels=np.concatenate(labels),
                        classes=np.array(classes), resolution=np.array(32))
    log("eval samples", summary["eval_sampling_s"])


def evaluate(work, val, channels_last, n_ddim, n_ddpm, summary, out, names=("paper", "chair", "main")):
    """Validation losses of the models in ``names``, sampling times, samples per class."""
    amp = _amp_dtype("bf16", torch.device(DEV))
    models = {}
    for name in names:
        m, diff = build_from_checkpoint(load_checkpoint(work / name / "last.pt"))
        models[name] = m.to(DEV)
    vd = {k: torch.from_numpy(v).to(DEV) for k, v in
          {"occ": val.occupancy.astype(np.uint8), "lab": val.labels}.items()}
    vl = {}
    for name, m in models.items():
        vl[name] = {"all": validation_loss(m, diff, vd["occ"], vd["lab"], amp_dtype=amp)}
        vl[name]["chair"] = validation_loss(m, diff, vd["occ"][vd["lab"] == 0], vd["lab"][vd["lab"] == 0],
                                            amp_dtype=amp)
    summary["val_loss_ema_full_val"] = vl
    log("val", vl)
    main_m = models["main"].to(torch.float32)
    if channels_last:
        main_m = main_m.to(memory_format=torch.channels_last_3d)

    def net(x, t, y):
        with torch.autocast(DEV, dtype=torch.bfloat16, enabled=DEV == "cuda"):
            return main_m(x, t, y)

    def sync():
        if DEV == "cuda":
            torch.cuda.synchronize()

    def timed(fn):
        sync()
        t0 = time.perf_counter()
        outp = fn()
        sync()
        return outp, time.perf_counter() - t0

    times = {}
    y1 = torch.tensor([0])
    kw = {"device": DEV, "class_count": 5}
    diff.ddim_sample(net, (1, 1, 32, 32, 32), steps=5, y=y1, **kw)  # warm-up
    for prec, f in (("bf16", net), ("fp32", main_m)):
        _, times[f"ddim50_batch1_{prec}_s"] = timed(lambda: diff.ddim_sample(
            f, (1, 1, 32, 32, 32), steps=50, y=y1, generator=torch.Generator().manual_seed(0), **kw))
    _, times["ddpm1000_batch1_bf16_s"] = timed(lambda: diff.ddpm_sample(
        net, (1, 1, 32, 32, 32), y=y1, generator=torch.Generator().manual_seed(0), **kw))
    yb = torch.arange(5).repeat_interleave(n_ddim)
    ddim, times[f"ddim50_batch{len(yb)}_bf16_s"] = timed(lambda: diff.ddim_sample(
        net, (len(yb), 1, 32, 32, 32), steps=50, y=yb, generator=torch.Generator().manual_seed(1), **kw))
    ddim_g2 = diff.ddim_sample(net, (len(yb), 1, 32, 32, 32), steps=50, y=yb, guidance=2.0,
                               generator=torch.Generator().manual_seed(1), **kw)
    yd = torch.arange(5).repeat_interleave(n_ddpm)
    ddpm, times[f"ddpm1000_batch{len(yd)}_bf16_s"] = timed(lambda: diff.ddpm_sample(
        net, (len(yd), 1, 32, 32, 32), y=yd, generator=torch.Generator().manual_seed(2), **kw))
    summary["sampling_times"] = times
    log("times", times)

    def pack(x):
        occ = (x > 0).squeeze(1).cpu().numpy()
        return np.packbits(occ.reshape(len(occ), -1), axis=1)

    np.savez_compressed(out / "samples.npz", ddim50=pack(ddim), ddim50_labels=yb.numpy(),
                        ddim50_guid2=pack(ddim_g2), ddpm1000=pack(ddpm), ddpm1000_labels=yd.numpy())


if __name__ == "__main__":
    main()

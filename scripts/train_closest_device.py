"""One-call GPU job: train the neural closest-point predictor h_theta(V, x) (paper §3.2 + appendix ablation).

Run (device machine, repo root, data built by scripts/build_closest_dataset.py and carried):
    PYTHONPATH=. python scripts/train_closest_device.py --data .train/closest --out $OUT --deadline 540
CPU smoke test:
    PYTHONPATH=. python scripts/train_closest_device.py --data .train/closest --out /tmp/o --deadline 60 --tiny

Phases, all within --deadline seconds of wall time (logs flushed to OUT/train.log as well as stdout):
  a. ablation: one fresh model per query-sampling strategy (--ablation, default trajectory, uniform,
     gaussian), each for --ablation-s seconds with the same shapes and query points per shape per
     step; evaluated on val by the mean predicted-closest-point error [unit box] at val trajectory
     points, at the val template surface vertices (what the deformation queries first), and on the
     uniform / gaussian / band pools -> summary["ablation"], ablation_<name>_fp16.pt;
  b. main model: --main-strategy (trajectory) for the remaining time (continuing the ablation model of
     the same strategy), float16 export every ~60 s so a killed run still returns weights
     -> closest_fp16.pt, closest_loss.csv, closest_summary.json (ablation table, timings, device).
A strategy is a name or a mixture ``name:share+name:share`` (e.g. ``trajectory:0.75+band:0.25``).
Trajectory points are drawn fresh every step from the stored (v^s, p^s) pairs; the other strategies
draw from their precomputed pools of K points per shape.
"""

import argparse
import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from nvmg_warp.data.closest_samples import EVAL_SETS, POOLS, eval_queries, load_closest_split
from nvmg_warp.networks.closest_net import (
    DEFAULT_CONFIG,
    TINY_CONFIG,
    build_closest_net,
    closest_point_loss,
    occupancy_to_input,
    parameter_count,
    save_closest_checkpoint,
)

T0 = time.perf_counter()
DEV = "cuda" if torch.cuda.is_available() else "cpu"
LOG = []


def log(*a):
    line = " ".join(str(x) for x in (f"[{time.perf_counter() - T0:6.1f}s]",) + a)
    print(line, flush=True)
    for fh in LOG:
        fh.write(line + "\n")
        fh.flush()


def parse_strategy(spec: str) -> dict[str, float]:
    """``"trajectory"`` or ``"trajectory:0.75+band:0.25"`` -> {name: share}, shares summing to 1."""
    out = {}
    for part in spec.split("+"):
        name, _, share = part.partition(":")
        if name != "trajectory" and name not in POOLS:
            raise SystemExit(f"unknown strategy {name!r} (trajectory, {', '.join(POOLS)})")
        out[name] = float(share) if share else 1.0
    total = sum(out.values())
    return {k: v / total for k, v in out.items()}


class DeviceSplit:
    """A split on the training device, coordinates normalized to the grid box [-1, 1]^3 (float32)."""

    def __init__(self, split, device):
        r = split.resolution
        s = 2.0 / r

        def t(a):
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        self.n = len(split)
        self.resolution = r
        self.occ = t(split.occupancy)
        self.off = t(split.pair_offsets)
        self.count = self.off[1:] - self.off[:-1]
        self.vs = t(split.pair_vertex * s - 1)
        self.ps = t(split.pair_closest * s - 1)
        self.pools = {k: (t(q * s - 1), t(c * s - 1)) for k, (q, c) in split.pools.items()}
        self.unit = split.pitch * r / 2  # unit-box length of one normalized unit, per shape (n,)
        self.device = device

    def sample(self, idx, n, strategy, gen):
        """Queries and exact closest points for shapes ``idx`` (B,), ``n`` per shape: (B, n, 3) each."""
        b = len(idx)
        qs, cs = [], []
        names = list(strategy)
        left = n
        for j, name in enumerate(names):
            m = left if j == len(names) - 1 else int(round(strategy[name] * n))
            left -= m
            if m <= 0:
                continue
            if name == "trajectory":
                cnt = self.count[idx][:, None]
                r = torch.rand(b, m, device=self.device, generator=gen)
                k = self.off[idx][:, None] + torch.minimum((r * cnt).long(), cnt - 1)
                a = torch.rand(b, m, 1, device=self.device, generator=gen)
                qs.append((1 - a) * self.ps[k] + a * self.vs[k])
                cs.append(self.ps[k])
            else:
                pq, pc = self.pools[name]
                k = torch.randint(0, pq.shape[1], (b, m), device=self.device, generator=gen)
                qs.append(pq[idx[:, None], k])
                cs.append(pc[idx[:, None], k])
        return torch.cat(qs, 1), torch.cat(cs, 1)


def augment(x, q, c, gen):
    """Random symmetries of the square about the vertical axis y (x/z flips, x<->z swap), per shape.

    The closest-point map commutes with isometries, so grid and points transform together. Flipping
    grid axis 0 maps voxel centre u = (2i+1)/R - 1 to -u exactly (align_corners=False convention).
    """
    b = x.shape[0]
    dev = x.device
    m = torch.rand(b, 3, device=dev, generator=gen) < 0.5

    def sel(mask, a, a2):
        return torch.where(mask.view(-1, *([1] * (a.dim() - 1))), a2, a)

    x = sel(m[:, 0], x, x.transpose(2, 4))
    q = sel(m[:, 0], q, q.flip(-1))  # (x, y, z) -> (z, y, x)
    c = sel(m[:, 0], c, c.flip(-1))
    sign = torch.ones(b, 1, 3, device=dev)
    sign[:, 0, 0] = torch.where(m[:, 1], -1.0, 1.0)
    sign[:, 0, 2] = torch.where(m[:, 2], -1.0, 1.0)
    x = sel(m[:, 1], x, x.flip(2))
    x = sel(m[:, 2], x, x.flip(4))
    return x, q * sign, c * sign


class EvalSet:
    """Fixed val queries (eval_queries) on the device, per shape and set."""

    def __init__(self, split, dsplit, n_traj):
        self.d = dsplit
        s = 2.0 / split.resolution
        self.items = []
        for i in range(len(split)):
            row = {}
            for kind in EVAL_SETS:
                q, c = eval_queries(split, i, kind, n=n_traj)
                row[kind] = (torch.from_numpy(q * s - 1).to(dsplit.device)[None],
                             torch.from_numpy(c * s - 1).to(dsplit.device)[None])
            self.items.append(row)

    @torch.no_grad()
    def __call__(self, model):
        """Mean (over shapes) of the mean error [unit box] per evaluation set."""
        was = model.training
        model.eval()
        err = {k: [] for k in EVAL_SETS}
        for i, row in enumerate(self.items):
            feats = model.encode(occupancy_to_input(self.d.occ[i:i + 1]))
            for kind, (q, c) in row.items():
                pred = q + model.decode(feats, q)
                err[kind].append(float((pred - c).norm(dim=-1).mean()) * float(self.d.unit[i]))
        model.train(was)
        return {k: float(np.mean(v)) for k, v in err.items()}


def train(model, data, strategy, budget_s, a, phase, writer, *, evaluate=None, on_export=None, eval_every_s=60.0):
    """Train ``model`` for ``budget_s`` seconds (cosine LR on elapsed time); returns stats."""
    gen = torch.Generator(device=DEV)
    gen.manual_seed(a.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, weight_decay=0.0)
    amp = DEV == "cuda"
    model.train()
    t_start = time.perf_counter()
    step, recent = 0, []
    last_eval = last_export = t_start
    while True:
        el = time.perf_counter() - t_start
        if el >= budget_s:
            break
        frac = el / budget_s
        lr = a.lr * min(1.0, (step + 1) / a.warmup) * 0.5 * (1 + math.cos(math.pi * frac))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(0, data.n, (a.batch,), device=DEV, generator=gen)
        x = occupancy_to_input(data.occ[idx])
        q, c = data.sample(idx, a.points, strategy, gen)
        if a.augment:
            x, q, c = augment(x, q, c, gen)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            loss = closest_point_loss(model, x, q, c)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        step += 1
        recent.append(loss.detach())
        if step % a.log_every == 0:
            lv = float(torch.stack(recent).mean()) * float(np.mean(data.unit))
            recent = []
            now = time.perf_counter()
            row = {"phase": phase, "step": step, "seconds": round(now - t_start, 2), "loss_unit_box": lv, "lr": lr}
            if evaluate is not None and now - last_eval >= eval_every_s:
                v = evaluate(model)
                row.update({f"val_{k}": v[k] for k in ("trajectory", "vertex", "band")})
                last_eval = time.perf_counter()
            writer(row)
            log(phase, json.dumps({k: (round(v, 5) if isinstance(v, float) else v) for k, v in row.items()}))
            if on_export is not None and time.perf_counter() - last_export >= a.export_every:
                on_export(model, step)
                last_export = time.perf_counter()
    if DEV == "cuda":
        torch.cuda.synchronize()
    secs = time.perf_counter() - t_start
    return {"steps": step, "seconds": secs, "steps_per_s": step / max(secs, 1e-9),
            "query_points_per_step": a.batch * a.points, "strategy": strategy}


@torch.no_grad()
def inference_timings(model, val, device):
    """Encode one grid + query its template surface vertices, fp32, batch 1 (what mesh_voxels does)."""
    m = build_closest_net(model.config).to(device).eval()
    m.load_state_dict(model.state_dict())
    x = occupancy_to_input(val.occ[:1].to(device))
    q = torch.rand(1, 3000, 3, device=device) * 2 - 1
    sync = torch.cuda.synchronize if str(device).startswith("cuda") else (lambda: None)
    for _ in range(3):
        m.decode(m.encode(x), q)
    sync()
    t = time.perf_counter()
    feats = m.encode(x)
    sync()
    t_enc = time.perf_counter() - t
    t = time.perf_counter()
    for _ in range(10):
        m.decode(feats, q)
    sync()
    return {"encode_s": t_enc, "decode_3000_points_s": (time.perf_counter() - t) / 10}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=".train/closest")
    ap.add_argument("--out", default=os.environ.get("OUT", "out"))
    ap.add_argument("--deadline", type=float, default=540.0)
    ap.add_argument("--ablation", default="trajectory,uniform,gaussian", help="comma list of strategies ('' = skip)")
    ap.add_argument("--ablation-s", type=float, default=50.0, help="seconds per ablation model")
    ap.add_argument("--main-strategy", default="trajectory")
    ap.add_argument("--reserve-s", type=float, default=25.0, help="kept for the final evaluation and export")
    ap.add_argument("--batch", type=int, default=32, help="shapes per step")
    ap.add_argument("--points", type=int, default=2048, help="query points per shape per step")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--no-augment", dest="augment", action="store_false")
    ap.add_argument("--export-every", type=float, default=60.0)
    ap.add_argument("--log-every", type=int, default=100)
    ap.add_argument("--eval-traj-points", type=int, default=2048)
    ap.add_argument("--val-limit", type=int, default=0, help="val shapes per class to evaluate (0 = all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help="CPU smoke run: tiny model, small batches")
    a = ap.parse_args()
    model_cfg = dict(TINY_CONFIG if a.tiny else DEFAULT_CONFIG)
    if a.tiny:
        a.batch, a.points, a.log_every = min(a.batch, 4), min(a.points, 256), min(a.log_every, 10)
        a.eval_traj_points = min(a.eval_traj_points, 256)
        a.val_limit = a.val_limit or 2
        a.warmup = min(a.warmup, 5)
        a.ablation_s = min(a.ablation_s, a.deadline / 6)
        a.reserve_s = min(a.reserve_s, 5.0)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    LOG.append(open(out / "train.log", "a"))
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True
    gpu = torch.cuda.get_device_name() if DEV == "cuda" else "cpu"
    train_split = load_closest_split(Path(a.data) / "train.npz")
    val_split = load_closest_split(Path(a.data) / "val.npz")
    if a.val_limit:
        labels = val_split.labels
        val_split = val_split.subset(np.concatenate([np.flatnonzero(labels == k)[:a.val_limit]
                                                     for k in range(len(val_split.classes))]))
    data = DeviceSplit(train_split, DEV)
    val = DeviceSplit(val_split, DEV)
    evaluate = EvalSet(val_split, val, a.eval_traj_points)
    summary = {"device": gpu, "torch": torch.__version__, "args": vars(a), "model_config": model_cfg,
               "parameters": parameter_count(build_closest_net(model_cfg)),
               "train_shapes": data.n, "val_shapes": val.n, "classes": train_split.classes,
               "unit": "mean Euclidean error of the predicted closest point, unit box (shape bbox longest side = 1)"}
    base_path = Path(a.data) / "baseline.json"
    if base_path.exists() and not a.val_limit:
        summary["baseline_val"] = json.loads(base_path.read_text())
    log("device", gpu, "torch", torch.__version__, "train", data.n, "val", val.n, "params", summary["parameters"])

    def write_summary():
        summary["wall_s"] = time.perf_counter() - T0
        (out / "closest_summary.json").write_text(json.dumps(summary, indent=1))

    fields = ["phase", "step", "seconds", "loss_unit_box", "lr", "val_trajectory", "val_vertex", "val_band"]
    fcsv = open(out / "closest_loss.csv", "w", newline="")
    w = csv.DictWriter(fcsv, fieldnames=fields)
    w.writeheader()

    def writer(row):
        w.writerow(row)
        fcsv.flush()

    # a. ablation
    arms = [s for s in a.ablation.split(",") if s]
    summary["ablation"] = {}
    models = {}
    for spec in arms:
        torch.manual_seed(a.seed)
        m = build_closest_net(model_cfg).to(DEV)
        try:
            st = train(m, data, parse_strategy(spec), a.ablation_s, a, f"ablation:{spec}", writer)
        except Exception:  # noqa: BLE001 - an arm that fails must not cost the main model
            import traceback

            log("ablation", spec, "FAILED", traceback.format_exc())
            summary["ablation"][spec] = {"error": traceback.format_exc(limit=3)}
            continue
        t = time.perf_counter()
        st["val"] = evaluate(m)
        st["eval_s"] = time.perf_counter() - t
        writer({"phase": f"ablation:{spec}", "step": st["steps"], "seconds": round(st["seconds"], 2),
                **{f"val_{k}": st["val"][k] for k in ("trajectory", "vertex", "band")}})
        summary["ablation"][spec] = st
        models[spec] = m
        save_closest_checkpoint(out / f"ablation_{spec.replace(':', '-').replace('+', '_')}_fp16.pt", m,
                                step=st["steps"], extra={"strategy": spec, "val": st["val"]}, half=True)
        log("ablation", spec, json.dumps(st))
        write_summary()

    # b. main model
    main_spec = a.main_strategy
    m = models.get(main_spec)
    summary["main_continues_ablation_model"] = m is not None
    if m is None:
        torch.manual_seed(a.seed)
        m = build_closest_net(model_cfg).to(DEV)
    prior_steps = summary["ablation"].get(main_spec, {}).get("steps", 0)
    extra = {"strategy": main_spec, "command": "scripts/train_closest_device.py " + json.dumps(vars(a)),
             "device": gpu}

    def export(model, step):
        save_closest_checkpoint(out / "closest_fp16.pt", model, step=prior_steps + step, extra=extra, half=True)
        log("exported", out / "closest_fp16.pt", "step", prior_steps + step)

    budget = a.deadline - (time.perf_counter() - T0) - a.reserve_s
    if budget > 1:
        st = train(m, data, parse_strategy(main_spec), budget, a, f"main:{main_spec}", writer, evaluate=evaluate,
                   on_export=export)
    else:
        st = {"steps": 0, "seconds": 0.0}
    t = time.perf_counter()
    st["val"] = evaluate(m)
    st["eval_s"] = time.perf_counter() - t
    st["total_steps"] = prior_steps + st["steps"]
    writer({"phase": f"main:{main_spec}", "step": st["steps"], "seconds": round(st["seconds"], 2),
            **{f"val_{k}": st["val"][k] for k in ("trajectory", "vertex", "band")}})
    extra["val"] = st["val"]
    export(m, st["steps"])
    summary["main"] = st
    summary["fp16_bytes"] = (out / "closest_fp16.pt").stat().st_size
    try:
        summary["inference"] = {DEV: inference_timings(m, val, DEV)}
        if DEV == "cuda":
            torch.set_num_threads(min(4, os.cpu_count() or 1))
            summary["inference"]["cpu_4_threads"] = inference_timings(m, val, "cpu")
    except Exception as exc:  # timings are a bonus; keep the weights and the table
        summary["inference_error"] = repr(exc)
    write_summary()
    log("done", json.dumps({"ablation": {k: v.get("val") for k, v in summary["ablation"].items()},
                            "main": st["val"], "wall_s": summary["wall_s"]}))


if __name__ == "__main__":
    main()

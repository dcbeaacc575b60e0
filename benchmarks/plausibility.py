"""Plausibility of the shipped generator without redraws (issue 14, goal 1): n grids per class, one table.

Every grid is drawn exactly as ``generate`` draws it (``generate_voxels`` with its defaults: the
sampler, its steps, the prior start), but with ``redraw=False`` and ``clean=False``, so a grid that
:func:`nvmg_warp.generate.is_plausible` rejects counts as a failure instead of being silently redrawn
or trimmed to its largest part. Sample ``i`` depends only on ``(seed, i)``, so the batch size does not
change the grids. Each failure is listed with the three measures the check uses (fill, largest-part
share, speckle), so a reader sees *how* it failed (a noise cube, a solid block, several parts).

    python benchmarks/plausibility.py [--n 100] [--classes chair,table] [--device cpu|cuda]
        [--sampler dpm --steps 15] [--no-prior] [--weights W] [--batch-size 20] [--out results/plausibility]

``--out X`` writes ``X.md`` (the table) and ``X.json`` (per-grid measures and settings).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from nvmg_warp.generate import (
        DEFAULT_SAMPLER,
        DEFAULT_STEPS,
        available_categories,
        generate_voxels,
        grid_plausibility,
        is_plausible,
    )

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100, help="grids per class (default 100)")
    ap.add_argument("--classes", default=None, help="comma list (default: every class of the model)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sampler", default=DEFAULT_SAMPLER)
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    ap.add_argument("--no-prior", action="store_true", help="start from plain noise (for comparison)")
    ap.add_argument("--guidance", type=float, default=1.0,
                    help="classifier-free guidance scale (1: plain class-conditional, generate's default)")
    ap.add_argument("--guidance-calls", type=int, default=None,
                    help="dpm: guidance on the first K calls only (default: all)")
    ap.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    ap.add_argument("--grids", default=None,
                    help="check grids sampled elsewhere instead of sampling: an .npz of packed grids named "
                         "SETTING/CLASS (scripts/sampler_gpu_device.py); prints one table per setting")
    ap.add_argument("--batch-size", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error(f"--n must be >= 1, got {a.n}")
    if a.grids:
        return check_grid_file(a.grids)
    import torch

    if a.threads:
        torch.set_num_threads(a.threads)
    classes = a.classes.split(",") if a.classes else available_categories(a.weights)
    rows, grids_out = {}, {}
    for cat in classes:
        c0, w0 = time.process_time(), time.perf_counter()
        grids = generate_voxels(cat, a.n, sampler=a.sampler, steps=a.steps, seed=a.seed, device=a.device,
                                weights=a.weights, redraw=False, clean=False, prior=not a.no_prior,
                                batch_size=a.batch_size, guidance=a.guidance,
                                guidance_calls=a.guidance_calls)
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        measures = [grid_plausibility(g) for g in grids]
        ok = [bool(is_plausible(g)) for g in grids]
        fails = [dict(index=i, **{k: round(v, 4) for k, v in m.items()}) for i, (m, good) in
                 enumerate(zip(measures, ok)) if not good]
        rows[cat] = {"n": a.n, "plausible": int(sum(ok)), "cpu_s_per_shape": cpu / a.n,
                     "wall_s_per_shape": wall / a.n, "failures": fails}
        grids_out[cat] = np.packbits(grids.reshape(a.n, -1), axis=1)
        print(f"{cat}: {sum(ok)}/{a.n} plausible, {cpu / a.n:.2f} CPU-s and {wall / a.n:.2f} s a shape", flush=True)
    total = sum(r["plausible"] for r in rows.values())
    count = sum(r["n"] for r in rows.values())
    lines = ["| class | plausible (no redraw) | share | failures (fill, largest part, speckle) |", "|---|---|---|---|"]
    for cat, r in rows.items():
        f = "; ".join(f"{x['occupancy']:.3f}, {x['largest_share']:.2f}, {x['speckle']:.2f}" for x in r["failures"])
        lines.append(f"| {cat} | {r['plausible']}/{r['n']} | {100 * r['plausible'] / r['n']:.1f} % | {f or '-'} |")
    lines.append(f"| **all** | **{total}/{count}** | **{100 * total / count:.1f} %** | |")
    table = "\n".join(lines)
    print(table)
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        settings = {"sampler": a.sampler, "steps": a.steps, "prior": not a.no_prior, "seed": a.seed,
                    "guidance": a.guidance, "guidance_calls": a.guidance_calls,
                    "device": a.device, "weights": a.weights or "shipped", "threads": torch.get_num_threads(),
                    "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                    "load_average": os.getloadavg()}
        out.with_suffix(".md").write_text(table + "\n")
        out.with_suffix(".json").write_text(json.dumps({"settings": settings, "classes": rows}, indent=1))
        np.savez_compressed(out.with_suffix(".npz"), **grids_out)
    return 0


def check_grid_file(path) -> int:
    """Plausibility of grids made elsewhere: one row per setting, the plausible count per class."""
    from nvmg_warp.generate import is_plausible

    def count(packed):
        grids = np.unpackbits(packed, axis=1)[:, :32 ** 3].reshape(-1, 32, 32, 32).astype(bool)
        return sum(bool(is_plausible(g)) for g in grids), len(grids)

    with np.load(path) as z:
        keys = sorted(z.files)
        rows: dict = {}
        # scripts/train_diffusion_device.py's study_grids.npz: one array per setting, the classes in the
        # order of its "classes" array, the same count each
        classes = [str(c) for c in z["classes"]] if "classes" in z.files else None
        for k in keys:
            if "/" in k:
                setting, cat = k.split("/")
                rows.setdefault(setting, {})[cat] = count(z[k])
            elif classes is not None and k not in ("classes", "resolution"):
                parts = np.split(z[k], len(classes))
                rows[k] = {c: count(part) for c, part in zip(classes, parts)}
    cats = list(next(iter(rows.values())))
    print("| setting | " + " | ".join(cats) + " | all |")
    print("|---|" + "---|" * (len(cats) + 1))
    for setting, r in rows.items():
        tot, n = sum(v[0] for v in r.values()), sum(v[1] for v in r.values())
        print(f"| {setting} | " + " | ".join(f"{r[c][0]}/{r[c][1]}" for c in cats)
              + f" | {tot}/{n} ({100 * tot / n:.1f} %) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

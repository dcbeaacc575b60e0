"""One short GPU call for issue 14: plausibility without redraws at n per class with and without
classifier-free guidance, and the time of 16 shapes per sampler, with the shipped diffusion weights.

Needs torch only (no Warp, no scipy: the grids come back and ``benchmarks/plausibility.py --grids`` checks
them at home).

    PYTHONPATH=. python scripts/sampler_gpu_device.py --out $OUT --n 100
    python benchmarks/plausibility.py --grids OUT/sampler_grids.npz      # at home: the plausibility table

Writes ``sampler_grids.npz`` (per setting and class: the grids packed with ``np.packbits``, shape
(n, 32768/8) uint8) and ``sampler_gpu.json`` (device, per-setting seconds per shape at batch n, and the
wall time of 16 shapes in one batch per sampler, after a warm-up, synchronised).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from nvmg_warp.generate import available_categories, generate_voxels

#: setting -> generate_voxels keywords (no redraw, no clean-up: what the model gives)
SETTINGS = {
    "dpm15": {"sampler": "dpm", "steps": 15},
    "dpm15_g1.5": {"sampler": "dpm", "steps": 15, "guidance": 1.5},
    "dpm15_g2": {"sampler": "dpm", "steps": 15, "guidance": 2.0},
    "dpm15_g3": {"sampler": "dpm", "steps": 15, "guidance": 3.0},
    "dpm15_g2_k5": {"sampler": "dpm", "steps": 15, "guidance": 2.0, "guidance_calls": 5},  # the first 5 calls only
    "dpm15_g3_k5": {"sampler": "dpm", "steps": 15, "guidance": 3.0, "guidance_calls": 5},
    "dpm25_g2": {"sampler": "dpm", "steps": 25, "guidance": 2.0},
    "dpm10": {"sampler": "dpm", "steps": 10},
    "dpm10_g2": {"sampler": "dpm", "steps": 10, "guidance": 2.0},
    "ddim50": {"sampler": "ddim", "steps": 50, "eta": 1.0},
    "ddpm1000": {"sampler": "ddpm"},
}
#: the 16-shape timing rows
TIMED = {
    "dpm15": {"sampler": "dpm", "steps": 15},
    "dpm15_g2": {"sampler": "dpm", "steps": 15, "guidance": 2.0},
    "ddim50": {"sampler": "ddim", "steps": 50, "eta": 1.0},
    "ddpm1000": {"sampler": "ddpm"},
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--settings", default=",".join(SETTINGS), help="comma list of SETTINGS to sample")
    ap.add_argument("--timed", default=",".join(TIMED), help="comma list of TIMED rows (16 shapes each)")
    ap.add_argument("--timed-n", type=int, default=16, help="shapes of a timed row (16: the issue's figure)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    dev = a.device
    sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)
    classes = available_categories()
    info = {"device": torch.cuda.get_device_name() if dev.startswith("cuda") else "cpu", "torch": torch.__version__,
            "n": a.n, "timed_n": a.timed_n, "settings": SETTINGS, "seconds_per_shape": {}, "batch16_seconds": {}}
    generate_voxels(classes[0], 2, steps=3, device=dev, redraw=False, clean=False)  # warm-up
    packed = {}
    for name in [t for t in a.settings.split(",") if t]:
        kw = SETTINGS[name]
        t_all = 0.0
        for c in classes:
            sync()
            t0 = time.perf_counter()
            g = generate_voxels(c, a.n, seed=0, device=dev, redraw=False, clean=False, batch_size=a.n, **kw)
            sync()
            t_all += time.perf_counter() - t0
            packed[f"{name}/{c}"] = np.packbits(g.reshape(len(g), -1), axis=1)
        info["seconds_per_shape"][name] = t_all / (a.n * len(classes))
        print(name, f"{info['seconds_per_shape'][name]:.4f} s a shape at batch {a.n}", flush=True)
        np.savez_compressed(out / "sampler_grids.npz", **packed)
        (out / "sampler_gpu.json").write_text(json.dumps(info, indent=1))
    for name in [t for t in a.timed.split(",") if t]:
        kw = TIMED.get(name) or SETTINGS[name]
        for _ in range(2):  # the second run is kept (the first may tune kernels for the batch shape)
            sync()
            t0 = time.perf_counter()
            generate_voxels("chair", a.timed_n, seed=7, device=dev, redraw=False, batch_size=a.timed_n, **kw)
            sync()
            dt = time.perf_counter() - t0
        info["batch16_seconds"][name] = dt
        print(name, f"{a.timed_n} shapes in {dt:.3f} s", flush=True)
        (out / "sampler_gpu.json").write_text(json.dumps(info, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Sample every class with the shipped weights, time it, save docs/img/generated_<class>.png + samples.npz.

Run:  python scripts/diffusion_showcase.py --n 8 --steps 50 --out .train/showcase.npz
"""

import argparse
import json
import time

import numpy as np

from nvmg_warp.generate import available_categories, generate_voxels, save_preview


def main():
    """Sample, time, render."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--sampler", default="ddim")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=".train/showcase.npz")
    ap.add_argument("--img", default="docs/img")
    a = ap.parse_args()
    grids, labels, times = [], [], {}
    for k, c in enumerate(available_categories()):
        t0 = time.perf_counter()
        g = generate_voxels(c, a.n, steps=a.steps, sampler=a.sampler, seed=a.seed)
        times[c] = (time.perf_counter() - t0) / a.n
        save_preview(g, f"{a.img}/generated_{c}.png", columns=a.n)
        grids.append(g)
        labels.append(np.full(a.n, k))
    occ = np.concatenate(grids)
    np.savez_compressed(a.out, samples=np.packbits(occ.reshape(len(occ), -1), axis=1),
                        samples_labels=np.concatenate(labels))
    print(json.dumps({"sampler": a.sampler, "steps": a.steps, "s_per_shape": times,
                      "fill": [float(g.mean()) for g in grids]}))


if __name__ == "__main__":
    main()

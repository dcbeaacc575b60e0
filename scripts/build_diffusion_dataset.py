"""Build the packed procedural voxel datasets used to train the shipped diffusion model (CPU).

Run:  python scripts/build_diffusion_dataset.py --per-class 1200 --val-per-class 100 --out .train
Writes OUT/train.npz (seeds 0..per_class-1) and OUT/val.npz (seeds 1_000_000..), one class each
from nvmg_warp.data.CATEGORIES order chair, table, lamp, bench, airplane.
"""

import argparse
import time

import numpy as np

from nvmg_warp.data.voxels import generate_voxel_dataset
from nvmg_warp.networks.dataset import VoxelDataset, save_dataset

CLASSES = ("chair", "table", "lamp", "bench", "airplane")
VAL_SEED = 1_000_000


def build(per_class: int, seed: int, workers: int) -> VoxelDataset:
    grids, labels = [], []
    for k, c in enumerate(CLASSES):
        t0 = time.time()
        g = generate_voxel_dataset(c, per_class, seed=seed, workers=workers)
        print(f"{c}: {len(g)} grids in {time.time() - t0:.1f} s, mean fill {g.mean():.3f}", flush=True)
        grids.append(g)
        labels.append(np.full(len(g), k, np.int64))
    return VoxelDataset(np.concatenate(grids), np.concatenate(labels), CLASSES)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-class", type=int, default=1200)
    ap.add_argument("--val-per-class", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=".train")
    a = ap.parse_args()
    t0 = time.time()
    save_dataset(f"{a.out}/val.npz", build(a.val_per_class, VAL_SEED, a.workers))
    save_dataset(f"{a.out}/train.npz", build(a.per_class, 0, a.workers))
    print(f"total {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()

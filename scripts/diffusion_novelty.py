"""Nearest-training-neighbour check for generated voxels ("do the models generate new shapes?").

Run:  python scripts/diffusion_novelty.py --train .train/train.npz --val .train/val.npz --samples S.npz
For every generated grid: the highest IoU with any training grid of its class, and the Chamfer
distance (voxel centres, unit cube, symmetric mean of squared... here mean of distances) to that
neighbour. References: held-out (val) shapes against the training set, and training shapes against
the rest of the training set. Samples that copy the data would sit at IoU ~ 1.
"""

import argparse
import json

import numpy as np
from scipy.spatial import cKDTree

from nvmg_warp.networks.dataset import load_dataset


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None] - inter
    return inter / np.maximum(union, 1)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    pa, pb = (np.argwhere(a) + 0.5) / a.shape[0], (np.argwhere(b) + 0.5) / b.shape[0]
    if len(pa) == 0 or len(pb) == 0:
        return float("nan")
    return float(cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def nn_stats(query, train, exclude_self=False):
    m = iou_matrix(query, train)
    if exclude_self:
        np.fill_diagonal(m, -1)
    j = m.argmax(1)
    return m.max(1), np.array([chamfer(q, train[k]) for q, k in zip(query, j)])


def unpack(p, r=32):
    return np.unpackbits(p, axis=1, count=r**3).reshape(-1, r, r, r).astype(bool)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", default=".train/train.npz")
    ap.add_argument("--val", default=".train/val.npz")
    ap.add_argument("--samples", required=True)
    ap.add_argument("--key", default="samples")
    ap.add_argument("--pool", type=int, default=1, help="compare at 32/pool (any-pooling), e.g. 2 for a 16³ model")
    a = ap.parse_args()
    tr, va = load_dataset(a.train), load_dataset(a.val)
    z = np.load(a.samples)
    s_occ, s_lab = unpack(z[a.key]), z[a.key + "_labels"]

    def pool(o):
        f, r = a.pool, o.shape[1] // a.pool
        return o.reshape(len(o), r, f, r, f, r, f).any(axis=(2, 4, 6)) if f > 1 else o

    s_occ = pool(s_occ)
    tr = type(tr)(pool(tr.occupancy), tr.labels, tr.classes)
    va = type(va)(pool(va.occupancy), va.labels, va.classes)
    out = {}
    for k, c in enumerate(tr.classes):
        t = tr.occupancy[tr.labels == k]
        row = {}
        for name, q, ex in (("samples", s_occ[s_lab == k], False), ("val", va.occupancy[va.labels == k][:50], False),
                            ("train", t[:50], True)):
            if len(q) == 0:
                continue
            iou, cd = nn_stats(q, t, ex)
            row[name] = {"n": int(len(q)), "nn_iou_mean": float(iou.mean()), "nn_iou_max": float(iou.max()),
                         "nn_chamfer_mean": float(np.nanmean(cd)), "fill": float(q.mean())}
        out[c] = row
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

"""Batched against shape-by-shape neural meshing on the CPU (why ``generate`` meshes one shape at a time there).

    python benchmarks/gen_batch_cpu.py [--n 8] [--repeat 2] [--grids .train24/val.npz]

B grids (held-out training grids from ``--grids`` if the file exists, else procedural shapes of
:mod:`nvmg_warp.data.procedural`, voxelized at 32^3), the default DeformConfig, the shipped closest-point weights:

- ``per shape``: :func:`nvmg_warp.optim.deform` of each grid with a ``NeuralClosestPoint`` (the CLI's CPU path;
  two threads a step above 10,000 tets);
- ``per shape, one thread``: the same with ``threads=1`` (what the batch equals byte for byte);
- ``batched``: one :func:`nvmg_warp.batch.deform_batch` with a ``NeuralClosestBatch``.

Prints seconds of each and the largest point difference of the batch to the one-thread loop (0 expected).
Session 13, 2 cores, 8 grids: per shape 7.9-8.6 s (one thread 8.1-9.5 s), batched 10.2-12.1 s.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _grids(n: int, path: str):
    from nvmg_warp.voxelize import VoxelGrid

    if Path(path).is_file():
        d = np.load(path)
        return [VoxelGrid.unit(np.unpackbits(d["packed"][i * 37]).reshape(32, 32, 32).astype(bool)) for i in range(n)]
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.data.voxels import parity_voxelize
    from nvmg_warp.voxelize import normalize_unit_cube

    out = []
    classes = ("chair", "table", "lamp", "bench", "airplane")
    for i in range(n):
        s = generate_shape(classes[i % 5], 1_000_000 + i)
        v01, _, _ = normalize_unit_cube(np.asarray(s.vertices, dtype=np.float64))
        occ, _, _ = parity_voxelize(v01, np.asarray(s.faces), 32, padding=1, band=0.5)
        out.append(VoxelGrid.unit(occ))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--grids", default=".train24/val.npz")
    args = ap.parse_args(argv)
    from nvmg_warp.batch import deform_batch
    from nvmg_warp.config import DeformConfig
    from nvmg_warp.networks.closest_net import load_closest_net
    from nvmg_warp.neural_closest import NeuralClosestBatch, NeuralClosestPoint, default_closest_weights
    from nvmg_warp.optim import deform
    from nvmg_warp.tetra import voxels_to_tets

    model = load_closest_net(default_closest_weights())
    grids = _grids(args.n, args.grids)
    tpls = [voxels_to_tets(g) for g in grids]
    cfg = DeformConfig()
    print(f"{len(grids)} grids, {sum(len(t.mesh.tets) for t in tpls)} tets")
    print("| run | per shape [s] | per shape, one thread [s] | batched [s] | batch vs one thread, max |dx| [cells] |")
    print("|---|---|---|---|---|")
    for r in range(args.repeat):
        times, pts = {}, {}
        for label, threads in (("per", None), ("one", 1)):
            t = time.perf_counter()
            pts[label] = [deform(tp, NeuralClosestPoint(model, g.occupancy, g.origin, g.pitch, device="cpu"),
                                 config=cfg, seed=i, threads=threads).points
                          for i, (tp, g) in enumerate(zip(tpls, grids))]
            times[label] = time.perf_counter() - t
        t = time.perf_counter()
        res = deform_batch(tpls, NeuralClosestBatch(model, grids, device="cpu"), config=cfg,
                           seeds=list(range(len(grids))))
        times["batch"] = time.perf_counter() - t
        diff = max(float(np.abs(a - b.points).max()) / g.pitch for a, b, g in zip(pts["one"], res, grids))
        print(f"| {r} | {times['per']:.2f} | {times['one']:.2f} | {times['batch']:.2f} | {diff:.2g} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

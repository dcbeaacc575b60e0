"""Mesh many voxel grids with the NVMG mesher on a machine with many cores (the GPU machine) and keep the
point clouds in a cache folder that ``benchmarks/generation.py --cache DIR`` reads back at home.

The generation table (issue 14) at n = 100 per class meshes 1,000 grids with the neural closest points
(the generated samples and the held-out "ceiling" grids), about 3 CPU-s each: 50 minutes on a 2-core
machine, a few minutes on 16 cores. The cache key of a cloud (``nvmg_warp.metrics.shapes.grid_clouds``)
depends on the grid, the mesher's settings and weights and the seeds, not on the device, so clouds made
there are the ones the benchmark would make here.

Needs only what the mesher needs (warp-lang, numpy, scipy, trimesh, torch for ``--closest neural``), no
procedural-shape libraries: the held-out grids come in a file made at home with ``--write-held``.

    # at home: the held-out "ceiling" grids (shapes n .. 2n-1 of each class, as generation.py uses)
    python scripts/gen_clouds_device.py --write-held .gen/held.npz --n 100
    # there (repo root), the samples (one (K,32,32,32) array per class) and the held-out grids carried:
    PYTHONPATH=. python scripts/gen_clouds_device.py --grids .gen/samples.npz --grids .gen/held.npz --n 100 \
        --closest neural --device cpu --workers 16 --cache $OUT/gencache
    # at home again: the table, the clouds read from the cache
    python benchmarks/generation.py --samples-npz .gen/samples.npz --closest neural --cache DIR --n 100 ...
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLASSES = ("chair", "table", "lamp", "bench", "airplane")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write-held", default=None, help="write the held-out ceiling grids (.npz) and exit")
    ap.add_argument("--grids", action="append", default=[], help=".npz with one (K,r,r,r) array per class")
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--classes", default=",".join(CLASSES))
    ap.add_argument("--closest", choices=("smooth", "neural"), default="neural")
    ap.add_argument("--device", default="cpu", help="Warp device of the mesher")
    ap.add_argument("--workers", type=int, default=16)
    ap.add_argument("--points", type=int, default=2048)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cache", required=False, default=None)
    a = ap.parse_args()
    from nvmg_warp.metrics import shapes

    classes = a.classes.split(",")
    if a.write_held:
        held = {c: shapes.reference_grids(c, a.n, start=a.n) for c in classes}
        Path(a.write_held).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(a.write_held, **held)
        print("wrote", a.write_held, {c: g.shape for c, g in held.items()})
        return 0
    if not a.cache or not a.grids:
        ap.error("--grids and --cache are needed (or --write-held)")
    for path in a.grids:
        for c in classes:
            g = shapes.load_sample_grids(path, c)[: a.n]
            t = time.perf_counter()
            clouds, failed = shapes.grid_clouds(g, "nvmg", points=a.points, seed=a.seed, device=a.device,
                                                closest=a.closest, workers=a.workers, cache_dir=a.cache)
            print(f"{Path(path).name} {c}: {len(clouds)} clouds, {len(failed)} failed, "
                  f"{time.perf_counter() - t:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Build the training data of the neural closest-point predictor (CPU; nvmg_warp.data.closest_samples).

Run:  python scripts/build_closest_dataset.py --per-class 200 --val-per-class 20 --out .train/closest
Writes OUT/train.npz (seeds 0..), OUT/val.npz (seeds 1_000_000.., as the diffusion set),
OUT/manifest.json, and OUT/baseline.json: on val, the error of today's stand-in predictor (exact
closest points on ``pipeline.smooth_voxel_surface``, what ``mesh_voxels`` uses by default) against
the true closest points, the yardstick of the trained network (scripts/train_closest_device.py).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from nvmg_warp.data.closest_samples import (
    EVAL_SETS,
    ClosestDataConfig,
    build_closest_dataset,
    eval_queries,
    load_closest_split,
)


def smooth_baseline(val_path: Path) -> dict:
    """Mean error [unit box] on every val evaluation set of the smooth-surface stand-in, and of the
    identity (``h(x) = x``: the mean distance to the surface)."""
    from nvmg_warp.closest import SurfaceClosestPoint
    from nvmg_warp.pipeline import smooth_voxel_surface
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import VoxelGrid

    split = load_closest_split(val_path)
    errs: dict[str, list[float]] = {k: [] for k in EVAL_SETS}
    ident: dict[str, list[float]] = {k: [] for k in EVAL_SETS}
    for i in range(len(split)):
        grid = VoxelGrid(split.occupancy[i], split.origin[i], split.pitch[i])
        cp = SurfaceClosestPoint(*smooth_voxel_surface(voxels_to_tets(grid).grid), device="cpu")
        for kind in EVAL_SETS:
            q, c = eval_queries(split, i, kind)
            pred = (cp(split.origin[i] + q * split.pitch[i]) - split.origin[i]) / split.pitch[i]
            errs[kind].append(float(np.linalg.norm(pred - c, axis=1).mean() * split.pitch[i]))
            ident[kind].append(float(np.linalg.norm(q - c, axis=1).mean() * split.pitch[i]))
    return {"smooth": {k: float(np.mean(v)) for k, v in errs.items()},
            "identity": {k: float(np.mean(v)) for k, v in ident.items()}}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-class", type=int, default=200)
    ap.add_argument("--val-per-class", type=int, default=20)
    ap.add_argument("--classes", default="all")
    ap.add_argument("--points", type=int, default=1024, help="size K of each precomputed pool per shape")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--max-mb", type=float, default=45.0, help="cap on train + val together [MB]")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=".train/closest")
    ap.add_argument("--no-baseline", action="store_true")
    a = ap.parse_args()
    t0 = time.time()

    def progress(rec):
        if rec["done"] % 100 == 0 or not rec["ok"] or rec["done"] == rec["total"]:
            msg = "" if rec["ok"] else f" FAILED {rec['key']}: {rec['error']}"
            print(f"[{time.time() - t0:6.1f}s] {rec['done']}/{rec['total']}{msg}", flush=True)

    res = build_closest_dataset(a.out, a.classes, per_class=a.per_class, val_per_class=a.val_per_class,
                                config=ClosestDataConfig(points=a.points), seed=a.seed, workers=a.workers,
                                max_bytes=int(a.max_mb * 1e6), callback=progress)
    print(f"built in {res.seconds:.1f} s ({res.item_seconds * 1e3:.0f} ms/shape compute), per class kept "
          f"{res.counts}, sizes MB {({k: round(v / 1e6, 2) for k, v in res.sizes.items()})}, "
          f"failed {len(res.failed)}", flush=True)
    if not a.no_baseline:
        t = time.time()
        base = smooth_baseline(Path(a.out) / "val.npz")
        base = {"smooth": "exact closest point on pipeline.smooth_voxel_surface(sigma=1)",
                "identity": "h(x) = x", "unit": "unit box", "mean_error": base, "seconds": time.time() - t}
        (Path(a.out) / "baseline.json").write_text(json.dumps(base, indent=1))
        print("baselines on val [unit box]:", json.dumps(base["mean_error"]), flush=True)
    print(f"total {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()

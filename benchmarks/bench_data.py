"""Time to build shape data per class at 32^3 on K cores, measured on N shapes and extrapolated.

    /work/venv/bin/python benchmarks/bench_data.py -n 8 --workers 2 [--samples 75000] [--json out.json]

Three stages per class: (1) procedural mesh generation (one core), (2) ``generate_voxel_dataset``
(mesh + fast voxels, K processes), (3) the full ``build_dataset`` item (foundation voxelizer, tet
template, exact closest points for ``--samples`` queries, 2048 surface points; K processes).
Per-shape times are measured in one process (after a warm-up item); numbers for 1000 shapes per class
on K cores are linear extrapolations (per-shape time * 1000 / K), which ignores the pool start-up of
a few seconds per run and assumes ideal scaling over the K processes.
"""

import argparse
import json
import tempfile
import time

from nvmg_warp.data.dataset import SampleConfig, build_dataset, procedural_items
from nvmg_warp.data.procedural import CATEGORIES, generate_shape
from nvmg_warp.data.voxels import generate_voxel_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("-n", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--samples", type=int, default=75_000)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--categories", default=",".join(CATEGORIES))
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    rows = []
    cfg = SampleConfig(resolution=args.resolution, samples=args.samples)
    with tempfile.TemporaryDirectory() as tmp:  # warm-up: imports, Warp init and kernel load
        build_dataset(procedural_items(["chair"], 1, 99_999), tmp, config=cfg, workers=1)
    for cat in args.categories.split(","):
        t = time.perf_counter()
        ok = 0
        for i in range(args.n):
            m = generate_shape(cat, 10_000 + i)
            ok += int(m.is_watertight and m.body_count == 1)
        t_mesh = (time.perf_counter() - t) / args.n
        t = time.perf_counter()
        generate_voxel_dataset(cat, args.n, seed=10_000, resolution=args.resolution, workers=1)
        t_vox = (time.perf_counter() - t) / args.n
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            res = build_dataset(procedural_items([cat], args.n, 10_000), tmp, config=cfg, workers=1)
            t_build = (time.perf_counter() - t) / args.n
            assert not res.failed, res.failed
        k = args.workers
        r = {"category": cat, "n": args.n, "watertight_single": ok, "mesh_s": t_mesh, "voxels_s": t_vox,
             "build_s": t_build, "voxels_1000_min": 1000 * t_vox / k / 60,
             "build_1000_min": 1000 * t_build / k / 60}
        rows.append(r)
        print(f"{cat:9s} n={args.n} ok {ok}/{args.n} | per shape, 1 core: mesh {t_mesh * 1e3:5.1f} ms, "
              f"mesh+voxels {t_vox * 1e3:5.1f} ms, full item {t_build:5.2f} s | 1000 shapes on {k} cores "
              f"(extrapolated): voxels {r['voxels_1000_min']:.2f} min, build {r['build_1000_min']:.1f} min")
    total_v = sum(r["voxels_1000_min"] for r in rows)
    total_b = sum(r["build_1000_min"] for r in rows)
    print(
        f"all {len(rows)} classes x 1000 (extrapolated from n={args.n}): voxels {total_v:.1f} min, "
        f"full build {total_b:.1f} min on {args.workers} workers, samples={args.samples}"
    )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()

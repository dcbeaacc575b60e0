"""Closest-point predictor in the mesher: neural (IF-Net style) vs the smoothed-voxel stand-in.

Held-out procedural shapes (seeds from 1 000 000, never trained on) are voxelized exactly like the
training data (``parity_voxelize`` of the unit-cube-normalised mesh, 32^3, padding 1), meshed by
``mesh_voxels`` with each predictor, and compared with the true shape: Chamfer distance of the
surfaces (``quality.chamfer_distance``, unit cube), tet aspect ratio max, min dihedral angle, inverted
tets, and wall time.  This is the mesher's view of the paper's §3.2 predictor (given perfect voxels).

    python benchmarks/closest_predictor.py [--per-class 4] [--weights nvmg_warp/assets/closest_fp16.pt]
        [--extra NAME=PATH ...]   # e.g. the sampling-strategy ablation models
        [--reuse 0,0.05,0.1,0.3]  # NeuralClosestPoint reuse_tolerance [voxels]: network queries and Chamfer

Measured (``--classes chair,table --per-class 1``, load ~15 on 2 cores; queries = points sent to the
network over the 60 deformation steps, of all points asked for; the tangential carry-over on):
chair reuse 0: Chamfer 5.44e-3, 139 800 of 139 800; 0.15: 5.43e-3, 13 443 (9.6 %); 0.3: 5.62e-3, 4 539.
table reuse 0: 5.11e-3, 220 680 of 220 680; 0.05 (no carry-over): 5.22e-3, 53 551; 0.15: 5.53e-3,
18 951 (8.6 %); 0.3: 6.11e-3, 5 295. Default 0.1 voxel.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nvmg_warp.data.procedural import generate_shape  # noqa: E402
from nvmg_warp.data.voxels import parity_voxelize  # noqa: E402
from nvmg_warp.pipeline import mesh_voxels  # noqa: E402
from nvmg_warp.quality import chamfer_distance  # noqa: E402
from nvmg_warp.voxelize import VoxelGrid, normalize_unit_cube  # noqa: E402

CLASSES = ["chair", "table", "lamp", "bench", "airplane"]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--classes", default=",".join(CLASSES))
    ap.add_argument("--per-class", type=int, default=4)
    ap.add_argument("--weights", default=None, help="neural predictor (default: the shipped weights)")
    ap.add_argument("--extra", nargs="*", default=[], help="more neural predictors as NAME=PATH")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--reuse", default=None,
                    help="comma list of NeuralClosestPoint reuse_tolerance values [voxels] for the shipped "
                         "predictor (rows 'neural reuse X', with the network queries per mesh)")
    a = ap.parse_args(argv)
    import warp as wp

    wp.config.log_level = 30
    methods = {"smooth (stand-in)": ("smooth", None), "neural": ("neural", a.weights)}
    for item in a.extra:
        name, path = item.split("=", 1)
        methods[f"neural {name}"] = ("neural", path)
    reuse = [float(x) for x in a.reuse.split(",")] if a.reuse else []
    for tol in reuse:
        methods[f"neural reuse {tol:g}"] = ("reuse", tol)
    rows = {m: [] for m in methods}
    queries = {m: [] for m in methods}
    for cat in a.classes.split(","):
        for j in range(a.per_class):
            s = generate_shape(cat, 1_000_000 + j)
            v, f = np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces)
            v01, _, _ = normalize_unit_cube(v)
            occ, origin, pitch = parity_voxelize(v01, f, 32, padding=1, band=0.5)
            grid = VoxelGrid(occ, origin, pitch)
            for m, (kind, w) in methods.items():
                t = time.perf_counter()
                if kind == "reuse":
                    from nvmg_warp.neural_closest import NeuralClosestPoint

                    ncp = NeuralClosestPoint.from_grid(grid, a.weights, device=a.device, reuse_tolerance=w)
                    res = mesh_voxels(grid, ncp, device=a.device, quality=True)
                    queries[m].append((ncp.queries, ncp.requests))
                else:
                    res = mesh_voxels(grid, closest=kind, closest_weights=w, device=a.device, quality=True)
                dt = time.perf_counter() - t
                from nvmg_warp.mesh import boundary_faces

                ch = chamfer_distance((res.mesh.points, boundary_faces(res.mesh.tets)), (v01, f))
                q = res.report
                rows[m].append((cat, ch, q.tet_aspect_ratio["max"], q.dihedral_deg["min"], q.inverted_tets, dt))
            print(cat, j, "  ".join(f"{m}: {rows[m][-1][1]:.2e}" for m in methods), flush=True)
    print()
    print(f"{len(rows['neural'])} held-out shapes ({a.classes}, {a.per_class} per class), 32^3, device {a.device}")
    print("| closest points | Chamfer median | Chamfer mean | tet AR max (median) | min dihedral (median) "
          "| inverted (sum) | wall per mesh [s] |")
    print("|---|---|---|---|---|---|---|")
    for m, r in rows.items():
        x = np.array([t[1:] for t in r], dtype=np.float64)
        print(f"| {m} | {np.median(x[:, 0]):.2e} | {x[:, 0].mean():.2e} | {np.median(x[:, 1]):.2f} | "
              f"{np.median(x[:, 2]):.1f}° | {int(x[:, 3].sum())} | {np.median(x[:, 4]):.1f} |")
    for m, q in queries.items():
        if q:
            sent, asked = np.array(q).sum(0)
            print(f"{m}: {sent / len(q):.0f} network queries per mesh, "
                  f"{100 * sent / asked:.1f} % of the points asked for")
    for cat in a.classes.split(","):
        print(cat, "  ".join(f"{m}: {np.median([t[1] for t in r if t[0] == cat]):.2e}" for m, r in rows.items()))


if __name__ == "__main__":
    main()

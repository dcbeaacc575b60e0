"""Fit of a generated-style grid's sim body to the true shape: as generated vs under a tet budget (issue 14 goal 3).

    python benchmarks/gen_budget_fidelity.py [--classes chair,table,lamp,bench,airplane] [--count 3]
        [--budget 3000] [--out budget_fid.json]

Held-out procedural shapes (``nvmg_warp.metrics.shapes``, from index 200) are voxelized like the training
data (32^3), turned z-up as ``generate --for-sim`` does, and meshed by ``generate_sim_body`` three ways:

* ``native``: one Kuhn cell per voxel, neural closest points (today's ``generate --for-sim``);
* ``budget_neural``: ``target_tets=BUDGET``, the template resampled, the network conditioned on the 32^3
  grid as given and queried on the coarse template (the proposed ``--target-tets`` path; passed here
  as ``closest_point=``);
* ``budget_smooth``: ``target_tets=BUDGET`` on the smoothed voxel surface (what
  ``generate --for-sim --target-tets`` does today).

Printed and written: Chamfer (mean of both directions, 20 000 surface points each, in the unit-cube
frame of the 32^3 grid: one voxel = 31.25e-3) to the true surface, tets, surface self-intersections and
the meshing CPU time (no MuJoCo check). One torch thread.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _sample(v, f, n, seed):
    import trimesh

    return np.asarray(trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), n, seed=seed)[0])


def _chamfer(a, b):
    from scipy.spatial import cKDTree

    return 0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def main(argv=None) -> int:
    import torch

    from nvmg_warp.metrics import shapes
    from nvmg_warp.neural_closest import NeuralClosestPoint
    from nvmg_warp.options import MeshOptions, Placement
    from nvmg_warp.pipeline import Z_UP_TO_Y_UP, Source, generate_sim_body, y_up_to_z_up
    from nvmg_warp.voxelize import VoxelGrid

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--classes", default="chair,table,lamp,bench,airplane")
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--budget", type=int, default=3000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for cat in a.classes.split(","):
        grids = shapes.reference_grids(cat, a.count, start=200)
        for j, g in enumerate(grids):
            tv, tf = shapes.reference_surface(cat, 200 + j)
            zup = y_up_to_z_up(g)
            # the true surface turned like the grid: (x, y, z) -> (x, 1 - z, y) in the unit cube
            truth = _sample(np.stack([tv[:, 0], 1.0 - tv[:, 2], tv[:, 1]], 1), tf, 20000, 0)
            for mode in ("native", "budget_neural", "budget_smooth"):
                src = Source("grid", "s", grid=VoxelGrid.unit(zup), closest_rotation=Z_UP_TO_Y_UP)
                kw = {}
                place = Placement(origin="input")
                if mode == "native":
                    opts = MeshOptions(closest="neural", placement=place, resolution=32)
                elif mode == "budget_neural":
                    opts = MeshOptions(closest="neural", placement=place, target_tets=a.budget)
                    kw["closest_point"] = NeuralClosestPoint.from_grid(VoxelGrid.unit(zup), rotation=Z_UP_TO_Y_UP)
                else:
                    opts = MeshOptions(closest="smooth", placement=place, target_tets=a.budget)
                c0 = time.process_time()
                body = generate_sim_body(src, opts, check=False, **kw)
                cpu = time.process_time() - c0
                fr = np.asarray(body.meta["frame"])
                pts = (np.asarray(body.points) - fr[:3, 3]) @ np.linalg.inv(fr[:3, :3]).T
                d = _chamfer(_sample(pts, np.asarray(body.surface_faces), 20000, 1), truth)
                q = body.quality
                rows.append({"cat": cat, "j": j, "mode": mode, "tets": int(body.tet_count), "cd": float(d),
                             "cpu": cpu, "selfint": q.get("self_intersections")})
                print(f"{cat} {j} {mode:14s} tets {body.tet_count:6d} CD {d * 1000:.3f}e-3 cpu {cpu:.2f} "
                      f"self-intersections {q.get('self_intersections')}", file=sys.stderr, flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"budget": a.budget, "count": a.count, "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())

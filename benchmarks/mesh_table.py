"""Per-mesh quality and fit of ``mesh_surface`` over a folder of real meshes, with the medians.

Beside each mesh: the Chamfer distance of marching cubes on the exact signed distance at the same
resolution (the surface a voxel method could at best give), by the same metric.

    python benchmarks/mesh_table.py [--meshes DIR] [--resolution 32] [--device cpu] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def mc_sdf_surface(v, f, resolution):
    """Marching cubes at 0 of the exact signed distance sampled at the voxel centres."""
    import warp as wp
    from nvmg_warp.kernels.winding import launch_point_occupancy
    from skimage.measure import marching_cubes

    from nvmg_warp.surface import orient_consistently
    from nvmg_warp.voxelize import VoxelGrid, grid_placement

    f = orient_consistently(v, f)
    origin, pitch = grid_placement(v, resolution)
    g = VoxelGrid(np.zeros((resolution,) * 3, bool), origin, pitch)
    mesh = wp.Mesh(points=wp.array(v, dtype=wp.vec3), indices=wp.array(f.astype(np.int32).ravel(), dtype=wp.int32),
                   support_winding_number=True)
    pts = wp.array(g.centers().astype(np.float32), dtype=wp.vec3)
    inside = wp.zeros(len(pts), dtype=wp.int32)
    dist = wp.zeros(len(pts), dtype=float)
    launch_point_occupancy(mesh, pts, 1e9, inside, dist, accuracy=1.0)
    sdf = (dist.numpy() * np.where(inside.numpy() > 0, -1.0, 1.0)).reshape((resolution,) * 3)
    mv, mf, _, _ = marching_cubes(np.pad(sdf, 1, constant_values=float(sdf.max())), 0.0)
    return origin + (mv - 1 + 0.5) * pitch, mf


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", default="/work/shared/data/dev-meshes")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import warp as wp

    wp.config.log_level = 30
    from nvmg_warp.pipeline import mesh_surface
    from nvmg_warp.quality import chamfer_distance
    from nvmg_warp.surface import load_surface

    rows = []
    for p in sorted(Path(args.meshes).glob("*.obj")):
        v, f = load_surface(p)
        best = None
        for _ in range(2):  # min of two runs: the first also warms caches
            t = time.perf_counter()
            res = mesh_surface(v, f, resolution=args.resolution, device=args.device)
            dt = time.perf_counter() - t
            best = dt if best is None else min(best, dt)
        q = res.report
        mc = chamfer_distance(mc_sdf_surface(v, f, args.resolution), (v, f))
        rows.append(dict(mesh=p.stem.replace("pybullet__", ""), tets=q.tet_count, inverted=q.inverted_tets,
                         tet_ar_max=q.tet_aspect_ratio["max"], dih_min=q.dihedral_deg["min"],
                         tri_ar_mean=q.tri_aspect_ratio["mean"], self_int=q.self_intersections,
                         flipped_tri=q.flipped_triangles, chamfer=q.chamfer, chamfer_mc_sdf=mc,
                         wall_s=best, **{f"t_{k}": v_ for k, v_ in res.timings.items()}))
    print(f"machine: {platform.machine()} {os.cpu_count()} cores, device {args.device}, resolution "
          f"{args.resolution}; wall = min of 2 runs of mesh_surface (voxelize+template+deform+quality)\n")
    print("| mesh | tets | inverted | tet AR max | min dihedral ° | tri AR mean | self-int. | flipped tri | "
          "Chamfer | Chamfer MC-SDF | deform s | wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mesh']} | {r['tets']} | {r['inverted']} | {r['tet_ar_max']:.2f} | {r['dih_min']:.1f} | "
              f"{r['tri_ar_mean']:.3f} | {r['self_int']} | {r['flipped_tri']} | {r['chamfer']:.2e} | "
              f"{r['chamfer_mc_sdf']:.2e} | {r['t_deform']:.2f} | {r['wall_s']:.2f} |")
    med = {k: float(np.median([r[k] for r in rows])) for k in
           ("tets", "tet_ar_max", "dih_min", "tri_ar_mean", "chamfer", "chamfer_mc_sdf", "t_deform", "wall_s")}
    print(f"| **median** | {med['tets']:.0f} | {sum(r['inverted'] for r in rows)} (sum) | {med['tet_ar_max']:.2f} | "
          f"{med['dih_min']:.1f} | {med['tri_ar_mean']:.3f} | {sum(r['self_int'] for r in rows)} (sum) | "
          f"{sum(r['flipped_tri'] or 0 for r in rows)} (sum) | {med['chamfer']:.2e} | {med['chamfer_mc_sdf']:.2e} | "
          f"{med['t_deform']:.2f} | {med['wall_s']:.2f} |")
    import resource

    print(f"\npeak resident memory of the whole run (15 meshes, one process): "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

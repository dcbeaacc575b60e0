"""Voxel-resolution ablation (paper appendix, "Number of voxels"): mesh the dev meshes at 8/16/32/64.

Prints a markdown table of medians over the meshes: tet count, tet aspect ratio max, min dihedral,
surface triangle aspect ratio mean, Chamfer distance (unit cube), inverted tets (sum) and wall time.

    python benchmarks/resolution.py [--meshes DIR] [--res 8 16 32 64] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

DEFAULT_MESHES = Path(__file__).resolve().parents[1] / "tests" / "data"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", default=str(DEFAULT_MESHES))
    ap.add_argument("--res", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()

    import warp as wp

    wp.config.log_level = 30
    from nvmg_warp.pipeline import mesh_surface
    from nvmg_warp.surface import load_surface

    paths = sorted(p for p in Path(args.meshes).iterdir() if p.suffix.lower() in (".obj", ".stl", ".ply", ".off"))
    rows = {}
    for r in args.res:
        per = []
        for p in paths:
            v, f = load_surface(p)
            t = time.perf_counter()
            res = mesh_surface(v, f, resolution=r, device=args.device)
            dt = time.perf_counter() - t
            q = res.report
            per.append(dict(mesh=p.name, tets=q.tet_count, inverted=q.inverted_tets,
                            tet_ar_max=q.tet_aspect_ratio["max"], dih_min=q.dihedral_deg["min"],
                            tri_ar_mean=q.tri_aspect_ratio["mean"], chamfer=q.chamfer,
                            self_int=q.self_intersections, seconds=dt, deform_s=res.timings["deform"]))
        rows[r] = per
    print(f"machine: {platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores, "
          f"device {args.device}; {len(paths)} meshes from {args.meshes}\n")
    print("| res | tets (median) | inverted (sum) | tet AR max (median) | min dihedral ° (median) | "
          "tri AR mean (median) | Chamfer (median) | self-int. (sum) | wall s (median) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r, per in rows.items():
        med = lambda k: float(np.median([x[k] for x in per]))  # noqa: E731
        print(f"| {r} | {med('tets'):.0f} | {sum(x['inverted'] for x in per)} | {med('tet_ar_max'):.2f} | "
              f"{med('dih_min'):.1f} | {med('tri_ar_mean'):.3f} | {med('chamfer'):.2e} | "
              f"{sum(x['self_int'] for x in per)} | {med('seconds'):.2f} |")
    if args.out:
        Path(args.out).write_text(json.dumps({str(k): v for k, v in rows.items()}, indent=1))


if __name__ == "__main__":
    main()

"""Sim bodies of corpus meshes at a tet budget by each budget method, for ``sim_table.py --bodies DIR`` (issue 13/11).

``generate_sim_body(path, MeshOptions(target_tets=N, size=S, device="cpu", budget_method=M), check=False)`` -- the
same call ``sim_table.py`` makes, plus the method -- saved as ``DIR/M/MESH.npz`` (points, tets), the cache
``sim_table.py --bodies DIR/M`` reads instead of meshing. A row per body (JSON lines on stdout): tets, CPU and wall
seconds of the meshing, the coarsening's counters, spanning tets (four surface vertices and an edge through the
inside: the part is one tet thick there, ``nvmg_warp.coarsen.spanning_tets``), worst tet.

Run::

    python benchmarks/budget_sim_bodies.py --out /tmp/bodies --methods grid,coarsen \
        --only cad_thin_rod,cad_thin_plate,dm_fly_antenna [--target-tets 3000] [--size 0.08]
    python benchmarks/sim_table.py --only ... --bodies /tmp/bodies/coarsen --json coarsen.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--methods", default="grid,coarsen")
    ap.add_argument("--only", required=True, help="comma-separated corpus mesh stems")
    ap.add_argument("--target-tets", type=int, default=3000)
    ap.add_argument("--size", type=float, default=0.08)
    args = ap.parse_args()

    import numpy as np
    import warp as wp
    from corpus import load_corpus

    from nvmg_warp import quality as q
    from nvmg_warp.coarsen import spanning_tets
    from nvmg_warp.options import MeshOptions
    from nvmg_warp.pipeline import generate_sim_body

    wp.config.quiet = True
    items = {n: p for n, p in load_corpus()}
    for name in args.only.split(","):
        for method in args.methods.split(","):
            row = {"mesh": name, "method": method, "target": args.target_tets}
            try:
                c, t = time.process_time(), time.perf_counter()
                body = generate_sim_body(items[name], MeshOptions(target_tets=args.target_tets, size=args.size,
                                                                  device="cpu", budget_method=method),
                                         check=False, name=name)
                row.update(cpu_s=time.process_time() - c, wall_s=time.perf_counter() - t, tets=body.tet_count,
                           method_used=body.meta.get("budget_method"), coarsen=body.meta.get("coarsen"),
                           fine_tets=body.meta.get("fine_tets"), coarsen_failed=body.meta.get("coarsen_failed"),
                           spanning=int(len(spanning_tets(body.tets))),
                           ar_max=float(q.tet_aspect_ratio(body.points, body.tets).max()),
                           dih_min=float(q.dihedral_angles(body.points, body.tets).min()),
                           chamfer=body.quality.get("chamfer"))
                d = Path(args.out) / method
                d.mkdir(parents=True, exist_ok=True)
                np.savez(d / f"{name}.npz", points=body.points, tets=body.tets)
            except Exception as exc:  # noqa: BLE001 - a row records the failure
                row["error"] = f"{type(exc).__name__}: {exc}"[:200]
            print(json.dumps(row, default=str), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Stiffness benchmark (issue 11, item 2): MuJoCo flex elasticity against elasticity theory.

1. Uniaxial compression of a meshed cube (frictionless floor, dead load on the top face, gravity off):
   measured axial strain vs ``sigma / E``, lateral strain vs ``nu sigma / E``, for several mesh
   resolutions and Poisson ratios.
2. A square cantilever clamped at one end sagging under its own weight: tip deflection vs Timoshenko
   beam theory (Euler-Bernoulli ``w L^4 / 8 E I`` plus shear ``w L^2 / 2 kappa G A``), for 2..6 cells
   through the section (linear tets lock in bending: coarse sections are stiffer than stated).

Run:
    python benchmarks/stiffness.py [--young 1e6] [--cells 2,3,4,5,6] [--cantilever-poisson 0.3,0.45]
        [--markdown stiffness.md]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--young", type=float, default=1e6, help="Young's modulus [Pa]")
    ap.add_argument("--strain", type=float, default=0.01, help="compression: applied stress / E")
    ap.add_argument("--cube-cells", default="2,4,6", help="compression: cells along the cube side")
    ap.add_argument("--poisson", default="0.0,0.3,0.45")
    ap.add_argument("--cells", default="2,3,4,5,6", help="cantilever: cells through the section")
    ap.add_argument("--aspect", type=int, default=5, help="cantilever length / width")
    ap.add_argument("--cantilever-poisson", default="0.3", help="cantilever: comma-separated Poisson ratios")
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args()

    from nvmg_warp.export.physics_check import run_cantilever, run_compression

    lines = ["Uniaxial compression (cube 0.1 m, frictionless floor, stress = "
             f"{args.strain:g} E, E = {args.young:g} Pa):", "",
             "| cells | tets | poisson | axial strain measured | analytic | ratio | lateral measured | "
             "analytic | ratio | wall s |", "|---|---|---|---|---|---|---|---|---|---|"]
    for n in (int(c) for c in args.cube_cells.split(",")):
        for nu in (float(x) for x in args.poisson.split(",")):
            t0 = time.perf_counter()
            r = run_compression(cells=n, strain=args.strain, young=args.young, poisson=nu)
            lat = r["lateral_strain"] / r["lateral_analytic"] if r["lateral_analytic"] else float("nan")
            lines.append(f"| {n} | {r['tets']} | {nu:g} | {r['axial_strain']:.5f} | {r['axial_analytic']:.5f} | "
                         f"{r['axial_ratio']:.3f} | {r['lateral_strain']:.5f} | {r['lateral_analytic']:.5f} | "
                         f"{lat:.3f} | {time.perf_counter() - t0:.1f} |")
            print(lines[-1], flush=True)
    lines += ["", f"Cantilever (square section 0.02 m, length {args.aspect} x width, own weight, "
              f"E = {args.young:g} Pa):", "",
              "| cells through section | tets | poisson | tip deflection mm | Timoshenko mm | Euler-Bernoulli mm | "
              "measured / analytic | wall s |", "|---|---|---|---|---|---|---|---|"]
    for n in (int(c) for c in args.cells.split(",")):
        for nu in (float(x) for x in args.cantilever_poisson.split(",")):
            t0 = time.perf_counter()
            r = run_cantilever(cells=n, aspect=args.aspect, young=args.young, poisson=nu)
            lines.append(f"| {n} | {r['tets']} | {nu:g} | {1e3 * r['tip_deflection_m']:.3f} | "
                         f"{1e3 * r['analytic_m']:.3f} | {1e3 * r['euler_bernoulli_m']:.3f} | {r['ratio']:.3f} | "
                         f"{time.perf_counter() - t0:.1f} |")
            print(lines[-1], flush=True)
    table = "\n".join(lines)
    print(table)
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Press benchmark (issue 11, item 1): a rigid plate pressing soft bodies of 2 cm, 8 cm, 30 cm and 1 m.

For every real mesh and size: ``generate_sim_body(mesh, target_tets=N, size=S)`` -> the scene of
:func:`nvmg_warp.export.physics_check.press_mjcf` (body resting on the floor, plate on a slide joint
driven down by a position actuator with force limit max(3 body weights, 5 N)) -> ``duration`` s of
simulation. A row passes when the state stays finite, no vertex rises above the plate's lower face by
more than 2 % of the body height, the body sinks less than 2 % of its height into the floor and no tet
inverts. The contact and the time step are those of :func:`nvmg_warp.export.mjcf.contact_for_body`
(``--old-contact``: the previous ``solref="0.01 1"``, MuJoCo's default solimp, 2 ms).

Meshes: tests/data/*.obj, nvmg_warp/assets/meshes/bunny.obj, and with ``--corpus DIR`` every mesh
listed there.

Levers (issue 11, item 3): ``--dof``, ``--young``, ``--damping``, ``--timestep``, ``--solver``,
``--tolerance``, ``--elastic3d`` (MuJoCo's Stable Neo-Hookean model, mjSpec only), ``--poisson``,
``--selfcollide``, ``--radius``, ``--cellcount`` and ``--budget-method`` (grid | coarsen: how the tet
budget is met) change one thing
at a time in the same scene; ms/step is this process's CPU time (the machine may be shared).

Run:
    python benchmarks/press.py [--target-tets 3000] [--sizes 0.02,0.08,0.3,1.0] [--dof full]
        [--young 1e6] [--old-contact] [--markdown press.md]
    # the 6 thin-part failures of the sim table, one lever:
    python benchmarks/press.py --sizes 0.08 --corpus ~/.cache/nvmg_warp/corpus \
        --only cad_thin_rod,dm_dog_femur,dm_dog_skin,dm_fly_antenna,dm_fly_wing,gr_kitchen_hingehandle \
        --dof trilinear
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXTS = (".obj", ".stl", ".ply", ".off", ".glb")


def meshes(corpus: str | None) -> list[Path]:
    """Real meshes of the repository (and of ``corpus``)."""
    out = sorted((ROOT / "tests" / "data").glob("*.obj")) + [ROOT / "nvmg_warp" / "assets" / "meshes" / "bunny.obj"]
    if corpus:
        out += sorted(p for p in Path(corpus).rglob("*") if p.suffix.lower() in EXTS)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target-tets", type=int, default=3000)
    ap.add_argument("--sizes", default="0.02,0.08,0.3,1.0", help="longest side [m], comma-separated")
    ap.add_argument("--duration", type=float, default=0.4, help="simulated time [s]")
    ap.add_argument("--young", type=float, default=None, help="Young's modulus [Pa] (default FlexMaterial's)")
    ap.add_argument("--dof", default="full", choices=("full", "trilinear", "quadratic"))
    ap.add_argument("--damping", type=float, default=None, help="Rayleigh damping [s] (default FlexMaterial's)")
    ap.add_argument("--timestep", type=float, default=None, help="time step [s] (default: contact_for_body's)")
    ap.add_argument("--solver", default="CG", choices=("CG", "Newton"))
    ap.add_argument("--tolerance", type=float, default=None, help="solver tolerance (default MuJoCo's 1e-8)")
    ap.add_argument("--elastic3d", type=int, default=0, help="1: MuJoCo's Stable Neo-Hookean (mjSpec only)")
    ap.add_argument("--poisson", type=float, default=None, help="Poisson ratio (default FlexMaterial's)")
    ap.add_argument("--selfcollide", default=None, help="flex self-collision (none, auto, narrow, bvh, sap)")
    ap.add_argument("--radius", type=float, default=None, help="flex contact radius [m] (default 2 %% of the diagonal)")
    ap.add_argument("--cellcount", default=None, help="interpolated dofs: cells per axis, e.g. 2,2,8")
    ap.add_argument("--old-contact", action="store_true", help="solref 0.01 1, default solimp, 2 ms (before)")
    ap.add_argument("--budget-method", default=None, choices=("grid", "coarsen", "auto"),
                    help="how the tet budget is met (MeshOptions.budget_method; default the options' default)")
    ap.add_argument("--corpus", default=None, help="folder of more meshes")
    ap.add_argument("--only", default=None, help="comma-separated mesh stems")
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    from nvmg_warp.export.mjcf import FlexMaterial, SceneOptions
    from nvmg_warp.export.physics_check import run_press
    try:
        from nvmg_warp.pipeline import generate_sim_body
    except ImportError:  # before the restructure (issue 12)
        from nvmg_warp.sim import generate_sim_body

    mesh_options = None
    if args.budget_method:
        from nvmg_warp.options import MeshOptions

        mesh_options = MeshOptions(budget_method=args.budget_method)
    sizes = [float(s) for s in args.sizes.split(",")]
    cells = tuple(int(c) for c in args.cellcount.split(",")) if args.cellcount else None
    mat = FlexMaterial(dof=args.dof).with_(young=args.young, damping=args.damping, poisson=args.poisson,
                                           selfcollide=args.selfcollide, radius=args.radius, cellcount=cells)
    timestep = args.timestep
    if args.old_contact:
        mat = mat.with_(solref=(0.01, 1.0), solimp=(0.9, 0.95, 0.001, 0.5, 2.0), priority=0)
        timestep = 0.002
    plain = timestep is None and args.solver == "CG" and args.tolerance is None
    rows = []
    for path in meshes(args.corpus):
        if args.only and path.stem not in args.only.split(","):
            continue
        for size in sizes:
            row = {"mesh": path.stem, "size_m": size}
            try:
                body = generate_sim_body(path, mesh_options, target_tets=args.target_tets, size=size, device="cpu",
                                         check=False, material=mat)
                options = None
                if not plain:
                    from nvmg_warp.export.mjcf import contact_for_body

                    dt = timestep or contact_for_body(body.points, body.tets, mat).timestep
                    options = SceneOptions(timestep=dt, solver=args.solver, tolerance=args.tolerance)
                t0 = time.perf_counter()
                rep = run_press(body.points, body.tets, material=mat, options=options, duration=args.duration,
                                elastic3d=args.elastic3d)
                row.update(tets=body.tet_count, wall_s=time.perf_counter() - t0,
                           **{k: rep[k] for k in ("passes", "above_plate_frac", "floor_sink_frac", "squeeze",
                                                  "min_volume_ratio", "inverted_tets_max", "finite", "force_n",
                                                  "mass_kg", "timestep_s", "ms_per_step", "cpu_ms_per_step", "radius_m",
                                                  "solver_iterations_mean")})
            except Exception as exc:  # noqa: BLE001 - a benchmark row records the failure
                row.update(passes=False, error=f"{type(exc).__name__}: {exc}")
            rows.append(row)
            print(json.dumps(row, default=str), flush=True)
    hdr = ("| mesh | size | tets | passes | above plate (h) | floor sink (h) | squeeze | min tet vol ratio | "
           "force N | dt ms | solver it. | CPU ms/step |")
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    for r in rows:
        if "tets" not in r:
            lines.append(f"| {r['mesh']} | {r['size_m']:g} m | - | no | {r.get('error', '')[:60]} | | | | | | | |")
            continue
        lines.append(f"| {r['mesh']} | {r['size_m']:g} m | {r['tets']} | {'yes' if r['passes'] else 'no'} | "
                     f"{r['above_plate_frac']:+.4f} | {r['floor_sink_frac']:+.4f} | {r['squeeze']:.3f} | "
                     f"{r['min_volume_ratio']:.3f} | {r['force_n']:.1f} | {1e3 * r['timestep_s']:g} | "
                     f"{r['solver_iterations_mean']:.0f} | {r['cpu_ms_per_step']:.1f} |")
    ok = sum(bool(r.get("passes")) for r in rows)
    contact = "old contact (solref 0.01 1)" if args.old_contact else "contact_for_body"
    inv = sum(r.get("inverted_tets_max", 1) > 0 for r in rows)
    lines.append(f"\n{ok}/{len(rows)} pass, {inv} invert a tet; {contact}, dof {args.dof}, young {mat.young:g} Pa, "
                 f"damping {mat.damping:g} s, solver {args.solver}, tolerance {args.tolerance or 1e-8:g}, "
                 f"elastic3d {args.elastic3d}, target {args.target_tets} tets, {args.duration} s, "
                 f"budget method {args.budget_method or 'default'}.")
    table = "\n".join(lines)
    print(table)
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

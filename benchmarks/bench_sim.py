"""Simulation benchmark: mesh >= 20 real shapes for MuJoCo and check each one for 2000 steps.

For every shape: generate_sim_body(target_tets=N, size=0.1 m) -> write_sim_outputs -> load NAME.xml
from disk with MuJoCo -> 2000 steps dropped on the floor. Reports success, tet count vs target,
stability (finite, no warnings, no inverted tet, above floor), time per step and quality figures.

Shapes: the 15 dev meshes (/work/shared/data/dev-meshes, pybullet_data), one procedural shape per
category of nvmg_warp.data.procedural (seed 0), and trimesh primitives (torus, capsule).

Run:
    python benchmarks/bench_sim.py --target-tets 1000 --steps 2000 --out bench_out [--markdown table.md]
"""

from __future__ import annotations

import argparse
import json
import time
import traceback
from pathlib import Path


def shapes(dev_dir: Path):
    import trimesh

    for p in sorted(dev_dir.glob("*.obj")):
        yield p.stem.replace("pybullet__", ""), p
    try:
        from nvmg_warp.data.procedural import CATEGORIES, generate_shape

        for cat in CATEGORIES:
            yield f"proc_{cat}", generate_shape(cat, 0)
    except Exception as exc:  # noqa: BLE001
        print(f"procedural shapes unavailable: {exc}")
    yield "torus", trimesh.creation.torus(major_radius=1.0, minor_radius=0.35)
    yield "capsule", trimesh.creation.capsule(height=1.0, radius=0.3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dev-dir", default="/work/shared/data/dev-meshes")
    ap.add_argument("--target-tets", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--size", type=float, default=0.1, help="longest side [m]")
    ap.add_argument("--out", default="bench_sim_out")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--start", type=int, default=0, help="skip the first shapes (to split runs)")
    ap.add_argument("--limit", type=int, default=None, help="stop before this shape index")
    args = ap.parse_args()

    from nvmg_warp.export.bundle import write_sim_outputs
    from nvmg_warp.export.mujoco_check import check_in_mujoco
    from nvmg_warp.pipeline import generate_sim_body

    out = Path(args.out)
    rows = []
    for i, (name, src) in enumerate(shapes(Path(args.dev_dir))):
        if args.limit is not None and i >= args.limit:
            break
        if i < args.start:
            continue
        row = {"name": name, "target": args.target_tets}
        t0 = time.perf_counter()
        try:
            # the tet budget is met within +-10 % by a continuous cell size (pipeline.fit_tet_budget)
            body = generate_sim_body(src, target_tets=args.target_tets, size=args.size, device=args.device,
                                     name=name)
            row["gen_s"] = time.perf_counter() - t0
            paths = write_sim_outputs(body, out / name, name)
            rep = check_in_mujoco(body, steps=args.steps, xml_path=paths["xml"])
            q = body.quality
            prep = q.get("preparation") or q.get("sim", {}).get("preparation", {})
            row.update(tets=body.tet_count, err=(body.tet_count - args.target_tets) / args.target_tets,
                       res=body.meta.get("resolution", "-"), method=body.meta["method"], loaded=rep["loaded"],
                       stable=rep["ok"], min_vr=rep["min_volume_ratio"], vol_ratio=rep["volume_ratio"],
                       ms=rep["time_per_step_ms"], rest_h=rep["rest_height_m"], speed=rep["final_speed_m_s"],
                       warnings=sum(rep["warnings"].values()), ar_mean=float(q["tet_aspect_ratio"]["mean"]),
                       ar_max=float(q["tet_aspect_ratio"]["max"]), flipped=q["inverted_tets"],
                       minvol_rel=prep["min_volume"] / prep["mean_volume"], parts=prep["components"],
                       dropped=prep["dropped_tets"])
            row["success"] = bool(rep["ok"] and abs(row["err"]) <= 0.1)
        except Exception as exc:  # noqa: BLE001 - a benchmark row records the failure
            row.update(success=False, error=f"{type(exc).__name__}: {exc}")
            traceback.print_exc()
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"bench_sim_{args.start}.json").write_text(json.dumps(rows, indent=1, default=str))
    hdr = ("| shape | ok | tets / target | res | MuJoCo load | 2000-step stable | min tet vol ratio | "
           "vol ratio | ms/step | tet AR mean / max | min vol / mean | parts (dropped tets) |")
    lines = [hdr, "|" + "---|" * hdr.count("|")[:-1] if False else "|" + "---|" * (hdr.count("|") - 1)]
    for r in rows:
        if "tets" not in r:
            lines.append(f"| {r['name']} | no | - | - | - | - | - | - | - | - | - | {r.get('error', '')[:60]} |")
            continue
        lines.append(f"| {r['name']} | {'yes' if r['success'] else 'no'} | {r['tets']} / {r['target']} "
                     f"({r['err']:+.0%}) | {r['res']} | {'yes' if r['loaded'] else 'no'} | "
                     f"{'yes' if r['stable'] else 'no'} | {r['min_vr']:.3f} | {r['vol_ratio']:.4f} | {r['ms']:.1f} | "
                     f"{r['ar_mean']:.2f} / {r['ar_max']:.1f} | {r['minvol_rel']:.3f} | "
                     f"{r['parts']} ({r['dropped']}) |")
    ok = sum(bool(r.get("success")) for r in rows)
    lines.append(f"\n{ok}/{len(rows)} succeeded; target {args.target_tets} tets, {args.steps} steps, "
                 f"size {args.size} m.")
    table = "\n".join(lines)
    print(table)
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""Simulation benchmark: mesh >= 20 real shapes for MuJoCo and check each one for 2000 steps.

For every shape: generate_sim_body(target_tets=N, size=0.1 m) -> write_sim_outputs -> load NAME.xml
from disk with MuJoCo -> 2000 steps dropped on the floor. Reports success, tet count vs target,
stability (finite, no warnings, no inverted tet, above floor), time per step and quality figures.

Shapes: the 15 dev meshes (/work/shared/data/dev-meshes, pybullet_data), one procedural shape per
category of nvmg_warp.data.procedural (seed 0), and trimesh primitives (torus, capsule).

Run:
    python benchmarks/bench_sim.py --target-tets 1000 --steps 2000 --out bench_out [--markdown table.md]

``--files DIR [DIR ...]`` (issue 11 item 3, session 6): instead of meshing, check the files a CLI run
wrote (e.g. ``nvmg-warp generate --category chair -n 1 --seed 3 -o DIR --for-sim``): every scene
``NAME.xml`` as written, and ``NAME.body.xml`` included unedited in a user's model with MuJoCo's default
options (``<mujoco><include file=NAME.body.xml/>`` + a floor 5 cm below the body: the same 5 cm drop).
Both are compiled by ``mujoco.MjModel.from_xml_path`` (``--loader plain``, what a user's own code does)
or :func:`nvmg_warp.export.mjcf.load_model` (``--loader ours``: honours a Stable Neo-Hookean request).
Reports inverted tets, the minimum tet volume ratio, finite state and MuJoCo warnings per file.

    python benchmarks/bench_sim.py --files /tmp/gen/chair_3 /tmp/gen/lamp_4 --steps 2000 --markdown t.md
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


USER_MODEL = """<mujoco model="user_{name}">
  <include file="{body}"/>
  <worldbody>
    <geom name="user_floor" type="plane" size="{floor} {floor} 0.1" pos="0 0 {z}"/>
  </worldbody>
</mujoco>
"""


def user_model_xml(body_xml: Path, drop: float = 0.05) -> Path:
    """A user's model beside ``body_xml``: the body file included, MuJoCo's default options, a floor.

    The body file places the body with its lowest point at its ``pos`` (``--origin bottom``); the floor
    goes ``drop`` + the contact radius below that lowest point, so the body falls ``drop``.
    """
    import re

    import numpy as np

    from nvmg_warp.export.mjcf import load_model

    text = body_xml.read_text()
    radius = float(re.search(r'radius="([^"]+)"', text).group(1))
    # the body's own lowest vertex (the include may not be at the origin): compile it alone with a floor far away
    probe = body_xml.with_name(body_xml.stem + ".probe.xml")
    probe.write_text(USER_MODEL.format(name="probe", body=body_xml.name, floor=1, z=-1e3))
    try:
        import mujoco

        m = load_model(probe)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        zmin = float(np.min(d.flexvert_xpos[:, 2]))
        size = float(np.ptp(d.flexvert_xpos, axis=0).max())
    finally:
        probe.unlink()
    out = body_xml.with_name(body_xml.name.replace(".body.xml", ".user.xml"))
    out.write_text(USER_MODEL.format(name=body_xml.stem, body=body_xml.name, floor=max(1.0, 5 * size),
                                     z=zmin - radius - drop))
    return out


def check_files(dirs: list[str], steps: int, loader: str, body_steps: int | None = None) -> list[dict]:
    """The scene and the included body file of every CLI output folder in ``dirs``: one row per file."""
    import mujoco

    from nvmg_warp.export import mjcf
    from nvmg_warp.export.mujoco_check import check_in_mujoco

    real_load = mjcf.load_model
    if loader == "plain":  # what a user's own MjModel.from_xml_path gets (check_in_mujoco uses load_model)
        mjcf.load_model = lambda path=None, *, xml=None: (mujoco.MjModel.from_xml_path(str(path)) if xml is None
                                                          else mujoco.MjModel.from_xml_string(xml))
    rows = []
    try:
        for d in dirs:
            for scene in sorted(Path(d).rglob("*.xml")):
                if scene.name.endswith((".body.xml", ".user.xml", ".probe.xml")):
                    continue
                body_xml = scene.with_name(scene.stem + ".body.xml")
                cases = [("scene", scene, steps)] if steps > 0 else []
                if body_xml.exists() and body_steps != 0:
                    cases.append(("body file, default options", user_model_xml(body_xml), body_steps or steps))
                for kind, path, n in cases:
                    row = {"name": f"{Path(d).name}/{scene.stem}", "file": kind, "loader": loader, "steps_asked": n}
                    try:
                        t0 = time.process_time()
                        rep = check_in_mujoco(None, steps=n, xml_path=path)
                        m = real_load(path)
                        row.update(tets=rep.get("tet_count"), loaded=rep["loaded"], error=rep["error"],
                                   finite=rep.get("finite"), inverted=rep.get("inverted_tets_max"),
                                   min_vr=rep.get("min_volume_ratio"), steps=rep.get("steps"),
                                   warnings={k: v for k, v in rep.get("warnings", {}).items() if v},
                                   cpu_ms=rep.get("cpu_per_step_ms"), ms=rep.get("time_per_step_ms"),
                                   timestep_ms=1e3 * float(m.opt.timestep), integrator=int(m.opt.integrator),
                                   elastic3d=int(m.flex_elastic3d[0]) if hasattr(m, "flex_elastic3d") else None,
                                   young=float(m.flex_young[0]) if hasattr(m, "flex_young") else None,
                                   cpu_s=time.process_time() - t0)
                        row["ok"] = bool(rep["loaded"] and rep.get("finite") and rep.get("inverted_tets_max") == 0
                                         and not row["warnings"])
                    except Exception as exc:  # noqa: BLE001 - a benchmark row records the failure
                        row.update(ok=False, error=f"{type(exc).__name__}: {exc}"[:200])
                        traceback.print_exc()
                    rows.append(row)
                    print(json.dumps(row, default=str), flush=True)
    finally:
        mjcf.load_model = real_load
    return rows


def files_table(rows: list[dict], note: str) -> str:
    hdr = "| shape | file | tets | dt ms | finite | inverted tets | min tet vol ratio | warnings | CPU ms/step |"
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    for r in rows:
        if "finite" not in r:
            lines.append(f"| {r['name']} | {r['file']} | - | - | no | - | - | {r.get('error', '')[:60]} | - |")
            continue
        w = ", ".join(f"{k} {v}" for k, v in r["warnings"].items()) or "none"
        vr = "nan" if r["min_vr"] != r["min_vr"] else f"{r['min_vr']:.2f}"
        lines.append(f"| {r['name']} | {r['file']} | {r['tets']} | {r['timestep_ms']:g} | "
                     f"{'yes' if r['finite'] else 'no (step %d)' % r['steps']} | {r['inverted']} | {vr} | {w} | "
                     f"{r['cpu_ms']:.1f} |")
    ok = sum(bool(r.get("ok")) for r in rows)
    inv = sum((r.get("inverted") or 0) > 0 for r in rows)
    lines.append(f"\n{ok}/{len(rows)} files stable with no inverted tet ({inv} invert a tet); {note}.")
    return "\n".join(lines)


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
    ap.add_argument("--files", nargs="+", default=None, help="check the scene + body files in these CLI output folders")
    ap.add_argument("--loader", default="plain", choices=("plain", "ours"),
                    help="--files: mujoco.MjModel.from_xml_path (plain) or nvmg_warp.export.mjcf.load_model")
    ap.add_argument("--body-steps", type=int, default=None,
                    help="--files: steps of the included body file (default --steps; 0: scene only; --steps 0: "
                         "body files only)")
    ap.add_argument("--json", default=None, help="--files: write the rows here")
    args = ap.parse_args()

    if args.files:
        rows = check_files(args.files, args.steps, args.loader, args.body_steps)
        table = files_table(rows, f"{args.steps} steps (body files {args.body_steps or args.steps}), 5 cm drop, "
                                 f"loader {args.loader}")
        print(table)
        if args.markdown:
            Path(args.markdown).write_text(table + "\n")
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
        return 0 if all(r.get("ok") for r in rows) else 1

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

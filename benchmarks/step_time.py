"""Time per MuJoCo step of a soft body (issue 11, goal <= 5 ms at 3000 tets): where it goes, what cuts it.

Builds the stand-alone drop scene (:func:`nvmg_warp.export.mjcf.scene_mjcf`: the body 5 cm above the floor,
the scene's own options) of each body, then steps ``--steps`` steps from the start (fall, impact, rest)
once per variant, the variants alternated in one process so that a shared machine's load hits them
alike. Reports this process's CPU ms per step (and wall), the mean solver iterations, contacts, and
MuJoCo's own timer breakdown (``mjData.timer`` via ``mujoco.set_mjcb_time``) of the first variant.

Bodies: ``--mesh`` (a corpus stem, a path or ``cube``) generated at ``--target-tets`` and ``--size``;
``--npz`` reads ``points`` / ``tets`` arrays instead (e.g. fTetWild's tets of the same shape).

Variants (``--variants``, comma-separated; each changes one thing of the scene's options):
``base`` (CG, tolerance 1e-8, iterations 2000), ``tol5`` / ``tol6`` (tolerance 1e-5 / 1e-6),
``newton``, ``newton_tol5``, ``ls5`` (ls_iterations 5), ``passive`` (flex ``<contact passive="true">``),
``nocontact``, ``noelastic`` (elasticity off: young 1 Pa), ``it50`` (iterations 50), ``pgs``, ``snh``
(MuJoCo's Stable Neo-Hookean, ``FlexMaterial(elastic3d=1)``), ``snh_tol5``, ``svk``, ``svk_tol5`` (Saint
Venant-Kirchhoff, ``elastic3d=0``; ``base`` is ``FlexMaterial()``'s material: SNH from session 6).
Session 7: ``sleep`` (``<flag sleep="enable"/>``: the body's island sleeps once at rest; a separate row,
it changes what a step does), ``threads2`` (``mju_threadpool(data, 2)``), ``shuffle`` (the same mesh with
its vertices in random order: what a mesher's vertex order costs), ``dt1`` (1 ms step), ``poisson45``,
``young3e6`` (material levers of the thin-part press), ``trilinear``, ``quadratic`` (reduced dofs; they
do not carry the stated material: docs/session7_sim.md).

Columns: CPU ms per step over all steps and over the second half (``rest``: the body has landed and
settled in the 5 cm drop of 1000 steps), wall, solver iterations, contacts.

Where the time goes inside MuJoCo (not timed here): ``perf record -F 1999 python benchmarks/step_time.py
... --variants base --repeat 1`` then ``perf report --no-children --sort symbol`` (docs/session7_sim.md).

On a quiet machine without this package (e.g. the device machine, mujoco wheels only): write the
scenes here with ``--write-xml DIR --label NAME`` (any number of bodies into one folder), then time
them there with ``--xml-dir DIR`` (needs only mujoco and numpy; every file of the folder, alternated).
``--peer`` (with ``--write-xml``) also writes fTetWild's tets of the same mesh at our tet count (within 3 %),
so that ``--xml-dir`` times ours and the peer's alike; ``--xml-dir`` with another MuJoCo install compares
MuJoCo versions on the very same files (session 10: 4.1.0 against 4.2.0, docs/session10_sim.md).

Run:
    python benchmarks/step_time.py --mesh cad_cube --corpus ~/.cache/nvmg_warp/corpus --steps 1000 \
        --variants base,tol5,newton,passive,nocontact
    python benchmarks/step_time.py --mesh cad_cube --variants base --peer --write-xml XML   # then:
    OMP_NUM_THREADS=1 python benchmarks/step_time.py --xml-dir XML --steps 1000 --repeat 2
"""

from __future__ import annotations

import argparse
import json
import os
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

VARIANTS = ("base", "tol5", "tol6", "newton", "newton_tol5", "ls5", "passive", "nocontact", "noelastic", "it50",
            "pgs", "newton_passive", "tol5_passive", "snh", "snh_tol5", "svk", "svk_tol5", "sleep", "threads2",
            "shuffle", "dt1", "poisson45", "young3e6", "trilinear", "quadratic", "newton_tol6", "tol6_passive")


def shuffled(points, tets, seed: int = 0):
    """The same mesh with its vertices renumbered at random (``shuffle`` variant)."""
    perm = np.random.default_rng(seed).permutation(len(points))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(points))
    return np.asarray(points)[perm], inv[np.asarray(tets)]


def scene_xml(points, tets, variant: str, *, dof: str = "full") -> str:
    """The drop scene's MJCF with one change for ``variant``."""
    from nvmg_warp.export.mjcf import FlexMaterial, SceneOptions, scene_mjcf

    if variant in ("trilinear", "quadratic"):
        dof = variant
    if variant == "shuffle":
        points, tets = shuffled(points, tets)
    mat = FlexMaterial(dof=dof)
    if variant == "poisson45":
        mat = mat.with_(poisson=0.45)
    if variant == "young3e6":
        mat = mat.with_(young=3e6)
    if variant == "noelastic":
        mat = mat.with_(young=1.0)
    if variant.startswith("snh"):
        mat = mat.with_(elastic3d=1)
    if variant.startswith("svk"):  # Saint Venant-Kirchhoff, the default until session 6
        mat = mat.with_(elastic3d=0)
    kw = {}
    if "tol5" in variant:
        kw["tolerance"] = 1e-5
    if "tol6" in variant:
        kw["tolerance"] = 1e-6
    if variant == "dt1":
        kw["timestep"] = 1e-3
    if variant.startswith("newton"):
        kw["solver"] = "Newton"
    if variant == "pgs":
        kw["solver"] = "PGS"
    if variant == "it50":
        kw["iterations"] = 50
    xml = scene_mjcf("body", points, tets, material=mat, options=SceneOptions(**kw))
    root = ET.fromstring(xml)
    opt = root.find("option")
    if variant == "ls5":
        opt.set("ls_iterations", "5")
    if variant == "nocontact":
        ET.SubElement(opt, "flag", {"contact": "disable"})
    if "passive" in variant:
        root.find(".//flexcomp/contact").set("passive", "true")
    if variant == "sleep":
        ET.SubElement(opt, "flag", {"sleep": "enable"})
    if variant == "threads2":  # read by run(): mju_threadpool(data, 2)
        root.append(ET.Comment(" nvmg_threads=2 "))
    return ET.tostring(root, encoding="unicode")


class _Clock:
    """``mjcb_time`` in microseconds (MuJoCo's timers are off without a time callback)."""

    def __call__(self) -> float:
        return time.perf_counter() * 1e6


def run(xml: str, steps: int, *, timers: bool = False) -> dict:
    import mujoco

    if "nvmg_elastic3d_" in xml:  # Stable Neo-Hookean request (nvmg_warp.export.mjcf.load_model, inlined)
        spec = mujoco.MjSpec.from_string(xml)
        want = {t.name[len("nvmg_elastic3d_"):] for t in spec.texts if t.name.startswith("nvmg_elastic3d_")}
        for f in spec.flexes:
            if f.name in want:
                f.elastic3d = 1
        model = spec.compile()
    else:
        model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    if "nvmg_threads=2" in xml:
        mujoco.mju_threadpool(data, 2)
    if timers:
        mujoco.set_mjcb_time(_Clock())
    niter = ncon = 0
    half = steps // 2
    c0, t0 = time.process_time(), time.perf_counter()
    ch = c0
    for i in range(steps):
        if i == half:
            ch = time.process_time()
        mujoco.mj_step(model, data)
        niter += int(data.solver_niter.sum())
        ncon += int(data.ncon)
    c1 = time.process_time()
    cpu, wall = c1 - c0, time.perf_counter() - t0
    out = {"cpu_ms": 1e3 * cpu / steps, "wall_ms": 1e3 * wall / steps, "solver_iter": niter / steps,
           "rest_cpu_ms": 1e3 * (c1 - ch) / max(steps - half, 1),
           "contacts": ncon / steps, "finite": bool(np.isfinite(data.qpos).all()),
           "warnings": {k[7:].lower(): int(data.warning[int(getattr(mujoco.mjtWarning, k))].number)
                        for k in dir(mujoco.mjtWarning) if k.startswith("mjWARN_")
                        and data.warning[int(getattr(mujoco.mjtWarning, k))].number}}
    if timers:
        mujoco.set_mjcb_time(None)
        out["timer_ms"] = {k[8:].lower(): data.timer[int(getattr(mujoco.mjtTimer, k))].duration / 1e3 / steps
                           for k in mujoco.mjtTimer.__members__ if k not in ("mjNTIMER",)
                           and data.timer[int(getattr(mujoco.mjtTimer, k))].number}
    x = data.flexvert_xpos
    out["min_z"] = float(x[:, 2].min())
    out["max_speed"] = float(np.abs(data.qvel).max())
    return out


def mesh_path(args) -> str:
    """``--mesh`` as a file: a corpus stem resolved in ``--corpus``, or the path itself."""
    src = args.mesh
    if args.corpus and not os.path.exists(src):
        cand = [p for p in Path(args.corpus).glob(f"{src}.*")]
        if cand:
            src = str(cand[0])
    return src


def load_body(args):
    if args.npz:
        z = np.load(args.npz)
        return np.asarray(z["points"], dtype=np.float64), np.asarray(z["tets"])
    from nvmg_warp.pipeline import generate_sim_body

    src = mesh_path(args)
    if src == "cube":
        import trimesh

        src = trimesh.creation.box((1.0, 1.0, 1.0))
    b = generate_sim_body(src, target_tets=args.target_tets, size=args.size, device="cpu", check=False)
    return b.points, b.tets


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="cad_cube")
    ap.add_argument("--corpus", default=str(Path.home() / ".cache/nvmg_warp/corpus"))
    ap.add_argument("--npz", default=None, help="points/tets arrays instead of --mesh")
    ap.add_argument("--target-tets", type=int, default=3000)
    ap.add_argument("--size", type=float, default=0.08)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=2, help="passes over the variants (alternated)")
    ap.add_argument("--variants", default="base,tol5,newton,passive,nocontact")
    ap.add_argument("--dof", default="full")
    ap.add_argument("--json", default=None)
    ap.add_argument("--write-xml", default=None, help="write the variants' scenes into this folder and stop")
    ap.add_argument("--label", default=None, help="file name prefix for --write-xml (default: the mesh)")
    ap.add_argument("--peer", action="store_true",
                    help="with --write-xml: also fTetWild's tets of --mesh at our tet count (within 3 %%), as "
                         "LABEL-ftetwild__VARIANT.xml")
    ap.add_argument("--xml-dir", default=None, help="time every LABEL__VARIANT.xml of this folder")
    args = ap.parse_args()

    import mujoco

    if args.xml_dir:
        return time_folder(Path(args.xml_dir), args)
    points, tets = load_body(args)
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variants {bad}; choose from {VARIANTS}")
    xmls = {v: scene_xml(points, tets, v, dof=args.dof) for v in variants}
    if args.peer and not args.write_xml:
        raise SystemExit("--peer writes scenes: give --write-xml DIR, then time them with --xml-dir DIR")
    if args.write_xml:
        out = Path(args.write_xml)
        out.mkdir(parents=True, exist_ok=True)
        label = args.label or Path(args.mesh).stem
        scenes = {label: xmls}
        if args.peer:  # the same shape, scale and scene through fTetWild (benchmarks/peers.py)
            from sim_table import ftetwild_tets

            pp, pt = ftetwild_tets(mesh_path(args), args.size, len(tets), tries=10, tolerance=0.03)
            print(f"fTetWild: {len(pt)} tets (ours {len(tets)})")
            scenes[f"{label}-ftetwild"] = {v: scene_xml(pp, pt, v, dof=args.dof) for v in variants}
        for name, per_variant in scenes.items():
            for v, x in per_variant.items():
                (out / f"{name}__{v}.xml").write_text(x)
        return 0
    res: dict[str, list[dict]] = {v: [] for v in variants}
    timers = run(xmls[variants[0]], args.steps, timers=True)
    for _ in range(args.repeat):
        for v in variants:
            res[v].append(run(xmls[v], args.steps))
    load = os.getloadavg()
    print(f"MuJoCo {mujoco.__version__}, {args.mesh} ({len(tets)} tets, {args.size} m), {args.steps} steps, "
          f"dof {args.dof}, load {load[0]:.1f} / {load[1]:.1f}")
    print("| variant | CPU ms/step (min of runs) | rest: 2nd half | wall ms/step | solver it./step | contacts | "
          "warnings | finite | max speed at end m/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for v in variants:
        r = min(res[v], key=lambda d: d["cpu_ms"])
        rows.append({"variant": v, **r})
        runs = ", ".join(f"{d['cpu_ms']:.2f}" for d in res[v])
        print(f"| {v} | {r['cpu_ms']:.2f} ({runs}) | {r['rest_cpu_ms']:.2f} | "
              f"{r['wall_ms']:.2f} | {r['solver_iter']:.1f} | {r['contacts']:.0f} | "
              f"{sum(r['warnings'].values())} | {r['finite']} | {r['max_speed']:.1e} |")
    tm = timers.get("timer_ms", {})
    print(f"\nmj_step timer breakdown ({variants[0]}, ms/step): "
          + ", ".join(f"{k} {v:.2f}" for k, v in tm.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "timers": tm, "tets": int(len(tets)),
                                               "mujoco": mujoco.__version__, "load": load}, indent=1))
    return 0


def time_folder(folder: Path, args) -> int:
    """Time every ``LABEL__VARIANT.xml`` in ``folder`` (mujoco and numpy only), alternated over repeats."""
    import mujoco

    files = sorted(folder.glob("*.xml"))
    xmls = {f.stem: f.read_text() for f in files}
    ntets = {}
    for k, x in xmls.items():
        m = mujoco.MjModel.from_xml_string(x)
        ntets[k] = int(m.flex_elemnum.sum())
    res: dict[str, list[dict]] = {k: [] for k in xmls}
    timers = {k: run(x, args.steps, timers=True).get("timer_ms", {}) for k, x in xmls.items()
              if k.endswith("__base")}
    for _ in range(args.repeat):
        for k, x in xmls.items():
            res[k].append(run(x, args.steps))
    load = os.getloadavg()
    print(f"MuJoCo {mujoco.__version__}, {args.steps} steps, {os.cpu_count()} CPUs, load {load[0]:.1f}")
    print("| body | variant | tets | CPU ms/step (min; runs) | rest: 2nd half | wall ms/step | solver it. | contacts | "
          "warnings |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows = []
    for k in xmls:
        r = min(res[k], key=lambda d: d["cpu_ms"])
        label, _, variant = k.partition("__")
        rows.append({"body": label, "variant": variant, "tets": ntets[k], **r})
        runs = ", ".join(f"{d['cpu_ms']:.2f}" for d in res[k])
        print(f"| {label} | {variant} | {ntets[k]} | {r['cpu_ms']:.2f} ({runs}) | {r['rest_cpu_ms']:.2f} | "
              f"{r['wall_ms']:.2f} | "
              f"{r['solver_iter']:.1f} | {r['contacts']:.0f} | {sum(r['warnings'].values())} |")
    for k, tm in timers.items():
        print(f"timers {k} (ms/step): " + ", ".join(f"{a} {b:.2f}" for a, b in tm.items()))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "timers": timers, "mujoco": mujoco.__version__,
                                               "load": load}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

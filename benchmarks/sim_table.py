"""Simulation table over real meshes (issue 11): tets vs target, drop stable, press passes, squeeze, ms/step.

For every corpus mesh (benchmarks/corpus.py, ``load_corpus()``: robotics asset packages + CAD parts):
``generate_sim_body(path, target_tets=N, size=S)`` -> (1) the stand-alone scene dropped from 5 cm,
``--steps`` steps (:func:`nvmg_warp.export.mujoco_check.check_in_mujoco`: finite, no MuJoCo warning,
no tet inverted, above the floor) and (2) the press of :func:`nvmg_warp.export.physics_check.run_press`
(plate with force limit max(3 body weights, 5 N); passes = no vertex past the plate by 2 % of the
height, < 2 % into the floor, no tet inverted). ms/step is the drop's wall time per ``mj_step``
(MuJoCo steps on one thread); the JSON rows also carry ``cpu_ms`` (this process's CPU time per step,
what to compare on a shared machine).

``--peer N``: for the first N meshes, also fTetWild's tets (benchmarks/peers.py, ideal edge length
searched until its prepared tet count is within 5 % of our body's, at most 8 runs) through the same
scene (same material, contact rule and time step as ours), with the two drops timed alternately in one
process.

``--material-model svk,snh`` (session 6): the same body (meshed once) dropped and pressed with each
material model in turn (Saint Venant-Kirchhoff, MJCF's own; Stable Neo-Hookean, carried out by
``load_model``); the rows are named ``MESH`` for the first model and ``MESH@snh`` for the others.
``--poisson 0.3,0.45`` (session 8): the same body with each Poisson ratio in turn (rows ``MESH`` for the
first, ``MESH@nu0.45`` for the others; with ``--material-model`` every model x ratio pair, ``MESH@snh@nu0.45``),
alternated in one process so that the machine's load hits them alike. ``--steps 0`` skips the drop,
``--press 0`` the press.
``--bodies DIR`` keeps the meshed bodies (``MESH.npz``: points, tets) and reuses them on the next run.

Run:
    python benchmarks/sim_table.py [--target-tets 3000] [--size 0.08] [--steps 2000] [--limit 40]
        [--peer 10] [--dof full] [--markdown sim_table.md] [--json rows.json]
    python benchmarks/sim_table.py --render rows_a.json run_b.log   # the table of saved rows / logs
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def ftetwild_tets(path: str, size: float, target: int, tries: int = 4, tolerance: float = 0.1):
    """fTetWild tets of the surface at ``path`` scaled to longest side ``size`` [m], near ``target`` tets.

    The ideal edge length is searched (``tries`` runs at most) until the tets left after the sim preparation
    (what the scene gets) are within ``tolerance`` of ``target``; the closest run is kept. fTetWild's count is
    not monotonic in the edge length (its optimisation coarsens), so a step that undershoots is damped.

    Returns:
        ``(points (V,3) float64 [m], tets (T,4) int)`` after the same sim preparation as ours.
    """
    import numpy as np
    from peers import run_ftetwild

    from nvmg_warp.mesh import signed_volumes
    from nvmg_warp.surface import load_surface
    from nvmg_warp.topology import prepare_sim_mesh

    v, f = load_surface(path)
    v = np.asarray(v, dtype=np.float64)
    v = (v - v.min(0)) * (size / float(np.ptp(v, axis=0).max()))

    class _A:
        threads = 1

    frac = 0.05  # ideal edge length relative to the bbox diagonal; tet count ~ frac^-3
    best = None
    for _ in range(tries):
        out = run_ftetwild(v, f, frac, _A())
        pts, tets = np.asarray(out["points"], dtype=np.float64), np.asarray(out["tets"], dtype=np.int64)
        if len(tets) == 0:
            break
        if signed_volumes(pts, tets).sum() < 0:  # fTetWild orients its tets the other way
            tets = tets[:, [1, 0, 2, 3]]
        mesh, _ = prepare_sim_mesh(pts, tets)
        n = len(mesh.tets)
        if best is None or abs(n - target) < abs(len(best.tets) - target):
            best = mesh
        if abs(n - target) <= tolerance * target:
            break
        frac *= (n / target) ** (1.0 / 3.0) * (0.97 if n < target else 1.0)
    if best is None:
        raise RuntimeError(f"fTetWild gave no tets for {path}")
    return best.points, best.tets


def peer_tets(path: str, size: float, target: int, timeout: float = 0.0):
    """:func:`ftetwild_tets` at ``target`` (8 runs, 5 %), in a spawned process given up after ``timeout`` s (0: none).

    fTetWild takes minutes on some meshes (session 3: two over 500 s); the row then records the timeout.
    """
    if timeout <= 0:
        return ftetwild_tets(path, size, target, tries=8, tolerance=0.05)
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import TimeoutError as FutureTimeout

    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    try:
        return pool.submit(ftetwild_tets, path, size, target, 8, 0.05).result(timeout=timeout)
    except FutureTimeout:
        raise TimeoutError(f"fTetWild over {timeout:g} s") from None
    finally:
        for proc in list(getattr(pool, "_processes", {}).values()):  # a timed-out run is killed, not awaited
            proc.kill()
        pool.shutdown(wait=False, cancel_futures=True)


def time_drop(points, tets, material, steps: int) -> dict:
    """Drop scene of the given tets (our scene builder), ``steps`` steps: ms/step, stability."""
    from nvmg_warp.export.mujoco_check import check_in_mujoco
    from nvmg_warp.mesh import boundary_faces
    from nvmg_warp.sim import SimBody

    body = SimBody(points, tets, boundary_faces(tets), material=material, name="peer")
    return check_in_mujoco(body, steps=steps)


def render(rows: list[dict], note: str) -> str:
    """Markdown table of the rows (ms/step: CPU time of the drop, wall in brackets when both are known)."""
    hdr = ("| mesh | tets / target | drop stable (inverted) | press passes | squeeze | press min tet vol | "
           "dt ms | CPU ms/step (wall) | press CPU ms/step | fTetWild tets | fTetWild CPU ms/step (wall) |")
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]

    def ms(cpu, wall):
        return f"{cpu:.1f} ({wall:.0f})" if cpu == cpu and cpu is not None else f"- ({wall:.0f})"

    for r in rows:
        if "error" in r or "tets" not in r:
            lines.append(f"| {r['mesh']} | {r.get('tets', '-')} | no: {r.get('error', '')[:50]} | | | | | | | | |")
            continue
        press = (f"{'yes' if r['press_ok'] else 'no'} | {r['squeeze']:.3f} | {r['press_min_vr']:.2f}"
                 if "press_ok" in r else "- | - | -")
        peer = (f"{r['peer_tets']} | {ms(r.get('peer_cpu_ms', float('nan')), r['peer_ms'])}"
                f"{'' if r['peer_drop_ok'] else ' (unstable)'}" if "peer_ms" in r else "- | -")
        drop = f"{'yes' if r['drop_ok'] else 'no'} ({r['drop_inverted']})" if "drop_ok" in r else "-"
        dms = ms(r.get('cpu_ms', float('nan')), r['ms']) if 'ms' in r else '-'
        pms = f"{r['press_cpu_ms']:.1f}" if "press_cpu_ms" in r else "-"
        lines.append(f"| {r['mesh']} | {r['tets']} / {r['target']} ({r['tets_err']:+.0%}) | "
                     f"{drop} | {press} | "
                     f"{r['dt_ms'] if r.get('dt_ms') is not None else '-'} | {dms} | {pms} | {peer} |")
    ok_drop = sum(bool(r.get("drop_ok")) for r in rows)
    ok_press = sum(bool(r.get("press_ok")) for r in rows)
    inv = sum(r.get("drop_inverted", 0) > 0 or r.get("press_min_vr", 1.0) <= 0 for r in rows)
    within = sum(abs(r.get("tets_err", 9)) <= 0.1 for r in rows)
    lines.append(f"\n{len(rows)} meshes: tets within 10 % {within}, drop stable {ok_drop}, press passes {ok_press}, "
                 f"a tet inverted (drop or press) {inv}; {note}.")
    return "\n".join(lines)


def render_pair(paths: list[str], pair: str) -> str:
    """Side-by-side table of the rows of two Poisson ratios (``--pair 0.3,0.45``) from logs / ``--json`` files.

    A row's variant is its ``poisson`` field (rows of ``--poisson 0.45`` alone carry no ``@nu`` suffix), its
    mesh the label up to ``@``; later files win. Per variant: drop (inverted tets, min tet volume ratio),
    press passes (inverted tets, min tet volume ratio, highest vertex under the plate above its face /
    height), squeeze, press CPU ms per step.
    """
    nu_a, nu_b = (float(x) for x in pair.split(","))
    by: dict[tuple[str, float], dict] = {}
    for r in _file_rows(paths):
        key = (r["mesh"].split("@")[0], float(r.get("poisson", 0.3)))
        by.setdefault(key, {}).update(r)  # a drop-only and a press-only row of one mesh merge
    names = sorted({k[0] for k in by if (k[0], nu_a) in by and (k[0], nu_b) in by})

    def drop(r):
        return f"{'yes' if r['drop_ok'] else 'no'} ({r['drop_inverted']}, {r['drop_min_vr']:.2f})" if "drop_ok" in r \
            else "-"

    def press(r):
        if "press_ok" not in r:
            return "- | - | -"
        return (f"{'yes' if r['press_ok'] else 'no'} ({r['press_inverted']}, {r['press_min_vr']:.2f}, "
                f"{r['above']:+.3f}) | {r['squeeze']:.3f} | {r['press_cpu_ms']:.0f}")

    hdr = (f"| mesh | tets | ν {nu_a:g}: drop (inv., min vol) | press passes (inv., min vol, above) | squeeze | "
           f"press CPU ms | ν {nu_b:g}: drop | press passes | squeeze | press CPU ms |")
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    for k in names:
        a, b = by[(k, nu_a)], by[(k, nu_b)]
        lines.append(f"| {k} | {a.get('tets', '-')} | {drop(a)} | {press(a)} | {drop(b)} | {press(b)} |")

    def summary(nu):
        rs = [by[(k, nu)] for k in names]
        d = [r for r in rs if "drop_ok" in r]
        q = [r for r in rs if "press_ok" in r]
        inv = sum(r.get("drop_inverted", 0) > 0 or r.get("press_inverted", 0) > 0 for r in rs)
        return (f"ν {nu:g}: drop stable {sum(r['drop_ok'] for r in d)}/{len(d)}, press passes "
                f"{sum(r['press_ok'] for r in q)}/{len(q)}, a tet inverted (drop or press) {inv}")

    lines.append(f"\n{len(names)} meshes. {summary(nu_a)}. {summary(nu_b)}.")
    return "\n".join(lines)


def read_rows(paths: list[str]) -> list[dict]:
    """Rows from ``--json`` files or from the logs (one JSON row per line), later duplicates win."""
    rows = {r["mesh"]: r for r in _file_rows(paths)}
    return [rows[k] for k in sorted(rows)]


def _file_rows(paths: list[str]) -> list[dict]:
    """Every row of ``--json`` files (a list or one row) or logs (one JSON row per line), in file order."""
    out: list[dict] = []
    for p in paths:
        text = Path(p).read_text()
        try:
            found = json.loads(text)
        except json.JSONDecodeError:
            found = [json.loads(line) for line in text.splitlines() if line.startswith("{")]
        out.extend(found if isinstance(found, list) else [found])
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target-tets", type=int, default=3000)
    ap.add_argument("--size", type=float, default=0.08, help="longest side [m]")
    ap.add_argument("--steps", type=int, default=2000, help="drop steps")
    ap.add_argument("--press", type=float, default=0.4, help="press duration [s] (0: no press)")
    ap.add_argument("--dof", default="full", choices=("full", "trilinear", "quadratic"))
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--peer", type=int, default=0, help="fTetWild beside ours for the first N meshes")
    ap.add_argument("--peer-timeout", type=float, default=0.0,
                    help="give fTetWild's tet-count search up after this many seconds a mesh (0: never)")
    ap.add_argument("--dev", action="store_true", help="also the 15 pybullet dev meshes")
    ap.add_argument("--material-model", default=None,
                    help="comma-separated svk, snh: each on the same body (default: FlexMaterial's)")
    ap.add_argument("--young", type=float, default=None, help="Young's modulus [Pa] (default FlexMaterial's)")
    ap.add_argument("--poisson", default=None,
                    help="comma-separated Poisson ratios: each on the same body (default: FlexMaterial's)")
    ap.add_argument("--bodies", default=None, help="folder caching the meshed bodies (MESH.npz)")
    ap.add_argument("--only", default=None, help="comma-separated corpus names")
    ap.add_argument("--markdown", default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--render", nargs="+", default=None, help="only print the table of these --json files / logs")
    ap.add_argument("--pair", default=None,
                    help="--render: two Poisson ratios side by side, e.g. 0.3,0.45 (rows by their poisson field)")
    args = ap.parse_args()
    if args.render and args.pair:
        print(render_pair(args.render, args.pair))
        return 0
    if args.render:
        print(render(read_rows(args.render), f"size {args.size} m, {args.steps} drop steps, dof {args.dof}"))
        return 0

    import numpy as np
    from corpus import load_corpus

    from nvmg_warp.export.mjcf import FlexMaterial
    from nvmg_warp.export.mujoco_check import check_in_mujoco
    from nvmg_warp.export.physics_check import run_press
    from nvmg_warp.mesh import boundary_faces
    from nvmg_warp.pipeline import generate_sim_body
    from nvmg_warp.sim import SimBody

    base = FlexMaterial(dof=args.dof).with_(young=args.young)
    models = {"svk": 0, "snh": 1}
    chosen = args.material_model.split(",") if args.material_model else [None]
    nus = [float(x) for x in args.poisson.split(",")] if args.poisson else [None]
    variants = [(m, nu) for m in chosen for nu in nus]
    items = load_corpus(include_dev=args.dev)
    if args.only:
        items = [it for it in items if it[0] in args.only.split(",")]
    items = items[args.start: args.limit]
    rows = []
    for i, ((name, path), (model, nu)) in enumerate((it, v) for it in items for v in variants):
        mat = base if model is None else base.with_(elastic3d=models[model])
        mat = mat.with_(poisson=nu)
        label = (name + ("" if model in (None, chosen[0]) else f"@{model}")
                 + ("" if nu in (None, nus[0]) else f"@nu{nu:g}"))
        first = (model, nu) == variants[0]
        row = {"mesh": label, "target": args.target_tets, "elastic3d": mat.material_model, "young": mat.young,
               "poisson": mat.poisson}
        try:
            t0 = time.perf_counter()
            cache = Path(args.bodies) / f"{name}.npz" if args.bodies else None
            if cache is not None and cache.exists():
                z = np.load(cache)
                body = SimBody(z["points"], z["tets"], boundary_faces(z["tets"]), material=mat, name=name)
            else:
                body = generate_sim_body(path, target_tets=args.target_tets, size=args.size, device="cpu",
                                         check=False, material=mat, name=name)
                if cache is not None:
                    cache.parent.mkdir(parents=True, exist_ok=True)
                    np.savez(cache, points=body.points, tets=body.tets)
            row["gen_s"] = time.perf_counter() - t0
            row["tets"] = body.tet_count
            row["tets_err"] = (body.tet_count - args.target_tets) / args.target_tets
            peer = None
            if i < args.peer * len(variants) and first:
                try:
                    # at our body's tet count (time per step is linear in it), within 5 %
                    pp, pt = peer_tets(path, args.size, body.tet_count, args.peer_timeout)
                    peer = (pp, pt)
                    row["peer_tets"] = int(len(pt))
                except Exception as exc:  # noqa: BLE001 - the peer may fail on a mesh
                    row["peer_error"] = f"{type(exc).__name__}: {exc}"[:120]
            drop = check_in_mujoco(body, steps=args.steps) if args.steps > 0 else None
            if drop is not None:
                row.update(drop_ok=bool(drop["ok"]), drop_inverted=int(drop["inverted_tets_max"]),
                           drop_min_vr=float(drop["min_volume_ratio"]), ms=float(drop["time_per_step_ms"]),
                           cpu_ms=float(drop.get("cpu_per_step_ms", float("nan"))),
                           dt_ms=None, warnings={k: v for k, v in drop["warnings"].items() if v})
            if peer is not None and drop is not None:
                pd = time_drop(peer[0], peer[1], mat, args.steps)
                row.update(peer_ms=float(pd["time_per_step_ms"]), peer_cpu_ms=float(pd.get("cpu_per_step_ms", 0.0)),
                           peer_drop_ok=bool(pd["ok"]), peer_drop_inverted=int(pd["inverted_tets_max"]))
                # time ours again right after the peer: the machine's load drifts
                row["ms_again"] = float(check_in_mujoco(body, steps=min(args.steps, 500))["time_per_step_ms"])
            if args.press > 0:
                pr = run_press(body.points, body.tets, material=mat, duration=args.press, elastic3d=mat.material_model)
                row.update(press_ok=bool(pr["passes"]), squeeze=float(pr["squeeze"]),
                           press_inverted=int(pr["inverted_tets_max"]), press_cpu_ms=float(pr["cpu_ms_per_step"]),
                           above=float(pr["above_plate_frac"]), sink=float(pr["floor_sink_frac"]),
                           press_min_vr=float(pr["min_volume_ratio"]), dt_ms=1e3 * pr["timestep_s"])
        except Exception as exc:  # noqa: BLE001 - a benchmark row records the failure
            row["error"] = f"{type(exc).__name__}: {exc}"[:200]
            traceback.print_exc()
        rows.append(row)
        print(json.dumps(row, default=str), flush=True)
    table = render(rows, f"target {args.target_tets}, size {args.size} m, {args.steps} drop steps, dof {args.dof}, "
                         f"young {base.young:g} Pa, material {args.material_model or 'default'}")
    print(table)
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Surface fit vs tet budget (issue 13): nvmg-warp beside fTetWild and TetGen at 1k, 3k, 10k, 30k tets.

Run::

    nice python benchmarks/budget_curve.py [--budgets 1000,3000,10000,30000] [--meshes N | --all]
        [--peers nvmg,ftetwild,tetgen] [--timeout 300] [--out budget.json] [--report budget.json] [--no-ls]
        [--peer-python /work/venvs/peers/bin/python]

Meshes: the real-mesh corpus of ``benchmarks/corpus.py`` (package assets and CAD parts; see
/work/notes/CORPUS.md); by default the first ``--meshes 30`` of it in a fixed order that mixes
sources (every CAD part, then the package meshes smallest first), ``--all`` for all of it.
Every input is normalised first (centred, longest bounding-box side 0.1 m) and every mesher gets the
same normalised surface:

* ours: ``generate_sim_body(surface, target_tets=N, check=False)`` (continuous cell size, within
  +-10 % of N by construction), points mapped back into the input frame;
* fTetWild (``pytetwild``, envelope 1e-3, the default stop energy): a secant sweep of the ideal edge
  length until the tet count is within ``--tolerance`` (default 15 %) of N, at most 5 runs; the run
  closest to N is kept;
* TetGen (``tetgen``, quality switch, radius-edge <= 2): the same sweep on the maximum tet volume.
  TetGen keeps every input triangle, so on a fine input its fewest tets can exceed a small budget:
  then the run is recorded as over budget.

Each peer run is a subprocess with a timeout (a crash or a hang is a recorded failure). Metrics,
float64, by this process on each output: tet count, Chamfer distance to the input
(``nvmg_warp.quality.chamfer_distance``: symmetric point-to-surface, 20k samples a side, over the
input's longest bounding-box side, buried input faces left out), worst tet (max aspect ratio,
1 = regular; min dihedral angle [deg]) and inverted tets. The table gives, per budget and peer, the
medians over the meshes that peer meshed, and ours against fTetWild mesh by mesh (median Chamfer ratio;
on how many meshes ours has the better worst tet).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

BUDGETS = (1000, 3000, 10000, 30000)
PEERS = ("nvmg", "nvmg_coarsen", "nvmg_graded", "ftetwild", "tetgen")
#: Our rows: the budget method each runs (MeshOptions.budget_method).
OURS = {"nvmg": "grid", "nvmg_coarsen": "coarsen", "nvmg_graded": "graded", "nvmg_graded_coarsen": "graded_coarsen",
        "nvmg_graded_adaptive": "graded_adaptive"}
#: ``graded_adaptive``: budget method graded with the adaptive surface of nvmg_warp.graded (flat input: coarse boundary)
GRADED_ADAPTIVE = {"flat_tol": 0.1, "surface_levels": 2}
SIZE = 0.1  # [m] longest side of the normalised input (a body of hand size: no unit warning)
SAMPLES = 20000
MAX_RUNS = 5


# --------------------------------------------------------------------------- inputs


def normalised_input(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Surface (V,3) f64 [m], (F,3) int64: duplicates merged, centred, longest bbox side SIZE."""
    from peers import load_input

    v, f = load_input(path)
    used = v[np.unique(f)]
    lo, hi = used.min(0), used.max(0)
    return (v - 0.5 * (lo + hi)) * (SIZE / float((hi - lo).max())), f


def default_meshes(n: int | None) -> list[tuple[str, str]]:
    """CAD parts first, then the package meshes by face count (cheap ones first): an interrupted
    run still covers every kind."""
    from corpus import load_corpus, read_manifest

    faces = {r["name"]: r["faces"] for r in read_manifest()}
    cad = load_corpus(kinds={"cad"})
    assets = sorted(load_corpus(kinds={"asset"}), key=lambda m: faces.get(m[0], 0))
    # spread the asset picks over the size range instead of taking only the smallest
    if n is not None and n - len(cad) < len(assets):
        k = max(n - len(cad), 0)
        idx = np.unique(np.round(np.linspace(0, len(assets) - 1, k)).astype(int)) if k else []
        assets = [assets[i] for i in idx]
    out = cad + assets
    return out if n is None else out[:n]


# --------------------------------------------------------------------------- peers (worker side)


def _sweep(run, x0: float, target: int, tol: float, exponent: float, history: list, lo: float, hi: float,
           on_best=None, deadline: float | None = None) -> dict:
    """Secant search in log space on a size knob ``x`` in [lo, hi] (tet count falls like x^-exponent).

    Stops early when the knob is at its bound and the count is still on the wrong side (a peer's
    floor: fTetWild's envelope, TetGen's kept input triangles).
    """
    tried = []
    x = float(np.clip(x0, lo, hi))
    keep = best = None
    for _ in range(MAX_RUNS):
        t = time.perf_counter()
        pts, tets = run(x)
        dt = time.perf_counter() - t
        n = len(tets)
        tried.append(dict(x=x, tets=n, wall_s=dt))
        best = min(tried, key=lambda r: abs(np.log(max(r["tets"], 1) / target)))
        if best is tried[-1]:
            keep = (pts, tets)
        if on_best is not None:  # saved after every run: a timeout still leaves the best so far
            on_best(dict(points=keep[0], tets=keep[1], tried=tried, best=best))
        if deadline is not None and time.perf_counter() + 1.5 * dt > deadline:
            break  # the next run would not finish in time
        if abs(n - target) <= tol * target:
            break
        if (x >= hi and n > target) or (x <= lo and n < target):
            break  # at the end of the knob's range and still on the wrong side: the peer's floor
        pool = [r for r in tried + history if r["tets"] > 0]
        k = exponent
        if len(pool) >= 2:
            a, b = sorted(pool, key=lambda r: abs(np.log(r["tets"] / target)))[:2]
            if a["x"] != b["x"] and a["tets"] != b["tets"]:
                k = float(np.clip(-np.log(b["tets"] / a["tets"]) / np.log(b["x"] / a["x"]), 0.3 * exponent,
                                  2 * exponent))
        x_new = float(np.clip(x * (max(n, 1) / target) ** (1.0 / k), lo, hi))
        # the count is not monotone in the knob (fTetWild): inside a bracket, bisect in log space
        above = [r["x"] for r in tried if r["tets"] > target]
        below = [r["x"] for r in tried if r["tets"] < target]
        if above and below:
            b_lo, b_hi = max(above), min(below)
            if b_lo < b_hi and not b_lo < x_new < b_hi:
                x_new = float(np.sqrt(b_lo * b_hi))
        if any(abs(np.log(x_new / r["x"])) < 1e-3 for r in tried):
            break
        x = x_new
    return dict(points=keep[0], tets=keep[1], tried=tried, best=best)


def run_ftetwild_budget(v, f, target, tol, history, threads, **kw):
    from peers import _load_ftetwild

    tet = _load_ftetwild()
    empty = np.zeros((0, 3)), np.zeros((0, 4), np.int32), np.zeros(0)

    def run(edge):
        pts, tets = tet(v.astype(np.float64), f.astype(np.uint32), True, False, 0.05, edge, 1e-3, 10.0,
                        False, threads, 80, 6, True, False, False, *empty)
        return np.asarray(pts, np.float64), np.asarray(tets, np.int64)

    if history:
        h = min(history, key=lambda r: abs(np.log(r["tets"] / target)))
        x0 = h["x"] * (h["tets"] / target) ** (1 / 3)
    else:  # regular tets of edge l have volume l^3 / (6 sqrt 2); guess half the bbox volume filled
        vol = 0.5 * float(np.prod(v.max(0) - v.min(0)))
        x0 = (vol * 6 * np.sqrt(2) / target) ** (1 / 3)
    return _sweep(run, x0, target, tol, 3.0, history, lo=SIZE / 400, hi=SIZE / 4, **kw)


def run_tetgen_budget(v, f, target, tol, history, threads, **kw):
    import tetgen

    def run(maxvol):
        tg = tetgen.TetGen(v, f.astype(np.int32))
        out = tg.tetrahedralize(quality=True, minratio=2.0, fixedvolume=True, maxvolume=maxvol, quiet=True,
                                nowarning=True)
        return np.asarray(out[0], np.float64), np.asarray(out[1], np.int64)

    if history:
        h = min(history, key=lambda r: abs(np.log(r["tets"] / target)))
        x0 = h["x"] * (h["tets"] / target)
    else:
        x0 = 0.5 * float(np.prod(v.max(0) - v.min(0))) / target
    return _sweep(run, x0, target, tol, 1.0, history, lo=1e-9 * SIZE**3, hi=0.1 * SIZE**3, **kw)


WORKERS = {"ftetwild": run_ftetwild_budget, "tetgen": run_tetgen_budget}


def worker(args) -> int:
    t0 = time.perf_counter()
    v, f = normalised_input(args.mesh)
    history = json.loads(args.history) if args.history else []

    def save(r):
        np.savez(args.result + ".tmp.npz", points=r["points"], tets=r["tets"])
        os.replace(args.result + ".tmp.npz", args.result + ".npz")
        _atomic_json(args.result, {"ok": True, "tried": r["tried"], "wall_s": r["best"]["wall_s"],
                                   "x": r["best"]["x"]})

    try:
        WORKERS[args.worker](v, f, args.budget, args.tolerance, history, args.threads, on_best=save,
                             deadline=t0 + args.deadline if args.deadline else None)
    except Exception as exc:  # recorded, not raised
        if not os.path.exists(args.result):
            _atomic_json(args.result, {"ok": False, "error": f"{type(exc).__name__}: {exc}"[:300]})
    return 0


def _atomic_json(path, obj):
    Path(path + ".tmp").write_text(json.dumps(obj))
    os.replace(path + ".tmp", path)


# --------------------------------------------------------------------------- driver side


def generate_sim_body_fn():
    try:  # after the restructure (issue 12)
        from nvmg_warp.pipeline import generate_sim_body
    except ImportError:
        from nvmg_warp.sim import generate_sim_body
    return generate_sim_body


def run_ours(v, f, target, method: str = "grid") -> dict:
    gen = generate_sim_body_fn()
    t = time.perf_counter()
    c = time.process_time()
    if method == "grid":
        body = gen((v, f), target_tets=int(target), check=False)
    elif method == "graded_adaptive":
        from nvmg_warp import graded
        from nvmg_warp.options import MeshOptions

        graded.GRADED_ADAPTIVE = GRADED_ADAPTIVE
        try:
            body = gen((v, f), MeshOptions(target_tets=int(target), budget_method="graded"), check=False)
        finally:
            graded.GRADED_ADAPTIVE = None
    else:
        from nvmg_warp.options import MeshOptions

        body = gen((v, f), MeshOptions(target_tets=int(target), budget_method=method), check=False)
    dt = time.perf_counter() - t
    cpu = time.process_time() - c
    p = np.asarray(body.points, np.float64)
    frame = np.asarray(body.meta.get("frame", np.eye(4)), np.float64)
    p = (p - frame[:3, 3]) @ np.linalg.inv(frame[:3, :3]).T  # back into the input frame
    prep = body.quality.get("preparation", {}) if isinstance(body.quality, dict) else {}
    # the sim body keeps only the largest face-connected part (topology.prepare_sim_mesh): on a multi-part
    # input the Chamfer then also counts the parts it dropped
    return dict(points=p, tets=np.asarray(body.tets, np.int64), faces=np.asarray(body.surface_faces, np.int64),
                wall_s=dt, cpu_s=cpu, dropped_tets=int(prep.get("dropped_tets", 0) or 0),
                coarsen=body.meta.get("coarsen"), fine_tets=body.meta.get("fine_tets"),
                fine_resolution=body.meta.get("fine_resolution"), budget_method=body.meta.get("budget_method"))


def run_peer(peer, mesh, target, history, args) -> dict:
    with tempfile.TemporaryDirectory() as d:
        res_path = os.path.join(d, "r.json")
        cmd = [args.peer_python or sys.executable, os.path.abspath(__file__), "--worker", peer, "--mesh", mesh,
               "--result", res_path,
               "--budget", str(target), "--tolerance", str(args.tolerance), "--threads", str(args.threads),
               "--history", json.dumps(history), "--deadline", str(0.8 * args.timeout)]
        timed_out = False
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            if not os.path.exists(res_path):
                return {"ok": False, "error": f"timeout after {args.timeout:.0f} s"}
        if not os.path.exists(res_path):
            tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:]
            return {"ok": False, "error": f"crashed (exit {proc.returncode}){': ' + tail[0][:150] if tail else ''}"}
        r = json.loads(Path(res_path).read_text())
        r["timed_out"] = timed_out  # True: the best run before the timeout
        if r.get("ok"):
            z = np.load(res_path + ".npz")
            r["points"], r["tets"] = z["points"], z["tets"]
        return r


def measure(points, tets, v, f, faces=None) -> dict:
    from peers import boundary_faces, signed_volumes

    from nvmg_warp import quality as q

    p = np.asarray(points, np.float64)
    t = np.asarray(tets, np.int64)
    if len(t) == 0:
        raise RuntimeError("no tetrahedra")
    vol = signed_volumes(p, t)
    if (vol < 0).sum() > len(vol) / 2:  # a peer with the opposite orientation convention
        t = t[:, [0, 2, 1, 3]]
        vol = -vol
    sf = boundary_faces(t) if faces is None else faces
    tar = q.tet_aspect_ratio(p, t)
    dih = q.dihedral_angles(p, t)
    return dict(tet_count=int(len(t)), inverted=int((vol <= 0).sum()),
                tet_ar_max=float(np.max(tar)), min_dihedral=float(np.min(dih)),
                chamfer=q.chamfer_distance((p, sf), (v, f), samples=SAMPLES))


def _f(x, spec=".3g"):
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    return format(x, spec)


def summarise(runs: list[dict], budgets, peers) -> str:
    lines = ["Medians over the runs within the budget (ours +-10 %, peers +-tolerance); 'meshed' counts all "
             "successful runs, 'in budget' those within it.", "",
             "| budget | peer | meshed | in budget | tets (median) | Chamfer/L (median) | max tet AR (median) | "
             "min dihedral ° (median) | inverted (sum) | wall s (median) | CPU s (median) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for n in budgets:
        for peer in peers:
            rs = [r for r in runs if r["budget"] == n and r["peer"] == peer]
            meshed = [r for r in rs if r.get("ok")]
            ok = [r for r in meshed if r.get("in_budget", True)]  # medians: runs within the budget only

            def med(k, pool=ok):
                vals = [r[k] for r in pool if r.get(k) is not None]
                return float(np.median(vals)) if vals else None

            inv = sum(r["inverted"] for r in ok) if ok else None
            lines.append(f"| {n} | {peer} | {len(meshed)}/{len(rs)} | {len(ok)} | {_f(med('tet_count'), '.0f')} | "
                         f"{_f(med('chamfer'), '.2e')} | {_f(med('tet_ar_max'), '.2f')} | "
                         f"{_f(med('min_dihedral'), '.1f')} | {_f(inv, 'd')} | {_f(med('wall_s'), '.2f')} | "
                         f"{_f(med('cpu_s'), '.2f')} |")
    lines += ["", "Ours against each peer, mesh by mesh (meshes both meshed, the peer within its budget "
              "tolerance):", "",
              "| budget | ours | vs | meshes | Chamfer ours / peer (median) | within 3× of the peer | "
              "better max tet AR | better min dihedral |", "|---|---|---|---|---|---|---|---|"]
    for n, ours, peer in [(n, o, p) for n in budgets for o in peers if o in OURS for p in peers if p != o]:
        if True:
            pairs = []
            for m in sorted({r["mesh"] for r in runs}):
                a = next((r for r in runs if r["mesh"] == m and r["budget"] == n and r["peer"] == ours), None)
                b = next((r for r in runs if r["mesh"] == m and r["budget"] == n and r["peer"] == peer), None)
                if a and b and a.get("ok") and b.get("ok") and b.get("in_budget", True):
                    pairs.append((a, b))
            if not pairs:
                lines.append(f"| {n} | {ours} | {peer} | 0 | - | - | - | - |")
                continue
            ratio = [a["chamfer"] / b["chamfer"] for a, b in pairs]
            lines.append(f"| {n} | {ours} | {peer} | {len(pairs)} | {np.median(ratio):.2f} | "
                         f"{sum(x <= 3 for x in ratio)}/{len(pairs)} | "
                         f"{sum(a['tet_ar_max'] < b['tet_ar_max'] for a, b in pairs)}/{len(pairs)} | "
                         f"{sum(a['min_dihedral'] > b['min_dihedral'] for a, b in pairs)}/{len(pairs)} |")
    return "\n".join(lines)


def per_mesh(runs: list[dict], budgets, peers) -> str:
    lines = ["| mesh | budget | " + " | ".join(peers) + " |", "|" + "---|" * (len(peers) + 2)]
    for m in sorted({r["mesh"] for r in runs}):
        for n in budgets:
            cells = []
            for p in peers:
                r = next((x for x in runs if x["mesh"] == m and x["budget"] == n and x["peer"] == p), None)
                if r is None:
                    cells.append("-")
                elif not r.get("ok"):
                    cells.append("FAIL " + r.get("error", "?")[:50].replace("|", "/"))
                else:
                    cells.append(f"T={r['tet_count']}{'' if r.get('in_budget', True) else '(!)'} "
                                 f"CD={r['chamfer']:.2e} AR={r['tet_ar_max']:.1f} dih={r['min_dihedral']:.1f}")
            lines.append(f"| {m} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _machine() -> str:
    import platform

    try:
        load = "load average %.1f %.1f %.1f" % os.getloadavg()
    except OSError:
        load = ""
    return f"{platform.machine()}, {os.cpu_count()} CPUs, {load}"


def write_json(path, meta, runs):
    out = Path(path)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps({**meta, "runs": runs}, indent=1, default=float))
    os.replace(tmp, out)


def print_report(meta, runs):
    budgets, peers = meta["budgets"], meta["peers"]
    print(f"Tet budget curve on {len(meta['meshes'])} corpus meshes (inputs normalised to a {SIZE} m box; "
          f"Chamfer over the longest bbox side; peer tolerance {meta['tolerance']:.0%}). "
          f"Machine: {meta['machine']}. Timings under load from other agents.\n")
    print(summarise(runs, budgets, peers))
    print()
    print(per_mesh(runs, budgets, peers))


def merge_reports(paths: list[str]) -> tuple[dict, list[dict]]:
    """Meta of the first file and the union of the runs (a successful run wins over a failed one)."""
    meta, by_key = None, {}
    for p in paths:
        d = json.loads(Path(p).read_text())
        meta = meta or d
        for r in d["runs"]:
            k = (r["mesh"], r["budget"], r["peer"])
            if k not in by_key or (r.get("ok") and not by_key[k].get("ok")):
                by_key[k] = r
    names = []
    for p in paths:
        names += [m for m in json.loads(Path(p).read_text())["meshes"] if m not in names]
    meshes_done = sorted({k[0] for k in by_key})
    meta = {**meta, "meshes": meshes_done or names}
    return meta, list(by_key.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("meshes_paths", nargs="*", help="surface files instead of the corpus")
    ap.add_argument("--budgets", default=",".join(map(str, BUDGETS)))
    ap.add_argument("--peers", default=",".join(PEERS))
    ap.add_argument("--meshes", type=int, default=30, help="first N corpus meshes (default 30)")
    ap.add_argument("--all", action="store_true", help="every corpus mesh")
    ap.add_argument("--tolerance", type=float, default=0.15, help="peer tet-count tolerance (default 0.15)")
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds per (peer, mesh, budget)")
    ap.add_argument("--threads", type=int, default=1, help="fTetWild threads (default 1)")
    ap.add_argument("--out", default=None, help="write every run as JSON here (updated as it goes)")
    ap.add_argument("--report", default=None,
                    help="only print the tables of earlier --out JSON files (comma list: merged)")
    ap.add_argument("--reverse", action="store_true",
                    help="meshes in reverse order (a second process from the other end, merged with --report)")
    ap.add_argument("--start", type=int, default=0,
                    help="begin at the K-th mesh of the list (wrapping round): a second process from the middle")
    ap.add_argument("--count", type=int, default=0, help="only this many meshes from --start")
    ap.add_argument("--resume", default=None,
                    help="earlier --out JSON: keep its runs, run only what is missing")
    ap.add_argument("--redo", default="", help="with --resume: peers to run again (all their runs)")
    ap.add_argument("--retry-failed", action="store_true", help="with --resume: run failed runs again")
    ap.add_argument("--no-ls", action="store_true",
                    help="ours without the close fit's least-squares stage (targets.fit_surface(ls=None)): the "
                         "mesher before it, for a before/after curve")
    ap.add_argument("--peer-python", default=os.environ.get("NVMG_PEER_PYTHON"),
                    help="interpreter of the peer workers (a venv with numpy, trimesh, pytetwild, tetgen: "
                         "python3 -m venv /work/venvs/peers && pip install pytetwild tetgen trimesh); default "
                         "$NVMG_PEER_PYTHON, else this one")
    ap.add_argument("--worker", choices=list(WORKERS), help=argparse.SUPPRESS)
    ap.add_argument("--mesh", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    ap.add_argument("--budget", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--history", default="", help=argparse.SUPPRESS)
    ap.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    if args.report:
        d, runs = merge_reports(args.report.split(","))
        print_report(d, runs)
        return 0
    import warp as wp

    wp.config.quiet = True
    if args.no_ls:
        from nvmg_warp import targets

        targets.fit_surface.__kwdefaults__["ls"] = None  # what the pipeline's fit_surface call then gets
    budgets = [int(x) for x in args.budgets.split(",")]
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    meshes = [(Path(p).stem, p) for p in args.meshes_paths] or default_meshes(None if args.all else args.meshes)
    if args.reverse:
        meshes = meshes[::-1]
    meshes = meshes[args.start:] + meshes[:args.start]
    if args.count:
        meshes = meshes[:args.count]
    meta = dict(budgets=budgets, peers=peers, no_ls=bool(args.no_ls), tolerance=args.tolerance, machine=_machine(),
                meshes=[m[0] for m in meshes], timeout_s=args.timeout)
    runs: list[dict] = []
    done: dict = {}
    if args.resume and Path(args.resume).is_file():
        redo = set(args.redo.split(",")) if args.redo else set()
        for r in json.loads(Path(args.resume).read_text())["runs"]:
            if r["peer"] not in redo and (r.get("ok") or not args.retry_failed):
                done[(r["mesh"], r["budget"], r["peer"])] = r
    for name, path in meshes:
        v, f = normalised_input(path)
        history = {p: [] for p in peers}
        for n in budgets:
            for peer in peers:
                if (name, n, peer) in done:
                    row = done[(name, n, peer)]
                    history[peer] += row.get("tried", [])
                    runs.append(row)
                    continue
                row = {"mesh": name, "budget": n, "peer": peer, "ok": False}
                try:
                    if peer in OURS:
                        out = run_ours(v, f, n, OURS[peer])
                    else:
                        out = run_peer(peer, path, n, history[peer], args)
                        if not out.get("ok"):
                            raise RuntimeError(out.get("error", "failed"))
                        history[peer] += out["tried"]
                        row["tried"] = out["tried"]
                        row["timed_out"] = out.get("timed_out", False)
                    row.update(measure(out["points"], out["tets"], v, f, out.get("faces")))
                    row["wall_s"] = out["wall_s"]
                    for k in ("dropped_tets", "cpu_s", "coarsen", "fine_tets", "fine_resolution", "budget_method"):
                        if out.get(k) is not None:
                            row[k] = out[k]
                    tol = 0.10 if peer in OURS else args.tolerance
                    row["in_budget"] = abs(row["tet_count"] - n) <= tol * n + 1e-9
                    row["ok"] = True
                except Exception as exc:  # recorded; the benchmark goes on
                    row["error"] = f"{type(exc).__name__}: {exc}"[:300]
                runs.append(row)
                msg = (f"T={row['tet_count']} CD={row['chamfer']:.2e} AR={row['tet_ar_max']:.1f} "
                       f"dih={row['min_dihedral']:.1f} {row['wall_s']:.1f}s") if row["ok"] else row["error"][:100]
                print(f"{name:28s} {n:6d} {peer:9s} {msg}", file=sys.stderr, flush=True)
                if args.out:
                    meta["machine"] = _machine()
                    write_json(args.out, meta, runs)
    print_report(meta, runs)
    if args.out:
        write_json(args.out, meta, runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())

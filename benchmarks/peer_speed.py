"""Whole-process speed (issue 16 item 4): ``nvmg-warp mesh X -o D`` at 32^3 beside fTetWild, real meshes.

Run::

    nice python benchmarks/peer_speed.py [--meshes 24] [--resolution 32] [--threads 2] [--repeat 1]
                                         [--timeout 300] [--out speed.json] [--report speed.json]

Both sides are timed as whole processes from the outside (wall clock of the subprocess: interpreter
start-up, imports, reading the file, meshing, and writing the result):

* ours: ``nvmg-warp mesh X -o D --resolution 32 --quiet`` (the CLI as a user runs it, with its quality
  report and default exports);
* fTetWild: a Python process that imports ``pytetwild``, reads X with trimesh, tetrahedralizes it
  with ideal edge length = our cell size ``h = L / (resolution - 2)`` (L = longest bounding-box
  side, the same element size as ours; envelope 1e-3, default stop energy) on ``--threads``
  threads, and writes the tets with meshio (``.vtu``).

Meshes: the real-mesh corpus (``benchmarks/corpus.py``), the first ``--meshes`` of the same mixed order
as ``budget_curve.py`` (CAD parts, then package meshes across the size range). With ``--repeat K``
each process runs K times and the fastest counts (the others carry noise of a shared machine).
The table: per mesh both times and the ratio fTetWild / ours; the median ratio, the worst case
(smallest ratio) and on how many meshes ours is slower.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def nvmg_command() -> list[str]:
    exe = shutil.which("nvmg-warp") or os.path.join(os.path.dirname(sys.executable), "nvmg-warp")
    return [exe] if os.path.exists(exe) else [sys.executable, "-m", "nvmg_warp.cli"]


def _children_cpu() -> float:
    import resource

    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def time_process(cmd: list[str], timeout: float) -> dict:
    """Wall clock and CPU time (user + sys, all threads) of one child process [s]. CPU time hardly
    grows when other processes compete for the cores, so it is the figure to compare under load."""
    c0 = _children_cpu()
    t = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"ok": False, "error": f"timeout after {timeout:.0f} s", "timed_out": True, "wall_s": timeout,
                "cpu_s": _children_cpu() - c0}
    dt = time.perf_counter() - t
    cpu = _children_cpu() - c0
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:]
        return {"ok": False, "error": f"exit {proc.returncode}: {tail[0][:200] if tail else ''}", "wall_s": dt}
    return {"ok": True, "wall_s": dt, "cpu_s": cpu, "stdout": proc.stdout[-2000:]}


def ftetwild_worker(args) -> int:
    """The fTetWild process: read, tetrahedralize at our cell size, write .vtu; prints a JSON line."""
    import meshio
    from peers import _load_ftetwild, cell_size, load_input

    t0 = time.perf_counter()
    v, f = load_input(args.mesh)
    h = cell_size(v, args.resolution)
    tet = _load_ftetwild()
    empty = np.zeros((0, 3)), np.zeros((0, 4), np.int32), np.zeros(0)
    t1 = time.perf_counter()
    pts, tets = tet(v.astype(np.float64), f.astype(np.uint32), True, False, 0.05, h, 1e-3, 10.0,
                    False, args.threads, 80, 6, True, False, False, *empty)
    t2 = time.perf_counter()
    meshio.write(os.path.join(args.output, "mesh.vtu"),
                 meshio.Mesh(np.asarray(pts), [("tetra", np.asarray(tets))]))
    print(json.dumps({"tets": int(len(tets)), "mesher_s": t2 - t1, "read_s": t1 - t0,
                      "write_s": time.perf_counter() - t2}))
    return 0


def run_ours(path: str, args) -> dict:
    best = None
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as d:
            r = time_process(nvmg_command() + ["mesh", path, "-o", d, "--resolution", str(args.resolution),
                                               "--quiet", "--json"], args.timeout)
            if r.get("ok"):
                try:
                    summary = json.loads(r["stdout"].strip().splitlines()[-1])
                    r["tets"] = _find(summary, "tet_count")
                except (ValueError, IndexError):
                    pass
                r["files"] = sorted(os.listdir(d))
        r.pop("stdout", None)
        if not r.get("ok"):
            return r
        best = r if best is None or r["wall_s"] < best["wall_s"] else best
    return best


def run_ftetwild(path: str, args) -> dict:
    best = None
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as d:
            r = time_process([sys.executable, os.path.abspath(__file__), "--ftetwild-worker", "--mesh", path,
                              "--output", d, "--resolution", str(args.resolution), "--threads",
                              str(args.threads)], args.timeout)
        if r.get("ok"):
            try:
                r.update(json.loads(r["stdout"].strip().splitlines()[-1]))
            except (ValueError, IndexError):
                pass
        r.pop("stdout", None)
        if not r.get("ok"):
            return r
        best = r if best is None or r["wall_s"] < best["wall_s"] else best
    return best


def _find(d, key):
    """First value of ``key`` anywhere in a nested JSON summary."""
    if isinstance(d, dict):
        if key in d:
            return d[key]
        for v in d.values():
            x = _find(v, key)
            if x is not None:
                return x
    if isinstance(d, list):
        for v in d:
            x = _find(v, key)
            if x is not None:
                return x
    return None


def table(rows: list[dict], meta: dict) -> str:
    out = [f"Whole process, resolution {meta['resolution']} (fTetWild: edge length = our cell size, "
           f"{meta['threads']} thread(s)); best of {meta['repeat']}. Machine: {meta['machine']}. "
           f"Timed under load from other agents: absolute times are pessimistic, ratios noisy.", "",
           "| mesh | faces | ours [s] | ours CPU [s] | ours tets | fTetWild [s] | fTetWild CPU [s] | "
           "fTetWild mesher [s] | fTetWild tets | fTetWild / ours (wall) | (CPU) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    cpu_ratios = []
    ratios = []  # (fTetWild / ours, mesh, lower bound: fTetWild timed out)
    for r in rows:
        a, b = r["nvmg"], r["ftetwild"]
        b_timeout = not b.get("ok") and str(b.get("error", "")).startswith("timeout")
        ratio = None
        if a.get("ok") and (b.get("ok") or b_timeout):
            ratio = b.get("wall_s", meta.get("timeout", 300.0)) / a["wall_s"]
            ratios.append((ratio, r["mesh"], b_timeout))
        cell_a = f"{a['wall_s']:.2f}" if a.get("ok") else "FAIL " + a.get("error", "")[:40]
        cell_b = (f"{b['wall_s']:.2f}" if b.get("ok") else
                  f"> {meta.get('timeout', 300.0):.0f} (timeout)" if b_timeout else "FAIL " + b.get("error", "")[:40])
        cr = None
        if ratio is not None and a.get("cpu_s") and b.get("cpu_s"):
            cr = b["cpu_s"] / a["cpu_s"]
            cpu_ratios.append((cr, r["mesh"], b_timeout))
        out.append(f"| {r['mesh']} | {r.get('faces', '-')} | {cell_a} | {a.get('cpu_s', float('nan')):.2f} | "
                   f"{a.get('tets', '-')} | {cell_b} | {b.get('cpu_s', float('nan')):.2f} | "
                   f"{b.get('mesher_s', float('nan')):.2f} | {b.get('tets', '-')} | "
                   f"{'-' if ratio is None else ('> ' if b_timeout else '') + f'{ratio:.2f}'} | "
                   f"{'-' if cr is None else ('> ' if b_timeout else '') + f'{cr:.2f}'} |")
    ours = [r["nvmg"]["wall_s"] for r in rows if r["nvmg"].get("ok")]
    peer = [r["ftetwild"]["wall_s"] for r in rows if r["ftetwild"].get("ok")]
    out.append("")
    if ratios:
        worst = min(ratios)
        lb = sum(x[2] for x in ratios)
        out.append(f"{len(ratios)} meshes compared ({sum(r['nvmg'].get('ok', False) for r in rows)}/{len(rows)} "
                   f"ours ok, {sum(r['ftetwild'].get('ok', False) for r in rows)}/{len(rows)} fTetWild finished, "
                   f"{lb} fTetWild timeouts counted as the timeout: a lower bound of their ratio). "
                   f"Median ours {np.median(ours):.2f} s, fTetWild (finished) {np.median(peer):.2f} s; "
                   f"median ratio fTetWild/ours **{'>= ' if lb else ''}{np.median([x[0] for x in ratios]):.2f}×**, "
                   f"worst case **{worst[0]:.2f}×** ({worst[1]}); ours slower on {sum(x[0] < 1 for x in ratios)}, "
                   f"under 10× on {sum(x[0] < 10 and not x[2] for x in ratios)} (+ timeouts under 10×: "
                   f"{sum(x[0] < 10 and x[2] for x in ratios)}).")
    if cpu_ratios:
        worst = min(cpu_ratios)
        cpu_a = [r["nvmg"]["cpu_s"] for r in rows if r["nvmg"].get("cpu_s")]
        out.append(f"CPU time (user + sys of the process, all threads; {len(cpu_ratios)} meshes): median ours "
                   f"{np.median(cpu_a):.2f} s; median ratio fTetWild/ours "
                   f"**{'>= ' if any(x[2] for x in cpu_ratios) else ''}{np.median([x[0] for x in cpu_ratios]):.2f}×**, "
                   f"worst case **{worst[0]:.2f}×** ({worst[1]}); ours more CPU on "
                   f"{sum(x[0] < 1 for x in cpu_ratios)}, under 10× on {sum(x[0] < 10 for x in cpu_ratios)}.")
    return "\n".join(out)


def _machine() -> str:
    import platform

    try:
        load = "load average %.1f %.1f %.1f" % os.getloadavg()
    except OSError:
        load = ""
    return f"{platform.machine()}, {os.cpu_count()} CPUs, {load}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", help="surface files instead of the corpus")
    ap.add_argument("--meshes", type=int, default=24, help="first N corpus meshes (default 24)")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2, help="fTetWild threads (default 2: the machine's cores)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per process; the fastest counts")
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--report", default=None, help="print the table of an earlier --out JSON")
    ap.add_argument("--ftetwild-worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mesh", help=argparse.SUPPRESS)
    ap.add_argument("--output", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ftetwild_worker:
        return ftetwild_worker(args)
    if args.report:
        d = json.loads(Path(args.report).read_text())
        print(table(d["rows"], d))
        return 0
    from budget_curve import default_meshes
    from corpus import read_manifest

    faces = {r["name"]: r["faces"] for r in read_manifest()}
    meshes = [(Path(p).stem, p) for p in args.paths] or default_meshes(args.meshes)
    meta = dict(resolution=args.resolution, threads=args.threads, repeat=args.repeat, machine=_machine(),
                timeout=args.timeout)
    rows = []
    for name, path in meshes:
        row = {"mesh": name, "faces": faces.get(name), "nvmg": run_ours(path, args),
               "ftetwild": run_ftetwild(path, args)}
        rows.append(row)
        a, b = row["nvmg"], row["ftetwild"]
        print(f"{name:28s} ours {a.get('wall_s', float('nan')):6.2f} s {'' if a.get('ok') else a.get('error')}  "
              f"fTetWild {b.get('wall_s', float('nan')):6.2f} s {'' if b.get('ok') else b.get('error')}",
              file=sys.stderr, flush=True)
        if args.out:
            meta["machine"] = _machine()
            Path(args.out).write_text(json.dumps({**meta, "rows": rows}, indent=1))
    meta["machine"] = _machine()
    print(table(rows, meta))
    if args.out:
        Path(args.out).write_text(json.dumps({**meta, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

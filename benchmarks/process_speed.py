"""The whole ``nvmg-warp mesh X -o D`` process at 32^3 on the CPU, stage by stage, beside fTetWild (issue 16, 4-5).

Run::

    nice python benchmarks/process_speed.py [--meshes 24] [--resolution 32] [--repeat 2]
                                            [--side ours|ftetwild|both] [--out run.json]
                                            [--baseline-tree DIR] [--bytecode DIR] [--mesh-args '--trim off']
    python benchmarks/process_speed.py --report before.json [after.json] [--peer ftetwild.json]
    python benchmarks/process_speed.py --memory 32,64,128 [--meshes 5]   # peak RSS per resolution

Every process is timed from the outside (``os.wait4``): wall clock, CPU time (user + system, all
threads) and peak resident memory (``ru_maxrss``). Ours is the CLI as a user runs it
(``nvmg-warp mesh X -o D --resolution 32 --quiet --device cpu``: quality report and default export
included); its stage times come from the written ``quality.json`` (``timings``), start-up is the process
wall time minus the job's own wall time (interpreter, imports, Warp initialisation, argument parsing,
exit). fTetWild is ``benchmarks/peer_speed.py``'s worker (read, tetrahedralize at our cell size on 2
threads, write .vtu). The import time is ``python -X importtime`` of the same command (the sum of the
top-level imports), measured on the first mesh.

On a shared machine the wall clock mostly measures the other jobs; CPU time does not, so the table
shows both, and three ratios fTetWild / ours: wall (under load, noisy), CPU / CPU, and a conservative
bound for a quiet 2-core machine, ``(fTetWild CPU / 2) / ours CPU``: fTetWild's wall time there is at
least half its CPU time (2 threads), ours at most its CPU time (everything serial).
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

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from peer_speed import _machine  # noqa: E402


def timed_process(cmd: list[str], timeout: float, env: dict | None = None, cwd: str | None = None) -> dict:
    """Run ``cmd``; ``{ok, wall_s, cpu_s, rss_mb, stdout, stderr[, error]}`` measured by ``os.wait4``."""
    out, err = tempfile.TemporaryFile(), tempfile.TemporaryFile()
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, cwd=cwd)
    deadline = t + timeout
    status = ru = None
    while True:
        pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        if time.perf_counter() > deadline:
            proc.kill()
            os.wait4(proc.pid, 0)
            return {"ok": False, "error": f"timeout after {timeout:.0f} s"}
        time.sleep(0.005)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    out.seek(0)
    err.seek(0)
    stdout, stderr = out.read().decode(errors="replace"), err.read().decode(errors="replace")
    r = {"ok": proc.returncode == 0, "wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime,
         "rss_mb": ru.ru_maxrss / 1024.0, "stdout": stdout, "stderr": stderr}
    if proc.returncode != 0:
        tail = (stderr or stdout).strip().splitlines()[-1:]
        r["error"] = f"exit {proc.returncode}: {tail[0][:200] if tail else ''}"
    return r


#: ``nvmg-warp`` as its entry point runs it (``nvmg_warp.cli.main``), plus the CPU time of the main
#: thread at exit written to ``$NVMG_BENCH_MAIN_CPU``: on a quiet machine with a free second core
#: (imports prefetched in a thread, Warp kernels releasing the GIL) the process takes about that long.
_ENTRY = ("import os, sys, time\nfrom nvmg_warp.cli import main\nrc = main(sys.argv[1:])\n"
          "open(os.environ['NVMG_BENCH_MAIN_CPU'], 'w').write(repr(time.thread_time()))\nsys.exit(rc)\n")


#: Extra environment of every timed process (``--tree`` / ``--bytecode`` of :func:`main`).
CHILD_ENV: dict = {}


def child_env(tree: str | None = None, bytecode: str | None = None) -> dict:
    """The environment of a timed ``nvmg-warp`` process: ``os.environ`` + :data:`CHILD_ENV`, and with ``tree``
    the package imported from that source tree (``PYTHONPATH``); with ``bytecode`` (a folder) the bytecode
    cache kept there (``PYTHONPYCACHEPREFIX``, ``PYTHONDONTWRITEBYTECODE`` dropped): a user's install has
    its ``.pyc`` files, a process run with ``PYTHONDONTWRITEBYTECODE=1`` recompiles every module it imports."""
    env = {**os.environ, **CHILD_ENV}
    if tree:
        env["PYTHONPATH"] = os.pathsep.join([str(tree)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    if bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(bytecode)
    return env


def ours_once(path: str, resolution: int, timeout: float, *, importtime: bool = False, env: dict | None = None,
              args: tuple = ()) -> dict:
    with tempfile.TemporaryDirectory() as d, tempfile.TemporaryDirectory() as scratch:
        main_cpu = os.path.join(scratch, "main_cpu")
        cmd = [sys.executable] + (["-X", "importtime"] if importtime else []) + \
              ["-c", _ENTRY, "mesh", os.path.abspath(path), "-o", d, "--resolution", str(resolution), "--quiet",
               "--device", "cpu"] + list(args)
        # (run in an empty folder: ``python -c`` puts the working directory first on sys.path, which would
        # shadow --baseline-tree's PYTHONPATH when run from a source tree)
        r = timed_process(cmd, timeout, env={**(env if env is not None else child_env()),
                                             "NVMG_BENCH_MAIN_CPU": main_cpu}, cwd=scratch)
        if os.path.exists(main_cpu):
            r["main_cpu_s"] = float(Path(main_cpu).read_text())
        if importtime:
            r["import_s"] = import_seconds(r["stderr"])
        if r["ok"]:
            reps = sorted(Path(d).glob("*.quality.json"))
            if reps:
                q = json.loads(reps[0].read_text())
                r["stages"] = dict(q.get("extra", {}).get("timings", {}))
                if "template+deform" in r["stages"]:  # the close fit builds its template inside the fit
                    r["stages"]["deform"] = r["stages"].pop("template+deform")
                r["job_s"] = float(q.get("wall_time_s", float("nan")))
                r["startup_s"] = r["wall_s"] - r["job_s"]
                r["tets"] = q.get("tet_count")
            r["files"] = sorted(os.listdir(d))
    r.pop("stdout", None)
    r.pop("stderr", None)
    return r


def import_seconds(stderr: str) -> float:
    """Sum of the cumulative times of the top-level imports in ``-X importtime`` output [s]."""
    total = 0
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        parts = line.split("|")
        name = parts[2]
        if parts[1].strip().isdigit() and name[1:2] != " ":  # top level: one leading blank only
            total += int(parts[1])
    return total / 1e6


def ftetwild_once(path: str, resolution: int, threads: int, timeout: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        r = timed_process([sys.executable, os.path.join(HERE, "peer_speed.py"), "--ftetwild-worker", "--mesh", path,
                           "--output", d, "--resolution", str(resolution), "--threads", str(threads)], timeout)
    if r.get("ok"):
        try:
            r.update(json.loads(r["stdout"].strip().splitlines()[-1]))
        except (ValueError, IndexError):
            pass
    r.pop("stdout", None)
    r.pop("stderr", None)
    return r


def best_of(runs: list[dict]) -> dict:
    """The fastest (by CPU time) successful run, with the minimum wall time of all of them."""
    ok = [r for r in runs if r.get("ok")]
    if not ok:
        return runs[-1]
    b = dict(min(ok, key=lambda r: r["cpu_s"]))
    b["wall_min_s"] = min(r["wall_s"] for r in ok)
    b["runs"] = len(ok)
    return b


def meshes(n: int | None) -> list[tuple[str, str]]:
    from budget_curve import default_meshes

    return default_meshes(n)


def _fmt(x, nd=2):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


STAGES = ("voxelize", "template", "deform", "quality")


def summary_rows(run: dict) -> list[dict]:
    return [r for r in run["rows"] if r.get("ours", {}).get("ok")]


def stage_table(runs: dict[str, dict]) -> str:
    """Median / worst over the corpus of every column, one line per run (before, after, ...)."""
    out = ["| run | meshes | import [s] | start-up [s] | " + " | ".join(f"{s} [s]" for s in STAGES) +
           " | export+rest [s] | process wall [s] | process CPU [s] | main-thread CPU [s] | peak RSS [MB] |",
           "|---|---|---|---|" + "---|" * len(STAGES) + "---|---|---|---|---|"]
    for label, run in runs.items():
        rows = summary_rows(run)
        if not rows:
            continue

        def col(f):
            xs = np.array([f(r["ours"]) for r in rows], dtype=float)
            xs = xs[np.isfinite(xs)]
            return f"{np.median(xs):.2f} / {xs.max():.2f}" if len(xs) else "-"

        def rest(o):
            st = o.get("stages", {})
            return o.get("job_s", np.nan) - sum(st.get(s, 0.0) for s in ("voxelize", "template", "deform", "quality"))

        imp = run.get("import_s")
        out.append(f"| {label} | {len(rows)} | {_fmt(imp)} | {col(lambda o: o.get('startup_s', np.nan))} | " +
                   " | ".join(col(lambda o, s=s: o.get("stages", {}).get(s, np.nan)) for s in STAGES) +
                   f" | {col(rest)} | {col(lambda o: o['wall_s'])} | {col(lambda o: o['cpu_s'])} | "
                   f"{col(lambda o: o.get('main_cpu_s', np.nan))} | {col(lambda o: o['rss_mb'])} |")
    out.append("")
    out.append("Cells: median / worst over the meshes. Stage times are wall clock inside the process "
               "(quality.json timings); 'export+rest' = job wall time - stages (reading, hashing, frame, "
               "writing the files); start-up = process wall - job wall; main-thread CPU = CPU time of the "
               "main thread at exit (the quiet-machine wall time when the second core takes the prefetched "
               "imports).")
    return "\n".join(out)


def peer_table(run: dict, peer: dict, label: str) -> str:
    prow = {}
    for r in peer["rows"]:
        if r.get("ftetwild", {}).get("ok") or r["mesh"] not in prow:
            prow[r["mesh"]] = r.get("ftetwild", {})
    out = ["| mesh | faces | ours wall [s] | ours CPU [s] | ours main-thread CPU [s] | fTetWild wall [s] | "
           "fTetWild CPU [s] | wall ratio | CPU ratio | quiet 2-core bound | quiet 2-core estimate |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    wr, cr, br, er = [], [], [], []
    for r in run["rows"]:
        a, b = r.get("ours", {}), prow.get(r["mesh"], {})
        w = b["wall_s"] / a["wall_s"] if a.get("ok") and b.get("ok") else None
        c = b["cpu_s"] / a["cpu_s"] if a.get("ok") and b.get("ok") else None
        bound = 0.5 * c if c is not None else None
        est = 0.5 * b["cpu_s"] / a["main_cpu_s"] if bound is not None and a.get("main_cpu_s") else None
        if w is not None:
            wr.append((w, r["mesh"]))
            cr.append((c, r["mesh"]))
            br.append((bound, r["mesh"]))
            if est is not None:
                er.append((est, r["mesh"]))
        out.append(f"| {r['mesh']} | {r.get('faces', '-')} | {_fmt(a.get('wall_s'))} | {_fmt(a.get('cpu_s'))} | "
                   f"{_fmt(a.get('main_cpu_s'))} | "
                   f"{_fmt(b.get('wall_s')) if b.get('ok') else 'FAIL ' + str(b.get('error', 'not run'))[:30]} | "
                   f"{_fmt(b.get('cpu_s'))} | {_fmt(w)} | {_fmt(c)} | {_fmt(bound)} | {_fmt(est)} |")
    if wr:
        out.append("")
        for name, rs in (("wall", wr), ("CPU", cr), ("quiet 2-core bound", br), ("quiet 2-core estimate", er)):
            if not rs:
                continue
            worst = min(rs)
            med = np.median([x for x, _ in rs])
            out.append(f"{label}: {len(rs)} meshes, fTetWild/ours by {name}: median **{med:.2f}x**, "
                       f"worst **{worst[0]:.2f}x** ({worst[1]}); ours slower on {sum(x < 1 for x, _ in rs)}, "
                       f"under 10x on {sum(x < 10 for x, _ in rs)}.")
    return "\n".join(out)


def paired_table(run: dict) -> str:
    """Baseline tree vs this one, mesh by mesh (``--baseline-tree``): process CPU, main-thread CPU, and ratios."""
    rows = [r for r in run["rows"] if r.get("ours", {}).get("ok") and r.get("baseline", {}).get("ok")]
    if not rows:
        return "(no paired rows)"
    out = ["| | meshes | baseline process CPU [s] median / worst | this tree | ratio median (this / baseline) | "
           "baseline main-thread CPU [s] | this tree |", "|---|---|---|---|---|---|---|"]
    b = np.array([r["baseline"]["cpu_s"] for r in rows])
    o = np.array([r["ours"]["cpu_s"] for r in rows])
    bm = np.array([r["baseline"].get("main_cpu_s", np.nan) for r in rows], dtype=float)
    om = np.array([r["ours"].get("main_cpu_s", np.nan) for r in rows], dtype=float)
    out.append(f"| paired | {len(rows)} | {np.median(b):.2f} / {b.max():.2f} | {np.median(o):.2f} / {o.max():.2f} | "
               f"{np.median(o / b):.3f} | {np.nanmedian(bm):.2f} / {np.nanmax(bm):.2f} | "
               f"{np.nanmedian(om):.2f} / {np.nanmax(om):.2f} |")
    return "\n".join(out)


def memory_table(run: dict) -> str:
    out = ["| resolution | meshes | tets (median) | peak RSS median [MB] | peak RSS max [MB] | "
           "process CPU median [s] |",
           "|---|---|---|---|---|---|"]
    by = {}
    for r in run["rows"]:
        if r.get("ours", {}).get("ok"):
            by.setdefault(r["resolution"], []).append(r["ours"])
    for res in sorted(by):
        xs = by[res]
        out.append(f"| {res} | {len(xs)} | {int(np.median([x.get('tets') or 0 for x in xs]))} | "
                   f"{np.median([x['rss_mb'] for x in xs]):.0f} | {max(x['rss_mb'] for x in xs):.0f} | "
                   f"{np.median([x['cpu_s'] for x in xs]):.2f} |")
    out.append("")
    out.append("Device memory: none (CPU runs; Warp's CPU arrays are in the host RSS).")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", help="surface files instead of the corpus")
    ap.add_argument("--meshes", type=int, default=24)
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--repeat", type=int, default=2, help="runs of ours per mesh; the lowest CPU time counts")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--side", choices=("ours", "ftetwild", "both"), default="ours")
    ap.add_argument("--memory", default=None, help="comma-separated resolutions: peak RSS per resolution")
    ap.add_argument("--out", default=None)
    ap.add_argument("--report", nargs="*", default=None, help="tables of earlier --out files (ours runs)")
    ap.add_argument("--peer", nargs="*", default=None, help="with --report: earlier --side ftetwild files (merged)")
    ap.add_argument("--baseline-tree", default=None,
                    help="a source tree (e.g. `git archive REV | tar -x -C DIR`) run alternately with this one, mesh "
                         "by mesh, under the same load: rows get a 'baseline' run beside 'ours'")
    ap.add_argument("--bytecode", default=None,
                    help="a folder for the bytecode cache of the timed processes (PYTHONPYCACHEPREFIX; "
                         "PYTHONDONTWRITEBYTECODE dropped): as an installed package runs")
    ap.add_argument("--mesh-args", default="", help="extra `nvmg-warp mesh` arguments, e.g. '--trim off'")
    args = ap.parse_args(argv)
    if args.bytecode:
        CHILD_ENV.update({k: v for k, v in child_env(bytecode=args.bytecode).items() if k == "PYTHONPYCACHEPREFIX"})
        os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
    extra = tuple(args.mesh_args.split())
    if args.report is not None:
        runs = {Path(p).stem: json.loads(Path(p).read_text()) for p in args.report}
        print(stage_table(runs))
        if args.peer:
            peers = [json.loads(Path(p).read_text()) for p in args.peer]
            peer = {"machine": peers[0].get("machine_end"), "rows": [r for p in peers for r in p["rows"]]}
            for label, run in runs.items():
                print()
                print(f"### {label} vs fTetWild ({peer.get('machine')})")
                print(peer_table(run, peer, label))
        return 0
    from corpus import read_manifest

    faces = {r["name"]: r["faces"] for r in read_manifest()}
    items = [(Path(p).stem, p) for p in args.paths] or meshes(args.meshes)
    meta = {"resolution": args.resolution, "repeat": args.repeat, "machine_start": _machine(), "rows": []}

    def save():
        meta["machine_end"] = _machine()
        if args.out:
            Path(args.out).write_text(json.dumps(meta, indent=1))

    if args.memory:
        for res in [int(x) for x in args.memory.split(",")]:
            for name, path in items:
                r = best_of([ours_once(path, res, args.timeout) for _ in range(args.repeat)])
                meta["rows"].append({"mesh": name, "resolution": res, "ours": r})
                print(f"{name:30s} {res:4d} rss {r.get('rss_mb', float('nan')):7.0f} MB cpu "
                      f"{r.get('cpu_s', float('nan')):6.2f} s {r.get('error', '')}", file=sys.stderr, flush=True)
                save()
        save()
        print(memory_table(meta))
        return 0
    if args.side in ("ours", "both") and items:
        imp = [ours_once(items[0][1], args.resolution, args.timeout, importtime=True) for _ in range(args.repeat)]
        meta["import_s"] = min(r.get("import_s", np.inf) for r in imp)
    for name, path in items:
        row = {"mesh": name, "faces": faces.get(name), "path": path}
        if args.side in ("ours", "both"):
            runs, base = [], []
            for k in range(args.repeat):
                # alternate the order, so neither tree always runs first after the other's cache misses
                order = ("ours", "baseline") if k % 2 == 0 else ("baseline", "ours")
                for which in order:
                    if which == "ours":
                        runs.append(ours_once(path, args.resolution, args.timeout, args=extra))
                    elif args.baseline_tree:
                        base.append(ours_once(path, args.resolution, args.timeout, args=extra,
                                              env=child_env(tree=args.baseline_tree)))
            row["ours"] = best_of(runs)
            if base:
                row["baseline"] = best_of(base)
        if args.side in ("ftetwild", "both"):
            row["ftetwild"] = ftetwild_once(path, args.resolution, args.threads, args.timeout)
        meta["rows"].append(row)
        msg = "  ".join(f"{k} wall {row[k].get('wall_s', np.nan):6.2f} cpu {row[k].get('cpu_s', np.nan):6.2f}"
                        f" {row[k].get('error', '')}" for k in ("ours", "baseline", "ftetwild") if k in row)
        print(f"{name:30s} {msg}", file=sys.stderr, flush=True)
        save()
    save()
    if args.side in ("ours", "both"):
        print(stage_table({"run": meta}))
        if args.baseline_tree:
            print()
            print(paired_table(meta))
    if args.side == "both":
        print(peer_table(meta, meta, "run"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Issue 16 items 1-2 on one GPU: the whole ``mesh`` of the shipped bunny at 128^3, phase by phase, and the
deformation step captured in a CUDA graph against the plain loop.

    python benchmarks/gpu_speed.py --device cuda:0 --resolution 128 --out gpu_speed.json
    python benchmarks/gpu_speed.py --device cpu --resolution 16 --out /tmp/dry.json     # dry run on the CPU

Parts (each printed as a markdown table, all of them written to ``--out`` as JSON):

1. ``mesh`` as a process: ``python -m nvmg_warp.cli mesh BUNNY -o DIR --device D --resolution R``, wall time
   from start to files on disk (imports, Warp start-up and kernel loading included), ``--process-runs`` times
   (the first may compile kernels into an empty cache).
2. The same job in this process after one warm-up run (``nvmg_warp.jobs.mesh_job``: load to files), split
   into phases by timing the library's stage functions where they are called (exclusive times: a stage
   nested in another counts once): load, voxelize, template topology (Kuhn split, peel), fit template
   (features), deform setup (host topology, upload), deform steps, final snap, float64 check, quality
   report, export, and the rest.
3. ``deform()`` of the bunny's plain template at R: the plain loop (``graph=False``: one launch per kernel
   from the host) against the device-scheduled step captured once in a CUDA graph and replayed
   (``graph=True``; on the CPU the same scheduled launches run without capture), ``--repeat`` runs each,
   best loop time, and the largest difference of their points (0 where the plain loop runs on one thread:
   the same arithmetic; float32 round-off where it runs on two CPU threads, which sum the gradient in
   another order, or on a GPU, whose atomics sum in any order).  Each part that fails leaves its error in
   the JSON and the others' figures; the exit code is then 1.

Timings are wall times of this machine; say which card and how loaded it was when you quote them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BUNNY = ROOT / "nvmg_warp" / "assets" / "meshes" / "bunny.obj"


class Phases:
    """Exclusive wall time per phase, by wrapping library functions wherever a module holds them."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self.deform: list[dict] = []
        self._stack: list[float] = []
        self._patched: list[tuple[object, str, object]] = []

    def wrap(self, module, attr: str, phase: str) -> None:
        orig = getattr(module, attr)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            self._stack.append(0.0)
            try:
                out = orig(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - t0
                child = self._stack.pop()
                self.seconds[phase] += elapsed - child
                self.calls[phase] += 1
                if self._stack:
                    self._stack[-1] += elapsed
            if phase == "deform (rest)":  # split the deform call by its own clocks
                rec = {k: float(getattr(out, k, 0.0)) for k in ("setup_seconds", "loop_seconds", "snap_seconds",
                                                                 "check_seconds", "seconds")}
                rec["graph"] = getattr(out, "graph", "?")
                rec["steps"] = len(getattr(out, "history", [])) or None
                self.deform.append(rec)
                for key, name in (("setup_seconds", "deform setup (host topology, upload)"),
                                  ("loop_seconds", "deform steps"), ("snap_seconds", "final snap"),
                                  ("check_seconds", "float64 check")):
                    self.seconds[name] += rec[key]
                    self.seconds[phase] -= rec[key]
            return out

        for mod in list(sys.modules.values()):  # every module that imported the function by name
            if getattr(mod, "__name__", "").startswith("nvmg_warp") and getattr(mod, attr, None) is orig:
                self._patched.append((mod, attr, orig))
                setattr(mod, attr, timed)

    def restore(self) -> None:
        for mod, attr, orig in reversed(self._patched):
            setattr(mod, attr, orig)
        self._patched.clear()


def process_runs(device: str, resolution: int, runs: int) -> list[dict]:
    """Wall time of ``nvmg-warp mesh`` as a fresh process, load to files."""
    out = []
    for i in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "nvmg_warp.cli", "mesh", str(BUNNY), "-o", tmp, "--device", device,
                   "--resolution", str(resolution), "--json", "--force"]
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
            wall = time.perf_counter() - t0
            files = sorted(f.name for f in Path(tmp).iterdir())
        rec = {"run": i + 1, "wall_s": wall, "rc": p.returncode, "files": files}
        if p.returncode != 0:
            rec["stderr"] = p.stderr[-2000:]
        out.append(rec)
    return out


def in_process(device: str, resolution: int) -> dict:
    """One warm-up job, then the timed job with its phases."""
    from nvmg_warp import jobs, optim, pipeline, quality, targets, tetra, voxelize
    from nvmg_warp.export import bundle
    from nvmg_warp.options import MeshOptions

    opts = MeshOptions(resolution=resolution, device=device, force=True)
    with tempfile.TemporaryDirectory() as tmp:
        jobs.mesh_job(BUNNY, tmp, opts)  # kernels compiled/loaded, caches warm
    ph = Phases()
    for mod, attr, phase in ((pipeline, "load_source", "load"), (voxelize, "voxelize_mesh", "voxelize"),
                             (tetra, "voxels_to_tets", "template topology"),
                             (tetra, "peel_template", "template topology"),
                             (targets, "fit_template", "fit template (features)"),
                             (optim, "deform", "deform (rest)"), (quality, "quality_report", "quality report"),
                             (bundle, "write_mesh_outputs", "export")):
        ph.wrap(mod, attr, phase)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            summary = jobs.mesh_job(BUNNY, tmp, opts)
            total = time.perf_counter() - t0
    finally:
        ph.restore()
    phases = dict(ph.seconds)
    phases["rest (options, frame, job record, ...)"] = total - sum(phases.values())
    return {"total_s": total, "phases_s": phases, "calls": dict(ph.calls), "deform_calls": ph.deform,
            "tet_count": summary.get("tet_count"), "inverted_tets": summary.get("inverted_tets")}


def graph_vs_plain(device: str, resolution: int, repeat: int) -> dict:
    """``deform()`` of the bunny's plain template: plain loop vs the captured (scheduled) step."""
    import warp as wp

    from nvmg_warp.closest import SurfaceClosestPoint
    from nvmg_warp.config import DeformConfig
    from nvmg_warp.optim import deform
    from nvmg_warp.pipeline import load_source
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import voxelize_mesh

    v, f = load_source(BUNNY).surface
    v = np.asarray(v, dtype=np.float64)
    v = v - 0.5 * (v.min(axis=0) + v.max(axis=0))  # the pipeline's local frame
    grid = voxelize_mesh(v, f, resolution=resolution)
    t0 = time.perf_counter()
    tpl = voxels_to_tets(grid)
    topo = time.perf_counter() - t0
    cp = SurfaceClosestPoint(v, f, device=device)
    cfg = DeformConfig()
    rows = {}
    points = {}
    for graph in (False, True):
        deform(tpl, cp, config=cfg.replace(steps=3), device=device, graph=graph)  # compile / capture once
        best = None
        for _ in range(repeat):
            wp.synchronize()
            res = deform(tpl, cp, config=cfg, device=device, graph=graph)
            if best is None or res.loop_seconds < best.loop_seconds:
                best = res
        points[graph] = best.points
        rows["graph" if graph else "plain"] = {
            "mode": best.graph, "loop_s": best.loop_seconds, "step_ms": 1e3 * best.loop_seconds / cfg.steps,
            "setup_s": best.setup_seconds, "check_s": best.check_seconds, "deform_s": best.seconds,
            "min_det_ratio": best.min_det_ratio}
    return {"steps": cfg.steps, "V": int(len(tpl.mesh.points)), "T": int(len(tpl.mesh.tets)),
            "template_topology_s": topo, "runs": rows,
            "max_point_diff": float(np.abs(points[True] - points[False]).max()),
            "speedup": rows["plain"]["loop_s"] / rows["graph"]["loop_s"]}


def device_name(device: str) -> str:
    if not str(device).startswith("cuda"):
        import platform

        return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    import warp as wp

    return wp.get_device(device).name


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--process-runs", type=int, default=2, help="fresh `mesh` processes (the first may compile)")
    ap.add_argument("--repeat", type=int, default=3, help="deform() runs per loop kind (best kept)")
    ap.add_argument("--out", default="gpu_speed.json", help="JSON with every figure")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.log_level = 30
    wp.init()
    res = {"device": args.device, "card": device_name(args.device), "resolution": args.resolution,
           "warp": wp.__version__, "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
           "loadavg": os.getloadavg()}
    for key, fn in (("process", lambda: process_runs(args.device, args.resolution, args.process_runs)),
                    ("in_process", lambda: in_process(args.device, args.resolution)),
                    ("graph", lambda: graph_vs_plain(args.device, args.resolution, args.repeat))):
        try:  # one part failing still leaves the others' figures (and the error) in the JSON
            res[key] = fn()
        except Exception as exc:  # noqa: BLE001 - reported, not hidden
            import traceback

            res[key] = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()[-4000:]}
            print(f"{key}: FAILED {type(exc).__name__}: {exc}", file=sys.stderr)
        Path(args.out).write_text(json.dumps(res, indent=1, default=str))
    if any("error" in res[k] for k in ("process", "in_process", "graph") if isinstance(res[k], dict)):
        print(json.dumps({k: res[k].get("error") for k in ("process", "in_process", "graph")
                          if isinstance(res[k], dict)}, indent=1))
        return 1

    r, d = args.resolution, res["card"]
    print(f"### `mesh` of the bunny at {r}^3 on {args.device} ({d})\n")
    print("| run | process wall [s] | rc | files |")
    print("|---|---|---|---|")
    for p in res["process"]:
        print(f"| {p['run']} | {p['wall_s']:.2f} | {p['rc']} | {len(p['files'])} |")
    ip = res["in_process"]
    print(f"\nIn this process after a warm-up job: {ip['total_s']:.3f} s load to files, "
          f"{ip['tet_count']} tets, {ip['inverted_tets']} inverted.\n")
    print("| phase | s | share |")
    print("|---|---|---|")
    for k, v in sorted(ip["phases_s"].items(), key=lambda kv: -kv[1]):
        print(f"| {k} | {v:.3f} | {100 * v / ip['total_s']:.0f} % |")
    for i, dc in enumerate(ip["deform_calls"]):
        print(f"\ndeform call {i + 1}: mode {dc['graph']}, setup {dc['setup_seconds']:.3f} s, steps "
              f"{dc['loop_seconds']:.3f} s, snap {dc['snap_seconds']:.3f} s, check {dc['check_seconds']:.3f} s")
    g = res["graph"]
    print(f"\n### deform() of the plain template ({g['V']} vertices, {g['T']} tets, {g['steps']} steps); "
          f"template topology on the host {g['template_topology_s']:.3f} s\n")
    print("| loop | mode | steps [s] | per step [ms] | setup [s] | float64 check [s] | whole deform [s] |")
    print("|---|---|---|---|---|---|---|")
    for k, row in g["runs"].items():
        print(f"| {k} | {row['mode']} | {row['loop_s']:.4f} | {row['step_ms']:.3f} | {row['setup_s']:.3f} | "
              f"{row['check_s']:.3f} | {row['deform_s']:.3f} |")
    print(f"\ngraph vs plain: {g['speedup']:.2f}x on the steps; largest point difference {g['max_point_diff']:.2e}")
    Path(args.out).write_text(json.dumps(res, indent=1, default=str))
    print(f"\nwrote {args.out}")
    bad = [p for p in res["process"] if p["rc"] != 0]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

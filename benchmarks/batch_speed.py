"""Issue 16 goal 2: batched meshing, shapes per minute at 32^3 for several batch sizes, with memory.

    python benchmarks/batch_speed.py --device cuda:0 --out batch_speed.json                 # B = 1 16 64 256
    python benchmarks/batch_speed.py --device cpu --resolution 16 --batches 1 4 --single 2   # CPU dry run

Each batch size runs in its own child process (so peak host RSS and Warp's device memory-pool high-water
mark are those of that batch alone): a warm-up batch of 2 shapes (kernels compiled/loaded, the graph path
exercised), then ``--repeat`` timed ``nvmg_warp.batch.mesh_surfaces_batch`` calls on B distinct procedural
shapes (unions of trimesh primitives, random proportions and rotations; made before the clock starts), the
plain deformation (``fit=False``) without the quality report.  Shapes per minute = 60 B / wall of the whole
call (host voxelization, template topology and BVH of every shape, the batched deformation, read-back,
float64 check, mesh assembly).  The same child checks the batch against meshing alone: the first shapes'
points against ``nvmg_warp.optim.deform`` of the same template on the same device (largest difference in
cells; 0 on the CPU, float32 round-off on a GPU), and counts inverted tets (float64) over every shape.
With ``--workers W`` each batch is also timed with the templates and their host topology built in W
worker processes (``mesh_surfaces_batch(workers=W)``; the same meshes).
``--files N`` runs ``mesh DIR`` end to end on N OBJ files (read, batched meshing, quality report, export:
``nvmg_warp.batch.mesh_files_batch``, what the CLI would call) against ``jobs.run_batch`` on a few of them.
``--single N`` also times N shapes one at a time through ``nvmg_warp.pipeline.mesh_surface(fit=False,
quality=False)``, the path a one-shape-per-call ``mesh`` takes.

Needs only warp-lang, numpy and trimesh (no torch, no MuJoCo, no files outside the repo).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _kernels_from_checkout() -> None:
    """``nvmg_warp.kernels`` is the checkout's ``kernels/`` (pyproject's package-dir): map it when not installed."""
    import importlib.util

    try:
        import nvmg_warp.kernels  # noqa: F401  (installed, or an editable install)
        return
    except ImportError:
        pass
    spec = importlib.util.spec_from_file_location("nvmg_warp.kernels", ROOT / "kernels" / "__init__.py",
                                                  submodule_search_locations=[str(ROOT / "kernels")])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["nvmg_warp.kernels"] = mod
    spec.loader.exec_module(mod)
    import nvmg_warp

    nvmg_warp.kernels = mod


_kernels_from_checkout()


def _rotation(rng) -> np.ndarray:
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def make_shape(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A deterministic union of 1-3 overlapping trimesh primitives (any scale and rotation), (V, 3) / (F, 3)."""
    import trimesh.creation as tc

    rng = np.random.default_rng([seed, 16])
    parts = []
    for k in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(0, 6))
        if kind == 0:
            m = tc.icosphere(subdivisions=2, radius=1.0)
        elif kind == 1:
            m = tc.box(extents=(2.0, 2.0, 2.0))
        elif kind == 2:
            m = tc.capsule(height=1.5, radius=0.6)
        elif kind == 3:
            m = tc.cylinder(radius=0.8, height=2.0, sections=24)
        elif kind == 4:
            m = tc.torus(major_radius=1.0, minor_radius=0.4, major_sections=24, minor_sections=12)
        else:
            m = tc.cone(radius=1.0, height=2.0, sections=24)
        v = np.asarray(m.vertices, dtype=np.float64) * rng.uniform(0.35, 1.0, 3)
        v = v @ _rotation(rng).T + (rng.uniform(-0.5, 0.5, 3) if k else 0.0)
        parts.append((v, np.asarray(m.faces, dtype=np.int64)))
    vs, fs, n = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return np.concatenate(vs) * rng.uniform(0.5, 2.0), np.concatenate(fs)


def _pool_high_mb(device: str) -> float | None:
    import warp as wp

    try:
        if wp.get_device(device).is_cuda and wp.is_mempool_enabled(device):
            return wp.get_mempool_used_mem_high(device) / 2**20
    except Exception:  # noqa: BLE001 - an older Warp: not reported
        return None
    return None


def _device_used_mb(device: str) -> float | None:
    import warp as wp

    try:
        d = wp.get_device(device)
        if not d.is_cuda:
            return None
        return (d.total_memory - d.free_memory) / 2**20
    except Exception:  # noqa: BLE001 - an older Warp: not reported
        return None


def child(args) -> dict:
    """One batch size: warm-up, timed runs, the same-as-alone check, memory."""
    import warp as wp

    wp.config.log_level = 30
    wp.init()
    from nvmg_warp.batch import mesh_surfaces_batch
    from nvmg_warp.closest import SurfaceClosestPoint
    from nvmg_warp.config import DeformConfig
    from nvmg_warp.optim import deform
    from nvmg_warp.pipeline import _voxelize
    from nvmg_warp.surface import validate_surface
    from nvmg_warp.tetra import voxels_to_tets

    B, dev, res = args.child, args.device, args.resolution
    cfg = DeformConfig(steps=args.steps)
    modes = [0] + ([args.workers] if args.workers > 0 and B > 1 else [])
    warm = [make_shape(10_000 + i) for i in range(2)]
    for w in modes:  # kernels loaded, the worker pool spawned
        mesh_surfaces_batch(warm, resolution=res, config=cfg, device=dev, seeds=[1, 2], workers=w)
    surfaces = [make_shape(i) for i in range(B)]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    runs = []
    out = None
    for _ in range(args.repeat):
        for w in modes:
            wp.synchronize_device(dev)
            tim: dict = {}
            t0, c0 = time.perf_counter(), time.process_time()
            out = mesh_surfaces_batch(surfaces, resolution=res, config=cfg, device=dev, seeds=list(range(B)),
                                      timings=tim, workers=w)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            runs.append({"workers": w, "wall_s": wall, "cpu_s": cpu, "shapes_per_min": 60.0 * B / wall,
                         "phases_s": tim, "graph": tim.get("graph")})
    best_by = {w: min((r for r in runs if r["workers"] == w), key=lambda r: r["wall_s"]) for w in modes}
    best = min(best_by.values(), key=lambda r: r["wall_s"])
    # inverted tets (float64, input frame) over every shape, and the batch against one at a time
    inverted = 0
    tets = verts = 0
    for r in out:
        p, t = r.mesh.points, r.mesh.tets
        a = p[t[:, 0]]
        d = np.einsum("ij,ij->i", p[t[:, 1]] - a, np.cross(p[t[:, 2]] - a, p[t[:, 3]] - a))
        inverted += int((d <= 0).sum())
        tets += len(t)
        verts += len(p)
    diffs = []
    for b in range(min(B, args.check)):
        v, f = validate_surface(*surfaces[b])  # what mesh_surface does to shape b, then deform() alone
        used = v[np.unique(f)]
        off = 0.5 * (used.min(0) + used.max(0))
        tpl = voxels_to_tets(_voxelize(v - off, f, resolution=res, pitch=None, padding=1, device=dev))
        alone = deform(tpl, SurfaceClosestPoint(v - off, f, device=dev), config=cfg, device=dev, seed=b, threads=1)
        diffs.append(float(np.abs((out[b].mesh.points - off) - alone.points).max() / tpl.cell_size))
    card = wp.get_device(dev).name if wp.get_device(dev).is_cuda else "cpu"
    heavy = sorted(m for m in ("torch", "mujoco") if m in sys.modules)  # none expected on this path
    return {"B": B, "best_by_workers": {str(w): r for w, r in best_by.items()}, "device": dev, "card": card,
            "warp": wp.__version__, "heavy_imports": heavy, "resolution": res, "steps": cfg.steps, "runs": runs,
            "best": best,
            "tets_total": tets, "vertices_total": verts, "tets_per_shape": tets / B, "inverted_tets": inverted,
            "max_diff_vs_alone_cells": max(diffs) if diffs else None, "checked_shapes": len(diffs),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "rss_before_runs_mb": rss0,
            "device_pool_high_mb": _pool_high_mb(dev), "device_used_mb": _device_used_mb(dev)}


def single(args) -> dict:
    """``--single N`` shapes one at a time through ``mesh_surface(fit=False, quality=False)`` (after a warm-up)."""
    import warp as wp

    wp.config.log_level = 30
    wp.init()
    from nvmg_warp.config import DeformConfig
    from nvmg_warp.pipeline import mesh_surface

    cfg = DeformConfig(steps=args.steps)
    dev, res = args.device, args.resolution
    mesh_surface(*make_shape(10_000), resolution=res, config=cfg, device=dev, fit=False, quality=False)
    surfaces = [make_shape(i) for i in range(args.single)]
    wp.synchronize_device(dev)
    t0, c0 = time.perf_counter(), time.process_time()
    for i, (v, f) in enumerate(surfaces):
        mesh_surface(v, f, resolution=res, config=cfg, device=dev, seed=i, fit=False, quality=False)
    wp.synchronize_device(dev)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"N": args.single, "wall_s": wall, "cpu_s": cpu, "shapes_per_min": 60.0 * args.single / wall,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "device_pool_high_mb": _pool_high_mb(dev)}


def _write_obj(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def files_child(args) -> dict:
    """``mesh DIR`` end to end (read, batched meshing, quality report, export): batched vs ``run_batch``."""
    import dataclasses
    import tempfile

    import warp as wp

    wp.config.log_level = 30
    wp.init()
    from nvmg_warp.batch import mesh_files_batch
    from nvmg_warp.jobs import run_batch
    from nvmg_warp.options import MeshOptions

    dev, res, n = args.device, args.resolution, args.files
    base = MeshOptions(resolution=res, device=dev, fit=False, force=True)
    opts = dataclasses.replace(base, deform=base.deform.replace(steps=args.steps))
    out: dict = {"N": n, "batch_size": args.files_batch, "workers": args.workers}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "in").mkdir()
        files = []
        for i in range(n + 2):
            files.append(tmp / "in" / f"shape{i:05d}.obj")
            _write_obj(files[-1], *make_shape(20_000 + i))
        warm, files = files[:2], files[2:]
        mesh_files_batch(warm, tmp / "warm", opts, batch_size=2, workers=args.workers, require_cuda=False)
        t0, c0 = time.perf_counter(), time.process_time()
        summ, fail = mesh_files_batch(files, tmp / "out", opts, batch_size=args.files_batch, workers=args.workers,
                                      require_cuda=False)
        wall = time.perf_counter() - t0
        out["batched"] = {"wall_s": wall, "cpu_s_main": time.process_time() - c0, "shapes_per_min": 60.0 * n / wall,
                          "failures": len(fail), "inverted_tets": int(sum(s.get("inverted_tets") or 0 for s in summ)),
                          "chamfer_median": float(np.median([s["chamfer"] for s in summ])) if summ else None,
                          "failure_examples": fail[:3]}
        nb = min(args.files_baseline, n)
        if nb:
            t0 = time.perf_counter()
            summ, fail = run_batch(files[:nb], tmp / "base", dataclasses.replace(opts, workers=max(args.workers, 1)))
            wall = time.perf_counter() - t0
            out["run_batch"] = {"N": nb, "wall_s": wall, "shapes_per_min": 60.0 * nb / wall, "failures": len(fail),
                                "workers": max(args.workers, 1)}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["device_pool_high_mb"] = _pool_high_mb(dev)
    out["heavy_imports"] = sorted(m for m in ("torch", "mujoco") if m in sys.modules)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    ap.add_argument("--steps", type=int, default=60, help="deformation steps (DeformConfig default 60)")
    ap.add_argument("--repeat", type=int, default=2, help="timed runs per batch size (best kept)")
    ap.add_argument("--check", type=int, default=2, help="shapes per batch compared with deform() alone")
    ap.add_argument("--workers", type=int, default=max(0, min(8, (os.cpu_count() or 1) - 2)),
                    help="also time each batch with the templates built in this many worker processes (0: no)")
    ap.add_argument("--single", type=int, default=16, help="shapes meshed one at a time as the baseline (0: skip)")
    ap.add_argument("--files", type=int, default=256, help="`mesh DIR` end to end on this many OBJ files (0: skip)")
    ap.add_argument("--files-batch", type=int, default=64, help="shapes per batch of that run")
    ap.add_argument("--files-baseline", type=int, default=32,
                    help="of those files, how many also go through jobs.run_batch (one mesh_job per file)")
    ap.add_argument("--timeout", type=float, default=480.0, help="seconds per child process")
    ap.add_argument("--out", default="batch_speed.json")
    ap.add_argument("--child", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--single-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--files-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(child(args), default=float))
        return 0
    if args.single_child:
        print("RESULT " + json.dumps(single(args), default=float))
        return 0
    if args.files_child:
        print("RESULT " + json.dumps(files_child(args), default=str))
        return 0

    env = dict(os.environ)
    env.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp_cache"))
    base = [sys.executable, str(Path(__file__).resolve()), "--device", args.device, "--resolution",
            str(args.resolution), "--steps", str(args.steps), "--repeat", str(args.repeat), "--check", str(args.check),
            "--workers", str(args.workers)]

    def run(extra):
        try:
            p = subprocess.run(base + extra, capture_output=True, text=True, env=env, timeout=args.timeout, cwd=ROOT)
        except subprocess.TimeoutExpired:
            return {"error": f"timed out after {args.timeout} s"}
        for line in p.stdout.splitlines():
            if line.startswith("RESULT "):
                return json.loads(line[7:])
        return {"error": f"rc {p.returncode}", "stderr": p.stderr[-3000:]}

    res = {"device": args.device, "resolution": args.resolution, "steps": args.steps,
           "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()), "loadavg_start": os.getloadavg(),
           "cpu_count": os.cpu_count(), "batches": []}
    if args.single:
        res["single"] = run(["--single", str(args.single), "--single-child"])
        Path(args.out).write_text(json.dumps(res, indent=1, default=str))
    for B in args.batches:
        res["batches"].append(run(["--child", str(B)]))
        if "card" in res["batches"][-1]:  # the parent never touches the device (its context would count)
            res["card"], res["warp"] = res["batches"][-1]["card"], res["batches"][-1]["warp"]
        Path(args.out).write_text(json.dumps(res, indent=1, default=str))
    if args.files:
        res["files"] = run(["--files", str(args.files), "--files-batch", str(args.files_batch), "--files-baseline",
                            str(args.files_baseline), "--files-child"])
    res["loadavg_end"] = os.getloadavg()
    Path(args.out).write_text(json.dumps(res, indent=1, default=str))

    print(f"### Batched meshing at {args.resolution}^3 on {args.device} ({res.get('card', 'cpu')}), "
          f"{args.steps} steps, plain deformation, no quality report; load {res['loadavg_start'][0]:.1f}\n")
    if args.single:
        s = res["single"]
        if "error" in s:
            print(f"one at a time: FAILED {s['error']}\n{s.get('stderr', '')}")
        else:
            print(f"one at a time (`mesh_surface(fit=False)`, {s['N']} shapes): {s['shapes_per_min']:.0f} shapes/min "
                  f"(wall {s['wall_s']:.2f} s, CPU {s['cpu_s']:.2f} s), peak RSS {s['peak_rss_mb']:.0f} MB\n")
    print("| B | workers | shapes/min | wall [s] | CPU [s] | prepare (host, per shape) [ms] | deform setup [s] | "
          "steps [s] | check [s] | results [s] | tets/shape | inverted | max diff vs alone [cells] | peak RSS [MB] | "
          "device pool peak [MB] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    bad = 0
    for r in res["batches"]:
        if "error" in r:
            print(f"| ? | FAILED {r['error']} |")
            print(r.get("stderr", ""), file=sys.stderr)
            bad += 1
            continue
        pool = r["device_pool_high_mb"]
        dd = r["max_diff_vs_alone_cells"]
        for w, b in sorted(r["best_by_workers"].items(), key=lambda kv: int(kv[0])):
            ph = b["phases_s"]
            print(f"| {r['B']} | {w} | **{b['shapes_per_min']:.0f}** | {b['wall_s']:.3f} | {b['cpu_s']:.2f} | "
                  f"{1e3 * ph['prepare'] / r['B']:.1f} | {ph['deform_setup']:.3f} | {ph['loop']:.3f} | "
                  f"{ph['check']:.3f} | {ph['results']:.3f} | {r['tets_per_shape']:.0f} | {r['inverted_tets']} | "
                  f"{'-' if dd is None else f'{dd:.1e}'} | {r['peak_rss_mb']:.0f} | "
                  f"{'-' if pool is None else f'{pool:.0f}'} |")
        bad += r["inverted_tets"] > 0
    if args.files:
        fr = res["files"]
        if "error" in fr:
            print(f"\n`mesh DIR` end to end: FAILED {fr['error']}\n{fr.get('stderr', '')}")
            bad += 1
        else:
            b = fr["batched"]
            print(f"\n`mesh DIR` end to end ({fr['N']} OBJ files: read, mesh, quality report, vtu + quality.json): "
                  f"batched ({fr['batch_size']} a batch, {fr['workers']} workers) **{b['shapes_per_min']:.0f} "
                  f"shapes/min** (wall {b['wall_s']:.1f} s, {b['failures']} failures, {b['inverted_tets']} inverted, "
                  f"Chamfer median {b['chamfer_median']})")
            if "run_batch" in fr:
                rb = fr["run_batch"]
                print(f"one `mesh_job` per file (jobs.run_batch, {rb['workers']} processes, {rb['N']} files): "
                      f"{rb['shapes_per_min']:.0f} shapes/min (wall {rb['wall_s']:.1f} s, {rb['failures']} failures)")
            bad += b["failures"] > 0 or b["inverted_tets"] > 0
    print(f"\nwrote {args.out}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Generation metrics table (paper table 1 and appendix "MMD and COV"): Vox-diffusion vs NVMG per class.

For each class: ``--n`` grids of the shipped diffusion model (or of ``--samples-npz``), their surfaces
by marching cubes on the voxels ("Vox-diffusion") and by the NVMG mesh ("NVMG"), and as a reference
row ``held-out voxels -> NVMG``: the voxel grids of *other* held-out shapes (seeds after the
reference ones) meshed by NVMG, i.e. what NVMG scores if the generator were perfect (the mesher's
ceiling; 1-NN near 50 % is the floor any method can reach). All sets are compared with the held-out
procedural meshes of the class (``nvmg_warp.metrics.shapes``: per-shape bounding box to [-1, 1]^3,
``--points`` uniform surface points). CD exact on all points (KD-trees); EMD exact on ``--emd-points``
farthest-point subsets, computed only where the metrics' minima can depend on it
(``nvmg_warp.metrics.parallel.evaluate_clouds``); ``--emd-check`` pairs per row are solved on all points
too and the subset EMD's error is printed. **EMD at fewer than 2048 points is not the paper's number**.

    python benchmarks/generation.py [--classes chair,table] [--n 100] [--points 2048] [--emd exact]
        [--emd-points 256] [--emd-check 3] [--workers 2] [--cache DIR] [--out results/generation]
        [--samples-npz FILE | --device cuda --save-samples FILE [--sample-only]]
    python benchmarks/generation.py --eval-timing [--n 100] [--workers 2]   # eval generation's defaults

``--out X`` writes ``X.md`` (the table) and ``X.json`` (numbers, settings, per-stage timings).

Cost: ``--eval-timing`` (100 vs 100 held-out chair clouds, 2048 points, 2 workers) measured on the shared
2-CPU VM at load 23.6: 673 s wall, 100 CPU-seconds in all (CD 55, EMD ~33 of which 7 075 of 19 900
entries solved, the 3 full-size check pairs the rest), i.e. about 1 minute on 2 idle cores; subset EMD
vs exact 2048-point EMD within +-7.5 % on the 9 pairs checked (mean +2.4 %). The per-stage table
printed at the end gives the rest; NVMG mesh +
sampling is ~1-2 s per grid per core, marching cubes 0.06 s. Sample on a GPU (``--device cuda
--save-samples samples.npz --sample-only``) or with the fast default sampler on the CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROWS = {"vox": "Vox-diffusion", "nvmg": "NVMG", "ceiling": "held-out voxels → NVMG",
        "meshes": "held-out meshes (floor)"}
CLASSES = ("chair", "table", "lamp", "bench", "airplane")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class Stopwatch:
    """Accumulate wall time [s] and item counts per stage."""

    def __init__(self):
        self.stages: dict[str, dict] = {}

    def add(self, stage: str, seconds: float, items: int = 0) -> None:
        s = self.stages.setdefault(stage, {"seconds": 0.0, "items": 0})
        s["seconds"] += seconds
        s["items"] += items

    def table(self) -> str:
        lines = ["| stage | wall [s] | items | s / item |", "|---|---|---|---|"]
        for k, v in self.stages.items():
            per = f"{v['seconds'] / v['items']:.4f}" if v["items"] else "-"
            lines.append(f"| {k} | {v['seconds']:.1f} | {v['items']} | {per} |")
        return "\n".join(lines)


def _grids(cat: str, args, watch: Stopwatch) -> np.ndarray:
    from nvmg_warp.metrics import shapes

    if args.samples_npz:
        g = shapes.load_sample_grids(args.samples_npz, cat)
        if len(g) < args.n:
            raise SystemExit(f"{args.samples_npz}: only {len(g)} {cat} grids, --n is {args.n}")
        return g[: args.n]
    from nvmg_warp.generate import default_weights_path

    weights = shapes.file_digest(default_weights_path())  # new weights, new samples
    cached = None if args.cache is None else (
        Path(args.cache) / f"samples-{cat}-n{args.n}-seed{args.seed}-{args.sampler}{args.steps}-{weights}.npz")
    if cached is not None and cached.is_file():
        return shapes.load_sample_grids(cached, cat)
    t = time.perf_counter()
    g = shapes.sample_grids(cat, args.n, seed=args.seed, device=args.device, batch_size=args.batch_size,
                            steps=args.steps, sampler=args.sampler)
    watch.add(f"sample (diffusion, {args.sampler} {args.steps}, {args.device})", time.perf_counter() - t, len(g))
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(cached, **{cat: g})
    return g


def _timed_matrices(fn, watch: Stopwatch, stage: str, pairs: int):
    t = time.perf_counter()
    out = fn()
    watch.add(stage, time.perf_counter() - t, pairs)
    return out


def evaluate_row(samples: np.ndarray, reference: np.ndarray, args, cache: str, watch: Stopwatch) -> dict:
    """The six metrics of one sample set (CD on all points; exact EMD on --emd-points FPS subsets, pruned)."""
    from nvmg_warp.metrics.parallel import evaluate_clouds

    s, r = len(samples), len(reference)
    pairs = s * (s - 1) // 2 + r * (r - 1) // 2 + s * r
    t = time.perf_counter()
    res = evaluate_clouds(samples, reference, emd=None if args.emd == "none" else args.emd,
                          emd_points=args.emd_points, emd_check=args.emd_check, seed=args.seed, workers=args.workers,
                          cache_dir=cache, device=args.device)
    watch.add(f"metrics (CD {args.points} pts KD-tree + EMD-{args.emd} {args.emd_points} pts)",
              time.perf_counter() - t, pairs)
    d = res.to_dict()
    d["emd_pairs"] = res.meta.get("emd_pairs")
    d["emd_check"] = res.meta.get("emd_check")
    return d


def run_class(cat: str, args, cache: str, watch: Stopwatch) -> dict:
    from nvmg_warp.metrics import shapes

    out: dict = {}
    # the ceiling and floor rows use held-out shapes only: sample the model only for the rows that need it
    grids = _grids(cat, args, watch) if {"vox", "nvmg"} & set(args.rows) else None
    refs_n = args.n
    kw = {"points": args.points, "seed": args.seed, "workers": args.workers, "cache_dir": cache}
    t = time.perf_counter()
    reference = shapes.reference_clouds(cat, refs_n, **kw)
    watch.add("reference clouds (procedural mesh + sampling)", time.perf_counter() - t, refs_n)
    for row in args.rows:
        t = time.perf_counter()
        if row in ("vox", "nvmg"):
            clouds, failed = shapes.grid_clouds(grids, row, device=args.mesh_device, closest=args.closest, **kw)
            watch.add("NVMG mesh + sampling" if row == "nvmg" else "marching cubes + sampling",
                      time.perf_counter() - t, len(grids))
        elif row == "ceiling":
            held = shapes.reference_grids(cat, refs_n, start=refs_n)
            clouds, failed = shapes.grid_clouds(held, "nvmg", device=args.mesh_device, closest=args.closest, **kw)
            watch.add("held-out grids + NVMG mesh + sampling", time.perf_counter() - t, refs_n)
        else:
            clouds, failed = shapes.reference_clouds(cat, refs_n, start=refs_n, **kw), {}
            watch.add("reference clouds (procedural mesh + sampling)", time.perf_counter() - t, refs_n)
        d = evaluate_row(clouds, reference, args, cache, watch)
        d.update(n=len(clouds), references=refs_n, failed=len(failed))
        if failed:
            d["failures"] = {str(k): v for k, v in list(failed.items())[:10]}
        out[row] = d
        _log(f"{cat} {ROWS[row]}: " + ", ".join(f"{k} {v:.4g}" for k, v in d.items()
                                                   if isinstance(v, float)))
    return out


def _f(x, scale=1.0, spec=".2f"):
    return "-" if x is None else format(scale * x, spec)


def markdown(results: dict, args) -> str:
    kinds = {d.get("emd") for rows in results.values() for d in rows.values()} - {None}
    emd = "no EMD" if args.emd == "none" else "; ".join(sorted(kinds)) + (
        "" if args.emd_points >= args.points else f" (not comparable with {args.points}-point EMD)")
    head = (f"n = {args.n} samples per class vs {args.n} held-out procedural meshes, {args.points} surface points "
            f"each, per-shape bounding box to [-1, 1]^3; NVMG with {args.closest} closest points; "
            f"CD on all points (KD-tree, exact), {emd}. "
            f"1-NN [%] (50 ideal), MMD-CD x 10^3, MMD-EMD x 10^2, COV [%].")
    lines = [head, "", "| class | method | 1-NN-CD | 1-NN-EMD | MMD-CD | MMD-EMD | COV-CD | COV-EMD | n | points |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for cat, rows in results.items():
        for row, d in rows.items():
            n = f"{d['n']}" + (f" ({d['failed']} failed)" if d["failed"] else "")
            lines.append(f"| {cat} | {ROWS[row]} | {_f(d['1nn_cd'])} | {_f(d['1nn_emd'])} | "
                         f"{_f(d['mmd_cd'], 1e3, '.3f')} | {_f(d['mmd_emd'], 1e2, '.3f')} | {_f(d['cov_cd'])} | "
                         f"{_f(d['cov_emd'])} | {n} | {args.points} |")
    return "\n".join(lines)


def _cpu_seconds() -> float:
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def eval_timing(args) -> int:
    """`eval generation` defaults (evaluate_generation) on 100 vs 100 clouds: wall, CPU, EMD error."""
    from nvmg_warp.metrics.generation import evaluate_generation

    n = args.n
    if args.clouds:  # the same clouds made elsewhere (a machine without the procedural-shape libraries)
        with np.load(args.clouds) as z:
            a, b = z["a"][:n], z["b"][:n]
    else:
        from nvmg_warp.metrics import shapes

        cache = args.cache or tempfile.mkdtemp(prefix="nvmg-eval-timing-")
        a = shapes.reference_clouds("chair", n, points=args.points, workers=args.workers, cache_dir=cache)
        b = shapes.reference_clouds("chair", n, start=n, points=args.points, workers=args.workers, cache_dir=cache)
    stages: dict = {}

    def progress(stage, done, total):
        now = (time.perf_counter(), _cpu_seconds())
        stages.setdefault(stage, [now, now])[1] = now

    t0, c0 = time.perf_counter(), _cpu_seconds()
    res = evaluate_generation(a, b, workers=args.workers, emd_check=args.emd_check, progress=progress)
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    m = res.meta
    print(f"eval generation defaults, {n} vs {n} held-out chair clouds ({args.points} points), "
          f"{args.workers} workers, {os.cpu_count()} CPUs (load average at start "
          f"{os.getloadavg()[0]:.1f}):")
    print(f"wall {wall:.1f} s, CPU {cpu:.1f} s (all processes)")
    for k, ((w0, c_0), (w1, c_1)) in stages.items():
        print(f"  {k}: wall {w1 - w0:.1f} s, CPU {c_1 - c_0:.1f} s")
    print("EMD:", m["emd_kind"], "-", m.get("emd_pairs"))
    if m.get("emd_check"):
        e = m["emd_check"]
        print(f"subset EMD vs exact EMD at {e['full_points']} points on {e['pairs']} nearest pairs: mean relative "
              f"error {100 * e['mean_rel_error']:+.1f} %, max |error| {100 * e['max_abs_rel_error']:.1f} % "
              f"({e['seconds_per_full_pair']:.1f} s per full pair)")
    print(json.dumps(res.to_dict()))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--classes", default=",".join(CLASSES), help="comma list (default: all five)")
    ap.add_argument("--n", type=int, default=100, help="samples per class = held-out references (default 100)")
    ap.add_argument("--points", type=int, default=2048, help="surface points per shape for CD (default 2048)")
    ap.add_argument("--emd", choices=("exact", "approx", "none"), default="exact",
                    help="exact (scipy Hungarian, CPU processes) or approx (Sinkhorn lower bound, torch; "
                         "use with --device cuda) or none")
    ap.add_argument("--emd-points", type=int, default=256,
                    help="points per shape for the EMD (seeded farthest-point subset; default 256; EMD at fewer "
                         "points than 2048 differs from the paper's: --emd-check measures by how much)")
    ap.add_argument("--emd-check", type=int, default=3,
                    help="pairs per row also solved at all points, to print the subset EMD's error (default 3)")
    ap.add_argument("--eval-timing", action="store_true",
                    help="only time `eval generation`'s defaults on 100 vs 100 held-out chair clouds (2048 "
                         "points), wall and CPU seconds, and the subset EMD's error against the full EMD")
    ap.add_argument("--clouds", default=None,
                    help="--eval-timing: .npz with arrays a, b (K, N, 3) instead of the held-out chairs")
    ap.add_argument("--rows", default="vox,nvmg,ceiling",
                    help=f"rows per class, comma list of {','.join(ROWS)} (default vox,nvmg,ceiling)")
    ap.add_argument("--samples-npz", default=None,
                    help="evaluate these grids (one (K,32,32,32) bool array per class, named by the class) "
                         "instead of sampling")
    ap.add_argument("--save-samples", default=None, help="write the sampled grids here (.npz, per class)")
    ap.add_argument("--sample-only", action="store_true", help="stop after sampling (with --save-samples)")
    ap.add_argument("--device", default="cpu", help="torch device for sampling and approximate EMD")
    ap.add_argument("--mesh-device", default="cpu", help="Warp device of the NVMG mesher (default cpu)")
    ap.add_argument("--batch-size", type=int, default=16, help="grids denoised together")
    ap.add_argument("--sampler", choices=("dpm", "ddim", "ddpm"), default="dpm",
                    help="sampler of generate_voxels (default dpm: DPM-Solver++ from the data prior)")
    ap.add_argument("--steps", type=int, default=None, help="network calls of dpm/ddim (default: generate's)")
    ap.add_argument("--closest", choices=("smooth", "neural"), default="smooth",
                    help="closest-point targets of the NVMG mesher: smooth voxel surface (default) or neural")
    ap.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1),
                    help="processes for meshing, CD and exact EMD (default: all cores)")
    ap.add_argument("--cache", default=None,
                    help="keep sampled grids, clouds and distance matrices here (rerun = cheap); default: a "
                         "temporary folder")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write OUT.md and OUT.json")
    args = ap.parse_args(argv)
    if args.steps is None:
        from nvmg_warp.generate import DEFAULT_STEPS

        args.steps = DEFAULT_STEPS
    args.rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    for r in args.rows:
        if r not in ROWS:
            ap.error(f"unknown row {r!r}; choose from {', '.join(ROWS)}")
    if args.eval_timing:
        return eval_timing(args)
    classes = [c.strip() for c in args.classes.split(",") if c.strip()]

    try:  # not needed to sample (a GPU box may lack Warp); quiet where the mesher will use it
        import warp as wp

        wp.config.quiet = True
        if hasattr(wp.config, "log_level"):
            wp.config.log_level = 30
    except ImportError:
        pass
    from nvmg_warp.metrics import shapes

    for c in classes:
        if args.sample_only:  # the procedural generator (and its mesh libraries) is not needed to sample
            if c not in shapes.model_categories():
                ap.error(f"unknown class {c!r}; the model knows {', '.join(shapes.model_categories())}")
        else:
            shapes.check_category(c)
    watch = Stopwatch()
    t_all = time.perf_counter()
    if args.save_samples or args.sample_only:
        if args.samples_npz:
            ap.error("--save-samples/--sample-only sample the model; drop --samples-npz")
        grids = {}
        for c in classes:
            grids[c] = _grids(c, args, watch)
            _log(f"{c}: {len(grids[c])} grids, mean fill {grids[c].mean():.3f}")
        if args.save_samples:
            Path(args.save_samples).parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(args.save_samples, **grids)
            _log(f"wrote {args.save_samples}")
        if args.sample_only:
            print(watch.table())
            return 0
    tmp = None
    cache = args.cache
    if cache is None:
        tmp = tempfile.TemporaryDirectory(prefix="nvmg-gen-bench-")
        cache = tmp.name
    try:
        results = {c: run_class(c, args, cache, watch) for c in classes}
    finally:
        if tmp is not None:
            tmp.cleanup()
    wall = time.perf_counter() - t_all
    md = markdown(results, args)
    timing = watch.table()
    print(md)
    print()
    print(f"Timings ({args.workers} workers, {os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, "
          f"total {wall:.0f} s; 'items' of matrix stages are cloud pairs):\n")
    print(timing)
    if args.out:
        out = Path(args.out)
        out = out.with_suffix("") if out.suffix in (".md", ".json") else out
        out.parent.mkdir(parents=True, exist_ok=True)
        Path(f"{out}.md").write_text(md + "\n\n" + timing + "\n", encoding="utf-8")
        settings = dict(vars(args))
        if not args.samples_npz:
            from nvmg_warp.generate import default_weights_path

            settings["diffusion_weights_sha256_16"] = shapes.file_digest(default_weights_path())
        Path(f"{out}.json").write_text(json.dumps(
            {"settings": settings, "results": results, "timings": watch.stages, "wall_s": wall,
             "cpus": os.cpu_count()}, indent=1), encoding="utf-8")
        _log(f"wrote {out}.md, {out}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())

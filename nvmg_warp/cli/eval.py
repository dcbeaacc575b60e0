"""``nvmg-warp eval``: generation metrics (1-NN, MMD, COV under CD/EMD) and mesh-quality tables.

Usage::

    nvmg-warp eval generation --samples A --reference B [--json] [--points 2048]
                              [--emd auto|exact|approx|none] [--device cuda] [--cache-dir DIR]
    nvmg-warp eval generation --category chair [--n 100] [--method nvmg|vox] [--samples-npz FILE]
                              [--points 2048] [--emd-points P] [--emd ...] [--workers W] [--json]
    nvmg-warp eval quality DIR [--json]

``A`` and ``B`` are folders of meshes, of ``.npy`` clouds (N, 3), of ``.npz`` batches, or single
``.npz`` files. With ``--category`` the samples are ``--n`` grids of the shipped diffusion model (or
the grids of ``--samples-npz``), turned into surfaces by ``--method`` (``nvmg``: the NVMG tet mesh;
``vox``: marching cubes on the voxels), against the held-out procedural meshes of the class; see
:mod:`nvmg_warp.metrics.shapes` for the frames and the normalization. ``eval quality`` tabulates
the ``*.quality.json`` reports the mesher writes, or measures the tet mesh files (``.vtu .msh .mesh``)
of ``DIR`` with :func:`nvmg_warp.quality.quality_report`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from nvmg_warp.errors import EvalInputError
from nvmg_warp.metrics.quality_table import QUALITY_COLUMNS, collect_quality, markdown_table

from . import add_common_args, int_in


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register ``eval generation`` and ``eval quality``."""
    sub = parser.add_subparsers(dest="eval_command", metavar="WHAT")
    g = sub.add_parser("generation", help="1-NN accuracy, MMD and COV under CD and EMD",
                       description="1-NN accuracy, MMD and COV of generated vs reference shapes "
                                   "(PointFlow/PVD conventions; see nvmg_warp.metrics.generation).")
    g.add_argument("--samples", default=None, help="generated shapes: folder or .npz (with --reference)")
    g.add_argument("--reference", default=None, help="reference shapes: folder or .npz (with --samples)")
    g.add_argument("--category", default=None,
                   help="instead of --samples/--reference: sample this class of the shipped diffusion model "
                        "and compare with its held-out procedural shapes (chair, table, lamp, bench, airplane)")
    g.add_argument("--n", type=int_in(1), default=100,
                   help="--category: grids to sample (default 100); with --samples-npz the first n of the file")
    g.add_argument("--references", type=int, default=None,
                   help="--category: held-out shapes to compare with (default: as many as samples; the "
                        "held-out split has 100 per class, further seeds are more unseen shapes)")
    g.add_argument("--method", choices=("nvmg", "vox"), default="nvmg",
                   help="--category: surface of a grid: nvmg (the NVMG tet mesh, default) or vox (marching "
                        "cubes on the voxels, the Vox-diffusion baseline)")
    g.add_argument("--samples-npz", default=None,
                   help="--category: evaluate these grids instead of sampling: .npz with one (K, r, r, r) bool "
                        "array per class named by the class (or a single array 'voxels'), or a folder of "
                        "<category>_<i>.npy from nvmg-warp generate")
    g.add_argument("--steps", type=int_in(1, 1000), default=None,
                   help="--category: network calls of the sampler (default: the generator's, 15)")
    g.add_argument("--sampler", choices=("dpm", "ddim", "ddpm"), default=None,
                   help="--category: sampler of the diffusion model (default: the generator's, dpm)")
    g.add_argument("--closest", choices=("smooth", "neural"), default="smooth",
                   help="--category --method nvmg: closest-point targets of the mesher, smooth (the blurred voxel "
                        "surface, default) or neural (the shipped predictor)")
    g.add_argument("--normalize", choices=("box", "grid"), default="box",
                   help="--category: per-shape bounding box to [-1, 1]^3 (box, default) or the grid frame "
                        "mapped to [-1, 1]^3 (grid)")
    g.add_argument("--emd-points", type=int_in(1), default=None,
                   help="points per cloud for the EMD (seeded farthest-point subset; default 256 for exact, all "
                        "for approx)")
    g.add_argument("--emd-subset", choices=("fps", "random"), default="fps",
                   help="how the EMD subset is drawn: farthest-point (default) or random")
    g.add_argument("--emd-check", type=int_in(0), default=3,
                   help="pairs also solved on all points to print the subset EMD's error (0: skip; default 3)")
    g.add_argument("--no-prune", action="store_true",
                   help="solve every exact-EMD entry (default: only those the metrics can depend on; same result)")
    g.add_argument("--workers", type=int_in(1), default=os.cpu_count() or 1,
                   help="processes/threads for meshing, CD and exact EMD (default: all cores)")
    g.add_argument("--points", type=int_in(1), default=2048, help="points per shape (default 2048)")
    g.add_argument("--emd", choices=("auto", "approx", "exact", "none"), default="auto",
                   help="EMD: approx (Sinkhorn dual bound, torch; for CUDA devices), exact (scipy Hungarian, "
                        "CPU), none; auto (default) = approx on a CUDA --device, else exact. "
                        "The two give different numbers: report which one")
    g.add_argument("--batch-size", type=int, default=32, help="clouds per torch call (default 32)")
    g.add_argument("--cache-dir", default=None, help="cache distance matrices here (.npz, content-hashed)")
    g.add_argument("--ties", choices=("fractional", "first"), default="fractional",
                   help="1-NN tie rule (default fractional = expected value of a random tie-break)")
    g.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    add_common_args(g)
    g.set_defaults(_eval=run_generation)

    q = sub.add_parser("quality", help="table of mesh-quality reports of a folder",
                       description="Tabulate *.quality.json reports, or measure tet mesh files.")
    q.add_argument("dir", help="folder of *.quality.json reports or tet meshes (.vtu .msh .mesh)")
    q.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    add_common_args(q)
    q.set_defaults(_eval=run_quality)
    parser.set_defaults(_eval_parser=parser)


def run(args: argparse.Namespace) -> int:
    """Dispatch to the chosen ``eval`` subcommand."""
    fn = getattr(args, "_eval", None)
    if fn is None:
        args._eval_parser.print_help()
        return 1
    return fn(args)


# --------------------------------------------------------------------------- generation


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def generation_table(d: dict) -> str:
    """Markdown table of the six generation metrics (MMD-CD x 10^3, MMD-EMD x 10^2, as the papers)."""
    rows = [
        "| metric | CD | EMD |",
        "|---|---|---|",
        f"| 1-NN accuracy [%] (50 ideal) | {_fmt(d['1nn_cd'], '.2f')} | {_fmt(d['1nn_emd'], '.2f')} |",
        f"| MMD (CD x 10^3, EMD x 10^2) | {_fmt(None if d['mmd_cd'] is None else 1e3 * d['mmd_cd'], '.3f')} "
        f"| {_fmt(None if d['mmd_emd'] is None else 1e2 * d['mmd_emd'], '.3f')} |",
        f"| COV [%] | {_fmt(d['cov_cd'], '.2f')} | {_fmt(d['cov_emd'], '.2f')} |",
    ]
    return "\n".join(rows)


class _Progress:
    """tqdm bars per stage on a TTY stderr (``progress(stage, done, total)``); no-op otherwise."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.bar = None
        self.key = None
        self.done = 0

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        if self.key != (stage, total):
            from tqdm.auto import tqdm

            self.close()
            self.bar = tqdm(total=total, desc=stage, leave=False, file=sys.stderr)
            self.key, self.done = (stage, total), 0
        self.bar.update(done - self.done)
        self.done = done

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.bar = None
        self.key = None


def _emd_choice(args) -> str | None:
    emd = args.emd
    if emd == "auto":
        emd = "approx" if str(args.device or "cpu").startswith("cuda") else "exact"
    return None if emd == "none" else emd


def run_generation(args: argparse.Namespace) -> int:
    """``eval generation``: load (or generate) both sets, compute, print."""
    from nvmg_warp.metrics.generation import evaluate_generation
    from nvmg_warp.metrics.io import REFERENCE_SEED_OFFSET, load_point_sets

    if args.points <= 0:
        raise EvalInputError(f"--points must be positive, got {args.points}")
    if args.workers < 1:
        raise EvalInputError(f"--workers must be >= 1, got {args.workers}")
    if args.emd_points is not None and args.emd_points < 1:
        raise EvalInputError(f"--emd-points must be >= 1, got {args.emd_points}")
    if args.category is not None and (args.samples or args.reference):
        raise EvalInputError("give either --category or --samples/--reference, not both")
    if args.category is None and not (args.samples and args.reference):
        raise EvalInputError("give --samples and --reference, or --category")
    if args.category is None and args.samples_npz:
        raise EvalInputError("--samples-npz needs --category")
    progress = _Progress(not args.quiet and sys.stderr.isatty())
    emd = _emd_choice(args)
    extra = {}
    try:
        if args.category is not None:
            from nvmg_warp.metrics.category import category_clouds
            from nvmg_warp.metrics.parallel import evaluate_clouds

            samples, reference, extra = category_clouds(
                args.category, args.n, method=args.method, references=args.references, samples_npz=args.samples_npz,
                steps=args.steps, sampler=args.sampler, closest=args.closest, normalize=args.normalize,
                points=args.points, seed=args.seed, device=args.device, workers=args.workers,
                cache_dir=args.cache_dir, progress=progress)
            res = evaluate_clouds(samples, reference, emd=emd, emd_points=args.emd_points, seed=args.seed,
                                  workers=args.workers, cache_dir=args.cache_dir, device=args.device,
                                  ties=args.ties, progress=progress, emd_subset=args.emd_subset,
                                  emd_check=args.emd_check, prune=not args.no_prune)
        else:
            samples = load_point_sets(args.samples, points=args.points, seed=args.seed)
            reference = load_point_sets(args.reference, points=args.points,
                                        seed=args.seed + REFERENCE_SEED_OFFSET)
            res = evaluate_generation(samples, reference, emd=emd, device=args.device,
                                      batch_size=args.batch_size, cache_dir=args.cache_dir, ties=args.ties,
                                      progress=progress, emd_points=args.emd_points, emd_subset=args.emd_subset,
                                      emd_check=args.emd_check, workers=args.workers, prune=not args.no_prune)
    finally:
        progress.close()
    d = res.to_dict()
    if args.json:
        print(json.dumps(d))
    else:
        m = res.meta
        if extra:
            print(f"{extra['category']}: {extra['method']} surfaces of {extra['grids']}, {args.normalize} "
                  f"normalization; references: held-out procedural meshes, seeds "
                  f"{extra['reference_seeds'][0]}..{extra['reference_seeds'][1]}")
            if extra["failed"]:
                print(f"{len(extra['failed'])} grid(s) gave no surface and were left out: "
                      + "; ".join(f"#{k} {v}" for k, v in list(extra["failed"].items())[:5]))
        emd_pts = f" at {m['emd_points']} points" if m.get("emd_points") not in (None, m["points"]) else ""
        print(f"{m['samples']} samples vs {m['references']} references, {m['points']} points each, "
              f"EMD: {m.get('emd_kind') or m['emd'] or 'none'}{emd_pts}, 1-NN ties: {m['ties']}")
        if m.get("emd_pairs"):
            print(f"exact EMD solved for {m['emd_pairs']['computed']} of {m['emd_pairs']['total']} pairs "
                  "(the others cannot change a metric)")
        chk = m.get("emd_check")
        if chk:
            print(f"subset EMD vs EMD on all {chk['full_points']} points over {chk['pairs']} pairs: mean relative "
                  f"error {chk['mean_rel_error']:+.1%}, max {chk['max_abs_rel_error']:.1%}")
        print()
        print(generation_table(d))
    return 0


# --------------------------------------------------------------------------- quality


def run_quality(args: argparse.Namespace) -> int:
    """``eval quality DIR``: print the table (or JSON list) of the folder's quality reports."""
    rows = collect_quality(args.dir)
    if args.json:
        print(json.dumps(rows))
    else:
        print(markdown_table(rows, QUALITY_COLUMNS))
    return 0

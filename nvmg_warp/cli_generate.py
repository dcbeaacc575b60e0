"""``nvmg-warp generate --category chair -n 8 -o OUTDIR``: voxel shapes from the shipped diffusion model.

Writes ``OUTDIR/<category>_<i>.npy`` (bool occupancy, (32, 32, 32), indexed [x, y, z], y up) and
``OUTDIR/<category>_preview.png``; every file atomically. With ``--for-sim`` each grid goes on through
the Kuhn template and the deformation engine to a simulation-ready body
(:func:`nvmg_warp.sim.generate_sim_body` + :func:`nvmg_warp.sim.write_sim_outputs`: ``<category>_<i>.msh``,
``.xml``, ``.vtu``, ... beside the ``.npy``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .cli import add_common_args
from .errors import NvmgError


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``generate``."""
    parser.add_argument("--category", required=True,
                        help="shape class of the model: chair, table, lamp, bench, airplane (or 'all')")
    parser.add_argument("-n", type=int, default=8, help="number of shapes per category (default 8)")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--steps", type=int, default=50,
                        help="DDIM denoising steps (default 50; ddpm uses 1000)")
    parser.add_argument("--sampler", choices=("ddim", "ddpm"), default="ddim",
                        help="ddim: deterministic, fast (default); ddpm: ancestral, 1000 steps (paper)")
    parser.add_argument("--guidance", type=float, default=1.0,
                        help="classifier-free guidance scale (default 1 = plain class-conditional)")
    parser.add_argument("--eta", type=float, default=1.0,
                        help="DDIM noise re-injection: 1 (default, far fewer noise grids with the shipped "
                             "model) or 0 (deterministic DDIM)")
    parser.add_argument("--no-redraw", action="store_true",
                        help="keep implausible (noise-cube) samples instead of redrawing them")
    parser.add_argument("--weights", default=None, help="checkpoint file (default: the shipped weights)")
    parser.add_argument("--batch-size", type=int, default=16, help="grids denoised together (default 16)")
    parser.add_argument("--no-clean", action="store_true",
                        help="keep every voxel component (default keeps the largest, 26-connected)")
    parser.add_argument("--for-sim", action="store_true",
                        help="also mesh each grid into a simulation-ready body (msh, MuJoCo xml, vtu, ...)")
    parser.add_argument("--size", type=float, default=None,
                        help="--for-sim: longest side of each body [m] (default: the unit cube's scale)")
    parser.add_argument("--target-tets", type=int, default=None, help="--for-sim: tet count to aim at")
    parser.add_argument("--closest", choices=("neural", "smooth"), default=None,
                        help="--for-sim: closest points from the shipped neural predictor (the default) or from "
                             "a smoothed voxel surface (the default with --target-tets, which resamples the grid "
                             "away from the 32^3 the network reads)")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_common_args(parser)


def _torch_device(device: str | None) -> str:
    if device is None:
        return "cpu"
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise NvmgError(f"--device {device}: CUDA is not available to torch")
    return device


#: Directions of the z-up grid handed to MuJoCo -> the y-up frame of the data (inverse of (x, y, z) -> (x, -z, y)).
Z_UP_TO_Y_UP = ((1, 0, 0), (0, 0, 1), (0, -1, 0))


def _for_sim(grid: np.ndarray, name: str, outdir: Path, args) -> dict:
    try:
        from .sim import generate_sim_body, write_sim_outputs
    except ImportError as exc:
        raise NvmgError(f"--for-sim needs the meshing pipeline (nvmg_warp.sim): {exc}") from exc
    # without --target-tets the grid is meshed as generated (one Kuhn cell per voxel)
    resolution = None if args.target_tets else int(grid.shape[0])
    # the shape data (and so the samples) are y-up; MuJoCo is z-up: (x, y, z) -> (x, -z, y)
    grid = np.ascontiguousarray(np.flip(np.swapaxes(grid, 1, 2), axis=1))
    closest = getattr(args, "closest", None) or ("smooth" if args.target_tets else "neural")
    body = generate_sim_body(grid, device=args.device, seed=args.seed, name=name, size=args.size,
                             target_tets=args.target_tets, resolution=resolution, closest=closest,
                             closest_rotation=Z_UP_TO_Y_UP)
    files = write_sim_outputs(body, outdir, name)
    return {"tet_count": int(body.tet_count), "files": {k: str(v) for k, v in files.items()}}


def run(args: argparse.Namespace) -> int:
    """Generate, save, preview (and optionally mesh) the shapes; returns the exit code."""
    from ._io import write_atomic
    from .generate import available_categories, generate_voxels, save_preview

    if args.n < 1:
        raise NvmgError(f"-n must be >= 1, got {args.n}")
    device = _torch_device(args.device)
    known = available_categories(args.weights)
    cats = known if args.category == "all" else [c.strip() for c in args.category.split(",")]
    for c in cats:
        if c not in known:
            raise NvmgError(f"unknown category {c!r}; the model knows {', '.join(known)}")
    outdir = Path(args.output)
    outdir.mkdir(parents=True, exist_ok=True)
    show = not args.quiet and sys.stderr.isatty()
    steps = args.steps if args.sampler == "ddim" else 1000
    summary = {"categories": {}, "sampler": args.sampler, "steps": steps,
               "seed": args.seed, "device": device}
    for cat in cats:
        t0 = time.perf_counter()
        bar = None
        if show:
            from tqdm.auto import tqdm

            bar = tqdm(total=args.n, desc=f"generate {cat}", unit="shape", file=sys.stderr)

        def progress(done, total, bar=bar):
            if bar is not None:
                bar.n = done
                bar.refresh()

        grids = generate_voxels(cat, args.n, steps=args.steps, sampler=args.sampler, seed=args.seed,
                                device=device, weights=args.weights, guidance=args.guidance, eta=args.eta,
                                redraw=not args.no_redraw,
                                batch_size=args.batch_size, clean=not args.no_clean, callback=progress)
        if bar is not None:
            bar.close()
        seconds = time.perf_counter() - t0
        entries = []
        for i, g in enumerate(grids):
            path = write_atomic(outdir / f"{cat}_{i}.npy", lambda p, g=g: np.save(p, g))
            entry = {"npy": str(path), "filled_voxels": int(g.sum())}
            if g.sum() == 0:
                print(f"warning: {path.name} is empty", file=sys.stderr)
            elif args.for_sim:
                entry.update(_for_sim(g, f"{cat}_{i}", outdir, args))
            entries.append(entry)
        preview = save_preview(grids, outdir / f"{cat}_preview.png")
        summary["categories"][cat] = {"shapes": entries, "preview": str(preview),
                                      "sampling_s_per_shape": seconds / args.n}
        if not args.quiet and not args.json:
            print(f"{cat}: {args.n} grids in {seconds:.1f} s -> {outdir}/{cat}_*.npy, {preview.name}")
    if args.json:
        print(json.dumps(summary, indent=1))
    return 0

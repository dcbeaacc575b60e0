"""``nvmg-warp generate --category chair -n 8 -o OUTDIR``: voxel shapes from the shipped diffusion model.

Writes ``OUTDIR/<category>_<i>.npy`` (bool occupancy, (32, 32, 32), indexed [x, y, z], y up) and
``OUTDIR/<category>_preview.png``; every file atomically. With ``--for-sim`` each grid goes on through
the Kuhn template and the deformation engine to a simulation-ready body
(:func:`nvmg_warp.pipeline.generate_sim_body` + :meth:`nvmg_warp.sim.SimBody.save`: ``<category>_<i>.msh``,
``.xml``, ``.vtu``, ... beside the ``.npy``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from nvmg_warp.errors import ConfigError, NvmgError
from nvmg_warp.options import MeshOptions, Placement, options_to_toml

from . import add_common_args, int_in
from ._options import add_mesh_args, options_from_args


def _torch_device(device: str | None) -> str:
    if device is None:
        return "cpu"
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"--device {device}: CUDA is not available to torch; use --device cpu")
    elif device != "cpu":
        raise ConfigError(f"--device {device!r}: expected cpu, cuda or cuda:N")
    return device


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``generate``."""
    # Warp is initialised on the prefetch thread while the model samples (--for-sim), not before it: ~1 s
    parser.set_defaults(_warp_later=True)
    parser.add_argument("--category", default=None,
                        help="shape class of the model: chair, table, lamp, bench, airplane (or 'all'); "
                             "required unless --image is given")
    parser.add_argument("--image", default=None,
                        help="generate one shape from this picture instead (PNG/JPG; the shipped image model)")
    parser.add_argument("--image-weights", default=None, help="--image: checkpoint of the image model")
    parser.add_argument("-n", type=int_in(1, 100_000), default=8, help="number of shapes per category (default 8)")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    from nvmg_warp.generate import DEFAULT_STEPS  # numpy only at import: the CLI start stays light

    parser.add_argument("--steps", type=int_in(1, 1000), default=DEFAULT_STEPS,
                        help=f"network calls of dpm/ddim (default {DEFAULT_STEPS}; ddpm runs 1000)")
    parser.add_argument("--sampler", choices=("dpm", "ddim", "ddpm"), default="dpm",
                        help="dpm: DPM-Solver++(2M), deterministic, 10-20 steps (default); ddim: --eta sets its "
                             "noise; ddpm: 1000 ancestral steps (paper)")
    parser.add_argument("--no-prior", action="store_true",
                        help="start from pure noise instead of the class's data marginal at t=T (the prior start "
                             "avoids solid blocks and noise cubes)")
    parser.add_argument("--guidance", type=float, default=1.0,
                        help="classifier-free guidance scale (default 1 = plain class-conditional). With "
                             "--guidance 3 --guidance-calls 5, 98.4 %% of grids are plausible without redraws "
                             "against 96.0 %% (n = 500 a class), but lamps, benches and airplanes get less "
                             "varied (docs/session11_gen.md)")
    parser.add_argument("--guidance-calls", type=int_in(0, 1000), default=None,
                        help="dpm only: apply --guidance on the first K network calls only (the noisiest; "
                             "K + steps calls instead of 2 x steps); default: on every call")
    parser.add_argument("--eta", type=float, default=1.0,
                        help="ddim only: noise re-injection, 1 (default) or 0 (deterministic DDIM)")
    parser.add_argument("--no-redraw", action="store_true",
                        help="keep implausible (noise-cube) samples instead of redrawing them")
    parser.add_argument("--weights", default=None, help="checkpoint file (default: the shipped weights)")
    parser.add_argument("--batch-size", type=int_in(1, 4096), default=16, help="grids denoised together (default 16)")
    parser.add_argument("--no-clean", action="store_true",
                        help="keep every voxel component (default keeps the largest, 26-connected)")
    parser.add_argument("--for-sim", action="store_true",
                        help="also mesh each grid into a simulation-ready body (msh, MuJoCo xml, vtu, ...)")
    parser.add_argument("--format", action="append", default=None, metavar="FMT",
                        help="--for-sim: extra tet mesh formats written besides the set (repeatable)")
    add_mesh_args(parser, batch=False, steps_flag="--deform-steps", outputs=False)
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_common_args(parser, seed_default=None)


def _options(args) -> MeshOptions:
    # a generated grid is meshed as generated (one Kuhn cell per voxel) with the neural closest points; a tet
    # budget resamples the template and the network still reads the grid as generated
    closest = args.closest or "neural"
    base = MeshOptions(closest=closest, placement=Placement())
    opts = options_from_args(args, base=base)
    if opts.resolution is None and opts.target_tets is None:
        opts = opts.replace(resolution=32)
    return opts


def _grid_source(grid: np.ndarray, name: str, opts: MeshOptions):
    """The z-up :class:`~nvmg_warp.pipeline.Source` of one generated (y-up) grid."""
    from nvmg_warp.pipeline import Z_UP_TO_Y_UP, Source, y_up_to_z_up
    from nvmg_warp.voxelize import VoxelGrid

    if opts.resolution is not None and opts.resolution != int(max(grid.shape)):
        raise ConfigError(f"--resolution {opts.resolution}: generated grids are {int(max(grid.shape))}^3; "
                          "use --target-tets to resample them")
    # the shape data (and so the samples) are y-up; MuJoCo is z-up: (x, y, z) -> (x, -z, y)
    return Source("grid", name, grid=VoxelGrid.unit(y_up_to_z_up(grid)), closest_rotation=Z_UP_TO_Y_UP)


def _sim_body(grid: np.ndarray, name: str, opts: MeshOptions):
    """The :class:`~nvmg_warp.sim.SimBody` of one generated grid (not written, not checked)."""
    from nvmg_warp.pipeline import generate_sim_body

    # the compile check runs beside the file writing (write_sim_outputs), not before it
    return generate_sim_body(_grid_source(grid, name, opts), opts, name=name, check=False)


def _sim_bodies(grids, names: list[str], opts: MeshOptions, batch: int) -> list:
    """The bodies of several generated grids, ``batch`` at a time (:func:`~nvmg_warp.pipeline.generate_sim_bodies`)."""
    from nvmg_warp.pipeline import generate_sim_bodies

    srcs = [_grid_source(g, n, opts) for g, n in zip(grids, names)]
    return generate_sim_bodies(srcs, opts, names=names, check=False, batch=batch)


def _save_body(body, name: str, outdir: Path, opts: MeshOptions) -> dict:
    """Write ``body``'s simulation set (compile check included); the entry of the JSON summary.

    Touches no Warp or torch state (MuJoCo, numpy, Pillow, file I/O): safe on a worker thread while the
    main thread meshes the next shape.
    """
    from nvmg_warp.export.mujoco_check import COMPILE_CHECK_STEPS

    files = body.save(outdir, name, formats=opts.formats, check_steps=opts.check_steps,
                      job={"generated": name, "seed": opts.seed}, compile_steps=COMPILE_CHECK_STEPS)
    prep = body.quality.get("preparation") or {}
    if prep.get("dropped_tets"):
        from .mesh import dropped_parts_warning

        print(dropped_parts_warning(name, prep), file=sys.stderr)
    return {"tet_count": int(body.tet_count), "files": {k: str(v) for k, v in files.items()},
            "dropped_tets": int(prep.get("dropped_tets", 0))}


def _for_sim(grid: np.ndarray, name: str, outdir: Path, opts: MeshOptions) -> dict:
    """Mesh one grid into a sim body and write its set; the entry of the JSON summary."""
    return _save_body(_sim_body(grid, name, opts), name, outdir, opts)


def default_writers(kind: str = "thread") -> int:
    """Writers of sim bodies beside the meshing: ``$NVMG_WRITERS``, else cores - 1 (at most 8 / 15); 0 inline.

    At most 8 threads (they share the GIL) or 15 processes (``kind``).

    15 processes: on a GPU the 16 bodies of a batch are meshed together and then all written at once; on an
    H100 host of 16 cores (session 13, ``generate -n 16 --for-sim``) 15 writer processes took 14.0 / 14.9 s,
    8 took 14.7 / 15.4 s.
    """
    from nvmg_warp._env import env_int

    n = env_int("NVMG_WRITERS", minimum=0, meaning=" (0: write on the main thread)")
    if n is not None:
        return n
    return max(1, min(15 if kind == "process" else 8, (os.cpu_count() or 2) - 1))


WRITER_POOLS = ("thread", "process")


def writer_pool_kind() -> str:
    """``$NVMG_WRITER_POOL``: ``thread`` or ``process`` (spawned workers, no shared GIL).

    Default: ``process`` on 8 or more cores when this is the ``nvmg-warp`` command, else ``thread``. Measured
    (docs/session9_gpu.md, 16 chair bodies, two H100 hosts of 16 cores): processes 9.8 / 18.6 s, threads
    10.7 / 19.8 s, inline 15.6 / 33.4 s; on 2 cores the spawned workers' start-up (~1 s of imports each)
    competes with the sampling instead. A script calling :func:`nvmg_warp.cli.main` gets threads unless it
    asks for processes (and then guards its own entry point, as spawned workers re-import it).
    """
    from . import RUNNING_AS_COMMAND

    many = (os.cpu_count() or 1) >= 8 and RUNNING_AS_COMMAND
    kind = os.environ.get("NVMG_WRITER_POOL") or ("process" if many else "thread")
    if kind not in WRITER_POOLS:
        raise ConfigError(f"NVMG_WRITER_POOL={kind!r}: choose one of {', '.join(WRITER_POOLS)}")
    return kind


def _writer_init() -> None:
    """A writer process: host work only (no GPU context), the export modules imported before the first body."""
    os.environ["CUDA_VISIBLE_DEVICES"] = ""  # before anything in this process could initialise CUDA
    import mujoco  # noqa: F401
    from PIL import ImageDraw  # noqa: F401

    from nvmg_warp.export import bundle, preview  # noqa: F401


def _writer_pool(writers: int, kind: str):
    """The executor of :func:`_mesh_grids` (started before the sampling, so processes spawn meanwhile)."""
    if kind == "process":
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        pool = ProcessPoolExecutor(max_workers=writers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_writer_init)
        # one BLAS/OpenMP thread per writer: a child reads the environment when it starts (inside submit);
        # called before any other thread of this process starts (nothing else reads the environment meanwhile)
        child_env = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        saved = {k: os.environ.get(k) for k in child_env}
        os.environ.update(child_env)
        try:
            for _ in range(writers):  # start the workers now: they import while the model samples
                pool.submit(int)
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return pool
    from concurrent.futures import ThreadPoolExecutor

    return ThreadPoolExecutor(max_workers=writers, thread_name_prefix="nvmg-write")


def _mesh_grids(grids, cat: str, outdir: Path, opts: MeshOptions | None, writers: int, pool=None,
                side_job=None) -> tuple[list[dict], object]:
    """Write each grid's ``.npy`` and, with ``opts``, mesh it and write its sim set; entries in grid order.

    The meshing (Warp, torch) stays on this thread, one shape after the other (on a GPU ``NVMG_GEN_BATCH``
    shapes at a time, :func:`~nvmg_warp.pipeline.generate_sim_bodies`); each body's writing and
    MuJoCo compile check go to ``pool`` (``writers`` threads or processes; ``mj_step`` and the file I/O
    release the GIL), so shape i+1 is meshed while shape i is written. At most ``writers + 1`` bodies are
    held at once. The first failure (in grid order) is raised once every started write has ended; nothing
    of a failed body is committed (``write_sim_outputs`` stages its files). Without a pool (or with one
    grid) everything runs on this thread. ``side_job = (fn, *args)`` (the grids' preview) goes to the pool
    before the first body (it overlaps the meshing), else runs here after the last; returns
    ``(entries, fn(*args))``.
    """
    from nvmg_warp._io import write_atomic
    from nvmg_warp.pipeline import generate_batch_size

    entries: list[dict] = []
    pending: list[tuple[dict, object]] = []
    threaded = opts is not None and pool is not None and writers > 0 and len(grids) > 1
    side = pool.submit(*side_job) if threaded and side_job is not None else None
    # on a GPU the grids are meshed `batch` at a time (one deformation, one network call a step for all)
    batch = generate_batch_size(opts.device) if opts is not None and len(grids) > 1 else 1
    todo: list[tuple[int, dict]] = []
    for i, g in enumerate(grids):
        path = write_atomic(outdir / f"{cat}_{i}.npy", lambda p, g=g: np.save(p, g))
        entry = {"npy": str(path), "filled_voxels": int(g.sum())}
        entries.append(entry)
        if g.sum() == 0:
            print(f"warning: {path.name} is empty", file=sys.stderr)
            continue
        if opts is not None:
            todo.append((i, entry))
    for lo in range(0, len(todo), batch):
        chunk = todo[lo:lo + batch]
        names = [f"{cat}_{i}" for i, _ in chunk]
        if batch > 1:
            bodies = _sim_bodies([grids[i] for i, _ in chunk], names, opts, batch)
        for k, ((i, entry), name) in enumerate(zip(chunk, names)):
            if not threaded:
                body = bodies[k] if batch > 1 else _sim_body(grids[i], name, opts)
                entry.update(_save_body(body, name, outdir, opts))
                continue
            while len(pending) > max(writers, batch):  # bound the bodies held in memory
                done_entry, fut = pending.pop(0)
                done_entry.update(fut.result())
            body = bodies[k] if batch > 1 else _sim_body(grids[i], name, opts)
            pending.append((entry, pool.submit(_save_body, body, name, outdir, opts)))
    side_result = None
    if side_job is not None:
        side_result = side.result() if side is not None else side_job[0](*side_job[1:])
    for done_entry, fut in pending:
        done_entry.update(fut.result())
    return entries, side_result


def _run_image(args, opts: MeshOptions | None, seed: int, device: str) -> int:
    """``generate --image PHOTO``: one grid from the picture, its preview, and the sim body with --for-sim."""
    from nvmg_warp._io import write_atomic
    from nvmg_warp.export.bundle import prepare_output_dir
    from nvmg_warp.generate import save_preview
    from nvmg_warp.image_gen import generate_image_voxels

    grid, info = generate_image_voxels(args.image, seed=seed, device=device, weights=args.image_weights,
                                       return_info=True)
    outdir = prepare_output_dir(args.output)
    name = Path(args.image).stem
    path = write_atomic(outdir / f"{name}.npy", lambda p: np.save(p, grid))
    entry = {"npy": str(path), "preview": str(save_preview([grid], outdir / f"{name}_preview.png")),
             "filled_voxels": int(grid.sum()), "category": info["category"],
             "class_probabilities": info["class_probabilities"]}
    if opts is not None:
        entry.update(_for_sim(grid, name, outdir, opts))
    if args.json:
        print(json.dumps(entry, indent=1, default=str))
    elif not args.quiet:
        print(f"{args.image}: a {info['category']} -> {path}" + (f", {entry['tet_count']} tets" if opts else ""))
    return 0


def run(args: argparse.Namespace) -> int:
    """Generate, save, preview (and optionally mesh) the shapes; returns the exit code."""
    from nvmg_warp.export.bundle import prepare_output_dir
    from nvmg_warp.generate import SIM_KERNELS, available_categories, prefetch_modules

    opts = _options(args) if args.for_sim else None
    if not args.for_sim:
        sim_flags = [k for k in ("target_tets", "resolution", "size", "scale", "young", "poisson", "density", "mass",
                                 "damping", "dof", "friction", "solref", "contact_radius", "origin", "pos", "euler",
                                 "quat", "check_steps", "deform_steps", "closest", "closest_weights", "format",
                                 "config") if getattr(args, k, None) is not None]
        if sim_flags:
            flags = ", ".join("--" + k.replace("_", "-") for k in sim_flags)
            raise ConfigError(f"{flags} only apply to meshing the samples: add --for-sim")
    if getattr(args, "print_config", False):
        if opts is None:
            raise ConfigError("--print-config shows the meshing options: add --for-sim")
        print(options_to_toml(opts), end="")
        return 0
    seed = 0 if args.seed is None else args.seed
    device = _torch_device(args.device)
    if args.image is not None:
        if args.category is not None:
            raise ConfigError("give --image or --category, not both")
        return _run_image(args, opts, seed, device)
    if args.image_weights is not None:
        raise ConfigError("--image-weights needs --image")
    if args.category is None:
        raise ConfigError("give --category (or --image)")
    known = available_categories(args.weights)
    cats = known if args.category == "all" else [c.strip() for c in args.category.split(",")]
    for c in cats:
        if c not in known:
            raise NvmgError(f"unknown category {c!r}; the model knows {', '.join(known)}")
    outdir = prepare_output_dir(args.output)
    steps = args.steps if args.sampler != "ddpm" else 1000
    summary = {"categories": {}, "sampler": args.sampler, "steps": steps,
               "seed": seed, "device": device}
    kind = writer_pool_kind()
    writers = default_writers(kind) if opts is not None and args.n > 1 else 0
    if opts is not None:
        from nvmg_warp.pipeline import generate_batch_size

        generate_batch_size(opts.device)  # a bad NVMG_GEN_BATCH fails here, before any sampling or file
    pool = _writer_pool(writers, kind) if writers else None  # before the prefetch thread starts
    # the meshing/export modules import on the other core while the model samples; on a CPU the deformation's
    # Warp kernels load there first (a fresh install compiles them meanwhile: the first run 14.5 -> ~11 s).
    # Started after torch's import (available_categories): beside it the warm run was ~0.5 s slower.
    kernels = SIM_KERNELS if os.environ.get("NVMG_PREFETCH_KERNELS", "1") != "0" else ()
    prefetch = prefetch_modules(kernels=kernels, kernel_device=opts.device) if opts is not None else None
    try:
        return _generate_categories(args, cats, outdir, opts, seed, device, summary, prefetch, writers, pool)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def _generate_categories(args, cats, outdir, opts, seed, device, summary, prefetch, writers, pool) -> int:
    """The per-category loop of :func:`run`: sample, write the grids (and sim bodies), the previews."""
    from nvmg_warp.generate import generate_voxels, save_preview

    show = not args.quiet and sys.stderr.isatty()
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

        grids = generate_voxels(cat, args.n, steps=args.steps, sampler=args.sampler, seed=seed,
                                device=device, weights=args.weights, guidance=args.guidance,
                                guidance_calls=args.guidance_calls, eta=args.eta,
                                redraw=not args.no_redraw, prior=not args.no_prior,
                                batch_size=args.batch_size, clean=not args.no_clean, callback=progress)
        if bar is not None:
            bar.close()
        seconds = time.perf_counter() - t0
        if prefetch is not None:
            prefetch.join()
        entries, preview = _mesh_grids(grids, cat, outdir, opts, writers, pool,
                                       side_job=(save_preview, grids, outdir / f"{cat}_preview.png"))
        summary["categories"][cat] = {"shapes": entries, "preview": str(preview),
                                      "sampling_s_per_shape": seconds / args.n}
        if not args.quiet and not args.json:
            print(f"{cat}: {args.n} grids in {seconds:.1f} s -> {outdir}/{cat}_*.npy, {preview.name}")
    if args.json:
        print(json.dumps(summary, indent=1))
    return 0

"""``nvmg-warp mesh INPUT -o OUTDIR``: mesh a surface or voxel grid into a flip-free tet mesh.

INPUT is a surface (OBJ/STL/PLY/OFF/GLB), a voxel grid (.npy/.binvox) or a folder of them (each is
meshed; a rerun skips inputs whose outputs exist, failures are listed and make the exit code 1).
For ``NAME.ext`` it writes ``OUTDIR/NAME.vtu`` (or ``--format``) and ``OUTDIR/NAME.quality.json``;
with ``--for-sim`` the MuJoCo/FEM set (``NAME.msh``, ``NAME.xml``, ``NAME.body.xml``, ``NAME.vtu``,
``NAME_surface.obj``, ``NAME.quality.json``, ``NAME.png``).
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

VOXEL_SUFFIXES = (".npy", ".binvox")

#: Proper rotations taking the named axis onto +z (y-up: (x, y, z) -> (x, -z, y)).
UP_ROTATIONS = {
    "x": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
    "z": np.eye(3),
}


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``mesh``."""
    parser.add_argument("input", help="surface file, voxel file (.npy/.binvox) or a folder of them")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    parser.add_argument("--resolution", type=int, default=None,
                        help="voxel resolution (default 32; with --for-sim chosen from --target-tets)")
    parser.add_argument("--for-sim", action="store_true",
                        help="write a MuJoCo-ready set (msh, scene xml, body xml, vtu, obj, png, json)")
    parser.add_argument("--target-tets", type=int, default=None, help="tet count to aim at (picks the resolution)")
    parser.add_argument("--format", default="vtu",
                        help="tet mesh format without --for-sim: vtu, msh (gmsh 4.1), gmsh22, abaqus, medit")
    parser.add_argument("--scale", type=float, default=1.0, help="factor from input units to metres (--for-sim)")
    parser.add_argument("--up", choices=("x", "y", "z"), default="z",
                        help="--for-sim: the input's up axis, rotated onto MuJoCo's +z (default z)")
    parser.add_argument("--config", default=None, help="TOML file with a [deform] table")
    parser.add_argument("--print-config", action="store_true", help="print the resolved config as TOML and exit")
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    parser.add_argument("--steps", type=int, default=None, help="deformation steps (overrides the config)")
    parser.add_argument("--closest", choices=("smooth", "neural"), default="smooth",
                        help="voxel inputs: closest points to a smoothed voxel surface (default) or from the "
                             "shipped neural predictor (trained on 32^3 y-up grids of the shape families)")
    parser.add_argument("--workers", type=int, default=None,
                        help="folder input: local worker processes (default: all cores)")
    parser.add_argument("--scheduler", default=None,
                        help="folder input: address of a Dask scheduler to run the items on (needs [dask])")
    add_common_args(parser)


def _resolve_config(args):
    from .config import DeformConfig, load_config

    cfg = load_config(args.config, DeformConfig) if args.config else DeformConfig()
    if args.steps is not None:
        cfg = cfg.replace(steps=args.steps)
    return cfg


def _inputs(path: Path) -> list[Path]:
    from .surface import SURFACE_SUFFIXES

    if path.is_dir():
        items = sorted(p for p in path.iterdir()
                       if p.suffix.lower() in SURFACE_SUFFIXES + VOXEL_SUFFIXES and p.is_file())
        if not items:
            raise NvmgError(f"{path}: folder holds no surface or voxel files")
        return items
    if not path.exists():
        raise NvmgError(f"{path}: no such file or folder")
    return [path]


def mesh_one(path: Path, outdir: Path, args, cfg, callback=None) -> dict:
    """Mesh one input file; returns the JSON summary of what was written."""
    from ._io import write_text_atomic
    from .export import export
    from .pipeline import mesh_surface, mesh_voxels
    from .surface import load_surface
    from .voxelize import load_voxels

    name = path.stem
    t0 = time.perf_counter()
    if args.for_sim:
        from .sim import generate_sim_body, write_sim_outputs

        source = str(path)
        if getattr(args, "up", "z") != "z" and path.suffix.lower() not in VOXEL_SUFFIXES:
            v, f = load_surface(path)
            source = (v @ UP_ROTATIONS[args.up].T, f)
        body = generate_sim_body(source, resolution=args.resolution, target_tets=args.target_tets,
                                 device=args.device, seed=args.seed, scale=args.scale, config=cfg, name=name)
        files = write_sim_outputs(body, outdir, name)
        q = body.quality if isinstance(body.quality, dict) else body.quality.to_dict()
        return {"input": str(path), "name": name, "tet_count": body.tet_count,
                "files": {k: str(v) for k, v in files.items()}, "wall_time_s": time.perf_counter() - t0,
                "inverted_tets": q.get("report", q).get("inverted_tets", q.get("flipped_tets"))}
    resolution = args.resolution or 32
    if path.suffix.lower() in VOXEL_SUFFIXES:
        res = mesh_voxels(load_voxels(path), config=cfg, device=args.device, seed=args.seed, callback=callback,
                          closest=getattr(args, "closest", "smooth"))
    else:
        v, f = load_surface(path)
        res = mesh_surface(v, f, resolution=resolution, config=cfg, device=args.device, seed=args.seed,
                           callback=callback)
    fmt = args.format
    suffix = {"vtu": ".vtu", "msh": ".msh", "gmsh": ".msh", "gmsh41": ".msh", "gmsh22": ".v22.msh",
              "abaqus": ".inp", "inp": ".inp", "medit": ".mesh", "mesh": ".mesh"}.get(fmt)
    if suffix is None:
        raise NvmgError(f"unknown --format {fmt!r} (vtu, msh, gmsh22, abaqus, medit)")
    mesh_path = export(res.mesh, outdir / f"{name}{suffix}", format=None if fmt in ("vtu", "msh") else fmt)
    report = res.report.to_dict()
    report["wall_time_s"] = time.perf_counter() - t0
    report["input"] = str(path)
    qpath = write_text_atomic(outdir / f"{name}.quality.json", json.dumps(report, indent=2))
    return {"input": str(path), "name": name, "tet_count": res.mesh.tet_count,
            "files": {"mesh": str(mesh_path), "quality": str(qpath)}, "wall_time_s": report["wall_time_s"],
            "inverted_tets": report["inverted_tets"], "chamfer": report["chamfer"],
            "tet_aspect_ratio_max": report["tet_aspect_ratio"]["max"],
            "dihedral_min_deg": report["dihedral_deg"]["min"],
            "tri_aspect_ratio_mean": report["tri_aspect_ratio"]["mean"]}


_JOB_KEYS = ("for_sim", "resolution", "target_tets", "device", "seed", "scale", "format", "up")


def _mesh_job(path: str, outdir: str, opts: dict, cfg) -> tuple[str, object]:
    """One batch item, run in a worker: ``("ok", summary)`` or ``("error", message)``.

    Errors travel as text: exception objects with extra fields do not always unpickle.
    """
    try:
        return "ok", mesh_one(Path(path), Path(outdir), argparse.Namespace(**opts), cfg)
    except NvmgError as exc:
        return "error", str(exc)
    except Exception as exc:  # noqa: BLE001 - a crash in one item must not lose the others
        return "error", f"{type(exc).__name__}: {exc}"


def run_batch(inputs: list[Path], outdir: Path, args, cfg, *, progress=None) -> tuple[list, list]:
    """Mesh many inputs on local processes or a Dask cluster; failed items are retried once.

    Returns ``(summaries, failures)``; inputs whose outputs exist are skipped (``"skipped": True``).
    """
    from .data.distributed import Runner

    opts = {k: getattr(args, k) for k in _JOB_KEYS}
    todo, summaries, failures = [], [], []
    for p in inputs:
        if _done(p, outdir, args.for_sim):
            summaries.append({"input": str(p), "name": p.stem, "skipped": True})
            if progress:
                progress()
        else:
            todo.append(p)
    workers = args.workers if args.workers is not None else max(1, min(len(todo), _cpu_count()))
    with Runner(workers=workers, scheduler=args.scheduler) as runner:
        for attempt in (1, 2):
            futures = {runner.submit(_mesh_job, str(p), str(outdir), opts, cfg): p for p in todo}
            retry = []
            for fut in runner.as_completed(futures):
                status, value = fut.result()
                if status == "ok":
                    summaries.append(value)
                    if progress:
                        progress()
                elif attempt == 1:
                    retry.append(futures[fut])
                else:
                    failures.append({"input": str(futures[fut]), "error": value, "attempts": 2})
                    if progress:
                        progress()
            todo = retry
            if not todo:
                break
    summaries.sort(key=lambda s: s["input"])
    return summaries, failures


def _cpu_count() -> int:
    import os

    return os.cpu_count() or 1


def _done(path: Path, outdir: Path, for_sim: bool) -> bool:
    name = path.stem
    need = [f"{name}.quality.json"] + ([f"{name}.xml", f"{name}.msh"] if for_sim else [])
    return all((outdir / n).is_file() for n in need)


def run(args: argparse.Namespace) -> int:
    """Mesh every input; print a summary."""
    from .config import dumps_toml

    cfg = _resolve_config(args)
    if args.print_config:
        print(dumps_toml(cfg), end="")
        return 0
    inputs = _inputs(Path(args.input))
    outdir = Path(args.output)
    batch = len(inputs) > 1 or Path(args.input).is_dir()
    show = not args.quiet and sys.stderr.isatty()
    summaries, failures = [], []
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(inputs) if batch else cfg.steps, desc="mesh", unit="shape" if batch else "step",
                   file=sys.stderr)
    callback = None
    if bar is not None and not batch:
        def callback(log):
            bar.update(1)
            bar.set_postfix(dist=f"{log.max_distance:.2e}")
    if batch:
        summaries, failures = run_batch(inputs, outdir, args, cfg,
                                        progress=(lambda: bar.update(1)) if bar is not None else None)
    else:
        summaries.append(mesh_one(inputs[0], outdir, args, cfg, callback))
    if bar is not None:
        bar.close()
    if args.json:
        print(json.dumps({"results": summaries, "failures": failures}))
    elif not args.quiet:
        for s in summaries:
            if s.get("skipped"):
                print(f"{s['name']}: skipped (outputs exist)")
            else:
                extra = ""
                if "chamfer" in s:
                    extra = (f", tet AR max {s['tet_aspect_ratio_max']:.2f}, min dihedral "
                             f"{s['dihedral_min_deg']:.1f} deg, chamfer {s['chamfer']:.2e}")
                print(f"{s['name']}: {s['tet_count']} tets, {s['inverted_tets']} inverted{extra}, "
                      f"{s['wall_time_s']:.2f} s -> {', '.join(s['files'].values())}")
    for f_ in failures:
        print(f"{Path(f_['input']).name}: FAILED: {f_['error']}", file=sys.stderr)
    return 1 if failures else 0

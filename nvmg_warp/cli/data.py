"""``nvmg-warp data``: procedural shapes, voxel datasets, sharded training data, real meshes, figures.

Examples::

    nvmg-warp data shapes --category chair -n 16 --seed 0 -o shapes/
    nvmg-warp data shapes --category all -n 4 -o shapes/
    nvmg-warp data voxels --category all -n 1000 --resolution 32 -o voxels.npz --workers 2
    nvmg-warp data build --source procedural --categories chair,table -n 100 -o ds/ --workers 2
    nvmg-warp data build --source /data/ShapeNet -o ds/ --scheduler tcp://host:8786
    nvmg-warp data collect --package pybullet_data -o meshes/
    nvmg-warp data figure --category chair -o docs/img/shapes_chair.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nvmg_warp.errors import NvmgError

from . import add_common_args


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the ``data`` sub-subcommands."""
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION")

    p = sub.add_parser("shapes", help="write procedural shapes as DIR/<category>_<i>.obj")
    p.add_argument(
        "--category", default="chair", help="chair, table, lamp, bench, airplane, a comma list, or all"
    )
    p.add_argument("-n", type=int, default=16, help="shapes per category (default: 16)")
    p.add_argument("-o", "--output", required=True, help="output folder")
    add_common_args(p)
    p.set_defaults(_data_run=_run_shapes)

    p = sub.add_parser(
        "voxels", help="occupancy grids of procedural shapes as one .npz (key 'voxels', packed)"
    )
    p.add_argument("--category", default="all")
    p.add_argument("-n", type=int, default=100, help="shapes per category")
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("-o", "--output", required=True, help="output .npz")
    add_common_args(p)
    p.set_defaults(_data_run=_run_voxels)

    p = sub.add_parser("build", help="build a sharded training dataset (voxels + closest-point samples)")
    p.add_argument("--source", default="procedural", help="'procedural' or a folder of meshes")
    p.add_argument("--categories", default="all", help="procedural categories (comma list or all)")
    p.add_argument(
        "-n", type=int, default=100, help="procedural shapes per category; with a folder: at most n files"
    )
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument(
        "--samples", type=int, default=75_000, help="closest-point queries per shape (default 75000)"
    )
    p.add_argument("--surface-points", type=int, default=2048)
    p.add_argument("--shard-size", type=int, default=32)
    p.add_argument("--split", default="0.8,0.1,0.1", help="train,val,test fractions")
    p.add_argument("--voxelizer", choices=("foundation", "parity"), default="foundation")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: all cores)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address: run items on that cluster")
    p.add_argument("-o", "--output", required=True, help="dataset folder")
    add_common_args(p)
    p.set_defaults(_data_run=_run_build)

    p = sub.add_parser("collect", help="copy meshes shipped in an installed PyPI package (licenses noted)")
    p.add_argument("--package", default="pybullet_data")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("-o", "--output", required=True)
    add_common_args(p)
    p.set_defaults(_data_run=_run_collect)

    p = sub.add_parser("check", help="read every mesh of a folder and report unreadable files")
    p.add_argument("folder")
    add_common_args(p)
    p.set_defaults(_data_run=_run_check)

    p = sub.add_parser("figure", help="picture grid of 16 procedural samples per category")
    p.add_argument("--category", default="chair")
    p.add_argument("-n", type=int, default=16)
    p.add_argument("-o", "--output", required=True, help="PNG path; with several categories a folder")
    add_common_args(p)
    p.set_defaults(_data_run=_run_figure)


def run(args: argparse.Namespace) -> int:
    """Dispatch to the chosen action."""
    fn = getattr(args, "_data_run", None)
    if fn is None:
        raise NvmgError("missing action: shapes, voxels, build, collect, check or figure")
    return fn(args)


def _say(args, msg: str) -> None:
    if not args.quiet:
        print(msg)


def _bar(args, total: int, desc: str):
    if args.quiet or not sys.stdout.isatty():
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="shape")


def _run_shapes(args) -> int:
    from nvmg_warp._io import write_atomic
    from nvmg_warp.data.procedural import check_count, generate_shape, resolve_categories

    cats = resolve_categories(args.category)
    check_count(args.n)
    out = Path(args.output)
    bar = _bar(args, len(cats) * args.n, "shapes")
    written = 0
    for cat in cats:
        for i in range(args.n):
            mesh = generate_shape(cat, args.seed + i)
            write_atomic(out / f"{cat}_{i}.obj", lambda p, m=mesh: m.export(p, file_type="obj"))
            written += 1
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    _say(args, f"wrote {written} shapes to {out}")
    return 0


def _run_voxels(args) -> int:
    import numpy as np

    from nvmg_warp._io import write_atomic
    from nvmg_warp.data.procedural import resolve_categories
    from nvmg_warp.data.voxels import generate_voxel_dataset

    cats = resolve_categories(args.category)
    grids = generate_voxel_dataset(cats, args.n, args.seed, args.resolution, workers=args.workers)
    labels = np.repeat(np.array(cats), args.n)
    seeds = np.tile(np.arange(args.seed, args.seed + args.n), len(cats))

    def _save(p):
        with open(p, "wb") as fh:
            np.savez_compressed(
                fh,
                voxels=np.packbits(grids.reshape(len(grids), -1), axis=1),
                resolution=np.int64(args.resolution),
                categories=labels,
                seeds=seeds,
            )

    write_atomic(args.output, _save)
    _say(
        args,
        f"wrote {len(grids)} grids of {args.resolution}^3 to {args.output} "
        f"(unpack: np.unpackbits(z['voxels'], axis=1).reshape(-1, r, r, r))",
    )
    return 0


def _run_build(args) -> int:
    from nvmg_warp.data.dataset import SampleConfig, build_dataset, folder_items, procedural_items

    try:
        fractions = tuple(float(x) for x in args.split.split(","))
    except ValueError as exc:
        raise NvmgError(f"--split must be three comma-separated numbers, got {args.split!r}") from exc
    if len(fractions) != 3:
        raise NvmgError(f"--split must be three comma-separated numbers, got {args.split!r}")
    if args.source == "procedural":
        items = procedural_items(args.categories, args.n, args.seed)
        source = f"procedural:{args.categories}"
    else:
        if args.n < 1:
            raise NvmgError(f"-n must be >= 1, got {args.n}")
        items = folder_items(args.source, limit=args.n)
        source = str(Path(args.source).resolve())
    config = SampleConfig(
        resolution=args.resolution,
        samples=args.samples,
        surface_points=args.surface_points,
        voxelizer=args.voxelizer,
    )
    bar = _bar(args, len(items), "build")
    errors: list[str] = []

    def callback(ev: dict) -> None:
        if ev.get("error"):
            errors.append(
                f"{ev['key']}: {ev['error']}" + (" (retrying)" if ev["retry"] else " (failed twice)")
            )
        if bar is not None:
            bar.n = ev["done"]
            bar.refresh()

    result = build_dataset(
        items,
        args.output,
        config=config,
        seed=args.seed,
        shard_size=args.shard_size,
        fractions=fractions,
        workers=args.workers,
        scheduler=args.scheduler,
        callback=callback,
        source=source,
    )
    if bar is not None:
        bar.close()
    for line in errors:
        print(line, file=sys.stderr)
    _say(
        args,
        f"{len(result.written)} shard(s) written, {len(result.skipped)} already complete, "
        f"{len(result.failed)} item(s) failed, {result.seconds:.1f} s -> {args.output}",
    )
    if result.failed:
        print(
            f"{len(result.failed)} item(s) failed after a retry (listed in manifest.json); "
            f"rerun to retry them",
            file=sys.stderr,
        )
        return 1
    return 0


def _run_collect(args) -> int:
    from nvmg_warp.data.real import collect_package_meshes

    entries = collect_package_meshes(args.package, args.output, limit=args.limit)
    _say(
        args,
        f"copied {len(entries)} meshes from {args.package} to {args.output} "
        f"(license: {entries[0]['license']}; see SOURCES.json)",
    )
    return 0


def _run_check(args) -> int:
    from nvmg_warp.data.real import load_mesh_folder

    res = load_mesh_folder(args.folder)
    for path, reason in res.failed:
        print(f"unreadable: {path}: {reason}", file=sys.stderr)
    _say(args, f"{len(res.meshes)} readable, {len(res.failed)} unreadable mesh file(s) in {args.folder}")
    return 1 if res.failed else 0


def _run_figure(args) -> int:
    from nvmg_warp.data.procedural import check_count, generate_shapes, resolve_categories
    from nvmg_warp.data.render import render_grid

    cats = resolve_categories(args.category)
    check_count(args.n)
    out = Path(args.output)
    for cat in cats:
        path = out if (len(cats) == 1 and out.suffix == ".png") else out / f"shapes_{cat}.png"
        meshes = generate_shapes(cat, args.n, args.seed)
        render_grid(meshes, path, titles=[f"{cat} {args.seed + i}" for i in range(args.n)])
        _say(args, f"wrote {path}")
    return 0

"""``nvmg-warp mesh INPUT -o OUTDIR``: mesh a surface or voxel grid into a flip-free tet mesh.

INPUT is a surface (OBJ/STL/PLY/OFF/GLB), a voxel grid (.npy/.binvox/.vox) or a folder of them (each
is meshed; a rerun skips items whose set is complete and was made from the same input with the same
options, ``--force`` redoes them; failures are listed and make the exit code 1). For ``NAME.ext`` it
writes ``OUTDIR/NAME.vtu`` (or each ``--format``) and ``OUTDIR/NAME.quality.json``; with
``--for-sim`` the MuJoCo/FEM set (``NAME.msh``, ``NAME.xml``, ``NAME.body.xml``, ``NAME.vtu``,
``NAME_surface.obj``, ``NAME.quality.json``, ``NAME.png``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import add_common_args
from ._options import add_mesh_args, options_from_args


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``mesh``."""
    parser.add_argument("input", help="surface file, voxel file (.npy/.binvox/.vox) or a folder of them")
    parser.add_argument("-o", "--output", required=True, help="output folder")
    add_mesh_args(parser)
    parser.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_common_args(parser, seed_default=None)


def _line(s: dict) -> str:
    if s.get("skipped"):
        return f"{s['name']}: skipped (outputs are current; --force redoes them)"
    budget = f" (target {s['target_tets']})" if s.get("target_tets") else ""
    chamfer = f", chamfer {s['chamfer']:.2e}" if s.get("chamfer") is not None else ""
    return (f"{s['name']}: {s['tet_count']} tets{budget}, {s['inverted_tets']} inverted, tet AR max "
            f"{s['tet_aspect_ratio_max']:.2f}, min dihedral {s['dihedral_min_deg']:.1f} deg{chamfer}, "
            f"{s['wall_time_s']:.2f} s -> {', '.join(s['files'].values())}")


def dropped_parts_warning(name: str, prep: dict) -> str:
    """The stderr line for a sim body that kept only its largest face-connected part."""
    return (f"warning: {name}: the mesh has {prep.get('parts', prep.get('components'))} face-connected parts; "
            f"the soft body keeps the largest (dropped {prep['dropped_tets']} tets, "
            f"{100 * prep.get('dropped_volume_share', 0.0):.1f} % of the volume; parts joined only at an edge "
            "or a corner would move as hinges in MuJoCo): mesh the parts as separate files, e.g. into one "
            "scene with `nvmg-warp scene`")


def run(args: argparse.Namespace) -> int:
    """Mesh every input; print a summary."""
    from nvmg_warp.jobs import list_inputs, mesh_job, run_batch
    from nvmg_warp.options import options_to_toml

    opts = options_from_args(args)
    if args.print_config:
        print(options_to_toml(opts), end="")
        return 0
    inputs = list_inputs(args.input)
    batch = Path(args.input).is_dir()
    show = not args.quiet and sys.stderr.isatty()
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(inputs) if batch else opts.deform.steps, desc="mesh",
                   unit="shape" if batch else "step", file=sys.stderr)
    try:
        if batch:
            summaries, failures = run_batch(inputs, args.output, opts,
                                            progress=(lambda: bar.update(1)) if bar is not None else None)
        else:
            callback = None
            if bar is not None:
                def callback(log):
                    bar.update(1)
                    bar.set_postfix(dist=f"{log.max_distance:.2e}")
            summaries, failures = [mesh_job(inputs[0], args.output, opts, callback=callback)], []
    finally:
        if bar is not None:
            bar.close()
    if args.json:
        print(json.dumps({"results": summaries, "failures": failures}))
    elif not args.quiet:
        for s in summaries:
            print(_line(s))
    for s in summaries:  # on stderr, even with --json/--quiet: a part of the input is not in the body
        if s.get("dropped_tets"):
            print(dropped_parts_warning(s["name"], s), file=sys.stderr)
    for f_ in failures:
        print(f"{Path(f_['input']).name}: FAILED: {f_['error']}", file=sys.stderr)
    return 1 if failures else 0

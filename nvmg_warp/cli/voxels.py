"""``nvmg-warp voxels edit|convert|info``: edit voxel shapes (paper §4.4) and move them between formats.

Grid files are ``.npy`` (bool, [x, y, z], y up: what ``nvmg-warp generate`` writes), ``.binvox`` and
MagicaVoxel ``.vox`` (z up in the file; read into and written from the same y-up frame). The edited
grid is an ordinary grid: ``--mesh`` (or ``nvmg-warp mesh OUT``) meshes it with the same guarantees as a
generated one (positive-volume tets, checked).

Examples::

    # the legs of chair B under chair A, then A's back replaced by C's, written for MagicaVoxel
    nvmg-warp voxels edit A.npy --take legs B.vox --take back C.npy -o chair.vox --mesh chair.msh
    # cut everything right of the middle, add B's left half, blend 30 % of D in
    nvmg-warp voxels edit A.npy --remove 'x>0.5' --add B.npy 'x>0.5' --mix D.npy 0.3 -o out.npy
    nvmg-warp voxels convert chair_0.npy chair_0.vox
    nvmg-warp voxels info chair.vox --json
"""

from __future__ import annotations

import argparse
import json
import textwrap
from pathlib import Path

import numpy as np

from nvmg_warp.errors import InvalidVoxelError, NvmgError

REGION_HELP = ("REGION: legs | seat | back (furniture parts around the seat slab, the fullest horizontal "
               "layers), all, box:X0,Y0,Z0,X1,Y1,Z1 (fractions 0..1 of each axis, y up), x<F, x>F, y<F, y>F, "
               "z<F, z>F (half-spaces, quote them in a shell), part:K (K-th largest 6-connected part)")


class _Op(argparse.Action):
    """Collect the edit operations in command-line order into ``namespace.ops``."""

    def __call__(self, parser, namespace, values, option_string=None):
        ops = list(getattr(namespace, "ops", None) or [])
        ops.append((self.dest, list(values) if isinstance(values, list) else [values]))
        namespace.ops = ops


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register ``voxels`` and its actions ``edit``, ``convert``, ``info``."""
    from . import add_common_args

    sub = parser.add_subparsers(dest="voxels_command", metavar="ACTION")
    ed = sub.add_parser("edit", help="add, remove, transplant and mix parts of voxel shapes",
                        description=textwrap.fill("Apply the operations in the order given to BASE and write "
                                                  "the result. " + REGION_HELP + ". A donor of another "
                                                  "resolution is resampled to BASE's.", 100),
                        formatter_class=argparse.RawDescriptionHelpFormatter,
                        epilog=__doc__.split("Examples::", 1)[1])
    ed.add_argument("base", help="grid to edit (.npy, .binvox, .vox)")
    ed.add_argument("--take", nargs=2, metavar=("REGION", "FILE"), action=_Op, dest="take",
                    help="replace BASE's REGION by FILE's; legs/seat/back are fitted (legs stretched to BASE's "
                         "seat height, a back stood on BASE's seat)")
    ed.add_argument("--add", nargs="+", metavar=("FILE", "REGION"), action=_Op, dest="add",
                    help="add FILE's voxels (inside REGION of FILE, default all) at the same place")
    ed.add_argument("--remove", metavar="REGION", action=_Op, dest="remove", help="remove REGION")
    ed.add_argument("--mix", nargs="+", metavar=("FILE", "WEIGHT"), action=_Op, dest="mix",
                    help="blend with FILE by signed distance, WEIGHT of FILE in [0, 1] (default 0.5)")
    ed.add_argument("-o", "--output", required=True, help="edited grid (.npy, .binvox or .vox; .vox colours "
                                                          "BASE voxels 1 and donated voxels 2)")
    ed.add_argument("--allow-parts", action="store_true",
                    help="keep every connected part (default: keep the largest 26-connected one and say so)")
    ed.add_argument("--mesh", default=None, metavar="PATH",
                    help="also mesh the result (nvmg_warp.pipeline.mesh_voxels) into PATH (.msh, .vtu, ...) "
                         "and print its quality")
    ed.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    add_common_args(ed)
    conv = sub.add_parser("convert", help="convert a grid between .npy, .binvox and .vox")
    conv.add_argument("input")
    conv.add_argument("output")
    info = sub.add_parser("info", help="print size, filled voxels, connected parts and seat slab of a grid")
    info.add_argument("input")
    info.add_argument("--json", action="store_true", help="print JSON")
    parser.set_defaults(ops=None)


def _load(path: str) -> np.ndarray:
    from nvmg_warp.voxelize import load_voxels

    return load_voxels(path).occupancy


def _write(path: str, occ: np.ndarray, donated: np.ndarray | None = None) -> Path:
    from nvmg_warp.voxelize import VoxelGrid, save_voxels

    if Path(path).suffix.lower() == ".vox":
        from nvmg_warp.vox import write_vox

        colors = occ.astype(np.uint8)
        if donated is not None:
            colors[donated & occ] = 2
        return write_vox(path, colors)
    return save_voxels(path, VoxelGrid.unit(occ))


def _info(occ: np.ndarray) -> dict:
    from nvmg_warp import edit

    _, sizes = edit.components(occ)
    out = {"shape": list(occ.shape), "filled_voxels": int(occ.sum()), "parts_6_connected": int(len(sizes)),
           "part_sizes": [int(s) for s in sizes[:8]]}
    if occ.any():
        out["seat_slab_y"] = list(edit.seat_slab(occ))
    return out


def run_edit(args: argparse.Namespace) -> dict:
    """Apply ``args.ops`` to ``args.base``; write the result (and mesh); return the summary."""
    from nvmg_warp import edit

    occ = _load(args.base)
    donated = np.zeros_like(occ)
    steps = []
    for op, vals in args.ops or []:
        if op == "take":
            region, path = vals
            occ, placed = edit.take_part(occ, _load(path), region)
            donated = (donated & occ) | placed
        elif op == "add":
            if len(vals) > 2:
                raise NvmgError(f"--add takes FILE [REGION], got {vals}")
            new = edit.add(occ, _load(vals[0]), vals[1] if len(vals) > 1 else "all")
            donated |= new & ~occ
            occ = new
        elif op == "remove":
            occ = edit.remove(occ, vals[0])
            donated &= occ
        elif op == "mix":
            if len(vals) > 2:
                raise NvmgError(f"--mix takes FILE [WEIGHT], got {vals}")
            try:
                weight = float(vals[1]) if len(vals) > 1 else 0.5
            except ValueError:
                raise NvmgError(f"--mix weight must be a number in [0, 1], got {vals[1]!r}") from None
            new = edit.mix(occ, _load(vals[0]), weight)
            donated = (donated & new) | (new & ~occ)
            occ = new
        steps.append({"op": op, "args": vals, "filled_voxels": int(occ.sum())})
    if not steps:
        raise NvmgError("voxels edit: give at least one of --take, --add, --remove, --mix")
    parts = edit.components(occ, connectivity=26)[1]
    dropped = 0
    if len(parts) > 1 and not args.allow_parts:
        dropped = int(parts[1:].sum())
        occ = edit.keep_largest(occ)
        donated &= occ
    if not occ.any():
        raise InvalidVoxelError("the edit left an empty grid; nothing written")
    out = _write(args.output, occ, donated)
    summary = {"output": str(out), "steps": steps, "parts_26_connected": int(len(parts)),
               "dropped_voxels": dropped, **_info(occ), "donated_voxels": int(donated.sum())}
    if args.mesh:
        from nvmg_warp.export import export
        from nvmg_warp.pipeline import mesh_voxels
        from nvmg_warp.voxelize import VoxelGrid

        res = mesh_voxels(VoxelGrid.unit(occ), device=args.device, seed=args.seed)
        path = export(res.mesh, args.mesh)
        rep = res.report.to_dict()
        summary["mesh"] = {"path": str(path), "tet_count": int(res.mesh.tet_count),
                           "inverted_tets": int(rep["inverted_tets"]), "chamfer": rep["chamfer"]}
    return summary


def run(args: argparse.Namespace) -> int:
    """Dispatch ``voxels edit|convert|info``; returns the exit code."""
    cmd = getattr(args, "voxels_command", None)
    if cmd == "edit":
        s = run_edit(args)
        if args.json:
            print(json.dumps(s, indent=1))
        elif not getattr(args, "quiet", False):
            if s["dropped_voxels"]:
                print(f"note: the edit made {s['parts_26_connected']} parts; kept the largest, dropped "
                      f"{s['dropped_voxels']} voxels (--allow-parts keeps them)")
            print(f"{s['output']}: {s['filled_voxels']} voxels ({s['donated_voxels']} donated), "
                  f"{s['parts_6_connected']} part(s)")
            if "mesh" in s:
                m = s["mesh"]
                print(f"{m['path']}: {m['tet_count']} tets, {m['inverted_tets']} inverted")
        return 0
    if cmd == "convert":
        out = _write(args.output, _load(args.input))
        print(f"{args.input} -> {out}")
        return 0
    if cmd == "info":
        s = {"input": args.input, **_info(_load(args.input))}
        print(json.dumps(s, indent=1) if args.json else "\n".join(f"{k}: {v}" for k, v in s.items()))
        return 0
    raise NvmgError("voxels: choose an action: edit, convert or info (see nvmg-warp voxels --help)")

"""``nvmg-warp quality FILE``: print the quality report of a tet mesh file."""

from __future__ import annotations

import argparse
import json

from .cli import add_common_args


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``quality``."""
    parser.add_argument("file", help="tet mesh file meshio reads (.vtu, .msh, .mesh, .inp, ...)")
    parser.add_argument("--reference", default=None, help="reference surface for the Chamfer distance")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_common_args(parser)


def run(args: argparse.Namespace) -> int:
    """Measure the file and print the report."""
    from .mesh_io import load_tet_mesh
    from .quality import quality_report
    from .surface import load_surface

    mesh = load_tet_mesh(args.file)
    # the boundary is recomputed from the tets: a stored surface block may be partial
    mesh.surface_faces = None
    ref = load_surface(args.reference) if args.reference else None
    report = quality_report(mesh, reference=ref, seed=args.seed)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(report.summary())
    return 0

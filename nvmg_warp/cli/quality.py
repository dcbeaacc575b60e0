"""``nvmg-warp quality FILE``: print the quality report of a tet mesh file."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from nvmg_warp.errors import NvmgError

from . import add_common_args


def add_args(parser: argparse.ArgumentParser) -> None:
    """Register the flags of ``quality``."""
    parser.add_argument("file", help="tet mesh file meshio reads (.vtu, .msh, .mesh, .inp, ...)")
    parser.add_argument("--reference", default=None,
                        help="reference surface for the Chamfer distance (taken into the mesh's frame with the "
                             "'frame' of NAME.quality.json beside FILE, when there is one)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_common_args(parser)


def _to_mesh_frame(points, path: Path):
    """Map reference points into the frame of the mesh at ``path`` (``--scale/--up/placement`` of its job)."""
    import numpy as np

    from nvmg_warp.export.bundle import read_report

    stem = path.name.split(".")[0]
    report = read_report(path.with_name(f"{stem}.quality.json"))
    frame = None if report is None else report.get("frame")
    if frame is None:
        return points
    m = np.asarray(frame, dtype=np.float64)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise NvmgError(f"{stem}.quality.json: 'frame' must be a finite 4x4 matrix")
    return np.asarray(points, dtype=np.float64) @ m[:3, :3].T + m[:3, 3]


def run(args: argparse.Namespace) -> int:
    """Measure the file and print the report."""
    from nvmg_warp.mesh_io import load_tet_mesh
    from nvmg_warp.quality import quality_report
    from nvmg_warp.surface import load_surface

    mesh = load_tet_mesh(args.file)
    # the boundary is recomputed from the tets: a stored surface block may be partial
    mesh.surface_faces = None
    ref = load_surface(args.reference) if args.reference else None
    if ref is not None:
        ref = (_to_mesh_frame(ref[0], Path(args.file)), ref[1])
    report = quality_report(mesh, reference=ref, seed=args.seed)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(report.summary())
    return 0

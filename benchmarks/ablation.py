"""Loss ablation of the deformation (paper appendix, tables 3 and 4) on real meshes.

Variants: one-step closest-point mapping; L_proj; robust L_proj (noise); L_proj + R_smooth;
L_proj + R_orientation; L_proj + R_smooth + R_orientation; All (+ noise) -- the paper's energy -- and
All + R_distortion (the scale-invariant AMIPS shape term, our defaults).  The variants without the
orientation term also run without the flip-free step bound (``flip_guard=False``), as in the paper,
where only the barrier prevents flips.  Table: triangle and tet aspect ratio (mean of means / median of
mins / median of maxes, as in the paper), min dihedral (median), flipped triangles and tets and
self-intersecting triangle pairs (means over meshes), Chamfer (median, unit cube of the input).

    /work/venv/bin/python benchmarks/ablation.py [--res 32] [--meshes a.obj b.obj ...] [--no-selfint]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _harness import dev_mesh_paths, load, make_template  # noqa: E402

from nvmg_warp.closest import SurfaceClosestPoint  # noqa: E402
from nvmg_warp.config import DeformConfig  # noqa: E402
from nvmg_warp.optim import deform  # noqa: E402

_OFF = dict(weight_edge=0.0, weight_laplacian=0.0, weight_normal=0.0)
_NO_DIST = dict(weight_distortion=0.0)


def variants(base: DeformConfig) -> dict[str, DeformConfig | None]:
    """The paper's ablation rows as configs (None = one-step closest-point mapping), plus our distortion term.

    The paper's rows run without the distortion term (the paper's energy); "All (paper)" is the paper's
    full energy with our schedule, "All + R_distortion" the defaults.
    """
    no_orient = dict(weight_orientation=0.0, flip_guard=False)
    return {
        "one-step closest-point mapping": None,
        "L_proj": base.replace(**_OFF, **no_orient, **_NO_DIST, noise_k0=0.0),
        "robust L_proj": base.replace(**_OFF, **no_orient, **_NO_DIST),
        "L_proj + R_smooth": base.replace(**no_orient, **_NO_DIST, noise_k0=0.0),
        "L_proj + R_orientation": base.replace(**_OFF, **_NO_DIST, noise_k0=0.0),
        "L_proj + R_smooth + R_orientation": base.replace(**_NO_DIST, noise_k0=0.0),
        "All (paper)": base.replace(**_NO_DIST),
        "All + R_distortion (defaults)": base,
    }


def evaluate(points, tpl, v, f, *, selfint: bool) -> dict:
    from nvmg_warp import quality as q

    t = tpl.mesh.tets
    sf = tpl.surface_faces
    a = points[t[:, 0]]
    det = np.einsum("ij,ij->i", points[t[:, 1]] - a, np.cross(points[t[:, 2]] - a, points[t[:, 3]] - a))
    good = det > 0
    tar = q.tet_aspect_ratio(points, t)
    tri = q.tri_aspect_ratio(points, sf)
    dih = q.dihedral_angles(points, t[good]) if good.any() else np.array([0.0])
    dih = np.nan_to_num(dih, nan=0.0)  # a zero-area face (collapsed tet) gives nan: its dihedral angle is 0 deg
    tri_f = tri[np.isfinite(tri)]
    out = dict(tri_mean=float(np.mean(tri_f)), tri_min=float(np.min(tri_f)), tri_max=float(np.max(tri)),
               tet_mean=float(np.mean(np.where(good, tar, np.nan)[good])) if good.any() else np.inf,
               tet_min=float(np.min(tar[good])) if good.any() else np.inf,
               tet_max=float(np.max(tar)) if good.all() else np.inf,
               min_dih=float(np.min(dih)), tri_flip=int(q.flipped_triangles(points, sf, tpl.mesh.points).sum()),
               tet_flip=int((~good).sum()),
               chamfer=q.chamfer_distance((points, sf), (v, f), samples=10000))
    out["selfint"] = int(len(q.self_intersections(points, sf))) if selfint else -1
    return out


def run(paths, res=32, base=None, selfint=True, device="cpu", log=print):
    base = base or DeformConfig()
    table: dict[str, list[dict]] = {name: [] for name in variants(base)}
    for p in paths:
        v, f = load(p)
        tpl = make_template(v, f, res, device)
        cp = SurfaceClosestPoint(v, f, device=device)
        for name, cfg in variants(base).items():
            t0 = time.perf_counter()
            if cfg is None:
                pts = tpl.mesh.points.copy()
                pts[tpl.surface_vertices] = cp(pts[tpl.surface_vertices])
            else:
                pts = deform(tpl, cp, config=cfg, device=device).points
            row = evaluate(pts, tpl, v, f, selfint=selfint)
            row["seconds"] = time.perf_counter() - t0
            table[name].append(row)
        log(f"  done {Path(p).name}")
    return table


def format_table(table) -> str:
    hdr = (f"{'variant':<36} {'triAR mean/min/max':>22} {'tetAR mean/min/max':>24} {'min dih':>8} "
           f"{'triFlip':>8} {'tetFlip':>8} {'selfint':>8} {'chamfer':>9}")
    lines = [hdr, "-" * len(hdr)]
    for name, rows in table.items():
        if not rows:
            continue
        def col(k):
            return np.array([r[k] for r in rows], dtype=np.float64)
        tet_mean = col("tet_mean")
        lines.append(
            f"{name:<36} {np.mean(col('tri_mean')):>7.2f}/{np.median(col('tri_min')):.2f}/"
            f"{np.median(col('tri_max')):<8.2f} {np.mean(tet_mean[np.isfinite(tet_mean)]):>7.2f}/"
            f"{np.median(col('tet_min')):.2f}/{np.median(col('tet_max')):<9.2f} {np.nanmedian(col('min_dih')):>8.1f} "
            f"{np.mean(col('tri_flip')):>8.1f} {np.mean(col('tet_flip')):>8.1f} {np.mean(col('selfint')):>8.1f} "
            f"{np.median(col('chamfer')):>9.2e}")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, default=32)
    ap.add_argument("--meshes", nargs="*", default=None)
    ap.add_argument("--no-selfint", action="store_true", help="skip the (slower) self-intersection count")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    paths = args.meshes or dev_mesh_paths()
    table = run(paths, args.res, selfint=not args.no_selfint, device=args.device)
    print(f"\n{len(paths)} meshes at {args.res}^3 (tetAR max = inf when tets are inverted)")
    print(format_table(table))


if __name__ == "__main__":
    main()

"""Surface fidelity of the mesher (issue 13): Chamfer, Hausdorff, sharp features, thin parts, tet quality.

Composes the stages as ``pipeline.mesh_surface`` does (voxelize -> [thin-part fix] -> template ->
[feature-aware targets] -> deform -> measure), so the levers can be switched from the command line
before the pipeline wires them.  Prints one row per mesh and the median and worst of each figure.

    python benchmarks/fidelity.py [--meshes DIR_OR_FILES ...] [--cad] [--corpus] [--only NAME ...]
        [--resolution 32] [--targets closest|flat|feature|fit] [--thin] [--set key=value ...]
        [--qef key=value ... | --no-qef] [--ls key=value ... | --no-ls] [--trim 0|1|auto]
        [--trim-select main|final] [--diag] [--json out.json]

With ``--targets fit`` the whole close-fit stage runs (``targets.fit_surface``); ``--no-qef`` turns its
tangent-plane (QEF) stage off, ``--qef`` sets that stage's arguments (``targets.qef_stage``: steps,
samples_per_vertex, cutoff, radius, ...), ``--trim 1`` takes the distance band's dilation of solid parts
off the grid first (``thin.trim_band``), ``--trim auto`` only where the untrimmed fit bridges grooves (and
keeps the nearer of the two fits); ``--no-ls`` turns the least-squares stage off, ``--ls`` sets its
arguments (``targets.ls_stage``: rounds, steps, snap_max_aspect, trust, mu, ...).  ``--diag`` adds where the
Chamfer comes from: its two directed halves, the share of each carried by points more than half a cell
away, and the median and 90th-percentile distances in cells.

``--cad`` adds the sharp-edged parts made here with manifold3d (a rotated cube, a gear, a lego-like
brick, a thin rod, a plate and a sheet); for those the sharp-feature figure (the largest distance from a
point of an input edge with a normal turn > 60 deg to the output surface, in cells) and the thin-part
figures are printed as well.  Lengths are in units of the input's longest bounding-box side (the unit
box), except the ``/cell`` columns.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

DEV = "/work/shared/data/dev-meshes"


# ------------------------------------------------------------------------------------------- shapes


def _manifold_mesh(m) -> tuple[np.ndarray, np.ndarray]:
    mm = m.to_mesh()
    return np.asarray(mm.vert_properties[:, :3], dtype=np.float64), np.asarray(mm.tri_verts, dtype=np.int64)


def cad_shapes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Sharp-edged test parts (manifold3d): name -> (vertices (n,3) f64, faces (m,3) int64), ~unit size."""
    from manifold3d import CrossSection, Manifold

    out = {}
    cube = Manifold.cube([1.0, 1.0, 1.0], center=True)
    out["cube_rot"] = _manifold_mesh(cube.rotate([23.0, 31.0, 17.0]))
    # gear: 12 trapezoidal teeth on a disc, extruded, axis tilted off the grid
    n_teeth, r_root, r_tip = 12, 0.38, 0.5
    pts = []
    for i in range(n_teeth):
        a0 = 2 * np.pi * i / n_teeth
        w = 2 * np.pi / n_teeth
        for frac, r in ((0.0, r_root), (0.2, r_tip), (0.45, r_tip), (0.65, r_root)):
            a = a0 + frac * w
            pts.append((r * np.cos(a), r * np.sin(a)))
    gear = Manifold.extrude(CrossSection([pts]), 0.3).translate([0, 0, -0.15])
    gear = gear - Manifold.cylinder(0.5, 0.12, 0.12, 48).translate([0, 0, -0.25])
    out["gear"] = _manifold_mesh(gear.rotate([11.0, 7.0, 0.0]))
    # lego-like brick: 2x4 studs on a box, hollow underneath
    body = Manifold.cube([1.0, 0.5, 0.3]).translate([-0.5, -0.25, 0.0])
    hollow = Manifold.cube([0.9, 0.4, 0.22]).translate([-0.45, -0.2, -0.01])
    brick = body - hollow
    for i in range(4):
        for j in range(2):
            brick = brick + Manifold.cylinder(0.08, 0.075, 0.075, 32).translate([-0.375 + 0.25 * i,
                                                                                 -0.125 + 0.25 * j, 0.3])
    out["brick"] = _manifold_mesh(brick.rotate([0.0, 0.0, 9.0]))
    # thin parts: a plate 0.02 thick (0.6 cell at 32^3) and a rod 0.025 across, on a block
    plate = Manifold.cube([1.0, 0.8, 0.02], center=True)
    out["thin_plate"] = _manifold_mesh(plate.rotate([0.0, 0.0, 5.0]))
    sheet = Manifold.cube([1.0, 0.8, 0.01], center=True)  # 0.3 cell at 32^3: one voxel layer
    out["thin_sheet"] = _manifold_mesh(sheet.rotate([0.0, 0.0, 5.0]))
    rod = Manifold.cylinder(1.0, 0.0125, 0.0125, 24).rotate([0.0, 90.0, 0.0]).translate([-0.5, 0.0, 0.1])
    block = Manifold.cube([0.3, 0.3, 0.3], center=True).translate([-0.35, 0.0, 0.0])
    out["thin_rod"] = _manifold_mesh(rod + block)
    return out


# ------------------------------------------------------------------------------------------ measures


def sharp_edges(v: np.ndarray, f: np.ndarray, angle_deg: float = 60.0) -> np.ndarray:
    """Edges whose two faces' normals turn by more than ``angle_deg``, shape (k, 2, 3) endpoints, f64."""
    from nvmg_warp.optim import adjacent_face_pairs
    from nvmg_warp.quality import face_normals
    from nvmg_warp.surface import orient_consistently
    from nvmg_warp.targets import weld

    v, f = weld(v, f)  # STL parts have no shared vertices
    f = orient_consistently(v, f)
    n = face_normals(v, f)
    pairs = adjacent_face_pairs(f)
    if len(pairs) == 0:
        return np.zeros((0, 2, 3))
    cos = np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]])
    sharp = pairs[cos < np.cos(np.radians(angle_deg))]
    out = []
    for a, b in sharp:
        shared = np.intersect1d(f[a], f[b])
        if len(shared) == 2:
            out.append(v[shared])
    return np.asarray(out).reshape(-1, 2, 3)


def feature_error(edges: np.ndarray, out_v, out_f, spacing: float, *, within: float | None = None):
    """Largest distance from points on ``edges`` (every ``spacing``) to the surface ``(out_v, out_f)``.

    With ``within`` also the fraction of those points closer than ``within``: ``(max, fraction)``.
    """
    from nvmg_warp.closest import SurfaceClosestPoint

    if len(edges) == 0:
        return float("nan")
    pts = []
    for a, b in edges:
        k = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
        t = np.linspace(0.0, 1.0, k + 1)[:, None]
        pts.append(a + t * (b - a))
    p = np.concatenate(pts)
    c = SurfaceClosestPoint(out_v, out_f, device="cpu")(p)
    d = np.linalg.norm(c - p, axis=1)
    return float(d.max()) if within is None else (float(d.max()), float((d <= within).mean()))


def hausdorff(a, b, *, samples=20000, seed=0) -> float:
    """Symmetric Hausdorff distance (samples plus vertices of both), the reference ``b``'s buried faces left out."""
    from nvmg_warp.closest import SurfaceClosestPoint
    from nvmg_warp.quality import buried_faces, sample_surface

    pa = np.concatenate([sample_surface(*a, samples, seed=seed), np.asarray(a[0])[np.unique(a[1])]])
    pb, fb = sample_surface(*b, samples, seed=seed + 1, return_faces=True)
    buried = buried_faces(np.asarray(b[0], np.float64), np.asarray(b[1]))
    keep = ~buried[fb]
    if keep.sum() >= max(16, samples // 100):
        pb = pb[keep]
        bf = np.asarray(b[1])[~buried]
    else:
        bf = np.asarray(b[1])
    pb = np.concatenate([pb, np.asarray(b[0])[np.unique(bf)]])
    da = np.linalg.norm(SurfaceClosestPoint(*b, device="cpu")(pa) - pa, axis=1).max()
    db = np.linalg.norm(SurfaceClosestPoint(*a, device="cpu")(pb) - pb, axis=1).max()
    return float(max(da, db))


def chamfer_parts(out, ref, cell: float, *, samples=20000, seed=0) -> dict:
    """Where the Chamfer comes from: its two directed halves and the share of far points (``--diag``).

    ``cell`` in the reference's units.  Returns ``cd_out`` (output samples -> input) and ``cd_in`` (input
    samples, buried faces left out -> output), each ``0.5 * mean / extent`` so that ``cd_out + cd_in`` is
    ``quality.chamfer_distance``; ``far_out`` / ``far_in``: the fraction of each half carried by points
    more than half a cell away; ``p50_out`` / ``p50_in``: the median distance [cells].
    """
    from nvmg_warp.quality import _closest_distance, buried_faces, sample_surface

    rv, rf = np.asarray(ref[0], np.float64), np.asarray(ref[1])
    bv = rv[np.unique(rf)]
    extent = float((bv.max(0) - bv.min(0)).max())
    pa = sample_surface(*out, samples, seed=seed)
    pb, fb = sample_surface(rv, rf, samples, seed=seed + 1, return_faces=True)
    keep = ~buried_faces(rv, rf)[fb]
    if keep.sum() >= max(16, samples // 100):
        pb = pb[keep]
    da = _closest_distance(pa, rv, rf)
    db = _closest_distance(pb, *out)
    row = {}
    for key, d in (("out", da), ("in", db)):
        row["cd_" + key] = float(0.5 * d.mean() / extent)
        row["far_" + key] = float(d[d > 0.5 * cell].sum() / max(d.sum(), 1e-300))
        row["p50_" + key] = float(np.median(d) / cell)
        row["p90_" + key] = float(np.percentile(d, 90) / cell)
    row.update(tail_attribution(out, (rv, rf), pa, da, pb, db, cell))
    return row


def tail_attribution(out, ref, pa, da, pb, db, cell: float) -> dict:
    """What the Hausdorff tail is made of (``--diag``): the points more than half a cell off, by kind.

    Input points far from the output: the share lying *inside* the output (``in_far_inside``: a groove, gap or
    hole that the voxel band filled and the surface bridges) and the share within ``cell`` of an input
    sharp edge (``in_far_edge``, normal turn > 60 deg); output points far from the input: the share nearer
    an open boundary of the input than half a cell further than the input itself (``out_far_open``: the
    output closes a hole of an open input).  ``hd_in`` / ``hd_out`` [cells]: the largest distance each way.
    """
    import warp as wp

    from nvmg_warp.quality import edge_face_incidence

    row = {"hd_in": float(db.max() / cell) if len(db) else 0.0, "hd_out": float(da.max() / cell) if len(da) else 0.0}
    far_b = db > 0.5 * cell
    far_a = da > 0.5 * cell
    row["in_far_n"], row["out_far_n"] = int(far_b.sum()), int(far_a.sum())
    if far_b.any():
        ov, of = np.asarray(out[0], np.float64), np.asarray(out[1])
        c0 = ov.mean(axis=0)
        mesh = wp.Mesh(points=wp.array((ov - c0).astype(np.float32), dtype=wp.vec3, device="cpu"),
                       indices=wp.array(of.astype(np.int32).ravel(), dtype=wp.int32, device="cpu"),
                       support_winding_number=True)
        from nvmg_warp.kernels.winding import launch_point_occupancy

        q = pb[far_b]
        inside = wp.zeros(len(q), dtype=wp.int32, device="cpu")
        dist = wp.zeros(len(q), dtype=float, device="cpu")
        launch_point_occupancy(mesh, wp.array((q - c0).astype(np.float32), dtype=wp.vec3, device="cpu"), 1e6,
                               inside, dist)
        row["in_far_inside"] = float(inside.numpy().mean())
        edges = sharp_edges(*ref)
        if len(edges):
            from nvmg_warp.kernels.knn import nearest_within

            pts = np.concatenate([a + np.linspace(0, 1, max(int(np.ceil(np.linalg.norm(b - a) / (0.1 * cell))), 1)
                                                  + 1)[:, None] * (b - a) for a, b in edges])
            d_e, _ = nearest_within(pts, q, cell)
            row["in_far_edge"] = float(np.isfinite(d_e).mean())
        else:
            row["in_far_edge"] = 0.0
    if far_a.any():
        from nvmg_warp.targets import weld

        rv, rf = weld(*ref)  # (STL parts share no vertices: every edge would look open)
        e, counts, _ = edge_face_incidence(rf)
        open_e = e[counts == 1]
        if len(open_e):
            from nvmg_warp.kernels.knn import nearest_within

            a, b = rv[open_e[:, 0]], rv[open_e[:, 1]]
            pts = np.concatenate([a[i] + np.linspace(0, 1, max(int(np.ceil(np.linalg.norm(b[i] - a[i]) /
                                                                               (0.1 * cell))), 1) + 1)[:, None]
                                  * (b[i] - a[i]) for i in range(len(a))])
            q, dq = pa[far_a], da[far_a]
            d_o, _ = nearest_within(pts, q, float(dq.max()) + cell)
            row["out_far_open"] = float((d_o <= dq + 0.5 * cell).mean())
        else:
            row["out_far_open"] = 0.0
    return row


def two_thick_fraction(points, tets, surface_vertices) -> float:
    """Fraction of tets with at least one interior vertex (a slab one tet thick has none)."""
    interior = np.ones(len(points), dtype=bool)
    interior[surface_vertices] = False
    return float(interior[tets].any(axis=1).mean())


# ------------------------------------------------------------------------------------------ pipeline


#: keyword arguments of ``targets.fit_surface`` for ``--targets fit`` (``--qef``, ``--no-qef``)
FIT_ARGS: dict = {}


def mesh_one(v, f, *, resolution, config, targets, thin, device, seed, peel=False):
    """Voxelize -> template -> deform (as ``pipeline.mesh_surface``) with the levers; returns dict of figures."""
    import warp as wp

    from nvmg_warp import quality as q
    from nvmg_warp.closest import SurfaceClosestPoint
    from nvmg_warp.optim import deform
    from nvmg_warp.surface import validate_surface
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import voxelize_mesh

    t0 = time.perf_counter()
    c0 = time.process_time()  # CPU time: the code is single-threaded, so this is the quiet-machine wall time
    fit_info = {}
    v, f = validate_surface(v, f)
    grid = voxelize_mesh(v, f, resolution, device=device)
    if thin:
        from nvmg_warp.thin import thicken_thin_parts

        grid = thicken_thin_parts(grid, v, f, device=device)
    t1 = time.perf_counter()
    if targets == "fit":  # the whole close-fit stage, with its fallback (targets.fit_surface)
        from nvmg_warp.targets import fit_surface

        tpl, res, _, info = fit_surface(grid, v, f, config=config, device=device, seed=seed, **FIT_ARGS)
        runs = info["runs"] + 100 * info["fallback"]
        fit_info = {k: info[k] for k in ("bridged", "trimmed") if k in info}  # --trim auto: its gate and choice
        from nvmg_warp import creases

        tpl, res, flips = creases.after_fit(tpl, res, info, v, f, device=device)  # as pipeline.mesh_surface does
        if flips is not None:
            fit_info.update(flips_added=flips.added, flips_removed=flips.removed)
    elif targets in ("feature", "flat"):  # the levers of nvmg_warp.targets (peel by flat targets, features)
        from nvmg_warp.targets import deform_fitted, fit_template

        tpl, closest = fit_template(grid, v, f, device=device, features=targets == "feature")
        if targets == "feature":  # re-run without the pins that folded the surface
            res, _, runs = deform_fitted(tpl, closest, config=config, device=device, seed=seed)
        else:
            res, runs = deform(tpl, closest, config=config, device=device, seed=seed), 1
    else:
        tpl = voxels_to_tets(grid, peel=peel)
        closest = SurfaceClosestPoint(v, f, device=device)
        res, runs = deform(tpl, closest, config=config, device=device, seed=seed), 1
    wp.synchronize()
    t2 = time.perf_counter()
    c2 = time.process_time()
    p, tets, sf = res.points, tpl.mesh.tets, tpl.surface_faces
    extent = float(np.ptp(v[np.unique(f)], axis=0).max())
    cell = tpl.cell_size / extent
    det = np.einsum("ij,ij->i", p[tets[:, 1]] - p[tets[:, 0]],
                    np.cross(p[tets[:, 2]] - p[tets[:, 0]], p[tets[:, 3]] - p[tets[:, 0]]))
    row = dict(tets=len(tets), inverted=int((det <= 0).sum()),
               tet_ar_max=float(q.tet_aspect_ratio(p, tets).max()),
               dih_min=float(q.dihedral_angles(p, tets).min()),
               tri_ar_mean=float(q.tri_aspect_ratio(p, sf).mean()),
               self_int=int(len(q.self_intersections(p, sf))),
               chamfer=q.chamfer_distance((p, sf), (v, f)),
               hausdorff=hausdorff((p, sf), (v, f)) / extent,
               cell=cell, deform_s=t2 - t1, mesh_s=t2 - t0, mesh_cpu_s=c2 - c0, runs=runs)
    row["hausdorff_cells"] = row["hausdorff"] / cell
    row.update(fit_info)
    return row, (p, tets, sf, tpl)


def _value(key: str, val: str):
    """A ``--qef`` / ``--ls`` value: int for counts, float for numbers, else the string (``kind=ls``)."""
    if key in ("steps", "rounds", "samples_per_vertex", "release", "iterations", "out_samples"):
        return int(val)
    try:
        return float(val)
    except ValueError:
        return val


def _parse_set(items):
    from nvmg_warp.config import DeformConfig

    out = {}
    types = {k: type(getattr(DeformConfig(), k)) for k in DeformConfig.__dataclass_fields__}
    for it in items or []:
        k, _, val = it.partition("=")
        t = types[k]
        out[k] = (val.lower() in ("1", "true", "yes")) if t is bool else t(val)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", nargs="*", default=None, help="folders or .obj files (default: the dev meshes)")
    ap.add_argument("--no-dev", action="store_true", help="do not add the dev meshes by default")
    ap.add_argument("--cad", action="store_true", help="add the manifold3d CAD/thin parts")
    ap.add_argument("--corpus", action="store_true", help="add helper E's corpus (benchmarks/corpus.py, 56 meshes)")
    ap.add_argument("--only", nargs="*", default=None, help="keep meshes whose name contains one of these")
    ap.add_argument("--resolution", type=int, default=32)
    ap.add_argument("--targets", choices=("closest", "flat", "feature", "fit"), default="closest")
    ap.add_argument("--thin", action="store_true", help="thicken thin parts (nvmg_warp.thin)")
    ap.add_argument("--peel", action="store_true", help="voxels_to_tets(peel=True)")
    ap.add_argument("--set", nargs="*", default=None, help="DeformConfig overrides key=value")
    ap.add_argument("--qef", nargs="*", default=None,
                    help="with --targets fit: QEF stage arguments key=value (targets.qef_stage)")
    ap.add_argument("--no-qef", action="store_true", help="with --targets fit: no QEF stage")
    ap.add_argument("--ls", nargs="*", default=None,
                    help="with --targets fit: least-squares stage arguments key=value (targets.ls_stage)")
    ap.add_argument("--no-ls", action="store_true", help="with --targets fit: no least-squares stage")
    ap.add_argument("--no-flips", action="store_true",
                    help="with --targets fit: no crease flips after the fit (nvmg_warp.creases.ENABLED)")
    ap.add_argument("--trim", default=None, help="with --targets fit: fit_surface(trim=...) (0/1/auto)")
    ap.add_argument("--trim-select", choices=("main", "final"), default=None,
                    help="with --trim auto: choose after the main deformations (default) or after the whole fits "
                         "(targets.TRIM_SELECT; session 5: final)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--diag", action="store_true",
                    help="also the Chamfer's two directed halves and the share of points > 0.5 cell away")
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.log_level = 30
    wp.config.quiet = True
    from nvmg_warp.config import DeformConfig
    from nvmg_warp.surface import load_surface

    if args.trim is not None:
        FIT_ARGS["trim"] = "auto" if args.trim == "auto" else bool(int(args.trim))
    if args.trim_select is not None:
        import nvmg_warp.targets as targets_mod

        targets_mod.TRIM_SELECT = args.trim_select
    if args.no_qef:
        FIT_ARGS["qef"] = None
    elif args.qef is not None:
        from nvmg_warp.targets import QEF_STAGE

        q = dict(QEF_STAGE or {})
        for it in args.qef:
            k, _, val = it.partition("=")
            q[k] = _value(k, val)
        FIT_ARGS["qef"] = q
    if args.no_flips:
        import nvmg_warp.creases as creases_mod

        creases_mod.ENABLED = False
    if args.no_ls:
        FIT_ARGS["ls"] = None
    elif args.ls is not None:
        from nvmg_warp.targets import LS_STAGE

        q = dict(LS_STAGE or {})
        for it in args.ls:
            k, _, val = it.partition("=")
            q[k] = _value(k, val)
        FIT_ARGS["ls"] = q
    if args.targets == "fit":  # fit_surface's own settings (targets.fit_config), overrides on top
        from nvmg_warp.targets import fit_config

        cfg = fit_config(**_parse_set(args.set))
    else:
        cfg = DeformConfig().replace(**_parse_set(args.set))
    items: list[tuple[str, np.ndarray, np.ndarray]] = []
    paths = []
    for m in (args.meshes if args.meshes is not None else ([] if args.no_dev else [DEV])):
        p = Path(m)
        paths += sorted(p.glob("*.obj")) if p.is_dir() else [p]
    for p in paths:
        v, f = load_surface(p)
        items.append((p.stem.replace("pybullet__", ""), v, f))
    if args.cad:
        items += [(k, *vf) for k, vf in cad_shapes().items()]
    if args.corpus:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from corpus import load_corpus

        for name, path in load_corpus():
            v, f = load_surface(path)
            items.append((name, v, f))
    if args.only:
        items = [it for it in items if any(s in it[0] for s in args.only)]
    rows = []
    for name, v, f in items:
        row, (p, tets, sf, tpl) = mesh_one(v, f, resolution=args.resolution, config=cfg, targets=args.targets,
                                           thin=args.thin, device=args.device, seed=args.seed, peel=args.peel)
        row["mesh"] = name
        sharp = name in ("cube_rot", "gear", "brick") or (name.startswith("cad_") and "thin" not in name)
        edges = sharp_edges(v, f) if sharp else np.zeros((0, 2, 3))
        if len(edges):
            fe, frac = feature_error(edges, p, sf, 0.05 * tpl.cell_size, within=0.1 * tpl.cell_size)
            row["feature_cells"], row["feature_within"] = fe / tpl.cell_size, frac
        if args.diag:
            row.update(chamfer_parts((p, sf), (v, f), tpl.cell_size))
        if name.startswith("thin_") or name.startswith("cad_thin"):
            row["two_thick"] = two_thick_fraction(p, tets, tpl.surface_vertices)
        rows.append(row)
        print(f"{name:28s} tets {row['tets']:6d} inv {row['inverted']} AR {row['tet_ar_max']:.2f} "
              f"dih {row['dih_min']:.1f} triAR {row['tri_ar_mean']:.3f} SI {row['self_int']} "
              f"CD {row['chamfer']:.2e} HD {row['hausdorff_cells']:.2f} cells"
              + (f" feat {row['feature_cells']:.2f} cells ({100 * row['feature_within']:.0f}% <= 0.1)"
                 if "feature_cells" in row else "")
              + (f" 2-thick {row['two_thick']:.2f}" if "two_thick" in row else "")
              + (f" out/in {row['cd_out']:.1e}/{row['cd_in']:.1e} far {row['far_out']:.2f}/{row['far_in']:.2f}"
                 f" p50 {row['p50_out']:.2f}/{row['p50_in']:.2f} HD out/in {row['hd_out']:.2f}/{row['hd_in']:.2f}"
                 + (f" in-far: inside {row['in_far_inside']:.2f} edge {row['in_far_edge']:.2f}"
                    if "in_far_inside" in row else "")
                 + (f" out-far: open {row['out_far_open']:.2f}" if "out_far_open" in row else "")
                 if "cd_out" in row else "")
              + f" deform {row['deform_s']:.2f}s mesh {row['mesh_s']:.2f}s (cpu {row['mesh_cpu_s']:.2f}s)", flush=True)
    print(f"\nresolution {args.resolution}, targets {args.targets}, thin {args.thin}, peel {args.peel}, "
          f"fit {FIT_ARGS}, "
          f"overrides {args.set or {}}; "
          f"{os.cpu_count()} cores (shared, under load)")
    print("| figure | median | worst |\n|---|---|---|")
    spec = [("inverted tets", "inverted", max, "{:.0f}"), ("tet AR max", "tet_ar_max", max, "{:.2f}"),
            ("min dihedral [deg]", "dih_min", min, "{:.1f}"), ("tri AR mean", "tri_ar_mean", max, "{:.3f}"),
            ("self-int. pairs", "self_int", max, "{:.0f}"), ("Chamfer [unit box]", "chamfer", max, "{:.2e}"),
            ("Hausdorff [cells]", "hausdorff_cells", max, "{:.2f}"),
            ("Chamfer half output->input", "cd_out", max, "{:.2e}"),
            ("Chamfer half input->output", "cd_in", max, "{:.2e}"),
            ("share of out->in from > 0.5 cell", "far_out", max, "{:.2f}"),
            ("share of in->out from > 0.5 cell", "far_in", max, "{:.2f}"),
            ("median distance out->in [cells]", "p50_out", max, "{:.3f}"),
            ("median distance in->out [cells]", "p50_in", max, "{:.3f}"),
            ("largest distance out->in [cells]", "hd_out", max, "{:.2f}"),
            ("largest distance in->out [cells]", "hd_in", max, "{:.2f}"),
            ("far input points inside the output", "in_far_inside", min, "{:.2f}"),
            ("far input points within a cell of a sharp edge", "in_far_edge", max, "{:.2f}"),
            ("far output points at an open input boundary", "out_far_open", min, "{:.2f}"),
            ("sharp-feature error [cells]", "feature_cells", max, "{:.2f}"),
            ("sharp-edge points within 0.1 cell", "feature_within", min, "{:.2f}"),
            ("two-tets-thick fraction", "two_thick", min, "{:.2f}"),
            ("deform [s]", "deform_s", max, "{:.2f}"), ("voxelize..deform [s]", "mesh_s", max, "{:.2f}"),
            ("voxelize..deform CPU time [s]", "mesh_cpu_s", max, "{:.2f}")]
    for label, key, worst, fmt in spec:
        vals = [r[key] for r in rows if key in r]
        if vals:
            wr = worst(range(len(vals)), key=lambda i: vals[i])
            names = [r["mesh"] for r in rows if key in r]
            print(f"| {label} | {fmt.format(float(np.median(vals)))} | {fmt.format(vals[wr])} ({names[wr]}) |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    raise SystemExit(main())

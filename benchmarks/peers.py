"""Peers side by side: fTetWild, TetGen, gmsh, marching cubes and nvmg-warp on the same real meshes.

Run::

    python benchmarks/peers.py [MESH ... | --corpus [N]] [--resolution 32] [--timeout 300] [--out peers.json]
                               [--peers ftetwild,tetgen,gmsh,mc,nvmg] [--device cpu]

Default meshes: ``/work/shared/data/dev-meshes/*.obj`` (some open, multi-part, self-intersecting);
``--corpus [N]``: the real-mesh corpus of ``benchmarks/corpus.py`` (see /work/notes/CORPUS.md).
Every (peer, mesh) run is a subprocess of this script (``--worker``) with a timeout, so a segfault
(TetGen on bad input) or a hang is recorded as a failure instead of ending the benchmark.

Same resolution for all: our mesher fills the longest bounding-box side with ``resolution - 2``
voxels (cell size ``h = L / (resolution - 2)``, Kuhn tets of volume ``h^3 / 6``), so
fTetWild gets ideal edge length ``h``, TetGen a maximum tet volume ``h^3 / 6`` (with its quality
switch, radius-edge <= 2), gmsh a maximum element size ``h``, and marching cubes runs on the same
``resolution^3`` occupancy grid (surface only: no tets).

Metrics (float64, measured on each output; ``nvmg_warp.quality`` when importable, else local code):
success, wall time of the mesher alone [s], tet count, tet aspect ratio (mean / max, 1 = regular),
min dihedral [deg], inverted tets, surface triangle aspect ratio (mean / max), Chamfer and Hausdorff
distance to the input surface (symmetric, point-to-surface on 20k samples per side, divided by the
input's longest bbox side), watertight and manifold boundary. Peers are optional benchmark
dependencies (``pip install pytetwild tetgen gmsh``); missing ones are reported as "not installed".
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PEERS = ("ftetwild", "tetgen", "gmsh", "mc", "nvmg")
DEFAULT_MESHES = "/work/shared/data/dev-meshes/*.obj"
SAMPLES = 20000

# --------------------------------------------------------------------------- input


def load_input(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Surface (V,3) f64, (F,3) int64 with duplicate vertices merged (OBJ seams), as every peer gets it."""
    import trimesh

    m = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    m = trimesh.Trimesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), process=True)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def cell_size(v: np.ndarray, resolution: int) -> float:
    """Cell size h [m] of our mesher at ``resolution`` (padding 1 on each side of the longest axis)."""
    return float((v.max(0) - v.min(0)).max()) / (resolution - 2)


# --------------------------------------------------------------------------- peers (run in the worker)


def _load_ftetwild():
    """The fTetWild extension without pytetwild's __init__ (which imports pyvista, absent here)."""
    try:
        import pytetwild

        return lambda *a: pytetwild.PyfTetWildWrapper.tetrahedralize_mesh(*a)
    except ImportError:
        import importlib.util

        spec = importlib.util.find_spec("pytetwild")
        if spec is None or not spec.submodule_search_locations:
            raise
        folder = Path(list(spec.submodule_search_locations)[0])
        so = sorted(folder.glob("PyfTetWildWrapper*.so"))
        if not so:
            raise
        s = importlib.util.spec_from_file_location("PyfTetWildWrapper", so[0])
        mod = importlib.util.module_from_spec(s)
        s.loader.exec_module(mod)
        return mod.tetrahedralize_mesh


def run_ftetwild(v, f, h, args):
    tet = _load_ftetwild()
    empty = np.zeros((0, 3)), np.zeros((0, 4), np.int32), np.zeros(0)
    pts, tets = tet(v.astype(np.float64), f.astype(np.uint32), True, False, 0.05, h, 1e-3, 10.0,
                    False, args.threads, 80, 6, True, False, False, *empty)
    return {"points": pts, "tets": tets}


def run_tetgen(v, f, h, args):
    import tetgen

    tg = tetgen.TetGen(v, f.astype(np.int32))
    out = tg.tetrahedralize(quality=True, minratio=2.0, fixedvolume=True, maxvolume=h**3 / 6.0, quiet=True,
                            nowarning=True)
    return {"points": out[0], "tets": out[1]}


def run_gmsh(v, f, h, args):
    import gmsh
    import trimesh

    with tempfile.TemporaryDirectory() as d:
        stl = os.path.join(d, "in.stl")
        # ASCII: gmsh 4.15 fails to read some binary STLs that trimesh writes (e.g. jenga.obj)
        Path(stl).write_text(trimesh.exchange.stl.export_stl_ascii(trimesh.Trimesh(v, f, process=False)))
        try:
            tags, coords, etypes, enodes = _gmsh_volume(gmsh, stl, h, args, classify=True)
        except Exception:  # the STL cannot be reparametrised: keep its triangles as the boundary
            tags, coords, etypes, enodes = _gmsh_volume(gmsh, stl, h, args, classify=False)
    pts = np.asarray(coords, np.float64).reshape(-1, 3)
    index = np.zeros(int(np.max(tags)) + 1, np.int64)
    index[np.asarray(tags, np.int64)] = np.arange(len(tags))
    tets = [np.asarray(n, np.int64).reshape(-1, 4) for t, n in zip(etypes, enodes) if t == 4]
    if not tets:
        raise RuntimeError("gmsh produced no tetrahedra")
    return {"points": pts, "tets": index[np.concatenate(tets)]}


def _gmsh_volume(gmsh, stl, h, args, *, classify: bool):
    gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", args.threads)
        gmsh.merge(stl)
        if classify:  # reparametrise the STL into patches so the surface is remeshed at size h too
            gmsh.model.mesh.classifySurfaces(40 * np.pi / 180, True, True, np.pi)
            gmsh.model.mesh.createGeometry()
        surfaces = [s[1] for s in gmsh.model.getEntities(2)]
        loop = gmsh.model.geo.addSurfaceLoop(surfaces)
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.0)
        gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay
        gmsh.option.setNumber("Mesh.Optimize", 1)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        etypes, _, enodes = gmsh.model.mesh.getElements(3)
        return tags, coords, etypes, enodes
    finally:
        gmsh.finalize()


def run_mc(v, f, h, args):
    from skimage.measure import marching_cubes

    from nvmg_warp.voxelize import voxelize_mesh

    grid = voxelize_mesh(v, f, args.resolution, device=args.device)
    occ = np.pad(grid.occupancy.astype(np.float64), 1)
    verts, faces, _, _ = marching_cubes(occ, level=0.5)
    verts = grid.origin + (verts - 1 + 0.5) * grid.pitch
    return {"points": verts.astype(np.float64), "faces": faces.astype(np.int64)}


def run_nvmg(v, f, h, args):
    from nvmg_warp.pipeline import mesh_surface

    res = mesh_surface(v, f, resolution=args.resolution, device=args.device, seed=0, quality=False)
    return {"points": res.mesh.points, "tets": res.mesh.tets, "faces": res.mesh.surface_faces,
            "timings": {k: float(x) for k, x in res.timings.items()}}


RUNNERS = {"ftetwild": run_ftetwild, "tetgen": run_tetgen, "gmsh": run_gmsh, "mc": run_mc, "nvmg": run_nvmg}
MODULES = {"ftetwild": "pytetwild", "tetgen": "tetgen", "gmsh": "gmsh", "mc": "skimage",
           "nvmg": "nvmg_warp.pipeline"}


# --------------------------------------------------------------------------- metrics (float64)


def _tet_faces():
    return np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


def signed_volumes(p, t):
    a = p[t[:, 0]]
    return np.einsum("ij,ij->i", p[t[:, 1]] - a, np.cross(p[t[:, 2]] - a, p[t[:, 3]] - a)) / 6.0


def boundary_faces(t):
    faces = t[:, _tet_faces()].reshape(-1, 3)
    _, inv, cnt = np.unique(np.sort(faces, 1), axis=0, return_inverse=True, return_counts=True)
    return faces[cnt[inv.ravel()] == 1]


def tri_aspect_ratio(p, f):
    a = np.linalg.norm(p[f[:, 1]] - p[f[:, 2]], axis=1)
    b = np.linalg.norm(p[f[:, 2]] - p[f[:, 0]], axis=1)
    c = np.linalg.norm(p[f[:, 0]] - p[f[:, 1]], axis=1)
    s = (a + b + c) / 2
    den = 8 * (s - a) * (s - b) * (s - c)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, a * b * c / np.where(den > 0, den, 1), np.inf)


def tet_aspect_ratio(p, t):
    edges = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    hmax = np.linalg.norm(p[t[:, edges[:, 1]]] - p[t[:, edges[:, 0]]], axis=2).max(1)
    fv = p[t[:, _tet_faces()]]
    area = 0.5 * np.linalg.norm(np.cross(fv[:, :, 1] - fv[:, :, 0], fv[:, :, 2] - fv[:, :, 0]), axis=2).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = 3 * np.abs(signed_volumes(p, t)) / area
        return np.where(r > 0, hmax / (2 * np.sqrt(6) * np.where(r > 0, r, 1)), np.inf)


def min_dihedral_deg(p, t):
    fv = p[t[:, _tet_faces()]]
    n = np.cross(fv[:, :, 1] - fv[:, :, 0], fv[:, :, 2] - fv[:, :, 0])
    n *= np.where(signed_volumes(p, t) < 0, -1.0, 1.0)[:, None, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=2, keepdims=True)
    out = np.inf
    for i, j in [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]:
        k, m = [x for x in range(4) if x not in (i, j)]
        c = np.clip(-np.einsum("ij,ij->i", n[:, k], n[:, m]), -1, 1)
        out = min(out, float(np.nanmin(np.degrees(np.arccos(c)))))
    return out


def topology(f):
    """Watertight (every edge in exactly 2 faces) and manifold (edges <= 2 faces, vertex links are discs)."""
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1)
    _, cnt = np.unique(e, axis=0, return_counts=True)
    watertight = bool(len(f)) and bool((cnt == 2).all())
    edge_ok = bool((cnt <= 2).all())
    vertex_ok = True
    if edge_ok:
        try:
            import trimesh

            m = trimesh.Trimesh(np.zeros((int(f.max()) + 1, 3)), f, process=False)
            vertex_ok = bool(getattr(m, "is_winding_consistent", True))
        except Exception:  # pragma: no cover
            pass
    return watertight, edge_ok and vertex_ok


def surface_distances(p, f, v, fin, *, device=None):
    """Chamfer (mean of the two mean distances) and Hausdorff, point-to-surface, over the bbox side."""
    from nvmg_warp.metrics.io import sample_surface_points

    pa = sample_surface_points(p, f, SAMPLES, seed=0)
    pb = sample_surface_points(v, fin, SAMPLES, seed=1)
    try:
        from nvmg_warp.closest import SurfaceClosestPoint

        da = np.linalg.norm(SurfaceClosestPoint(v, fin, device=device)(pa) - pa, axis=1)
        db = np.linalg.norm(SurfaceClosestPoint(p, f, device=device)(pb) - pb, axis=1)
    except Exception:  # no warp: point-to-point on the samples (an upper bound)
        from scipy.spatial import cKDTree

        da = cKDTree(pb).query(pa)[0]
        db = cKDTree(pa).query(pb)[0]
    scale = float((v.max(0) - v.min(0)).max())
    return 0.5 * (da.mean() + db.mean()) / scale, max(da.max(), db.max()) / scale


def measure(out: dict, v, fin, *, device=None) -> dict:
    p = np.asarray(out["points"], np.float64)
    res = {"vertex_count": int(len(p))}
    tets = out.get("tets")
    if tets is not None:
        t = np.asarray(tets, np.int64)
        if len(t) == 0:
            raise RuntimeError("no tetrahedra in the output")
        vol = signed_volumes(p, t)
        if (vol < 0).sum() > len(vol) / 2:  # a peer with the opposite convention: flip all
            t = t[:, [0, 2, 1, 3]]
            vol = -vol
        used = np.unique(t)
        res.update(tet_count=int(len(t)), inverted_tets=int((vol <= 0).sum()))
        faces = np.asarray(out["faces"], np.int64) if out.get("faces") is not None else boundary_faces(t)
        try:
            from nvmg_warp.mesh import TetMesh
            from nvmg_warp.quality import quality_report

            q = quality_report(TetMesh(p, t, faces)).to_dict()
            res.update(tet_ar_mean=q["tet_aspect_ratio"]["mean"], tet_ar_max=q["tet_aspect_ratio"]["max"],
                       min_dihedral_deg=q["dihedral_deg"]["min"], tri_ar_mean=q["tri_aspect_ratio"]["mean"],
                       tri_ar_max=q["tri_aspect_ratio"]["max"], self_intersections=q["self_intersections"],
                       watertight=q["watertight"], manifold=q["manifold"], quality_source="nvmg_warp.quality")
        except ImportError:
            ar = tet_aspect_ratio(p, t)
            tri = tri_aspect_ratio(p, faces)
            wt, mf = topology(faces)
            res.update(tet_ar_mean=float(ar.mean()), tet_ar_max=float(ar.max()),
                       min_dihedral_deg=min_dihedral_deg(p, t), tri_ar_mean=float(tri.mean()),
                       tri_ar_max=float(tri.max()), watertight=wt, manifold=mf, quality_source="local")
        res["unused_vertices"] = int(len(p) - len(used))
    else:
        faces = np.asarray(out["faces"], np.int64)
        tri = tri_aspect_ratio(p, faces)
        wt, mf = topology(faces)
        res.update(tet_count=None, tri_ar_mean=float(np.mean(tri)), tri_ar_max=float(np.max(tri)),
                   watertight=wt, manifold=mf)
    res["surface_triangle_count"] = int(len(faces))
    res["chamfer"], res["hausdorff"] = surface_distances(p, faces, v, fin, device=device)
    return res


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(y) for k, y in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(y) for y in x]
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if np.isfinite(x) else str(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def worker(args) -> int:
    """Run one peer on one mesh; write a JSON result (the parent reads it)."""
    result = {"peer": args.worker, "mesh": Path(args.mesh).name, "ok": False}
    try:
        v, f = load_input(args.mesh)
        h = cell_size(v, args.resolution)
        result["cell_size"] = h
        t = time.perf_counter()
        out = RUNNERS[args.worker](v, f, h, args)
        result["wall_s"] = time.perf_counter() - t
        if "timings" in out:
            result["timings"] = out["timings"]
        result.update(measure(out, v, f, device=args.device))
        result["ok"] = True
    except Exception as exc:  # recorded, not raised: the benchmark goes on
        result["error"] = f"{type(exc).__name__}: {exc}"[:300]
    Path(args.result).write_text(json.dumps(_jsonable(result)))
    return 0


# --------------------------------------------------------------------------- driver


def available(peer: str) -> bool:
    import importlib.util

    name = MODULES[peer]
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def run_one(peer: str, mesh: str, args) -> dict:
    with tempfile.TemporaryDirectory() as d:
        res_path = os.path.join(d, "r.json")
        cmd = [sys.executable, os.path.abspath(__file__), "--worker", peer, "--mesh", mesh,
               "--result", res_path,
               "--resolution", str(args.resolution), "--threads", str(args.threads)]
        if args.device:
            cmd += ["--device", args.device]
        t = time.perf_counter()
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
        except subprocess.TimeoutExpired:
            return {"peer": peer, "mesh": Path(mesh).name, "ok": False,
                    "error": f"timeout after {args.timeout} s"}
        elapsed = time.perf_counter() - t
        if os.path.exists(res_path):
            r = json.loads(Path(res_path).read_text())
        else:
            tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-1:]
            r = {"peer": peer, "mesh": Path(mesh).name, "ok": False,
                 "error": f"crashed (exit {proc.returncode}){': ' + tail[0][:200] if tail else ''}"}
        r["process_s"] = elapsed
        return r


def _f(x, spec=".3g"):
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if isinstance(x, bool):
        return "yes" if x else "no"
    return format(x, spec)


def summary_rows(results: list[dict], peers: list[str]) -> list[dict]:
    rows = []
    for peer in peers:
        rs = [r for r in results if r["peer"] == peer]
        ok = [r for r in rs if r.get("ok")]

        def med(key, pool=ok):
            vals = [r[key] for r in pool
                    if isinstance(r.get(key), (int, float)) and not isinstance(r.get(key), bool)]
            return float(np.median(vals)) if vals else None

        def share(key):
            vals = [bool(r.get(key)) for r in ok if r.get(key) is not None]
            return f"{sum(vals)}/{len(vals)}" if vals else "-"

        rows.append({
            "peer": peer, "success": f"{len(ok)}/{len(rs)}", "wall_s": med("wall_s"),
            "tets": med("tet_count"),
            "tet_ar_mean": med("tet_ar_mean"), "tet_ar_max": med("tet_ar_max"),
            "min_dihedral": med("min_dihedral_deg"), "inverted": med("inverted_tets"),
            "tri_ar_mean": med("tri_ar_mean"), "tri_ar_max": med("tri_ar_max"),
            "chamfer": med("chamfer"), "hausdorff": med("hausdorff"),
            "watertight": share("watertight"), "manifold": share("manifold"),
        })
    return rows


def common_meshes(results: list[dict], peers: list[str]) -> list[str]:
    """Meshes on which every peer succeeded (a like-for-like subset for the medians)."""
    meshes = sorted({r["mesh"] for r in results})
    return [m for m in meshes
            if all(any(r["mesh"] == m and r["peer"] == p and r.get("ok") for r in results) for p in peers)]


def print_tables(results: list[dict], peers: list[str], header: str) -> None:
    """Summary over all meshes, summary over the meshes every peer meshed, and the per-mesh table."""
    print(header + "\n")
    print("All meshes (medians over each peer's successful runs):\n")
    print(markdown(summary_rows(results, peers)))
    common = common_meshes(results, peers)
    print(f"\nMeshes every peer meshed ({len(common)}: {', '.join(common) or 'none'}):\n")
    if common:
        print(markdown(summary_rows([r for r in results if r["mesh"] in common], peers)))
    print()
    print(per_mesh_markdown(results, peers))


def markdown(rows: list[dict]) -> str:
    cols = [("peer", "peer"), ("success", "success"), ("wall_s", "wall [s]"), ("tets", "tets"),
            ("tet_ar_mean", "tetAR mean"), ("tet_ar_max", "tetAR max"),
            ("min_dihedral", "min dihedral [deg]"),
            ("inverted", "inverted"), ("tri_ar_mean", "triAR mean"), ("tri_ar_max", "triAR max"),
            ("chamfer", "Chamfer/L"), ("hausdorff", "Hausdorff/L"), ("watertight", "watertight"),
            ("manifold", "manifold")]
    lines = ["| " + " | ".join(c[1] for c in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(_f(r[c[0]]) for c in cols) + " |")
    return "\n".join(lines)


def per_mesh_markdown(results: list[dict], peers: list[str]) -> str:
    meshes = sorted({r["mesh"] for r in results})
    lines = ["| mesh | " + " | ".join(peers) + " |", "|" + "---|" * (len(peers) + 1)]
    for m in meshes:
        cells = []
        for p in peers:
            r = next((x for x in results if x["mesh"] == m and x["peer"] == p), None)
            if r is None:
                cells.append("-")
            elif not r.get("ok"):
                cells.append("FAIL: " + r.get("error", "?")[:40].replace("|", "/"))
            else:
                cells.append(f"{_f(r.get('wall_s'))} s, T={_f(r.get('tet_count'))}, "
                             f"CD={_f(r.get('chamfer'))}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _machine() -> str:
    import platform

    return (f"{platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"Python {platform.python_version()}")


def _write_json(args, meshes, peers, results) -> None:
    """Write (atomically) everything so far: settings, machine, per-peer summary, every run."""
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(json.dumps(_jsonable({
        "resolution": args.resolution, "timeout_s": args.timeout, "threads": args.threads,
        "device": args.device, "machine": _machine(), "meshes": [Path(m).name for m in meshes],
        "summary": summary_rows(results, peers), "runs": results}), indent=1))
    os.replace(tmp, out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("meshes", nargs="*", help=f"surface meshes (default {DEFAULT_MESHES})")
    ap.add_argument("--corpus", type=int, nargs="?", const=0, default=None, metavar="N",
                    help="the real-mesh corpus of benchmarks/corpus.py instead (first N in the mixed order of "
                         "budget_curve.py; no N: all of it)")
    ap.add_argument("--peers", default=",".join(PEERS), help=f"comma list out of {','.join(PEERS)}")
    ap.add_argument("--resolution", type=int, default=32, help="voxel resolution of ours / MC (default 32)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per (peer, mesh) run")
    ap.add_argument("--threads", type=int, default=1, help="threads for fTetWild / gmsh (default 1)")
    ap.add_argument("--device", default="cpu", help="Warp device for ours / MC voxelization (default cpu)")
    ap.add_argument("--out", default=None, help="write all results (per run and summary) as JSON here")
    ap.add_argument("--report", default=None, help="only print the tables of an earlier --out JSON")
    ap.add_argument("--worker", choices=PEERS, help=argparse.SUPPRESS)
    ap.add_argument("--mesh", help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args)
    if args.report:
        d = json.loads(Path(args.report).read_text())
        print_tables(d["runs"], [r["peer"] for r in d["summary"]],
                     f"Peers on {len(d['meshes'])} meshes at resolution {d['resolution']} "
                     f"(L = longest bbox side of the input; timeout {d['timeout_s']} s). "
                     f"Machine: {d['machine']}")
        return 0
    if args.corpus is not None:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from budget_curve import default_meshes

        meshes = [p for _, p in default_meshes(args.corpus or None)]
    else:
        meshes = args.meshes or sorted(glob.glob(DEFAULT_MESHES), key=os.path.getsize)  # small first
    if not meshes:
        print("no meshes", file=sys.stderr)
        return 2
    peers = [p.strip() for p in args.peers.split(",") if p.strip()]
    bad = [p for p in peers if p not in PEERS]
    if bad:
        print(f"unknown peers {bad}; expected {PEERS}", file=sys.stderr)
        return 2
    missing = [p for p in peers if not available(p)]
    for p in missing:
        print(f"{p}: not installed, skipped", file=sys.stderr)
    results = [{"peer": p, "mesh": Path(m).name, "ok": False, "error": "not installed"}
               for p in missing for m in meshes]
    for m in meshes:  # mesh-major, so that an interrupted run still compares every peer
        for peer in peers:
            if peer in missing:
                continue
            r = run_one(peer, m, args)
            results.append(r)
            status = f"ok {r.get('wall_s', 0):.2f} s" if r.get("ok") else f"FAILED {r.get('error')}"
            print(f"{peer:9s} {Path(m).name:45s} {status}", file=sys.stderr, flush=True)
            if args.out:
                _write_json(args, meshes, peers, results)
    print_tables(results, peers, f"Peers on {len(meshes)} meshes at resolution {args.resolution} "
                 f"(L = longest bbox side of the input; timeout {args.timeout} s). Machine: {_machine()}")
    if args.out:
        _write_json(args, meshes, peers, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())

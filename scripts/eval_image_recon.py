"""Chamfer of image -> voxels -> tet mesh reconstructions on held-out renders, beside a voxel-only baseline.

For each held-out render of ``--val`` (``build_render_dataset`` file, seeds unseen in training), three
grids go through the same mesher (``pipeline.mesh_voxels``, the shipped neural closest-point
predictor, 0 inverted tets checked on every mesh):

* ``image``: the image model's grid (``generate_image_voxels`` with ``--weights``, or the grids a device
  run sampled, ``--samples``/``--key``); with ``--weights`` also ``decoder``: the same model's decoded
  grid before the diffusion refinement (``strength=0``);
* ``baseline``: the voxel-only baseline: one sample of the shipped class-conditional diffusion model,
  told the true class but not shown the image (``--samples`` key ``baseline``, first of its k; or
  ``--baseline``: ``generate_voxels(category, n, steps=10, redraw=False)`` per class, one array each);
* ``ceiling``: the true shape's own 32^3 grid (a perfect voxel predictor: what the 32^3 template and
  the mesher alone cost).

Chamfer: 10 000 area-uniform samples on each surface (the reconstruction's boundary triangles and the
true mesh), PointFlow convention ``mean min |a-b|^2 + mean min |b-a|^2``, shapes in the unit cube
(longest side 1), reported x 1000. Also the grid IoU with the true grid. Prints a markdown table.

    python scripts/eval_image_recon.py --val .train/img/val.npz --samples OUT/samples.npz --key film_g1 \\
        --figure docs/img/image_recon.png --json OUT/recon.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

#: Placement of every 32^3 grid of the data convention (``grid_frame``: longest side 1 in 30 voxels,
#: centred on the unit cube's centre 0.5).
PITCH = 1.0 / 30.0
ORIGIN = np.full(3, 0.5 - 16.0 * PITCH)


def surface_samples(vertices, faces, n: int, seed: int) -> np.ndarray:
    """``n`` area-uniform points on a triangle surface, (n, 3) float64."""
    rng = np.random.default_rng(seed)
    tri = np.asarray(vertices, np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    idx = rng.choice(len(tri), n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """PointFlow Chamfer: mean squared NN distance both ways, summed (same as metrics.chamfer_distance)."""
    from scipy.spatial import cKDTree

    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float((da ** 2).mean() + (db ** 2).mean())


def mesh_grid(occ: np.ndarray, seed: int = 0):
    """Mesh a y-up 32^3 grid in the data placement; returns (points, tets, surface faces, inverted, minvol)."""
    from nvmg_warp.pipeline import mesh_voxels
    from nvmg_warp.voxelize import VoxelGrid

    res = mesh_voxels(VoxelGrid(occ, ORIGIN, PITCH), device="cpu", seed=seed, closest="neural", quality=False)
    p, t = res.mesh.points, res.mesh.tets
    vol = np.einsum("ij,ij->i", np.cross(p[t[:, 1]] - p[t[:, 0]], p[t[:, 2]] - p[t[:, 0]]), p[t[:, 3]] - p[t[:, 0]]) / 6
    return p, t, res.mesh.surface_faces, int((vol <= 0).sum()), float(vol.min())


def main(argv=None) -> int:
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.data.renders import load_render_dataset
    from nvmg_warp.generate import keep_largest_component

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--val", required=True)
    p.add_argument("--samples", default=None, help="samples.npz of scripts/train_image_device.py")
    p.add_argument("--key", default="film_g1", help="image-model key in --samples")
    p.add_argument("--weights", default=None, help="sample with generate_image_voxels instead of --samples")
    p.add_argument("--baseline", default=None, help="npz of class-conditional samples, one array per class")
    p.add_argument("--steps", type=int, default=10, help="refinement DDIM steps (with --weights)")
    p.add_argument("--per-class", type=int, default=20)
    p.add_argument("--points", type=int, default=10000)
    p.add_argument("--figure", default=None, help="PNG: input image, voxels, mesh for --figure-n shapes")
    p.add_argument("--figure-n", type=int, default=8)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    val = load_render_dataset(args.val)
    classes = val["classes"]
    n_all = len(val["images"])
    image_labels = val["labels"][val["shape_index"]]
    sel = [i for c in range(len(classes)) for i in np.flatnonzero(image_labels == c)[:args.per_class]]
    r = int(val["resolution"])
    grids = {}
    if args.samples:
        s = np.load(args.samples)
        unpack = lambda a: np.unpackbits(a, axis=1, count=r ** 3).reshape(-1, r, r, r).astype(bool)  # noqa: E731
        grids["image"] = unpack(s[args.key])
        base = unpack(s["baseline"])
        grids["baseline"] = base.reshape(n_all, -1, r, r, r)[:, 0] if len(base) != n_all else base
    else:
        from nvmg_warp.image_gen import generate_image_voxels

        t = time.perf_counter()
        grids["image"] = np.zeros((n_all, r, r, r), bool)
        grids["decoder"] = np.zeros((n_all, r, r, r), bool)
        for i in sel:
            grids["image"][i] = generate_image_voxels(val["images"][i], weights=args.weights, seed=i, clean=False,
                                                      redraw=False, steps=args.steps)
            grids["decoder"][i] = generate_image_voxels(val["images"][i], weights=args.weights, clean=False,
                                                        redraw=False, strength=0.0)
        print(f"image grids: {time.perf_counter() - t:.0f} s for {len(sel)} images", flush=True)
        if args.baseline:
            b = np.load(args.baseline)
            grids["baseline"] = np.zeros((n_all, r, r, r), bool)
            for c, cat in enumerate(classes):
                for j, i in enumerate(np.flatnonzero(image_labels == c)[:args.per_class]):
                    grids["baseline"][i] = b[cat][j]
    grids["ceiling"] = val["occupancy"][val["shape_index"]]
    rows = []
    figure_items = []
    t0 = time.perf_counter()
    for i in sel:
        shape = val["shape_index"][i]
        cat, seed = classes[val["labels"][shape]], int(val["seeds"][shape])
        truth = generate_shape(cat, seed)
        pt = surface_samples(truth.vertices, truth.faces, args.points, seed=1)
        row = {"index": int(i), "category": cat, "seed": seed}
        for name, g in grids.items():
            occ = keep_largest_component(g[i])
            tg = val["occupancy"][shape]
            row[f"{name}_iou"] = float((occ & tg).sum() / max((occ | tg).sum(), 1))
            if not occ.any():
                row[f"{name}_chamfer"] = float("nan")
                continue
            pts, tets, faces, inverted, minvol = mesh_grid(occ)
            row[f"{name}_chamfer"] = 1000.0 * chamfer(surface_samples(pts, faces, args.points, seed=2), pt)
            row[f"{name}_inverted"] = inverted
            row[f"{name}_tets"] = int(len(tets))
            if name == "image" and len(figure_items) < args.figure_n and sum(
                    1 for f in figure_items if f[0] == cat) < max(1, args.figure_n // len(classes) + 1):
                figure_items.append((cat, val["images"][i], occ, pts, faces))
        rows.append(row)
        print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    names = list(grids)
    table = ["| class | n | " + " | ".join(f"{n} CD x1e3" for n in names) + " | "
             + " | ".join(f"{n} IoU" for n in names) + " | inverted tets (all meshes) |",
             "|---" * (2 + 2 * len(names) + 1) + "|"]
    summary = {}
    for cat in classes + ["all"]:
        rs = [x for x in rows if cat in ("all", x["category"])]
        if not rs:
            continue
        cd = {n: float(np.nanmean([x[f"{n}_chamfer"] for x in rs])) for n in names}
        io = {n: float(np.mean([x[f"{n}_iou"] for x in rs])) for n in names}
        inv = sum(x.get(f"{n}_inverted", 0) for x in rs for n in names)
        summary[cat] = {"n": len(rs), "chamfer_x1e3": cd, "iou": io, "inverted_tets": inv}
        table.append(f"| {cat} | {len(rs)} | " + " | ".join(f"{cd[n]:.2f}" for n in names) + " | "
                     + " | ".join(f"{io[n]:.3f}" for n in names) + f" | {inv} |")
    print("\n".join(table))
    print(f"wall {time.perf_counter() - t0:.0f} s (CPU, shared machine)")
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "rows": rows, "args": vars(args)}, indent=1))
    if args.figure and figure_items:
        make_figure(figure_items, args.figure)
    return 0


def make_figure(items, path: str) -> None:
    """Rows of (input image | voxels | final tet-mesh surface)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from nvmg_warp.generate import render_voxels

    n = len(items)
    fig, axes = plt.subplots(3, n, figsize=(1.9 * n, 5.8))
    axes = np.asarray(axes).reshape(3, n)
    for j, (cat, img, occ, pts, faces) in enumerate(items):
        axes[0, j].imshow(img)
        axes[0, j].set_title(cat, fontsize=9)
        axes[1, j].imshow(render_voxels(occ, size=160))
        axes[2, j].imshow(_mesh_picture(pts, faces))
        for a in axes[:, j]:
            a.set_axis_off()
    for a, label in zip(axes[:, 0], ("input image", "voxels (32³)", "tet mesh")):
        a.text(-0.08, 0.5, label, transform=a.transAxes, rotation=90, va="center", ha="right", fontsize=9)
    fig.subplots_adjust(left=0.03, right=1, top=0.95, bottom=0, wspace=0.02, hspace=0.04)
    from nvmg_warp._io import write_atomic

    write_atomic(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


def _mesh_picture(pts, faces, size: int = 160) -> np.ndarray:
    """A MuJoCo render of a mesh surface (y up) from the default figure view."""
    from nvmg_warp.data.renders import ShapeRenderer, View

    view = View(azimuth=215.0, elevation=25.0, distance=2.8, lookat=(0.0, 0.0, 0.0), light_azimuth=200.0,
                light_elevation=60.0, light_diffuse=0.7, headlight=0.25, ambient=0.3, color=(0.55, 0.68, 0.9),
                specular=0.3)
    with ShapeRenderer((pts, faces), size=size) as r:
        return r.render(view)


if __name__ == "__main__":
    raise SystemExit(main())

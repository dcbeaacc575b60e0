"""The voxel-editing figure (paper §4.4): transplant, remove and mix parts of chairs, then mesh each edit.

Chairs are procedural shapes voxelized at 32³ like the training data (``--seeds A,B,C,D``; their
styles are printed), or any grid files (``--grids a.npy,b.vox,...``, y up). Top row: the inputs and
four edits, voxels coloured by source (blue: A, orange: donor); bottom row: each edit meshed by
``pipeline.mesh_voxels`` (neural closest points), with its tet count and inverted tets.

    python scripts/edit_figure.py --out docs/img/edit_chairs.png --vox-dir /tmp/edits
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

COLORS = np.array([[0.0, 0.0, 0.0], [0.55, 0.68, 0.9], [0.94, 0.59, 0.24]])


def main(argv=None) -> int:
    from nvmg_warp import edit
    from nvmg_warp.data.render import voxel_surface
    from nvmg_warp.data.renders import ShapeRenderer, View

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="4,1,5,13", help="procedural chair seeds A,B,C,D")
    p.add_argument("--grids", default=None, help="comma list of 4 grid files instead of --seeds")
    p.add_argument("--out", default="docs/img/edit_chairs.png")
    p.add_argument("--vox-dir", default=None, help="also write each edit as MagicaVoxel .vox here")
    args = p.parse_args(argv)
    if args.grids:
        from nvmg_warp.voxelize import load_voxels

        names = args.grids.split(",")
        grids = [load_voxels(n).occupancy for n in names]
        names = [Path(n).stem for n in names]
    else:
        from nvmg_warp.data.procedural import generate_solid
        from nvmg_warp.data.voxels import generate_voxel_dataset

        seeds = [int(s) for s in args.seeds.split(",")]
        grids = [generate_voxel_dataset("chair", 1, seed=s)[0] for s in seeds]
        names = []
        for s in seeds:
            st = generate_solid("chair", s)[1]["style"]
            names.append(f"chair {s}: {st.get('legs')} legs, {st.get('back')} back")
            print(names[-1])
    a, b, c, d = grids
    edits = []
    occ, don = edit.take_part(a, b, "legs")
    edits.append(("A + legs of B", occ, don))
    occ, don = edit.take_part(a, c, "back")
    edits.append(("A + back of C", occ, don))
    occ = edit.remove(a, "back")
    edits.append(("A - back", occ, np.zeros_like(occ)))
    occ = edit.keep_largest(edit.mix(a, d, 0.5))
    edits.append(("mix A, D (0.5)", occ, occ & ~a))
    view = View(azimuth=215.0, elevation=22.0, distance=2.3, lookat=(0.0, 0.0, 0.0), light_azimuth=200.0,
                light_elevation=60.0, light_diffuse=0.7, headlight=0.25, ambient=0.3, color=(0.55, 0.68, 0.9),
                specular=0.3)
    size = 200

    def voxel_picture(occ, donated):
        mesh, lab = voxel_surface(occ, np.where(donated, 2, 1))
        return _colored_render(mesh.vertices, mesh.faces, COLORS[lab], view, size)

    top = [(f"{k}: {n}", voxel_picture(g, np.zeros_like(g))) for k, n, g in zip("ABCD", names, grids)]
    top += [(t, voxel_picture(o, dn)) for t, o, dn in edits]
    bottom = []
    from nvmg_warp.pipeline import mesh_voxels
    from nvmg_warp.voxelize import VoxelGrid

    for title, occ, _ in edits:
        res = mesh_voxels(VoxelGrid(occ, np.full(3, 0.5 - 16 / 30), 1 / 30), device="cpu", closest="neural",
                          quality=False)
        pts, tets = res.mesh.points, res.mesh.tets
        vol = np.einsum("ij,ij->i", np.cross(pts[tets[:, 1]] - pts[tets[:, 0]], pts[tets[:, 2]] - pts[tets[:, 0]]),
                        pts[tets[:, 3]] - pts[tets[:, 0]])
        inverted = int((vol <= 0).sum())
        print(f"{title}: {int(occ.sum())} voxels, {len(tets)} tets, {inverted} inverted, min 6V {vol.min():.2e}")
        with ShapeRenderer((pts, res.mesh.surface_faces), size=size) as r:
            bottom.append((f"{title}: {len(tets)} tets, {inverted} inverted", r.render(view)))
        if args.vox_dir:
            from nvmg_warp.vox import write_vox

            name = title.replace(" ", "_").replace(",", "").replace("(", "").replace(")", "")
            write_vox(Path(args.vox_dir) / f"{name}.vox", np.where(occ, 1, 0).astype(np.uint8))
    _sheet(top, bottom, args.out)
    print("wrote", args.out)
    return 0


def _colored_render(vertices, faces, face_rgb, view, size):
    """MuJoCo picture of a surface whose faces carry colours (one mesh geom per colour, all drawn)."""
    from nvmg_warp.data.renders import ShapeRenderer

    keys = sorted({tuple(c) for c in face_rgb})
    parts = [(vertices, faces[(face_rgb == k).all(axis=1)]) for k in keys]
    with ShapeRenderer(parts, size=size) as r:
        mj, m = r._mujoco, r.model
        for i, k in enumerate(keys):
            m.geom_rgba[i] = (*k, 1.0)
        m.mat_specular[:] = view.specular
        m.vis.headlight.diffuse[:] = view.headlight
        m.vis.headlight.ambient[:] = view.ambient
        la, le = np.radians(view.light_azimuth), np.radians(view.light_elevation)
        m.light_dir[0] = -np.array([np.cos(le) * np.cos(la), np.cos(le) * np.sin(la), np.sin(le)])
        m.light_diffuse[0] = view.light_diffuse
        cam = mj.MjvCamera()
        cam.type = mj.mjtCamera.mjCAMERA_FREE
        v = np.asarray(vertices)
        cam.lookat[:] = 0.5 * (v.min(0) + v.max(0))[[0, 2, 1]] * np.array([1, -1, 1])  # y up -> z up centre
        cam.distance, cam.azimuth, cam.elevation = view.distance, view.azimuth, -view.elevation
        r.renderer.update_scene(r.data, camera=cam)
        return np.ascontiguousarray(r.renderer.render())


def _sheet(top, bottom, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(top)
    fig, axes = plt.subplots(2, n, figsize=(2.2 * n, 5.0))
    for j in range(n):
        for i, row in enumerate((top, bottom)):
            ax = axes[i, j]
            ax.set_axis_off()
            k = j - (n - len(row)) if i == 1 else j
            if 0 <= k < len(row):
                ax.imshow(row[k][1])
                ax.set_title(row[k][0], fontsize=7, wrap=True)
    fig.subplots_adjust(left=0, right=1, top=0.93, bottom=0, wspace=0.03, hspace=0.15)
    from nvmg_warp._io import write_atomic

    write_atomic(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())

"""Shared helpers of the deformation benchmarks: dev meshes -> template -> deform -> quality numbers."""

from __future__ import annotations

import glob
import os
import time

import numpy as np

DEV_MESHES = os.environ.get("NVMG_DEV_MESHES", "/work/shared/data/dev-meshes")


def dev_mesh_paths() -> list[str]:
    return sorted(glob.glob(os.path.join(DEV_MESHES, "*.obj")))


def load(path):
    from nvmg_warp.surface import load_surface

    return load_surface(path)


def make_template(vertices, faces, resolution=32, device="cpu"):
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import voxelize_mesh

    grid = voxelize_mesh(vertices, faces, resolution, device=device)
    return voxels_to_tets(grid)


def measure(points, template, vertices, faces, *, chamfer_samples=20000):
    """Quality numbers of a deformed template (float64)."""
    from nvmg_warp import quality as q

    tets = template.mesh.tets
    sf = template.surface_faces
    tar = q.tet_aspect_ratio(points, tets)
    dih = q.dihedral_angles(points, tets)
    tri = q.tri_aspect_ratio(points, sf)
    vol = np.einsum("ij,ij->i", points[tets[:, 1]] - points[tets[:, 0]],
                    np.cross(points[tets[:, 2]] - points[tets[:, 0]], points[tets[:, 3]] - points[tets[:, 0]]))
    flipped_tri = int(q.flipped_triangles(points, sf, template.mesh.points).sum()) \
        if hasattr(q, "flipped_triangles") else -1
    out = dict(tet_ar_mean=float(np.mean(tar)), tet_ar_min=float(np.min(tar)), tet_ar_max=float(np.max(tar)),
               min_dihedral=float(np.min(dih)),  # degrees
               tri_ar_mean=float(np.mean(tri)), tri_ar_min=float(np.min(tri)), tri_ar_max=float(np.max(tri)),
               tet_flips=int((vol <= 0).sum()), tri_flips=flipped_tri)
    if chamfer_samples:
        out["chamfer"] = q.chamfer_distance((points, sf), (vertices, faces), samples=chamfer_samples)
    return out


def run_one(path, config, resolution=32, device="cpu", seed=0, extra=None, chamfer_samples=20000):
    from nvmg_warp.closest import SurfaceClosestPoint
    from nvmg_warp.optim import deform

    v, f = load(path)
    t0 = time.perf_counter()
    tpl = make_template(v, f, resolution, device)
    t1 = time.perf_counter()
    cp = SurfaceClosestPoint(v, f, device=device)
    res = deform(tpl, cp, config=config, device=device, seed=seed)
    t2 = time.perf_counter()
    m = measure(res.points, tpl, v, f, chamfer_samples=chamfer_samples)
    m.update(t_template=t1 - t0, t_deform=t2 - t1, V=len(tpl.mesh.points), T=len(tpl.mesh.tets))
    return m, res, tpl

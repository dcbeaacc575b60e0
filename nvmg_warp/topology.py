"""Topology and repair of tet meshes and voxel grids (numpy only).

What a simulator needs from a tet mesh and MuJoCo does not check itself (issue 4): duplicate vertices
welded (unwelded ones make a body fall apart silently), only the largest face-connected part kept
(parts joined at an edge or a corner would act as joints), and every tet above a volume floor
(slivers make ``flex_stiffness`` NaN). Also the voxel-grid helpers of the tet-budget search.
"""

from __future__ import annotations

import numpy as np

from .errors import InvalidMeshError, InvalidVoxelError, InvertedTetError
from .mesh import TET_FACES, TetMesh, boundary_faces, signed_volumes

__all__ = ["weld_vertices", "face_components", "prepare_sim_mesh", "resample_grid", "tet_count_of_grid",
           "DEFAULT_MIN_VOLUME_RATIO"]

#: Volume floor as a fraction of the mean tet volume: tets below it are refused as slivers.
DEFAULT_MIN_VOLUME_RATIO = 1e-3


def weld_vertices(points: np.ndarray, tets: np.ndarray, *, tol: float | None = None,
                  surface_faces: np.ndarray | None = None):
    """Merge vertices closer than ``tol`` (grid snapping) and drop unused vertices.

    Args:
        points: (V,3) float64 [m].
        tets: (T,4) int.
        tol: Merge distance [m]; default ``1e-9 *`` bounding-box diagonal.
        surface_faces: Optional (F,3) int remapped alongside.

    Returns:
        ``(points (V',3) f64, tets (T,4) int32, surface_faces (F,3) int32 | None, merged_count)``.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    if tol is None:
        tol = 1e-9 * max(float(np.linalg.norm(p.max(0) - p.min(0))), 1e-300)
    key = np.round((p - p.min(0)) / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.ravel()
    merged = len(p) - len(first)
    t = inv[t]
    f = None if surface_faces is None else inv[np.asarray(surface_faces, dtype=np.int64)]
    used, remap = np.unique(t.ravel(), return_inverse=True)
    new_p = p[first][used]
    lookup = np.full(len(first), -1, dtype=np.int64)
    lookup[used] = np.arange(len(used))
    t = remap.reshape(-1, 4)
    if f is not None:
        f = lookup[f]
        f = f[(f >= 0).all(axis=1)]
    return new_p, t.astype(np.int32), None if f is None else f.astype(np.int32), int(merged)


def face_components(tets: np.ndarray) -> np.ndarray:
    """Label of the face-connected component of each tet, (T,) int64."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    t = np.asarray(tets, dtype=np.int64)
    faces = np.sort(t[:, TET_FACES].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(len(t)), 4)
    if len(t) and 0 <= faces.min() and faces.max() < (1 << 21):
        # one int64 key per face (three 21-bit ids): a 1-D sort instead of np.unique(axis=0)'s lexsort
        # (0.16 s -> 0.01 s on a 22k-tet body); the labels depend only on which tets share a face
        key = (faces[:, 0] << 42) | (faces[:, 1] << 21) | faces[:, 2]
    else:
        key = np.unique(faces, axis=0, return_inverse=True)[1].ravel()
    order = np.argsort(key, kind="stable")
    inv_s, own_s = key[order], owner[order]
    pair = inv_s[1:] == inv_s[:-1]
    a, b = own_s[:-1][pair], own_s[1:][pair]
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(len(t), len(t)))
    return connected_components(g, directed=False)[1]


def prepare_sim_mesh(points: np.ndarray, tets: np.ndarray, *, min_volume_ratio: float = DEFAULT_MIN_VOLUME_RATIO,
                     min_volume: float | None = None, keep_largest: bool = True) -> tuple[TetMesh, dict]:
    """Weld, keep the largest face-connected part, and refuse slivers: the MuJoCo-safe tet mesh.

    Args:
        points: (V,3) float64 [m].
        tets: (T,4) int, positively oriented.
        min_volume_ratio: Volume floor as a fraction of the mean tet volume.
        min_volume: Absolute volume floor [m^3]; overrides ``min_volume_ratio``.
        keep_largest: Drop face-disconnected parts other than the largest (by volume); parts joined
            only at an edge or a corner are separate parts (MuJoCo would simulate them as a hinge or
            ball joint). With ``False`` several parts raise :class:`InvalidMeshError`.

    Returns:
        ``(mesh, info)``: the mesh (surface faces = its boundary) and a dict with ``welded_vertices``,
        ``dropped_tets``, ``dropped_volume_share`` (of the total volume), ``components``, ``volume_floor``
        [m^3], ``min_volume`` [m^3].

    Raises:
        InvertedTetError: Tets with signed volume at or below the floor (``indices`` = offenders).
        InvalidMeshError: Empty mesh, or several parts with ``keep_largest=False``.
    """
    p, t, _, merged = weld_vertices(points, tets)
    if len(t) == 0:
        raise InvalidMeshError("mesh has no tetrahedra")
    vol = signed_volumes(p, t)
    mean = float(np.abs(vol).mean())
    floor = float(min_volume) if min_volume is not None else float(min_volume_ratio) * mean
    bad = np.flatnonzero(~(vol > floor))
    if bad.size:
        kind = "inverted" if (vol[bad] < 0).any() else "slivers"
        raise InvertedTetError(
            f"{bad.size} of {len(t)} tets are {kind}: signed volume <= floor {floor:.3g} m^3 "
            f"({min_volume_ratio:g} x mean volume {mean:.3g}); smallest {vol[bad].min():.3g} at tet {int(bad[0])}. "
            f"MuJoCo would compute NaN stiffness for them.", indices=bad)
    labels = face_components(t)
    n_comp = int(labels.max()) + 1
    dropped, dropped_share = 0, 0.0
    if n_comp > 1:
        if not keep_largest:
            raise InvalidMeshError(f"mesh has {n_comp} face-connected parts; MuJoCo would simulate edge/corner "
                                   "contacts as joints (pass keep_largest=True to keep the largest part)")
        comp_vol = np.bincount(labels, weights=vol)
        keep = labels == int(np.argmax(comp_vol))
        dropped = int((~keep).sum())
        dropped_share = float(vol[~keep].sum() / vol.sum())
        p, t, _, _ = weld_vertices(p, t[keep])
        vol = vol[keep]
    mesh = TetMesh(p, t, boundary_faces(t))
    info = {"welded_vertices": merged, "components": n_comp, "dropped_tets": dropped,
            "dropped_volume_share": dropped_share,
            "volume_floor": floor, "min_volume": float(vol.min()), "mean_volume": float(vol.mean())}
    return mesh, info



def resample_grid(grid, factor: float):
    """Nearest-neighbour resampling of a :class:`~nvmg_warp.voxelize.VoxelGrid` by ``factor`` per axis.

    ``factor`` is continuous (not only integer resolutions), so a tet budget can be met closely. The
    grid keeps its origin and physical extent: the new pitch is ``pitch * old / new`` cells.
    """
    from scipy.ndimage import zoom

    from .voxelize import VoxelGrid

    if not (np.isfinite(factor) and factor > 0):
        raise InvalidVoxelError(f"resampling factor must be finite and > 0, got {factor}")
    occ = zoom(grid.occupancy.astype(np.float32), float(factor), order=0, grid_mode=True, mode="grid-constant") > 0.5
    if not occ.any():
        raise InvalidVoxelError(f"resampling the {grid.occupancy.shape} grid by {factor:.3g} leaves no filled voxel")
    shape = np.array(grid.occupancy.shape)
    pitch = float(grid.pitch) * float(shape.max()) / float(max(occ.shape))
    return VoxelGrid(occ, np.asarray(grid.origin, dtype=np.float64), pitch)


def tet_count_of_grid(grid) -> int:
    """Tets the Kuhn template of ``grid`` will have: 6 per filled voxel after manifold cleaning."""
    from .tetra import make_manifold

    return 6 * int(make_manifold(grid.occupancy).sum())

"""A self-contained Kuhn-split voxel template (numpy) for tests and benchmarks.

6 tets per filled voxel along the main diagonal (the same split in every cube, so shared faces
conform), vertices deduplicated, every tet positively oriented (``det[b-a, c-a, d-a] > 0``).
"""

from __future__ import annotations

import itertools
from types import SimpleNamespace

import numpy as np

_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward for positive tets


def _kuhn_local() -> np.ndarray:
    tets = []
    for perm in itertools.permutations(range(3)):
        v = [0, 0, 0]
        path = [tuple(v)]
        for axis in perm:
            v[axis] = 1
            path.append(tuple(v))
        tets.append([c[0] + 2 * c[1] + 4 * c[2] for c in path])
    return np.array(tets)


KUHN = _kuhn_local()
CORNERS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.int64)


def kuhn_template(occupancy: np.ndarray, origin=(0.0, 0.0, 0.0), pitch: float = 1.0) -> SimpleNamespace:
    """Template-like namespace (``mesh.points/tets``, ``surface_faces``, ``surface_vertices``, ``cell_size``)."""
    occ = np.asarray(occupancy, dtype=bool)
    r = np.array(occ.shape) + 1
    cells = np.argwhere(occ)
    corner = cells[:, None, :] + CORNERS[None]  # (C, 8, 3)
    gid = (corner[..., 0] * r[1] + corner[..., 1]) * r[2] + corner[..., 2]
    tets = gid[:, KUHN].reshape(-1, 4)
    used, inv = np.unique(tets, return_inverse=True)
    tets = inv.reshape(-1, 4)
    ijk = np.stack(np.unravel_index(used, tuple(r)), axis=1).astype(np.float64)
    points = np.asarray(origin, dtype=np.float64) + pitch * ijk
    a = points[tets[:, 0]]
    det = np.einsum("ij,ij->i", points[tets[:, 1]] - a, np.cross(points[tets[:, 2]] - a, points[tets[:, 3]] - a))
    neg = det < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    faces = tets[:, _FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, idx, cnt = np.unique(key, axis=0, return_index=True, return_counts=True)
    surface = faces[idx[cnt == 1]]
    mesh = SimpleNamespace(points=points, tets=tets.astype(np.int32))
    return SimpleNamespace(mesh=mesh, surface_faces=surface.astype(np.int32),
                           surface_vertices=np.unique(surface).astype(np.int64), cell_size=float(pitch))


def ball_occupancy(n: int, radius_frac: float = 0.4) -> np.ndarray:
    """Filled ball in an n^3 grid (voxel centres within ``radius_frac * n`` of the centre)."""
    c = (np.arange(n) + 0.5) - n / 2
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    return x * x + y * y + z * z <= (radius_frac * n) ** 2


def icosphere(subdiv: int = 3, radius: float = 1.0):
    """Triangulated sphere (vertices, faces) via trimesh."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdiv, radius=radius)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)

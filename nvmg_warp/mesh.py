"""The tetrahedral mesh container and its validation (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InvalidMeshError, InvertedTetError

#: Local faces of a positively oriented tet (a, b, c, d): each triple is ordered so that its
#: right-hand normal points away from the opposite vertex (outward).
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

#: The six edges of a tet as local vertex pairs.
TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)


def signed_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of every tet, ``det[b-a, c-a, d-a] / 6``.

    Args:
        points: Vertex positions [m], shape (V, 3), float64.
        tets: Vertex indices, shape (T, 4), integer.

    Returns:
        Signed volumes [m^3], shape (T,), float64; positive for the orientation used here.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets)
    a = p[t[:, 0]]
    e1, e2, e3 = p[t[:, 1]] - a, p[t[:, 2]] - a, p[t[:, 3]] - a
    return np.einsum("ij,ij->i", e1, np.cross(e2, e3)) / 6.0


def validate_points(points, *, name: str = "points") -> np.ndarray:
    """Return ``points`` as a (N, 3) float64 array or raise :class:`InvalidMeshError`."""
    a = np.asarray(points)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InvalidMeshError(f"{name}: expected shape (N, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, np.floating) and not np.issubdtype(a.dtype, np.integer):
        raise InvalidMeshError(f"{name}: expected a real dtype, got {a.dtype}")
    a = a.astype(np.float64, copy=False)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        raise InvalidMeshError(f"{name}: {int(bad.sum())} vertices have NaN/inf coordinates "
                               f"(first index {int(np.flatnonzero(bad)[0])})")
    return a


def validate_cells(cells, vertex_count: int, width: int, *, name: str) -> np.ndarray:
    """Return ``cells`` as (K, width) int64, checking dtype, shape and index range."""
    c = np.asarray(cells)
    if c.ndim != 2 or c.shape[1] != width:
        raise InvalidMeshError(f"{name}: expected shape (K, {width}), got {c.shape}")
    if c.size and not np.issubdtype(c.dtype, np.integer):
        raise InvalidMeshError(f"{name}: expected an integer dtype, got {c.dtype}")
    c = c.astype(np.int64, copy=False)
    if c.size and (c.min() < 0 or c.max() >= vertex_count):
        raise InvalidMeshError(f"{name}: vertex index out of range [0, {vertex_count}): "
                               f"min {int(c.min())}, max {int(c.max())}")
    return c


@dataclass
class TetMesh:
    """A tetrahedral mesh whose every tet is positively oriented.

    Attributes:
        points: Vertex positions [m], shape (V, 3), float64.
        tets: Vertex indices of each tet, shape (T, 4), int32; ``det[b-a, c-a, d-a] > 0``.
        surface_faces: Optional outward boundary triangles, shape (F, 3), int32 (indices into ``points``).
    """

    points: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.points = validate_points(self.points)
        self.tets = validate_cells(self.tets, len(self.points), 4, name="tets").astype(np.int32)
        if self.surface_faces is not None:
            self.surface_faces = validate_cells(self.surface_faces, len(self.points), 3,
                                                name="surface_faces").astype(np.int32)

    @property
    def vertex_count(self) -> int:
        """Number of vertices V."""
        return int(self.points.shape[0])

    @property
    def tet_count(self) -> int:
        """Number of tets T."""
        return int(self.tets.shape[0])

    def volumes(self) -> np.ndarray:
        """Signed volume of every tet [m^3], shape (T,), float64."""
        return signed_volumes(self.points, self.tets)

    def validate(self, *, min_volume: float = 0.0) -> TetMesh:
        """Check the mesh and return it; raise :class:`InvalidMeshError` naming the first problem.

        Checks: at least one tet, no repeated vertex inside a tet, no duplicate tets (same vertex
        set), every vertex used, and every signed volume ``> min_volume`` (raises
        :class:`InvertedTetError` with the offending indices).
        """
        if self.tet_count == 0:
            raise InvalidMeshError("mesh has no tetrahedra")
        s = np.sort(self.tets, axis=1)
        rep = (s[:, 1:] == s[:, :-1]).any(axis=1)
        if rep.any():
            raise InvalidMeshError(f"{int(rep.sum())} tets repeat a vertex (first tet {int(np.flatnonzero(rep)[0])})")
        _, first, counts = np.unique(s, axis=0, return_index=True, return_counts=True)
        if (counts > 1).any():
            raise InvalidMeshError(f"{int((counts > 1).sum())} duplicate tets (same four vertices)")
        used = np.zeros(self.vertex_count, dtype=bool)
        used[self.tets.ravel()] = True
        if not used.all():
            raise InvalidMeshError(f"{int((~used).sum())} vertices are not used by any tet")
        vol = self.volumes()
        bad = np.flatnonzero(~(vol > min_volume))
        if bad.size:
            kind = "inverted or degenerate" if min_volume == 0.0 else f"below the volume floor {min_volume:g}"
            raise InvertedTetError(f"{bad.size} tets are {kind} (signed volume <= {min_volume:g}; "
                                   f"first tet {int(bad[0])}, volume {vol[bad[0]]:.3g})", indices=bad)
        return self

    def boundary_faces(self) -> np.ndarray:
        """Outward boundary triangles computed from the tets, shape (F, 3), int32.

        A face is on the boundary when exactly one tet holds it.
        """
        return boundary_faces(self.tets)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Faces held by exactly one tet, wound outward, shape (F, 3), int32."""
    tets = np.asarray(tets, dtype=np.int64)
    faces = tets[:, TET_FACES].reshape(-1, 3)
    key = row_keys(np.sort(faces, axis=1))
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    return faces[counts[inv] == 1].astype(np.int32)


def row_keys(rows: np.ndarray) -> np.ndarray:
    """One int64 per row of a (K, m) non-negative int array (m <= 3), equal iff the rows are equal.

    ``np.unique`` on 1-D keys is several times faster than on rows (``axis=0``).
    """
    rows = np.asarray(rows, dtype=np.int64)
    base = int(rows.max()) + 1 if rows.size else 1
    if base ** rows.shape[1] >= 2**63:
        raise InvalidMeshError(f"too many vertices ({base}) to key {rows.shape[1]}-tuples in int64")
    key = np.zeros(len(rows), dtype=np.int64)
    for k in range(rows.shape[1]):
        key = key * base + rows[:, k]
    return key


def unique_edges(tets: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a tet mesh, shape (E, 2), int64, each row sorted ascending."""
    tets = np.asarray(tets, dtype=np.int64)
    e = np.sort(tets[:, TET_EDGES].reshape(-1, 2), axis=1)
    _, first = np.unique(row_keys(e), return_index=True)
    return e[first]

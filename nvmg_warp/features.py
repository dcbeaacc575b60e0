"""Feature-aware vertex targets from the input's tangent planes (dual-contouring QEF; issue 13).

The closest point pulls a surface vertex along the normal only: a concave crease or a sharp edge of the
input that falls between the template's vertices is bridged, never reached (no vertex has a closest
point there).  Here every point of a dense area-uniform sample of the input (with its face normal)
claims the nearest output surface vertex (a Voronoi assignment, only a vertex facing the same way and
within ``radius`` cells), and each vertex is placed where the squared distances to the tangent planes
of the points it claimed are smallest: the quadric error function of dual contouring,

    Q(x) = sum_i (n_i . (x - p_i))^2 + w (n_c . (x - c))^2,

solved by a truncated eigen-decomposition around the vertex's closest point ``c`` (eigenvalues below
``cutoff`` x the largest are dropped, so on a flat region the pull is point-to-plane and the vertex keeps
its tangential place; two planes put it on their edge, three on their corner; the truncation is smooth,
``lam / (lam^2 + (cutoff top)^2)``, so the targets are continuous in the input).  The move from ``c`` is
capped at ``max_move`` cells.  numpy + a Warp hash grid (``kernels.knn``) + the Warp BVH; lengths in the input's units.
"""

from __future__ import annotations

import numpy as np

from .closest import SurfaceClosestPoint


def _unit(a: np.ndarray) -> np.ndarray:
    ln = np.linalg.norm(a, axis=1, keepdims=True)
    return np.divide(a, ln, out=np.zeros_like(a), where=ln > 0)


def vertex_normals(points: np.ndarray, faces: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Area-weighted unit normals of the vertices ``rows`` of the surface ``(points, faces)``, (len(rows), 3)."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    an = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    vn = np.zeros((len(p), 3))
    for k in range(3):
        vn[:, 0] += np.bincount(f[:, k], an[:, 0], minlength=len(p))
        vn[:, 1] += np.bincount(f[:, k], an[:, 1], minlength=len(p))
        vn[:, 2] += np.bincount(f[:, k], an[:, 2], minlength=len(p))
    return _unit(vn[np.asarray(rows, dtype=np.int64)])


class ReleasableRows:
    """Targets whose rows can fall back to the plain closest point (``plain`` (rows,) bool, ``None``: none).

    The host needs ``surface_faces`` (F, 3) rows into the targets' rows (or ``None``), ``rows`` and a cached
    ``_last`` result to drop.
    """

    def release(self, faces_rows: np.ndarray) -> int:
        """Give the vertices of the surface triangles ``faces_rows`` (k,) and their neighbours the plain closest point.

        Returns the number of rows newly released (the cached targets are dropped).
        """
        if self.surface_faces is None:
            return 0
        if self.plain is None:
            self.plain = np.zeros(self.rows, dtype=bool)
        bad = np.unique(self.surface_faces[np.asarray(faces_rows, dtype=np.int64)])
        ring = np.isin(self.surface_faces, bad).any(axis=1)
        rows = np.unique(self.surface_faces[ring])
        new = int((~self.plain[rows]).sum())
        self.plain[rows] = True
        self._last = None
        return new


class QEFTargets(ReleasableRows):
    """Targets ``(S, 3) -> (S, 3)`` of a template's surface vertices by the input's tangent planes.

    Call :meth:`bind` with the template (its surface faces give the vertex normals of the points the
    targets are asked at); then it is a ``closest_point`` callable of ``nvmg_warp.optim.deform`` (host
    path).  Each call re-assigns the samples to the vertices at the given positions.

    Args:
        vertices: Input surface vertices [m], (n, 3).
        faces: Input triangles, (m, 3).
        cell_size: Template cell size [m].
        samples_per_vertex: Input samples per template surface vertex (drawn at :meth:`bind`).
        radius: A sample claims its nearest vertex only within this many cells.
        cutoff: Eigenvalues of the quadric below this fraction of its largest are dropped.
        self_weight: Weight of the closest point's own plane, per claimed sample / 4.
        max_move: Cap of the move from the closest point [cells].
        closest: A ``SurfaceClosestPoint`` of the input to reuse (else one is built).
        device: Warp device of the BVH.
        seed: Seed of the sample.
        blend: Width [cells] around the bisector of two vertices where a sample is shared between them.
        refresh: Re-solve only when the points moved by more than this many cells (mean) since the
            last solve; otherwise the last targets are returned (a late optimisation step moves them by
            hundredths of a cell, and a solve costs a nearest-vertex query of the whole sample).
    """

    def __init__(self, vertices, faces, *, cell_size: float, samples_per_vertex: int = 40, radius: float = 1.0,
                 cutoff: float = 0.02, self_weight: float = 0.25, max_move: float = 0.75, closest=None,
                 device=None, seed: int = 3, refresh: float = 0.05, blend: float = 0.1):
        from .surface import orient_consistently
        from .targets import weld

        self.cell = float(cell_size)
        self.vertices, f = weld(vertices, faces)
        self.faces = orient_consistently(self.vertices, f)
        self.closest = closest if closest is not None else SurfaceClosestPoint(vertices, faces, device=device)
        self.samples_per_vertex = int(samples_per_vertex)
        self.radius, self.cutoff = float(radius), float(cutoff)
        self.self_weight, self.max_move = float(self_weight), float(max_move)
        self.seed = int(seed)
        self.refresh = float(refresh)
        self.blend = float(blend)
        self._last = None  # (points, targets) of the last solve
        self.solves = 0
        self.surface_faces = None
        self.rows = None
        self.plain = None  # (S,) bool: rows that take the plain closest point (set after a fold)
        self.samples = self.sample_normals = None

    def bind(self, template) -> QEFTargets:
        """Use ``template``'s surface (faces, vertices) for the vertex normals; draw the input sample."""
        from .quality import face_normals, sample_surface

        sv = np.asarray(template.surface_vertices, dtype=np.int64)
        row = np.full(len(template.mesh.points), -1, dtype=np.int64)
        row[sv] = np.arange(len(sv))
        self.surface_faces = row[np.asarray(template.surface_faces, dtype=np.int64)]  # in surface-row indices
        self.rows = len(sv)
        n = int(min(max(self.samples_per_vertex * len(sv), 2000), 500_000))
        self.samples, fi = sample_surface(self.vertices, self.faces, n, seed=self.seed, return_faces=True)
        self.sample_normals = face_normals(self.vertices, self.faces)[fi]
        return self

    def __call__(self, points) -> np.ndarray:
        """Targets of the surface vertices at ``points`` (S, 3) [m] -> (S, 3) float64."""
        x = np.asarray(points, dtype=np.float64)
        if self._last is not None and len(self._last[0]) == len(x):
            if np.linalg.norm(x - self._last[0], axis=1).mean() <= self.refresh * self.cell:
                return self._last[1].copy()
        c = self.closest(x)
        if self.surface_faces is None or len(x) != self.rows:
            return c
        out = self.solve(x, c)
        self._last = (x.copy(), out)
        self.solves += 1
        return out.copy()

    def solve(self, x: np.ndarray, c: np.ndarray) -> np.ndarray:
        """QEF minimisers of the vertices at ``x`` (S, 3) with closest points ``c`` (S, 3) -> (S, 3)."""
        from .kernels.knn import nearest_within

        S = len(x)
        vn = vertex_normals(x, self.surface_faces, np.arange(S))
        R = self.radius * self.cell
        # soft Voronoi assignment: a sample goes to its nearest vertex, shared with the second nearest
        # near their bisector (within ``blend`` cells), with weights that fall off smoothly to 0 at the
        # radius and for vertices facing away: the targets are continuous in the vertex positions
        # (a hard assignment flips on round-off, and the fit then differs from frame to frame)
        d, own = nearest_within(x, self.samples, R, k=2)
        d2 = np.where(np.isfinite(d[:, 1]), d[:, 1], R)
        t = np.clip((d2 - d[:, 0]) / (self.blend * self.cell), 0.0, 1.0)
        w_pair = np.stack([0.5 + 0.5 * t, 0.5 - 0.5 * t], axis=1)
        ok = np.isfinite(d)
        own = np.where(ok, own, 0)
        dd = np.where(ok, d, R)
        w = w_pair * np.clip((R - dd) / (0.25 * R), 0.0, 1.0)  # radius falloff over its last quarter
        facing = np.einsum("ij,kij->ki", self.sample_normals, vn[own].transpose(1, 0, 2)).T  # (N, 2)
        w = w * np.clip(facing / 0.2, 0.0, 1.0) * ok  # not across a thin wall
        keep = w > 0
        own, w = own[keep], w[keep]
        ps = np.broadcast_to(self.samples[:, None], (len(self.samples), 2, 3))[keep]
        ns = np.broadcast_to(self.sample_normals[:, None], (len(self.samples), 2, 3))[keep]
        # quadric A = sum w n n^T, b = sum w n n^T p per vertex (bincount sums: np.add.at is slow)
        nn = (ns[:, :, None] * ns[:, None, :]).reshape(-1, 9) * w[:, None]
        npd = (w * np.einsum("ij,ij->i", ns, ps))[:, None] * ns  # w n (n . p)
        A = np.stack([np.bincount(own, nn[:, k], minlength=S) for k in range(9)], axis=1).reshape(S, 3, 3)
        b = np.stack([np.bincount(own, npd[:, k], minlength=S) for k in range(3)], axis=1)
        cnt = np.bincount(own, w, minlength=S)
        if self.self_weight > 0:  # the closest point's plane (normal: towards the vertex, else its normal)
            off = x - c
            nc = _unit(off)
            near = np.linalg.norm(off, axis=1) < 1e-6 * self.cell
            nc[near] = vn[near]
            w = self.self_weight * np.maximum(cnt, 1.0) / 4.0
            A += w[:, None, None] * nc[:, :, None] * nc[:, None, :]
            b += (w * np.einsum("ij,ij->i", nc, c))[:, None] * nc
        lam, U = np.linalg.eigh(A)
        top = lam[:, -1:]
        # a smooth truncation (Tikhonov): ~1/lam above the cutoff, ~0 below, continuous in between (a hard
        # cutoff flips on a sphere, where the tangential eigenvalues sit near it, and amplifies round-off)
        eps = self.cutoff * np.maximum(top, 1e-300)
        inv = np.where(top > 0, lam / (lam * lam + eps * eps), 0.0)
        r = b - np.einsum("kij,kj->ki", A, c)
        move = np.einsum("kij,kj->ki", U, inv * np.einsum("kji,kj->ki", U, r))
        ln = np.linalg.norm(move, axis=1)
        cap = self.max_move * self.cell
        move *= np.minimum(1.0, cap / np.maximum(ln, 1e-300))[:, None]
        if self.plain is not None and len(self.plain) == S:
            move[self.plain] = 0.0  # released rows (a fold): the plain closest point
        return c + move


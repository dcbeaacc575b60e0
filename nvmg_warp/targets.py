"""Feature-aware targets of the deformation: sharp edges and corners of the input kept (issue 13).

The closest point pulls a surface vertex along the normal only, so a sharp edge of the input falls
between template vertices and is cut; and the template's four-surface-vertex tets at the voxel
staircase's corners flatten into slivers once the surface is fitted closely.  Here:

- the sharp edges of the input (faces whose normals turn by more than ``angle_deg``) and its corners
  (vertices where they meet other than in a straight chain) are extracted once;
- each point of a sharp edge claims its nearest template surface vertex (a Voronoi assignment: along
  a line through a grid the claimed vertices form a chain of template edges); a claimed vertex is
  targeted at its nearest point of the feature lines, a corner's nearest vertex at the corner;
- the other vertices target the closest point of their tangentially relaxed position (``deform``'s
  ``relaxation``, weighted per vertex by :attr:`FeatureTargets.relaxation_weights`: 1 on smooth parts,
  0 within ``feature_radius`` cells of a feature, where relaxing would slide vertices off the edge);
- the template's boundary tets whose four vertices' targets are nearly coplanar are peeled
  (:func:`nvmg_warp.tetra.peel_template`), the others kept (at a sharp edge they do not flatten, and
  removing them would cut the edge).

:func:`fit_template` composes the three; the pipeline calls it in place of ``voxels_to_tets`` when a
target surface is given.  Lengths in the input's units unless stated; numpy + the Warp BVH.
"""

from __future__ import annotations

import numpy as np

from .closest import SurfaceClosestPoint
from .tetra import Template, peel_template, voxels_to_tets
from .voxelize import VoxelGrid


def weld(vertices: np.ndarray, faces: np.ndarray, *, tol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` x the bounding-box extent (seams of textured meshes), drop degenerate faces.

    Returns:
        ``(vertices (n', 3) float64, faces (m', 3) int64)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    ext = float(np.ptp(v, axis=0).max()) or 1.0
    key = np.round((v - v.min(axis=0)) / (tol * ext)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    f2 = inv.ravel()[f]
    ok = (f2[:, 0] != f2[:, 1]) & (f2[:, 1] != f2[:, 2]) & (f2[:, 0] != f2[:, 2])
    return v[first], f2[ok]


def feature_lines(vertices: np.ndarray, faces: np.ndarray, *, angle_deg: float = 40.0, outer_only: bool = True):
    """Sharp edges and corners of a triangle mesh.

    An edge is sharp when it is shared by exactly two faces whose normals turn by more than
    ``angle_deg``.  A corner is an end of the sharp-edge graph other than a straight pass: a vertex
    with one or more than two sharp edges, or two that turn by more than 30 deg.  With ``outer_only``
    an edge with a face buried inside another part of the mesh (:func:`nvmg_warp.quality.buried_faces`)
    is left out: the solid's surface does not follow it.

    Returns:
        ``(segments (k, 2, 3) float64, corners (c, 3) float64)``.
    """
    from .optim import adjacent_face_pairs
    from .quality import face_normals
    from .surface import orient_consistently

    v, f = weld(vertices, faces)
    if len(f) == 0:
        return np.zeros((0, 2, 3)), np.zeros((0, 3))
    f = orient_consistently(v, f)
    n = face_normals(v, f)
    pairs = adjacent_face_pairs(f)
    if len(pairs) == 0:
        return np.zeros((0, 2, 3)), np.zeros((0, 3))
    cos = np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]])
    sharp = pairs[cos < np.cos(np.radians(angle_deg))]
    if outer_only and len(sharp):
        # edges of parts buried in other parts (overlapping convex pieces) are no edges of the solid
        from .quality import buried_faces

        buried = buried_faces(v, f)
        sharp = sharp[~(buried[sharp[:, 0]] | buried[sharp[:, 1]])]
        if len(sharp) == 0:
            return np.zeros((0, 2, 3)), np.zeros((0, 3))
    fa, fb = np.sort(f[sharp[:, 0]], axis=1), np.sort(f[sharp[:, 1]], axis=1)
    # the shared edge: the two vertices of face a that are also in face b
    inb = (fa[:, :, None] == fb[:, None, :]).any(axis=2)
    edges = np.sort(fa[inb].reshape(-1, 2), axis=1) if inb.sum() == 2 * len(fa) else np.zeros((0, 2), np.int64)
    if len(edges) == 0:
        return np.zeros((0, 2, 3)), np.zeros((0, 3))
    edges = np.unique(edges, axis=0)
    deg = np.bincount(edges.ravel(), minlength=len(v))
    corner = (deg == 1) | (deg > 2)
    two = np.flatnonzero(deg == 2)
    if len(two):  # a kink in a chain of sharp edges is a corner too
        inc = np.concatenate([edges, edges[:, ::-1]])
        inc = inc[np.argsort(inc[:, 0], kind="stable")]
        pos = np.searchsorted(inc[:, 0], two)
        a, b = inc[pos, 1], inc[pos + 1, 1]
        d1, d2 = v[a] - v[two], v[b] - v[two]
        c = np.einsum("ij,ij->i", d1, d2) / np.maximum(np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1), 1e-30)
        corner[two[c > -np.cos(np.radians(30.0))]] = True
    return v[edges], v[np.flatnonzero(corner)]


def _closest_on_segments(p: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Closest point of each ``p[i]`` on segment ``seg[i]`` (rows paired), (n, 3)."""
    a, b = seg[:, 0], seg[:, 1]
    d = b - a
    t = np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    return a + np.clip(t, 0.0, 1.0)[:, None] * d


class FeatureTargets:
    """Targets ``(S, 3) -> (S, 3)`` of a template's surface vertices that keep the input's sharp edges.

    Call :meth:`bind` with the template before use (``fit_template`` does).  Not device-side: ``deform``
    calls it on the host every step (``SurfaceClosestPoint`` does the queries).

    Args:
        vertices: Input surface vertices [m], (n, 3).
        faces: Input triangles, (m, 3).
        cell_size: Template cell size [m].
        angle_deg: Normal turn above which an input edge is sharp.
        feature_radius: Vertices within this many cells of a feature are not relaxed.
        claim_radius: A feature point claims its nearest surface vertex only within this many cells.
        device: Warp device of the BVH.

    Attributes:
        relaxation_weights: (S,) float32, per-vertex factor of ``DeformConfig.relaxation``.
        fixed: (S,) bool, vertices pinned to a feature point.
        segments, corners: The input's sharp edges (k, 2, 3) and corners (c, 3).
    """

    def __init__(self, vertices, faces, *, cell_size: float, angle_deg: float = 40.0, feature_radius: float = 1.5,
                 claim_radius: float = 0.9, device=None):
        self.closest = SurfaceClosestPoint(vertices, faces, device=device)
        self.cell = float(cell_size)
        self.segments, self.corners = feature_lines(vertices, faces, angle_deg=angle_deg)
        self.feature_radius = float(feature_radius)
        self.claim_radius = float(claim_radius)
        self.fixed = None
        self.fixed_points = None
        self.relaxation_weights = None

    def _samples(self, spacing: float):
        seg = self.segments
        if len(seg) == 0:
            return np.zeros((0, 3)), np.zeros(0, np.int64)
        length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
        k = np.maximum(np.ceil(length / spacing).astype(np.int64), 1)
        sid = np.repeat(np.arange(len(seg)), k + 1)
        t = np.concatenate([np.linspace(0.0, 1.0, kk + 1) for kk in k])
        pts = seg[sid, 0] + t[:, None] * (seg[sid, 1] - seg[sid, 0])
        return pts, sid

    def bind(self, template: Template) -> FeatureTargets:
        """Assign feature points to ``template``'s surface vertices (at their template positions)."""
        from scipy.spatial import cKDTree

        xs = template.mesh.points[template.surface_vertices]
        S = len(xs)
        self.fixed = np.zeros(S, dtype=bool)
        self.fixed_points = np.zeros((S, 3))
        self.relaxation_weights = np.ones(S, dtype=np.float32)
        if len(self.segments) == 0 or S == 0:
            return self
        tree = cKDTree(xs)
        pts, sid = self._samples(0.1 * self.cell)
        dist, owner = tree.query(pts)
        near = dist < self.claim_radius * self.cell
        pts, sid, owner = pts[near], sid[near], owner[near]
        if len(owner):
            # each claimed vertex goes to its nearest point of the segments that claimed it
            proj = _closest_on_segments(xs[owner], self.segments[sid])
            d = np.linalg.norm(proj - xs[owner], axis=1)
            order = np.lexsort((d, owner))
            first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
            self.fixed[owner[first]] = True
            self.fixed_points[owner[first]] = proj[first]
        claim = np.full(S, np.inf)
        if len(owner):
            claim[owner[first]] = d[first]
        if len(self.corners):
            dc, oc = tree.query(self.corners)
            ok = dc < 1.5 * self.claim_radius * self.cell
            self.fixed[oc[ok]] = True
            self.fixed_points[oc[ok]] = self.corners[ok]
            claim[oc[ok]] = -1.0  # corners are never released
        self._release_collinear(template, claim)
        # no relaxation near a feature: it would slide the vertices across the edge
        all_pts, _ = self._samples(0.5 * self.cell)
        dn, _ = cKDTree(all_pts).query(self.closest(xs))
        self.relaxation_weights = (dn > self.feature_radius * self.cell).astype(np.float32)
        return self

    def _release_collinear(self, template: Template, claim: np.ndarray, *, min_area: float = 0.1) -> None:
        """Unpin one vertex of each surface triangle pinned flat.

        A triangle whose three vertices are pinned to nearly collinear feature points (area below
        ``min_area`` cells^2) would be flat, with sliver tets under it: the vertex that was farthest
        from its feature point is released; repeated until no such triangle is left.
        """
        row = np.full(len(template.mesh.points), -1, dtype=np.int64)
        row[template.surface_vertices] = np.arange(len(template.surface_vertices))
        fr = row[template.surface_faces]
        for _ in range(32):
            tri = fr[self.fixed[fr].all(axis=1)]
            if len(tri) == 0:
                return
            p = self.fixed_points[tri]
            area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
            tri = tri[area < min_area * self.cell ** 2]
            if len(tri) == 0:
                return
            worst = tri[np.arange(len(tri)), np.argmax(claim[tri], axis=1)]
            worst = worst[claim[worst] >= 0.0]
            if len(worst) == 0:
                return
            self.fixed[worst] = False
            claim[worst] = -np.inf

    def __call__(self, points) -> np.ndarray:
        """Targets of the surface vertices at ``points`` (S, 3) [m] -> (S, 3) float64."""
        out = self.closest(points)
        if self.fixed is not None and self.fixed.any() and len(out) == len(self.fixed):
            out[self.fixed] = self.fixed_points[self.fixed]
        return out


def flat_tets(template: Template, targets: np.ndarray, *, det_ratio: float = 0.25) -> np.ndarray:
    """Tets whose four vertices are all on the surface and whose targets are nearly coplanar, (T,) bool.

    Args:
        template: The template.
        targets: Target of each surface vertex [m], (S, 3), in ``template.surface_vertices`` order.
        det_ratio: ``|det|`` of the four targets below this fraction of a template cell's det
            (``cell_size^3``) counts as flat.
    """
    p = template.mesh.points.copy()
    p[template.surface_vertices] = targets
    on = np.zeros(len(p), dtype=bool)
    on[template.surface_vertices] = True
    t = template.mesh.tets
    a = p[t[:, 0]]
    det = np.einsum("ij,ij->i", p[t[:, 1]] - a, np.cross(p[t[:, 2]] - a, p[t[:, 3]] - a))
    return on[t].all(axis=1) & (np.abs(det) < det_ratio * template.cell_size ** 3)


def fit_template(grid: VoxelGrid, vertices, faces, *, device=None, features: bool = True,
                 angle_deg: float = 40.0) -> tuple[Template, FeatureTargets | SurfaceClosestPoint]:
    """Template and targets for fitting ``(vertices, faces)`` closely (in place of ``voxels_to_tets``).

    Builds the Kuhn template of ``grid``, computes the targets of its surface vertices, peels the
    boundary tets that would flatten (:func:`flat_tets`), and binds the targets to the peeled template.

    Args:
        grid: Occupancy of the input (``voxelize_mesh``).
        vertices: Input surface vertices [m], (n, 3).
        faces: Input triangles, (m, 3).
        device: Warp device of the BVH.
        features: Keep sharp edges (:class:`FeatureTargets`); False: plain closest points, every
            four-surface-vertex tet whose targets are flat peeled.
        angle_deg: Sharp-edge threshold of :func:`feature_lines`.

    Returns:
        ``(template, targets)``: pass both to ``nvmg_warp.optim.deform`` (with ``DeformConfig.relaxation``).
    """
    tpl = voxels_to_tets(grid)
    if features:
        tg = FeatureTargets(vertices, faces, cell_size=tpl.cell_size, angle_deg=angle_deg, device=device).bind(tpl)
    else:
        tg = SurfaceClosestPoint(vertices, faces, device=device)
    xs = tpl.mesh.points[tpl.surface_vertices]
    peeled, _ = peel_template(tpl, flat_tets(tpl, tg(xs)))
    if features:
        tg.bind(peeled)
    return peeled, tg

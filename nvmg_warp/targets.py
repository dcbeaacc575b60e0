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


def feature_lines(vertices: np.ndarray, faces: np.ndarray, *, angle_deg: float = 40.0, outer_only: bool = True,
                  return_normals: bool = False):
    """Sharp edges and corners of a triangle mesh.

    An edge is sharp when it is shared by exactly two faces whose normals turn by more than
    ``angle_deg``.  A corner is an end of the sharp-edge graph other than a straight pass: a vertex
    with one or more than two sharp edges, or two that turn by more than 30 deg.  With ``outer_only``
    an edge with a face buried inside another part of the mesh (:func:`nvmg_warp.quality.buried_faces`)
    is left out: the solid's surface does not follow it.

    Returns:
        ``(segments (k, 2, 3) float64, corners (c, 3) float64)``; with ``return_normals`` also the unit
        mean normal of each segment's two faces (k, 3) and the area-weighted vertex normal of each
        corner (c, 3) (outward where the mesh is consistently oriented).
    """
    from .optim import adjacent_face_pairs
    from .quality import face_normals
    from .surface import orient_consistently

    v, f = weld(vertices, faces)
    if len(f) == 0:
        return _empty(return_normals)
    f = orient_consistently(v, f)
    n = face_normals(v, f)
    pairs = adjacent_face_pairs(f)
    if len(pairs) == 0:
        return _empty(return_normals)
    cos = np.einsum("ij,ij->i", n[pairs[:, 0]], n[pairs[:, 1]])
    sharp = pairs[cos < np.cos(np.radians(angle_deg))]
    if outer_only and len(sharp):
        # edges of parts buried in other parts (overlapping convex pieces) are no edges of the solid
        from .quality import buried_faces

        buried = buried_faces(v, f)
        sharp = sharp[~(buried[sharp[:, 0]] | buried[sharp[:, 1]])]
        if len(sharp) == 0:
            return _empty(return_normals)
    fa, fb = np.sort(f[sharp[:, 0]], axis=1), np.sort(f[sharp[:, 1]], axis=1)
    # the shared edge: the two vertices of face a that are also in face b
    inb = (fa[:, :, None] == fb[:, None, :]).any(axis=2)
    if inb.sum() != 2 * len(fa):
        return _empty(return_normals)
    edges = np.sort(fa[inb].reshape(-1, 2), axis=1)
    pair_n = n[sharp[:, 0]] + n[sharp[:, 1]]
    edges, inv = np.unique(edges, axis=0, return_inverse=True)
    seg_n = np.zeros((len(edges), 3))
    np.add.at(seg_n, inv.ravel(), pair_n)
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
    cidx = np.flatnonzero(corner)
    if not return_normals:
        return v[edges], v[cidx]
    area_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros((len(v), 3))
    for k in range(3):
        np.add.at(vn, f[:, k], area_n)
    return v[edges], v[cidx], _unit(seg_n), _unit(vn[cidx])


def _unit(a: np.ndarray) -> np.ndarray:
    ln = np.linalg.norm(a, axis=1, keepdims=True)
    return np.divide(a, ln, out=np.zeros_like(a), where=ln > 0)


def _empty(normals: bool):
    out = (np.zeros((0, 2, 3)), np.zeros((0, 3)))
    return out + (np.zeros((0, 3)), np.zeros((0, 3))) if normals else out


def _template_normals(template: Template) -> np.ndarray:
    """Area-weighted outward normals of the template's surface vertices, (S, 3) unit, surface-row order."""
    p = template.mesh.points
    f = np.asarray(template.surface_faces, dtype=np.int64)
    area_n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    vn = np.zeros((len(p), 3))
    for k in range(3):
        np.add.at(vn, f[:, k], area_n)
    return _unit(vn[template.surface_vertices])


def _closest_on_segments(p: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Closest point of each ``p[i]`` on segment ``seg[i]`` (rows paired), (n, 3)."""
    a, b = seg[:, 0], seg[:, 1]
    d = b - a
    t = np.einsum("ij,ij->i", p - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    return a + np.clip(t, 0.0, 1.0)[:, None] * d


class FeatureTargets:
    """Targets ``(S, 3) -> (S, 3)`` of a template's surface vertices that keep the input's sharp edges.

    Call :meth:`bind` with the template before use (``fit_template`` does).  ``deform`` asks it on the
    device (:meth:`device_targets`) when both share one, else calls it on the host every step.

    Args:
        vertices: Input surface vertices [m], (n, 3).
        faces: Input triangles, (m, 3).
        cell_size: Template cell size [m].
        angle_deg: Normal turn above which an input edge is sharp.
        feature_radius: Vertices within this many cells of a feature are not relaxed.
        claim_radius: A feature point claims its nearest surface vertex only within this many cells.
        pin_blend: A pinned vertex targets ``closest + pin_blend (feature point - closest)`` (1: the feature point).
        device: Warp device of the BVH.

    Attributes:
        relaxation_weights: (S,) float32, per-vertex factor of ``DeformConfig.relaxation``.
        fixed: (S,) bool, vertices pinned to a feature point.
        segments, corners: The input's sharp edges (k, 2, 3) and corners (c, 3).
    """

    def __init__(self, vertices, faces, *, cell_size: float, angle_deg: float = 40.0, feature_radius: float = 0.0,
                 claim_radius: float = 0.9, pin_blend: float = 1.0, device=None):
        self.closest = SurfaceClosestPoint(vertices, faces, device=device)
        self.cell = float(cell_size)
        self.segments, self.corners, self.segment_normals, self.corner_normals = feature_lines(
            vertices, faces, angle_deg=angle_deg, return_normals=True)
        self.feature_radius = float(feature_radius)
        self.pin_blend = float(pin_blend)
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
        from .kernels.knn import nearest_within

        xs = template.mesh.points[template.surface_vertices]
        S = len(xs)
        self._pinned_key = None  # device copy of the pins, rebuilt on the next device call
        self.fixed = np.zeros(S, dtype=bool)
        self.fixed_points = np.zeros((S, 3))
        self.relaxation_weights = np.ones(S, dtype=np.float32)
        if len(self.segments) == 0 or S == 0:
            return self
        pts, sid = self._samples(0.1 * self.cell)
        # (only the nearest vertex within the claim radius counts: a radius-bounded query)
        dist, owner = nearest_within(xs, pts, self.claim_radius * self.cell)
        owner = np.minimum(owner, S - 1)  # none within the radius: dist is inf, never near
        # a feature claims only a vertex facing the same way (not one across a thin wall or gap)
        vn = _template_normals(template)
        facing = np.einsum("ij,ij->i", vn[owner], self.segment_normals[sid]) > 0
        near = (dist < self.claim_radius * self.cell) & facing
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
            dc, oc = nearest_within(xs, self.corners, 1.5 * self.claim_radius * self.cell)
            oc = np.minimum(oc, S - 1)
            ok = (dc < 1.5 * self.claim_radius * self.cell) & (np.einsum("ij,ij->i", vn[oc], self.corner_normals) > 0)
            self.fixed[oc[ok]] = True
            self.fixed_points[oc[ok]] = self.corners[ok]
            claim[oc[ok]] = -1.0  # corners are never released
        self._release_collinear(template, claim)
        # no relaxation near a feature: it would slide the vertices across the edge
        all_pts, _ = self._samples(0.5 * self.cell)
        r = self.feature_radius * self.cell
        # (the nearest feature sample within r, or at 0 distance when r is 0: beyond it the weight is 1)
        dn, _ = nearest_within(all_pts, self.closest(xs), r if r > 0 else 1e-9 * self.cell)
        self.relaxation_weights = (dn > r).astype(np.float32)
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

    @property
    def device(self):
        """Warp device of the BVH (``deform`` asks the targets on it when it runs there too)."""
        return self.closest.device

    def device_targets(self, points, surface_vertices, scale: float, origin, targets_out, *, hinted: bool) -> None:
        """Targets on the device (``SurfaceClosestPoint.device_targets``, then the pinned rows overwritten).

        Same contract as :meth:`nvmg_warp.closest.SurfaceClosestPoint.device_targets`: ``targets_out``
        (S,) vec3 in the caller's frame ``world = scale * x + origin``.
        """
        import warp as wp

        from .kernels.update import launch_scatter_rows

        self.closest.device_targets(points, surface_vertices, scale, origin, targets_out, hinted=hinted)
        if self.fixed is None or not self.fixed.any() or targets_out.shape[0] != len(self.fixed):
            return
        if self.pin_blend != 1.0:  # a blend needs the closest points: host path for the pinned rows
            host = targets_out.numpy().astype(np.float64) * scale + np.asarray(origin, dtype=np.float64)
            fx = self.fixed
            host[fx] += self.pin_blend * (self.fixed_points[fx] - host[fx])
            targets_out.assign(((host - np.asarray(origin)) / scale).astype(np.float32))
            return
        key = (float(scale), tuple(np.asarray(origin, dtype=np.float64).tolist()), targets_out.device)
        if getattr(self, "_pinned_key", None) != key:
            rows = np.flatnonzero(self.fixed).astype(np.int32)
            local = (self.fixed_points[rows] - np.asarray(origin, dtype=np.float64)) / float(scale)
            self._pinned_rows = wp.array(rows, dtype=wp.int32, device=targets_out.device)
            self._pinned_local = wp.array(local.astype(np.float32), dtype=wp.vec3, device=targets_out.device)
            self._pinned_key = key
        launch_scatter_rows(self._pinned_rows, self._pinned_local, targets_out)

    def __call__(self, points) -> np.ndarray:
        """Targets of the surface vertices at ``points`` (S, 3) [m] -> (S, 3) float64."""
        out = self.closest(points)
        if self.fixed is not None and self.fixed.any() and len(out) == len(self.fixed):
            fx = self.fixed
            out[fx] += self.pin_blend * (self.fixed_points[fx] - out[fx])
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
                 angle_deg: float = 40.0, trim: bool = False,
                 **feature_args) -> tuple[Template, FeatureTargets | SurfaceClosestPoint]:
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
        trim: Take the distance band's dilation of solid parts off ``grid`` first
            (:func:`nvmg_warp.thin.trim_band`), as :func:`fit_surface` does by default (so a tet budget
            counted here holds for it).
        **feature_args: Further keyword arguments of :class:`FeatureTargets` (``feature_radius``,
            ``claim_radius``).

    Returns:
        ``(template, targets)``: pass both to ``nvmg_warp.optim.deform`` (with ``DeformConfig.relaxation``).
    """
    if trim:
        from .thin import trim_band

        grid = trim_band(grid, vertices, faces, device=device)
    tpl = voxels_to_tets(grid)
    if features:
        tg = FeatureTargets(vertices, faces, cell_size=tpl.cell_size, angle_deg=angle_deg, device=device,
                            **feature_args).bind(tpl)
    else:
        tg = SurfaceClosestPoint(vertices, faces, device=device)
    xs = tpl.mesh.points[tpl.surface_vertices]
    peeled, _ = peel_template(tpl, flat_tets(tpl, tg(xs)))
    if features:
        tg.bind(peeled)
    return peeled, tg


def deform_fitted(template: Template, targets, *, config=None, device=None, seed: int = 0, callback=None,
                  retries: int = 2):
    """``nvmg_warp.optim.deform``, re-run while the deformed surface self-intersects.

    A vertex pinned to a feature point can be pulled past its neighbours, so that triangles of its fan
    overlap (the tets stay positive: the step bound guarantees that, not a fold-free surface).  When
    the surface self-intersects, the pins of the vertices of the intersecting triangles and of their
    surface neighbours are released, or, with none to release, the next run draws another noise
    stream (``seed + run``); at most ``retries`` re-runs from the template.  The run with the fewest
    self-intersecting pairs is returned (the first of them on a tie).

    Returns:
        ``(DeformResult, self_intersecting_pairs (k, 2) int64 of the returned surface, runs)``.
    """
    from .optim import deform
    from .quality import self_intersections

    best = None
    run_seed = int(seed)
    runs = 0
    while True:
        res = deform(template, targets, config=config, device=device, seed=run_seed, callback=callback)
        runs += 1
        si = res.self_intersections  # counted by the quality-kept snap, or count them here
        if si is None:
            si = self_intersections(res.points, template.surface_faces)
        if best is None or len(si) < len(best[1]):
            best = (res, si)
        if len(si) == 0 or runs > retries:
            return best[0], best[1], runs
        released = release_fold(template, targets, si)
        if not released:
            run_seed = int(seed) + runs


def release_fold(template: Template, targets, si: np.ndarray) -> bool:
    """Release the pins and the tangential relaxation of the vertices around self-intersecting triangles.

    ``si`` (k, 2) are pairs of rows of ``template.surface_faces``; the vertices of those triangles and
    of the triangles around them lose their pin (:class:`FeatureTargets`) and their relaxation weight
    (a pin pulls a vertex past its neighbours; the relaxation folds fans in tight concave spots too).
    Returns True when anything was released.
    """
    if not isinstance(targets, FeatureTargets) or targets.fixed is None or len(si) == 0:
        return False
    row = np.full(len(template.mesh.points), -1, dtype=np.int64)
    row[template.surface_vertices] = np.arange(len(template.surface_vertices))
    bad = np.unique(template.surface_faces[np.asarray(si).ravel()])
    ring = np.isin(template.surface_faces, bad).any(axis=1)
    release = row[np.unique(template.surface_faces[ring])]
    released = False
    if targets.fixed[release].any():
        targets.fixed[release] = False
        targets._pinned_key = None
        released = True
    rw = targets.relaxation_weights
    if rw is not None and (rw[release] > 0).any():
        rw[release] = 0.0
        released = True
    return released


def fit_config(base=None, **changes):
    """The ``DeformConfig`` the feature-aware fit was measured with (``benchmarks/fidelity.py``).

    ``base`` (default ``DeformConfig()``) with tangential relaxation 1, data weight 5 -> 20 and the
    quality-kept final snap (aspect ratio 4.5, dihedral 12 deg), then ``changes``.
    """
    from .config import DeformConfig

    cfg = (base if base is not None else DeformConfig()).replace(
        relaxation=1.0, weight_projection_final=20.0, snap_final=True, snap_max_aspect=4.5, snap_min_dihedral=12.0)
    return cfg.replace(**changes) if changes else cfg


def qef_stage(template: Template, result, vertices, faces, *, config, device=None, seed: int = 0, callback=None,
              steps: int = 10, closest=None, relaxation_weights=None, retries: int = 1, kind: str = "qef",
              **qef_args):
    """Continue a fitted deformation toward the tangent-plane (QEF) targets of :mod:`nvmg_warp.features`.

    The last ``steps`` steps of ``config``'s schedule run again from ``result.points`` with the
    :class:`~nvmg_warp.features.QEFTargets` of the input (re-solved at every step), then ``config``'s
    final snap: the vertices of concave creases and sharp edges reach them.  Flip-free as ``deform``.
    If the surface self-intersects, the vertices of the crossing triangles and their neighbours take the
    plain closest point and the stage runs again (at most ``retries`` times); the run with the fewest
    self-intersecting pairs is returned.

    Returns:
        ``(DeformResult, self_intersecting_pairs (k, 2) int64)``.
    """
    from .features import QEFTargets
    from .optim import deform
    from .quality import self_intersections

    if kind == "ls":  # the least-squares places of both Chamfer directions (nvmg_warp.lsfit)
        from .closest import SurfaceClosestPoint
        from .lsfit import LSTargets

        cp = closest if closest is not None else SurfaceClosestPoint(vertices, faces, device=device)
        q = LSTargets(vertices, faces, cell_size=template.cell_size, closest=cp,
                      device=device if device is not None else "cpu", **qef_args).bind(template)
    elif kind == "qef":
        q = QEFTargets(vertices, faces, cell_size=template.cell_size, closest=closest, device=device,
                       **qef_args).bind(template)
    else:
        raise ValueError(f"qef_stage: kind must be 'qef' or 'ls', got {kind!r}")
    if relaxation_weights is not None:
        q.relaxation_weights = relaxation_weights
    best = None
    for _ in range(1 + max(int(retries), 0)):
        res = deform(template, q, config=config, device=device, seed=seed, callback=callback,
                     start_points=result.points, first_step=max(config.steps - int(steps), 0))
        si = res.self_intersections
        if si is None:
            si = self_intersections(res.points, template.surface_faces)
        if best is None or len(si) < len(best[1]):
            best = (res, si)
        # a fold: the vertices of the crossing triangles (and their ring) keep the plain closest point
        if len(best[1]) == 0:
            break
        new = q.release(si.ravel())
        rw = getattr(q, "relaxation_weights", None)
        if rw is not None and (rw[q.plain] > 0).any():  # and no tangential relaxation there
            rw = np.array(rw, dtype=np.float32)
            rw[q.plain] = 0.0
            q.relaxation_weights = rw
            new += 1
        if new == 0:
            break
    return best


class _FixedTargets:
    """A ``closest_point`` callable that answers the same targets (S, 3) whatever it is asked (host path)."""

    def __init__(self, targets: np.ndarray):
        self.targets = np.asarray(targets, dtype=np.float64)

    def __call__(self, points) -> np.ndarray:
        return self.targets.copy()


def ls_stage(template: Template, result, vertices, faces, *, config, device=None, seed: int = 0, callback=None,
             rounds: int = 2, steps: int = 0, release: int = 1, prefilter: bool = False,
             tri_ar_rise: float | None = 0.03, tri_ar_limit: float = 1.5, snap_max_aspect: float | None = None,
             snap_min_dihedral: float | None = None, clamp_box: bool | None = None, **ls_args):
    """Move the surface vertices to their least-squares places against the input (:mod:`nvmg_warp.lsfit`).

    Each of ``rounds`` rounds solves :meth:`nvmg_warp.lsfit.LSFit.solve` at the current surface and runs
    ``config``'s last ``steps`` steps toward those targets (0: none), then its quality-kept snap onto
    them (``snap_max_aspect`` / ``snap_min_dihedral`` in place of ``config``'s when given): the steps and
    the snap are ``deform``'s, exactly flip-free, and the snap holds back the vertices of tets it would
    spoil and of triangles it would make intersect.  A round whose steps leave self-intersecting triangles
    is run again with the vertices of those triangles and their ring held where they are (at most
    ``release`` times), then without its steps; a round that still does is dropped (the stage stops), and
    so is one that leaves the mean aspect ratio of the surface triangles above both ``tri_ar_limit`` and
    ``1 + tri_ar_rise`` times its value before the stage (None: no limit); ``prefilter`` holds the
    vertices of triangles that would cross at the targets before the snap.  ``clamp_box`` (None:
    :data:`LS_CLAMP_BOX`) keeps the targets inside the input's axis-aligned bounding box: the least-squares
    place of a vertex next to a rounded corner overshoots past the input's extreme planes, which leaves a
    flat base resting on a few poking vertices instead of its whole face (session 10, docs/session10_sim.md).

    Returns:
        ``(DeformResult, self_intersecting_pairs (k, 2) int64)``: ``result`` with the new points (its history
        kept, the stage's time added to ``seconds`` and ``snap_seconds``).
    """
    import dataclasses

    from .lsfit import LSFit, surface_rows
    from .optim import deform
    from .quality import self_intersections, tri_aspect_ratio

    sv = np.asarray(template.surface_vertices, dtype=np.int64)
    if len(sv) == 0 or rounds <= 0:
        si = result.self_intersections
        return result, (si if si is not None else self_intersections(result.points, template.surface_faces))
    dev = device if device is not None else "cpu"
    ls = LSFit(vertices, faces, cell_size=template.cell_size, device=dev, **ls_args)
    fr = surface_rows(template)
    changes = {"snap_final": True, "relaxation": 0.0}
    if snap_max_aspect is not None:
        changes["snap_max_aspect"] = float(snap_max_aspect)
    if snap_min_dihedral is not None:
        changes["snap_min_dihedral"] = float(snap_min_dihedral)
    cfg = config.replace(**changes)
    pts = result.points
    tri0 = tri_aspect_ratio(pts, template.surface_faces).mean() if tri_ar_rise is not None else 0.0
    si = kept = None
    seconds = snap_seconds = 0.0
    box = (np.min(vertices, axis=0), np.max(vertices, axis=0))
    for _ in range(int(rounds)):
        tg = _FixedTargets(ls.solve(pts[sv], fr))
        if LS_CLAMP_BOX if clamp_box is None else clamp_box:
            np.clip(tg.targets, box[0], box[1], out=tg.targets)
        if prefilter:
            # triangles that would cross at the targets: their vertices (and ring) stay (the snap would find
            # them after moving, and move again without them: one self-intersection test instead of two)
            at = pts.copy()
            at[sv] = tg.targets
            cross = self_intersections(at, template.surface_faces)
            if len(cross):
                bad = np.unique(fr[np.asarray(cross).ravel()])
                ring = np.unique(fr[np.isin(fr, bad).any(axis=1)])
                tg.targets[ring] = pts[sv][ring]
        k = int(steps)
        r = None
        for attempt in range(int(release) + 2):
            r = deform(template, tg, config=cfg, device=device, seed=seed, callback=callback, start_points=pts,
                       first_step=max(cfg.steps - k, 0))
            seconds += r.seconds
            snap_seconds += r.snap_seconds
            rsi = r.self_intersections
            if rsi is None:
                rsi = self_intersections(r.points, template.surface_faces)
            if len(rsi) == 0 or k == 0:
                break
            if attempt < int(release):  # the steps folded the surface: hold the vertices there and their ring
                bad = np.unique(fr[np.asarray(rsi).ravel()])
                ring = np.unique(fr[np.isin(fr, bad).any(axis=1)])
                tg.targets[ring] = pts[sv][ring]
            else:
                k = 0  # still folded: the snap alone
        if len(rsi):
            break
        if tri_ar_rise is not None and tri_aspect_ratio(r.points, template.surface_faces).mean() > max(
                tri_ar_limit, tri0 * (1 + tri_ar_rise)):
            break  # the surface triangles got worse, past the limit (a sheet's rim squeezed flat): not kept
        pts, si, kept = r.points, rsi, r
    if kept is None:  # no round kept
        si = result.self_intersections
        return result, (si if si is not None else self_intersections(result.points, template.surface_faces))
    out = dataclasses.replace(result, points=pts, self_intersections=si, min_det_ratio=kept.min_det_ratio,
                              seconds=result.seconds + seconds, snap_seconds=result.snap_seconds + snap_seconds)
    return out, si


#: Least-squares stage of :func:`fit_surface` after the QEF stage (``None``: off); keyword arguments of
#: :func:`ls_stage`.
LS_STAGE: dict | None = {"rounds": 2, "iterations": 1}
#: Default of :func:`ls_stage`'s ``clamp_box``.
LS_CLAMP_BOX: bool = True


#: QEF stage of :func:`fit_surface` (``None``: off); keyword arguments of :func:`qef_stage`. ``radius`` and
#: ``max_move`` 1.5 cells (QEFTargets' own defaults are 1.0 and 0.75) since session 11: the farthest input points
#: lie on concave sharp edges 1.0-1.2 cells inside the output, out of reach of a 0.75-cell move; on the 77
#: fidelity meshes at 32³ the Hausdorff median went 0.66 -> 0.62 cells (41 better, 27 worse), Chamfer median,
#: tet quality and self-intersections unchanged (``docs/session11_fit/``).
QEF_STAGE: dict | None = {"steps": 10, "samples_per_vertex": 12, "max_move": 1.5, "radius": 1.5}


def bridged_share(points, surface_faces, vertices, faces, cell_size: float, *, samples: int = 4000,
                  seed: int = 7, far: float = 0.5) -> float:
    """Share of the input -> output Chamfer half carried by input points more than ``far`` cells from the output.

    On the corpus those points lie inside the output (grooves, gaps and holes that the voxelizer's
    distance band filled and the fitted surface bridges), so a large share says the band should be
    trimmed (:func:`nvmg_warp.thin.trim_band`).  ``samples`` area-uniform input points.
    """
    from .quality import sample_surface

    ps = sample_surface(np.asarray(vertices, dtype=np.float64), np.asarray(faces), samples, seed=seed)
    d = np.linalg.norm(SurfaceClosestPoint(points, surface_faces)(ps) - ps, axis=1)
    tot = float(d.sum())
    return float(d[d > far * cell_size].sum() / tot) if tot > 0 else 0.0


def _sample_chamfer(points, surface_faces, vertices, faces, *, samples: int = 4000, seed: int = 11) -> float:
    """Two-sided mean point-to-surface distance of ``samples`` points each way (the selection of ``trim='auto'``)."""
    from .quality import sample_surface

    pa = sample_surface(points, surface_faces, samples, seed=seed)
    pb = sample_surface(np.asarray(vertices, dtype=np.float64), np.asarray(faces), samples, seed=seed + 1)
    da = np.linalg.norm(SurfaceClosestPoint(vertices, faces)(pa) - pa, axis=1)
    db = np.linalg.norm(SurfaceClosestPoint(points, surface_faces)(pb) - pb, axis=1)
    return 0.5 * float(da.mean() + db.mean())


#: ``trim='auto'`` of :func:`fit_surface`: the trimmed fit is tried when more than this share of the
#: untrimmed fit's input -> output Chamfer comes from input points over half a cell away (:func:`bridged_share`)
TRIM_GATE = 0.05
#: When ``trim='auto'`` of :func:`fit_surface` chooses between the untrimmed and the trimmed grid: ``"main"``
#: after the main deformation of each (the gate and the comparison on those surfaces; the QEF and
#: least-squares stages then run once, on the one kept), ``"final"`` after the whole fit of each but the
#: least-squares stage (session 5: the QEF stage ran on both).
TRIM_SELECT = "main"
#: default ``trim`` of :func:`fit_surface` (``'auto'`` changes the tet count, so a tet budget counted on the
#: untrimmed template, ``pipeline.fit_tet_budget``, would not hold: opt-in)
TRIM_DEFAULT = False


def _fit_main(grid: VoxelGrid, vertices, faces, *, cfg, qef, device, seed, callback, retries) -> dict:
    """The first part of :func:`fit_surface` on one grid: template, targets and the main deformation.

    With ``qef`` the main run is ``cfg``'s schedule less the QEF stage's steps, without its snap (the QEF
    stage continues it); without, :func:`deform_fitted` runs the whole fit.  Returns a dict for
    :func:`_fit_finish` (``template``, ``targets``, ``result``, ``runs``, ...).
    """
    from .optim import deform

    template, targets = fit_template(grid, vertices, faces, device=device, trim=False)
    if qef is None:
        res, si, runs = deform_fitted(template, targets, config=cfg, device=device, seed=seed, callback=callback,
                                      retries=retries)
        return {"template": template, "targets": targets, "result": res, "si": si, "runs": runs, "qef": None}
    qargs = dict(qef)
    # the QEF stage's steps come out of the schedule: 60 -> 50 + 10 (the last 10 of 50 again)
    k = min(int(qargs.get("steps", 10)), cfg.steps // 6)
    qargs["steps"] = k
    main_steps = int(qargs.pop("main_steps", cfg.steps - k))
    # (no self-intersection test of this unsnapped surface: the stage tests its own result, and a fold
    # there re-runs the fit with its pin and relaxation release below)
    r1 = deform(template, targets, config=cfg.replace(snap_final=False, steps=main_steps), device=device,
                seed=seed, callback=callback)
    return {"template": template, "targets": targets, "result": r1, "si": None, "runs": 1, "qef": qargs,
            "main_steps": main_steps}


def _fit_finish(main: dict, vertices, faces, *, cfg, qef_snap, device, seed, callback, retries, trimmed):
    """The rest of :func:`fit_surface` after :func:`_fit_main`: the QEF stage and its fold handling.

    Returns ``(template, DeformResult, self_intersecting_pairs, runs)`` (runs counted from the main run on).
    """
    template, targets, runs = main["template"], main["targets"], main["runs"]
    if main["qef"] is None:
        return template, main["result"], main["si"], runs
    qargs, main_steps, r1 = main["qef"], main["main_steps"], main["result"]
    base_template = template
    closest = getattr(targets, "closest", targets)
    rw = getattr(targets, "relaxation_weights", None)
    res, si = qef_stage(template, r1, vertices, faces, config=cfg.replace(steps=main_steps, snap_final=qef_snap),
                        device=device, seed=seed, callback=callback, closest=closest, relaxation_weights=rw,
                        **qargs)
    runs += 1
    if len(si) and release_fold(template, targets, si):  # a fold: the fit again without its pins there
        r1, _, runs1 = deform_fitted(template, targets, config=cfg.replace(snap_final=False, steps=main_steps),
                                     device=device, seed=seed, callback=callback, retries=retries)
        rq, siq = qef_stage(template, r1, vertices, faces, config=cfg.replace(steps=main_steps), device=device,
                            seed=seed, callback=callback, closest=closest,
                            relaxation_weights=getattr(targets, "relaxation_weights", None), **qargs)
        runs += runs1 + 1
        if len(siq) < len(si):
            res, si = rq, siq
    if len(si) and not trimmed:
        # folded: the pin-releasing re-runs of the fit with its own snap, the better one kept (a trimmed
        # fit tries the untrimmed one instead, in fit_surface)
        r2, si2, runs2 = deform_fitted(base_template, targets, config=cfg, device=device, seed=seed,
                                       callback=callback, retries=retries)
        runs += runs2
        if len(si2) < len(si):
            res, si, template = r2, si2, base_template
    return template, res, si, runs


def _fit_auto_trim(grid: VoxelGrid, vertices, faces, *, config, device, seed, callback, retries, fallback, qef, ls):
    """``fit_surface(trim='auto')`` with the choice made after the main deformations (:data:`TRIM_SELECT` "main").

    The main run of the untrimmed grid (:func:`_fit_main`) first; where more than :data:`TRIM_GATE` of its input
    -> output distance comes from points over half a cell away (:func:`bridged_share`), the main run of the
    trimmed grid too, and the one nearer the input (:func:`_sample_chamfer`) goes on through the QEF stage
    (:func:`_fit_finish`) and the least-squares stage; a trimmed fit that folds there is replaced by the
    untrimmed one (finished from its main run), then the plain stage as in :func:`fit_surface`.
    """
    from .config import DeformConfig
    from .optim import deform
    from .quality import self_intersections
    from .thin import trim_band

    cfg = config if config is not None else fit_config()
    ls = dict(ls) if ls is not None else None
    qef_snap = bool(ls.pop("qef_snap", True)) if ls is not None else True
    kw = dict(cfg=cfg, qef=qef, device=device, seed=seed, callback=callback, retries=retries)
    m0 = _fit_main(grid, vertices, faces, **kw)
    share = bridged_share(m0["result"].points, m0["template"].surface_faces, vertices, faces,
                          m0["template"].cell_size)
    runs, chosen, trimmed = m0["runs"], m0, False
    if share > TRIM_GATE:
        trimmed_grid = trim_band(grid, vertices, faces, device=device)
        if trimmed_grid is not grid:
            m1 = _fit_main(trimmed_grid, vertices, faces, **kw)
            runs += m1["runs"]
            c0 = _sample_chamfer(m0["result"].points, m0["template"].surface_faces, vertices, faces)
            c1 = _sample_chamfer(m1["result"].points, m1["template"].surface_faces, vertices, faces)
            if c1 < c0:
                chosen, trimmed = m1, True

    def finish(m, is_trimmed):
        t, r, si, n = _fit_finish(m, vertices, faces, cfg=cfg, qef_snap=qef_snap, device=device, seed=seed,
                                  callback=callback, retries=retries, trimmed=is_trimmed)
        n -= m["runs"]  # (the main run is counted already)
        if ls is not None and len(si) == 0:
            r, si = ls_stage(t, r, vertices, faces, config=cfg, device=device, seed=seed, callback=callback, **ls)
            n += 1
        return t, r, si, n

    template, res, si, n = finish(chosen, trimmed)
    runs += n
    if len(si) and trimmed:  # the trimmed fit folded: the untrimmed one, from its main run
        t2, r2, si2, n2 = finish(m0, False)
        runs += n2
        if len(si2) < len(si):
            template, res, si, trimmed = t2, r2, si2, False
    info = {"runs": runs, "fallback": False, "untrimmed": False, "bridged": share, "trimmed": trimmed}
    if len(si) and fallback:
        plain = voxels_to_tets(grid)
        r0 = deform(plain, SurfaceClosestPoint(vertices, faces, device=device), config=DeformConfig(), device=device,
                    seed=seed, callback=callback)
        si0 = self_intersections(r0.points, plain.surface_faces)
        info["runs"] += 1
        if len(si0) < len(si):
            return plain, r0, si0, dict(info, fallback=True, trimmed=False)
    return template, res, si, info


def fit_surface(grid: VoxelGrid, vertices, faces, *, config=None, device=None, seed: int = 0, callback=None,
                retries: int = 1, fallback: bool = True, qef=QEF_STAGE, trim=TRIM_DEFAULT, ls=LS_STAGE):
    """Fit a flip-free tet mesh of ``grid`` to ``(vertices, faces)`` closely: the whole close-fit stage.

    With ``trim='auto'`` (opt-in: :data:`TRIM_DEFAULT` is False) the untrimmed fit runs first; when more than
    :data:`TRIM_GATE` of its input -> output distance comes from input points over half a cell away
    (:func:`bridged_share`: grooves and gaps the band filled), the trimmed fit runs too and the one nearer
    the input (a 4000-sample two-sided Chamfer) is kept, the untrimmed one on fewer self-intersections;
    both without the least-squares stage, which then runs on the one kept.
    ``info`` then also has ``bridged`` (that share) and ``trimmed`` (True when the trimmed fit was kept).
    With ``trim=True``, the distance band's dilation of solid parts is taken off the grid first
    (:func:`nvmg_warp.thin.trim_band`); if that fit self-intersects, the untrimmed fit runs too and the
    one with fewer self-intersecting pairs is kept (the trimmed one on a tie).  :func:`fit_template`
    (peeled template, feature targets), then
    :func:`deform_fitted` with ``config`` (default :func:`fit_config`).  With ``qef`` (default
    :data:`QEF_STAGE`; ``None``: off) that fit runs without its snap, then :func:`qef_stage` (``qef``
    holds its keyword arguments, plus ``main_steps``: the steps of the first run, by default ``config.steps``
    less the stage's, at most a sixth of them): the last steps again
    toward the input's tangent planes, then the snap; if that surface self-intersects,
    :func:`deform_fitted` with the snap runs too and the one with fewer pairs is kept.  If the surface
    still self-intersects and ``fallback`` is set, the plain stage (``voxels_to_tets`` of the untrimmed
    grid + closest points + ``DeformConfig()``, the mesher before issue 13) runs too and the one with
    fewer self-intersecting pairs is kept (the fit on a tie).  ``benchmarks/fidelity.py`` measures it.

    Returns:
        ``(template, DeformResult, self_intersecting_pairs (k, 2) int64, info)``; ``info`` has ``runs``
        (deformations run), ``fallback`` (True when the plain result was kept) and ``untrimmed`` (True
        when the kept result is of the untrimmed grid although the trim emptied voxels: its tet count is
        that of ``fit_template(trim=False)``).
    """
    from .config import DeformConfig
    from .optim import deform
    from .quality import self_intersections
    from .thin import trim_band

    if isinstance(trim, str):
        if trim != "auto":
            raise ValueError(f"fit_surface: trim must be True, False or 'auto', got {trim!r}")
        if TRIM_SELECT == "main":
            return _fit_auto_trim(grid, vertices, faces, config=config, device=device, seed=seed, callback=callback,
                                  retries=retries, fallback=fallback, qef=qef, ls=ls)
        # both candidates without the least-squares stage; the one kept then takes it (one stage, not two)
        kw = dict(config=config, device=device, seed=seed, callback=callback, retries=retries, fallback=fallback,
                  qef=qef, ls=None)
        t0, r0, si0, info0 = fit_surface(grid, vertices, faces, trim=False, **kw)
        share = bridged_share(r0.points, t0.surface_faces, vertices, faces, t0.cell_size)
        best = (t0, r0, si0, dict(info0, bridged=share, trimmed=False))
        runs = info0["runs"]
        trimmed_grid = grid if share <= TRIM_GATE or info0["fallback"] else trim_band(grid, vertices, faces,
                                                                                     device=device)
        if trimmed_grid is not grid:
            t1, r1, si1, info1 = fit_surface(trimmed_grid, vertices, faces, trim=False, **kw)
            runs += info1["runs"]
            if not info1["fallback"] and len(si1) <= len(si0):
                c0 = _sample_chamfer(r0.points, t0.surface_faces, vertices, faces)
                c1 = _sample_chamfer(r1.points, t1.surface_faces, vertices, faces)
                if c1 < c0 or len(si1) < len(si0):
                    best = (t1, r1, si1, dict(info1, bridged=share, trimmed=True))
        tb, rb, sib, infob = best
        if ls is not None and len(sib) == 0 and not infob["fallback"]:
            ls_args = {k: v for k, v in dict(ls).items() if k != "qef_snap"}
            rb, sib = ls_stage(tb, rb, vertices, faces, config=config if config is not None else fit_config(),
                               device=device, seed=seed, callback=callback, **ls_args)
            runs += 1
        return tb, rb, sib, dict(infob, runs=runs)
    fit_grid = trim_band(grid, vertices, faces, device=device) if trim else grid
    trimmed = fit_grid is not grid  # trim_band returns the grid itself when it empties nothing
    cfg = config if config is not None else fit_config()
    ls = dict(ls) if ls is not None else None
    # with the least-squares stage after it, the QEF stage can leave its snap to that stage's (one snap less)
    qef_snap = bool(ls.pop("qef_snap", True)) if ls is not None else True
    main = _fit_main(fit_grid, vertices, faces, cfg=cfg, qef=qef, device=device, seed=seed, callback=callback,
                     retries=retries)
    template, res, si, runs = _fit_finish(main, vertices, faces, cfg=cfg, qef_snap=qef_snap, device=device, seed=seed,
                                          callback=callback, retries=retries, trimmed=trimmed)
    if ls is not None and len(si) == 0:
        res, si = ls_stage(template, res, vertices, faces, config=cfg, device=device, seed=seed, callback=callback,
                           **ls)
        runs += 1
    if len(si) and trimmed:  # the trimmed fit folded: the untrimmed fit too
        t2, r2, si2, info2 = fit_surface(grid, vertices, faces, config=config, device=device, seed=seed,
                                         callback=callback, retries=retries, fallback=fallback, qef=qef, trim=False,
                                         ls=ls)
        if len(si2) < len(si):
            return t2, r2, si2, {"runs": runs + info2["runs"], "fallback": info2["fallback"], "untrimmed": True}
        runs += info2["runs"]
    if len(si) and fallback:
        plain = voxels_to_tets(grid)
        r0 = deform(plain, SurfaceClosestPoint(vertices, faces, device=device), config=DeformConfig(), device=device,
                    seed=seed, callback=callback)
        si0 = self_intersections(r0.points, plain.surface_faces)
        if len(si0) < len(si):
            return plain, r0, si0, {"runs": runs + 1, "fallback": True, "untrimmed": trimmed}
        runs += 1
    return template, res, si, {"runs": runs, "fallback": False, "untrimmed": False}

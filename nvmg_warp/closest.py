"""Exact closest points on a triangle mesh through a Warp BVH (``wp.Mesh`` + ``wp.mesh_query_point_no_sign``).

The query is unsigned, so open, multi-part and self-intersecting surfaces are fine.  Coordinates are
shifted to the mesh's bounding-box centre before the float32 BVH is built, so large offsets in the
input frame do not cost precision; the returned points are mapped back in float64.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._warp import init_warp
from .errors import InvalidMeshError
from .kernels.closest import eval_closest_point, eval_closest_point_hinted, launch_surface_targets


def _buried_faces(v: np.ndarray, f: np.ndarray, threshold: float, device) -> np.ndarray:
    """Faces whose centroid has generalized winding number above ``threshold`` w.r.t. the whole mesh, (F,) bool."""
    from .kernels.winding import launch_point_occupancy
    from .surface import orient_consistently

    fo = orient_consistently(v, f)
    mesh = wp.Mesh(points=wp.array(v.astype(np.float32), dtype=wp.vec3, device=device),
                   indices=wp.array(fo.astype(np.int32).ravel(), dtype=wp.int32, device=device),
                   support_winding_number=True)
    # The winding number is singular on the face itself: test both sides of the centroid.  An outer face
    # has ~0 on one side; a buried face is inside (>= 1) on both.
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    extent = float(np.ptp(v, axis=0).max())
    c = tri.mean(axis=1)
    q = np.concatenate([c + 1e-4 * extent * n, c - 1e-4 * extent * n])
    qw = wp.array(q.astype(np.float32), dtype=wp.vec3, device=device)
    inside = wp.zeros(len(q), dtype=wp.int32, device=device)
    dist = wp.zeros(len(q), dtype=float, device=device)
    launch_point_occupancy(mesh, qw, 4.0 * extent + 1e-30, inside, dist, accuracy=2.0, threshold=threshold)
    ins = inside.numpy().reshape(2, -1) == 1
    return ins[0] & ins[1]


class SurfaceClosestPoint:
    """Callable ``(N, 3) float64 -> (N, 3) float64`` returning the exact closest point on a triangle mesh.

    Args:
        vertices: Surface vertices [m], shape (n, 3), float.
        faces: Triangles, shape (m, 3), integer; any orientation, may be open or self-intersecting.
        device: Warp device (``None``: Warp's default).
        outer_only: Leave out the faces buried inside other parts of the same mesh (generalized winding
            number of the face centroid above ``buried_threshold``; overlapping convex pieces,
            self-intersecting unions): a solid's boundary cannot pass through them, and a deformed
            surface pulled onto them folds.  Falls back to all faces if that would leave fewer than 1%.
        buried_threshold: Winding-number threshold of ``outer_only`` (outer surface ~0.5, buried >= 1).

    Example:
        >>> import numpy as np
        >>> cp = SurfaceClosestPoint(np.eye(3), np.array([[0, 1, 2]]), device="cpu")
        >>> np.round(cp(np.array([[1.0, 1.0, 1.0]])), 6).tolist()
        [[0.333333, 0.333333, 0.333333]]
    """

    def __init__(self, vertices, faces, *, device=None, outer_only: bool = False, buried_threshold: float = 0.75):
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise InvalidMeshError(f"vertices: expected (n, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise InvalidMeshError(f"faces: expected (m, 3), got {f.shape}")
        if not np.isfinite(v).all():
            raise InvalidMeshError("vertices contain NaN/inf")
        if f.min() < 0 or f.max() >= len(v):
            raise InvalidMeshError("faces index out of range")
        init_warp()
        self.device = wp.get_device(device)
        lo, hi = v.min(axis=0), v.max(axis=0)
        # the local frame: float64 subtraction before the float32 BVH (1e9 m away float32 steps are 64 m)
        self.center = 0.5 * (lo + hi)
        self.extent = float(max(np.max(hi - lo), 1e-30))
        if outer_only:
            keep = ~_buried_faces(v - self.center, f, buried_threshold, self.device)
            if keep.sum() >= max(1, len(f) // 100):
                f = f[keep]
        self.face_count = len(f)
        self._points = wp.array((v - self.center).astype(np.float32), dtype=wp.vec3, device=self.device)
        self._indices = wp.array(f.astype(np.int32).ravel(), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self._points, indices=self._indices)
        self._cap = 0
        self._q = self._c = self._found = None
        self._hint_n = 0  # the last call's closest points (self._c[:n]) bound the next call's search

    def _ensure(self, n: int) -> None:
        if n > self._cap:
            self._cap = max(n, 2 * self._cap)
            self._q = wp.zeros(self._cap, dtype=wp.vec3, device=self.device)
            self._c = wp.zeros(self._cap, dtype=wp.vec3, device=self.device)
            self._found = wp.zeros(self._cap, dtype=wp.int32, device=self.device)
            self._hint_n = 0

    def query_warp(self, queries: wp.array, closest_out: wp.array, *, max_dist: float | None = None) -> None:
        """Device-side query in the *centred* frame (``x - self.center``): ``(n,) vec3 -> (n,) vec3``."""
        n = queries.shape[0]
        self._ensure(n)
        md = float(max_dist) if max_dist is not None else 1e30
        wp.launch(eval_closest_point, dim=n, inputs=[self.mesh.id, queries, md],
                  outputs=[closest_out, self._found], device=self.device)

    def device_targets(self, points: wp.array, surface_vertices: wp.array, scale: float, origin, targets_out: wp.array,
                       *, hinted: bool) -> None:
        """Closest points of ``points[surface_vertices]`` into ``targets_out``, on the device, in the caller's frame.

        The caller's frame maps to the input frame as ``world = scale * x + origin`` (``origin`` (3,) [m]);
        with ``hinted`` the current ``targets_out`` (last call's answers) bound the search.
        """
        shift = np.asarray(origin, dtype=np.float64) - self.center
        launch_surface_targets(self.mesh.id, points, surface_vertices, scale, shift, 1e-5 * self.extent, hinted,
                               targets_out, device=self.device)

    def __call__(self, points) -> np.ndarray:
        """Closest points to ``points`` [m], shape (N, 3), float64 -> (N, 3), float64."""
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"expected (N, 3) points, got {p.shape}")
        n = len(p)
        if n == 0:
            return np.zeros((0, 3), dtype=np.float64)
        self._ensure(n)
        q = self._q[:n]
        q.assign((p - self.center).astype(np.float32))
        c = self._c[:n]
        if self._hint_n == n:  # repeated queries of the same point set (an optimiser): warm start
            wp.launch(eval_closest_point_hinted, dim=n, inputs=[self.mesh.id, q, c, 1e-5 * self.extent],
                      outputs=[c, self._found[:n]], device=self.device)
        else:
            wp.launch(eval_closest_point, dim=n, inputs=[self.mesh.id, q, 1e30],
                      outputs=[c, self._found[:n]], device=self.device)
        self._hint_n = n
        return c.numpy().astype(np.float64) + self.center

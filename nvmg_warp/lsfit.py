"""Least-squares placement of the surface vertices against the input, both ways (issue 13).

With every surface vertex on the input surface the fit is still off by the triangles' chords: a curved
input bulges between vertices one cell apart (a sagitta of ``h^2 / 8R``, with the median of the corpus
a few hundredths of a cell), and that is most of the Chamfer distance left on the median mesh.  The
piecewise-linear surface that is nearest the input in the mean has its vertices off the input, on the
convex side of it (the chords then cut the input instead of lying inside it).  :func:`ls_targets` finds
those positions: it minimises

    sum_j w_j (n_j . (y(p_j) - p_j))^2  +  sum_k w_k (m_k . (q_k - c(q_k)))^2  +  mu sum_i |d_i|^2

over the displacements ``d`` of the surface vertices, where ``p_j`` are area-uniform samples of the input
(normals ``n_j``) and ``y(p_j)`` their closest points on the output (moving with the vertices of its
triangle, barycentric weights fixed), ``q_k`` samples of the output triangles at fixed barycentric
positions and ``c(q_k)`` their closest input points (input normal ``m_k``): the two directions of the
Chamfer distance, point-to-plane, each direction's weights summing to one.  A sample further than
``trust`` cells from the other surface, or whose triangles face away from each other, is left out
(a missing part is not pulled on).  A few Gauss-Newton rounds re-project the samples.  numpy + Warp
(kernels of the normal-equation products for conjugate gradients, ``kernels.lsq``) + a Warp BVH query for
the faces of the closest points (no scipy).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._warp import init_warp
from .features import ReleasableRows

# no adjoint code: nothing here is differentiated by Warp (as every module under kernels/); less to compile
wp.set_module_options({"enable_backward": False})


@wp.kernel
def _closest_face_kernel(mesh: wp.uint64, q: wp.array(dtype=wp.vec3), max_dist: float,
                         face: wp.array(dtype=wp.int32), bary: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    r = wp.mesh_query_point_no_sign(mesh, q[i], max_dist)
    if r.result:
        face[i] = r.face
        bary[i] = wp.vec3(r.u, r.v, 1.0 - r.u - r.v)
    else:
        face[i] = -1
        bary[i] = wp.vec3(0.0, 0.0, 0.0)


class _FaceQuery:
    """A Warp BVH of one triangle mesh for :func:`closest_faces` (built once, queried many times)."""

    def __init__(self, points: np.ndarray, faces: np.ndarray, device="cpu"):
        init_warp()
        p = np.asarray(points, dtype=np.float64)
        self.center = 0.5 * (p.min(axis=0) + p.max(axis=0))
        self.device = wp.get_device(device)
        self._p = wp.array((p - self.center).astype(np.float32), dtype=wp.vec3, device=self.device)
        self._i = wp.array(np.asarray(faces, dtype=np.int32).ravel(), dtype=wp.int32, device=self.device)
        self.mesh = wp.Mesh(points=self._p, indices=self._i)

    def __call__(self, queries: np.ndarray, max_dist: float = 1e30) -> tuple[np.ndarray, np.ndarray]:
        dev = self.device
        q = wp.array((np.asarray(queries, dtype=np.float64) - self.center).astype(np.float32), dtype=wp.vec3,
                     device=dev)
        n = len(queries)
        face = wp.zeros(n, dtype=wp.int32, device=dev)
        bary = wp.zeros(n, dtype=wp.vec3, device=dev)
        wp.launch(_closest_face_kernel, dim=n, inputs=[self.mesh.id, q, float(max_dist)], outputs=[face, bary],
                  device=dev)
        return face.numpy().astype(np.int64), bary.numpy().astype(np.float64)


def closest_faces(points: np.ndarray, faces: np.ndarray, queries: np.ndarray, *, device="cpu",
                  max_dist: float = 1e30) -> tuple[np.ndarray, np.ndarray]:
    """Face and barycentric weights of the closest point of each query on ``(points, faces)``.

    Returns ``(face (n,) int64, -1 where none within max_dist; bary (n, 3) float64)`` with the closest
    point ``sum_k bary[:, k] points[faces[face, k]]``.
    """
    return _FaceQuery(points, faces, device)(queries, max_dist)


def _face_normals(p: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


#: fixed barycentric positions of the output samples of a triangle (its centre, and towards each corner
#: and each edge): the out -> in direction of the Chamfer over the whole triangle
_OUT_BARY = np.array([[1 / 3, 1 / 3, 1 / 3],
                      [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3],
                      [1 / 6, 5 / 12, 5 / 12], [5 / 12, 1 / 6, 5 / 12], [5 / 12, 5 / 12, 1 / 6]])


class LSFit:
    """Least-squares targets of the surface vertices (see the module docstring).

    Args:
        vertices: Input surface vertices [m], (n, 3).
        faces: Input triangles, (m, 3) (oriented consistently here for the normals).
        cell_size: Template cell size [m].
        samples_per_vertex: Input samples per output surface vertex.
        trust: Samples further than this many cells from the other surface are left out.
        mu: Tikhonov weight of the displacements, relative to a vertex's share of the data weight.
        max_move: Cap of a vertex's displacement per call [cells].
        iterations: Gauss-Newton iterations per solve (re-projecting the samples).
        balance: Weight of the input -> output direction (the output -> input one has ``1 - balance``).
        device: Warp device of the BVH queries.
        seed: Seed of the input sample.
        facing: A sample pairs with a triangle only if their normals' cosine is above this.
        out_samples: Output samples per triangle: 7 (centre, towards each corner and each edge), 4 (centre
            and towards the corners) or 1 (centre).
    """

    def __init__(self, vertices, faces, *, cell_size: float, samples_per_vertex: int = 12, trust: float = 0.5,
                 mu: float = 0.05, max_move: float = 0.25, iterations: int = 2, balance: float = 0.5, device="cpu",
                 seed: int = 5, facing: float = 0.3, out_samples: int = 7):
        from .surface import orient_consistently
        from .targets import weld

        self.cell = float(cell_size)
        v, f = weld(vertices, faces)
        self.vertices, self.faces = v, orient_consistently(v, f)
        self.normals = _face_normals(self.vertices, self.faces)
        self.samples_per_vertex = int(samples_per_vertex)
        self.trust, self.mu, self.max_move = float(trust), float(mu), float(max_move)
        self.iterations, self.balance, self.facing = int(iterations), float(balance), float(facing)
        self.device, self.seed = device, int(seed)
        self._samples = None
        self._input_bvh = None
        if out_samples not in (1, 4, 7):
            raise ValueError(f"LSFit: out_samples must be 1, 4 or 7, got {out_samples}")
        self.out_bary = _OUT_BARY[:out_samples]

    def _input_samples(self, n: int):
        from .quality import sample_surface

        if self._samples is None or len(self._samples[0]) != n:
            pts, fi = sample_surface(self.vertices, self.faces, n, seed=self.seed, return_faces=True)
            self._samples = (pts, self.normals[fi])
        return self._samples

    def solve(self, x: np.ndarray, faces_rows: np.ndarray, *, movable: np.ndarray | None = None) -> np.ndarray:
        """Least-squares positions of the output surface vertices ``x`` (S, 3) with triangles ``faces_rows``.

        ``movable`` (S,) bool: only these vertices move (others keep ``x``).  Returns (S, 3) float64.
        """
        x = np.asarray(x, dtype=np.float64).copy()
        fr = np.asarray(faces_rows, dtype=np.int64)
        S = len(x)
        if S == 0 or len(fr) == 0:
            return x
        n_in = int(min(max(self.samples_per_vertex * S, 2000), 400_000))
        ps, ns = self._input_samples(n_in)
        x0 = x.copy()
        R = self.trust * self.cell
        cap = self.max_move * self.cell
        mov = np.ones(S, dtype=bool) if movable is None else np.asarray(movable, dtype=bool)
        for _ in range(max(self.iterations, 1)):
            fn = _face_normals(x, fr)
            rows = []  # (vertex rows (k, 3), barycentric weights (k, 3), plane normals (k, 3), residuals, weights)
            # input -> output: each input sample's closest output point moves with its triangle
            face, bary = closest_faces(x, fr, ps, device=self.device, max_dist=R)
            ok = face >= 0
            if ok.any():
                fo = face[ok]
                y = np.einsum("nk,nkj->nj", bary[ok], x[fr[fo]])
                r = np.einsum("ij,ij->i", ns[ok], y - ps[ok])
                good = np.einsum("ij,ij->i", fn[fo], ns[ok]) > self.facing
                w = np.full(good.sum(), self.balance / max(len(ps), 1))
                rows.append((fr[fo][good], bary[ok][good], ns[ok][good], r[good], w))
            # output -> input: fixed barycentric samples of each output triangle to their closest input points
            nb = len(self.out_bary)
            q = np.einsum("bk,fkj->fbj", self.out_bary, x[fr]).reshape(-1, 3)
            fq = np.repeat(np.arange(len(fr)), nb)
            bq = np.tile(self.out_bary, (len(fr), 1))
            area = 0.5 * np.linalg.norm(np.cross(x[fr[:, 1]] - x[fr[:, 0]], x[fr[:, 2]] - x[fr[:, 0]]), axis=1)
            if self._input_bvh is None:
                self._input_bvh = _FaceQuery(self.vertices, self.faces, self.device)
            face_i, bary_i = self._input_bvh(q, R)
            ok = face_i >= 0
            if ok.any():
                fi = face_i[ok]
                c = np.einsum("nk,nkj->nj", bary_i[ok], self.vertices[self.faces[fi]])
                m = self.normals[fi]
                r = np.einsum("ij,ij->i", m, q[ok] - c)
                good = np.einsum("ij,ij->i", fn[fq[ok]], m) > self.facing
                wa = area[fq[ok]][good] / nb
                w = (1.0 - self.balance) * wa / max(area.sum(), 1e-300)
                rows.append((fr[fq[ok]][good], bq[ok][good], m[good], r[good], w))
            if not rows:
                break
            V, B, Nn, r0, W = (np.concatenate(c) for c in zip(*rows))  # r0: the residuals at d = 0
            K = len(V)
            # residual k = r0_k + sum_a B_ka n_k . d_{V_ka}: a sparse row over 9 unknowns
            cols = (3 * V[:, :, None] + np.arange(3)[None, None, :]).reshape(K, 9)
            sw = np.sqrt(W)
            vals = (B[:, :, None] * Nn[:, None, :]).reshape(K, 9) * sw[:, None]
            # Tikhonov weight: mu x a vertex's share of the data weight (at least the mean share)
            share = np.bincount(V.ravel(), np.repeat(W, 3) * B.ravel(), minlength=S)
            reg = self.mu * np.maximum(share, share[share > 0].mean() if (share > 0).any() else 1.0)
            reg = np.repeat(np.where(mov, reg, 1e6 * reg.max()), 3)
            # normal equations (J^T J + reg) d = -J^T r - reg (x - x0), matrix-free (drift is penalised
            # against the original positions, not the last iteration's)
            d = _solve_normal(vals, cols, r0 * sw, reg, -reg * (x - x0).ravel(), 3 * S)
            d = d.reshape(S, 3)
            d[~mov] = 0.0
            x = x + d
            tot = x - x0
            ln = np.linalg.norm(tot, axis=1)
            x = x0 + tot * np.minimum(1.0, cap / np.maximum(ln, 1e-300))[:, None]
        return x


def _solve_normal(vals: np.ndarray, cols: np.ndarray, r: np.ndarray, reg: np.ndarray, extra: np.ndarray, n: int, *,
                  rtol: float = 1e-5, maxiter: int = 150) -> np.ndarray:
    """``d`` of ``(J^T J + diag(reg)) d = -J^T r + extra`` by Jacobi-preconditioned conjugate gradients from 0.

    ``J`` (K, n) has nine entries a row, ``vals`` (K, 9) at columns ``cols`` (K, 9); the products are Warp
    kernels (``kernels.lsq``, float64, CPU).  The iteration is ``scipy.sparse.linalg.cg``'s (stop when the
    residual norm is below ``rtol`` x the right-hand side's, at most ``maxiter`` steps).
    """
    from ._warp import init_warp
    from .kernels.lsq import launch_normal_matvec, launch_transpose_matvec

    init_warp()
    dev = "cpu"
    wv = wp.array(np.ascontiguousarray(vals, dtype=np.float64), dtype=wp.float64, device=dev)
    wc = wp.array(np.ascontiguousarray(cols, dtype=np.int32), dtype=wp.int32, device=dev)
    out = wp.zeros(n, dtype=wp.float64, device=dev)
    launch_transpose_matvec(wv, wc, wp.array(np.ascontiguousarray(r, dtype=np.float64), dtype=wp.float64,
                                             device=dev), out)
    b = -out.numpy() + extra
    diag = np.bincount(cols.ravel(), (vals * vals).ravel(), minlength=n) + reg
    minv = 1.0 / diag
    u = wp.zeros(n, dtype=wp.float64, device=dev)
    u_np = u.numpy()  # a view of the kernel's input on the CPU

    def matvec(v):
        u_np[:] = v
        launch_normal_matvec(wv, wc, u, out)
        return out.numpy() + reg * v

    x = np.zeros(n)
    atol = rtol * float(np.linalg.norm(b))
    if atol == 0.0:
        return x
    rres = b.copy()
    rho_prev = p = None
    for it in range(maxiter):
        if np.linalg.norm(rres) < atol:
            break
        z = minv * rres
        rho = float(np.dot(rres, z))
        if it > 0:
            p *= rho / rho_prev
            p += z
        else:
            p = z.copy()
        q = matvec(p)
        alpha = rho / float(np.dot(p, q))
        x += alpha * p
        rres -= alpha * q
        rho_prev = rho
    return x


def surface_rows(template) -> np.ndarray:
    """``template.surface_faces`` in rows of ``template.surface_vertices``, (F, 3) int64."""
    sv = np.asarray(template.surface_vertices, dtype=np.int64)
    row = np.full(len(template.mesh.points), -1, dtype=np.int64)
    row[sv] = np.arange(len(sv))
    return row[np.asarray(template.surface_faces, dtype=np.int64)]


class LSTargets(ReleasableRows):
    """:class:`LSFit` as a ``closest_point`` callable of ``nvmg_warp.optim.deform`` (host path).

    Each call solves the least-squares places of the surface vertices at the given positions (the
    tangentially relaxed ones when ``deform`` relaxes), re-solving only when they moved by more than
    ``refresh`` cells (mean) since the last solve.  Rows released after a fold (:meth:`release`) take
    the plain closest point.  Call :meth:`bind` with the template first.

    Args:
        vertices, faces: The input surface.
        cell_size: Template cell size [m].
        closest: A ``SurfaceClosestPoint`` of the input (the released rows' targets).
        refresh: See above [cells].
        **ls_args: :class:`LSFit` arguments (``iterations`` defaults to 1 here).
    """

    def __init__(self, vertices, faces, *, cell_size: float, closest, device="cpu", refresh: float = 0.05,
                 **ls_args):
        ls_args.setdefault("iterations", 1)
        self.fit = LSFit(vertices, faces, cell_size=cell_size, device=device, **ls_args)
        self.closest = closest
        self.cell = float(cell_size)
        self.refresh = float(refresh)
        self.surface_faces = None
        self.rows = None
        self.plain = None
        self.relaxation_weights = None
        self._last = None
        self.solves = 0

    def bind(self, template) -> LSTargets:
        """Take ``template``'s surface triangles (in surface-vertex rows)."""
        self.surface_faces = surface_rows(template)
        self.rows = len(template.surface_vertices)
        return self

    def __call__(self, points) -> np.ndarray:
        """Targets of the surface vertices at ``points`` (S, 3) [m] -> (S, 3) float64."""
        x = np.asarray(points, dtype=np.float64)
        if self.surface_faces is None or len(x) != self.rows:
            return self.closest(x)
        if self._last is not None and np.linalg.norm(x - self._last[0], axis=1).mean() <= self.refresh * self.cell:
            return self._last[1].copy()
        out = self.fit.solve(x, self.surface_faces)
        if self.plain is not None and self.plain.any():
            out[self.plain] = self.closest(x[self.plain])
        self._last = (x.copy(), out)
        self.solves += 1
        return out.copy()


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
(a missing part is not pulled on).  A few Gauss-Newton rounds re-project the samples.  numpy + scipy
(sparse conjugate gradients) + a Warp BVH query for the faces of the closest points.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._warp import init_warp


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


def closest_faces(points: np.ndarray, faces: np.ndarray, queries: np.ndarray, *, device="cpu",
                  max_dist: float = 1e30) -> tuple[np.ndarray, np.ndarray]:
    """Face and barycentric weights of the closest point of each query on ``(points, faces)``.

    Returns ``(face (n,) int64, -1 where none within max_dist; bary (n, 3) float64)`` with the closest
    point ``sum_k bary[:, k] points[faces[face, k]]``.
    """
    init_warp()
    p = np.asarray(points, dtype=np.float64)
    c = 0.5 * (p.min(axis=0) + p.max(axis=0))
    dev = wp.get_device(device)
    wpp = wp.array((p - c).astype(np.float32), dtype=wp.vec3, device=dev)
    idx = wp.array(np.asarray(faces, dtype=np.int32).ravel(), dtype=wp.int32, device=dev)
    mesh = wp.Mesh(points=wpp, indices=idx)
    q = wp.array((np.asarray(queries, dtype=np.float64) - c).astype(np.float32), dtype=wp.vec3, device=dev)
    n = len(queries)
    face = wp.zeros(n, dtype=wp.int32, device=dev)
    bary = wp.zeros(n, dtype=wp.vec3, device=dev)
    wp.launch(_closest_face_kernel, dim=n, inputs=[mesh.id, q, float(max_dist)], outputs=[face, bary], device=dev)
    return face.numpy().astype(np.int64), bary.numpy().astype(np.float64)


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
        rounds: Gauss-Newton rounds (re-projecting the samples).
        balance: Weight of the input -> output direction (the output -> input one has ``1 - balance``).
        device: Warp device of the BVH queries.
        seed: Seed of the input sample.
    """

    def __init__(self, vertices, faces, *, cell_size: float, samples_per_vertex: int = 12, trust: float = 0.5,
                 mu: float = 0.05, max_move: float = 0.25, rounds: int = 2, balance: float = 0.5, device="cpu",
                 seed: int = 5, facing: float = 0.3):
        from .surface import orient_consistently
        from .targets import weld

        self.cell = float(cell_size)
        v, f = weld(vertices, faces)
        self.vertices, self.faces = v, orient_consistently(v, f)
        self.normals = _face_normals(self.vertices, self.faces)
        self.samples_per_vertex = int(samples_per_vertex)
        self.trust, self.mu, self.max_move = float(trust), float(mu), float(max_move)
        self.rounds, self.balance, self.facing = int(rounds), float(balance), float(facing)
        self.device, self.seed = device, int(seed)
        self._samples = None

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
        import scipy.sparse as sp
        from scipy.sparse.linalg import cg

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
        for _ in range(max(self.rounds, 1)):
            fn = _face_normals(x, fr)
            rows_v, rows_w, rows_n, rows_r, rows_s = [], [], [], [], []
            # input -> output: each input sample's closest output point moves with its triangle
            face, bary = closest_faces(x, fr, ps, device=self.device, max_dist=R)
            ok = face >= 0
            if ok.any():
                fo = face[ok]
                y = np.einsum("nk,nkj->nj", bary[ok], x[fr[fo]])
                r = np.einsum("ij,ij->i", ns[ok], y - ps[ok])
                good = np.einsum("ij,ij->i", fn[fo], ns[ok]) > self.facing
                w = np.full(good.sum(), self.balance / max(len(ps), 1))
                rows_v.append(fr[fo][good]); rows_w.append(bary[ok][good]); rows_n.append(ns[ok][good])
                rows_r.append(r[good]); rows_s.append(w)
            # output -> input: fixed barycentric samples of each output triangle to their closest input points
            nb = len(_OUT_BARY)
            q = np.einsum("bk,fkj->fbj", _OUT_BARY, x[fr]).reshape(-1, 3)
            fq = np.repeat(np.arange(len(fr)), nb)
            bq = np.tile(_OUT_BARY, (len(fr), 1))
            area = 0.5 * np.linalg.norm(np.cross(x[fr[:, 1]] - x[fr[:, 0]], x[fr[:, 2]] - x[fr[:, 0]]), axis=1)
            face_i, bary_i = closest_faces(self.vertices, self.faces, q, device=self.device, max_dist=R)
            ok = face_i >= 0
            if ok.any():
                fi = face_i[ok]
                c = np.einsum("nk,nkj->nj", bary_i[ok], self.vertices[self.faces[fi]])
                m = self.normals[fi]
                r = np.einsum("ij,ij->i", m, q[ok] - c)
                good = np.einsum("ij,ij->i", fn[fq[ok]], m) > self.facing
                wa = area[fq[ok]][good] / nb
                w = (1.0 - self.balance) * wa / max(area.sum(), 1e-300)
                rows_v.append(fr[fq[ok]][good]); rows_w.append(bq[ok][good]); rows_n.append(m[good])
                rows_r.append(r[good]); rows_s.append(w)
            if not rows_v:
                break
            V = np.concatenate(rows_v)            # (K, 3) vertex rows
            B = np.concatenate(rows_w)            # (K, 3) barycentric weights
            Nn = np.concatenate(rows_n)           # (K, 3) plane normals
            r0 = np.concatenate(rows_r)           # (K,) residuals at d = 0
            W = np.concatenate(rows_s)            # (K,) weights
            K = len(V)
            # residual k = r0_k + sum_a B_ka n_k . d_{V_ka}: a sparse row over 9 unknowns
            cols = (3 * V[:, :, None] + np.arange(3)[None, None, :]).reshape(K, 9)
            vals = (B[:, :, None] * Nn[:, None, :]).reshape(K, 9)
            sw = np.sqrt(W)
            J = sp.csr_matrix(((vals * sw[:, None]).ravel(), (np.repeat(np.arange(K), 9), cols.ravel())),
                              shape=(K, 3 * S))
            # Tikhonov weight: mu x a vertex's mean share of the data weight (scale-free), total
            share = np.bincount(V.ravel(), np.repeat(W, 3) * B.ravel(), minlength=S)
            reg = self.mu * np.maximum(share, share[share > 0].mean() if (share > 0).any() else 1.0)
            reg = np.where(mov, reg, 1e6 * reg.max())
            A = (J.T @ J + sp.diags(np.repeat(reg, 3))).tocsr()
            rhs = -(J.T @ (r0 * sw))
            # drift toward x0 is penalised against the original positions, not the last round's
            rhs -= np.repeat(reg, 3) * (x - x0).ravel()
            dinv = 1.0 / A.diagonal()
            d, _ = cg(A, rhs, rtol=1e-6, maxiter=200, M=sp.diags(dinv))
            d = d.reshape(S, 3)
            d[~mov] = 0.0
            x = x + d
            tot = x - x0
            ln = np.linalg.norm(tot, axis=1)
            x = x0 + tot * np.minimum(1.0, cap / np.maximum(ln, 1e-300))[:, None]
        return x


def surface_rows(template) -> np.ndarray:
    """``template.surface_faces`` in rows of ``template.surface_vertices``, (F, 3) int64."""
    sv = np.asarray(template.surface_vertices, dtype=np.int64)
    row = np.full(len(template.mesh.points), -1, dtype=np.int64)
    row[sv] = np.arange(len(sv))
    return row[np.asarray(template.surface_faces, dtype=np.int64)]

"""Smoothness terms (paper Sec. 3.3 ``R_smooth`` and appendix A): edge length, graph Laplacian, normal consistency.

* edge: ``E_e = w ||v_i - v_j||^2`` per unique edge ``(i, j)``; one thread per edge.
* Laplacian: ``E_r = w ||delta_r - v_r||^2`` per row ``r`` with ``delta_r`` the mean of the row's
  neighbours (CSR ``offsets``/``neighbors``); the volume Laplacian (alpha) uses every vertex as a row
  with its volume-edge neighbours, the surface Laplacian (beta) uses the surface vertices with their
  surface-edge neighbours.  One thread per row.
* normal consistency: ``E_p = w (1 - cos(n_0, n_1))`` per pair of surface triangles sharing an edge;
  one thread per pair.  The normals are normalised with ``|m| >= 1e-30`` as a guard (a face of a
  positive tet never has zero area).

All gradients are hand-written and scattered with ``wp.atomic_add`` into a (vertex_count,) vec3 array.
"""

from __future__ import annotations

import warp as wp

from ._tet import triangle_normal_raw

wp.set_module_options({"enable_backward": False})


@wp.kernel
def eval_edge_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    edges: wp.array2d[wp.int32],
    weight: float,
    compute_grad: int,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Per-edge energy ``weight * ||v_i - v_j||^2``; its gradient is added when ``compute_grad != 0``."""
    e = wp.tid()
    i = edges[e, 0]
    j = edges[e, 1]
    r = points[i] - points[j]
    energy_out[e] = weight * wp.dot(r, r)
    if compute_grad != 0:
        g = (2.0 * weight) * r
        wp.atomic_add(grad_out, i, g)
        wp.atomic_sub(grad_out, j, g)


@wp.kernel
def eval_laplacian_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    row_vertex: wp.array[wp.int32],
    offsets: wp.array[wp.int32],
    neighbors: wp.array[wp.int32],
    weight: float,
    compute_grad: int,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Per-row energy ``weight * ||mean(v_neighbors) - v_row||^2`` (0 for a row without neighbours)."""
    r = wp.tid()
    i = row_vertex[r]
    start = offsets[r]
    end = offsets[r + 1]
    if end <= start:
        energy_out[r] = 0.0
        return
    inv_n = 1.0 / float(end - start)
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(start, end):
        acc += points[neighbors[k]]
    res = acc * inv_n - points[i]
    energy_out[r] = weight * wp.dot(res, res)
    if compute_grad != 0:
        g = (2.0 * weight) * res
        wp.atomic_sub(grad_out, i, g)
        gn = g * inv_n
        for k in range(start, end):
            wp.atomic_add(grad_out, neighbors[k], gn)


@wp.kernel
def eval_laplacian_edge_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    offsets: wp.array[wp.int32],
    neighbors: wp.array[wp.int32],
    weight_laplacian: float,
    weight_edge: float,
    first_row: int,
    # outputs:
    laplacian_energy_out: wp.array[float],
    edge_energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Volume Laplacian and edge term in one pass over the symmetric vertex CSR (row ``r`` = vertex ``r``).

    Thread ``i`` handles row ``first_row + i`` (a launch may cover a block of rows: two CPU threads
    each take one block, into separate gradient buffers).

    Each undirected edge appears in both of its rows, so row ``r`` carries half of its edges' energy,
    ``weight_edge / 2 * sum_j ||v_r - v_j||^2``, and the whole edge gradient of ``v_r``,
    ``2 weight_edge sum_j (v_r - v_j)`` (no scatter).  The Laplacian part is
    :func:`eval_laplacian_energy_grad`'s.
    """
    r = wp.tid() + first_row
    start = offsets[r]
    end = offsets[r + 1]
    if end <= start:
        laplacian_energy_out[r] = 0.0
        edge_energy_out[r] = 0.0
        return
    n = float(end - start)
    inv_n = 1.0 / n
    xr = points[r]
    acc = wp.vec3(0.0, 0.0, 0.0)
    sq = float(0.0)
    for k in range(start, end):
        d = points[neighbors[k]] - xr
        acc += d
        sq += wp.dot(d, d)
    res = acc * inv_n  # = mean(v_nbrs) - v_r
    laplacian_energy_out[r] = weight_laplacian * wp.dot(res, res)
    edge_energy_out[r] = 0.5 * weight_edge * sq
    g = (2.0 * weight_laplacian) * res
    wp.atomic_add(grad_out, r, -g - (2.0 * weight_edge) * acc)
    gn = g * inv_n
    for k in range(start, end):
        wp.atomic_add(grad_out, neighbors[k], gn)


@wp.kernel
def eval_normal_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    faces: wp.array2d[wp.int32],
    face_pairs: wp.array2d[wp.int32],
    weight: float,
    compute_grad: int,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Per adjacent-face pair energy ``weight * (1 - n_0 . n_1)`` with unit normals ``n``."""
    p = wp.tid()
    f0 = face_pairs[p, 0]
    f1 = face_pairs[p, 1]
    a0 = faces[f0, 0]
    b0 = faces[f0, 1]
    c0 = faces[f0, 2]
    a1 = faces[f1, 0]
    b1 = faces[f1, 1]
    c1 = faces[f1, 2]
    pa0 = points[a0]
    pb0 = points[b0]
    pc0 = points[c0]
    pa1 = points[a1]
    pb1 = points[b1]
    pc1 = points[c1]
    m0 = triangle_normal_raw(pa0, pb0, pc0)
    m1 = triangle_normal_raw(pa1, pb1, pc1)
    l0 = wp.max(wp.length(m0), 1.0e-30)
    l1 = wp.max(wp.length(m1), 1.0e-30)
    n0 = m0 / l0
    n1 = m1 / l1
    cs = wp.dot(n0, n1)
    energy_out[p] = weight * (1.0 - cs)
    if compute_grad != 0:
        # dE/dm0 = -w (n1 - cs n0) / |m0|, and symmetrically for m1
        g0 = (-weight / l0) * (n1 - cs * n0)
        g1 = (-weight / l1) * (n0 - cs * n1)
        # m = (b - a) x (c - a): dE/db = (c - a) x g, dE/dc = g x (b - a), dE/da = -(dE/db + dE/dc)
        gb0 = wp.cross(pc0 - pa0, g0)
        gc0 = wp.cross(g0, pb0 - pa0)
        gb1 = wp.cross(pc1 - pa1, g1)
        gc1 = wp.cross(g1, pb1 - pa1)
        wp.atomic_sub(grad_out, a0, gb0 + gc0)
        wp.atomic_add(grad_out, b0, gb0)
        wp.atomic_add(grad_out, c0, gc0)
        wp.atomic_sub(grad_out, a1, gb1 + gc1)
        wp.atomic_add(grad_out, b1, gb1)
        wp.atomic_add(grad_out, c1, gc1)


def launch_edge_energy_grad(points: wp.array, edges: wp.array, weight: float, energy_out: wp.array,
                            grad_out: wp.array | None = None, *, device=None) -> None:
    """Launch :func:`eval_edge_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        edges: Unique edges, shape (edge_count, 2), wp.int32.
        weight: Multiplier (lambda_a).
        energy_out: Per-edge energy, shape (edge_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3, accumulated; ``None`` skips it.
        device: Warp device; defaults to ``points.device``.
    """
    g = grad_out if grad_out is not None else points
    wp.launch(eval_edge_energy_grad, dim=edges.shape[0],
              inputs=[points, edges, float(weight), int(grad_out is not None)],
              outputs=[energy_out, g], device=device or points.device)


def launch_laplacian_energy_grad(points: wp.array, row_vertex: wp.array, offsets: wp.array, neighbors: wp.array,
                                 weight: float, energy_out: wp.array, grad_out: wp.array | None = None, *,
                                 device=None) -> None:
    """Launch :func:`eval_laplacian_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        row_vertex: Vertex of each row, shape (row_count,), wp.int32.
        offsets: CSR offsets into ``neighbors``, shape (row_count + 1,), wp.int32.
        neighbors: Neighbour vertex ids, shape (nnz,), wp.int32.
        weight: Multiplier (lambda_b * alpha or lambda_b * beta).
        energy_out: Per-row energy, shape (row_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3, accumulated; ``None`` skips it.
        device: Warp device; defaults to ``points.device``.
    """
    g = grad_out if grad_out is not None else points
    wp.launch(eval_laplacian_energy_grad, dim=row_vertex.shape[0],
              inputs=[points, row_vertex, offsets, neighbors, float(weight), int(grad_out is not None)],
              outputs=[energy_out, g], device=device or points.device)


def launch_laplacian_edge_energy_grad(points: wp.array, offsets: wp.array, neighbors: wp.array,
                                      weight_laplacian: float, weight_edge: float, laplacian_energy_out: wp.array,
                                      edge_energy_out: wp.array, grad_out: wp.array, *,
                                      rows: tuple[int, int] | None = None, device=None) -> None:
    """Launch :func:`eval_laplacian_edge_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        offsets: CSR offsets of every vertex's volume-edge neighbours, shape (vertex_count + 1,), wp.int32.
        neighbors: Neighbour vertex ids, shape (2 edge_count,), wp.int32 (each edge in both rows).
        weight_laplacian: Multiplier of the Laplacian (lambda_b * alpha).
        weight_edge: Multiplier of the edge term (lambda_a).
        laplacian_energy_out: Per-vertex Laplacian energy, shape (vertex_count,), float32 (overwritten).
        edge_energy_out: Per-vertex half edge energy, shape (vertex_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3 (accumulated).
        rows: Only rows ``lo .. hi - 1`` (``(lo, hi)``); ``None``: all.
        device: Warp device; defaults to ``points.device``.
    """
    lo, hi = rows if rows is not None else (0, offsets.shape[0] - 1)
    if hi <= lo:
        return
    wp.launch(eval_laplacian_edge_energy_grad, dim=hi - lo,
              inputs=[points, offsets, neighbors, float(weight_laplacian), float(weight_edge), int(lo)],
              outputs=[laplacian_energy_out, edge_energy_out, grad_out], device=device or points.device)


def launch_normal_energy_grad(points: wp.array, faces: wp.array, face_pairs: wp.array, weight: float,
                              energy_out: wp.array, grad_out: wp.array | None = None, *, device=None) -> None:
    """Launch :func:`eval_normal_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        faces: Surface triangles, shape (face_count, 3), wp.int32, outward.
        face_pairs: Faces sharing an edge, shape (pair_count, 2), wp.int32 (indices into ``faces``).
        weight: Multiplier (lambda_c).
        energy_out: Per-pair energy, shape (pair_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3, accumulated; ``None`` skips it.
        device: Warp device; defaults to ``points.device``.
    """
    g = grad_out if grad_out is not None else points
    wp.launch(eval_normal_energy_grad, dim=face_pairs.shape[0],
              inputs=[points, faces, face_pairs, float(weight), int(grad_out is not None)],
              outputs=[energy_out, g], device=device or points.device)

"""Robust projection data term (paper eq. ``L~_proj``).

Per surface vertex ``s``: ``r_s = v_s - h_s + k n_s`` with ``h_s`` the target (closest) point and
``n_s ~ N(0, I)``, both held fixed during one step; ``E_s = w (sqrt(||r_s||^2 + eps^2) - eps)``.  The
smoothed norm makes the gradient ``w r_s / sqrt(||r_s||^2 + eps^2)`` defined at ``r_s = 0``; for
``||r|| >> eps`` it is the paper's ``||r||`` (minus a constant ``eps``, so ``E = 0`` at ``r = 0``).
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def projection_element(
    s: int,
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    targets: wp.array[wp.vec3],
    noise: wp.array[wp.vec3],
    noise_scale: float,
    eps: float,
    weight: float,
    compute_grad: int,
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Surface vertex ``s`` of :func:`eval_projection_energy_grad` (shared with the scheduled kernel)."""
    i = surface_vertices[s]
    r = points[i] - targets[s] + noise_scale * noise[s]
    q = wp.sqrt(wp.dot(r, r) + eps * eps)
    energy_out[s] = weight * (q - eps)
    if compute_grad != 0:
        wp.atomic_add(grad_out, i, (weight / q) * r)


@wp.kernel
def eval_projection_energy_grad(
    # inputs:
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    targets: wp.array[wp.vec3],
    noise: wp.array[wp.vec3],
    noise_scale: float,
    eps: float,
    weight: float,
    compute_grad: int,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """Per surface vertex energy ``weight * (sqrt(||v - h + k n||^2 + eps^2) - eps)``."""
    projection_element(wp.tid(), points, surface_vertices, targets, noise, noise_scale, eps, weight, compute_grad,
                       energy_out, grad_out)


@wp.kernel
def eval_projection_energy_grad_sched(
    # inputs:
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    targets: wp.array[wp.vec3],
    noise: wp.array[wp.vec3],
    schedule: wp.array2d[float],
    step: wp.array[wp.int32],
    weight_column: int,
    noise_column: int,
    eps: float,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """:func:`eval_projection_energy_grad` (gradient on) with weight and noise scale read from ``schedule[step[0]]``."""
    c = step[0]
    projection_element(wp.tid(), points, surface_vertices, targets, noise, schedule[c, noise_column], eps,
                       schedule[c, weight_column], 1, energy_out, grad_out)


def launch_projection_energy_grad(points: wp.array, surface_vertices: wp.array, targets: wp.array,
                                  noise: wp.array, noise_scale: float, eps: float, weight: float,
                                  energy_out: wp.array, grad_out: wp.array | None = None, *,
                                  device=None) -> None:
    """Launch :func:`eval_projection_energy_grad`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        surface_vertices: Surface vertex ids, shape (surface_count,), wp.int32.
        targets: Target points ``h(v)``, shape (surface_count,), wp.vec3.
        noise: Standard normal samples, shape (surface_count,), wp.vec3.
        noise_scale: ``k`` (length units).
        eps: Smoothing length of the norm (length units), > 0.
        weight: Multiplier of the term.
        energy_out: Per surface vertex energy, shape (surface_count,), float32 (overwritten).
        grad_out: Vertex gradient, shape (vertex_count,), wp.vec3, accumulated; ``None`` skips it.
        device: Warp device; defaults to ``points.device``.
    """
    g = grad_out if grad_out is not None else points
    wp.launch(eval_projection_energy_grad, dim=surface_vertices.shape[0],
              inputs=[points, surface_vertices, targets, noise, float(noise_scale), float(eps), float(weight),
                      int(grad_out is not None)],
              outputs=[energy_out, g], device=device or points.device)


@wp.kernel
def eval_gaussian_noise(
    # inputs:
    seed: int,
    # outputs:
    noise_out: wp.array[wp.vec3],
):
    """Standard normal 3-vectors, one per element; stream ``seed``, element ``i`` at offset ``i``."""
    i = wp.tid()
    state = wp.rand_init(seed, i)
    noise_out[i] = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state))


@wp.kernel
def eval_gaussian_noise_sched(
    # inputs:
    seeds: wp.array[wp.int32],
    step: wp.array[wp.int32],
    # outputs:
    noise_out: wp.array[wp.vec3],
):
    """:func:`eval_gaussian_noise` of stream ``seeds[step[0]]`` (the seed read on the device)."""
    i = wp.tid()
    state = wp.rand_init(seeds[step[0]], i)
    noise_out[i] = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state))


def launch_gaussian_noise(seed: int, noise_out: wp.array, *, device=None) -> None:
    """Fill ``noise_out`` (shape (n,), wp.vec3) with N(0, I) samples on its device (no host round trip)."""
    wp.launch(eval_gaussian_noise, dim=noise_out.shape[0], inputs=[int(seed) & 0x7FFFFFFF], outputs=[noise_out],
              device=device or noise_out.device)


@wp.kernel
def eval_relaxed_queries(
    # inputs:
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    offsets: wp.array[wp.int32],
    neighbors: wp.array[wp.int32],
    relaxation: float,
    weights: wp.array[float],
    # outputs:
    queries_out: wp.array[wp.vec3],
):
    """Query point of surface vertex ``s``: ``v_s + relaxation w_s (mean of its surface neighbours - v_s)``.

    Its closest point on the target is the vertex's target under tangential relaxation: the normal part
    of the Laplacian step is removed by the projection, the tangential part evens out the vertices
    along the surface (the closest point of ``v_s`` itself only pulls along the normal).
    """
    s = wp.tid()
    x = points[surface_vertices[s]]
    start = offsets[s]
    end = offsets[s + 1]
    if end <= start:
        queries_out[s] = x
        return
    acc = wp.vec3(0.0, 0.0, 0.0)
    for k in range(start, end):
        acc += points[neighbors[k]]
    queries_out[s] = x + (relaxation * weights[s]) * (acc / float(end - start) - x)


def launch_relaxed_queries(points: wp.array, surface_vertices: wp.array, offsets: wp.array, neighbors: wp.array,
                           relaxation: float, weights: wp.array, queries_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_relaxed_queries`.

    Args:
        points: Vertex positions, shape (vertex_count,), wp.vec3.
        surface_vertices: Surface vertex ids, shape (S,), wp.int32.
        offsets: CSR offsets of the surface-graph neighbours of each surface vertex, shape (S + 1,), wp.int32.
        neighbors: Neighbour vertex ids, shape (nnz,), wp.int32.
        relaxation: Fraction of the way to the neighbours' mean, in [0, 1].
        weights: Per surface vertex factor of ``relaxation``, shape (S,), float32 (1: uniform).
        queries_out: Query points, shape (S,), wp.vec3 (overwritten).
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_relaxed_queries, dim=surface_vertices.shape[0],
              inputs=[points, surface_vertices, offsets, neighbors, float(relaxation), weights],
              outputs=[queries_out], device=device or points.device)

"""Kernels of the batched deformation: many templates concatenated into one disconnected problem.

Every per-tet and per-vertex kernel of the single-shape loop works on the disjoint union unchanged; what is
per shape is here: the step bound lowers one scalar *per shape* (``alpha[shape_of_tet[t]]``), the step moves
each vertex by its own shape's bound, each surface vertex queries its own shape's BVH (``wp.Mesh`` id, frame
and search margin per shape), and the projection noise of a surface vertex is drawn from its shape's stream at
its index within the shape, with its shape's noise scale.  Each shape therefore sees the same launches' worth
of arithmetic as when it is deformed alone.
"""

from __future__ import annotations

import warp as wp

from ._tet import cubic_lower_root, tet_det_cubic
from .projection import projection_element

wp.set_module_options({"enable_backward": False})


@wp.kernel
def eval_tet_step_bound_seg(
    # inputs:
    points: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    tets: wp.array2d[wp.int32],
    shape_of_tet: wp.array[wp.int32],
    keep_fraction: float,
    det_floor: float,
    alpha_max: float,
    # outputs:
    alpha_out: wp.array[float],
):
    """:func:`nvmg_warp.kernels.barrier.eval_tet_step_bound` into ``alpha_out[shape_of_tet[t]]`` (one bound a shape)."""
    t = wp.tid()
    c0, c1, c2, c3 = tet_det_cubic(points, direction, tets, t)
    b = shape_of_tet[t]
    if c0 <= 0.0:
        wp.atomic_min(alpha_out, b, 0.0)
        return
    target = wp.max(keep_fraction * c0, wp.min(det_floor, c0))
    s = cubic_lower_root(c0, c1, c2, c3, target, alpha_max)
    if s < alpha_max:
        wp.atomic_min(alpha_out, b, s)


def launch_tet_step_bound_seg(points: wp.array, direction: wp.array, tets: wp.array, shape_of_tet: wp.array,
                              keep_fraction: float, alpha_max: float, alpha_out: wp.array, *,
                              det_floor: float = 0.0, device=None) -> None:
    """Per-shape flip-free bounds into ``alpha_out`` ((shapes,) float32, filled with ``alpha_max`` first)."""
    alpha_out.fill_(float(alpha_max))
    wp.launch(eval_tet_step_bound_seg, dim=tets.shape[0],
              inputs=[points, direction, tets, shape_of_tet, float(keep_fraction), float(det_floor),
                      float(alpha_max)],
              outputs=[alpha_out], device=device or points.device)


@wp.kernel
def eval_axpy_seg(
    # inputs:
    x: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    alpha: wp.array[float],
    shape_of_vertex: wp.array[wp.int32],
    # outputs:
    y_out: wp.array[wp.vec3],
):
    """Write ``y = x + alpha[shape_of_vertex[i]] * direction`` (each shape its own step)."""
    i = wp.tid()
    y_out[i] = x[i] + alpha[shape_of_vertex[i]] * direction[i]


def launch_axpy_seg(x: wp.array, direction: wp.array, alpha: wp.array, shape_of_vertex: wp.array, y_out: wp.array,
                    *, device=None) -> None:
    """Launch :func:`eval_axpy_seg` (``x``, ``direction``, ``y_out``, ``shape_of_vertex`` all (vertex_count,))."""
    wp.launch(eval_axpy_seg, dim=x.shape[0], inputs=[x, direction, alpha, shape_of_vertex], outputs=[y_out],
              device=device or x.device)


@wp.kernel
def eval_gaussian_noise_seg(
    # inputs:
    seeds: wp.array2d[wp.int32],
    step: wp.array[wp.int32],
    shape_of_surface: wp.array[wp.int32],
    local_index: wp.array[wp.int32],
    # outputs:
    noise_out: wp.array[wp.vec3],
):
    """N(0, I) 3-vectors: row ``s`` from stream ``seeds[step[0], shape]`` at offset ``local_index[s]``.

    The same numbers as :func:`nvmg_warp.kernels.projection.eval_gaussian_noise` of that shape alone.
    """
    s = wp.tid()
    state = wp.rand_init(seeds[step[0], shape_of_surface[s]], local_index[s])
    noise_out[s] = wp.vec3(wp.randn(state), wp.randn(state), wp.randn(state))


@wp.kernel
def eval_projection_energy_grad_seg(
    # inputs:
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    targets: wp.array[wp.vec3],
    noise: wp.array[wp.vec3],
    schedule: wp.array2d[float],
    noise_scales: wp.array2d[float],
    shape_of_surface: wp.array[wp.int32],
    step: wp.array[wp.int32],
    weight_column: int,
    eps: float,
    # outputs:
    energy_out: wp.array[float],
    grad_out: wp.array[wp.vec3],
):
    """The data term with the weight from ``schedule[step[0]]`` and each shape's noise scale [cells]."""
    c = step[0]
    s = wp.tid()
    projection_element(s, points, surface_vertices, targets, noise, noise_scales[c, shape_of_surface[s]], eps,
                       schedule[c, weight_column], 1, energy_out, grad_out)


@wp.kernel
def eval_surface_targets_seg(
    # inputs:
    meshes: wp.array[wp.uint64],
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    shape_of_surface: wp.array[wp.int32],
    scales: wp.array[float],
    shifts: wp.array[wp.vec3],
    margins: wp.array[float],
    hinted: int,
    # outputs:
    targets_out: wp.array[wp.vec3],
):
    """:func:`nvmg_warp.kernels.closest.eval_surface_targets` with the mesh, frame and margin of each row's shape."""
    s = wp.tid()
    b = shape_of_surface[s]
    mesh = meshes[b]
    scale = scales[b]
    shift = shifts[b]
    q = scale * points[surface_vertices[s]] + shift
    max_dist = float(1.0e30)
    if hinted != 0:
        max_dist = wp.length(q - (scale * targets_out[s] + shift)) * 1.0001 + margins[b]
    res = wp.mesh_query_point_no_sign(mesh, q, max_dist)
    if not res.result:
        res = wp.mesh_query_point_no_sign(mesh, q, 1.0e30)
    if res.result:
        targets_out[s] = (wp.mesh_eval_position(mesh, res.face, res.u, res.v) - shift) / scale
    else:
        targets_out[s] = points[surface_vertices[s]]


def launch_surface_targets_seg(meshes: wp.array, points: wp.array, surface_vertices: wp.array,
                               shape_of_surface: wp.array, scales: wp.array, shifts: wp.array, margins: wp.array,
                               hinted: bool, targets_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_surface_targets_seg` (per-shape ``meshes`` uint64, ``scales``, ``shifts``, ``margins``)."""
    if surface_vertices.shape[0]:
        wp.launch(eval_surface_targets_seg, dim=surface_vertices.shape[0],
                  inputs=[meshes, points, surface_vertices, shape_of_surface, scales, shifts, margins,
                          int(bool(hinted))],
                  outputs=[targets_out], device=device or points.device)


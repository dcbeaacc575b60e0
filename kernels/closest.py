"""Closest-point queries on a triangle BVH (``wp.Mesh``): plain, warm-started, and the deformation's targets.

The queries are unsigned (``wp.mesh_query_point_no_sign``), so open, multi-part and self-intersecting
surfaces are fine.  Callers shift coordinates to the mesh's bounding-box centre (the *centred* frame)
before building the float32 BVH, so large offsets in the input frame do not cost precision.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def closest_or_query(mesh: wp.uint64, q: wp.vec3, res: wp.MeshQueryPoint):
    """The point a query result names, and 1; or the query point itself and 0 when nothing was found."""
    if res.result:
        return wp.mesh_eval_position(mesh, res.face, res.u, res.v), 1
    return q, 0


@wp.kernel
def eval_closest_point(
    # inputs:
    mesh: wp.uint64,
    queries: wp.array[wp.vec3],
    max_dist: float,
    # outputs:
    closest_out: wp.array[wp.vec3],
    found_out: wp.array[wp.int32],
):
    """Closest point on the mesh to every query (``found_out = 0`` beyond ``max_dist``)."""
    i = wp.tid()
    q = queries[i]
    res = wp.mesh_query_point_no_sign(mesh, q, max_dist)
    c, found = closest_or_query(mesh, q, res)
    closest_out[i] = c
    found_out[i] = found


@wp.kernel
def eval_closest_point_hinted(
    # inputs:
    mesh: wp.uint64,
    queries: wp.array[wp.vec3],
    hints: wp.array[wp.vec3],
    margin: float,
    # outputs:
    closest_out: wp.array[wp.vec3],
    found_out: wp.array[wp.int32],
):
    """Exact closest point, searched first within ``|q - hint| + margin`` (``hint`` any point on the mesh).

    The closest point is never farther than a point of the mesh, so the bounded query returns the same
    answer as an unbounded one while pruning most of the BVH; a miss (round-off) falls back to it.
    """
    i = wp.tid()
    q = queries[i]
    res = wp.mesh_query_point_no_sign(mesh, q, wp.length(q - hints[i]) * 1.0001 + margin)
    if not res.result:
        res = wp.mesh_query_point_no_sign(mesh, q, 1.0e30)
    c, found = closest_or_query(mesh, q, res)
    closest_out[i] = c
    found_out[i] = found


@wp.kernel
def eval_surface_targets(
    # inputs:
    mesh: wp.uint64,
    points: wp.array[wp.vec3],
    surface_vertices: wp.array[wp.int32],
    scale: float,
    shift: wp.vec3,
    margin: float,
    hinted: int,
    # outputs:
    targets_out: wp.array[wp.vec3],
):
    """Targets ``h(v_s)`` of the deformation without leaving the device.

    ``points`` live in the optimiser's frame; the mesh in its centred frame ``q = scale * x + shift``.
    ``targets_out`` (optimiser frame) is read as the warm-start hint (last step's closest points, which
    lie on the mesh) when ``hinted`` is 1, then overwritten with the new closest points.
    """
    s = wp.tid()
    q = scale * points[surface_vertices[s]] + shift
    max_dist = float(1.0e30)
    if hinted != 0:
        max_dist = wp.length(q - (scale * targets_out[s] + shift)) * 1.0001 + margin
    res = wp.mesh_query_point_no_sign(mesh, q, max_dist)
    if not res.result:
        res = wp.mesh_query_point_no_sign(mesh, q, 1.0e30)
    if res.result:
        targets_out[s] = (wp.mesh_eval_position(mesh, res.face, res.u, res.v) - shift) / scale
    else:
        targets_out[s] = points[surface_vertices[s]]


def launch_surface_targets(mesh_id: int, points: wp.array, surface_vertices: wp.array, scale: float,
                           shift, margin: float, hinted: bool, targets_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_surface_targets`.

    Args:
        mesh_id: ``wp.Mesh.id`` of the target surface (centred frame).
        points: Vertex positions [optimiser frame], shape (vertex_count,), wp.vec3.
        surface_vertices: Surface vertex ids, shape (S,), wp.int32.
        scale: Optimiser-frame length -> centred-frame length (the cell size).
        shift: Optimiser-frame origin in the centred frame, 3 floats.
        margin: Slack of the warm-started search radius [centred-frame units].
        hinted: Use ``targets_out``'s current contents as warm-start hints.
        targets_out: Closest points [optimiser frame], shape (S,), wp.vec3.
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_surface_targets, dim=surface_vertices.shape[0],
              inputs=[wp.uint64(mesh_id), points, surface_vertices, float(scale), wp.vec3(*[float(c) for c in shift]),
                      float(margin), int(bool(hinted))],
              outputs=[targets_out], device=device or points.device)

"""Inside/outside and unsigned distance of query points w.r.t. a triangle mesh (warp only).

The sign comes from the generalized winding number (Barill et al. 2018's fast dipole approximation
as implemented by ``wp.mesh_query_point_sign_winding_number``), which stays meaningful for meshes
with holes, self-intersections and overlapping parts, where a parity ray test does not.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def eval_point_occupancy(
    # inputs:
    mesh_id: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    max_dist: float,
    accuracy: float,
    threshold: float,
    # outputs:
    inside_out: wp.array(dtype=wp.int32),
    dist_out: wp.array(dtype=float),
):
    """One thread per query point: winding-number inside test and distance to the surface."""
    tid = wp.tid()
    p = points[tid]
    q = wp.mesh_query_point_sign_winding_number(mesh_id, p, max_dist, accuracy, threshold)
    if q.result:
        c = wp.mesh_eval_position(mesh_id, q.face, q.u, q.v)
        dist_out[tid] = wp.length(p - c)
        if q.sign < 0.0:
            inside_out[tid] = 1
        else:
            inside_out[tid] = 0
    else:
        dist_out[tid] = max_dist
        inside_out[tid] = 0


def launch_point_occupancy(mesh: wp.Mesh, points: wp.array, max_dist: float, inside_out: wp.array,
                           dist_out: wp.array, *, accuracy: float = 2.0, threshold: float = 0.5,
                           device=None) -> None:
    """Fill ``inside_out`` (N,) int32 and ``dist_out`` (N,) float32 [same unit as points].

    Args:
        mesh: A ``wp.Mesh`` built with ``support_winding_number=True``.
        points: Query points, (N,) vec3.
        max_dist: Search radius; points farther from every triangle report ``max_dist`` and outside.
        inside_out: 1 where the generalized winding number exceeds ``threshold``, (N,) int32.
        dist_out: Unsigned distance to the mesh, (N,) float32.
        accuracy: Dipole-expansion accuracy (``beta``) of the winding number.
        threshold: Winding-number threshold of ``inside_out``.
        device: Warp device; defaults to ``points.device``.
    """
    wp.launch(eval_point_occupancy, dim=points.shape[0],
              inputs=[mesh.id, points, float(max_dist), float(accuracy), float(threshold)],
              outputs=[inside_out, dist_out], device=device or points.device)

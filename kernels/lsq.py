"""Normal-equation products of a sparse least-squares Jacobian with nine entries a row (warp only).

The least-squares stage (:mod:`nvmg_warp.lsfit`) solves ``(J^T J + diag(reg)) d = rhs`` by conjugate
gradients; every row of ``J`` has nine entries (a residual depends on the three coordinates of three
vertices).  :func:`launch_normal_matvec` computes ``J^T (J u)`` in one pass over the rows (the row's
value, then scattered back), in float64, which is what ``scipy.sparse`` did in two CSR products (without
scipy's import on the mesh path).  On a CPU the rows run in order, so the sums are deterministic.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def normal_matvec_kernel(vals: wp.array(dtype=wp.float64, ndim=2), cols: wp.array(dtype=wp.int32, ndim=2),
                         u: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    """Row ``k``: ``s = J_k . u``, then ``out += s J_k`` (``out`` zeroed first)."""
    k = wp.tid()
    s = wp.float64(0.0)
    for j in range(9):
        s += vals[k, j] * u[cols[k, j]]
    for j in range(9):
        wp.atomic_add(out, cols[k, j], vals[k, j] * s)


@wp.kernel
def transpose_matvec_kernel(vals: wp.array(dtype=wp.float64, ndim=2), cols: wp.array(dtype=wp.int32, ndim=2),
                            r: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    """Row ``k``: ``out += r_k J_k`` (``out`` zeroed first)."""
    k = wp.tid()
    for j in range(9):
        wp.atomic_add(out, cols[k, j], vals[k, j] * r[k])


def launch_normal_matvec(vals: wp.array, cols: wp.array, u: wp.array, out: wp.array) -> None:
    """``out = J^T (J u)`` for ``J`` of ``vals``/``cols`` (K, 9) (``out`` zeroed here)."""
    out.zero_()
    wp.launch(normal_matvec_kernel, dim=vals.shape[0], inputs=[vals, cols, u], outputs=[out], device=u.device)


def launch_transpose_matvec(vals: wp.array, cols: wp.array, r: wp.array, out: wp.array) -> None:
    """``out = J^T r`` (``out`` zeroed here)."""
    out.zero_()
    wp.launch(transpose_matvec_kernel, dim=vals.shape[0], inputs=[vals, cols, r], outputs=[out], device=r.device)

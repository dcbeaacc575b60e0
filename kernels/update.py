"""Optimiser update kernels: Adam moments/direction and the step application ``x + alpha d``."""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.func
def adam_element(
    i: int,
    g: wp.vec3,
    beta1: float,
    beta2: float,
    bias1: float,
    bias2: float,
    lr: float,
    eps: float,
    m_out: wp.array[wp.vec3],
    v_out: wp.array[wp.vec3],
    direction_out: wp.array[wp.vec3],
):
    """Adam moments and step of row ``i`` for gradient ``g`` (shared by the Adam kernels)."""
    m = beta1 * m_out[i] + (1.0 - beta1) * g
    v = beta2 * v_out[i] + (1.0 - beta2) * wp.cw_mul(g, g)
    m_out[i] = m
    v_out[i] = v
    mh = m / bias1
    vh = v / bias2
    direction_out[i] = wp.vec3(
        -lr * mh[0] / (wp.sqrt(vh[0]) + eps),
        -lr * mh[1] / (wp.sqrt(vh[1]) + eps),
        -lr * mh[2] / (wp.sqrt(vh[2]) + eps),
    )


@wp.kernel
def eval_adam_direction(
    # inputs:
    grad: wp.array[wp.vec3],
    beta1: float,
    beta2: float,
    bias1: float,
    bias2: float,
    lr: float,
    eps: float,
    # outputs:
    m_out: wp.array[wp.vec3],
    v_out: wp.array[wp.vec3],
    direction_out: wp.array[wp.vec3],
):
    """Update the Adam moments in place and write the (unclamped) step ``-lr m^ / (sqrt(v^) + eps)``."""
    i = wp.tid()
    adam_element(i, grad[i], beta1, beta2, bias1, bias2, lr, eps, m_out, v_out, direction_out)


@wp.kernel
def eval_adam_direction_sched(
    # inputs:
    grad: wp.array[wp.vec3],
    schedule: wp.array2d[float],
    step: wp.array[wp.int32],
    lr_column: int,
    bias1_column: int,
    bias2_column: int,
    beta1: float,
    beta2: float,
    eps: float,
    # outputs:
    m_out: wp.array[wp.vec3],
    v_out: wp.array[wp.vec3],
    direction_out: wp.array[wp.vec3],
):
    """:func:`eval_adam_direction` with the step size and bias corrections read from ``schedule[step[0]]``."""
    i = wp.tid()
    c = step[0]
    adam_element(i, grad[i], beta1, beta2, schedule[c, bias1_column], schedule[c, bias2_column],
                 schedule[c, lr_column], eps, m_out, v_out, direction_out)


@wp.kernel
def eval_advance_step(
    # outputs:
    step: wp.array[wp.int32],
):
    """``step[0] += 1`` (the schedule row of a replayed graph's next step)."""
    step[0] = step[0] + 1


@wp.kernel
def eval_adam_direction_sum(
    # inputs:
    grad: wp.array[wp.vec3],
    grad2: wp.array[wp.vec3],
    beta1: float,
    beta2: float,
    bias1: float,
    bias2: float,
    lr: float,
    eps: float,
    # outputs:
    m_out: wp.array[wp.vec3],
    v_out: wp.array[wp.vec3],
    direction_out: wp.array[wp.vec3],
):
    """:func:`eval_adam_direction` of the gradient ``grad + grad2`` (two CPU threads' partial gradients)."""
    i = wp.tid()
    adam_element(i, grad[i] + grad2[i], beta1, beta2, bias1, bias2, lr, eps, m_out, v_out, direction_out)


@wp.kernel
def eval_axpy_min2(
    # inputs:
    x: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    alpha: wp.array[float],
    # outputs:
    y_out: wp.array[wp.vec3],
):
    """Write ``y = x + min(alpha[0], alpha[1]) * direction`` (two slots of the step bound)."""
    i = wp.tid()
    y_out[i] = x[i] + wp.min(alpha[0], alpha[1]) * direction[i]


@wp.kernel
def eval_axpy(
    # inputs:
    x: wp.array[wp.vec3],
    direction: wp.array[wp.vec3],
    alpha: wp.array[float],
    # outputs:
    y_out: wp.array[wp.vec3],
):
    """Write ``y = x + alpha[0] * direction`` (``alpha`` stays on the device: no host round trip)."""
    i = wp.tid()
    y_out[i] = x[i] + alpha[0] * direction[i]


@wp.kernel
def eval_scale_rows(
    # inputs:
    direction: wp.array[wp.vec3],
    scale: wp.array[float],
    # outputs:
    direction_out: wp.array[wp.vec3],
):
    """Write ``direction_out[i] = scale[i] * direction[i]`` (may alias ``direction``)."""
    i = wp.tid()
    direction_out[i] = scale[i] * direction[i]


def launch_scale_rows(direction: wp.array, scale: wp.array, direction_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_scale_rows` (all shape (vertex_count,))."""
    wp.launch(eval_scale_rows, dim=direction.shape[0], inputs=[direction, scale], outputs=[direction_out],
              device=device or direction.device)


def launch_adam_direction(grad: wp.array, step: int, lr: float, m_out: wp.array, v_out: wp.array,
                          direction_out: wp.array, *, beta1: float = 0.9, beta2: float = 0.999,
                          eps: float = 1e-8, device=None) -> None:
    """Launch :func:`eval_adam_direction` for 1-based ``step`` (bias corrections computed here)."""
    wp.launch(eval_adam_direction, dim=grad.shape[0],
              inputs=[grad, float(beta1), float(beta2), float(1.0 - beta1**step), float(1.0 - beta2**step),
                      float(lr), float(eps)],
              outputs=[m_out, v_out, direction_out], device=device or grad.device)


def launch_adam_direction_sum(grad: wp.array, grad2: wp.array, step: int, lr: float, m_out: wp.array,
                              v_out: wp.array, direction_out: wp.array, *, beta1: float = 0.9, beta2: float = 0.999,
                              eps: float = 1e-8, device=None) -> None:
    """Launch :func:`eval_adam_direction_sum` (gradient ``grad + grad2``, all (vertex_count,) vec3)."""
    wp.launch(eval_adam_direction_sum, dim=grad.shape[0],
              inputs=[grad, grad2, float(beta1), float(beta2), float(1.0 - beta1**step), float(1.0 - beta2**step),
                      float(lr), float(eps)],
              outputs=[m_out, v_out, direction_out], device=device or grad.device)


def launch_axpy_min2(x: wp.array, direction: wp.array, alpha: wp.array, y_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_axpy_min2`: ``y_out = x + min(alpha[0], alpha[1]) * direction``; ``alpha`` shape (2,)."""
    wp.launch(eval_axpy_min2, dim=x.shape[0], inputs=[x, direction, alpha], outputs=[y_out],
              device=device or x.device)


def launch_axpy(x: wp.array, direction: wp.array, alpha: wp.array, y_out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_axpy`: ``y_out = x + alpha[0] * direction`` (all (vertex_count,) vec3)."""
    wp.launch(eval_axpy, dim=x.shape[0], inputs=[x, direction, alpha], outputs=[y_out],
              device=device or x.device)


@wp.kernel
def eval_scatter_rows(
    # inputs:
    rows: wp.array[wp.int32],
    values: wp.array[wp.vec3],
    # outputs:
    out: wp.array[wp.vec3],
):
    """Write ``out[rows[i]] = values[i]`` (rows distinct)."""
    i = wp.tid()
    out[rows[i]] = values[i]


def launch_scatter_rows(rows: wp.array, values: wp.array, out: wp.array, *, device=None) -> None:
    """Launch :func:`eval_scatter_rows`: ``rows`` (n,) int32, ``values`` (n,) vec3 into ``out`` (m,) vec3."""
    if rows.shape[0]:
        wp.launch(eval_scatter_rows, dim=rows.shape[0], inputs=[rows, values], outputs=[out],
                  device=device or out.device)

"""Batched meshing (issue 16, goal 2): the templates of many shapes deformed in one set of launches.

The B templates are concatenated into one disconnected problem (vertex, tet, face and edge indices offset),
each in its own frame (centred on its own template, in units of its own cell size, exactly as
:func:`nvmg_warp.optim.deform` frames one shape).  Every per-tet and per-vertex kernel of the single-shape
loop works on the disjoint union unchanged; what is per shape is carried by per-shape arrays
(:mod:`nvmg_warp.kernels.batch`): the flip-free step bound (one ``alpha`` per shape, so each shape takes
the step it would take alone), the closest-point query (each surface vertex queries its own shape's BVH
in its own frame), the noise stream (each shape's seed, each vertex at its index within its shape) and
noise scale (each shape's extent), the float64 final check and the final snap.  Each step runs the same
launches as the device-scheduled single-shape loop (:func:`nvmg_warp.optim._scheduled_loop`); on a CUDA
device one step is captured in a CUDA graph and replayed.

On the CPU backend the per-shape arithmetic is the same as meshing each shape alone with the plain
(one-thread) or scheduled loop, in the same order, so the points agree bit for bit; on a GPU the atomics
sum the gradient in any order (as they do for one shape), so they agree to float32 round-off.

    >>> from nvmg_warp.batch import mesh_surfaces_batch              # doctest: +SKIP
    >>> results = mesh_surfaces_batch([(v1, f1), (v2, f2)], resolution=32, device="cuda:0")
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import warp as wp

from .config import DeformConfig
from .errors import ConfigError, InvalidMeshError, InvertedTetError, NvmgError
from .kernels import batch as kb
from .kernels import projection, update
from .optim import (
    _ADAM_BETA1,
    _ADAM_BETA2,
    _SCHED_W_PROJ,
    DeformProblem,
    DeformResult,
    _quality_snap,
    _step_seed,
    _template_arrays,
    problem_topology,
    run_scheduled_steps,
    scheduled_terms_and_direction,
)

__all__ = ["BatchProblem", "batch_eligible", "deform_batch", "mesh_files_batch", "mesh_surfaces_batch",
           "mesh_voxels_batch"]


class BatchProblem(DeformProblem):
    """The concatenation of many templates as one :class:`~nvmg_warp.optim.DeformProblem`.

    Args:
        templates: ``nvmg_warp.tetra.Template`` objects (or anything with their attributes), B >= 1.
        config: Weights and schedule, shared by every shape.
        device: Warp device.
        topologies: Each template's :func:`~nvmg_warp.optim.problem_topology`, if already computed (e.g. by
            worker processes); else computed here.

    Attributes (beyond the single problem's):
        shape_count: B.
        vertex_offsets, tet_offsets, surface_offsets: (B + 1,) int64 segment bounds of the rows of each shape.
        centers: (B, 3) float64 frame origin of each shape [input frame]; ``cell_sizes`` (B,), ``extents`` (B,)
            [cells] likewise.
        alpha: (B,) float32 step bound of each shape (device).
    """

    def __init__(self, templates: Sequence, config: DeformConfig, device=None, *, topologies: Sequence | None = None):
        wp.init()
        self.device = wp.get_device(device)
        self.config = config
        if len(templates) == 0:
            raise InvalidMeshError("deform_batch: no templates")
        xs, ts, fs, ss, topo = [], [], [], [], []
        centers, cells, extents = [], [], []
        nv = nt = ns = 0
        voff, toff, soff = [0], [0], [0]
        for b, tpl in enumerate(templates):
            points, tets, sfaces, svert, cell = _template_arrays(tpl)
            p = np.asarray(points, dtype=np.float64)
            t = np.asarray(tets, dtype=np.int64)
            f = np.asarray(sfaces, dtype=np.int64).reshape(-1, 3)
            s = np.asarray(svert, dtype=np.int64)
            if p.ndim != 2 or p.shape[1] != 3:
                raise InvalidMeshError(f"shape {b}: points: expected (V, 3), got {p.shape}")
            if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
                raise InvalidMeshError(f"shape {b}: tets: expected (T, 4) with T > 0, got {t.shape}")
            if not (cell > 0 and math.isfinite(cell)):
                raise InvalidMeshError(f"shape {b}: cell_size must be > 0, got {cell}")
            if t.min() < 0 or t.max() >= len(p):
                raise InvalidMeshError(f"shape {b}: tets: vertex indices must be in [0, {len(p)})")
            center = 0.5 * (p.min(axis=0) + p.max(axis=0))
            centers.append(center)
            cells.append(float(cell))
            extents.append(float(np.max(p.max(axis=0) - p.min(axis=0))) / float(cell))
            xs.append((p - center) / float(cell))
            topo.append(topologies[b] if topologies is not None else _topology(tpl, t, f, s, len(p)))
            ts.append(t + nv)
            fs.append(f + nv)
            ss.append(s + nv)
            nv += len(p)
            nt += len(t)
            ns += len(s)
            voff.append(nv)
            toff.append(nt)
            soff.append(ns)
        B = len(templates)
        self.shape_count = B
        self.vertex_offsets = np.asarray(voff, dtype=np.int64)
        self.tet_offsets = np.asarray(toff, dtype=np.int64)
        self.surface_offsets = np.asarray(soff, dtype=np.int64)
        self.centers = np.asarray(centers, dtype=np.float64)
        self.cell_sizes = np.asarray(cells, dtype=np.float64)
        self.extents = np.asarray(extents, dtype=np.float64)
        # the single problem's frame attributes (used only by its host helpers, which this class overrides)
        self.cell_size, self.center, self.extent = 1.0, np.zeros(3), float(self.extents.max())
        x = np.concatenate(xs)
        try:
            self._build(x, np.concatenate(ts), np.concatenate(fs), np.concatenate(ss), config,
                        topology=_concat_topology(topo, self.vertex_offsets, np.cumsum([0] + [len(f) for f in fs])))
        except InvertedTetError as e:
            bad = np.asarray(e.indices if getattr(e, "indices", None) is not None else [], dtype=np.int64)
            shapes = np.unique(np.searchsorted(self.tet_offsets, bad, side="right") - 1) if len(bad) else []
            raise InvertedTetError(f"{e} (shapes {list(map(int, shapes))})", indices=bad) from None
        dev = self.device
        seg = lambda off: np.repeat(np.arange(B, dtype=np.int32), np.diff(off))  # noqa: E731
        self.shape_of_vertex_np = seg(self.vertex_offsets)
        self.shape_of_surface_np = seg(self.surface_offsets)
        self.shape_of_vertex = wp.array(self.shape_of_vertex_np, dtype=wp.int32, device=dev)
        self.shape_of_tet = wp.array(seg(self.tet_offsets), dtype=wp.int32, device=dev)
        self.shape_of_surface = wp.array(self.shape_of_surface_np, dtype=wp.int32, device=dev)
        local = np.arange(ns, dtype=np.int64) - self.surface_offsets[self.shape_of_surface_np]
        self.local_surface_index = wp.array(local.astype(np.int32), dtype=wp.int32, device=dev)
        self.alpha = wp.zeros(B, dtype=float, device=dev)

    # -- frames (per shape) -------------------------------------------------------------------------
    def to_world_all(self, x_local: np.ndarray) -> np.ndarray:
        """(V, 3) positions [cells, each shape's frame] -> input frames, float64 (the single problem's arithmetic)."""
        x = np.asarray(x_local, dtype=np.float64)
        out = np.empty_like(x)
        for b in range(self.shape_count):
            a, c = self.vertex_offsets[b], self.vertex_offsets[b + 1]
            out[a:c] = x[a:c] * self.cell_sizes[b] + self.centers[b]
        return out

    def shape_rows(self, b: int) -> slice:
        """Rows of shape ``b`` in the vertex arrays."""
        return slice(int(self.vertex_offsets[b]), int(self.vertex_offsets[b + 1]))

    def surface_rows(self, b: int) -> slice:
        """Rows of shape ``b`` in the surface arrays."""
        return slice(int(self.surface_offsets[b]), int(self.surface_offsets[b + 1]))

    def points_world(self) -> np.ndarray:
        """Current positions of every shape in its input frame, (V, 3) float64."""
        return self.to_world_all(self.x.numpy())

    def surface_points_world(self) -> np.ndarray:
        """Current surface positions in the input frames, (S, 3) float64."""
        return self.points_world()[self.surface_vertices_np]

    def set_targets(self, targets_world: np.ndarray) -> None:  # pragma: no cover - the batch is device-only
        """Not available: the batch's targets come from the shapes' BVHs on the device."""
        raise NotImplementedError("BatchProblem takes its targets from the shapes' BVHs on the device")

    # -- per-shape step -----------------------------------------------------------------------------
    def flip_free_step(self, direction: wp.array, alpha_max: float = 1.0, *, sync: bool = True) -> float:
        """Move each shape by its own flip-free fraction of ``direction``; returns the smallest (or NaN)."""
        if self.config.flip_guard:
            kb.launch_tet_step_bound_seg(self.x, direction, self.tets, self.shape_of_tet, self.config.keep_fraction,
                                         alpha_max, self.alpha, det_floor=self.config.min_det_ratio)
        else:
            self.alpha.fill_(float(alpha_max))
        return self._apply_step(direction, sync)

    def _apply_step(self, direction: wp.array, sync: bool) -> float:
        kb.launch_axpy_seg(self.x, direction, self.alpha, self.shape_of_vertex, self.x_trial)
        self.x, self.x_trial = self.x_trial, self.x
        return float(self.alpha.numpy().min()) if sync else float("nan")


def _topology(tpl, t, f, s, vertex_count: int) -> tuple:
    """:func:`~nvmg_warp.optim.problem_topology` of one template (its own indices)."""
    return problem_topology(t, f, s, vertex_count)


def _concat_topology(parts: list, vertex_offsets: np.ndarray, face_offsets: np.ndarray) -> tuple:
    """The topology of the disjoint union: each part's arrays with vertex / face / CSR offsets, concatenated."""
    edges, off_v, nb_v, off_s, nb_s, pairs = [], [], [], [], [], []
    nnz_v = nnz_s = 0
    last = len(parts) - 1
    for b, (e, ov, nv, os_, ns, pr) in enumerate(parts):
        vo, fo = int(vertex_offsets[b]), int(face_offsets[b])
        edges.append(np.asarray(e, dtype=np.int64).reshape(-1, 2) + vo)
        off_v.append(np.asarray(ov if b == last else ov[:-1], dtype=np.int64) + nnz_v)
        nb_v.append(np.asarray(nv, dtype=np.int64) + vo)
        off_s.append(np.asarray(os_ if b == last else os_[:-1], dtype=np.int64) + nnz_s)
        nb_s.append(np.asarray(ns, dtype=np.int64) + vo)
        pairs.append(np.asarray(pr, dtype=np.int64).reshape(-1, 2) + fo)
        nnz_v += int(ov[-1])
        nnz_s += int(os_[-1])
    cat = np.concatenate
    return cat(edges), cat(off_v), cat(nb_v), cat(off_s), cat(nb_s), cat(pairs)


def _template_job(grid) -> tuple:
    """Worker: the Kuhn template of ``grid`` and its :func:`~nvmg_warp.optim.problem_topology`."""
    from .tetra import voxels_to_tets

    tpl = voxels_to_tets(grid)
    m = tpl.mesh
    faces = np.asarray(tpl.surface_faces, dtype=np.int64).reshape(-1, 3)
    topo = problem_topology(np.asarray(m.tets, dtype=np.int64), faces, np.asarray(tpl.surface_vertices, dtype=np.int64),
                            len(m.points))
    return tpl, topo


_PROCESS_POOL = None


def _process_pool(workers: int):
    """One pool of ``workers`` spawned processes (host work only, see :func:`_worker_init`), kept for reuse."""
    global _PROCESS_POOL
    if _PROCESS_POOL is not None and _PROCESS_POOL[0] != workers:
        _PROCESS_POOL[1].shutdown(wait=False, cancel_futures=True)
        _PROCESS_POOL = None
    if _PROCESS_POOL is None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        _PROCESS_POOL = (workers, ProcessPoolExecutor(max_workers=workers, initializer=_worker_init,
                                                      mp_context=multiprocessing.get_context("spawn")))
    return _PROCESS_POOL[1]


def _worker_init() -> None:
    """A pool worker does host work only: no GPU (no device context, no device memory), Warp quiet on the CPU."""
    import os

    os.environ["CUDA_VISIBLE_DEVICES"] = ""  # before Warp initialises in this process
    from ._warp import init_warp

    init_warp()


def _as_closest(cp, device):
    """A :class:`~nvmg_warp.closest.SurfaceClosestPoint` on ``device`` from one, or from ``(vertices, faces)``."""
    from .closest import SurfaceClosestPoint

    if isinstance(cp, SurfaceClosestPoint):
        if cp.device != device:
            raise ConfigError(f"deform_batch: closest point on {cp.device}, problem on {device}")
        return cp
    if isinstance(cp, (tuple, list)) and len(cp) == 2:
        return SurfaceClosestPoint(cp[0], cp[1], device=device)
    raise ConfigError("deform_batch: each closest point must be a SurfaceClosestPoint or (vertices, faces) "
                      f"(device BVH targets), got {type(cp).__name__}")


def _host_batch_targets(prob: BatchProblem, closest, q_points: wp.array, *, relaxed: bool) -> None:
    """Targets of every shape from a host predictor answering for all shapes at once (one call a step).

    Each shape's query points go to its input frame and its targets back to its cell frame with the single
    problem's arithmetic (:func:`nvmg_warp.optim._host_targets`), so each shape sees what it would alone.
    """
    q = q_points.numpy()
    if not relaxed:
        q = q[prob.surface_vertices_np]
    rows = [prob.surface_rows(b) for b in range(prob.shape_count)]
    world = [np.asarray(q[r], dtype=np.float64) * prob.cell_sizes[b] + prob.centers[b] for b, r in enumerate(rows)]
    h = closest(world)
    local = np.zeros((len(q), 3), dtype=np.float32)
    for b, r in enumerate(rows):
        hb = np.asarray(h[b], dtype=np.float64)
        if hb.shape != world[b].shape:
            raise ConfigError(f"deform_batch: the batched closest point gave shape {b} targets of shape {hb.shape}, "
                              f"expected {world[b].shape}")
        local[r] = ((hb - prob.centers[b]) / prob.cell_sizes[b]).astype(np.float32)
    prob.targets.assign(local)


def _device_batch_targets(prob: BatchProblem, closest, q_points: wp.array, plan: dict, *, relaxed: bool) -> None:
    """Targets of every shape from the batched predictor on the device arrays themselves.

    Torch views of Warp memory, on Warp's stream: no host copy a step (``NVMG_GPU_TARGETS``, the default on CUDA).
    """
    import torch

    with torch.cuda.stream(wp.stream_to_torch(prob.device)) if prob.device.is_cuda else contextlib.nullcontext():
        x = wp.to_torch(q_points)
        if not relaxed:
            x = x[plan["surface_rows"]]
        closest.predict_local(x, plan, out=wp.to_torch(prob.targets))


def _device_targets_on(prob: BatchProblem, closest) -> bool:
    """Whether the batched predictor answers on the device arrays (:func:`_device_batch_targets`)."""
    import os

    env = os.environ.get("NVMG_GPU_TARGETS", "").strip()
    if env not in ("", "0", "1"):
        raise ConfigError(f"NVMG_GPU_TARGETS must be 0 or 1, got {env!r}")
    want = prob.device.is_cuda if env == "" else env == "1"
    return want and hasattr(closest, "predict_local") and str(getattr(closest, "device", "")).split(":")[0] == \
        ("cuda" if prob.device.is_cuda else "cpu")


def _batch_loop(prob: BatchProblem, cfg: DeformConfig, seeds: Sequence[int], closest, *, capture: bool) -> str:
    """All ``cfg.steps`` steps of every shape, every per-step scalar read from device tables.

    The same launches, in the same order and with the same scalars, as
    :func:`nvmg_warp.optim._scheduled_loop` of each shape alone; the per-shape scalars (noise seed and
    scale) are (steps, B) tables.  ``closest``: B device BVH targets, or one host predictor for all shapes
    (``batched``, e.g. :class:`~nvmg_warp.neural_closest.NeuralClosestBatch`: asked once a step, as
    :func:`nvmg_warp.optim.deform`'s plain loop asks a host callable; no CUDA graph then).  Returns
    ``"cuda-graph"`` or ``"scheduled"``.
    """
    c = cfg
    B, dev = prob.shape_count, prob.device
    steps = list(range(cfg.steps))
    table = np.zeros((len(steps), 6), dtype=np.float32)
    k_tab = np.zeros((len(steps), B), dtype=np.float32)
    seed_tab = np.zeros((len(steps), B), dtype=np.int32)
    for i, step in enumerate(steps):
        j = step + 1
        table[i] = (cfg.weight_projection_at(step), 0.0, cfg.barrier_v0_ratio_at(step), cfg.learning_rate_at(step),
                    1.0 - _ADAM_BETA1**j, 1.0 - _ADAM_BETA2**j)
        for b in range(B):
            k_tab[i, b] = cfg.noise_scale(step) * prob.extents[b]
            seed_tab[i, b] = _step_seed(seeds[b], step) & 0x7FFFFFFF
    sched = wp.array(table, dtype=float, device=dev)
    k_sched = wp.array(k_tab, dtype=float, device=dev)
    seed_sched = wp.array(seed_tab, dtype=wp.int32, device=dev)
    counter = wp.zeros(1, dtype=wp.int32, device=dev)
    host = bool(getattr(closest, "batched", False))
    on_device = host and _device_targets_on(prob, closest)
    if on_device:
        import torch

        plan = closest.local_plan(prob.shape_of_surface_np, prob.local_surface_index.numpy(), prob.cell_sizes,
                                  prob.centers)
        plan["surface_rows"] = torch.as_tensor(prob.surface_vertices_np, device=plan["shape"].device)
    if not host:
        # each shape's BVH and frame: q = scale * x + shift in the BVH's centred frame (as device_targets computes)
        mesh_ids = wp.array(np.array([cp.mesh.id for cp in closest], dtype=np.uint64), dtype=wp.uint64, device=dev)
        scales = wp.array(prob.cell_sizes.astype(np.float32), dtype=float, device=dev)
        shifts = wp.array(np.array([prob.centers[b] - closest[b].center for b in range(B)], dtype=np.float32),
                          dtype=wp.vec3, device=dev)
        margins = wp.array(np.array([1e-5 * cp.extent for cp in closest], dtype=np.float32), dtype=float, device=dev)
    S = len(prob.surface_vertices_np)
    relax = cfg.relaxation > 0 and S > 0
    q_points, q_ids = (prob.queries, prob.query_ids) if relax else (prob.x, prob.surface_vertices)

    def one_step(hinted: bool) -> None:
        x = prob.x
        if relax:
            projection.launch_relaxed_queries(x, prob.surface_vertices, prob.off_s, prob.nb_s, cfg.relaxation,
                                              prob.relaxation_weights, prob.queries)
        if on_device:
            _device_batch_targets(prob, closest, q_points, plan, relaxed=relax)
        elif host:
            _host_batch_targets(prob, closest, q_points, relaxed=relax)
        else:
            kb.launch_surface_targets_seg(mesh_ids, q_points, q_ids, prob.shape_of_surface, scales, shifts, margins,
                                          hinted, prob.targets)
        prob.grad.zero_()
        if S:
            wp.launch(kb.eval_gaussian_noise_seg, dim=S,
                      inputs=[seed_sched, counter, prob.shape_of_surface, prob.local_surface_index],
                      outputs=[prob.noise], device=dev)
            wp.launch(kb.eval_projection_energy_grad_seg, dim=S,
                      inputs=[x, prob.surface_vertices, prob.targets, prob.noise, sched, k_sched, prob.shape_of_surface,
                              counter, _SCHED_W_PROJ, float(c.projection_eps)],
                      outputs=[prob.e["projection"], prob.grad], device=dev)
        scheduled_terms_and_direction(prob, x, sched, counter, c, dev)
        if c.flip_guard:
            kb.launch_tet_step_bound_seg(x, prob.direction, prob.tets, prob.shape_of_tet, c.keep_fraction, 1.0,
                                         prob.alpha, det_floor=c.min_det_ratio)
        else:
            prob.alpha.fill_(1.0)
        kb.launch_axpy_seg(x, prob.direction, prob.alpha, prob.shape_of_vertex, prob.x_trial)
        wp.copy(x, prob.x_trial)
        wp.launch(update.eval_advance_step, dim=1, inputs=[], outputs=[counter], device=dev)

    return run_scheduled_steps(one_step, len(steps), capture=capture and not host, device=dev)


def _snap(prob: BatchProblem, templates, closest, cfg: DeformConfig) -> list:
    """The final snap of every shape (what :func:`nvmg_warp.optim.deform` does after its steps).

    The plain guarded snap runs batched (per-vertex fractions, then each shape's own flip-free bound); the
    quality-kept snap (``snap_max_aspect > 0``, host rounds per shape) runs shape by shape on a one-shape
    problem started from the batch's positions.  Returns each shape's self-intersections (or None).
    """
    B = prob.shape_count
    x_all = prob.x.numpy()
    dloc = np.zeros((prob.vertex_count, 3), dtype=np.float32)
    svs = [np.asarray(templates[b].surface_vertices, dtype=np.int64) for b in range(B)]
    xss = [np.asarray(x_all[prob.shape_rows(b)][svs[b]], dtype=np.float64) * prob.cell_sizes[b] + prob.centers[b]
           for b in range(B)]
    hs = closest(xss) if getattr(closest, "batched", False) else [closest[b](xss[b]) for b in range(B)]
    for b in range(B):
        rows, sv, xs = prob.shape_rows(b), svs[b], xss[b]
        h = np.asarray(hs[b], dtype=np.float64)
        to_local = lambda w: (np.asarray(w, dtype=np.float64) - prob.centers[b]) / prob.cell_sizes[b]  # noqa: E731
        d = np.zeros((rows.stop - rows.start, 3), dtype=np.float32)
        d[sv] = (to_local(h) - to_local(xs)).astype(np.float32)
        dloc[rows] = d
    si = [None] * B
    if cfg.snap_max_aspect > 0:
        for b in range(B):
            points, tets, sfaces, svert, cell = _template_arrays(templates[b])
            one = DeformProblem(points, tets, sfaces, svert, cell, cfg, prob.device)
            rows = prob.shape_rows(b)
            one.x.assign(x_all[rows])
            _quality_snap(one, dloc[rows], np.asarray(tets, dtype=np.int64), np.asarray(sfaces, dtype=np.int64), cfg)
            x_all[rows] = one.x.numpy()
            si[b] = one.final_self_intersections
        prob.x.assign(x_all)
    else:
        prob.direction.assign(dloc)
        prob.snap(prob.direction, rounds=cfg.snap_rounds)
    return si


def deform_batch(templates: Sequence, closest_points: Sequence, *, config: DeformConfig | None = None, device=None,
                 seeds: Sequence[int] | int = 0, graph: bool | None = None, timings: dict | None = None,
                 topologies: Sequence | None = None) -> list[DeformResult]:
    """Deform many templates at once: one problem, one set of launches per step, each shape as if alone.

    Args:
        templates: B templates (``nvmg_warp.tetra.Template`` or anything with its attributes).
        closest_points: B targets: :class:`~nvmg_warp.closest.SurfaceClosestPoint` on ``device`` or
            ``(vertices, faces)`` surfaces (a BVH is built for each); or one host predictor for all B
            shapes, marked ``batched`` (:class:`~nvmg_warp.neural_closest.NeuralClosestBatch`: B point sets
            (S_b, 3) [input frames] -> B target sets), asked once a step for every shape together.
        config: Weights and schedule shared by every shape.
        device: Warp device.
        seeds: Noise seed of each shape (a sequence of B ints) or one int for all.
        graph: Capture one step in a CUDA graph and replay it (``None``: on a CUDA device); ``False``: the
            same scheduled launches from the host every step.
        timings: If a dict, filled with the batch's phases [s]: ``setup`` (host topology, upload, BVHs),
            ``loop`` (all steps, synchronised), ``snap``, ``check`` (read-back and float64 dets).
        topologies: Each template's :func:`~nvmg_warp.optim.problem_topology`, if already computed.

    Returns:
        One :class:`~nvmg_warp.optim.DeformResult` per shape (``points`` [input frame] float64, ``min_det_ratio``
        > 0, ``graph``; ``seconds``/``setup_seconds``/``loop_seconds`` are the whole batch's); no per-step
        ``history`` (no per-step host work in a batch).

    Raises:
        InvertedTetError: a template with a non-positive tet (the message names the shapes), or (never
            expected) a tet inverted after the deformation.
    """
    cfg = config if config is not None else DeformConfig()
    t0 = time.perf_counter()
    B = len(templates)
    host = bool(getattr(closest_points, "batched", False))
    if len(closest_points) != B:
        raise ConfigError(f"deform_batch: {B} templates but {len(closest_points)} closest points")
    seeds = [int(seeds)] * B if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    if len(seeds) != B:
        raise ConfigError(f"deform_batch: {B} templates but {len(seeds)} seeds")
    prob = BatchProblem(templates, cfg, device, topologies=topologies)
    closest = closest_points if host else [_as_closest(cp, prob.device) for cp in closest_points]
    rw = []
    for b, cp in enumerate(closest_points.members if host else closest):
        w = getattr(cp, "relaxation_weights", None)
        n = int(prob.surface_offsets[b + 1] - prob.surface_offsets[b])
        rw.append(np.asarray(w, dtype=np.float32) if w is not None and len(w) == n else np.ones(n, np.float32))
    if rw and any((w != 1).any() for w in rw):
        prob.relaxation_weights.assign(np.concatenate(rw))
    capture = prob.device.is_cuda if graph is None else bool(graph) and prob.device.is_cuda
    wp.synchronize_device(prob.device)
    t_loop = time.perf_counter()
    mode = _batch_loop(prob, cfg, seeds, closest, capture=capture)
    wp.synchronize_device(prob.device)
    t_snap = time.perf_counter()
    S = len(prob.surface_vertices_np)
    si = [None] * B
    if cfg.snap_final and S:
        si = _snap(prob, templates, closest, cfg)
    t_check = time.perf_counter()
    out = prob.points_world()
    local = np.empty_like(out)
    for b in range(B):  # float64, on the final (input-frame) points, as the single check computes it
        rows = prob.shape_rows(b)
        local[rows] = (out[rows] - prob.centers[b]) / prob.cell_sizes[b]
    d = prob.dets64(local)
    mins = np.minimum.reduceat(d, prob.tet_offsets[:-1])
    if cfg.flip_guard and not (mins > 0).all():  # pragma: no cover - guarded by the step bound
        bad = np.flatnonzero(~(d > 0))
        shapes = np.unique(np.searchsorted(prob.tet_offsets, bad, side="right") - 1)
        raise InvertedTetError(f"{bad.size} tets inverted after deformation (shapes {list(map(int, shapes))})",
                               indices=bad)
    t_end = time.perf_counter()
    if timings is not None:
        timings.update(setup=t_loop - t0, loop=t_snap - t_loop, snap=t_check - t_snap, check=t_end - t_check)
    return [DeformResult(points=out[prob.shape_rows(b)].copy(), min_det_ratio=float(mins[b]), seconds=t_end - t0,
                         setup_seconds=t_loop - t0, loop_seconds=t_snap - t_loop, self_intersections=si[b], graph=mode,
                         snap_seconds=t_check - t_snap, check_seconds=t_end - t_check) for b in range(B)]


def _mesh_result(template, result, target, offset, timings: dict, t0: float):
    """The ``MeshResult`` that :func:`nvmg_warp.pipeline._deform_template` assembles (same arrays).

    Without ``TetMesh.validate``: its topological checks hold for every ``voxels_to_tets`` template (the tets
    are the template's) and the float64 det of every tet was checked > 0 by :func:`deform_batch`.
    """
    import dataclasses

    from .mesh import TetMesh
    from .pipeline import MeshResult
    from .voxelize import VoxelGrid

    grid = template.grid
    template = dataclasses.replace(
        template, mesh=TetMesh(template.mesh.points + offset, template.mesh.tets, template.mesh.surface_faces),
        grid=VoxelGrid(grid.occupancy, np.asarray(grid.origin, dtype=np.float64) + offset, grid.pitch))
    mesh = TetMesh(result.points + offset, template.mesh.tets, template.surface_faces)
    timings["total"] = time.perf_counter() - t0
    return MeshResult(mesh=mesh, template=template, report=None, timings=timings,
                      target=(target[0] + offset, target[1]))


def mesh_voxels_batch(grids: Sequence, *, config: DeformConfig | None = None, device=None,
                      seeds: Sequence[int] | int = 0, closest_weights=None, closest_rotation=None,
                      timings: dict | None = None) -> list:
    """Mesh B occupancy grids with the neural closest points as one batched deformation (issue 14, goal 3).

    What :func:`nvmg_warp.pipeline.mesh_voxels` does with ``closest="neural"`` for each grid -- Kuhn template,
    the network conditioned on the grid as given, the deformation -- with the B templates in one
    :func:`deform_batch` and the network's queries of every shape in one decode a step
    (:class:`~nvmg_warp.neural_closest.NeuralClosestBatch`). On the CPU backend each shape's points are the
    bytes of :func:`~nvmg_warp.optim.deform`'s one-thread loop (``threads=1``) on that grid alone. On a GPU the
    network reads the device arrays directly and predicts every surface point each step (no reuse of
    predictions that barely moved, ``NVMG_GPU_TARGETS=0`` keeps the host path and its reuse), so the points
    differ from the CPU's by that reuse's effect as well as float32 round-off.

    Args:
        grids: B :class:`~nvmg_warp.voxelize.VoxelGrid` objects.
        config: Deformation weights and schedule (shared).
        device: Warp device; the network runs on its torch twin.
        seeds: Projection-noise seed of each shape, or one for all.
        closest_weights: Checkpoint of the predictor (``None``: the shipped one).
        closest_rotation: Signed permutation (3, 3) from the grids' frame to the network's (one for all).
        timings: If a dict, filled with the batch's phases [s]: ``template``, ``closest_encode``, ``deform``
            (and :func:`deform_batch`'s ``setup``, ``loop``, ``snap``, ``check``).

    Returns:
        One :class:`~nvmg_warp.pipeline.MeshResult` per grid (no quality report; ``timings`` hold each shape's
        share of the batch's phases, ``batch`` = B, and the whole batch's ``batch_setup``, ``batch_loop``, ...).
    """
    from .neural_closest import NeuralClosestBatch, torch_device_for
    from .pipeline import _deform_template
    from .tetra import voxels_to_tets
    from .voxelize import VoxelGrid

    grids = list(grids)
    if not grids:
        raise InvalidMeshError("mesh_voxels_batch: no grids")
    for b, g in enumerate(grids):
        if not isinstance(g, VoxelGrid):
            raise ConfigError(f"mesh_voxels_batch: grid {b} is a {type(g).__name__}, expected a VoxelGrid")
    cfg = config if config is not None else DeformConfig()
    B = len(grids)
    t0 = time.perf_counter()
    templates = []
    for b, g in enumerate(grids):
        try:
            templates.append(voxels_to_tets(g))
        except NvmgError as exc:  # name the grid: the batch stops at the first bad one
            raise type(exc)(f"grid {b} of the batch: {exc}") from exc
    t1 = time.perf_counter()
    # conditioned on the grids as given (the diffusion model's kind), not the cleaned template grids
    closest = NeuralClosestBatch.from_grids(grids, closest_weights, device=torch_device_for(device),
                                            rotation=closest_rotation)
    t2 = time.perf_counter()
    phases: dict = {}
    results = deform_batch(templates, closest, config=cfg, device=device, seeds=seeds, timings=phases)
    t3 = time.perf_counter()
    if timings is not None:
        timings.update(template=t1 - t0, closest_encode=t2 - t1, deform=t3 - t2, **phases)
    out = []
    for tpl, res in zip(templates, results):
        share = {"template": (t1 - t0) / B, "closest_encode": (t2 - t1) / B, "deform": (t3 - t2) / B, "batch": B,
                 **{f"batch_{k}": v for k, v in phases.items()}}  # the whole batch's deform_batch phases
        # the result is given, so nothing is deformed again; t0 makes its "total" this shape's share
        out.append(_deform_template(tpl, None, None, config=cfg, device=device, seed=0, callback=None,
                                    quality=False, timings=share, t0=time.perf_counter() - (t3 - t0) / B,
                                    result=res))
    return out


def mesh_surfaces_batch(surfaces: Sequence, *, resolution: int | None = 32, pitch: float | None = None,
                        config: DeformConfig | None = None, device: str | None = None, seeds: Sequence[int] | int = 0,
                        padding: int = 1, quality: bool = False, thin_parts: bool = False, graph: bool | None = None,
                        timings: dict | None = None, workers: int = 0) -> list:
    """Mesh many triangle surfaces with one batched deformation; each as ``mesh_surface(..., fit=False)`` would.

    Per shape on the host: validation, the local frame (bounding-box centre subtracted in float64), the
    voxelization, the Kuhn template and its BVH; then :func:`deform_batch` for all; then each
    :class:`~nvmg_warp.pipeline.MeshResult` (mesh back in the input frame, optional quality report).  The
    close-fit stage (``fit=True``, :func:`nvmg_warp.targets.fit_surface`: peeling, pins, the QEF stage) has
    no batched form: this is the plain deformation of the paper.

    Args:
        surfaces: ``(vertices, faces)`` pairs.
        resolution: As :func:`nvmg_warp.pipeline.mesh_surface` (the same for all).
        pitch: Likewise.
        padding: Likewise.
        thin_parts: Likewise.
        config: Deformation settings (the same for all).
        device: Warp device.
        seeds: Noise seed per shape, or one for all.
        quality: Compute each quality report (Chamfer to the input; host work per shape) and validate each
            mesh as the pipeline does; without it the results skip ``TetMesh.validate`` (see :func:`_mesh_result`).
        graph: See :func:`deform_batch`.
        workers: With ``workers > 0``, the Kuhn templates and their host topology are built in that many worker
            processes (one pool per process, kept; numpy holds the GIL for most of that work) while this
            process voxelizes the next shapes and builds their BVHs; the same arrays either way.
        timings: If a dict, filled with ``prepare`` (validate, voxelize, template, BVH), ``deform_setup``,
            ``loop``, ``snap``, ``check``, ``results`` (mesh assembly and quality) [s], and ``graph`` (the loop's mode).

    Returns:
        One ``MeshResult`` per surface, in order.
    """
    from ._warp import init_warp
    from .closest import SurfaceClosestPoint
    from .pipeline import _deform_template, _voxelize
    from .surface import validate_surface
    from .tetra import voxels_to_tets

    init_warp()
    B = len(surfaces)
    seeds = [int(seeds)] * B if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
    if len(seeds) != B:
        raise ConfigError(f"mesh_surfaces_batch: {B} surfaces but {len(seeds)} seeds")
    t0 = time.perf_counter()
    pool = _process_pool(int(workers)) if workers and B > 1 else None
    prepared, futures = [], []
    for vertices, faces in surfaces:
        ts = time.perf_counter()
        v, f = validate_surface(vertices, faces)
        used = v[np.unique(f)]
        offset = 0.5 * (used.min(0) + used.max(0))
        v = v - offset
        grid = _voxelize(v, f, resolution=resolution, pitch=pitch, padding=padding, device=device)
        if thin_parts:
            from .thin import thicken_thin_parts

            grid = thicken_thin_parts(grid, v, f, device=device)
        tv = time.perf_counter()
        if pool is not None:
            futures.append(pool.submit(_template_job, grid))
            template = None
        else:
            template = voxels_to_tets(grid)
        tt = time.perf_counter()
        prepared.append([v, f, offset, template, SurfaceClosestPoint(v, f, device=device),
                         {"voxelize": tv - ts, "template": tt - tv}])
    topologies = None
    if pool is not None:
        topologies = []
        for p, fut in zip(prepared, futures):
            p[3], topo = fut.result()
            topologies.append(topo)
    t1 = time.perf_counter()
    dt: dict = {}
    results = deform_batch([p[3] for p in prepared], [p[4] for p in prepared], config=config, device=device,
                           seeds=seeds, graph=graph, timings=dt, topologies=topologies)
    t2 = time.perf_counter()
    out = []
    for b, (v, f, offset, template, _, tim) in enumerate(prepared):
        tim = dict(tim)
        tim["deform"] = results[b].seconds / B  # the batch's share
        tim["batch_size"] = B
        if quality:  # the pipeline's own assembly: validation, quality report
            out.append(_deform_template(template, None, (v, f), config=config, device=device, seed=seeds[b],
                                        callback=None, quality=True, timings=tim, t0=t0, offset=offset,
                                        result=results[b]))
        else:
            out.append(_mesh_result(template, results[b], (v, f), offset, tim, t0))
    if timings is not None:
        timings.update(prepare=t1 - t0, deform_setup=dt["setup"], loop=dt["loop"], snap=dt["snap"],
                       check=dt["check"], results=time.perf_counter() - t2, graph=results[0].graph if B else None)
    return out


# ----------------------------------------------------------------------------------------------------
# `mesh DIR` with the deformations batched (what jobs.run_batch can hand the eligible items to)


def batch_eligible(path, opts, *, require_cuda: bool = True) -> bool:
    """Whether ``mesh`` of the file ``path`` under ``opts`` can run in a batch.

    A surface file, the plain deformation (``fit=False``), no tet budget, not the simulation set, and (unless
    ``require_cuda`` is off) a CUDA device: on a CPU the one-shape loop on two threads is as fast.
    """
    from .pipeline import VOXEL_SUFFIXES

    return ((not require_cuda or str(opts.device or "").startswith("cuda")) and not opts.fit and not opts.for_sim
            and opts.target_tets is None and Path(path).suffix.lower() not in VOXEL_SUFFIXES)


def _finish_item(path: str, outdir: str, opts, res, wall: float, job: dict) -> dict:
    """Quality report, frame and files of one batched result: the tail of :func:`nvmg_warp.jobs.mesh_job`."""
    from .export.bundle import write_mesh_outputs
    from .jobs import framed_mesh, job_summary
    from .quality import quality_report

    t0 = time.perf_counter()
    mesh, template = res.mesh, res.template
    mesh.validate()
    rep = quality_report(mesh, reference=res.target, template_points=template.mesh.points, seed=opts.seed)
    rep.extra["timings"] = dict(res.timings)
    rep.extra["resolution"] = list(template.grid.resolution)
    info = {"resolution": int(max(template.grid.occupancy.shape))}
    mesh, frame = framed_mesh(mesh, opts)
    report = rep.to_dict()
    wall = wall + time.perf_counter() - t0
    report.update(frame=frame.tolist(), input=str(path), wall_time_s=wall, **info)
    name = Path(path).stem
    files = write_mesh_outputs(mesh, report, outdir, name, formats=opts.formats or ("vtu",), job=job)
    return job_summary(path, name, mesh.tet_count, opts.target_tets, files, report["wall_time_s"], report,
                       batch_size=res.timings.get("batch_size"))


def _finish_job(args) -> tuple[str, object]:
    """Worker wrapper of :func:`_finish_item`: ``("ok", summary)`` or ``("error", message)``."""
    from .errors import NvmgError

    try:
        return "ok", _finish_item(*args)
    except NvmgError as exc:
        return "error", str(exc)
    except Exception as exc:  # noqa: BLE001 - one item's crash must not lose the others
        return "error", f"{type(exc).__name__}: {exc}"


def mesh_files_batch(inputs: Sequence, outdir, opts, *, batch_size: int = 64, workers: int | None = None,
                     progress=None, require_cuda: bool = True) -> tuple[list, list]:
    """``mesh`` of many surface files with the deformations batched, ``batch_size`` shapes a batch.

    Every input must pass :func:`batch_eligible`.  Per batch: each file read
    (:func:`~nvmg_warp.pipeline.load_source`), :func:`mesh_surfaces_batch` (the same meshes as ``mesh_job`` of
    each file under ``opts``), then each mesh's quality report, frame and files as
    :func:`nvmg_warp.jobs.mesh_job` writes them (the same files, up to the wall times in the reports), in
    ``workers`` processes while the next batch meshes.  A batch that
    fails as a whole (a bad template) is redone one file at a time through ``mesh_job``, so one bad file
    fails alone.  Items whose outputs are current are skipped unless ``opts.force``.

    Args:
        inputs: Surface files.
        outdir: Output folder.
        opts: :class:`~nvmg_warp.options.MeshOptions`.
        batch_size: Shapes per batched deformation.
        workers: Worker processes for templates and the per-file reports/exports (``None``: up to 8, one
            core left for this process; 0: everything here).
        progress: Called once per finished item.
        require_cuda: See :func:`batch_eligible` (off: the CPU too, e.g. tests).

    Returns:
        ``(summaries, failures)`` as :func:`nvmg_warp.jobs.run_batch` returns them.
    """
    import os

    from .jobs import _batch_item, job_record, split_done
    from .pipeline import load_source

    outdir = Path(outdir)
    if workers is None:
        workers = max(0, min(8, (os.cpu_count() or 1) - 1))
    for p in map(Path, inputs):
        if not batch_eligible(p, opts, require_cuda=require_cuda):
            raise ConfigError(f"{p}: not a batchable job (surface, --no-fit, no tet budget, CUDA device)")
    summaries, todo = split_done(inputs, outdir, opts, progress)
    failures = []
    pool = _process_pool(workers) if workers > 0 else None
    pending = []

    def collect(item):
        p, out = item
        if isinstance(out, tuple):
            status, value = out
        else:
            try:
                status, value = out.result()
            except Exception as exc:  # noqa: BLE001 - a worker that died (memory, signal): this item fails
                status, value = "error", f"{type(exc).__name__}: {exc}"
        (summaries if status == "ok" else failures).append(
            value if status == "ok" else {"input": str(p), "error": value, "attempts": 1})
        if progress:
            progress()

    for k in range(0, len(todo), max(int(batch_size), 1)):
        chunk = todo[k:k + max(int(batch_size), 1)]
        t0 = time.perf_counter()
        ok, surfaces = [], []
        for p in chunk:
            try:
                src = load_source(p, seed=opts.seed, device=opts.device)
                if src.kind != "surface":
                    raise ConfigError(f"{p}: not a surface")
                ok.append(p)
                surfaces.append(src.surface)
            except Exception as exc:  # noqa: BLE001 - reported with the item
                failures.append({"input": str(p), "error": str(exc), "attempts": 1})
                if progress:
                    progress()
        if not ok:
            continue
        try:
            results = mesh_surfaces_batch(surfaces, resolution=opts.resolution, config=opts.deform,
                                          device=opts.device, seeds=opts.seed, thin_parts=opts.thin_parts,
                                          workers=workers)
        except Exception:  # noqa: BLE001 - one bad shape: each file alone, so it fails alone
            for p in ok:
                pending.append((p, _batch_item(str(p), str(outdir), opts)))
                collect(pending.pop())
            continue
        share = (time.perf_counter() - t0) / len(ok)
        for p, res in zip(ok, results):
            args = (str(p), str(outdir), opts, res, share, job_record(p, opts))
            pending.append((p, pool.submit(_finish_job, args) if pool is not None else _finish_job(args)))
        while pending and (pool is None or len(pending) > 2 * max(int(batch_size), 1)):
            collect(pending.pop(0))
    while pending:
        collect(pending.pop(0))
    summaries.sort(key=lambda s: s["input"])
    return summaries, failures

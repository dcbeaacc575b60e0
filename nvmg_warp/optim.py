"""Physically robust deformation of a voxel template onto a target surface (paper Sec. 3.3, appendix A).

Energy (all lengths in units of the template's cell size, positions centred on the template)::

    E = w_p sum_s (sqrt(||v_s - h(v_s) + k n_s||^2 + eps^2) - eps)          robust projection
      + lambda_a sum_(i,j) ||v_i - v_j||^2                                   edge
      + lambda_b (alpha sum_i ||delta_i - v_i||^2 + beta sum_s ||delta^s_s - v_s||^2)   Laplacian
      + lambda_c sum_(f,g) (1 - cos(n_f, n_g))                               normal consistency
      + w_o sum_t l(det_t)                                                    orientation barrier
      + w_d sum_t (||J_t||_F^2 / (3 det(J_t)^(2/3)) - 1),  J_t = D_s D_m^-1     distortion (AMIPS)

``h`` (the closest points) and ``n ~ N(0, I)`` are held fixed within a step and refreshed at the next.
Each step takes an Adam direction ``d`` and moves by ``alpha d`` with ``alpha <= 1`` the largest step
for which *every* tet's det stays above ``keep_fraction`` x its current value along the whole
segment (exact concave lower bound of the cubic det(alpha), :func:`kernels.barrier.eval_tet_step_bound`),
so no tet ever flips, whatever the weights, the noise or the learning rate.

How the steps run: on a CPU device each step's kernels are split over two threads (Warp's CPU kernels run
single-threaded on the calling thread and release the GIL): half the tets and vertex rows and half the
closest-point queries on a worker into a second gradient buffer, the rest on the main thread, then Adam on
the sum and the step bound of the two tet halves into two slots (:func:`_parallel_step`).  On a CUDA
device every per-step scalar is read from a device table so one step captured in a CUDA graph replays as
every later one (:func:`_scheduled_loop`).  The final float64 det check runs as a float64 Warp kernel.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .config import DeformConfig
from .errors import InvalidMeshError, InvertedTetError
from .kernels import barrier, distortion, projection, smoothness, update
from .mesh import unique_edges  # noqa: F401  (re-exported for benchmarks)

TERMS = ("projection", "edge", "laplacian_volume", "laplacian_surface", "normal", "orientation", "distortion")


@dataclass
class IterLog:
    """Progress of one deformation step (values before the step is applied, except ``step_size``).

    Attributes:
        step: 0-based step index.
        energy: Total energy (cell units).
        terms: Energy of each term (keys of :data:`TERMS`), weighted, cell units.
        max_distance: Largest ``||v_s - h(v_s)||`` over surface vertices [input length units].
        mean_distance: Mean of the same [input length units].
        min_det_ratio: Smallest tet det divided by the template cell det (``cell_size^3``), > 0.
        step_size: Fraction ``alpha`` of the Adam step taken (1 unless the flip-free bound cut it).
        noise_scale: Noise ``k`` used in this step [input length units].
        learning_rate: Adam step size [cells].
        seconds: Wall time since the start of :func:`deform` [s].
    """

    step: int
    energy: float
    terms: dict[str, float]
    max_distance: float
    mean_distance: float
    min_det_ratio: float
    step_size: float
    noise_scale: float
    learning_rate: float
    seconds: float


@dataclass
class DeformResult:
    """Output of :func:`deform`.

    Attributes:
        points: Deformed vertex positions [input length units], shape (V, 3), float64.
        history: One :class:`IterLog` per step.
        min_det_ratio: Smallest final det / ``cell_size^3`` (float64 check on ``points``), > 0.
        gradient_check: ``{term: relative error}`` of the runtime finite-difference check, or None.
        seconds: Wall time [s].
        setup_seconds: Of which building the problem (topology on the host, upload) [s].
        loop_seconds: Of which the ``steps`` optimisation steps, device synchronised [s].
        self_intersections: Self-intersecting surface triangle pairs of ``points``, (k, 2) int64, when the
            quality-kept snap already counted them (else None).
        graph: How the steps ran: ``"cuda-graph"`` (one step captured, replayed), ``"scheduled"`` (the same
            device-scheduled launches, not captured), ``"threads"`` (two CPU threads) or ``"serial"``.
        snap_seconds: Of ``seconds``, the final snap [s].
        check_seconds: Of ``seconds``, reading the points back and the float64 det check [s].
    """

    points: np.ndarray
    history: list[IterLog] = field(default_factory=list)
    min_det_ratio: float = float("nan")
    gradient_check: dict[str, float] | None = None
    seconds: float = 0.0
    setup_seconds: float = 0.0
    loop_seconds: float = 0.0
    self_intersections: np.ndarray | None = None
    graph: str = "serial"
    snap_seconds: float = 0.0
    check_seconds: float = 0.0


# ----------------------------------------------------------------------------------------------------
# topology (numpy, once per template)


def neighbor_csr(edges: np.ndarray, rows: np.ndarray, vertex_count: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR neighbour lists of ``rows`` over undirected ``edges``: (offsets (R+1,), neighbors (nnz,)), int32.

    Each row's neighbours ascend.  One (SIMD) sort of int64 keys ``row * V + neighbour`` instead of a lexsort.
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    n = max(int(vertex_count), 1)
    rows = np.asarray(rows, dtype=np.int64)
    E = len(e)
    if len(rows) == vertex_count and (len(rows) == 0 or (rows[0] == 0 and (np.diff(rows) == 1).all())):
        key = np.zeros(2 * E, dtype=np.int64)  # every vertex is a row: no row mapping
        np.multiply(e[:, 0], n, out=key[:E])
        key[:E] += e[:, 1]
        np.multiply(e[:, 1], n, out=key[E:])
        key[E:] += e[:, 0]
    else:
        src = np.concatenate([e[:, 0], e[:, 1]])
        dst = np.concatenate([e[:, 1], e[:, 0]])
        row_of = np.full(vertex_count, -1, dtype=np.int64)
        row_of[rows] = np.arange(len(rows))
        r = row_of[src]
        keep = r >= 0
        key = r[keep] * n + dst[keep]
    key.sort()
    counts = np.bincount(key // n, minlength=len(rows))
    offsets = np.zeros(len(rows) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return offsets.astype(np.int32), (key % n).astype(np.int32)


def tet_edges(tets: np.ndarray, vertex_count: int | None = None) -> np.ndarray:
    """:func:`nvmg_warp.mesh.unique_edges` (same rows, same order) by one sort of int64 edge keys.

    The keys ``min * V + max`` of the 6 edges of every tet are written column by column into one (6T,)
    array (no (T, 6, 2) temporaries: 460 MB at 128^3), sorted (numpy's SIMD sort) and deduplicated.
    """
    from .mesh import TET_EDGES

    t = np.asarray(tets)
    if len(t) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    n = int(vertex_count) if vertex_count is not None else int(t.max()) + 1
    T = len(t)
    key = np.zeros(6 * T, dtype=np.int64)
    for k, (i, j) in enumerate(TET_EDGES):
        a = t[:, i].astype(np.int64)
        b = t[:, j].astype(np.int64)
        np.multiply(np.minimum(a, b), n, out=key[k * T:(k + 1) * T])
        key[k * T:(k + 1) * T] += np.maximum(a, b)
    key.sort()
    first = np.zeros(len(key), dtype=bool)
    first[0] = True
    np.not_equal(key[1:], key[:-1], out=first[1:])
    key = key[first]
    out = np.zeros((len(key), 2), dtype=np.int64)
    np.floor_divide(key, n, out=out[:, 0])
    np.remainder(key, n, out=out[:, 1])
    return out


def face_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges of triangles, shape (E, 2), int64, ascending (one sort of int64 keys)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    n = int(f.max()) + 1
    key = np.unique(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def adjacent_face_pairs(faces: np.ndarray) -> np.ndarray:
    """Pairs of triangles sharing an edge, shape (P, 2), int64; edges with != 2 faces are skipped."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    fid = np.repeat(np.arange(len(f)), 3)
    n = int(f.max()) + 1
    key = e[:, 0] * n + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, fid = key[order], fid[order]
    _, start, counts = np.unique(key, return_index=True, return_counts=True)
    two = start[counts == 2]
    return np.stack([fid[two], fid[two + 1]], axis=1)


# ----------------------------------------------------------------------------------------------------


def problem_topology(tets: np.ndarray, faces: np.ndarray, surface_vertices: np.ndarray, vertex_count: int) -> tuple:
    """Host topology of one problem: ``(edges, off_v, nb_v, off_s, nb_s, pairs)``.

    Edges of the tets, the vertex CSR over them, the surface-row CSR over the face edges, adjacent face pairs
    (:func:`tet_edges`, :func:`neighbor_csr`, :func:`face_edges`, :func:`adjacent_face_pairs`).  Every array
    is sorted by its lowest vertex / face index, so that of a disjoint union of templates (indices offset)
    is the concatenation of theirs, indices offset (what :class:`nvmg_warp.batch.BatchProblem` builds).
    """
    t, f, s = tets, faces, surface_vertices
    edges = tet_edges(t, vertex_count)
    off_v, nb_v = neighbor_csr(edges, np.arange(vertex_count), vertex_count)
    off_s, nb_s = neighbor_csr(face_edges(f), s, vertex_count) if len(f) else (np.zeros(len(s) + 1, np.int32),
                                                                             np.zeros(0, np.int32))
    pairs = adjacent_face_pairs(f)
    return edges, off_v, nb_v, off_s, nb_s, pairs


_TOPOLOGY_CACHE: dict = {}
#: templates remembered by :func:`_cached_topology` (the close fit's runs of one template come one after another)
_TOPOLOGY_CACHE_SIZE = 1
#: larger templates are not remembered (their topology is hundreds of MB at 128^3)
_TOPOLOGY_CACHE_MAX_TETS = 1_500_000


def _cached_topology(tets: np.ndarray, faces: np.ndarray, surface_vertices: np.ndarray, vertex_count: int) -> tuple:
    """:func:`problem_topology`, remembered for the last template.

    The close fit deforms one template 4-10 times in a row (main run, QEF stage, least-squares rounds, re-runs).
    Keyed by the arrays' contents (CRC-32, shape, dtype), so a changed template is never served another's
    topology; the cached arrays are only read (uploaded to the device).
    """
    import zlib

    if len(tets) > _TOPOLOGY_CACHE_MAX_TETS:
        return problem_topology(tets, faces, surface_vertices, vertex_count)
    arrs = [np.ascontiguousarray(a) for a in (tets, faces, surface_vertices)]
    key = (int(vertex_count),) + tuple((a.shape, a.dtype.str, zlib.crc32(a.view(np.uint8))) for a in arrs)
    hit = _TOPOLOGY_CACHE.get(key)
    if hit is None:
        hit = problem_topology(tets, faces, surface_vertices, vertex_count)
        if len(_TOPOLOGY_CACHE) >= _TOPOLOGY_CACHE_SIZE:
            _TOPOLOGY_CACHE.pop(next(iter(_TOPOLOGY_CACHE)))
        _TOPOLOGY_CACHE[key] = hit
    return hit


class DeformProblem:
    """Warp arrays of one template and the energy/gradient evaluation (topology uploaded once).

    Args:
        points: Template vertex positions [m], shape (V, 3), float.
        tets: Tets, shape (T, 4), integer, all ``det > 0``.
        surface_faces: Outward surface triangles, shape (F, 3), integer.
        surface_vertices: Vertices carrying the data term, shape (S,), integer.
        cell_size: Template cell size [m] (length unit of the optimisation).
        config: Weights and schedule.
        device: Warp device.
    """

    def __init__(self, points, tets, surface_faces, surface_vertices, cell_size: float, config: DeformConfig,
                 device=None):
        wp.init()
        self.device = wp.get_device(device)
        self.config = config
        p = np.asarray(points, dtype=np.float64)
        t = np.asarray(tets, dtype=np.int64)
        f = np.asarray(surface_faces, dtype=np.int64)
        s = np.asarray(surface_vertices, dtype=np.int64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InvalidMeshError(f"points: expected (V, 3), got {p.shape}")
        if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
            raise InvalidMeshError(f"tets: expected (T, 4) with T > 0, got {t.shape}")
        if not (cell_size > 0 and math.isfinite(cell_size)):
            raise InvalidMeshError(f"cell_size must be > 0, got {cell_size}")
        self.cell_size = float(cell_size)
        self.center = 0.5 * (p.min(axis=0) + p.max(axis=0))
        self.extent = float(np.max(p.max(axis=0) - p.min(axis=0))) / self.cell_size  # cells
        x = (p - self.center) / self.cell_size
        if t.min() < 0 or t.max() >= len(p):
            raise InvalidMeshError(f"tets: vertex indices must be in [0, {len(p)}), got [{t.min()}, {t.max()}]")
        self._build(x, t, f, s, config)

    def _build(self, x: np.ndarray, t: np.ndarray, f: np.ndarray, s: np.ndarray, config: DeformConfig,
               topology: tuple | None = None) -> None:
        """Upload the topology and state of positions ``x`` [cells] (float64 (V, 3)); checks every det > 0.

        Shared with :class:`nvmg_warp.batch.BatchProblem`, which passes the concatenation of many templates
        and their ``topology`` (:func:`problem_topology` of each, concatenated: the same arrays).
        """
        p = x
        self.tets = wp.array(np.ascontiguousarray(t, dtype=np.int32), dtype=wp.int32, device=self.device)
        d0 = self.dets64(x)
        if not (d0 > 0).all():
            bad = np.flatnonzero(~(d0 > 0))
            raise InvertedTetError(f"template has {bad.size} non-positive tets (first {int(bad[0])})", indices=bad)
        self.vertex_count, self.tet_count = len(p), len(t)
        self.surface_vertices_np = s
        edges, off_v, nb_v, off_s, nb_s, pairs = topology if topology is not None else _cached_topology(t, f, s, len(p))
        dev = self.device
        i32 = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=wp.int32, device=dev)  # noqa: E731
        i32_2d = lambda a: wp.array(  # noqa: E731
            np.ascontiguousarray(a, dtype=np.int32).reshape(-1, a.shape[1] if a.ndim == 2 else 1),
            dtype=wp.int32, device=dev)
        self.edges = i32_2d(edges)
        self.faces = i32_2d(f.reshape(-1, 3))
        self.pairs = i32_2d(pairs.reshape(-1, 2))
        self.rows_v = i32(np.arange(len(p)))
        self.off_v, self.nb_v = i32(off_v), i32(nb_v)
        self.rows_s, self.off_s, self.nb_s = i32(s), i32(off_s), i32(nb_s)
        self.surface_vertices = i32(s)
        self.query_ids = i32(np.arange(len(s)))  # the relaxed queries are indexed by surface row
        # state
        self.x = wp.array(x.astype(np.float32), dtype=wp.vec3, device=dev)
        self.x_trial = wp.zeros_like(self.x)
        self.grad = wp.zeros_like(self.x)
        self.direction = wp.zeros_like(self.x)
        self.m = wp.zeros_like(self.x)
        self.v = wp.zeros_like(self.x)
        self.targets = wp.zeros(len(s), dtype=wp.vec3, device=dev)
        self.queries = wp.zeros(len(s), dtype=wp.vec3, device=dev)
        self.relaxation_weights = wp.ones(len(s), dtype=float, device=dev)
        self.noise = wp.zeros(len(s), dtype=wp.vec3, device=dev)
        self.alpha = wp.zeros(2, dtype=float, device=dev)  # two slots: the step bound of two tet blocks
        self.vertex_alpha = wp.zeros(len(p), dtype=float, device=dev)
        self.snap_direction = wp.zeros_like(self.x)
        self.minus_one = wp.full(1, -1.0, dtype=float, device=dev)
        self.det = wp.zeros(len(t), dtype=float, device=dev)
        self.e = {
            "projection": wp.zeros(len(s), dtype=float, device=dev),
            "edge": wp.zeros(len(edges), dtype=float, device=dev),
            "edge_rows": wp.zeros(len(p), dtype=float, device=dev),  # per-vertex halves (fused kernel)
            "laplacian_volume": wp.zeros(len(p), dtype=float, device=dev),
            "laplacian_surface": wp.zeros(len(s), dtype=float, device=dev),
            "normal": wp.zeros(len(pairs), dtype=float, device=dev),
            "orientation": wp.zeros(len(t), dtype=float, device=dev),
            "distortion": wp.zeros(len(t), dtype=float, device=dev),
        }
        self.rest_inverse = wp.zeros(len(t), dtype=wp.mat33, device=dev)  # D_m^-1 of the template, once
        distortion.launch_tet_rest_inverse(self.x, self.tets, self.rest_inverse)
        self.v0 = config.barrier_v0_ratio  # the template's cell det is 1 in cell units; scheduled by deform()
        self.weight_projection = config.weight_projection
        self.noise_k = 0.0

    def dets64(self, points: np.ndarray, center=(0.0, 0.0, 0.0), scale: float = 1.0) -> np.ndarray:
        """Float64 det of every tet at ``(points - center) / scale`` ((V, 3) float64), shape (T,), on the device.

        A Warp float64 kernel (one pass, no (T, 3) temporaries); the same float64 operations as
        :func:`_dets64` on ``(points - center) / scale``.
        """
        p = wp.array(np.ascontiguousarray(points, dtype=np.float64), dtype=wp.vec3d, device=self.device)
        out = wp.empty(self.tets.shape[0], dtype=wp.float64, device=self.device)
        barrier.launch_tet_det64(p, self.tets, center, scale, out)
        return out.numpy()

    # -- frames -------------------------------------------------------------------------------------
    def to_world(self, x_local: np.ndarray) -> np.ndarray:
        """Cell-unit centred coordinates -> input frame (float64)."""
        return np.asarray(x_local, dtype=np.float64) * self.cell_size + self.center

    def to_local(self, x_world: np.ndarray) -> np.ndarray:
        """Input frame -> cell-unit centred coordinates (float64)."""
        return (np.asarray(x_world, dtype=np.float64) - self.center) / self.cell_size

    def points_world(self) -> np.ndarray:
        """Current vertex positions in the input frame, shape (V, 3), float64."""
        return self.to_world(self.x.numpy())

    def surface_points_world(self) -> np.ndarray:
        """Current surface vertex positions in the input frame, shape (S, 3), float64."""
        return self.to_world(self.x.numpy()[self.surface_vertices_np])

    def set_targets(self, targets_world: np.ndarray) -> None:
        """Upload the closest points ``h(v_s)`` [input frame], shape (S, 3)."""
        self.targets.assign(self.to_local(targets_world).astype(np.float32))

    def draw_noise(self, seed: int, k_cells: float) -> None:
        """Draw ``n ~ N(0, I)`` (shape (S, 3)) on the device from stream ``seed``; scale ``k`` [cells]."""
        if k_cells > 0 and self.noise.shape[0]:
            projection.launch_gaussian_noise(seed, self.noise)
        elif self.noise.shape[0]:
            self.noise.zero_()
        self.noise_k = float(k_cells)

    def set_noise(self, noise: np.ndarray, k_cells: float) -> None:
        """Upload ``n ~ N(0, I)`` (shape (S, 3)) and its scale ``k`` [cells]."""
        self.noise.assign(np.asarray(noise, dtype=np.float32))
        self.noise_k = float(k_cells)

    # -- energy -------------------------------------------------------------------------------------
    def evaluate(self, x: wp.array, *, grad: bool, energy: bool = True) -> dict[str, float] | None:
        """Evaluate every term at ``x`` (per-element energies into ``self.e``); gradient into ``self.grad``.

        Args:
            x: Positions [cells], shape (vertex_count,), wp.vec3.
            grad: Overwrite ``self.grad`` with the total gradient.
            energy: Sum the per-element energies on the host (a plain Adam step does not need them).

        Returns:
            ``{term: weighted energy}`` (float64 sums of the float32 per-element energies), or None
            when ``energy`` is False.
        """
        c = self.config
        g = self.grad if grad else None
        if grad:
            self.grad.zero_()
        projection.launch_projection_energy_grad(x, self.surface_vertices, self.targets, self.noise, self.noise_k,
                                                 c.projection_eps, self.weight_projection, self.e["projection"], g)
        if grad:  # volume Laplacian + edge term in one pass over the vertex CSR
            smoothness.launch_laplacian_edge_energy_grad(x, self.off_v, self.nb_v,
                                                         c.weight_laplacian * c.laplacian_alpha,
                                                         c.weight_edge, self.e["laplacian_volume"],
                                                         self.e["edge_rows"], g)
        else:
            smoothness.launch_edge_energy_grad(x, self.edges, c.weight_edge, self.e["edge"], g)
            smoothness.launch_laplacian_energy_grad(x, self.rows_v, self.off_v, self.nb_v,
                                                    c.weight_laplacian * c.laplacian_alpha,
                                                    self.e["laplacian_volume"], g)
        smoothness.launch_laplacian_energy_grad(x, self.rows_s, self.off_s, self.nb_s,
                                                c.weight_laplacian * c.laplacian_beta, self.e["laplacian_surface"], g)
        smoothness.launch_normal_energy_grad(x, self.faces, self.pairs, c.weight_normal, self.e["normal"], g)
        if grad:  # both per-tet terms in one pass
            distortion.launch_tet_barrier_distortion_energy_grad(
                x, self.tets, self.rest_inverse, self.v0, c.weight_orientation, c.weight_distortion,
                self.e["orientation"], self.e["distortion"], self.grad)
        else:
            barrier.launch_tet_barrier_energy(x, self.tets, self.v0, c.weight_orientation, self.e["orientation"])
            distortion.launch_tet_distortion_energy_grad(x, self.tets, self.rest_inverse, c.weight_distortion,
                                                         self.e["distortion"])
        if not energy:
            return None
        out = {k: _sum(self.e[k]) for k in TERMS}
        if grad:
            out["edge"] = _sum(self.e["edge_rows"])
        return out

    def min_det(self, x: wp.array) -> float:
        """Smallest tet det at ``x`` [cells^3]."""
        barrier.launch_tet_det(x, self.tets, self.det)
        return float(np.min(self.det.numpy()))

    def flip_free_step(self, direction: wp.array, alpha_max: float = 1.0, *, sync: bool = True) -> float:
        """Move ``self.x`` by ``alpha direction``, ``alpha <= alpha_max`` the exact flip-free bound; return alpha.

        With ``sync=False`` alpha stays on the device (``self.alpha``) and NaN is returned: reading it back
        would stall a GPU once per step.
        """
        if self.config.flip_guard:
            barrier.launch_tet_step_bound(self.x, direction, self.tets, self.config.keep_fraction, alpha_max,
                                          self.alpha, det_floor=self.config.min_det_ratio)
        else:
            self.alpha.fill_(float(alpha_max))
        return self._apply_step(direction, sync)

    def _apply_step(self, direction: wp.array, sync: bool) -> float:
        """``x <- x + min(alpha[0], alpha[1]) direction`` (the bound already in ``self.alpha``)."""
        update.launch_axpy_min2(self.x, direction, self.alpha, self.x_trial)
        self.x, self.x_trial = self.x_trial, self.x
        return float(self.alpha.numpy().min()) if sync else float("nan")

    # -- two CPU threads ----------------------------------------------------------------------------
    def split_blocks(self, tet_fraction: float) -> None:
        """Prepare two blocks of the per-tet and per-vertex work for :meth:`block_terms` / :meth:`block_bound`.

        Block 0 holds the first ``tet_fraction`` of the tets and of the vertex rows, block 1 the rest;
        each block's kernels run on their own CPU thread into their own gradient buffer (Warp's CPU
        kernels run on the calling thread and release the GIL), so the two never write the same memory.
        """
        T, V, S = self.tet_count, self.vertex_count, len(self.surface_vertices_np)
        kt = min(max(int(round(T * tet_fraction)), 0), T)
        kv = min(max(int(round(V * tet_fraction)), 0), V)
        ks = S // 2
        self.grad2 = wp.zeros_like(self.x)
        self._tet_views = [(self.tets[a:b], self.rest_inverse[a:b], self.e["orientation"][a:b],
                            self.e["distortion"][a:b]) for a, b in ((0, kt), (kt, T))]
        self._row_blocks = [(0, kv), (kv, V)]
        self._surface_blocks = [(self.surface_vertices[a:b], self.query_ids[a:b], self.targets[a:b])
                                for a, b in ((0, ks), (ks, S))]

    def block_terms(self, x: wp.array, block: int, grad_out: wp.array) -> None:
        """Barrier + distortion of one tet block and edge + volume Laplacian of one row block into ``grad_out``."""
        c = self.config
        tets, rinv, e_o, e_d = self._tet_views[block]
        if tets.shape[0]:
            distortion.launch_tet_barrier_distortion_energy_grad(x, tets, rinv, self.v0, c.weight_orientation,
                                                                 c.weight_distortion, e_o, e_d, grad_out)
        smoothness.launch_laplacian_edge_energy_grad(x, self.off_v, self.nb_v, c.weight_laplacian * c.laplacian_alpha,
                                                     c.weight_edge, self.e["laplacian_volume"], self.e["edge_rows"],
                                                     grad_out, rows=self._row_blocks[block])

    def surface_terms(self, x: wp.array, grad_out: wp.array, *, projection_term: bool = True) -> None:
        """Projection (optional), surface Laplacian and normal consistency into ``grad_out``."""
        c = self.config
        if projection_term:
            self.projection_term(x, grad_out)
        smoothness.launch_laplacian_energy_grad(x, self.rows_s, self.off_s, self.nb_s,
                                                c.weight_laplacian * c.laplacian_beta, self.e["laplacian_surface"],
                                                grad_out)
        smoothness.launch_normal_energy_grad(x, self.faces, self.pairs, c.weight_normal, self.e["normal"], grad_out)

    def projection_term(self, x: wp.array, grad_out: wp.array) -> None:
        """The data term (current targets and noise) into ``grad_out``."""
        c = self.config
        projection.launch_projection_energy_grad(x, self.surface_vertices, self.targets, self.noise, self.noise_k,
                                                 c.projection_eps, self.weight_projection, self.e["projection"],
                                                 grad_out)

    def block_bound(self, direction: wp.array, block: int) -> None:
        """Flip-free bound of one tet block into ``self.alpha[block]`` (``self.alpha`` filled with 1 first)."""
        tets = self._tet_views[block][0]
        barrier.launch_tet_step_bound(self.x, direction, tets, self.config.keep_fraction, 1.0, self.alpha,
                                      det_floor=self.config.min_det_ratio, slot=block, fill=False)

    def energy_terms(self) -> dict[str, float]:
        """``{term: weighted energy}`` of the per-element energies of the last gradient pass."""
        out = {k: _sum(self.e[k]) for k in TERMS}
        out["edge"] = _sum(self.e["edge_rows"])
        return out


    def snap(self, direction: wp.array, *, rounds: int = 1) -> float:
        """Move ``self.x`` toward ``self.x + direction`` in ``rounds`` guarded steps with per-vertex fractions.

        Each round scales every vertex's move by the smallest bound of its tets (so one badly placed
        tet holds back only its own vertices), then applies the scaled move through the exact global
        flip-free bound (:meth:`flip_free_step`), which keeps the no-flip guarantee; the remaining
        move is retried in the next round.  Returns the global fraction of the last round.
        """
        c = self.config
        alpha = 1.0
        for _ in range(max(int(rounds), 1)):
            if c.flip_guard:
                barrier.launch_tet_step_bound_vertex(self.x, direction, self.tets, c.keep_fraction, 1.0,
                                                     self.vertex_alpha, det_floor=c.min_det_ratio)
                update.launch_scale_rows(direction, self.vertex_alpha, self.x_trial)
                wp.copy(self.snap_direction, self.x_trial)
            else:
                wp.copy(self.snap_direction, direction)
            x_before = wp.clone(self.x)
            alpha = self.flip_free_step(self.snap_direction)
            # remaining move: direction -= (x_after - x_before)
            update.launch_axpy(self.x, x_before, self.minus_one, self.x_trial)
            update.launch_axpy(direction, self.x_trial, self.minus_one, direction)
        return alpha


def _tet_quality(x: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Aspect ratio ``h_max / (2 sqrt(6) r_in)`` and smallest dihedral angle [deg] of each tet, float64.

    The same measures as :func:`nvmg_warp.quality.tet_aspect_ratio` / ``dihedral_angles`` (positive tets),
    sharing the face normals: the quality-kept snap evaluates them every round.
    """
    from .mesh import TET_EDGES, TET_FACES

    fv = x[tets[:, TET_FACES]]  # (T, 4, 3, 3)
    n = np.cross(fv[:, :, 1] - fv[:, :, 0], fv[:, :, 2] - fv[:, :, 0])  # outward, |n| = 2 area
    nn = np.linalg.norm(n, axis=2)
    a = x[tets[:, 0]]
    vol = np.abs(np.einsum("ij,ij->i", x[tets[:, 1]] - a, np.cross(x[tets[:, 2]] - a, x[tets[:, 3]] - a))) / 6.0
    e = x[tets[:, TET_EDGES[:, 1]]] - x[tets[:, TET_EDGES[:, 0]]]
    hmax = np.sqrt(np.einsum("tij,tij->ti", e, e).max(axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        rin = 3.0 * vol / (0.5 * nn.sum(axis=1))
        ar = np.where(rin > 0, hmax / (2.0 * np.sqrt(6.0) * rin), np.inf)
        u = n / nn[:, :, None]
    # the dihedral at the edge shared by faces k and m is acos(-u_k . u_m); the smallest angle is the largest cos
    cmax = np.full(len(tets), -1.0)
    for k in range(4):
        for m in range(k + 1, 4):
            cmax = np.maximum(cmax, -np.einsum("ij,ij->i", u[:, k], u[:, m]))
    return ar, np.degrees(np.arccos(np.clip(cmax, -1.0, 1.0)))


class _TetQuality:
    """:func:`_tet_quality` of fixed tets as a Warp kernel (``kernels.tetquality``).

    Called with the optimiser's float32 positions: ``(aspect ratio, smallest dihedral [deg])`` float64, as
    :func:`_tet_quality` of their float64 copy (to round-off).
    """

    def __init__(self, tets: np.ndarray, device):
        from .kernels.tetquality import launch_tet_quality

        self._launch = launch_tet_quality
        self.tets = wp.array(np.asarray(tets, dtype=np.int32).reshape(-1, 4), dtype=wp.vec4i, device=device)
        self.aspect = wp.empty(len(tets), dtype=wp.float64, device=device)
        self.min_cos = wp.empty(len(tets), dtype=wp.float64, device=device)

    def __call__(self, x: wp.array) -> tuple[np.ndarray, np.ndarray]:
        if self.tets.shape[0] == 0:
            return np.zeros(0), np.zeros(0)
        self._launch(x, self.tets, self.aspect, self.min_cos)
        c = self.min_cos.numpy()
        with np.errstate(invalid="ignore"):
            dh = np.where(c > 1.5, np.nan, np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
        return self.aspect.numpy().copy(), dh  # (a copy: on a CPU .numpy() is a view of the reused buffer)


def _quality_snap(prob: DeformProblem, dloc: np.ndarray, tets: np.ndarray, faces: np.ndarray,
                  cfg: DeformConfig) -> None:
    """Final snap that keeps the tet quality: vertices of tets it would spoil move less.

    Every round restarts from the pre-snap state and runs the guarded snap (:meth:`DeformProblem.snap`,
    exactly flip-free) with each vertex's move scaled by its factor; the factors of the vertices of
    tets above ``snap_max_aspect`` / below ``snap_min_dihedral`` (unless already so before the snap)
    are halved for the next round; after ``snap_iterations`` rounds the vertices of the tets around the
    remaining ones are held back entirely, a ring more per round.  Once every tet passes, the vertices
    of surface triangles the snap made self-intersect are held back too, and the checks repeat.  If
    after ``snap_iterations + 6`` rounds some check still fails, the pre-snap state is kept: no tet
    ends above ``max(snap_max_aspect, its pre-snap ratio)`` nor below ``min(snap_min_dihedral, its
    pre-snap angle)``.  Only surface vertices move, so only the tets touching the surface are measured.
    """
    from .quality import self_intersections

    prob.final_self_intersections = None
    x_pre = prob.x.numpy().copy()
    moving = np.zeros(len(x_pre), dtype=bool)
    moving[prob.surface_vertices_np] = True
    t = tets[moving[tets].any(axis=1)]
    quality = _TetQuality(t, prob.device)
    ar0, dh0 = quality(prob.x)
    scale = np.ones(len(x_pre), dtype=np.float32)
    rounds = max(int(cfg.snap_iterations), 1)

    def run(sc):
        prob.x.assign(x_pre)
        prob.direction.assign(dloc * sc[:, None])
        prob.snap(prob.direction, rounds=cfg.snap_rounds)
        return prob.x.numpy().astype(np.float64)

    si0 = None  # self-intersections before the snap, counted only if the snap leaves some
    ok = False
    for it in range(rounds + 6):
        x = run(scale)
        ar, dh = quality(prob.x)
        bad = ((ar > cfg.snap_max_aspect) & (ar > ar0)) | ((dh < cfg.snap_min_dihedral) & (dh < dh0))
        if bad.any():
            verts = np.unique(t[bad])
            if it < rounds:
                scale[verts] *= 0.5
            else:  # then hold back whole tets around what is still spoiled, growing by a ring per round
                scale[np.unique(t[np.isin(t, verts).any(axis=1)])] = 0.0
            continue
        if cfg.snap_self_intersections:
            # counted in the input frame, as the mesh is reported: touching triangles (exactly coplanar after
            # the snap) are decided by round-off, which differs between frames
            si = self_intersections(prob.to_world(x), faces)
            if len(si):
                if si0 is None:
                    si0 = len(self_intersections(prob.to_world(x_pre), faces))
                if len(si) > si0:
                    scale[np.unique(faces[si.ravel()])] = 0.0
                    continue
            prob.final_self_intersections = si
        ok = True
        break
    if not ok:  # never worse than not snapping: keep the pre-snap state unless every check passed
        prob.x.assign(x_pre)


#: Below this many tets ``deform(threads=None)`` runs one thread (16^3 bunny, 3.4k tets: 2.5 ms a step on two
#: threads vs 2.1 on one, loaded machine).
_MIN_TETS_FOR_THREADS = 10_000

_POOL_LOCK = threading.Lock()
_POOL = None


def _worker_pool():
    """One long-lived worker thread for the second half of each step's CPU kernels."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            from concurrent.futures import ThreadPoolExecutor

            _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="nvmg-deform")
        return _POOL


def _deform_threads(threads: int | None) -> int:
    """Threads of the CPU step loop: the argument, else ``NVMG_DEFORM_THREADS``, else 2.

    2 whatever the core count: the two-thread split sums the gradient in another float32 order than one
    thread, so a fixed default keeps the output the same on every machine (on one core the threads
    interleave at a small cost).
    """
    if threads is None:
        from ._env import env_int

        threads = env_int("NVMG_DEFORM_THREADS", minimum=0, meaning=" (threads; 0 or 1: the plain loop)")
        if threads is None:
            threads = 2
    return 2 if int(threads) >= 2 else 1


def _splittable_targets(closest_point) -> bool:
    """Whether ``device_targets`` answers any block of rows alone (the plain BVH: one query per row)."""
    from .closest import SurfaceClosestPoint

    return type(closest_point) is SurfaceClosestPoint


def _join(fut, fn, *args) -> None:
    """Wait for the worker's half; if it has not started yet (a loaded machine), run it here instead."""
    if fut.cancel():
        fn(*args)
    else:
        fut.result()


def _parallel_step(prob: DeformProblem, cfg: DeformConfig, closest_point, step: int, first_step: int, seed: int,
                   on_device: bool, split_targets: bool, log: bool):
    """One optimisation step with its CPU kernels over two threads (same maths as the serial loop).

    Worker: (half the closest-point queries), barrier + distortion of tet block 0 and edge + volume
    Laplacian of row block 0 into ``grad2``.  Main: the other half, the noise, block 1, the surface terms into
    ``grad``; then the projection (needs every target), Adam on ``grad + grad2``, and the exact flip-free
    bound of the two tet blocks, again one per thread, into two slots whose minimum is the step.
    """
    S = len(prob.surface_vertices_np)
    pool = _worker_pool()
    hinted = step > first_step
    if cfg.relaxation > 0 and S:
        projection.launch_relaxed_queries(prob.x, prob.surface_vertices, prob.off_s, prob.nb_s, cfg.relaxation,
                                          prob.relaxation_weights, prob.queries)
        q_points, q_block = prob.queries, 1
    else:
        q_points, q_block = prob.x, 0
    x = prob.x
    prob.v0 = cfg.barrier_v0_ratio_at(step)
    prob.weight_projection = cfg.weight_projection_at(step)

    def targets_block(b):
        blk = prob._surface_blocks[b]
        if blk[2].shape[0]:
            closest_point.device_targets(q_points, blk[q_block], prob.cell_size, prob.center, blk[2], hinted=hinted)

    def work():
        if split_targets:
            targets_block(0)
        prob.grad2.zero_()
        prob.block_terms(x, 0, prob.grad2)

    fut = pool.submit(work)
    try:
        if split_targets:
            targets_block(1)
        elif on_device:
            q_ids = prob.query_ids if q_block else prob.surface_vertices
            closest_point.device_targets(q_points, q_ids, prob.cell_size, prob.center, prob.targets, hinted=hinted)
        else:
            _host_targets(prob, closest_point, relaxed=cfg.relaxation > 0 and S > 0)
        k_cells = cfg.noise_scale(step) * prob.extent
        prob.draw_noise(_step_seed(seed, step), k_cells)
        prob.grad.zero_()
        prob.block_terms(x, 1, prob.grad)
        prob.surface_terms(x, prob.grad, projection_term=False)
    finally:
        _join(fut, work)
    prob.projection_term(x, prob.grad)
    lr = cfg.learning_rate_at(step)
    update.launch_adam_direction_sum(prob.grad, prob.grad2, step - first_step + 1, lr, prob.m, prob.v,
                                     prob.direction)
    terms = prob.energy_terms() if log else None
    min_det = xs = h = None
    if log:
        min_det = prob.min_det(prob.x)
        xs = prob.surface_points_world()
        h = prob.to_world(prob.targets.numpy())
    prob.alpha.fill_(1.0)
    if cfg.flip_guard:
        fut = pool.submit(prob.block_bound, prob.direction, 0)
        try:
            prob.block_bound(prob.direction, 1)
        finally:
            _join(fut, prob.block_bound, prob.direction, 0)
    alpha = prob._apply_step(prob.direction, log)
    return alpha, terms, k_cells, lr, min_det, xs, h


#: Columns of the device-side schedule of :func:`_scheduled_loop`.
_SCHED_W_PROJ, _SCHED_NOISE, _SCHED_V0, _SCHED_LR, _SCHED_BIAS1, _SCHED_BIAS2 = range(6)
_ADAM_BETA1, _ADAM_BETA2 = 0.9, 0.999


def _scheduled_loop(prob: DeformProblem, cfg: DeformConfig, closest_point, first_step: int, seed: int, *,
                    capture: bool) -> str:
    """Steps ``first_step .. steps - 1`` with every per-step scalar read from a device schedule.

    Row ``i`` of a (n, 6) float32 table holds step ``first_step + i``'s data weight, noise scale [cells],
    barrier threshold, Adam step size and bias corrections (the values the plain loop passes as launch
    arguments, so the results are the same bit for bit); a (n,) int32 table its noise seed; a device
    counter, advanced by the step's last kernel, picks the row.  The x/x_trial swap becomes a device copy
    so every step launches the same arrays.  With ``capture`` (CUDA) the first step runs directly (its
    closest-point search is not warm-started), the second is captured once in a CUDA graph and replayed
    for every later step; if capturing fails (a target source that reads back to the host) the steps run
    directly.  Returns the mode, ``"cuda-graph"`` or ``"scheduled"``.
    """
    c = cfg
    steps = list(range(first_step, cfg.steps))
    table = np.zeros((len(steps), 6), dtype=np.float32)
    seeds = np.zeros(len(steps), dtype=np.int32)
    for i, step in enumerate(steps):
        j = step - first_step + 1
        table[i] = (cfg.weight_projection_at(step), cfg.noise_scale(step) * prob.extent, cfg.barrier_v0_ratio_at(step),
                    cfg.learning_rate_at(step), 1.0 - _ADAM_BETA1**j, 1.0 - _ADAM_BETA2**j)
        seeds[i] = _step_seed(seed, step) & 0x7FFFFFFF
    dev = prob.device
    sched = wp.array(table, dtype=float, device=dev)
    sched_seeds = wp.array(seeds, dtype=wp.int32, device=dev)
    counter = wp.zeros(1, dtype=wp.int32, device=dev)
    S = len(prob.surface_vertices_np)
    prob.noise_k = float("nan")  # the schedule holds it
    relax = cfg.relaxation > 0 and S > 0
    q_points, q_ids = (prob.queries, prob.query_ids) if relax else (prob.x, prob.surface_vertices)

    def one_step(hinted: bool) -> None:
        x = prob.x
        if relax:
            projection.launch_relaxed_queries(x, prob.surface_vertices, prob.off_s, prob.nb_s, cfg.relaxation,
                                              prob.relaxation_weights, prob.queries)
        closest_point.device_targets(q_points, q_ids, prob.cell_size, prob.center, prob.targets, hinted=hinted)
        prob.grad.zero_()
        if S:
            wp.launch(projection.eval_gaussian_noise_sched, dim=S, inputs=[sched_seeds, counter], outputs=[prob.noise],
                      device=dev)
            wp.launch(projection.eval_projection_energy_grad_sched, dim=S,
                      inputs=[x, prob.surface_vertices, prob.targets, prob.noise, sched, counter, _SCHED_W_PROJ,
                              _SCHED_NOISE, float(c.projection_eps)],
                      outputs=[prob.e["projection"], prob.grad], device=dev)
        scheduled_terms_and_direction(prob, x, sched, counter, c, dev)
        if c.flip_guard:
            barrier.launch_tet_step_bound(x, prob.direction, prob.tets, c.keep_fraction, 1.0, prob.alpha,
                                          det_floor=c.min_det_ratio)
        else:
            prob.alpha.fill_(1.0)
        update.launch_axpy_min2(x, prob.direction, prob.alpha, prob.x_trial)
        wp.copy(x, prob.x_trial)
        wp.launch(update.eval_advance_step, dim=1, inputs=[], outputs=[counter], device=dev)

    return run_scheduled_steps(one_step, len(steps), capture=capture, device=dev)


def run_scheduled_steps(one_step, count: int, *, capture: bool, device) -> str:
    """Run ``count`` device-scheduled steps (one shape's or a batch's).

    ``one_step(False)`` first (it may compile and set up), then the rest replayed from one CUDA-graph capture
    when ``capture`` (else, or if capture fails, launched directly).  Returns ``"cuda-graph"`` or ``"scheduled"``.
    """
    if count <= 0:
        return "scheduled"
    one_step(False)
    rest = count - 1
    if not capture or rest == 0:
        for _ in range(rest):
            one_step(True)
        return "scheduled"
    try:
        with wp.ScopedCapture(device=device) as cap:
            one_step(True)
    except Exception:  # a launch that cannot be captured (host work in the targets): run the steps directly
        wp.synchronize_device(device)
        for _ in range(rest):
            one_step(True)
        return "scheduled"
    for _ in range(rest):
        wp.capture_launch(cap.graph)
    return "cuda-graph"


def scheduled_terms_and_direction(prob, x, sched, counter, c, dev) -> None:
    """The device-scheduled step's shared middle, for one shape or a concatenated batch.

    Smoothness, surface terms, barrier + distortion into ``prob.grad``, then the Adam direction into
    ``prob.direction``.
    """
    smoothness.launch_laplacian_edge_energy_grad(x, prob.off_v, prob.nb_v, c.weight_laplacian * c.laplacian_alpha,
                                                 c.weight_edge, prob.e["laplacian_volume"], prob.e["edge_rows"],
                                                 prob.grad)
    prob.surface_terms(x, prob.grad, projection_term=False)
    wp.launch(distortion.eval_tet_barrier_distortion_energy_grad_sched, dim=prob.tet_count,
              inputs=[x, prob.tets, prob.rest_inverse, sched, counter, _SCHED_V0, float(c.weight_orientation),
                      float(c.weight_distortion)],
              outputs=[prob.e["orientation"], prob.e["distortion"], prob.grad], device=dev)
    wp.launch(update.eval_adam_direction_sched, dim=prob.vertex_count,
              inputs=[prob.grad, sched, counter, _SCHED_LR, _SCHED_BIAS1, _SCHED_BIAS2, _ADAM_BETA1, _ADAM_BETA2,
                      1e-8],
              outputs=[prob.m, prob.v, prob.direction], device=dev)


def _host_targets(prob, closest_point, *, relaxed: bool) -> None:
    """Targets from a host ``closest_point`` callable: of the relaxed query points, else of the surface vertices."""
    queries = prob.to_world(prob.queries.numpy()) if relaxed else prob.surface_points_world()
    prob.set_targets(np.asarray(closest_point(queries), dtype=np.float64))


def _report(history, callback, step, terms, xs, h, min_det, alpha, noise, lr, t_start) -> None:
    """Append one step's :class:`IterLog` (surface points ``xs`` vs targets ``h``, (S,3) [m]) and call back."""
    dist = np.linalg.norm(xs - h, axis=1)
    log = IterLog(step=step, energy=float(sum(terms.values())), terms=terms,
                  max_distance=float(dist.max()) if len(dist) else 0.0,
                  mean_distance=float(dist.mean()) if len(dist) else 0.0,
                  min_det_ratio=min_det, step_size=alpha, noise_scale=noise, learning_rate=lr,
                  seconds=time.perf_counter() - t_start)
    history.append(log)
    callback(log)


def _step_seed(seed: int, step: int) -> int:
    """Noise stream of one step: distinct per (seed, step), reproducible, int32."""
    return (int(seed) * 1_000_003 + int(step) * 7919 + 12345) % 2_147_483_647


def _sum(a: wp.array) -> float:
    if a.shape[0] == 0:
        return 0.0
    if a.device.is_cpu:
        return float(np.sum(a.numpy(), dtype=np.float64))
    return float(wp.utils.array_sum(a))


def _dets64(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    a = x[t[:, 0]]
    return np.einsum("ij,ij->i", x[t[:, 1]] - a, np.cross(x[t[:, 2]] - a, x[t[:, 3]] - a))


def _template_arrays(template):
    mesh = template.mesh
    return mesh.points, mesh.tets, template.surface_faces, template.surface_vertices, float(template.cell_size)


_ONLY = {
    "projection": {"weight_projection"},
    "edge": {"weight_edge"},
    "laplacian_volume": {"weight_laplacian", "laplacian_alpha"},
    "laplacian_surface": {"weight_laplacian", "laplacian_beta"},
    "normal": {"weight_normal"},
    "orientation": {"weight_orientation"},
    "distortion": {"weight_distortion"},
}
_WEIGHTS = ("weight_projection", "weight_edge", "weight_laplacian", "laplacian_alpha", "laplacian_beta",
            "weight_normal", "weight_orientation", "weight_distortion")


def gradient_check(problem: DeformProblem, *, eps: float = 1e-3, seed: int = 0,
                   jitter: float = 0.05) -> dict[str, float]:
    """Central finite-difference check of every term's analytic gradient along a random unit direction.

    Each term is checked alone (the other weights set to 0) at ``problem.x`` plus a random jitter of
    ``jitter`` cells per coordinate (the template itself is the distortion's minimum, where the gradient
    is 0 and a relative check is meaningless), with the current targets and noise; ``problem.x`` is
    restored afterwards.  Energies are float32 per element (summed in float64), so expect ~1e-3 agreement.

    Returns:
        ``{term: |fd - analytic| / max(|fd|, |analytic|, 1e-6)}``.
    """
    rng = np.random.default_rng(seed)
    x_saved = problem.x.numpy().copy()
    x0 = (x_saved + jitter * rng.uniform(-1.0, 1.0, x_saved.shape)).astype(np.float32)
    u = rng.standard_normal(x0.shape)
    u /= np.linalg.norm(u)
    saved = problem.config
    out: dict[str, float] = {}
    try:
        for term, keep in _ONLY.items():
            problem.config = saved.replace(**{w: (getattr(saved, w) if w in keep else 0.0) for w in _WEIGHTS})
            wp_saved = problem.weight_projection
            problem.weight_projection = wp_saved if "weight_projection" in keep else 0.0
            problem.x.assign(x0)
            problem.evaluate(problem.x, grad=True)
            ana = float(np.sum(problem.grad.numpy().astype(np.float64) * u))
            problem.x.assign((x0 + eps * u).astype(np.float32))
            ep = sum(problem.evaluate(problem.x, grad=False).values())
            problem.x.assign((x0 - eps * u).astype(np.float32))
            em = sum(problem.evaluate(problem.x, grad=False).values())
            fd = (ep - em) / (2 * eps)
            out[term] = abs(fd - ana) / max(abs(ana), abs(fd), 1e-6)
            problem.weight_projection = wp_saved
    finally:
        problem.config = saved
        problem.x.assign(x_saved)
    return out


def deform(template, closest_point: Callable[[np.ndarray], np.ndarray], *, config: DeformConfig | None = None,
           device=None, seed: int = 0, callback: Callable[[IterLog], None] | None = None,
           check_gradients: bool = False, start_points: np.ndarray | None = None,
           first_step: int = 0, threads: int | None = None, graph: bool | None = None) -> DeformResult:
    """Deform a voxel template so its surface vertices reach the target surface without any flip.

    Args:
        template: A ``nvmg_warp.tetra.Template`` (``mesh.points`` (V, 3), ``mesh.tets`` (T, 4),
            ``surface_faces`` (F, 3), ``surface_vertices`` (S,), ``cell_size``), or any object with
            those attributes.
        closest_point: Callable ``(S, 3) float64 -> (S, 3) float64``: target point of each surface
            vertex in the input frame (exact BVH :class:`~nvmg_warp.closest.SurfaceClosestPoint`, or a
            neural predictor); called once per step at the current positions.
        config: Weights and schedule (defaults: :class:`DeformConfig`).
        device: Warp device (``None``: Warp's default device).
        seed: Seed of the projection noise.
        callback: Called with an :class:`IterLog` after every step.
        check_gradients: Run a finite-difference check of every term's gradient at the first step and
            raise ``RuntimeError`` if a relative error exceeds 5e-2 (float32 energies).
        start_points: Start from these positions [input frame], (V, 3), instead of the template's (e.g. an
            earlier result, to continue with other targets); every tet must be positive there.  The
            distortion's rest shape stays the template.
        first_step: Run only steps ``first_step .. steps - 1`` of the schedule (with ``start_points``:
            continue late in the schedule); Adam restarts.
        threads: CPU threads of the step loop on a CPU device: 2 splits every step's kernels over two
            threads (the same steps up to float32 summation order of the gradient); 1 is the plain loop;
            ``None``: ``NVMG_DEFORM_THREADS`` or 2 (on any machine, so results do not depend on its
            core count), 1 below 10,000 tets.  Ignored on a GPU.
        graph: Run the steps from a device-side schedule (every per-step scalar read from device memory, the
            step counter advanced by a kernel) so that one step captured in a CUDA graph replays as every
            later step: the same launches and results as the plain loop, without a host launch per kernel.
            ``None``: on a CUDA device when the targets answer there and neither ``callback`` nor
            ``check_gradients`` asks for host work per step (``NVMG_DEFORM_GRAPH=0`` turns that off);
            ``True`` also on the CPU (the scheduled launches run directly; what tests compare);
            ``False``: the plain loop.

    Returns:
        :class:`DeformResult` with the deformed points [input frame], float64, every tet det > 0.

    Raises:
        InvertedTetError: if the template already has a non-positive tet.
    """
    cfg = config if config is not None else DeformConfig()
    t_start = time.perf_counter()
    points, tets, sfaces, svert, cell = _template_arrays(template)
    prob = DeformProblem(points, tets, sfaces, svert, cell, cfg, device)
    if start_points is not None:
        xs0 = prob.to_local(np.asarray(start_points, dtype=np.float64))
        if xs0.shape != (prob.vertex_count, 3) or not (prob.dets64(xs0) > 0).all():
            raise InvertedTetError("start_points: expected (V, 3) positions with every tet positive")
        prob.x.assign(xs0.astype(np.float32))
    first_step = min(max(int(first_step), 0), cfg.steps)
    S = len(prob.surface_vertices_np)
    # A BVH target on the optimiser's device answers there: no host round trip per step (what a GPU needs).
    on_device = hasattr(closest_point, "device_targets") and getattr(closest_point, "device", None) == prob.device
    rw = getattr(closest_point, "relaxation_weights", None)  # per-vertex relaxation (feature-aware targets)
    if rw is not None and len(rw) == S:
        prob.relaxation_weights.assign(np.asarray(rw, dtype=np.float32))
    history: list[IterLog] = []
    grad_report = None
    n_threads = _deform_threads(threads) if prob.device.is_cpu else 1
    if threads is None and prob.tet_count < _MIN_TETS_FOR_THREADS:
        n_threads = 1  # a small step costs less than handing half of it to a thread and back
    split_targets = on_device and _splittable_targets(closest_point)
    if n_threads >= 2:
        # the worker also takes half the closest-point queries when they split; else main runs them all
        prob.split_blocks(0.5 if split_targets or not on_device else 0.75)
    if graph is None and os.environ.get("NVMG_DEFORM_GRAPH", "").strip() == "0":
        graph = False  # escape hatch: the plain loop on a GPU too
    scheduled = (graph is not False and on_device and callback is None and not check_gradients
                 and cfg.steps > first_step and (graph or prob.device.is_cuda))
    mode = "threads" if n_threads >= 2 else "serial"
    wp.synchronize_device(prob.device)
    t_loop = time.perf_counter()
    if scheduled:
        mode = _scheduled_loop(prob, cfg, closest_point, first_step, seed, capture=prob.device.is_cuda)
    for step in range(first_step, cfg.steps if not scheduled else first_step):
        if n_threads >= 2 and not (check_gradients and step == first_step):
            alpha, terms, k_cells, lr, min_det, xs, h = _parallel_step(prob, cfg, closest_point, step, first_step, seed,
                                                                      on_device, split_targets, callback is not None)
            if callback is not None:
                _report(history, callback, step, terms, xs, h, min_det, alpha, k_cells * prob.cell_size, lr, t_start)
            continue
        if cfg.relaxation > 0 and S:  # targets = closest points of the tangentially relaxed positions
            projection.launch_relaxed_queries(prob.x, prob.surface_vertices, prob.off_s, prob.nb_s, cfg.relaxation,
                                              prob.relaxation_weights, prob.queries)
            q_points, q_ids = prob.queries, prob.query_ids
        else:
            q_points, q_ids = prob.x, prob.surface_vertices
        if on_device:
            closest_point.device_targets(q_points, q_ids, prob.cell_size, prob.center, prob.targets,
                                         hinted=step > first_step)
        else:
            _host_targets(prob, closest_point, relaxed=cfg.relaxation > 0 and S > 0)
        k_cells = cfg.noise_scale(step) * prob.extent
        prob.draw_noise(_step_seed(seed, step), k_cells)
        if check_gradients and step == first_step:
            grad_report = gradient_check(prob, eps=cfg.check_gradient_eps, seed=seed)
            bad = {k: v for k, v in grad_report.items() if v > 5e-2}
            if bad:
                raise RuntimeError(f"gradient check failed (relative errors {bad})")
        prob.v0 = cfg.barrier_v0_ratio_at(step)
        prob.weight_projection = cfg.weight_projection_at(step)
        terms = prob.evaluate(prob.x, grad=True, energy=callback is not None)
        lr = cfg.learning_rate_at(step)
        update.launch_adam_direction(prob.grad, step - first_step + 1, lr, prob.m, prob.v, prob.direction)
        if callback is not None:
            min_det = prob.min_det(prob.x)
            xs = prob.surface_points_world()
            h = prob.to_world(prob.targets.numpy())
        alpha = prob.flip_free_step(prob.direction, sync=callback is not None)
        if callback is not None:
            _report(history, callback, step, terms, xs, h, min_det, alpha, k_cells * prob.cell_size, lr, t_start)
    wp.synchronize_device(prob.device)
    loop_s = time.perf_counter() - t_loop
    prob.final_self_intersections = None
    t_snap = time.perf_counter()
    if cfg.snap_final and S:
        xs = prob.surface_points_world()
        h = np.asarray(closest_point(xs), dtype=np.float64)  # host path: the snap runs once
        dloc = np.zeros((prob.vertex_count, 3), dtype=np.float32)
        dloc[prob.surface_vertices_np] = (prob.to_local(h) - prob.to_local(xs)).astype(np.float32)
        if cfg.snap_max_aspect > 0:
            _quality_snap(prob, dloc, np.asarray(tets, dtype=np.int64), np.asarray(sfaces, dtype=np.int64), cfg)
        else:
            prob.direction.assign(dloc)
            prob.snap(prob.direction, rounds=cfg.snap_rounds)
    t_check = time.perf_counter()
    out = prob.points_world()
    d = prob.dets64(out, prob.center, prob.cell_size)  # float64, on the final (input-frame) points
    # pragma: no cover below - guarded by the step bound; only float32 -> float64 round-off could trip it
    if cfg.flip_guard and not (d > 0).all():  # pragma: no cover
        bad = np.flatnonzero(~(d > 0))
        raise InvertedTetError(f"{bad.size} tets inverted after deformation", indices=bad)
    return DeformResult(points=out, history=history, min_det_ratio=float(d.min()), gradient_check=grad_report,
                        seconds=time.perf_counter() - t_start, setup_seconds=t_loop - t_start, loop_seconds=loop_s,
                        self_intersections=prob.final_self_intersections, graph=mode,
                        snap_seconds=t_check - t_snap, check_seconds=time.perf_counter() - t_check)

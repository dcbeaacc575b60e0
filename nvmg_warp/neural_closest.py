"""World-frame adapter of the neural closest-point predictor: the ``closest_point`` callable of ``deform``.

:class:`NeuralClosestPoint` encodes one occupancy grid once, caches its feature grids, and maps world
points ``(S, 3) float64`` to predicted closest points ``(S, 3) float64`` in the same frame, in
batches, on the CPU or a CUDA device (torch). The frame is the grid's: voxel ``(i, j, k)`` spans
``origin + pitch * [i, i+1] x [j, j+1] x [k, k+1]`` (:class:`nvmg_warp.voxelize.VoxelGrid`), and the
network's normalized coordinates are ``u = 2 (p - origin) / (R pitch) - 1`` (see
:mod:`nvmg_warp.networks.closest_net`).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from .errors import CheckpointError, InvalidVoxelError

#: The shipped weights (trained by scripts/train_closest_device.py).
DEFAULT_WEIGHTS = Path(__file__).parent / "assets" / "closest_fp16.pt"
#: Default ``reuse_tolerance`` of :class:`NeuralClosestPoint` [voxels] (chosen in benchmarks/closest_predictor.py).
DEFAULT_REUSE_TOLERANCE = 0.1
#: ``features`` of a :class:`NeuralClosestPoint` that :class:`NeuralClosestBatch` encodes and sets afterwards
_DEFERRED = object()


def default_closest_weights() -> Path:
    """Path of the shipped weights.

    Raises:
        CheckpointError: The file is not there (not trained/shipped yet).
    """
    if not DEFAULT_WEIGHTS.is_file():
        raise CheckpointError(
            f"no neural closest-point weights at {DEFAULT_WEIGHTS}: train them with "
            "scripts/train_closest_device.py and copy closest_fp16.pt there, or pass closest_weights=..."
        )
    return DEFAULT_WEIGHTS


def torch_device_for(device: str | None) -> str:
    """Torch device matching a Warp device string (``None``: CUDA when torch sees one, else CPU)."""
    import torch

    if device is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    device = str(device)
    return device if device.startswith("cuda") else "cpu"


class NeuralClosestPoint:
    """Callable ``(S, 3) float64 -> (S, 3) float64``: predicted closest surface points of world points.

    Args:
        model: A ``ClosestPointNet``, or the path of a closest-net checkpoint (fp16 or fp32).
        occupancy: The grid the surface is predicted from, shape (rx, ry, rz), bool or 0/1; each side
            at most the model's resolution R (smaller grids are padded, centred, to R^3).
        origin: Min corner of voxel (0, 0, 0) [world units], shape (3,).
        pitch: Voxel edge [world units].
        device: Torch device ("cpu", "cuda", "cuda:0"; ``None``: CUDA when available).
        batch_size: Query points per network call.
        rotation: Signed permutation matrix (3, 3) taking directions of this grid's frame to the frame
            the network was trained in (the shape families are y-up); ``None``: the same frame. E.g.
            a z-up grid made from a y-up one by ``(x, y, z) -> (x, -z, y)`` passes
            ``[[1, 0, 0], [0, 0, 1], [0, -1, 0]]``.
        reuse_tolerance: [voxels] When called again with the same number of points (the
            deformation asks for the targets of its surface vertices once a step), a point that
            moved less than this since it was last predicted keeps that prediction, moved along
            with the point's motion parallel to the surface (exact on flat parts), and only the
            others go through the network; 0 predicts every point on every call. Default
            :data:`DEFAULT_REUSE_TOLERANCE`.

    Raises:
        InvalidVoxelError: Bad grid shape or placement, or a grid larger than the model's.
        CheckpointError: ``model`` is a path that is missing, corrupt or does not fit its config.
    """

    def __init__(self, model, occupancy, origin, pitch: float, *, device: str | None = None,
                 batch_size: int = 65536, rotation=None, reuse_tolerance: float | None = None,
                 features: list | None = None):
        import torch

        from .networks.closest_net import ClosestPointNet, load_closest_net, occupancy_to_input

        self.device = torch.device(torch_device_for(None if device is None else str(device)))
        if isinstance(model, (str, os.PathLike)):
            model = load_closest_net(model, device=self.device)
        if not isinstance(model, ClosestPointNet):
            raise TypeError(f"model: expected a ClosestPointNet or a checkpoint path, got {type(model).__name__}")
        self.model = model.to(self.device).float().eval()
        occ = np.asarray(occupancy)
        if occ.ndim != 3:
            raise InvalidVoxelError(f"occupancy: expected a 3-D grid, got shape {occ.shape}")
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        pitch = float(pitch)
        if not (np.isfinite(origin).all() and np.isfinite(pitch) and pitch > 0):
            raise InvalidVoxelError(f"grid placement must be finite with pitch > 0 (origin {origin}, pitch {pitch})")
        r = self.model.resolution
        if max(occ.shape) > r:
            raise InvalidVoxelError(f"grid {occ.shape} is larger than the {r}^3 the closest-point model was "
                                    "trained on")
        # pad to the model's cube, centred (training grids have the shape centred): shift the origin
        lo = (r - np.asarray(occ.shape)) // 2
        full = np.zeros((r, r, r), dtype=bool)
        full[lo[0]:lo[0] + occ.shape[0], lo[1]:lo[1] + occ.shape[1], lo[2]:lo[2] + occ.shape[2]] = occ.astype(bool)
        self.origin = origin - lo * pitch
        self.pitch = pitch
        self.rotation = _signed_permutation(rotation)
        full = _rotate_cube(full, self.rotation)
        #: world length of one normalized unit, and the world position of u = 0
        self.scale = 0.5 * r * pitch
        self.center = self.origin + self.scale
        self.batch_size = int(batch_size)
        tol = DEFAULT_REUSE_TOLERANCE if reuse_tolerance is None else float(reuse_tolerance)
        if not (np.isfinite(tol) and tol >= 0):
            raise ValueError(f"reuse_tolerance must be a finite number >= 0 [voxels], got {reuse_tolerance!r}")
        self.reuse_tolerance = tol * pitch  # world units
        self._last_points: np.ndarray | None = None
        self._last_targets: np.ndarray | None = None
        #: points sent through the network / asked for, over this object's life
        self.queries = 0
        self.requests = 0
        #: the padded, rotated (R, R, R) bool cube the network reads
        self.cube = full
        if features is _DEFERRED:  # NeuralClosestBatch encodes every grid in one call, then sets these
            self._feats = None
            return
        if features is not None:  # encoded elsewhere
            if len(features) != len(self.model.blocks) + 1 or any(int(f.shape[0]) != 1 for f in features):
                raise ValueError("features: expected the encoder's list of (1, C, ...) grids of this one grid")
            self._feats = list(features)
            return
        with torch.no_grad(), _deterministic_threads(self.device):
            x = occupancy_to_input(torch.from_numpy(full)[None].to(self.device))
            self._feats = self.model.encode(x)

    @classmethod
    def from_grid(cls, grid, weights: str | os.PathLike | None = None, *, device: str | None = None,
                  **kwargs) -> NeuralClosestPoint:
        """Adapter for a :class:`~nvmg_warp.voxelize.VoxelGrid` (``weights=None``: the shipped file)."""
        path = default_closest_weights() if weights is None else weights
        return cls(path, grid.occupancy, grid.origin, grid.pitch, device=device, **kwargs)

    def to_normalized(self, points: np.ndarray) -> np.ndarray:
        """World points (S, 3) -> normalized grid coordinates (S, 3), float64."""
        return (np.asarray(points, dtype=np.float64) - self.center) / self.scale

    def offsets(self, points: np.ndarray) -> np.ndarray:
        """Predicted ``closest - point`` [world units], (S, 3) float64, for world points (S, 3)."""
        import torch

        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"expected (S, 3) points, got {p.shape}")
        out = np.zeros_like(p)
        if len(p) == 0:
            return out
        u = (self.to_normalized(p) @ self.rotation.T).astype(np.float32)  # into the network's frame
        with torch.no_grad():
            for s in range(0, len(u), self.batch_size):
                q = torch.from_numpy(u[s:s + self.batch_size])[None].to(self.device)
                out[s:s + len(q[0])] = self.model.decode(self._feats, q)[0].double().cpu().numpy()
        return (out @ self.rotation) * self.scale  # back to this grid's frame

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """Predicted closest points of ``points`` [world units], (S, 3) float64 -> (S, 3) float64.

        Points within ``reuse_tolerance`` of where they were on the previous call (same count) get
        their previous prediction back (see the class docstring).
        """
        p = _as_points(points)
        out, moved = self._plan(p)
        query = p if moved is None else p[moved]
        return self._commit(p, out, moved, self.offsets(query) if len(query) else np.zeros((0, 3)))

    def _plan(self, p: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """What a call at ``p`` (S, 3) must send through the network.

        Returns ``(out, moved)``: ``moved is None`` -- every point (``out`` None); else the kept predictions
        ``out`` (S, 3) (moved along with each point's tangential motion) and the indices ``moved`` of the
        points that moved farther than the tolerance since their last prediction.
        """
        self.requests += len(p)
        last = self._last_points
        if not (self.reuse_tolerance > 0 and last is not None and last.shape == p.shape):
            return None, None
        delta = p - last
        moved = np.flatnonzero((delta ** 2).sum(1) > self.reuse_tolerance ** 2)
        # a kept prediction follows the point's tangential motion: the closest-point map of a plane
        # is I - n n^T, n the unit offset direction (exact for flat parts, first order elsewhere)
        n = last - self._last_targets
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 1e-12 * self.scale)
        return self._last_targets + delta - n * (n * delta).sum(1, keepdims=True), moved

    def _commit(self, p: np.ndarray, out: np.ndarray | None, moved: np.ndarray | None,
                offsets: np.ndarray) -> np.ndarray:
        """Finish a call planned by :meth:`_plan` with the network's ``offsets`` of the points it named."""
        if moved is None:
            out = p + offsets
            self.queries += len(p)
            self._last_points, self._last_targets = p.copy(), out.copy()
            return out
        if len(moved):
            # the offset is added in float64 so far-from-origin frames keep their precision
            out[moved] = p[moved] + offsets
            last = self._last_points.copy()
            last[moved] = p[moved]
            base = self._last_targets.copy()
            base[moved] = out[moved]
            self._last_points, self._last_targets = last, base  # the points last predicted, with their predictions
        self.queries += len(moved)
        return out


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"expected (S, 3) points, got {p.shape}")
    return p


class NeuralClosestBatch:
    """The closest-point predictors of B grids behind one network call: what a batched deformation asks.

    ``members[b]`` is the :class:`NeuralClosestPoint` of grid ``b`` (usable alone, with its own reuse state);
    a call with B point sets plans every member's reuse, sends all the points that must be predicted through
    the network together (one decode of shape (B', N_max, 3), zero-padded), and finishes each member. The
    grids are encoded in batches too. A point's prediction does not depend on what else is in the call (the
    decoder is per point), so each member answers as it would alone, up to float32 round-off where a batched
    convolution or matrix product sums in another order.

    Args:
        model: A ``ClosestPointNet`` or a checkpoint path.
        grids: B ``(occupancy, origin, pitch)`` tuples (or :class:`~nvmg_warp.voxelize.VoxelGrid` objects), as
            :class:`NeuralClosestPoint` takes them.
        device: Torch device (``None``: CUDA when available).
        rotation: One signed permutation for every grid, or a sequence of B (``None``: the network's frame).
        reuse_tolerance: As :class:`NeuralClosestPoint` [voxels].
        encode_batch: Grids per encoder call (``None``: 16 on CUDA; 1 on the CPU, where a batched 3-D
            convolution sums in another order than one grid alone, so that each member's predictions are
            then the very bytes of a :class:`NeuralClosestPoint` of its grid alone).
        max_points: Query rows (B' x N_max, padding included) per decoder call.
    """

    #: deform_batch's mark of a host predictor answering for all shapes at once
    batched = True

    def __init__(self, model, grids, *, device: str | None = None, rotation=None, reuse_tolerance: float | None = None,
                 encode_batch: int | None = None, max_points: int = 1 << 19):
        import torch

        from .networks.closest_net import ClosestPointNet, load_closest_net, occupancy_to_input

        grids = list(grids)
        if not grids:
            raise InvalidVoxelError("NeuralClosestBatch: no grids")
        dev = torch.device(torch_device_for(None if device is None else str(device)))
        if isinstance(model, (str, os.PathLike)):
            model = load_closest_net(model, device=dev)
        if not isinstance(model, ClosestPointNet):
            raise TypeError(f"model: expected a ClosestPointNet or a checkpoint path, got {type(model).__name__}")
        model = model.to(dev).float().eval()
        r = None if rotation is None else np.asarray(rotation)
        rots = list(r) if r is not None and r.ndim == 3 else [rotation] * len(grids)
        if len(rots) != len(grids):
            raise ValueError(f"rotation: expected one matrix or {len(grids)}, got {len(rots)}")
        # each member places (pads, rotates) its own grid; the cubes are then encoded together
        members = []
        for g, rot in zip(grids, rots):
            occ, origin, pitch = (g.occupancy, g.origin, g.pitch) if hasattr(g, "occupancy") else tuple(g)
            members.append(NeuralClosestPoint(model, occ, origin, pitch, device=str(dev), rotation=rot,
                                              reuse_tolerance=reuse_tolerance, features=_DEFERRED))
        self.encode_batch = (16 if dev.type == "cuda" else 1) if encode_batch is None else max(1, int(encode_batch))
        stacked: list[list] = []
        with torch.no_grad(), _deterministic_threads(dev):
            for s in range(0, len(members), self.encode_batch):
                cubes = np.stack([m.cube for m in members[s:s + self.encode_batch]])
                stacked.append(model.encode(occupancy_to_input(torch.from_numpy(cubes).to(dev))))
        #: the feature grids of all B grids, (B, C, ...) per level; each member's are views of its row
        self.features = [torch.cat([c[k] for c in stacked]) if len(stacked) > 1 else stacked[0][k]
                         for k in range(len(stacked[0]))]
        for b, m in enumerate(members):
            m._feats = [f[b:b + 1] for f in self.features]
        self.members: list[NeuralClosestPoint] = members
        self.model, self.device = model, dev
        self.max_points = max(1, int(max_points))
        #: network calls made (each one decode over several shapes)
        self.calls = 0

    def __len__(self) -> int:
        return len(self.members)

    def __call__(self, points) -> list[np.ndarray]:
        """B point sets ``(S_b, 3)`` [world units, each in its grid's frame] -> B closest-point sets (S_b, 3)."""
        pts = [_as_points(p) for p in points]
        if len(pts) != len(self.members):
            raise ValueError(f"expected {len(self.members)} point sets, got {len(pts)}")
        plans = [m._plan(p) for m, p in zip(self.members, pts)]
        queries = [p if mv is None else p[mv] for p, (_, mv) in zip(pts, plans)]
        offsets = self.offsets(queries)
        return [m._commit(p, out, mv, off) for m, p, (out, mv), off in zip(self.members, pts, plans, offsets)]

    def offsets(self, queries: list[np.ndarray]) -> list[np.ndarray]:
        """Each member's predicted ``closest - point`` [world units] of its query points, through batched decodes."""
        import torch

        out = [np.zeros((len(q), 3)) for q in queries]
        todo = [b for b, q in enumerate(queries) if len(q)]
        us = {b: (self.members[b].to_normalized(queries[b]) @ self.members[b].rotation.T).astype(np.float32)
              for b in todo}
        if not todo:
            return out
        lengths = {b: len(us[b]) for b in todo}
        if len(todo) * max(lengths.values()) <= self.max_points:
            groups = [todo]  # one decode, in member order (all members: no gather of the feature grids)
        else:  # longest first, so each decode pads its rows to similar lengths
            todo.sort(key=lambda b: -lengths[b])
            groups, i = [], 0
            while i < len(todo):
                size = max(1, self.max_points // lengths[todo[i]])
                groups.append(todo[i:i + size])
                i += size
        with torch.no_grad():
            for group in groups:
                n_max = max(lengths[b] for b in group)
                if n_max > self.max_points:  # one member alone is too long: its own chunks
                    out[group[0]] = self.members[group[0]].offsets(queries[group[0]])
                    continue
                q = np.zeros((len(group), n_max, 3), dtype=np.float32)
                for r, b in enumerate(group):
                    q[r, :lengths[b]] = us[b]
                if group == list(range(len(self.members))):
                    feats = self.features
                else:
                    idx = torch.as_tensor(group, device=self.device)
                    feats = [f.index_select(0, idx) for f in self.features]
                res = self.model.decode(feats, torch.from_numpy(q).to(self.device)).double().cpu().numpy()
                self.calls += 1
                for r, b in enumerate(group):
                    m = self.members[b]
                    out[b] = (res[r, :lengths[b]] @ m.rotation) * m.scale
        return out

    def local_plan(self, row_shape: np.ndarray, row_index: np.ndarray, cell_sizes: np.ndarray,
                   centers: np.ndarray) -> dict:
        """Per-row constants of :meth:`predict_local` for S query rows of a concatenated problem.

        Args:
            row_shape: (S,) member of each row.
            row_index: (S,) each row's index among its member's rows (unique within a member).
            cell_sizes: (B,) [world units]: row ``r`` of member ``b`` is at world
                ``x_local * cell_sizes[b] + centers[b]`` (the frames of :class:`~nvmg_warp.batch.BatchProblem`).
            centers: (B, 3) [world].
        """
        import torch

        b = np.asarray(row_shape, dtype=np.int64)
        scale = np.array([m.scale for m in self.members], dtype=np.float64)
        net_c = np.stack([m.center for m in self.members])
        rot = np.stack([m.rotation for m in self.members])
        cell = np.asarray(cell_sizes, dtype=np.float64)
        # u = (x * a + t) R^T into the network's frame; the target back in cells: x + (o R) * k
        a, t, k = cell / scale, (np.asarray(centers, dtype=np.float64) - net_c) / scale[:, None], scale / cell
        dev = self.device
        f32 = dict(dtype=torch.float32, device=dev)
        return {"shape": torch.as_tensor(b, device=dev), "index": torch.as_tensor(np.asarray(row_index, np.int64),
                                                                               device=dev),
                "a": torch.as_tensor(a[b][:, None], **f32), "t": torch.as_tensor(t[b], **f32),
                "k": torch.as_tensor(k[b][:, None], **f32), "rot": torch.as_tensor(rot[b], **f32),
                "n_max": int(np.bincount(b, minlength=len(self.members)).max()) if len(b) else 0}

    def predict_local(self, x_local, plan: dict, out=None):
        """Predicted closest points of every row, in and out of the cell frames of :meth:`local_plan`.

        Torch tensors on this predictor's device, (S, 3) float32; no host copy and no reuse: every point is
        predicted (what a GPU affords each step; the reuse of :meth:`__call__` saves network calls on a CPU).
        ``out``: a (S, 3) float32 tensor to write into.
        """
        import torch

        with torch.no_grad():
            x = x_local.float()
            u = torch.bmm((x * plan["a"] + plan["t"])[:, None, :], plan["rot"].transpose(1, 2))[:, 0]
            q = torch.zeros((len(self.members), max(plan["n_max"], 1), 3), dtype=torch.float32, device=self.device)
            q[plan["shape"], plan["index"]] = u
            o = self.model.decode(self.features, q)[plan["shape"], plan["index"]]
            self.calls += 1
            res = x + torch.bmm(o[:, None, :], plan["rot"])[:, 0] * plan["k"]
            if out is None:
                return res
            out.copy_(res)
            return out

    @classmethod
    def from_grids(cls, grids, weights: str | os.PathLike | None = None, *, device: str | None = None,
                   **kwargs) -> NeuralClosestBatch:
        """Adapter for :class:`~nvmg_warp.voxelize.VoxelGrid` objects (``weights=None``: the shipped file)."""
        path = default_closest_weights() if weights is None else weights
        return cls(path, grids, device=device, **kwargs)


@contextlib.contextmanager
def _deterministic_threads(device):
    """One intra-op thread for the encoder on a CPU, restored afterwards.

    The CPU 3-D convolutions (oneDNN, and the fallback too) split their reductions by thread
    count, so the feature grids -- and every predicted point -- differed in their last bits between
    1 and 2 threads (measured: the second scale's 32->32 conv first). The encoder runs once per
    grid (~0.2 s), so it runs on one thread; the decoder (grid sampling, then matrix products that
    split rows, not sums, over threads) gives the same bytes at any thread count and keeps them all.
    """
    import torch

    n = torch.get_num_threads()
    if torch.device(device).type != "cpu" or n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def _signed_permutation(rotation) -> np.ndarray:
    """``rotation`` as a (3, 3) float64 signed permutation matrix (identity for None); else ValueError."""
    if rotation is None:
        return np.eye(3)
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isin(r, (-1.0, 0.0, 1.0))) or not np.allclose(np.abs(r).sum(0), 1) \
            or not np.allclose(np.abs(r).sum(1), 1):
        raise ValueError(f"rotation must be a 3x3 signed permutation matrix, got {r.tolist()}")
    return r


def _rotate_cube(cube: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The cube grid as seen in the rotated frame: ``out[u'] = cube[u]`` where ``u' = rotation @ u``.

    Normalized coordinates are centred on the cube, so a sign flips the index order of that axis
    and a permutation transposes axes.
    """
    perm = [int(np.flatnonzero(rotation[a])[0]) for a in range(3)]  # new axis a <- old axis perm[a]
    out = np.transpose(cube, perm)
    for a in range(3):
        if rotation[a, perm[a]] < 0:
            out = np.flip(out, axis=a)
    return np.ascontiguousarray(out)

"""Occupancy grids: robust voxelization of triangle meshes, and .npy/.binvox grid files.

A :class:`VoxelGrid` places an ``(r, r, r)`` bool array in space: voxel ``(i, j, k)`` spans
``origin + pitch * ([i, i+1] x [j, j+1] x [k, k+1])``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._io import write_atomic
from ._warp import init_warp
from .errors import InvalidVoxelError
from .surface import orient_consistently, validate_surface


@dataclass
class VoxelGrid:
    """An occupancy grid placed in space.

    Attributes:
        occupancy: Filled voxels, shape (rx, ry, rz), bool; index order x, y, z.
        origin: Min corner of voxel (0, 0, 0) [m], shape (3,), float64.
        pitch: Edge length of one voxel [m].
    """

    occupancy: np.ndarray
    origin: np.ndarray
    pitch: float

    def __post_init__(self):
        occ = np.asarray(self.occupancy)
        if occ.ndim != 3:
            raise InvalidVoxelError(f"occupancy: expected a 3-D grid, got shape {occ.shape}")
        if occ.dtype != bool:
            if not (np.issubdtype(occ.dtype, np.number)):
                raise InvalidVoxelError(f"occupancy: expected bool or 0/1 numbers, got {occ.dtype}")
            if not np.isfinite(occ).all():
                raise InvalidVoxelError("occupancy: grid contains NaN/inf")
            if not np.isin(occ, (0, 1)).all():
                raise InvalidVoxelError("occupancy: numeric grid must hold only 0 and 1")
            occ = occ.astype(bool)
        self.occupancy = occ
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
        self.pitch = float(self.pitch)
        if not np.isfinite(self.origin).all() or not (np.isfinite(self.pitch) and self.pitch > 0):
            raise InvalidVoxelError(f"grid placement must be finite with pitch > 0 (origin {self.origin}, "
                                    f"pitch {self.pitch})")

    @property
    def resolution(self) -> tuple[int, int, int]:
        """Grid shape (rx, ry, rz)."""
        return tuple(int(s) for s in self.occupancy.shape)

    @property
    def filled_count(self) -> int:
        """Number of filled voxels."""
        return int(self.occupancy.sum())

    def centers(self) -> np.ndarray:
        """World positions of all voxel centres [m], shape (rx*ry*rz, 3), float64, C order."""
        idx = np.indices(self.occupancy.shape).reshape(3, -1).T
        return self.origin + (idx + 0.5) * self.pitch

    @classmethod
    def unit(cls, occupancy: np.ndarray) -> VoxelGrid:
        """Place a grid in the unit cube [0, 1]^3 (pitch = 1 / longest side)."""
        occ = np.asarray(occupancy)
        if occ.ndim != 3:
            raise InvalidVoxelError(f"occupancy: expected a 3-D grid, got shape {occ.shape}")
        return cls(occ, np.zeros(3), 1.0 / max(occ.shape))


def normalize_unit_cube(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Map the bounding box into [0, 1]^3, centred, longest side 1.

    Returns:
        ``(vertices01, center, scale)`` with ``vertices01 = (vertices - center) / scale + 0.5``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    center = (lo + hi) / 2
    scale = float((hi - lo).max())
    if not scale > 0:
        raise InvalidVoxelError("cannot normalise a mesh of zero extent")
    return (v - center) / scale + 0.5, center, scale


def grid_placement(vertices: np.ndarray, resolution: int, padding: int = 1) -> tuple[np.ndarray, float]:
    """Origin and pitch that fit the bounding box in ``resolution - 2*padding`` voxels, centred."""
    if resolution - 2 * padding < 1:
        raise InvalidVoxelError(f"resolution {resolution} too small for padding {padding}")
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    extent = float((hi - lo).max())
    pitch = extent / (resolution - 2 * padding)
    center = (lo + hi) / 2
    origin = center - pitch * resolution / 2
    return _shift_thin_axes(origin, hi - lo, pitch), pitch


def grid_placement_pitch(vertices: np.ndarray, pitch: float,
                         padding: int = 1) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Origin and shape of a grid of voxel edge ``pitch`` around the bounding box, centred per axis.

    Each axis gets ``ceil(extent / pitch) + 2 * padding`` voxels (at least ``1 + 2 * padding``), so the
    cell count varies continuously with ``pitch`` rather than in steps of a cubic resolution.

    Args:
        vertices: Points to enclose [m], (V, 3) float64.
        pitch: Voxel edge length [m], finite and > 0.
        padding: Empty voxels kept on each side of each axis.

    Returns:
        ``(origin (3,) float64 [m], (rx, ry, rz))``.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    ext = hi - lo
    # the 1e-9 forgives round-off in extent / pitch when the caller chose pitch = extent / n
    inner = np.maximum(1, np.ceil(ext / pitch - 1e-9)).astype(np.int64)
    shape = inner + 2 * padding
    origin = (lo + hi) / 2 - pitch * shape / 2
    return _shift_thin_axes(origin, ext, pitch), tuple(int(n) for n in shape)


def _shift_thin_axes(origin: np.ndarray, ext: np.ndarray, pitch: float) -> np.ndarray:
    # A flat part thinner than a voxel, centred in the grid, would sit exactly half-way between two
    # layers of voxel centres and fall on neither side of the band test: shift such axes a quarter voxel.
    return origin + np.where(ext < pitch, 0.25 * pitch, 0.0)


#: Most cells :func:`voxelize_mesh` allocates (Warp indexes arrays with int32).
MAX_GRID_CELLS = 2**31 - 1

# Host bytes per grid cell and per tet of voxelize + template + deform, measured by
# benchmarks/template_memory.py (peak RSS growth, full box, CPU, 16/32/64; see template_memory_bytes).
_BYTES_PER_CELL = 64
_BYTES_PER_TET = 1300
_BYTES_FIXED = 64 * 2**20
_SAFETY = 1.5


def template_memory_bytes(resolution_or_shape) -> int:
    """Upper estimate of the host memory [bytes] that voxelize + template + deform of a grid needs.

    Assumes the worst case, a grid whose every cell is filled (6 Kuhn tets each), so it can be checked
    before anything is allocated (``--resolution 100000`` gives about 1.2e19 bytes).  The model is
    ``1.5 * (64 MiB + 64 B/cell + 1300 B/tet)``, calibrated by ``benchmarks/template_memory.py``: peak RSS
    growth of ``pipeline.mesh_surface`` (voxelize, template, deform, quality; CPU) on a box filling the
    grid was 1283-1300 / 1249-1300 / 1222-1245 / 1231 bytes per tet at 16^3 / 32^3 / 64^3 / 96^3 (20 MiB,
    193-201 MiB, 1.63-1.66 GiB, 5.7 GiB; two runs on a loaded 2-core machine), independent of the step
    count; this estimate is 7.0 / 2.3 / 1.8 / 1.7 times those peaks, i.e. at least the safety factor
    1.5 above every measurement.

    Args:
        resolution_or_shape: Cubic resolution ``r`` (int) or a grid shape ``(rx, ry, rz)``.

    Returns:
        Estimated bytes, int (Python int: no overflow for absurd sizes).

    Raises:
        InvalidVoxelError: Not a positive int or a triple of positive ints.
    """
    shape = _as_shape(resolution_or_shape)
    cells = shape[0] * shape[1] * shape[2]
    tets = 6 * cells
    return int(_SAFETY * (_BYTES_FIXED + _BYTES_PER_CELL * cells + _BYTES_PER_TET * tets))


def _as_shape(resolution_or_shape) -> tuple[int, int, int]:
    vals = (resolution_or_shape,) * 3 if np.ndim(resolution_or_shape) == 0 else tuple(resolution_or_shape)
    if len(vals) != 3 or not all(_is_int(x) and int(x) >= 1 for x in vals):
        raise InvalidVoxelError(f"resolution must be a positive int or (rx, ry, rz) of positive ints, "
                                f"got {resolution_or_shape!r}")
    return tuple(int(x) for x in vals)


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def voxelize_mesh(vertices, faces, resolution: int | None = None, *, pitch: float | None = None,
                  phase: float = 0.0, padding: int = 1, band: float = 0.5,
                  device: str | None = None) -> VoxelGrid:
    """Solid voxelization of a triangle mesh, robust to holes, self-intersections and overlaps.

    A voxel is filled when its centre is inside by the generalized winding number (>= 0.5), or when
    the surface passes within ``band * pitch`` of its centre: the band keeps open sheets and parts
    thinner than a voxel, which a pure inside test would drop.

    All geometry is handled in a local frame: the bounding-box centre is subtracted in float64 before
    anything is rounded to float32 for Warp, and added back to the grid's origin, so a shape 1e9 m from
    the origin voxelizes exactly like the same shape at the origin.

    Args:
        vertices: Surface vertices [m], (V, 3) float.
        faces: Triangles, (F, 3) int.
        resolution: Voxels along each axis r (default 32 when ``pitch`` is not given); the longest bbox
            side spans ``r - 2*padding`` voxels and the grid is ``(r, r, r)``.
        pitch: Voxel edge length [m] instead of ``resolution``: each axis gets
            ``ceil(extent / pitch) + 2*padding`` voxels, the shape centred in it.
        phase: With ``pitch``: shift of the grid against the shape, a fraction of a voxel in [0, 1)
            applied along (1, 1/phi, 1/phi^2) (phi the golden ratio) and one more voxel per axis; it
            breaks the symmetry that makes a centred shape fill or empty whole shells of voxels at once,
            so the tet count of a small budget can be tuned finely (used by the tet-budget search).
        padding: Empty voxels kept around the shape (on the longest axis with ``resolution``; on every
            axis with ``pitch``).
        band: Distance threshold in voxels for the thin-part band (0 disables it).
        device: Warp device for the BVH queries (default: Warp's default device).

    Returns:
        The grid, bool, placed in the input's frame.

    Raises:
        InvalidMeshError: Malformed surface.
        InvalidVoxelError: Bad resolution/pitch/padding, both ``resolution`` and ``pitch`` given, a grid
            of more than :data:`MAX_GRID_CELLS` cells, or an empty result.
    """
    v, f = validate_surface(vertices, faces)
    if not _is_int(padding) or padding < 0:
        raise InvalidVoxelError(f"padding must be an int >= 0, got {padding!r}")
    if not (isinstance(band, (int, float, np.floating)) and np.isfinite(band) and band >= 0):
        raise InvalidVoxelError(f"band must be a finite number >= 0, got {band!r}")
    used = np.unique(f)
    lo, hi = v[used].min(axis=0), v[used].max(axis=0)
    center = 0.5 * (lo + hi)
    v_local = v - center  # float64: the only place where the input's absolute coordinates matter
    if pitch is not None:
        if resolution is not None:
            raise InvalidVoxelError(f"give resolution or pitch, not both (resolution {resolution!r}, "
                                    f"pitch {pitch!r})")
        if isinstance(pitch, bool) or not isinstance(pitch, (int, float, np.integer, np.floating)) \
                or not (np.isfinite(pitch) and pitch > 0):
            raise InvalidVoxelError(f"pitch must be a finite number > 0 [m], got {pitch!r}")
        pitch = float(pitch)
        cells = np.prod(np.maximum(1, np.ceil((hi - lo) / pitch)) + 2 * padding, dtype=np.float64)
        if cells > MAX_GRID_CELLS:
            raise InvalidVoxelError(f"pitch {pitch!r} m gives {cells:.3g} voxels for a bounding box of "
                                    f"{(hi - lo).max():.6g} m; at most {MAX_GRID_CELLS} are allowed")
        origin_local, shape = grid_placement_pitch(v_local[used], pitch, padding)
        if phase:
            if not (np.isfinite(phase) and 0.0 <= phase < 1.0):
                raise InvalidVoxelError(f"phase must be in [0, 1), got {phase!r}")
            golden = (1.0 + 5**0.5) / 2.0
            origin_local = origin_local - pitch * float(phase) * np.array([1.0, 1.0 / golden, 1.0 / golden**2])
            shape = tuple(int(n) + 1 for n in shape)
    else:
        if phase:
            raise InvalidVoxelError(f"phase {phase!r} needs pitch= (a resolution grid is placed by the bounding box)")
        r = 32 if resolution is None else resolution
        if not _is_int(r) or r < 2:
            raise InvalidVoxelError(f"resolution must be an int >= 2, got {resolution!r}")
        r = int(r)
        if r**3 > MAX_GRID_CELLS:
            raise InvalidVoxelError(f"resolution {r} gives {r**3:.3g} voxels; at most {MAX_GRID_CELLS} "
                                    f"(resolution {int(MAX_GRID_CELLS ** (1 / 3))}) are allowed")
        origin_local, pitch = grid_placement(v_local[used], r, padding)
        shape = (r, r, r)
    wp = init_warp()

    from .kernels.winding import launch_point_occupancy

    f = orient_consistently(v_local, f)
    with wp.ScopedDevice(device):
        mesh = wp.Mesh(points=wp.array(v_local, dtype=wp.vec3), indices=wp.array(f.astype(np.int32).ravel(),
                       dtype=wp.int32), support_winding_number=True)
        pts = wp.array(_local_centers(origin_local, pitch, shape).reshape(-1, 3), dtype=wp.vec3)
        inside = wp.zeros(pts.shape[0], dtype=wp.int32)
        dist = wp.zeros(pts.shape[0], dtype=float)
        launch_point_occupancy(mesh, pts, float(pitch * max(shape) * 4.0), inside, dist, accuracy=1.0)
        # strict, with a margin: a flat face on the padding boundary is exactly 0.5 voxel from the
        # outer layer's centres and must not fill it through round-off
        occ = inside.numpy().astype(bool) | (dist.numpy() < band * pitch * (1.0 - 1e-3))
    grid = VoxelGrid(occ.reshape(shape), origin_local + center, pitch)
    if not grid.occupancy.any():
        raise InvalidVoxelError("voxelization produced an empty grid")
    return grid


def _local_centers(origin: np.ndarray, pitch: float, shape: tuple[int, int, int]) -> np.ndarray:
    """Voxel centres in the local frame [m], shape (rx, ry, rz, 3), float32 (12 bytes a cell, no int64 index grid)."""
    out = np.zeros((*shape, 3), dtype=np.float32)
    out[..., 0] = (origin[0] + (np.arange(shape[0]) + 0.5) * pitch)[:, None, None]
    out[..., 1] = (origin[1] + (np.arange(shape[1]) + 0.5) * pitch)[None, :, None]
    out[..., 2] = (origin[2] + (np.arange(shape[2]) + 0.5) * pitch)[None, None, :]
    return out


# ----------------------------------------------------------------------------------------- files


def load_voxels(path: str | os.PathLike) -> VoxelGrid:
    """Read a solid occupancy grid from ``.npy``, ``.binvox`` or MagicaVoxel ``.vox``.

    ``.npy``: bool or 0/1 numbers, placed in the unit cube. ``.vox``: one model, rotated from the file's
    z up to the y up of the generated grids, placed in the unit cube.

    Raises:
        InvalidVoxelError: unreadable file, wrong shape or values, or an empty grid.
    """
    path = Path(path)
    if not path.is_file():
        raise InvalidVoxelError(f"{path}: no such file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
            grid = VoxelGrid.unit(arr) if arr.ndim == 3 else None
            if grid is None:
                raise InvalidVoxelError(f"expected a 3-D grid, got shape {arr.shape}")
        elif suffix == ".binvox":
            grid = _read_binvox(path.read_bytes())
        elif suffix == ".vox":
            from .vox import parse_vox

            models = parse_vox(path.read_bytes())  # y up, like the generated .npy grids
            if len(models) != 1:
                raise InvalidVoxelError(f"holds {len(models)} models; expected one "
                                        "(split it with nvmg_warp.vox.read_vox)")
            grid = VoxelGrid.unit(models[0].occupancy)
        else:
            raise InvalidVoxelError(f"unsupported voxel format {suffix!r} (expected .npy, .binvox or .vox)")
    except InvalidVoxelError as exc:
        raise InvalidVoxelError(f"{path}: {exc}") from None
    except (ValueError, OSError, EOFError) as exc:
        raise InvalidVoxelError(f"{path}: cannot read voxel grid ({exc})") from exc
    if not grid.occupancy.any():
        raise InvalidVoxelError(f"{path}: voxel grid is empty")
    return grid


def save_voxels(path: str | os.PathLike, grid: VoxelGrid) -> Path:
    """Write ``grid`` as ``.npy`` or ``.vox`` (occupancy only) or ``.binvox`` (with placement), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return write_atomic(path, lambda p: np.save(p, grid.occupancy.astype(bool), allow_pickle=False))
    if suffix == ".binvox":
        return write_atomic(path, lambda p: p.write_bytes(_write_binvox(grid)))
    if suffix == ".vox":  # MagicaVoxel, z up in the file, occupancy only (like .npy)
        from .vox import write_vox

        return write_vox(path, grid.occupancy)
    raise InvalidVoxelError(f"unsupported voxel format {suffix!r} (expected .npy, .binvox or .vox)")


def _read_binvox(data: bytes) -> VoxelGrid:
    # binvox stores voxels run-length encoded in x-z-y order (y fastest), with the cube's
    # translation and scale (the side length of the whole grid).
    lines = []
    pos = 0
    while len(lines) < 32:
        end = data.find(b"\n", pos)
        if end < 0:
            raise InvalidVoxelError("truncated binvox header")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        lines.append(line)
        if line == "data":
            break
    if not lines or not lines[0].startswith("#binvox") or lines[-1] != "data":
        raise InvalidVoxelError("not a binvox file (bad header)")
    hdr = {ln.split()[0]: ln.split()[1:] for ln in lines[1:-1] if ln}
    try:
        dims = [int(x) for x in hdr["dim"]]
        translate = np.array([float(x) for x in hdr.get("translate", ["0", "0", "0"])])
        scale = float(hdr.get("scale", ["1"])[0])
    except (KeyError, ValueError, IndexError) as exc:
        raise InvalidVoxelError(f"bad binvox header ({exc})") from None
    if len(dims) != 3 or min(dims) < 1:
        raise InvalidVoxelError(f"bad binvox dims {dims}")
    rle = np.frombuffer(data[pos:], dtype=np.uint8)
    if rle.size % 2:
        raise InvalidVoxelError("truncated binvox data")
    values, counts = rle[0::2], rle[1::2].astype(np.int64)
    total = int(np.prod(dims))
    if counts.sum() != total:
        raise InvalidVoxelError(f"binvox data holds {int(counts.sum())} voxels, header says {total}")
    flat = np.repeat(values > 0, counts)
    occ = flat.reshape(dims[0], dims[2], dims[1]).transpose(0, 2, 1)  # x, z, y -> x, y, z
    return VoxelGrid(occ, translate, scale / max(dims))


def _write_binvox(grid: VoxelGrid) -> bytes:
    occ = grid.occupancy
    dims = occ.shape
    flat = occ.transpose(0, 2, 1).ravel().astype(np.uint8)  # x, y, z -> x, z, y
    # run-length encode with runs of at most 255
    change = np.flatnonzero(np.diff(flat)) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [flat.size]]))
    vals, cnts = [], []
    for s, n in zip(starts, lengths):
        while n > 0:
            k = min(int(n), 255)
            vals.append(flat[s])
            cnts.append(k)
            n -= k
    body = np.stack([np.array(vals, np.uint8), np.array(cnts, np.uint8)], axis=1).ravel().tobytes()
    t = grid.origin
    header = (f"#binvox 1\ndim {dims[0]} {dims[1]} {dims[2]}\n"
              f"translate {float(t[0])!r} {float(t[1])!r} {float(t[2])!r}\n"
              f"scale {float(grid.pitch * max(dims))!r}\ndata\n").encode("ascii")
    return header + body

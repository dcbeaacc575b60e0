"""Voxel editing (paper §4.4): add, remove, transplant and mix parts of occupancy grids.

Grids are bool arrays (rx, ry, rz) indexed ``[x, y, z]`` with **y up**, like the procedural data, the
diffusion samples and :func:`nvmg_warp.voxelize.load_voxels` (``.npy``, ``.binvox``, ``.vox``). Every
operation returns a new grid of the base grid's shape; a donor of another shape is first resampled to it
(nearest voxel). The result is an ordinary grid: mesh it with
:func:`nvmg_warp.pipeline.mesh_voxels` like any generated one.

Regions (:func:`region_mask`) say *where* an edit applies. Each is given as a string (the CLI's syntax)
or built directly:

* ``"legs"``, ``"seat"``, ``"back"``: furniture parts found from the **seat slab**, the run of
  horizontal layers around the fullest one (layers with at least :data:`SLAB_SHARE` of its voxel count):
  ``seat`` is the slab, ``legs`` everything below it (legs, stretchers, a pedestal), ``back``
  everything above it (back rest and arms). Meant for chairs, benches and tables (a table's top is its
  "seat"); on other classes they are just "below / at / above the fullest layer".
* ``"box:X0,Y0,Z0,X1,Y1,Z1"``: voxels whose centres lie in the box, in fractions of each axis (0..1).
* ``"x<F"``, ``"x>F"``, ``"y<F"``, ``"y>F"``, ``"z<F"``, ``"z>F"``: a half-space at fraction F of the axis.
* ``"part:K"``: the K-th largest 6-connected component (0 = the largest).
* ``"all"``: every voxel.

:func:`take` moves a *named* part from a donor into the base **fitted** to the base's own parts: donor
legs are stretched (nearest-layer resampling) to span the base's floor-to-seat height, a donor back is
stood on the base's seat, a donor seat fills the base's seat layers. Geometric regions are used as
they are, at the same place in both grids.
"""

from __future__ import annotations

import re

import numpy as np

from .errors import InvalidVoxelError

#: Layers with at least this share of the fullest layer's voxels (and contiguous with it) form the seat slab.
SLAB_SHARE = 0.5
NAMED_PARTS = ("legs", "seat", "back")
_HALF = re.compile(r"^([xyz])\s*([<>])\s*([-+0-9.eE]+)$")


def _grid(occ, name: str = "grid") -> np.ndarray:
    a = np.asarray(occ)
    if a.ndim != 3:
        raise InvalidVoxelError(f"{name}: expected a 3-D occupancy grid, got shape {a.shape}")
    if a.dtype != bool:
        if not np.issubdtype(a.dtype, np.number) or not np.isin(a, (0, 1)).all():
            raise InvalidVoxelError(f"{name}: expected bool or 0/1 occupancy, got {a.dtype}")
        a = a.astype(bool)
    return a


def resample(occ: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Nearest-voxel resampling of a grid to ``shape`` (each axis mapped centre to centre)."""
    a = _grid(occ)
    idx = [np.minimum((np.arange(n) + 0.5) * a.shape[i] / n, a.shape[i] - 1).astype(int)
           for i, n in enumerate(shape)]
    return a[np.ix_(*idx)]


def seat_slab(occ: np.ndarray) -> tuple[int, int]:
    """First and last layer (y index, inclusive) of the seat slab (see the module docstring).

    Raises:
        InvalidVoxelError: Empty grid.
    """
    a = _grid(occ)
    counts = a.sum(axis=(0, 2))
    if counts.max() == 0:
        raise InvalidVoxelError("cannot find parts of an empty grid")
    k = int(np.argmax(counts))
    lo = hi = k
    floor = SLAB_SHARE * counts[k]
    while lo > 0 and counts[lo - 1] >= floor:
        lo -= 1
    while hi + 1 < len(counts) and counts[hi + 1] >= floor:
        hi += 1
    return lo, hi


def _filled_y(a: np.ndarray) -> tuple[int, int]:
    ys = np.flatnonzero(a.any(axis=(0, 2)))
    return int(ys[0]), int(ys[-1])


def components(occ: np.ndarray, *, connectivity: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Connected components, largest first.

    Args:
        occ: Grid (rx, ry, rz), bool.
        connectivity: 6 (faces) or 26 (faces, edges, corners).

    Returns:
        ``(labels (rx, ry, rz) int32 with 0 = empty and 1 = largest, sizes (count,) int64 descending)``.
    """
    from scipy import ndimage

    a = _grid(occ)
    if connectivity not in (6, 26):
        raise InvalidVoxelError(f"connectivity must be 6 or 26, got {connectivity}")
    structure = ndimage.generate_binary_structure(3, 1 if connectivity == 6 else 3)
    lab, count = ndimage.label(a, structure=structure)
    if count == 0:
        return lab.astype(np.int32), np.zeros(0, np.int64)
    sizes = np.bincount(lab.ravel())[1:]
    order = np.argsort(-sizes, kind="stable")
    remap = np.zeros(count + 1, np.int32)
    remap[order + 1] = np.arange(1, count + 1)
    return remap[lab], sizes[order]


def region_mask(occ: np.ndarray, region: str) -> np.ndarray:
    """Bool mask (shape of ``occ``) of the voxels ``region`` selects (syntax in the module docstring).

    Named parts and ``part:K`` depend on ``occ``; boxes and half-spaces only on its shape.

    Raises:
        InvalidVoxelError: Unknown or malformed region, a fraction outside [0, 1], ``part:K`` beyond
            the component count.
    """
    a = _grid(occ)
    spec = str(region).strip()
    shape = a.shape
    frac = [(np.arange(n) + 0.5) / n for n in shape]  # voxel centres as fractions of each axis
    if spec == "all":
        return np.ones(shape, bool)
    if spec in NAMED_PARTS:
        lo, hi = seat_slab(a)
        y = np.arange(shape[1])[None, :, None]
        sel = {"legs": y < lo, "seat": (y >= lo) & (y <= hi), "back": y > hi}[spec]
        return np.broadcast_to(sel, shape).copy()
    m = _HALF.match(spec)
    if m:
        axis, op, value = "xyz".index(m.group(1)), m.group(2), _fraction(m.group(3), spec)
        f = frac[axis] < value if op == "<" else frac[axis] > value
        view = [None, None, None]
        view[axis] = slice(None)
        return np.broadcast_to(f[tuple(view)], shape).copy()
    if spec.startswith("box:"):
        parts = spec[4:].split(",")
        if len(parts) != 6:
            raise InvalidVoxelError(f"region {spec!r}: a box needs 6 numbers X0,Y0,Z0,X1,Y1,Z1")
        v = [_fraction(p, spec) for p in parts]
        sel = [(frac[i] >= v[i]) & (frac[i] <= v[i + 3]) for i in range(3)]
        return sel[0][:, None, None] & sel[1][None, :, None] & sel[2][None, None, :]
    if spec.startswith("part:"):
        try:
            k = int(spec[5:])
        except ValueError:
            raise InvalidVoxelError(f"region {spec!r}: part:K needs an integer K") from None
        lab, sizes = components(a)
        if not 0 <= k < len(sizes):
            raise InvalidVoxelError(f"region {spec!r}: the grid has {len(sizes)} 6-connected parts "
                                    f"(K in 0..{len(sizes) - 1})")
        return lab == k + 1
    raise InvalidVoxelError(f"unknown region {spec!r}; use legs, seat, back, all, box:X0,Y0,Z0,X1,Y1,Z1, "
                            f"x<F / y>F / ..., or part:K")


def _fraction(text: str, spec: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise InvalidVoxelError(f"region {spec!r}: {text!r} is not a number") from None
    if not 0.0 <= v <= 1.0:
        raise InvalidVoxelError(f"region {spec!r}: fractions must be in [0, 1], got {v}")
    return v


def remove(occ: np.ndarray, region: str) -> np.ndarray:
    """``occ`` without the voxels of ``region``, shape of ``occ``, bool."""
    a = _grid(occ)
    return a & ~region_mask(a, region)


def add(occ: np.ndarray, other: np.ndarray, region: str = "all") -> np.ndarray:
    """``occ`` plus the voxels of ``other`` inside ``region`` (of ``other``), at the same place."""
    a = _grid(occ)
    b = resample(_grid(other, "other"), a.shape)
    return a | (b & region_mask(b, region))


def _fit_layers(part: np.ndarray, src: tuple[int, int], dst: tuple[int, int], ry: int) -> np.ndarray:
    """Layers ``src[0]..src[1]`` of ``part`` resampled (nearest) onto layers ``dst[0]..dst[1]``."""
    out = np.zeros_like(part)
    d0, d1 = max(dst[0], 0), min(dst[1], ry - 1)
    if d1 < d0 or src[1] < src[0]:
        return out
    n_src, n_dst = src[1] - src[0] + 1, dst[1] - dst[0] + 1
    for y in range(d0, d1 + 1):
        out[:, y, :] = part[:, src[0] + min(int((y - dst[0] + 0.5) * n_src / n_dst), n_src - 1), :]
    return out


def take_part(base: np.ndarray, donor: np.ndarray, region: str) -> tuple[np.ndarray, np.ndarray]:
    """Replace ``region`` of ``base`` by the same region of ``donor`` (named parts fitted, see module doc).

    Args:
        base: Grid (rx, ry, rz), bool.
        donor: Grid, bool (resampled to ``base``'s shape when it differs).
        region: A region string; ``legs``/``seat``/``back`` are fitted to ``base``'s seat slab.

    Returns:
        ``(edited grid, donor_voxels)``, both shape of ``base``, bool; ``donor_voxels`` marks the
        voxels that came from ``donor`` (for colouring).
    """
    a = _grid(base, "base")
    b = resample(_grid(donor, "donor"), a.shape)
    if region not in NAMED_PARTS:
        mask = region_mask(a, region)
        placed = b & mask
        return (a & ~mask) | placed, placed
    (alo, ahi), (blo, bhi) = seat_slab(a), seat_slab(b)
    ry = a.shape[1]
    kept = a & ~region_mask(a, region)
    part = b & region_mask(b, region)
    if not part.any():
        return kept, part
    py0, py1 = _filled_y(part)
    if region == "legs":  # stretch the donor's legs from the base's floor up to the base's seat
        floor = _filled_y(a)[0] if (a & region_mask(a, "legs")).any() else min(py0, alo)
        placed = _fit_layers(part, (py0, blo - 1), (floor, alo - 1), ry)
    elif region == "seat":
        placed = _fit_layers(part, (blo, bhi), (alo, ahi), ry)
    else:  # back: stand it on the base's seat, its own height
        placed = _fit_layers(part, (bhi + 1, py1), (ahi + 1, ahi + 1 + py1 - bhi - 1), ry)
    return kept | placed, placed & ~kept


def take(base: np.ndarray, donor: np.ndarray, region: str) -> np.ndarray:
    """:func:`take_part` without the provenance mask: the edited grid, shape of ``base``, bool."""
    return take_part(base, donor, region)[0]


def signed_distance(occ: np.ndarray) -> np.ndarray:
    """Signed distance of voxel centres to the grid's boundary [voxels], negative inside, float64."""
    from scipy.ndimage import distance_transform_edt

    a = _grid(occ)
    if not a.any():
        raise InvalidVoxelError("cannot mix an empty grid")
    outside = distance_transform_edt(~a) if (~a).any() else np.zeros(a.shape)
    inside = distance_transform_edt(a)
    return np.where(a, 0.5 - inside, outside - 0.5)


def mix(a: np.ndarray, b: np.ndarray, weight: float = 0.5, region: str = "all") -> np.ndarray:
    """Blend two shapes (the paper's "parts mixture") by interpolating their signed distances.

    ``weight`` 0 gives ``a``, 1 gives ``b``; in between the zero level set of
    ``(1 - weight) * sd(a) + weight * sd(b)`` morphs one into the other. Outside ``region`` (of ``a``)
    ``a`` is kept as it is.

    Raises:
        InvalidVoxelError: ``weight`` outside [0, 1], empty grids.
    """
    if not 0.0 <= float(weight) <= 1.0:
        raise InvalidVoxelError(f"mix weight must be in [0, 1], got {weight}")
    ga = _grid(a, "a")
    gb = resample(_grid(b, "b"), ga.shape)
    blended = (1.0 - weight) * signed_distance(ga) + weight * signed_distance(gb) < 0
    mask = region_mask(ga, region)
    return np.where(mask, blended, ga)


def keep_largest(occ: np.ndarray, *, connectivity: int = 26) -> np.ndarray:
    """The largest connected component (26-connected by default, as ``generate_voxels(clean=True)``)."""
    lab, sizes = components(occ, connectivity=connectivity)
    return lab == 1 if len(sizes) else _grid(occ).copy()

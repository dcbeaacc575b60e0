"""Compact voxel datasets for diffusion training: bit-packed occupancy + class labels in one ``.npz``.

File layout (``np.savez_compressed``):

* ``packed``: ``np.packbits`` of the flattened grids, shape (N, ceil(R³/8)), uint8;
* ``labels``: class index per grid, shape (N,), int64;
* ``classes``: class names, shape (C,), unicode;
* ``resolution``: R, shape (), int64.

numpy only (no torch), so data tools can use it without the training stack.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nvmg_warp.errors import InvalidVoxelError


@dataclass(frozen=True)
class VoxelDataset:
    """Occupancy grids with labels.

    Attributes:
        occupancy: Grids, shape (N, R, R, R), bool.
        labels: Class index per grid, shape (N,), int64.
        classes: Class names, length C.
    """

    occupancy: np.ndarray
    labels: np.ndarray
    classes: tuple[str, ...]

    def __post_init__(self):
        occ, lab = self.occupancy, self.labels
        if occ.ndim != 4 or occ.dtype != bool or not (occ.shape[1] == occ.shape[2] == occ.shape[3]):
            raise InvalidVoxelError(f"expected (N, R, R, R) bool occupancy, got {occ.shape} {occ.dtype}")
        if lab.shape != (occ.shape[0],):
            raise InvalidVoxelError(f"expected labels of shape ({occ.shape[0]},), got {lab.shape}")
        if len(lab) and (lab.min() < 0 or lab.max() >= len(self.classes)):
            raise InvalidVoxelError(f"labels outside [0, {len(self.classes)})")

    @property
    def resolution(self) -> int:
        """Grid size R."""
        return int(self.occupancy.shape[1])

    def subset(self, index: np.ndarray) -> VoxelDataset:
        """The grids at ``index`` (bool mask or integer indices)."""
        return VoxelDataset(self.occupancy[index], self.labels[index], self.classes)


def save_dataset(path: str | os.PathLike, data: VoxelDataset) -> Path:
    """Write ``data`` as a bit-packed ``.npz`` atomically; returns the path."""
    from nvmg_warp._io import write_atomic

    n = data.occupancy.shape[0]
    packed = np.packbits(data.occupancy.reshape(n, -1), axis=1)
    return write_atomic(
        path,
        lambda p: np.savez_compressed(
            p,
            packed=packed,
            labels=data.labels.astype(np.int64),
            classes=np.array(data.classes),
            resolution=np.int64(data.resolution),
        ),
    )


def load_dataset(path: str | os.PathLike) -> VoxelDataset:
    """Read a dataset written by :func:`save_dataset`.

    Raises:
        InvalidVoxelError: Missing file or fields.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            r = int(z["resolution"])
            packed, labels, classes = z["packed"], z["labels"], tuple(str(c) for c in z["classes"])
    except (OSError, KeyError, ValueError) as exc:
        raise InvalidVoxelError(f"{path}: not a voxel dataset .npz: {exc}") from exc
    occ = np.unpackbits(packed, axis=1, count=r**3).reshape(-1, r, r, r).astype(bool)
    return VoxelDataset(occ, labels.astype(np.int64), classes)


def concat(datasets: list[VoxelDataset]) -> VoxelDataset:
    """Merge datasets, uniting their class lists (labels re-indexed)."""
    classes: list[str] = []
    for d in datasets:
        classes += [c for c in d.classes if c not in classes]
    occ = np.concatenate([d.occupancy for d in datasets])
    lab = np.concatenate(
        [np.array([classes.index(d.classes[i]) for i in d.labels], np.int64) for d in datasets]
    )
    return VoxelDataset(occ, lab, tuple(classes))

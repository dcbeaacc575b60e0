"""Torch ``Dataset`` over the ``.npz`` shards of ``nvmg-warp data build`` (the only torch module in ``data``).

Shards are opened on demand and kept in a small LRU cache (``cache_shards`` per process, so each
DataLoader worker holds at most that many), so a dataset far larger than memory can be streamed. Use
a shard-aware order (:meth:`VoxelShardDataset.shard_order`) or ``shuffle=True`` with a large
cache; items of one shard are contiguous in the index.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from nvmg_warp.errors import NvmgError

from .dataset import SPLITS, load_manifest, unpack_voxels


class VoxelShardDataset(Dataset):
    """Items of one split: voxel grid, closest-point training pairs and surface points.

    Args:
        root: Dataset folder (with ``manifest.json``).
        split: ``"train"``, ``"val"`` or ``"test"``.
        points_per_item: Query points returned per item, drawn at random from the stored ones
            (``None``: all, in stored order).
        cache_shards: Shards kept decoded in memory per process.
        seed: Seeds the point subsampling (item ``i`` at epoch ``e`` uses ``(seed, i, e)``).
        categories: Keep only these categories (default: all).

    Each item is a dict: ``voxels`` (1, r, r, r) float32, ``points`` and ``closest`` (P, 3) float32
    (unit-cube frame), ``surface`` (S, 3) float32, ``index`` int.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str = "train",
        *,
        points_per_item: int | None = 4096,
        cache_shards: int = 2,
        seed: int = 0,
        categories: list[str] | None = None,
    ):
        if split not in SPLITS:
            raise NvmgError(f"split must be one of {SPLITS}, got {split!r}")
        self.root = Path(root)
        self.manifest = load_manifest(self.root)
        self.split = split
        self.points_per_item = points_per_item
        self.cache_shards = max(1, int(cache_shards))
        self.seed = int(seed)
        self.epoch = 0
        self._cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self._index: list[tuple[str, int]] = []
        self.keys: list[str] = []
        self.categories_of: list[str] = []
        missing = []
        for shard in self.manifest["shards"]:
            if shard["split"] != split:
                continue
            if not (self.root / shard["file"]).exists():
                missing.append(shard["file"])
                continue
            cats = shard.get("categories") or [k.split("/", 1)[0] for k in shard["keys"]]
            for j, (key, cat) in enumerate(zip(shard["keys"], cats)):
                if categories is not None and cat not in categories:
                    continue
                self._index.append((shard["file"], j))
                self.keys.append(key)
                self.categories_of.append(cat)
        if missing:
            raise NvmgError(
                f"{len(missing)} shard(s) of split {split!r} missing in {self.root} "
                f"(first: {missing[0]}): rerun 'nvmg-warp data build'"
            )
        self.resolution = int(self.manifest["config"]["resolution"])

    def __len__(self) -> int:
        return len(self._index)

    def set_epoch(self, epoch: int) -> None:
        """Change the point subsampling per epoch."""
        self.epoch = int(epoch)

    def _shard(self, name: str) -> dict[str, np.ndarray]:
        data = self._cache.get(name)
        if data is not None:
            self._cache.move_to_end(name)
            return data
        with np.load(self.root / name) as z:
            data = {k: z[k] for k in ("voxels", "points", "closest", "surface")}
        self._cache[name] = data
        while len(self._cache) > self.cache_shards:
            self._cache.popitem(last=False)
        return data

    def voxels(self, index: int) -> np.ndarray:
        """Occupancy of item ``index``, shape (r, r, r), bool."""
        name, j = self._index[index]
        return unpack_voxels(self._shard(name)["voxels"][j], self.resolution)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index = index % len(self)
        name, j = self._index[index]
        shard = self._shard(name)
        occ = unpack_voxels(shard["voxels"][j], self.resolution)
        pts, cps = shard["points"][j], shard["closest"][j]
        if self.points_per_item is not None and self.points_per_item < len(pts):
            rng = np.random.default_rng([self.seed, index, self.epoch])
            sel = rng.choice(len(pts), self.points_per_item, replace=False)
            pts, cps = pts[sel], cps[sel]
        return {
            "voxels": torch.from_numpy(occ.astype(np.float32))[None],
            "points": torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32)),
            "closest": torch.from_numpy(np.ascontiguousarray(cps, dtype=np.float32)),
            "surface": torch.from_numpy(np.ascontiguousarray(shard["surface"][j], dtype=np.float32)),
            "index": index,
        }

    def shard_order(self, generator: np.random.Generator | None = None) -> list[int]:
        """Indices grouped by shard (shards and items inside shuffled): one shard load per shard per epoch."""
        rng = generator or np.random.default_rng([self.seed, self.epoch])
        groups: dict[str, list[int]] = {}
        for i, (name, _) in enumerate(self._index):
            groups.setdefault(name, []).append(i)
        names = list(groups)
        order = []
        for k in rng.permutation(len(names)):
            idx = groups[names[k]]
            order += [idx[p] for p in rng.permutation(len(idx))]
        return order

"""Shape data: procedural shape families, real mesh folders, voxel datasets and sharded training data.

Lazy attributes (importing ``nvmg_warp.data`` loads neither torch, warp nor matplotlib):

* :func:`generate_shape`, :func:`generate_shapes`, :data:`CATEGORIES` (:mod:`.procedural`)
* :func:`generate_voxel_dataset`, :func:`parity_voxelize` (:mod:`.voxels`)
* :func:`load_mesh_folder`, :func:`collect_package_meshes` (:mod:`.real`)
* :func:`build_dataset`, :func:`procedural_items`, :func:`folder_items`, :class:`SampleConfig`,
  :func:`read_shard` (:mod:`.dataset`)
* :class:`VoxelShardDataset` (:mod:`.loader`, needs torch)
* :func:`render_grid` (:mod:`.render`, needs matplotlib)
"""

from __future__ import annotations

import importlib

_LAZY = {
    "CATEGORIES": "procedural",
    "generate_shape": "procedural",
    "generate_shapes": "procedural",
    "generate_solid": "procedural",
    "generate_voxel_dataset": "voxels",
    "parity_voxelize": "voxels",
    "load_mesh_folder": "real",
    "load_mesh_file": "real",
    "collect_package_meshes": "real",
    "build_dataset": "dataset",
    "procedural_items": "dataset",
    "folder_items": "dataset",
    "SampleConfig": "dataset",
    "read_shard": "dataset",
    "load_manifest": "dataset",
    "VoxelShardDataset": "loader",
    "render_grid": "render",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'nvmg_warp.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{mod}"), name)

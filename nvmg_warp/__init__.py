"""nvmg-warp: simulation-ready tetrahedral meshes after Neural Volumetric Mesh Generator (NVMG).

Importing this package loads neither torch nor warp: the heavy modules load on first use.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

__all__ = [
    "TetMesh",
    "NvmgError",
    "InvalidMeshError",
    "InvertedTetError",
    "ExportError",
    "generate_sim_body",
    "SimBody",
    "MeshOptions",
    "mesh_surface",
    "voxels_to_tets",
    "voxelize_mesh",
    "quality_report",
]

_LAZY = {
    "TetMesh": "nvmg_warp.mesh",
    "NvmgError": "nvmg_warp.errors",
    "InvalidMeshError": "nvmg_warp.errors",
    "InvertedTetError": "nvmg_warp.errors",
    "ExportError": "nvmg_warp.errors",
    "generate_sim_body": "nvmg_warp.pipeline",
    "MeshOptions": "nvmg_warp.options",
    "SimBody": "nvmg_warp.sim",
    "mesh_surface": "nvmg_warp.pipeline",
    "voxels_to_tets": "nvmg_warp.tetra",
    "voxelize_mesh": "nvmg_warp.voxelize",
    "quality_report": "nvmg_warp.quality",
}


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'nvmg_warp' has no attribute {name!r}")
    return getattr(importlib.import_module(mod), name)

"""Simulation-ready soft bodies: :class:`SimBody`, a tet mesh in metres with its MuJoCo material.

A :class:`SimBody` is what :func:`nvmg_warp.pipeline.generate_sim_body` returns: a tet mesh that has
passed the simulator checks MuJoCo does not do itself (:func:`nvmg_warp.topology.prepare_sim_mesh`),
with its material. It writes itself as MJCF (:meth:`SimBody.to_mjcf`) and as the whole set of
simulation files (:meth:`SimBody.save`, :func:`nvmg_warp.export.bundle.write_sim_outputs`).

Units are SI: points in metres, density kg/m^3, Young's modulus Pa.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .export.mjcf import FlexMaterial, SceneOptions, body_mjcf, scene_mjcf
from .mesh import TetMesh, signed_volumes

__all__ = ["SimBody", "DEFAULT_TARGET_TETS"]

#: Tet count aimed at when neither a resolution nor a tet budget is given: MuJoCo steps a
#: 3k-tet body in about 5 ms on one CPU core.
DEFAULT_TARGET_TETS = 3000


@dataclass
class SimBody:
    """A simulation-ready soft body.

    Attributes:
        points: Rest vertex positions [m], shape (V,3), float64.
        tets: Tets, shape (T,4), int32, positively oriented, all above the volume floor.
        surface_faces: Outward boundary triangles, shape (F,3), int32 (indices into ``points``).
        quality: Quality figures (:func:`nvmg_warp.pipeline.sim_quality`) plus the preparation info.
        material: MuJoCo material and contact parameters.
        name: Name used for files and the flexcomp.
        meta: Provenance (source, resolution, method, timings, ``frame``: the 4x4 map from the input's
            coordinates to ``points``).
        pos: Position of the body frame in the user's world [m], (3,) float; the flexcomp ``pos`` of
            the include-able body file (:meth:`to_mjcf` with ``scene=False``).
    """

    points: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray
    quality: dict = field(default_factory=dict)
    material: FlexMaterial = field(default_factory=FlexMaterial)
    name: str = "body"
    meta: dict = field(default_factory=dict)
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def tet_count(self) -> int:
        """Number of tets."""
        return int(len(self.tets))

    @property
    def volume(self) -> float:
        """Total volume [m^3]."""
        return float(signed_volumes(self.points, self.tets).sum())

    @property
    def mass(self) -> float:
        """Total mass [kg] given to MuJoCo."""
        return float(self.material.mass if self.material.mass is not None else self.material.density * self.volume)

    def to_tetmesh(self) -> TetMesh:
        """The mesh as a :class:`TetMesh`."""
        return TetMesh(self.points, self.tets, self.surface_faces)

    def to_meshio(self, *, surface: bool = True):
        """A ``meshio.Mesh`` (``tetra`` + optionally boundary ``triangle`` block, physical groups)."""
        from .export.meshio_io import to_meshio

        return to_meshio(self.to_tetmesh(), surface=surface)

    def to_mjcf(self, *, scene: bool = True, msh_file: str | None = None,
                options: SceneOptions | None = None, pos=None) -> str:
        """MJCF text: a stand-alone scene (default) or the flexcomp alone.

        Args:
            scene: Scene with floor and light, or body only (for ``<include>``).
            msh_file: Reference this .msh (``type="gmsh"``) instead of inlining the mesh
                (``type="direct"``). Bodies above :data:`~nvmg_warp.export.mjcf.DIRECT_MAX_TETS` tets
                are still inlined when no file is given.
            options: Scene options (timestep, drop height).
            pos: Flexcomp position [m] (scene default: resting ``drop_height`` above the floor; body
                default: :attr:`pos`).
        """
        if scene:
            return scene_mjcf(self.name, self.points, self.tets, file=msh_file, material=self.material,
                              options=options, pos=pos)
        return body_mjcf(self.name, self.points, self.tets, file=msh_file, material=self.material,
                         pos=self.pos if pos is None else pos)

    def save(self, directory: str | os.PathLike, name: str | None = None, **kwargs) -> dict[str, Path]:
        """Write all simulation outputs; see :func:`nvmg_warp.export.bundle.write_sim_outputs`."""
        from .export.bundle import write_sim_outputs

        return write_sim_outputs(self, directory, name, **kwargs)

"""Reading tet meshes from any file meshio reads (.vtu, .msh, .mesh, .inp, ...)."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

import numpy as np

from ._io import Terminated
from .errors import InvalidMeshError
from .mesh import TetMesh


def load_tet_mesh(path: str | os.PathLike) -> TetMesh:
    """Read the tetrahedra of a volume mesh file; orientation is kept as stored (not validated).

    Returns:
        A :class:`TetMesh` with every ``tetra`` cell block concatenated (higher-order ``tetra10``
        cells contribute their corner nodes).

    Raises:
        InvalidMeshError: missing/unreadable/corrupt file, or a file without tetrahedra.
    """
    import meshio

    path = Path(path)
    if not path.is_file():
        raise InvalidMeshError(f"{path}: " + ("not a regular file" if path.exists() else "no such file"))
    if path.stat().st_size == 0:
        raise InvalidMeshError(f"{path}: file is empty")
    try:
        # meshio prints its parse errors ("Error: Couldn't read file ...") to stdout, a library's no-go
        with contextlib.redirect_stdout(sys.stderr):
            m = meshio.read(str(path))
    except Terminated:
        raise
    except SystemExit as exc:  # meshio's vtu reader calls sys.exit on a corrupt file
        raise InvalidMeshError(f"{path}: cannot read mesh (corrupt or truncated {path.suffix} file)") from exc
    except Exception as exc:  # meshio raises many types
        raise InvalidMeshError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
    blocks = [c.data[:, :4] for c in m.cells if c.type in ("tetra", "tetra10")]
    if not blocks:
        kinds = sorted({c.type for c in m.cells}) or ["none"]
        raise InvalidMeshError(f"{path}: no tetrahedra in the file (cell types: {', '.join(kinds)})")
    try:
        tets = np.concatenate(blocks).astype(np.int64)
        pts = np.asarray(m.points, dtype=np.float64)
        if pts.ndim == 2 and pts.shape[1] == 2:
            raise InvalidMeshError("points are 2-D")
        tri = [c.data for c in m.cells if c.type == "triangle"]
        return TetMesh(pts, tets, None if not tri else np.concatenate(tri).astype(np.int64))
    except InvalidMeshError as exc:
        raise InvalidMeshError(f"{path}: {exc}") from None

"""Loading and checking triangle surfaces (numpy + trimesh)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InvalidMeshError
from .mesh import validate_cells, validate_points

#: Surface formats read through trimesh.
SURFACE_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


def validate_surface(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(vertices (V,3) float64, faces (F,3) int64)`` or raise :class:`InvalidMeshError`.

    Rejects empty meshes, NaN/inf coordinates, out-of-range indices and meshes whose faces are all
    degenerate (zero area).
    """
    v = validate_points(vertices, name="surface vertices")
    f = validate_cells(faces, len(v), 3, name="surface faces")
    if len(v) == 0 or len(f) == 0:
        raise InvalidMeshError(f"surface is empty ({len(v)} vertices, {len(f)} faces)")
    area2 = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    if not (area2 > 0).any():
        raise InvalidMeshError("surface has no face of positive area")
    ext = v[f.ravel()].max(axis=0) - v[f.ravel()].min(axis=0)
    if not ext.max() > 0:
        raise InvalidMeshError("surface has zero extent")
    return v, f


def load_surface(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle surface (OBJ/STL/PLY/OFF/GLB); all parts of a scene are concatenated.

    Returns:
        ``(vertices, faces)``: vertices [file unit] (V, 3) float64 and faces (F, 3) int64.

    Raises:
        InvalidMeshError: missing, unreadable or empty file, or a malformed mesh.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InvalidMeshError(f"{path}: no such file")
    if path.suffix.lower() not in SURFACE_SUFFIXES:
        raise InvalidMeshError(f"{path}: unsupported surface format {path.suffix!r} "
                               f"(expected one of {', '.join(SURFACE_SUFFIXES)})")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many types on corrupt files
        raise InvalidMeshError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
    verts = getattr(loaded, "vertices", None)
    faces = getattr(loaded, "faces", None)
    if verts is None or faces is None or len(verts) == 0 or len(faces) == 0:
        raise InvalidMeshError(f"{path}: file holds no triangles")
    try:
        return validate_surface(np.asarray(verts), np.asarray(faces))
    except InvalidMeshError as exc:
        raise InvalidMeshError(f"{path}: {exc}") from None


def orient_consistently(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces re-wound so that each connected part is consistently, outward oriented where possible.

    The winding-number inside test needs consistent winding per part; real meshes (pybullet's data
    among them) sometimes mix orientations. Open parts are oriented by trimesh's heuristic.
    """
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=False)
    try:
        trimesh.repair.fix_normals(m, multibody=True)
    except Exception:  # noqa: BLE001 - orientation repair is best effort; the mesh is still usable
        return np.asarray(faces, dtype=np.int64)
    return np.asarray(m.faces, dtype=np.int64)

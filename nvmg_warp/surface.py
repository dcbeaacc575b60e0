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

    OBJ files are checked line by line before trimesh parses them, because trimesh silently accepts
    malformed face records: index ``0`` (OBJ counts from 1) wraps to the last vertex, and faces of one
    or two vertices are dropped.  Binary STL files are checked against their triangle count.

    Returns:
        ``(vertices, faces)``: vertices [file unit] (V, 3) float64 and faces (F, 3) int64.

    Raises:
        InvalidMeshError: missing, unreadable, corrupt or empty file, or a malformed mesh (index 0 or
            out of range, NaN/inf coordinates, no face of positive area, ...), naming the file and,
            for OBJ, the line.
    """
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InvalidMeshError(f"{path}: " + ("not a regular file" if path.exists() else "no such file"))
    suffix = path.suffix.lower()
    if suffix not in SURFACE_SUFFIXES:
        raise InvalidMeshError(f"{path}: unsupported surface format {path.suffix!r} "
                               f"(expected one of {', '.join(SURFACE_SUFFIXES)})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InvalidMeshError(f"{path}: cannot read file ({exc.strerror or exc})") from exc
    if not data.strip():
        raise InvalidMeshError(f"{path}: file is empty")
    try:
        if suffix == ".obj":
            check_obj_text(data)
        elif suffix == ".stl":
            _check_stl(data)
    except InvalidMeshError as exc:
        raise InvalidMeshError(f"{path}: {exc}") from None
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


def check_obj_text(data: bytes) -> None:
    """Raise :class:`InvalidMeshError` naming the line of the first malformed ``v`` or ``f`` record.

    Checks what trimesh does not: every face has at least 3 vertices; every vertex reference is a
    non-zero integer (OBJ counts from 1; negative values count back from the last vertex defined so
    far) and refers to an existing vertex; every ``v`` line has 3 finite coordinates.
    """
    text = data.decode("utf-8", errors="replace")
    if "\x00" in text:
        raise InvalidMeshError("not a text OBJ file (NUL bytes)")
    defined = 0
    faces = []  # (line number, positive 1-based indices) checked against the final vertex count
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line[:2] in ("v ", "v\t", "f ", "f\t") and "#" in line:
            # trimesh's parser fails on these with an unhelpful message
            raise InvalidMeshError(f"line {lineno}: comment after the data ({line!r}); OBJ comments need a "
                                   f"line of their own")
        if line.startswith("v ") or line.startswith("v\t"):
            parts = line.split()[1:4]
            try:
                xyz = [float(x) for x in parts]
            except ValueError:
                raise InvalidMeshError(f"line {lineno}: vertex coordinates {' '.join(parts)!r} are not numbers") \
                    from None
            if len(xyz) < 3:
                raise InvalidMeshError(f"line {lineno}: vertex has {len(xyz)} coordinates, needs 3")
            if not all(np.isfinite(xyz)):
                raise InvalidMeshError(f"line {lineno}: vertex coordinates {' '.join(parts)} are not finite")
            defined += 1
        elif line.startswith("f ") or line.startswith("f\t"):
            refs = line.split()[1:]
            if len(refs) < 3:
                raise InvalidMeshError(f"line {lineno}: face has {len(refs)} vertices, needs at least 3")
            for ref in refs:
                token = ref.split("/", 1)[0]
                try:
                    k = int(token)
                except ValueError:
                    raise InvalidMeshError(f"line {lineno}: face vertex {ref!r} is not an integer index") from None
                if k == 0:
                    raise InvalidMeshError(f"line {lineno}: face vertex index 0 (OBJ indices start at 1; "
                                           f"negative ones count back from the last vertex)")
                if k < 0 and -k > defined:
                    raise InvalidMeshError(f"line {lineno}: relative face vertex index {k} reaches before the "
                                           f"first vertex ({defined} defined so far)")
                if k > 0:
                    faces.append((lineno, k))
    for lineno, k in faces:
        if k > defined:
            raise InvalidMeshError(f"line {lineno}: face vertex index {k} is out of range "
                                   f"(the file defines {defined} vertices)")


def _check_stl(data: bytes) -> None:
    # ASCII STL starts with "solid"; binary STL is an 80-byte header, a uint32 triangle count and 50
    # bytes a triangle (some binary exporters also start the header with "solid", so check the size)
    if len(data) >= 84:
        count = int(np.frombuffer(data[80:84], dtype="<u4")[0])
        if len(data) == 84 + 50 * count:
            if count == 0:
                raise InvalidMeshError("binary STL holds 0 triangles")
            return
    if data.lstrip()[:5].lower() == b"solid":
        return
    if len(data) < 84:
        raise InvalidMeshError(f"not an STL file (ASCII STL starts with 'solid'; binary STL has at least "
                               f"84 bytes, this file {len(data)})")
    raise InvalidMeshError(f"corrupt binary STL: the header announces {count} triangles = "
                           f"{84 + 50 * count} bytes, the file has {len(data)}")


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

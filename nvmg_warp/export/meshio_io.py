"""FEM file formats through meshio (gmsh 4.1 / 2.2, VTU, Abaqus, MEDIT) and surfaces (OBJ/STL/PLY) with numpy.

Physical groups: tag 1 / ``volume`` marks the tets and tag 2 / ``surface`` the boundary triangles
where the format has groups. The gmsh 4.1 file keeps exactly one node block and one ``tetra`` element
block with node tags 1..N in order (MuJoCo 4.0's gmsh reader accepts nothing else), so it carries the
``volume`` group only; use ``gmsh22`` for a gmsh file with the surface group too (meshio's 4.1 writer
reorders the nodes by entity when triangles are added, which would break the identical round trip).

MSH 2.2 *binary* as written by meshio does not load in MuJoCo 4.0 ("Insufficient byte size of
Elements"): ``binary=True`` is refused for ``gmsh22`` unless ``allow_binary=True`` is given.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from nvmg_warp.errors import ExportError
from nvmg_warp.mesh import TetMesh, boundary_faces

__all__ = ["as_tetmesh", "to_meshio", "roundtrip", "write_gmsh41", "write_gmsh22", "write_vtu",
           "write_abaqus", "write_medit", "write_surface", "register_builtin",
           "VOLUME_TAG", "SURFACE_TAG"]

#: Physical tag / reference of the volume (tets).
VOLUME_TAG = 1
#: Physical tag / reference of the boundary surface (triangles).
SURFACE_TAG = 2


def _meshio():
    try:
        import meshio
    except ModuleNotFoundError as exc:  # pragma: no cover - meshio is a core dependency
        raise ExportError("meshio is required for FEM export: pip install meshio") from exc
    return meshio


def as_tetmesh(mesh) -> TetMesh:
    """Return ``mesh`` as a :class:`TetMesh` (``surface_faces`` filled from the tets if missing).

    Args:
        mesh: A TetMesh, or any object with ``points`` (V,3) [m], ``tets`` (T,4) and optional
            ``surface_faces`` (F,3) attributes, or a ``(points, tets)`` pair.
    """
    if isinstance(mesh, tuple) and len(mesh) == 2:
        tm = TetMesh(mesh[0], mesh[1])
    elif isinstance(mesh, TetMesh):
        tm = mesh
    elif hasattr(mesh, "points") and hasattr(mesh, "tets"):
        tm = TetMesh(mesh.points, mesh.tets, getattr(mesh, "surface_faces", None))
    else:
        raise ExportError(f"cannot export an object of type {type(mesh).__name__}: need points and tets")
    if tm.tet_count == 0:
        raise ExportError("cannot export a mesh with no tetrahedra")
    if tm.surface_faces is None:
        tm = TetMesh(tm.points, tm.tets, boundary_faces(tm.tets), meta=dict(tm.meta))
    return tm


def to_meshio(mesh, *, surface: bool = True, groups: bool = True):
    """Build a ``meshio.Mesh``: a ``tetra`` block and optionally a ``triangle`` block of the boundary.

    Args:
        mesh: See :func:`as_tetmesh`.
        surface: Add the boundary triangles as a second cell block.
        groups: Add ``gmsh:physical`` / ``gmsh:geometrical`` / ``medit:ref`` cell data and the
            ``volume`` / ``surface`` field data (physical names).

    Returns:
        ``meshio.Mesh`` with points (V,3) float64 [m] and int64 cells.
    """
    meshio = _meshio()
    tm = as_tetmesh(mesh)
    cells = [("tetra", tm.tets.astype(np.int64))]
    if surface:
        cells.append(("triangle", tm.surface_faces.astype(np.int64)))
    cell_data, field_data = {}, {}
    if groups:
        tags = [np.full(len(c[1]), VOLUME_TAG if c[0] == "tetra" else SURFACE_TAG, dtype=np.int64) for c in cells]
        cell_data = {"gmsh:physical": tags, "gmsh:geometrical": [t.copy() for t in tags]}
        field_data = {"volume": np.array([VOLUME_TAG, 3]), "surface": np.array([SURFACE_TAG, 2])}
        if not surface:
            del field_data["surface"]
    return meshio.Mesh(tm.points.copy(), cells, cell_data=cell_data, field_data=field_data)


# --------------------------------------------------------------------------------------------- writers

def write_gmsh41(mesh: TetMesh, path: Path, *, binary: bool = False) -> None:
    """Gmsh MSH 4.1: one node block (tags 1..N), one ``tetra`` block, physical group ``volume``.

    This is the MuJoCo-bound file (flexcomp ``type="gmsh"``); MuJoCo 4.0 also reads the binary
    variant, but ascii is the default.
    """
    meshio = _meshio()
    m = to_meshio(mesh, surface=False, groups=True)
    meshio.write(str(path), m, file_format="gmsh", binary=binary)


def write_gmsh22(mesh: TetMesh, path: Path, *, binary: bool = False, allow_binary: bool = False,
                 surface: bool = True) -> None:
    """Gmsh MSH 2.2 ascii: tets (physical 1 ``volume``) and boundary triangles (physical 2 ``surface``).

    MuJoCo 4.0 rejects a 2.2 file holding triangles ("Invalid node tag"); pass ``surface=False`` for
    a MuJoCo-loadable 2.2 file with the tets only.

    Raises:
        ExportError: ``binary=True`` without ``allow_binary=True`` (MuJoCo 4.0 cannot read meshio's
            2.2 binary output).
    """
    if binary and not allow_binary:
        raise ExportError("gmsh 2.2 binary is refused: MuJoCo 4.0 cannot load meshio's 2.2 binary output "
                          "(use the default gmsh 4.1, or pass allow_binary=True for other tools)")
    meshio = _meshio()
    meshio.write(str(path), to_meshio(mesh, surface=surface), file_format="gmsh22", binary=binary)


def write_vtu(mesh: TetMesh, path: Path) -> None:
    """VTK XML unstructured grid: tets + boundary triangles, cell data ``region`` (1 volume, 2 surface)."""
    meshio = _meshio()
    m = to_meshio(mesh, groups=False)
    m.cell_data["region"] = [np.full(len(c.data), VOLUME_TAG if c.type == "tetra" else SURFACE_TAG,
                                     dtype=np.int32) for c in m.cells]
    meshio.write(str(path), m, file_format="vtu")


def write_abaqus(mesh: TetMesh, path: Path) -> None:
    """Abaqus .inp: C3D4 tets, element set ``VOLUME`` (all tets), node set ``SURFACE`` (boundary nodes)."""
    meshio = _meshio()
    tm = as_tetmesh(mesh)
    m = meshio.Mesh(tm.points.copy(), [("tetra", tm.tets.astype(np.int64))],
                    cell_sets={"VOLUME": [np.arange(tm.tet_count)]},
                    point_sets={"SURFACE": np.unique(tm.surface_faces).astype(np.int64)})
    meshio.write(str(path), m, file_format="abaqus")


def write_medit(mesh: TetMesh, path: Path) -> None:
    """MEDIT .mesh: tets with reference 1 and boundary triangles with reference 2."""
    meshio = _meshio()
    m = to_meshio(mesh, groups=False)
    m.cell_data["medit:ref"] = [np.full(len(c.data), VOLUME_TAG if c.type == "tetra" else SURFACE_TAG,
                                        dtype=np.int64) for c in m.cells]
    meshio.write(str(path), m, file_format="medit")


def surface_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """The boundary surface with only its own vertices: (vertices (S,3) f64 [m], faces (F,3) int64)."""
    tm = as_tetmesh(mesh)
    used, inv = np.unique(tm.surface_faces.ravel(), return_inverse=True)
    return tm.points[used].copy(), inv.reshape(-1, 3).astype(np.int64)


def write_surface(mesh: TetMesh, path: Path) -> None:
    """The boundary surface as OBJ/STL/PLY (format from the suffix of ``path``), written with numpy.

    OBJ: ``v`` lines with 17 significant digits (float64 round trip), 1-based ``f`` lines; STL: binary
    (float32, unit face normals); PLY: binary little-endian, double coordinates, int32 indices.
    """
    v, f = surface_arrays(mesh)
    ftype = Path(path).suffix.lower().lstrip(".").replace("tmp", "")
    Path(path).write_bytes(surface_bytes(v, f, ftype))


def surface_bytes(v: np.ndarray, f: np.ndarray, ftype: str) -> bytes:
    """A triangle surface ``(v (V,3) float, f (F,3) int)`` encoded as ``ftype`` (obj, stl or ply)."""
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    if ftype == "obj":
        lines = ["# nvmg-warp boundary surface"]
        lines += ["v %.17g %.17g %.17g" % tuple(row) for row in v.tolist()]
        lines += ["f %d %d %d" % tuple(row) for row in (f + 1).tolist()]
        return ("\n".join(lines) + "\n").encode()
    if ftype == "stl":
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        rec = np.zeros(len(f), dtype=[("normal", "<f4", (3,)), ("tri", "<f4", (3, 3)), ("attr", "<u2")])
        rec["normal"], rec["tri"] = n, tri
        return b"\0" * 80 + np.array([len(f)], dtype="<u4").tobytes() + rec.tobytes()
    if ftype == "ply":
        head = (f"ply\nformat binary_little_endian 1.0\ncomment nvmg-warp boundary surface\n"
                f"element vertex {len(v)}\nproperty double x\nproperty double y\nproperty double z\n"
                f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
        rec = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        rec["n"], rec["i"] = 3, f
        return head + v.astype("<f8").tobytes() + rec.tobytes()
    raise ExportError(f"surface format {ftype!r} is not one of obj, stl, ply")


# --------------------------------------------------------------------------------------------- checks

_MESHIO_READ_FORMAT = {".msh": "gmsh", ".vtu": "vtu", ".inp": "abaqus", ".mesh": "medit"}


def roundtrip(path: str | os.PathLike, mesh=None, *, file_format: str | None = None):
    """Read ``path`` back with meshio and, if ``mesh`` is given, check points and cells are identical.

    Args:
        path: A .msh (4.1 or 2.2), .vtu, .inp or .mesh file.
        mesh: Expected mesh (see :func:`as_tetmesh`); ``None`` only reads.
        file_format: meshio format name; default from the suffix (the last one before a ``.tmp``).

    Returns:
        The ``meshio.Mesh`` read.

    Raises:
        ExportError: The file cannot be read, or its points (exactly equal, float64) or its
            ``tetra`` / ``triangle`` cells differ from ``mesh``.
    """
    meshio = _meshio()
    path = Path(path)
    if file_format is None:
        sfx = [s for s in path.suffixes if s != ".tmp"]
        file_format = _MESHIO_READ_FORMAT.get(sfx[-1].lower() if sfx else "")
    try:
        m = meshio.read(str(path), file_format=file_format)
    except Exception as exc:  # meshio raises many types
        raise ExportError(f"read-back of {path} failed: {exc}") from exc
    if mesh is None:
        return m
    tm = as_tetmesh(mesh)
    if m.points.shape != tm.points.shape or not np.array_equal(m.points, tm.points):
        err = np.abs(m.points - tm.points).max() if m.points.shape == tm.points.shape else m.points.shape
        raise ExportError(f"read-back of {path}: points differ (max error / shape {err})")
    blocks: dict[str, list] = {}
    for c in m.cells:
        blocks.setdefault(c.type, []).append(np.asarray(c.data))
    tets = blocks.get("tetra")
    if tets is None or len(tets) != 1 or not np.array_equal(tets[0], tm.tets):
        raise ExportError(f"read-back of {path}: tetra cells differ (blocks: {[c.type for c in m.cells]})")
    if "triangle" in blocks and not np.array_equal(np.concatenate(blocks["triangle"]), tm.surface_faces):
        raise ExportError(f"read-back of {path}: triangle cells differ")
    return m


def _check_meshio(mesh, path, **_):
    roundtrip(path, mesh)


def _check_surface(mesh, path, **_):
    from nvmg_warp.surface import read_surface_arrays

    v, f = surface_arrays(mesh)
    suffix = [s for s in Path(path).suffixes if s != ".tmp"][-1].lower()
    data = Path(path).read_bytes()
    loaded = read_surface_arrays(suffix, data)
    if loaded is None:  # not what write_surface writes: read it as any surface file
        import trimesh

        m = trimesh.load(io.BytesIO(data), file_type=suffix.lstrip("."), process=False, force="mesh")
        loaded = np.asarray(m.vertices), np.asarray(m.faces)
    tri_expected = v[f]
    tri_loaded = np.asarray(loaded[0])[np.asarray(loaded[1])]
    scale = max(float(np.abs(v).max()), 1e-12)
    if tri_loaded.shape != tri_expected.shape or not np.allclose(tri_loaded, tri_expected, rtol=0,
                                                                  atol=1e-6 * scale):
        raise ExportError(f"read-back of surface {path} differs from the mesh boundary")


def register_builtin() -> None:
    """Register the meshio and trimesh formats with :mod:`nvmg_warp.export` (called on first use)."""
    from . import register_exporter

    register_exporter("gmsh", ".msh", write_gmsh41, check=_check_meshio,
                      description="Gmsh 4.1 ascii, one tetra block, node tags 1..N (MuJoCo-loadable)")
    register_exporter("gmsh22", ".msh", write_gmsh22, check=_check_meshio,
                      description="Gmsh 2.2 ascii with volume and surface physical groups")
    register_exporter("vtu", ".vtu", write_vtu, check=_check_meshio, description="VTK XML unstructured grid")
    register_exporter("abaqus", ".inp", write_abaqus, check=_check_meshio, description="Abaqus input (C3D4)")
    register_exporter("medit", ".mesh", write_medit, check=_check_meshio, description="MEDIT .mesh")
    for fmt in ("obj", "stl", "ply"):
        register_exporter(fmt, "." + fmt, write_surface, check=_check_surface,
                          description=f"boundary surface as {fmt.upper()}")

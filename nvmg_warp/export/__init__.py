"""Exporters: a registry of file writers for tetrahedral meshes, picked by name or file suffix.

Every writer writes to a temporary file beside the destination, the file is read back and checked
(``check=True``), and only then renamed onto the final name (:mod:`nvmg_warp._io`), so a failed export
never leaves a half-written or unreadable file under the final name.

Built-in formats (see :func:`exporters`):

========== ============ ===================================================================
name       suffixes     content
========== ============ ===================================================================
gmsh       .msh         Gmsh MSH 4.1 ascii, one node block, one ``tetra`` block, node tags 1..N,
                        physical group ``volume`` (tag 1). Loads in MuJoCo's flexcomp gmsh reader.
gmsh22     .msh         Gmsh MSH 2.2 ascii, tets (physical ``volume`` = 1) + boundary triangles
                        (physical ``surface`` = 2). FEM only: MuJoCo rejects 2.2 files holding
                        triangles (``surface=False`` writes a MuJoCo-loadable tets-only 2.2).
vtu        .vtu         VTK XML unstructured grid, tets + boundary triangles, cell data ``region``.
abaqus     .inp         Abaqus input: C3D4 tets, ELSET ``VOLUME``, NSET ``SURFACE``.
medit      .mesh        MEDIT: tets (ref 1) + boundary triangles (ref 2).
obj/stl/ply .obj ...    boundary surface only, via trimesh.
mjcf       .xml         stand-alone MuJoCo scene with the mesh inline (flexcomp ``type="direct"``).
========== ============ ===================================================================
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from nvmg_warp._io import atomic_path
from nvmg_warp.errors import ExportError

__all__ = ["Exporter", "register_exporter", "exporters", "format_for_path", "export", "canonical_format",
           "output_filename", "FORMAT_ALIASES", "OUTPUT_SUFFIXES"]

#: Other names accepted for the built-in formats (``--format msh`` is gmsh 4.1).
FORMAT_ALIASES = {"msh": "gmsh", "gmsh41": "gmsh", "inp": "abaqus", "mesh": "medit", "xml": "mjcf"}

#: The one table of output file names: ``NAME + suffix`` for each format the project writes. Surface
#: formats carry ``_surface`` (they hold the boundary only); gmsh 2.2 is ``.v22.msh`` so it never
#: takes the name of the MuJoCo-loadable 4.1 file; the inline-mesh MJCF is ``.direct.xml`` so it never
#: takes the name of the scene that references the .msh.
OUTPUT_SUFFIXES = {"gmsh": ".msh", "gmsh22": ".v22.msh", "vtu": ".vtu", "abaqus": ".inp", "medit": ".mesh",
                   "obj": "_surface.obj", "stl": "_surface.stl", "ply": "_surface.ply", "mjcf": ".direct.xml"}


def canonical_format(name: str) -> str:
    """The registry name of a format or one of its :data:`FORMAT_ALIASES`; :class:`ExportError` if unknown."""
    _load_builtins()
    fmt = FORMAT_ALIASES.get(name, name)
    if fmt not in _REGISTRY:
        known = sorted(set(_REGISTRY) | set(FORMAT_ALIASES))
        raise ExportError(f"unknown format {name!r}; known: {', '.join(known)}")
    return fmt


def output_filename(name: str, fmt: str) -> str:
    """File name of the ``fmt`` output of ``name`` (:data:`OUTPUT_SUFFIXES`; else the first registered suffix)."""
    fmt = canonical_format(fmt)
    return name + OUTPUT_SUFFIXES.get(fmt, _REGISTRY[fmt].suffixes[0])


@dataclass(frozen=True)
class Exporter:
    """A registered file writer.

    Attributes:
        name: Format name (``format=`` argument of :func:`export`).
        suffixes: Lower-case file suffixes with the dot, first is the default one.
        writer: ``writer(mesh: TetMesh, path: Path, **kwargs) -> None``; writes ``path`` (a temporary
            name with the right suffix). Must not write anywhere else.
        check: Optional ``check(mesh, path) -> None`` that reads ``path`` back and raises
            :class:`~nvmg_warp.errors.ExportError` if it does not match ``mesh``.
        description: One line for listings.
    """

    name: str
    suffixes: tuple[str, ...]
    writer: Callable
    check: Callable | None = None
    description: str = ""


_REGISTRY: dict[str, Exporter] = {}
_BUILTINS_LOADED = False


def register_exporter(name: str, suffixes, writer: Callable, *, check: Callable | None = None,
                      description: str = "", overwrite: bool = False) -> Exporter:
    """Register a writer under ``name`` for the given suffixes.

    Args:
        name: Format name.
        suffixes: A suffix or a sequence of suffixes (``".msh"`` or ``"msh"``); the first registered
            exporter of a suffix is the one :func:`format_for_path` picks.
        writer: ``writer(mesh, path, **kwargs)``.
        check: Optional read-back check ``check(mesh, path)``.
        description: One-line description.
        overwrite: Replace an exporter already registered under ``name``.

    Returns:
        The registered :class:`Exporter`.
    """
    if isinstance(suffixes, str):
        suffixes = (suffixes,)
    sfx = tuple(s.lower() if s.startswith(".") else "." + s.lower() for s in suffixes)
    if not sfx:
        raise ValueError("an exporter needs at least one suffix")
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"exporter {name!r} is already registered")
    exp = Exporter(name=name, suffixes=sfx, writer=writer, check=check, description=description)
    _REGISTRY[name] = exp
    return exp


def _load_builtins() -> None:
    global _BUILTINS_LOADED
    if _BUILTINS_LOADED:
        return
    _BUILTINS_LOADED = True
    from . import meshio_io, mjcf

    meshio_io.register_builtin()
    mjcf.register_builtin()


def exporters() -> dict[str, Exporter]:
    """All registered exporters by name (built-ins included)."""
    _load_builtins()
    return dict(_REGISTRY)


def format_for_path(path: str | os.PathLike) -> str:
    """The format name chosen for ``path`` by its suffix (``.msh`` -> ``gmsh``, i.e. MSH 4.1)."""
    _load_builtins()
    suffix = Path(path).suffix.lower()
    for exp in _REGISTRY.values():
        if suffix in exp.suffixes:
            return exp.name
    known = sorted({s for e in _REGISTRY.values() for s in e.suffixes})
    raise ExportError(f"no exporter for suffix {suffix!r} of {path}; known suffixes: {', '.join(known)}")


def export(mesh, path: str | os.PathLike, format: str | None = None, *, check: bool = True, **kwargs) -> Path:
    """Write ``mesh`` to ``path`` atomically, then read it back and check it.

    Args:
        mesh: A :class:`~nvmg_warp.mesh.TetMesh` or anything with ``points`` (V,3) [m], ``tets``
            (T,4) and optionally ``surface_faces`` (F,3) (e.g. :class:`~nvmg_warp.sim.SimBody`).
        path: Destination file.
        format: Exporter name; ``None`` picks it from the suffix of ``path``.
        check: Read the written file back and compare (points and cells identical) before it is
            renamed onto ``path``.
        **kwargs: Passed to the writer.

    Returns:
        ``Path(path)``.

    Raises:
        ExportError: Unknown format, a writer failure, or a failed read-back check.
    """
    _load_builtins()
    from .meshio_io import as_tetmesh

    name = format if format is not None else format_for_path(path)
    exp = _REGISTRY.get(name)
    if exp is None:
        raise ExportError(f"unknown export format {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    tm = as_tetmesh(mesh)
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            exp.writer(tm, tmp, **kwargs)
            if check and exp.check is not None:
                exp.check(tm, tmp)
    except ExportError:
        raise
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise ExportError(f"writing {path} as {name}: {exc}") from exc
    return path

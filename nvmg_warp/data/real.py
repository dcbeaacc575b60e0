"""Real meshes: folders of mesh files (ShapeNet, any trimesh format) and meshes shipped in PyPI packages.

:func:`load_mesh_folder` never skips a file silently: unreadable files are returned in
``FolderMeshes.failed`` with the reason (the CLI prints them and exits 1); ``strict=True`` raises on the
first one instead.

:func:`collect_package_meshes` copies the mesh assets of an installed package into a folder with a
``SOURCES.json`` noting package, version and license. Known packages and their licenses are in
:data:`PACKAGE_SOURCES`; nothing is downloaded here: the package must already be installed.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nvmg_warp._io import write_text_atomic
from nvmg_warp.errors import InvalidMeshError, NvmgError

#: File suffixes treated as meshes (trimesh readers; .msh/.vtu/.mesh through meshio).
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf", ".dae", ".3mf")

#: Packages known to ship meshes: (asset folders inside the package, license note).
PACKAGE_SOURCES: dict[str, dict[str, str]] = {
    "pybullet_data": {
        "pip": "pybullet",
        "license": "pybullet: zlib license; bundled assets are mostly zlib/BSD (see each asset folder)",
    },
    "dm_control": {
        "pip": "dm_control",
        "license": "Apache-2.0 (DeepMind Control Suite assets)",
    },
    "robosuite": {
        "pip": "robosuite",
        "license": "MIT (robosuite assets)",
    },
    "gym": {"pip": "gym", "license": "MIT (gym MuJoCo assets)"},
    "gymnasium": {"pip": "gymnasium", "license": "MIT (Gymnasium MuJoCo assets)"},
}


@dataclass
class FolderMeshes:
    """Meshes read from a folder.

    Attributes:
        paths: Files read, in sorted order.
        meshes: ``(vertices (V, 3) float64, faces (F, 3) int64)`` per file, in the file's unit.
        failed: ``(path, reason)`` for every file that could not be read as a triangle surface.
    """

    paths: list[Path] = field(default_factory=list)
    meshes: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)


def list_mesh_files(root: str | os.PathLike, *, recursive: bool = True) -> list[Path]:
    """Sorted mesh files (by :data:`MESH_SUFFIXES`) under ``root``.

    Raises:
        NvmgError: ``root`` is not a folder, or holds no mesh file.
    """
    root = Path(root)
    if not root.is_dir():
        raise NvmgError(f"not a folder: {root}")
    pattern = "**/*" if recursive else "*"
    files = sorted(p for p in root.glob(pattern) if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    if not files:
        raise NvmgError(f"no mesh files ({', '.join(MESH_SUFFIXES)}) under {root}")
    return files


def load_mesh_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read one triangle surface (all parts of a scene concatenated).

    Returns:
        ``(vertices (V, 3) float64, faces (F, 3) int64)``.

    Raises:
        InvalidMeshError: Unreadable, empty or non-triangle file.
    """
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for bad files
        raise InvalidMeshError(f"{path}: cannot read ({type(exc).__name__}: {exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InvalidMeshError(f"{path}: no triangles")
    from nvmg_warp.surface import validate_surface

    try:
        return validate_surface(loaded.vertices, loaded.faces)
    except InvalidMeshError as exc:
        raise InvalidMeshError(f"{path}: {exc}") from exc


def load_mesh_folder(
    root: str | os.PathLike, *, recursive: bool = True, strict: bool = False
) -> FolderMeshes:
    """Read every mesh file under ``root``.

    Args:
        root: Folder (ShapeNet layout ``<synset>/<model>/models/model_normalized.obj`` works).
        recursive: Descend into sub-folders.
        strict: Raise on the first unreadable file instead of listing it in ``failed``.

    Returns:
        :class:`FolderMeshes` with the readable meshes and the failures.
    """
    out = FolderMeshes()
    for path in list_mesh_files(root, recursive=recursive):
        try:
            mesh = load_mesh_file(path)
        except InvalidMeshError as exc:
            if strict:
                raise
            out.failed.append((path, str(exc)))
            continue
        out.paths.append(path)
        out.meshes.append(mesh)
    return out


def package_mesh_files(package: str) -> tuple[Path, list[Path]]:
    """The installed package's folder and the mesh files inside it.

    Raises:
        NvmgError: The package is not installed (with the pip command that provides it).
    """
    info = PACKAGE_SOURCES.get(package, {"pip": package})
    try:
        mod = importlib.import_module(package)
    except ImportError as exc:
        raise NvmgError(
            f"package {package!r} is not installed: pip install {info['pip']} "
            f"(known sources: {', '.join(PACKAGE_SOURCES)})"
        ) from exc
    if getattr(mod, "__file__", None):
        root = Path(mod.__file__).parent
    else:  # namespace package
        root = Path(next(iter(mod.__path__)))
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    return root, files


def collect_package_meshes(
    package: str, out_dir: str | os.PathLike, *, limit: int | None = None
) -> list[dict]:
    """Copy the meshes of an installed package into ``out_dir/<package>/...`` and note their license.

    Writes ``out_dir/SOURCES.json`` (appending to existing entries) with, per file, the original
    path, package, version and license note.

    Returns:
        The new entries ``{"file", "origin", "package", "version", "license"}``.

    Raises:
        NvmgError: Package absent, or it ships no mesh files.
    """
    root, files = package_mesh_files(package)
    if not files:
        raise NvmgError(f"package {package!r} ({root}) ships no mesh files")
    if limit is not None:
        files = files[:limit]
    info = PACKAGE_SOURCES.get(package, {"pip": package, "license": "unknown: check the package metadata"})
    try:
        version = importlib.metadata.version(info["pip"])
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    out = Path(out_dir)
    entries = []
    for f in files:
        rel = f.relative_to(root)
        dest = out / package / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dest)
        entries.append(
            {
                "file": (Path(package) / rel).as_posix(),
                "origin": str(f),
                "package": info["pip"],
                "version": version,
                "license": info["license"],
            }
        )
    sources = out / "SOURCES.json"
    old = json.loads(sources.read_text(encoding="utf-8")) if sources.exists() else []
    seen = {e["file"] for e in entries}
    write_text_atomic(sources, json.dumps([e for e in old if e["file"] not in seen] + entries, indent=1))
    return entries

"""Load sets of point clouds for the generation metrics: folders of meshes, ``.npy`` clouds, ``.npz`` batches.

Accepted inputs of :func:`load_point_sets`:

* a folder holding any mix of
  - surface meshes (``.obj .stl .ply .off .glb .gltf``, read by trimesh): ``points`` points sampled
    uniformly by area on the surface, seeded;
  - tet meshes (``.vtu .msh .mesh .vtk``, read by meshio): the same, on their boundary triangles;
  - ``.npy`` arrays of shape (N, 3) (one cloud) or (K, N, 3) (a batch);
  - ``.npz`` files whose arrays are (N, 3) or (K, N, 3) (arrays sorted by key);
* a single ``.npz`` / ``.npy`` file.

Clouds whose point count is not ``points`` are subsampled without replacement (more points) or
with replacement (fewer), seeded; pass ``points=None`` to keep them as they are. Files are read in
sorted name order, so that seeds give the same sample on every machine.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nvmg_warp.errors import InvalidMeshError, NvmgError

from .distances import MetricInputError

SURFACE_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
TET_SUFFIXES = (".vtu", ".msh", ".mesh", ".vtk")
ARRAY_SUFFIXES = (".npy", ".npz")
#: Seed offset of the reference set, so that its sampling never reuses a seed of the sample set.
REFERENCE_SEED_OFFSET = 1_000_003


def _resample(cloud: np.ndarray, points: int | None, rng: np.random.Generator, name: str) -> np.ndarray:
    cloud = np.asarray(cloud, dtype=np.float64)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
        raise MetricInputError(f"{name}: expected a point cloud (N>0, 3), got shape {cloud.shape}")
    if not np.isfinite(cloud).all():
        raise MetricInputError(f"{name}: contains NaN/inf coordinates")
    if points is None or len(cloud) == points:
        return cloud
    idx = rng.choice(len(cloud), size=points, replace=len(cloud) < points)
    return cloud[idx]


def _surface_of_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V,3) f64 and triangles (F,3) of a surface or (boundary of a) tet mesh file."""
    suffix = path.suffix.lower()
    if suffix in TET_SUFFIXES:
        import meshio

        from nvmg_warp.mesh import boundary_faces

        try:
            m = meshio.read(path)
        except Exception as exc:  # meshio raises many types
            raise InvalidMeshError(f"{path}: cannot read ({exc})") from None
        tets = [c.data for c in m.cells if c.type == "tetra"]
        if tets:
            return np.asarray(m.points, np.float64), boundary_faces(np.concatenate(tets))
        tris = [c.data for c in m.cells if c.type == "triangle"]
        if not tris:
            raise InvalidMeshError(f"{path}: no tetra or triangle cells")
        return np.asarray(m.points, np.float64), np.concatenate(tris)
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:
        raise InvalidMeshError(f"{path}: cannot read ({exc})") from None
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def sample_surface_points(vertices, faces, points: int = 2048, *, seed: int = 0) -> np.ndarray:
    """Sample points uniformly by area on a triangle surface, seeded.

    Args:
        vertices: Surface vertex positions [m], shape (V, 3).
        faces: Triangles, shape (F, 3), integer.
        points: Number of points.
        seed: Random seed.

    Returns:
        Points [m], shape (points, 3), float64.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or v.ndim != 2 or v.shape[1] != 3:
        raise InvalidMeshError(f"expected (V,3) vertices and (F>0,3) faces, got {v.shape}, {f.shape}")
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0.0:
        raise InvalidMeshError("surface has zero (or non-finite) area: cannot sample points")
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(f), size=points, p=area / total)
    u = rng.random((points, 2))
    flip = u.sum(1) > 1.0
    u[flip] = 1.0 - u[flip]
    t = tri[fi]
    return t[:, 0] + u[:, :1] * (t[:, 1] - t[:, 0]) + u[:, 1:] * (t[:, 2] - t[:, 0])


def _arrays_of(path: Path) -> list[np.ndarray]:
    try:
        if path.suffix.lower() == ".npy":
            arrs = [np.load(path, allow_pickle=False)]
        else:
            with np.load(path, allow_pickle=False) as z:
                arrs = [np.asarray(z[k]) for k in sorted(z.files)]
    except (OSError, ValueError) as exc:
        raise MetricInputError(f"{path}: cannot read ({exc})") from None
    out = []
    for a in arrs:
        if a.ndim == 2 and a.shape[1] == 3:
            out.append(a)
        elif a.ndim == 3 and a.shape[2] == 3:
            out.extend(list(a))
        else:
            raise MetricInputError(f"{path}: expected arrays of shape (N, 3) or (K, N, 3), got {a.shape}")
    return out


def list_shape_files(folder: str | Path) -> list[Path]:
    """Files of ``folder`` (not recursive) that :func:`load_point_sets` reads, sorted by name."""
    folder = Path(folder)
    suffixes = SURFACE_SUFFIXES + TET_SUFFIXES + ARRAY_SUFFIXES
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)


def load_point_sets(path: str | Path, *, points: int | None = 2048, seed: int = 0) -> np.ndarray:
    """Load a set of point clouds from a folder or an ``.npz``/``.npy`` file.

    Args:
        path: Folder or file (see the module docstring for the formats).
        points: Points per cloud (sampled on meshes, resampled for arrays); None keeps array clouds
            as stored (they must then all have the same count; meshes need a count).
        seed: Seed; cloud ``i`` uses ``seed + i`` so adding files does not change earlier clouds.

    Returns:
        Clouds [m], shape (K, points, 3), float64.

    Raises:
        MetricInputError: Missing path, no readable shape, wrong array shapes, unequal point counts.
        InvalidMeshError: A mesh file cannot be read or has no area.
    """
    path = Path(path)
    if not path.exists():
        raise MetricInputError(f"{path}: no such file or folder")
    files = list_shape_files(path) if path.is_dir() else [path]
    if path.is_file() and path.suffix.lower() not in SURFACE_SUFFIXES + TET_SUFFIXES + ARRAY_SUFFIXES:
        raise MetricInputError(f"{path}: unsupported file type (expected a folder, .npz, .npy or a mesh)")
    clouds: list[np.ndarray] = []
    for f in files:
        if f.suffix.lower() in ARRAY_SUFFIXES:
            for a in _arrays_of(f):
                rng = np.random.default_rng(seed + len(clouds))
                clouds.append(_resample(a, points, rng, str(f)))
        else:
            if points is None:
                raise MetricInputError(f"{f}: meshes need a point count (points=None given)")
            v, tri = _surface_of_file(f)
            try:
                clouds.append(sample_surface_points(v, tri, points, seed=seed + len(clouds)))
            except NvmgError as exc:
                raise InvalidMeshError(f"{f}: {exc}") from None
    if not clouds:
        raise MetricInputError(f"{path}: no point clouds or meshes found "
                               f"(looked for {', '.join(SURFACE_SUFFIXES + TET_SUFFIXES + ARRAY_SUFFIXES)})")
    counts = {len(c) for c in clouds}
    if len(counts) > 1:
        raise MetricInputError(f"{path}: clouds have different point counts {sorted(counts)}; "
                               "pass a point count")
    return np.stack(clouds)


__all__ = ["load_point_sets", "sample_surface_points", "list_shape_files"]

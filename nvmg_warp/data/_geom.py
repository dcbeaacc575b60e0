"""Solid primitives and booleans on top of ``manifold3d`` for the procedural shape families.

Every primitive returns a ``manifold3d.Manifold`` (a closed, oriented 2-manifold solid). Parts are
combined with :func:`union` (an exact mesh boolean), so the result is one watertight surface rather
than a soup of overlapping parts. Coordinates are unitless model units (the generators normalise to
the unit cube at the end); the frame is y-up, x = width, z = depth (front at +z), as in ShapeNet.
"""

from __future__ import annotations

from collections.abc import Sequence

import manifold3d as m3d
import numpy as np
import trimesh

Manifold = m3d.Manifold

#: circular segments of round primitives: enough for a 64^3 voxelization, few enough to stay fast.
SEGMENTS = 20


def _frame(direction: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) whose third column is the unit vector ``direction``."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def _affine(rot: np.ndarray, trans: Sequence[float]) -> np.ndarray:
    out = np.zeros((3, 4))
    out[:, :3] = rot
    out[:, 3] = trans
    return out


def box(center: Sequence[float], size: Sequence[float]) -> Manifold:
    """Axis-aligned box of the given full ``size`` (3,) centred at ``center`` (3,)."""
    return Manifold.cube(tuple(float(s) for s in size), center=True).translate(
        tuple(float(c) for c in center)
    )


def rotated_box(center: Sequence[float], size: Sequence[float], rot: np.ndarray) -> Manifold:
    """Box of full ``size`` rotated by ``rot`` (3, 3) about its centre, then moved to ``center``."""
    return Manifold.cube(tuple(float(s) for s in size), center=True).transform(_affine(rot, center))


def rot_x(angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +x by ``angle`` [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +y by ``angle`` [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) about +z by ``angle`` [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def cylinder(
    p0: Sequence[float],
    p1: Sequence[float],
    radius: float,
    radius_top: float | None = None,
    *,
    segments: int = SEGMENTS,
    extend: float = 0.0,
) -> Manifold:
    """Cylinder (or cone frustum) from point ``p0`` to point ``p1``.

    Args:
        p0: Start point (3,).
        p1: End point (3,).
        radius: Radius at ``p0``.
        radius_top: Radius at ``p1`` (default: ``radius``).
        segments: Circular segments.
        extend: Length added beyond both ends, so that joined parts overlap instead of touching.
    """
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    rot = _frame(d)
    top = radius if radius_top is None else radius_top
    cyl = Manifold.cylinder(length + 2 * extend, float(radius), float(top), segments)
    start = p0 - extend * d / length
    return cyl.transform(_affine(rot, start))


def ellipsoid(center: Sequence[float], radii: Sequence[float], *, segments: int = SEGMENTS) -> Manifold:
    """Axis-aligned ellipsoid with semi-axes ``radii`` (3,)."""
    return (
        Manifold.sphere(1.0, segments)
        .scale(tuple(float(r) for r in radii))
        .translate(tuple(float(c) for c in center))
    )


def sphere(center: Sequence[float], radius: float, *, segments: int = SEGMENTS) -> Manifold:
    """Sphere of ``radius`` at ``center``."""
    return Manifold.sphere(float(radius), segments).translate(tuple(float(c) for c in center))


def torus(
    center: Sequence[float],
    major: float,
    minor: float,
    *,
    rot: np.ndarray | None = None,
    segments: int = SEGMENTS,
) -> Manifold:
    """Torus around the local z axis (major radius ``major``, tube radius ``minor``), then rotated."""
    cs = m3d.CrossSection.circle(float(minor), max(8, segments // 2)).translate((float(major), 0.0))
    tor = Manifold.revolve(cs, segments)
    return tor.transform(_affine(np.eye(3) if rot is None else rot, center))


def prism(polygon: np.ndarray, thickness: float, *, axis: str = "y", offset: float = 0.0) -> Manifold:
    """Extrude a 2-D ``polygon`` (P, 2) (counter-clockwise) by ``thickness``.

    With ``axis="y"`` the polygon (u, v) lies in the (x, -z) plane and the prism spans
    ``y in [offset, offset + thickness]``; with ``axis="z"`` it lies in (x, y) and spans z; with
    ``axis="x"`` it lies in (-z, y) and spans x.
    """
    cs = m3d.CrossSection([np.asarray(polygon, dtype=float)])
    solid = Manifold.extrude(cs, float(thickness))  # polygon in (x, y), extruded along +z
    if axis == "z":
        return solid.translate((0.0, 0.0, offset))
    if axis == "y":
        # proper rotation: local (x, y, z) -> world (x, -z, y); the polygon's second coordinate maps to -z.
        rot = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=float)
        return solid.transform(_affine(rot, (0.0, offset, 0.0)))
    if axis == "x":
        # local (x, y, z) -> world (z, y, -x): the polygon lies in (-z, y), extruded along +x.
        rot = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=float)
        return solid.transform(_affine(rot, (offset, 0.0, 0.0)))
    raise ValueError(f"axis must be 'x', 'y' or 'z', got {axis!r}")


def rounded_rect(width: float, depth: float, radius: float, *, segments: int = 6) -> np.ndarray:
    """Counter-clockwise outline (P, 2) of a ``width`` x ``depth`` rectangle with rounded corners."""
    radius = float(min(radius, 0.5 * width - 1e-6, 0.5 * depth - 1e-6))
    pts = []
    corners = [
        (0.5 * width - radius, 0.5 * depth - radius, 0.0),
        (-0.5 * width + radius, 0.5 * depth - radius, 90.0),
        (-0.5 * width + radius, -0.5 * depth + radius, 180.0),
        (0.5 * width - radius, -0.5 * depth + radius, 270.0),
    ]
    for cx, cy, a0 in corners:
        for t in np.linspace(0.0, 90.0, segments):
            a = np.radians(a0 + t)
            pts.append((cx + radius * np.cos(a), cy + radius * np.sin(a)))
    return np.asarray(pts)


def ellipse(width: float, depth: float, *, segments: int = 28) -> np.ndarray:
    """Counter-clockwise outline (P, 2) of an axis-aligned ellipse with full extents ``width`` x ``depth``."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    return np.stack([0.5 * width * np.cos(a), 0.5 * depth * np.sin(a)], axis=1)


def hull(parts: Sequence[Manifold]) -> Manifold:
    """Convex hull of several solids."""
    return Manifold.batch_hull(list(parts))


def union(parts: Sequence[Manifold]) -> Manifold:
    """Exact boolean union of solids (overlapping parts merge into one surface)."""
    parts = [p for p in parts if p is not None and not p.is_empty()]
    return Manifold.batch_boolean(parts, m3d.OpType.Add)


def subtract(base: Manifold, cutters: Sequence[Manifold]) -> Manifold:
    """Boolean difference ``base - union(cutters)``."""
    cutters = [c for c in cutters if c is not None and not c.is_empty()]
    if not cutters:
        return base
    return Manifold.batch_boolean([base, *cutters], m3d.OpType.Subtract)


def component_count(solid: Manifold) -> int:
    """Number of connected solid bodies."""
    return len(solid.decompose())


def to_trimesh(solid: Manifold) -> trimesh.Trimesh:
    """Convert to a ``trimesh.Trimesh`` (vertices float64, faces int64), without reprocessing."""
    mesh = solid.to_mesh()
    vertices = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def normalize_to_unit_cube(vertices: np.ndarray) -> np.ndarray:
    """Move ``vertices`` (V, 3) so the bounding box is centred in [0,1]^3 with longest side 1."""
    lo = vertices.min(axis=0)
    hi = vertices.max(axis=0)
    scale = float((hi - lo).max())
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError("degenerate vertices: zero-size bounding box")
    return (vertices - 0.5 * (lo + hi)) / scale + 0.5

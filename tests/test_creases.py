"""Crease flips after the close fit (nvmg_warp.creases): one tet added or removed per surface edge flip,
flip-free, manifold, closer to the input's sharp edges."""

from __future__ import annotations

import numpy as np
import pytest
from test_fidelity import _edge_error, box

from nvmg_warp import creases
from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.creases import _surface_edges, flip_creases, flip_template
from nvmg_warp.mesh import TetMesh
from nvmg_warp.quality import self_intersections, surface_topology
from nvmg_warp.targets import fit_surface
from nvmg_warp.voxelize import voxelize_mesh


def _det(p, t):
    t = np.asarray(t, dtype=np.int64)
    return np.einsum("ij,ij->i", p[t[:, 1]] - p[t[:, 0]], np.cross(p[t[:, 2]] - p[t[:, 0]], p[t[:, 3]] - p[t[:, 0]]))


def _faces_set(f):
    """Oriented triangles as a set of cyclically normalised tuples."""
    out = set()
    for a, b, c in np.asarray(f, dtype=np.int64):
        k = int(np.argmin([a, b, c]))
        t = [a, b, c][k:] + [a, b, c][:k]
        out.add(tuple(int(x) for x in t))
    return out


@pytest.fixture(scope="module")
def fitted():
    v, f = box(deg=(23.0, 31.0, 17.0))
    grid = voxelize_mesh(v, f, 20, device="cpu")  # 6 convex crease flips at this size (several at 12-24)
    tpl, res, si, info = fit_surface(grid, v, f, device="cpu", seed=0)
    assert len(si) == 0 and not info["fallback"]
    return v, f, tpl, res


def test_flips_keep_the_mesh_valid_and_follow_the_edges(fitted):
    v, f, tpl, res = fitted
    p = res.points
    cp = SurfaceClosestPoint(v, f, device="cpu")
    tets, faces, source, rep = flip_creases(p, tpl.mesh.tets, tpl.surface_faces, cp, tpl.cell_size,
                                            template_points=tpl.mesh.points)
    assert rep.added + rep.removed > 0, rep
    assert len(tets) == len(tpl.mesh.tets) + rep.added - rep.removed
    # flip-free exactly: no vertex moved, every tet (old and added) positive in float64
    assert (_det(p, tets) > 0).all()
    # the boundary returned is the boundary of the tets, oriented outward, and a closed 2-manifold
    assert _faces_set(faces) == _faces_set(TetMesh(p, tets).boundary_faces())
    topo = surface_topology(faces, len(p))
    assert topo["manifold"] and topo["watertight"] and topo["consistently_oriented"]
    assert len(self_intersections(p, faces)) == 0
    # the worst tet is no worse than before (an added tet meets the mesh's own worst AR and dihedral)
    from nvmg_warp.quality import dihedral_angles, tet_aspect_ratio

    assert tet_aspect_ratio(p, tets).max() <= tet_aspect_ratio(p, tpl.mesh.tets).max() + 1e-12
    assert dihedral_angles(p, tets).min() >= dihedral_angles(p, tpl.mesh.tets).min() - 1e-12
    # an added tet's source is a tet it shares a face with
    assert source.min() >= 0 and source.max() < len(tpl.mesh.tets)
    # nearer the box's edges: the largest edge-point distance does not grow, and the surface gets closer
    seg = _box_edges(v)
    assert _edge_error(seg, p, faces) <= _edge_error(seg, p, tpl.surface_faces) + 1e-12
    assert _mean_edge_distance(seg, p, faces) < _mean_edge_distance(seg, p, tpl.surface_faces)


def _box_edges(v):
    """The 12 edges of a box from :func:`box` (vertex i, j differ in one bit)."""
    return np.array([[v[i], v[i | (1 << k)]] for i in range(8) for k in range(3) if not i & (1 << k)])


def _mean_edge_distance(seg, p, faces):
    t = np.linspace(0, 1, 41)[:, None]
    q = np.concatenate([a + t * (b - a) for a, b in seg])
    c = SurfaceClosestPoint(p, faces, device="cpu")(q)
    return float(np.linalg.norm(c - q, axis=1).mean())


def test_flip_template_updates_the_template(fitted):
    v, f, tpl, res = fitted
    t2, r2, rep = flip_template(tpl, res, v, f, device="cpu")
    assert rep.added + rep.removed > 0
    assert len(t2.mesh.tets) == len(t2.voxel_index)
    assert np.array_equal(t2.surface_faces, t2.mesh.surface_faces)
    assert np.array_equal(t2.surface_vertices, np.unique(t2.surface_faces))
    assert np.array_equal(t2.mesh.points, tpl.mesh.points)  # the template positions stay
    assert r2.min_det_ratio > 0
    assert r2.min_det_ratio == pytest.approx(_det(r2.points, t2.mesh.tets).min() / tpl.cell_size ** 3)


def test_no_flip_where_nothing_is_gained(fitted):
    v, f, tpl, res = fitted
    cp = SurfaceClosestPoint(v, f, device="cpu")
    # a gain no flip can meet (new error below 0 x the old) changes nothing
    tets, faces, _, rep = flip_creases(res.points, tpl.mesh.tets, tpl.surface_faces, cp, tpl.cell_size, gain=0.0)
    assert rep.added == rep.removed == 0
    assert np.array_equal(tets, tpl.mesh.tets) and _faces_set(faces) == _faces_set(tpl.surface_faces)


def test_concave_crease_removes_the_bridging_tet():
    """An L-shaped solid (a concave edge along y at x = 0, z = 0): flips there keep the mesh valid and
    never move the surface away from the input."""
    import trimesh

    a = trimesh.creation.box(extents=(2.0, 1.0, 1.0))
    a.apply_translation((0.0, 0.0, -0.5))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b.apply_translation((-0.5, 0.0, 0.5))
    u = trimesh.boolean.union([a, b], engine="manifold")
    v, f = np.asarray(u.vertices, dtype=np.float64), np.asarray(u.faces, dtype=np.int64)
    grid = voxelize_mesh(v, f, 12, device="cpu")
    tpl, res, si, info = fit_surface(grid, v, f, device="cpu", seed=0)
    p = res.points
    tets, faces, _, rep = flip_creases(p, tpl.mesh.tets, tpl.surface_faces, SurfaceClosestPoint(v, f, device="cpu"),
                                       tpl.cell_size, template_points=tpl.mesh.points)
    assert (_det(p, tets) > 0).all()
    assert _faces_set(faces) == _faces_set(TetMesh(p, tets).boundary_faces())
    assert surface_topology(faces, len(p))["manifold"]
    # the flips never make the surface farther from the input (Chamfer of samples, output -> input)
    from nvmg_warp.quality import chamfer_distance

    assert chamfer_distance((p, faces), (v, f)) <= chamfer_distance((p, tpl.surface_faces), (v, f)) * 1.001


def test_removal_undoes_an_addition(fitted):
    """Against the unflipped surface as the input, every added tet bridges a 'valley' of that surface: the
    flips remove exactly the tets they added before and give back the original tets and boundary."""
    v, f, tpl, res = fitted
    p = res.points
    t1, f1, _, rep1 = flip_creases(p, tpl.mesh.tets, tpl.surface_faces, SurfaceClosestPoint(v, f, device="cpu"),
                                   tpl.cell_size)
    assert rep1.added > 0 and rep1.removed == 0
    back = SurfaceClosestPoint(p, tpl.surface_faces, device="cpu")
    t2, f2, _, rep2 = flip_creases(p, t1, f1, back, tpl.cell_size)
    assert rep2.removed == rep1.added and rep2.added == 0
    assert {tuple(sorted(t)) for t in t2.tolist()} == {tuple(sorted(t)) for t in tpl.mesh.tets.tolist()}
    assert _faces_set(f2) == _faces_set(tpl.surface_faces)


def test_surface_edges_pairs_each_edge_once():
    # a tetrahedron's boundary: 6 edges, each with its two faces, the first holding a -> b
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    a, b, f1, f2 = _surface_edges(f)
    assert len(a) == 6 and len({(int(x), int(y)) for x, y in zip(a, b)}) == 6
    for x, y, i, j in zip(a, b, f1, f2):
        assert {x, y} <= set(f[i]) and {x, y} <= set(f[j]) and i != j


def test_switch_off(monkeypatch):
    from nvmg_warp.pipeline import mesh_surface

    v, f = box()
    on = mesh_surface(v, f, resolution=20, device="cpu", quality=False)
    monkeypatch.setattr(creases, "ENABLED", False)
    off = mesh_surface(v, f, resolution=20, device="cpu", quality=False)
    assert "crease_flips" in on.timings and "crease_flips" not in off.timings
    n = on.timings["crease_tets_added"] - on.timings["crease_tets_removed"]
    assert on.mesh.tet_count == off.mesh.tet_count + n
    assert (_det(on.mesh.points, on.mesh.tets) > 0).all()


def test_face_owner_with_large_vertex_ids():
    """Face lookups stay exact with vertex ids near a million (4-vertex int64 codes would overflow there)."""
    from nvmg_warp.creases import _face_owner

    base = 999_000
    tets = base + np.array([[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5]])
    tris = base + np.array([[4, 2, 1], [0, 2, 1], [5, 4, 3], [1, 3, 0]])  # each a face of one tet only
    assert _face_owner(tets, tris).tolist() == [1, 0, 2, 0]
    with pytest.raises(ValueError, match="face codes"):
        _face_owner(np.array([[0, 1, 2, 3_000_000]]), np.array([[0, 1, 2]]))


def test_tet_range_holds_the_count(fitted):
    """Under a tet budget the flips keep the count within the range they are given."""
    v, f, tpl, res = fitted
    cp = SurfaceClosestPoint(v, f, device="cpu")
    n = len(tpl.mesh.tets)
    free = flip_creases(res.points, tpl.mesh.tets, tpl.surface_faces, cp, tpl.cell_size)[3]
    assert free.added - free.removed > 2  # the box only adds here
    for hi in (n, n + 2):
        tets, _, _, rep = flip_creases(res.points, tpl.mesh.tets, tpl.surface_faces, cp, tpl.cell_size,
                                       tet_range=(n - 5, hi))
        assert n - 5 <= len(tets) <= hi and rep.added - rep.removed == len(tets) - n


def test_budget_path_passes_the_range(monkeypatch):
    from nvmg_warp.options import MeshOptions
    from nvmg_warp.pipeline import BUDGET_TOLERANCE, _budget_range, generate_sim_body

    lo, hi = _budget_range(1000)
    assert (lo, hi) == (900, 1100) and BUDGET_TOLERANCE == 0.10
    seen = []
    real = creases.flip_template

    def spy(*args, **kw):  # records the range, then runs the real flips
        seen.append(kw.get("tet_range"))
        return real(*args, **kw)

    monkeypatch.setattr(creases, "flip_template", spy)
    v, f = box()
    body = generate_sim_body((v, f), MeshOptions(target_tets=1000, device="cpu"), size=0.08)
    assert seen and all(r == (900, 1100) for r in seen)
    assert lo <= len(body.tets) <= hi

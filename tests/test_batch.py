"""Batched deformation (issue 16 goal 2): many templates in one problem give each shape's result alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from nvmg_warp.batch import BatchProblem, _concat_topology, deform_batch, mesh_surfaces_batch
from nvmg_warp.closest import SurfaceClosestPoint
from nvmg_warp.config import DeformConfig
from nvmg_warp.errors import ConfigError, InvertedTetError
from nvmg_warp.optim import deform, problem_topology
from nvmg_warp.pipeline import _voxelize, mesh_surface
from nvmg_warp.tetra import voxels_to_tets


def _surfaces():
    ball = trimesh.creation.icosphere(2, radius=1.0)
    brick = trimesh.creation.box((1.0, 2.0, 0.6))
    brick.apply_translation([5.0, -3.0, 2.0])  # another frame
    capsule = trimesh.creation.capsule(height=1.0, radius=0.4)
    ring = trimesh.creation.torus(1.0, 0.35, major_sections=24, minor_sections=12)
    ring.apply_scale(3.0)  # another scale
    return [(np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces)) for m in (ball, brick, capsule, ring)]


@pytest.fixture(scope="module")
def shapes():
    out = []
    for v, f in _surfaces():
        tpl = voxels_to_tets(_voxelize(v, f, resolution=10, pitch=None, padding=1, device="cpu"))
        out.append((v, f, tpl))
    return out


def _inverted(points, tets) -> int:
    a = points[tets[:, 0]]
    d = np.einsum("ij,ij->i", points[tets[:, 1]] - a, np.cross(points[tets[:, 2]] - a, points[tets[:, 3]] - a))
    return int((d <= 0).sum())


def test_batch_equals_one_at_a_time(shapes):
    cfg = DeformConfig(steps=15)
    seeds = [3, 5, 7, 11]
    batch = deform_batch([s[2] for s in shapes], [SurfaceClosestPoint(s[0], s[1], device="cpu") for s in shapes],
                         config=cfg, device="cpu", seeds=seeds)
    assert len(batch) == len(shapes)
    for (v, f, tpl), seed, rb in zip(shapes, seeds, batch):
        alone = deform(tpl, SurfaceClosestPoint(v, f, device="cpu"), config=cfg, device="cpu", seed=seed, threads=1,
                       graph=False)
        # the same arithmetic in the same order on the CPU backend: equal bit for bit
        np.testing.assert_array_equal(rb.points, alone.points)
        assert rb.min_det_ratio == alone.min_det_ratio > 0
        assert _inverted(rb.points, np.asarray(tpl.mesh.tets)) == 0
        assert np.abs(rb.points - tpl.mesh.points).max() > 1e-3 * tpl.cell_size  # it did move


def test_batch_seeds_matter(shapes):
    cfg = DeformConfig(steps=4)
    tpls = [shapes[0][2], shapes[0][2]]
    cps = [(shapes[0][0], shapes[0][1])] * 2
    a, b = deform_batch(tpls, cps, config=cfg, device="cpu", seeds=[1, 2])
    c, d = deform_batch(tpls, cps, config=cfg, device="cpu", seeds=1)
    assert not np.array_equal(a.points, b.points)  # each shape its own noise stream
    np.testing.assert_array_equal(c.points, d.points)
    np.testing.assert_array_equal(a.points, c.points)


@pytest.mark.parametrize("quality", [False, True])
def test_batch_snap_equals_one_at_a_time(shapes, quality):
    cfg = DeformConfig(steps=6, snap_final=True, relaxation=1.0 if quality else 0.0,
                       snap_max_aspect=4.5 if quality else 0.0, snap_min_dihedral=12.0 if quality else 0.0)
    sub = shapes[:3]
    batch = deform_batch([s[2] for s in sub], [(s[0], s[1]) for s in sub], config=cfg, device="cpu", seeds=[0, 1, 2])
    for b, ((v, f, tpl), rb) in enumerate(zip(sub, batch)):
        alone = deform(tpl, SurfaceClosestPoint(v, f, device="cpu"), config=cfg, device="cpu", seed=b, threads=1)
        np.testing.assert_array_equal(rb.points, alone.points)
        assert rb.min_det_ratio > 0
        if quality:
            assert rb.self_intersections is not None and len(rb.self_intersections) == len(alone.self_intersections)


def test_concatenated_topology_is_the_union_topology(shapes):
    tpls = [s[2] for s in shapes]
    parts, ts, fs, ss = [], [], [], []
    nv = 0
    for tpl in tpls:
        t, f, s = (np.asarray(a, dtype=np.int64) for a in (tpl.mesh.tets, tpl.surface_faces, tpl.surface_vertices))
        parts.append(problem_topology(t, f, s, len(tpl.mesh.points)))
        ts.append(t + nv)
        fs.append(f + nv)
        ss.append(s + nv)
        nv += len(tpl.mesh.points)
    voff = np.cumsum([0] + [len(t.mesh.points) for t in tpls])
    foff = np.cumsum([0] + [len(f) for f in fs])
    cat = _concat_topology(parts, voff, foff)
    union = problem_topology(np.concatenate(ts), np.concatenate(fs), np.concatenate(ss), nv)
    for a, b in zip(cat, union):
        np.testing.assert_array_equal(np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64))


def test_batch_problem_segments(shapes):
    prob = BatchProblem([s[2] for s in shapes], DeformConfig(), "cpu")
    assert prob.shape_count == 4 and prob.alpha.shape == (4,)
    sv = prob.shape_of_vertex.numpy()
    assert (np.diff(sv) >= 0).all() and np.bincount(sv).tolist() == [len(s[2].mesh.points) for s in shapes]
    # each shape in its own frame: the batch's positions of shape b are its template in its own cells
    x = prob.x.numpy()
    for b, (_, _, tpl) in enumerate(shapes):
        p = np.asarray(tpl.mesh.points, dtype=np.float64)
        c = 0.5 * (p.min(0) + p.max(0))
        np.testing.assert_array_equal(x[prob.shape_rows(b)], ((p - c) / tpl.cell_size).astype(np.float32))


def test_mesh_surfaces_batch_equals_mesh_surface():
    surfaces = _surfaces()[:3]
    cfg = DeformConfig(steps=8)
    tim: dict = {}
    batch = mesh_surfaces_batch(surfaces, resolution=10, config=cfg, device="cpu", seeds=[4, 5, 6], timings=tim)
    assert set(tim) >= {"prepare", "deform_setup", "loop", "check", "results"}
    for (v, f), seed, rb in zip(surfaces, [4, 5, 6], batch):
        alone = mesh_surface(v, f, resolution=10, config=cfg, device="cpu", seed=seed, quality=False, fit=False)
        assert alone.mesh.tet_count < 10_000  # one thread alone: the same arithmetic
        np.testing.assert_array_equal(rb.mesh.tets, alone.mesh.tets)
        np.testing.assert_array_equal(rb.mesh.points, alone.mesh.points)
        assert rb.report is None and rb.timings["batch_size"] == 3


def test_mesh_surfaces_batch_worker_processes_give_the_same_meshes():
    surfaces = _surfaces()[:2]
    cfg = DeformConfig(steps=3)
    a = mesh_surfaces_batch(surfaces, resolution=10, config=cfg, device="cpu", seeds=[1, 2])
    b = mesh_surfaces_batch(surfaces, resolution=10, config=cfg, device="cpu", seeds=[1, 2], workers=2)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra.mesh.tets, rb.mesh.tets)
        np.testing.assert_array_equal(ra.mesh.points, rb.mesh.points)


def test_batch_errors(shapes):
    tpl = shapes[0][2]
    cp = (shapes[0][0], shapes[0][1])
    with pytest.raises(ConfigError):
        deform_batch([tpl, tpl], [cp], device="cpu")
    with pytest.raises(ConfigError):
        deform_batch([tpl], [cp], device="cpu", seeds=[1, 2])
    with pytest.raises(ConfigError):
        deform_batch([tpl], [lambda p: p], device="cpu")  # a host callable has no batched form
    bad_mesh = dataclasses.replace(tpl.mesh, tets=np.asarray(tpl.mesh.tets)[:, [1, 0, 2, 3]])
    bad = dataclasses.replace(tpl, mesh=bad_mesh)
    with pytest.raises(InvertedTetError, match=r"shapes \[1\]"):
        deform_batch([tpl, bad], [cp, cp], device="cpu")


def test_mesh_files_batch_writes_what_mesh_job_writes(tmp_path):
    import meshio

    from nvmg_warp.batch import batch_eligible, mesh_files_batch
    from nvmg_warp.jobs import mesh_job
    from nvmg_warp.options import MeshOptions

    inp = tmp_path / "in"
    inp.mkdir()
    for i, (v, f) in enumerate(_surfaces()[:2]):
        trimesh.Trimesh(v, f, process=False).export(inp / f"s{i}.obj")
    (inp / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 2\n")
    base = MeshOptions(resolution=10, device="cpu", fit=False, force=True)
    opts = dataclasses.replace(base, deform=base.deform.replace(steps=5))
    files = sorted(inp.iterdir())
    assert not batch_eligible(files[1], opts) and batch_eligible(files[1], opts, require_cuda=False)
    assert not batch_eligible(files[1], dataclasses.replace(opts, fit=True), require_cuda=False)
    done = []
    summaries, failures = mesh_files_batch(files, tmp_path / "batch", opts, batch_size=2, workers=0,
                                           require_cuda=False, progress=lambda: done.append(1))
    assert len(done) == 3 and [f["input"] for f in failures] == [str(files[0])]  # the bad file fails alone
    assert [s["name"] for s in summaries] == ["s0", "s1"]
    for s in summaries:
        alone = mesh_job(s["input"], tmp_path / "alone", opts)
        assert s["tet_count"] == alone["tet_count"] and s["chamfer"] == alone["chamfer"]
        a = meshio.read(tmp_path / "batch" / f"{s['name']}.vtu")
        b = meshio.read(tmp_path / "alone" / f"{s['name']}.vtu")
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.cells[0].data, b.cells[0].data)


def test_run_batch_sends_eligible_files_to_the_batched_mesher(tmp_path, monkeypatch):
    """``mesh DIR`` (jobs.run_batch) batches the eligible files and meshes the others per item."""
    import nvmg_warp.batch as batch
    from nvmg_warp.jobs import run_batch
    from nvmg_warp.options import MeshOptions

    inp = tmp_path / "in"
    inp.mkdir()
    for i, (v, f) in enumerate(_surfaces()[:2]):
        trimesh.Trimesh(v, f, process=False).export(inp / f"s{i}.obj")
    np.save(inp / "g.npy", np.pad(np.ones((4, 4, 4), bool), 2))  # a grid: not a batch item
    base = MeshOptions(resolution=10, device="cpu", fit=False, force=True, workers=1)
    opts = dataclasses.replace(base, deform=base.deform.replace(steps=5))
    eligible = batch.batch_eligible
    monkeypatch.setattr(batch, "batch_eligible", lambda p, o, require_cuda=True: eligible(p, o, require_cuda=False))
    batched = []
    real = batch.mesh_files_batch
    monkeypatch.setattr(batch, "mesh_files_batch",
                        lambda files, *a, **k: batched.extend(files) or real(files, *a, require_cuda=False, **k))
    summaries, failures = run_batch(sorted(inp.iterdir()), tmp_path / "out", opts)
    assert not failures and [s["name"] for s in summaries] == ["g", "s0", "s1"]
    assert sorted(p.name for p in batched) == ["s0.obj", "s1.obj"]
    for name in ("g", "s0", "s1"):
        assert (tmp_path / "out" / f"{name}.vtu").is_file() and (tmp_path / "out" / f"{name}.quality.json").is_file()

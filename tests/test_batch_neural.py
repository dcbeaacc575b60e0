"""Batched neural meshing (issue 14, goal 3): many generated grids in one deformation, one network call a step.

On the CPU backend every shape must come out as the bytes of meshing it alone with the one-thread loop, so
these tests compare exactly.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from nvmg_warp.batch import deform_batch, mesh_voxels_batch  # noqa: E402
from nvmg_warp.config import DeformConfig  # noqa: E402
from nvmg_warp.errors import ConfigError  # noqa: E402
from nvmg_warp.networks.closest_net import load_closest_net  # noqa: E402
from nvmg_warp.neural_closest import NeuralClosestBatch, NeuralClosestPoint, default_closest_weights  # noqa: E402
from nvmg_warp.optim import deform  # noqa: E402
from nvmg_warp.tetra import voxels_to_tets  # noqa: E402
from nvmg_warp.voxelize import VoxelGrid  # noqa: E402

CFG = DeformConfig(steps=12)


def _grids() -> list[VoxelGrid]:
    """Three small shapes of different sizes, placed and scaled differently (an L, a ring, a T)."""
    a = np.zeros((10, 12, 8), dtype=bool)
    a[1:9, 1:4, 1:7] = True
    a[1:4, 1:11, 1:7] = True
    b = np.zeros((14, 14, 6), dtype=bool)
    b[2:12, 2:12, 1:5] = True
    b[5:9, 5:9, 1:5] = False
    c = np.zeros((12, 12, 12), dtype=bool)
    c[1:11, 8:11, 1:11] = True
    c[5:7, 1:8, 5:7] = True
    return [VoxelGrid(a, np.array([0.3, -1.0, 2.0]), 0.05), VoxelGrid(b, np.array([10.0, 0.0, 0.0]), 0.2),
            VoxelGrid(c, np.zeros(3), 1.0 / 12)]


@pytest.fixture(scope="module")
def model():
    return load_closest_net(default_closest_weights())


def test_batched_predictor_answers_each_member_as_alone(model):
    """Same bytes as one NeuralClosestPoint per grid over repeated calls (reuse state per member), both when
    all members fit one decode and when they are split into gathered, length-sorted decodes."""
    grids = _grids()
    rot = ((1, 0, 0), (0, 0, 1), (0, -1, 0))
    rng = np.random.default_rng(0)
    for max_points in (1 << 19, 700):
        batch = NeuralClosestBatch(model, grids, device="cpu", rotation=rot, max_points=max_points)
        alone = [NeuralClosestPoint(model, g.occupancy, g.origin, g.pitch, device="cpu", rotation=rot) for g in grids]
        pts = [g.origin + g.pitch * rng.uniform(0, 12, size=(200 + 150 * i, 3)) for i, g in enumerate(grids)]
        for _ in range(3):
            got = batch(pts)
            for b in range(len(grids)):
                np.testing.assert_array_equal(got[b], alone[b](pts[b]))
            # small moves: most predictions are kept and moved along, the rest re-predicted
            pts = [p + rng.normal(scale=0.08 * g.pitch, size=p.shape) for p, g in zip(pts, grids)]
        assert batch.calls >= 3
        assert [m.queries for m in batch.members] == [m.queries for m in alone]
    # an empty point set and a member with no moved point are answered too
    out = batch([np.zeros((0, 3)), pts[1], pts[2]])
    assert out[0].shape == (0, 3)
    with pytest.raises(ValueError, match="point sets"):
        batch(pts[:2])


def test_deform_batch_with_the_network_equals_deforming_each_alone(model):
    grids = _grids()
    tpls = [voxels_to_tets(g) for g in grids]
    seeds = [4, 5, 6]
    alone = [deform(t, NeuralClosestPoint(model, g.occupancy, g.origin, g.pitch, device="cpu"), config=CFG,
                    seed=s, threads=1).points for t, g, s in zip(tpls, grids, seeds)]
    nb = NeuralClosestBatch(model, grids, device="cpu")
    res = deform_batch(tpls, nb, config=CFG, seeds=seeds)
    for a, r in zip(alone, res):
        np.testing.assert_array_equal(a, r.points)
        assert r.min_det_ratio > 0
    assert nb.calls == CFG.steps  # one network call a step for all three shapes
    # the shapes really moved toward the surface (not a no-op that equals a no-op)
    assert all(np.abs(r.points - t.mesh.points).max() > 0.1 * g.pitch for r, t, g in zip(res, tpls, grids))


def test_mesh_voxels_batch_equals_mesh_voxels(model):
    from nvmg_warp.pipeline import mesh_voxels

    grids = _grids()
    res = mesh_voxels_batch(grids, config=CFG, device="cpu", seeds=2)
    for g, r in zip(grids, res):
        one = mesh_voxels(g, NeuralClosestPoint(model, g.occupancy, g.origin, g.pitch, device="cpu"), config=CFG,
                          device="cpu", seed=2, quality=False)
        np.testing.assert_array_equal(one.mesh.tets, r.mesh.tets)
        np.testing.assert_array_equal(one.mesh.points, r.mesh.points)  # below 10,000 tets: one thread alone too
        assert r.timings["batch"] == 3


def test_generate_sim_bodies_batches_neural_grids_and_meshes_the_rest_alone(monkeypatch):
    from nvmg_warp import batch as batch_mod
    from nvmg_warp.options import MeshOptions
    from nvmg_warp.pipeline import Source, generate_sim_bodies, generate_sim_body

    grids = _grids()
    srcs = [Source("grid", f"g{i}", grid=g) for i, g in enumerate(grids)]
    box = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2],
                                                                                   [1, 2, 3]]))
    opts = MeshOptions(device="cpu", closest="neural", deform=CFG, scale=0.1).validate()
    calls = []
    real = batch_mod.mesh_voxels_batch
    monkeypatch.setattr(batch_mod, "mesh_voxels_batch", lambda g, **kw: calls.append(len(g)) or real(g, **kw))
    bodies = generate_sim_bodies([*srcs, box], opts, names=["a", "b", "c", "d"], check=False, batch=2,
                                 target_tets=None)
    assert calls == [2]  # a, b batched; c alone (the batch's remainder); the surface alone
    assert [b.name for b in bodies] == ["a", "b", "c", "d"]
    for src, body in zip(srcs, bodies):
        one = generate_sim_body(src, opts, name=body.name, check=False)
        np.testing.assert_array_equal(one.points, body.points)
        np.testing.assert_array_equal(one.tets, body.tets)
    # grids in two frames go in two batches, each with its own rotation for the network
    zup = ((1, 0, 0), (0, 0, 1), (0, -1, 0))
    mixed = [srcs[0], Source("grid", "r1", grid=grids[1], closest_rotation=zup), srcs[2],
             Source("grid", "r3", grid=grids[0], closest_rotation=zup)]
    calls.clear()
    bodies = generate_sim_bodies(mixed, opts, check=False, batch=4)
    assert sorted(calls) == [2, 2]
    for src, body in zip(mixed, bodies):
        np.testing.assert_array_equal(generate_sim_body(src, opts, check=False).points, body.points)
    with pytest.raises(ConfigError, match="names"):
        generate_sim_bodies(srcs, opts, names=["a"], check=False)


def test_mesh_voxels_batch_names_the_bad_grid():
    from nvmg_warp.errors import InvalidVoxelError

    grids = _grids()
    with pytest.raises(InvalidVoxelError, match="grid 1 of the batch: voxel grid is empty"):
        mesh_voxels_batch([grids[0], VoxelGrid.unit(np.zeros((6, 6, 6), dtype=bool)), grids[2]], config=CFG,
                          device="cpu")
    with pytest.raises(ConfigError, match="grid 1 is a ndarray"):
        mesh_voxels_batch([grids[0], np.ones((4, 4, 4), dtype=bool)], config=CFG, device="cpu")


def test_batched_closest_point_of_the_wrong_shape_is_an_error():
    grids = _grids()[:2]

    class Bad:
        batched = True
        members = [object(), object()]

        def __len__(self):
            return 2

        def __call__(self, pts):
            return [p[:-1] for p in pts]

    with pytest.raises(ConfigError, match="targets of shape"):
        deform_batch([voxels_to_tets(g) for g in grids], Bad(), config=CFG)


def test_generate_batch_env_is_validated(monkeypatch):
    from nvmg_warp.pipeline import GPU_GENERATE_BATCH, generate_batch_size

    monkeypatch.delenv("NVMG_GEN_BATCH", raising=False)
    assert generate_batch_size("cpu") == 1 and generate_batch_size("cuda:0") == GPU_GENERATE_BATCH
    monkeypatch.setenv("NVMG_GEN_BATCH", "4")
    assert generate_batch_size("cpu") == 4
    for bad in ("0", "four"):
        monkeypatch.setenv("NVMG_GEN_BATCH", bad)
        with pytest.raises(ConfigError, match="NVMG_GEN_BATCH"):
            generate_batch_size("cpu")


def test_generate_cli_batched_writes_what_shape_by_shape_writes(tmp_path, monkeypatch):
    """``generate -n 2 --for-sim`` meshed as one batch writes the bytes of meshing the shapes one by one."""
    from nvmg_warp.cli import main

    argv = ["generate", "--category", "bench", "-n", "2", "--steps", "3", "--seed", "2", "--quiet", "--no-redraw",
            "--for-sim", "--deform-steps", "6", "--size", "0.1"]
    monkeypatch.setenv("NVMG_DEFORM_THREADS", "1")  # the batch's CPU loop is the one-thread loop
    monkeypatch.setenv("NVMG_WRITERS", "0")
    for batch in ("1", "2"):
        monkeypatch.setenv("NVMG_GEN_BATCH", batch)
        assert main([*argv, "-o", str(tmp_path / batch)]) == 0
    for i in range(2):
        for suffix in (".msh", ".xml", ".body.xml", ".vtu"):
            assert (tmp_path / "1" / f"bench_{i}{suffix}").read_bytes() == \
                (tmp_path / "2" / f"bench_{i}{suffix}").read_bytes(), (i, suffix)
        q = json.loads((tmp_path / "2" / f"bench_{i}.quality.json").read_text())
        assert q["sim"]["meta"]["compile_check"]["finite"]


def test_device_tensor_targets_equal_the_host_targets_without_reuse(model, monkeypatch):
    """The path a GPU takes (the predictor on torch views of the Warp arrays, every point each step), forced on
    the CPU backend, gives the host path's points with reuse off, to float32 round-off of the frame maps."""
    grids = _grids()
    tpls = [voxels_to_tets(g) for g in grids]
    out = {}
    for env in ("0", "1"):
        monkeypatch.setenv("NVMG_GPU_TARGETS", env)
        nb = NeuralClosestBatch(model, grids, device="cpu", reuse_tolerance=0.0)
        out[env] = deform_batch(tpls, nb, config=CFG, seeds=1)
        assert nb.calls == CFG.steps
    for a, b, g in zip(out["0"], out["1"], grids):
        assert np.abs(a.points - b.points).max() < 1e-5 * g.pitch
    monkeypatch.setenv("NVMG_GPU_TARGETS", "yes")
    with pytest.raises(ConfigError, match="NVMG_GPU_TARGETS"):
        deform_batch(tpls, NeuralClosestBatch(model, grids, device="cpu"), config=CFG)


def test_generate_cli_refuses_a_bad_batch_setting_before_writing_anything(tmp_path, monkeypatch, capsys):
    from nvmg_warp.cli import main

    monkeypatch.setenv("NVMG_GEN_BATCH", "x")
    rc = main(["generate", "--category", "chair", "-n", "2", "--steps", "2", "--no-redraw", "--for-sim",
               "-o", str(tmp_path / "out")])
    assert rc == 2
    assert "NVMG_GEN_BATCH" in capsys.readouterr().err
    assert not list((tmp_path / "out").glob("*"))  # no grid, no preview

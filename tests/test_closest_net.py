"""Neural closest-point predictor: network, grid_sample axes, sampling strategies, data, adapter, hook."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
trimesh = pytest.importorskip("trimesh")

from nvmg_warp.data import closest_samples as cs  # noqa: E402
from nvmg_warp.data.dataset import ItemSpec  # noqa: E402
from nvmg_warp.data.voxels import generate_voxel_dataset, point_triangle_distance_sq  # noqa: E402
from nvmg_warp.errors import CheckpointError, ConfigError  # noqa: E402
from nvmg_warp.networks import closest_net as cn  # noqa: E402


def _brute_closest(vertices, faces, points):
    """Distance to the closest point of a triangle mesh, by checking every triangle, (N,) float64."""
    tri = vertices[faces]
    d2 = np.stack([point_triangle_distance_sq(points, np.repeat(t[None], len(points), 0)) for t in tri], 1)
    return np.sqrt(d2.min(axis=1))


@pytest.fixture(scope="module", autouse=True)
def _one_torch_thread():
    # tiny CPU convolutions: a second thread only adds contention on a shared machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    return np.asarray(m.vertices) + 0.5, np.asarray(m.faces)


@pytest.fixture(scope="module")
def table_item():
    return cs.closest_item(ItemSpec("table/0", "table", seed=0), cs.ClosestDataConfig(points=64))


def _tiny(**kw):
    torch.manual_seed(0)
    return cn.build_closest_net(dict(cn.TINY_CONFIG, **kw))


# ----------------------------------------------------------------------------------------- network


def test_closest_net_shapes_dtypes_and_size():
    """Forward maps (B,1,R^3) ±1 + (B,N,3) points to (B,N,3) float32; the default model fits the 3 MB budget."""
    m = _tiny()
    x = cn.occupancy_to_input(torch.rand(2, 32, 32, 32) > 0.5)
    assert x.shape == (2, 1, 32, 32, 32) and x.dtype == torch.float32
    assert set(torch.unique(x).tolist()) <= {-1.0, 1.0}
    out = m(x, torch.rand(2, 50, 3) * 2 - 1)
    assert out.shape == (2, 50, 3) and out.dtype == torch.float32
    np.testing.assert_allclose(out.detach().numpy(), 0.0, atol=0)  # zero-initialised head: h(x) = x
    n = cn.parameter_count(cn.build_closest_net(None))
    assert n <= 1_500_000 and 2 * n <= 3_000_000


def test_closest_net_config_validation():
    """Unknown keys and impossible values raise ValueError naming the key."""
    with pytest.raises(ValueError, match="unknown"):
        cn.build_closest_net({"widht": [4]})
    with pytest.raises(ValueError, match="resolution"):
        cn.build_closest_net({"resolution": 30})  # not a multiple of 2^3
    with pytest.raises(ValueError, match="widths"):
        cn.build_closest_net({"widths": []})


def test_sample_features_axis_convention():
    """A point at the centre of voxel (i, j, k) samples exactly that voxel of a (Rx, Ry, Rz) grid.

    Uses a non-cubic grid so that a (W, H, D) <-> (x, y, z) mix-up cannot pass by symmetry.
    """
    shape = (4, 6, 8)
    idx = (1, 4, 6)
    g = torch.zeros(1, 1, *shape)
    g[0, 0, idx[0], idx[1], idx[2]] = 1.0
    u = torch.tensor([[(2 * i + 1) / r - 1 for i, r in zip(idx, shape)]], dtype=torch.float32)[None]
    assert float(cn.sample_features(g, u)) == pytest.approx(1.0, abs=1e-6)
    # the reversed coordinates (the classic bug) land elsewhere
    assert float(cn.sample_features(g, u.flip(-1).clamp(-1, 1))) == pytest.approx(0.0, abs=1e-6)
    # trilinear along x: a ramp f = i samples to the continuous index (R (u + 1) - 1) / 2
    ramp = torch.arange(shape[0], dtype=torch.float32).view(1, 1, -1, 1, 1).expand(1, 1, *shape).contiguous()
    ux = torch.tensor([-0.5, -0.1, 0.3, 0.7])
    p = torch.stack([ux, torch.zeros(4), torch.zeros(4)], -1)[None]
    np.testing.assert_allclose(cn.sample_features(ramp, p)[0, 0].numpy(), (shape[0] * (ux + 1) - 1) / 2, atol=1e-5)


def test_closest_net_one_voxel_grid_feature_probe():
    """The model's input feature (first of encode) is the ±1 grid itself, sampled at the filled voxel's centre."""
    m = _tiny()
    occ = torch.zeros(1, 32, 32, 32, dtype=torch.bool)
    occ[0, 3, 17, 29] = True
    with torch.no_grad():
        feats = m.encode(cn.occupancy_to_input(occ))
    u = torch.tensor([[[(2 * 3 + 1) / 32 - 1, (2 * 17 + 1) / 32 - 1, (2 * 29 + 1) / 32 - 1]]])
    assert float(cn.sample_features(feats[0], u)) == pytest.approx(1.0, abs=1e-6)
    assert float(cn.sample_features(feats[0], u.flip(-1))) == pytest.approx(-1.0, abs=1e-6)
    assert [tuple(f.shape[2:]) for f in feats] == [(32,) * 3, (32,) * 3, (16,) * 3, (8,) * 3, (4,) * 3]
    # a list of grids (decode's path) samples each alike, concatenated along channels
    both = cn.sample_features(feats[:2], u)
    assert both.shape == (1, 1 + feats[1].shape[1], 1) and float(both[0, 0, 0]) == pytest.approx(1.0, abs=1e-6)


def test_closest_net_training_step_reduces_loss():
    """A few Adam steps on one fixed tiny batch lower the closest-point loss."""
    m = _tiny(resolution=16)
    gen = torch.Generator().manual_seed(0)
    x = cn.occupancy_to_input(torch.rand(2, 16, 16, 16, generator=gen) > 0.7)
    q = torch.rand(2, 64, 3, generator=gen) * 2 - 1
    c = q + torch.tensor([0.1, 0.0, -0.05]) + 0.01 * torch.randn(2, 64, 3, generator=gen)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(4):
        opt.zero_grad()
        loss = cn.closest_point_loss(m, x, q, c)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert float(cn.closest_point_loss(m, x, q, c).detach()) < 0.9 * losses[0]
    assert losses[1] < losses[0]  # already the first step helps


# --------------------------------------------------------------------------------------- strategies


def test_strategies_return_true_closest_points(sphere):
    """uniform / gaussian / band queries come with exact closest points (brute force over all triangles)."""
    from nvmg_warp.closest import SurfaceClosestPoint

    v, f = sphere
    cp = SurfaceClosestPoint(v, f, device="cpu")
    rng = np.random.default_rng(0)
    vs = v + 0.02 * rng.standard_normal(v.shape)
    ps = cp(vs)
    for q, c in (cs.uniform_samples(np.zeros(3), np.ones(3), 200, rng, cp),
                 cs.gaussian_samples(v, f, 200, rng, cp),
                 cs.band_samples(vs, ps, 200, rng, cp, pitch=1 / 30)):
        assert q.shape == c.shape == (200, 3)
        np.testing.assert_allclose(np.linalg.norm(q - c, axis=1), _brute_closest(v, f, q), atol=1e-5)
        np.testing.assert_allclose(_brute_closest(v, f, c), 0.0, atol=1e-5)  # c is on the surface


def test_gaussian_samples_sigma_mixture(sphere):
    """Half the gaussian queries are ~0.1 and half ~0.01 (unit box) from their surface point."""
    v, f = sphere
    q, _ = cs.gaussian_samples(v, f, 4000, np.random.default_rng(1), lambda p: p)
    # noise per axis: std of (q - surface point) is sigma; compare the two halves' spreads via distance to sphere
    d = np.abs(np.linalg.norm(q - 0.5, axis=1) - 0.3)
    assert np.median(d[:2000]) > 5 * np.median(d[2000:])


def test_trajectory_samples_lie_on_segments(sphere):
    """Trajectory points are on [p^s, v^s] and their exact closest point is p^s."""
    from nvmg_warp.closest import SurfaceClosestPoint

    v, f = sphere
    cp = SurfaceClosestPoint(v, f, device="cpu")
    rng = np.random.default_rng(2)
    vs = 0.5 + (v - 0.5) * rng.uniform(0.8, 1.2, (len(v), 1)) + 0.01 * rng.standard_normal(v.shape)
    ps = cp(vs)
    q, c = cs.trajectory_samples(vs, ps, 300, rng)
    # locate each sample's pair: the closest point is the pair's p^s, q is on the segment
    i = np.array([np.flatnonzero((ps == ci).all(1))[0] for ci in c])
    seg = np.linalg.norm(vs[i] - ps[i], axis=1)
    np.testing.assert_allclose(np.linalg.norm(q - ps[i], axis=1) + np.linalg.norm(q - vs[i], axis=1), seg, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q - c, axis=1), _brute_closest(v, f, q), atol=1e-5)


def test_closest_item_matches_diffusion_grid_and_exact_pairs(table_item):
    """The item's grid is the diffusion set's grid; its pairs and pools decode to exact closest points."""
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import VoxelGrid, normalize_unit_cube

    it = table_item
    occ = cs.unpack_voxels(it["voxels"][None], 32)[0]
    np.testing.assert_array_equal(occ, generate_voxel_dataset("table", 1, seed=0)[0])
    tpl = voxels_to_tets(VoxelGrid(occ, it["origin"], it["pitch"]))
    vs = tpl.mesh.points[tpl.surface_vertices]
    np.testing.assert_allclose(it["origin"] + it["pair_vertex"] * it["pitch"], vs, atol=1e-12)
    mesh = generate_shape("table", 0)
    v01, _, _ = normalize_unit_cube(np.asarray(mesh.vertices))
    f = np.asarray(mesh.faces)
    ps = vs + it["pair_delta"].astype(np.float64) * it["pitch"]
    sub = np.random.default_rng(0).choice(len(vs), 40, replace=False)
    pitch = it["pitch"]
    # float16 deltas of up to ~2 voxels: ~1e-3 voxel
    np.testing.assert_allclose(np.linalg.norm(vs[sub] - ps[sub], axis=1), _brute_closest(v01, f, vs[sub]),
                               atol=2e-3 * pitch)
    for pool in cs.POOLS:
        q = it["origin"] + it[f"{pool}_points"].astype(np.float64) * pitch
        c = q + it[f"{pool}_delta"].astype(np.float64) * pitch
        d = np.linalg.norm(q - c, axis=1)
        err = np.abs(d - _brute_closest(v01, f, q))
        assert (err <= 1e-3 * pitch + 1e-3 * d).all(), f"{pool}: max error {err.max() / pitch:.2e} voxels"


def test_build_closest_dataset_and_size_cap(tmp_path):
    """Builder writes loadable splits; the hard cap drops train shapes (per class) until both files fit."""
    cfg = cs.ClosestDataConfig(points=16)
    full = cs.build_closest_dataset(tmp_path / "a", ["table", "bench"], per_class=2, val_per_class=1, config=cfg)
    assert full.counts == {"val": 1, "train": 2} and not full.failed
    split = cs.load_closest_split(tmp_path / "a" / "train.npz")
    assert len(split) == 4 and split.classes == ["table", "bench"] and split.occupancy.shape == (4, 32, 32, 32)
    assert split.pools["uniform"][0].shape == (4, 16, 3) and split.pair_offsets[-1] == len(split.pair_vertex)
    q, c = cs.eval_queries(split, 1, "trajectory", n=32)
    q2, _ = cs.eval_queries(split, 1, "trajectory", n=32)
    np.testing.assert_array_equal(q, q2)  # fixed val points: every model and baseline sees the same
    cap = full.sizes["val"] + int(0.6 * full.sizes["train"])
    cut = cs.build_closest_dataset(tmp_path / "b", ["table", "bench"], per_class=2, val_per_class=1, config=cfg,
                                   max_bytes=cap)
    assert cut.counts == {"val": 1, "train": 1} and sum(cut.sizes.values()) <= cap


# ------------------------------------------------------------------------------------------ adapter


def test_adapter_world_frame_constant_offset_model():
    """A constant voxel-unit offset comes out as that many pitches in world units, for any origin/pitch."""
    from nvmg_warp.neural_closest import NeuralClosestPoint

    m = _tiny()
    with torch.no_grad():
        m.head.bias.copy_(torch.tensor([1.0, -2.0, 0.5]))  # head predicts voxels: offset = bias * pitch
    occ = np.zeros((32, 32, 32), dtype=bool)
    occ[10:20, 8:24, 12:16] = True
    pts = np.random.default_rng(0).uniform(-1, 3, (7, 3))
    for origin, pitch in ((np.zeros(3), 1 / 32), (np.array([100.0, -5.0, 3.0]), 0.37)):
        ncp = NeuralClosestPoint(m, occ, origin, pitch, device="cpu")
        out = ncp(origin + pts * pitch * 32)
        assert out.dtype == np.float64 and out.shape == (7, 3)
        want = np.broadcast_to(np.array([1.0, -2.0, 0.5]) * pitch, (7, 3))
        np.testing.assert_allclose(out - (origin + pts * pitch * 32), want, rtol=1e-5,
                                   atol=1e-9 * (1 + abs(origin).max()))


def test_adapter_reuses_predictions_of_points_that_barely_moved():
    """reuse_tolerance: points that moved less than it skip the network, their targets follow tangential motion."""
    from nvmg_warp.neural_closest import NeuralClosestPoint

    m = _tiny()
    c_vox = np.array([1.0, -2.0, 0.5])
    with torch.no_grad():
        m.head.bias.copy_(torch.tensor(c_vox, dtype=torch.float32))  # a plane-like field: target = p + c
    occ = np.zeros((32, 32, 32), dtype=bool)
    occ[10:20, 8:24, 12:16] = True
    pitch = 0.05
    rng = np.random.default_rng(1)
    p0 = rng.uniform(0.2, 1.4, (50, 3))
    c = c_vox * pitch
    exact = NeuralClosestPoint(m, occ, np.zeros(3), pitch, device="cpu", reuse_tolerance=0.0)
    ncp = NeuralClosestPoint(m, occ, np.zeros(3), pitch, device="cpu", reuse_tolerance=0.5)
    np.testing.assert_allclose(ncp(p0), exact(p0), rtol=0, atol=1e-12)
    assert ncp.queries == 50
    # tangential moves (perpendicular to the offset), a third of the tolerance: no query, exact targets
    t = np.cross(c, rng.normal(size=(50, 3)))
    p1 = p0 + t / np.linalg.norm(t, axis=1, keepdims=True) * (pitch / 6)
    np.testing.assert_allclose(ncp(p1), p1 + c, rtol=0, atol=1e-6 * pitch)
    assert ncp.queries == 50 and ncp.requests == 100
    # ten points jump two voxels: only they go through the network
    p2 = p1.copy()
    p2[:10] += 2 * pitch
    np.testing.assert_allclose(ncp(p2), p2 + c, rtol=0, atol=1e-6 * pitch)
    assert ncp.queries == 60
    # tolerance 0 queries everything every time
    exact(p1)
    assert exact.queries == exact.requests == 100
    with pytest.raises(ValueError, match="reuse_tolerance"):
        NeuralClosestPoint(m, occ, np.zeros(3), pitch, device="cpu", reuse_tolerance=-1.0)


def test_adapter_rotation_matches_predicting_in_the_training_frame():
    """A z-up grid made from a y-up one, with ``rotation``, predicts the rotated closest points of the y-up grid."""
    from nvmg_warp.neural_closest import NeuralClosestPoint

    m = _tiny()
    with torch.no_grad():  # a non-trivial, position-dependent model
        for prm in m.parameters():
            prm.add_(0.3 * torch.randn_like(prm))
    rng = np.random.default_rng(3)
    occ = np.zeros((32, 32, 32), dtype=bool)
    occ[5:20, 8:28, 12:16] = True
    occ[5:9, 8:12, 16:26] = True  # asymmetric in every axis
    zup = np.ascontiguousarray(np.flip(np.swapaxes(occ, 1, 2), axis=1))  # (x, y, z) -> (x, -z, y), as `generate`
    rot = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # z-up directions -> y-up (training) directions
    origin, pitch = np.array([0.3, -0.2, 1.0]), 0.05
    centre = origin + 16 * pitch
    a = NeuralClosestPoint(m, occ, origin, pitch, device="cpu")
    b = NeuralClosestPoint(m, zup, origin, pitch, device="cpu", rotation=rot)
    p = centre + rng.uniform(-0.7, 0.7, (50, 3))
    q = centre + (p - centre) @ rot  # the same material points in the z-up frame: rot @ q' = p'
    np.testing.assert_allclose(b(q), centre + (a(p) - centre) @ rot, atol=1e-5)
    assert not np.allclose(a.offsets(p), 0.0)
    with pytest.raises(ValueError, match="signed permutation"):
        NeuralClosestPoint(m, occ, origin, pitch, device="cpu", rotation=np.eye(3) * 2)


def test_adapter_normalized_frame_oracle(monkeypatch):
    """World -> normalized: voxel centres map to (2i+1)/R - 1; an oracle "go to u = 0" returns the box centre,
    also for a smaller grid padded (centred) to the model's 32^3."""
    from nvmg_warp.neural_closest import NeuralClosestPoint

    m = _tiny()
    origin, pitch = np.array([1.0, 2.0, -3.0]), 0.25
    ncp = NeuralClosestPoint(m, np.ones((32, 32, 32), bool), origin, pitch, device="cpu")
    idx = np.array([[0, 0, 0], [31, 5, 17]])
    np.testing.assert_allclose(ncp.to_normalized(origin + (idx + 0.5) * pitch), (2 * idx + 1) / 32 - 1, atol=1e-12)
    monkeypatch.setattr(m, "decode", lambda feats, q: -q)  # predicted closest point: u = 0
    pts = np.random.default_rng(1).uniform(0, 8, (5, 3))
    np.testing.assert_allclose(ncp(pts), np.broadcast_to(origin + 16 * pitch, (5, 3)), atol=1e-6)
    small = NeuralClosestPoint(m, np.ones((16, 20, 32), bool), origin, pitch, device="cpu")
    np.testing.assert_allclose(small(pts), np.broadcast_to(origin + np.array([8, 10, 16]) * pitch, (5, 3)), atol=1e-6)
    from nvmg_warp.errors import InvalidVoxelError

    with pytest.raises(InvalidVoxelError, match="larger"):
        NeuralClosestPoint(m, np.ones((40, 8, 8), bool), origin, pitch, device="cpu")


# --------------------------------------------------------------------------------------- checkpoints


def test_closest_checkpoint_roundtrip_and_fp16(tmp_path):
    """fp32 save/load reproduces outputs exactly; the fp16 export within float16 precision."""
    m = _tiny()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(0.05 * torch.randn_like(p))
    cn.save_closest_checkpoint(tmp_path / "a.pt", m, step=7)
    cn.export_closest_fp16(tmp_path / "a.pt", tmp_path / "h.pt")
    x = cn.occupancy_to_input(torch.rand(1, 32, 32, 32) > 0.5)
    q = torch.rand(1, 20, 3) * 2 - 1
    ref = m.eval()(x, q)
    a = cn.load_closest_net(tmp_path / "a.pt")
    h = cn.load_closest_net(tmp_path / "h.pt")
    np.testing.assert_array_equal(a(x, q).detach().numpy(), ref.detach().numpy())
    tol = 2e-2 * float(ref.detach().abs().max()) + 1e-6
    np.testing.assert_allclose(h(x, q).detach().numpy(), ref.detach().numpy(), atol=tol)
    ck = cn.load_closest_checkpoint(tmp_path / "h.pt")
    assert ck["dtype"] == "float16" and ck["extra"]["exported_from_step"] == 7


def test_closest_checkpoint_errors(tmp_path):
    """Missing, corrupt, truncated, foreign, newer and mismatched files raise CheckpointError saying why."""
    m = _tiny()
    good = cn.save_closest_checkpoint(tmp_path / "good.pt", m)
    with pytest.raises(CheckpointError, match="not found"):
        cn.load_closest_net(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip at all")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        cn.load_closest_net(tmp_path / "junk.pt")
    (tmp_path / "trunc.pt").write_bytes(good.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        cn.load_closest_net(tmp_path / "trunc.pt")
    ck = torch.load(good, weights_only=True)
    for name, change, msg in (("foreign", {"format": "nvmg-warp/diffusion"}, "format"),
                              ("newer", {"version": 99}, "version"),
                              ("badcfg", {"config": {"widths": "x"}}, "bad closest-net config"),
                              ("mismatch", {"config": dict(cn.TINY_CONFIG, hidden=48)}, "do not match")):
        torch.save({**ck, **change}, tmp_path / f"{name}.pt")
        with pytest.raises(CheckpointError, match=msg):
            cn.load_closest_net(tmp_path / f"{name}.pt")


# ------------------------------------------------------------------------------------------ pipeline


def test_mesh_voxels_neural_closest_no_inverted_tets(tmp_path, table_item, monkeypatch):
    """A tiny model trained a few steps on one shape drives mesh_voxels(closest="neural") to a flip-free mesh."""
    from nvmg_warp import neural_closest
    from nvmg_warp.config import DeformConfig
    from nvmg_warp.pipeline import mesh_voxels
    from nvmg_warp.voxelize import VoxelGrid

    it = table_item
    occ = cs.unpack_voxels(it["voxels"][None], 32)[0]
    m = _tiny()
    x = cn.occupancy_to_input(torch.from_numpy(occ)[None])
    vs = torch.from_numpy(it["pair_vertex"].astype(np.float32))
    ps = vs + torch.from_numpy(it["pair_delta"].astype(np.float32))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        k = torch.randint(0, len(vs), (512,), generator=gen)
        a = torch.rand(512, 1, generator=gen)
        q = ((1 - a) * ps[k] + a * vs[k]) * (2 / 32) - 1
        opt.zero_grad()
        cn.closest_point_loss(m, x, q[None], (ps[k] * (2 / 32) - 1)[None]).backward()
        opt.step()
    path = cn.save_closest_checkpoint(tmp_path / "tiny.pt", m, half=True)
    grid = VoxelGrid(occ, it["origin"], it["pitch"])
    res = mesh_voxels(grid, closest="neural", closest_weights=path, config=DeformConfig(steps=6), device="cpu",
                      quality=False)
    dets = res.mesh.signed_volumes() if hasattr(res.mesh, "signed_volumes") else None
    if dets is None:
        p = res.mesh.points[res.mesh.tets]
        dets = np.einsum("ij,ij->i", np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), p[:, 3] - p[:, 0])
    assert (dets > 0).all() and "closest_encode" in res.timings
    assert not np.allclose(res.mesh.points, res.template.mesh.points)  # the surface moved
    monkeypatch.setattr(neural_closest, "DEFAULT_WEIGHTS", tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="scripts/train_closest_device.py"):
        mesh_voxels(grid, closest="neural", device="cpu")
    with pytest.raises(ConfigError, match="closest"):
        mesh_voxels(grid, closest="bogus", device="cpu")


_THREADS_SCRIPT = """
import hashlib, sys
import numpy as np
import torch
torch.set_num_threads(int(sys.argv[1]))
from nvmg_warp.neural_closest import NeuralClosestPoint, default_closest_weights
occ = np.zeros((32, 32, 32), bool)
occ[6:26, 4:12, 6:26] = True    # a seat
occ[8:12, 12:28, 8:12] = True   # a leg-like post
occ[20:24, 12:28, 18:22] = True
ncp = NeuralClosestPoint(default_closest_weights(), occ, np.array([0.3, -1.0, 2.0]), 0.05, device="cpu",
                         batch_size=4096)
p = np.random.default_rng(0).uniform(-0.2, 2.0, (9000, 3)) + np.array([0.3, -1.0, 2.0])
print(hashlib.sha256(ncp(p).tobytes()).hexdigest(), torch.get_num_threads())
"""


def test_neural_predictor_same_bytes_with_one_and_two_threads():
    """The shipped predictor gives bit-identical closest points under torch.set_num_threads(1) and (2).

    (Before the encoder ran single-threaded, its 3-D convolutions summed in a thread-dependent order.)
    """
    import subprocess
    import sys

    from nvmg_warp.neural_closest import DEFAULT_WEIGHTS

    if not DEFAULT_WEIGHTS.is_file():
        pytest.fail(f"shipped closest-point weights missing: {DEFAULT_WEIGHTS}")
    out = {}
    for threads in (1, 2):
        res = subprocess.run([sys.executable, "-c", _THREADS_SCRIPT, str(threads)], capture_output=True, text=True,
                             timeout=300, check=True)
        digest, seen = res.stdout.split()
        assert int(seen) == threads  # the thread count was restored after the encoder
        out[threads] = digest
    assert out[1] == out[2]

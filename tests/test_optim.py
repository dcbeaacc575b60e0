"""deform(): flip-free guarantee, convergence onto the target, callback, gradient check, config I/O."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nvmg_warp.closest import SurfaceClosestPoint  # noqa: E402
from nvmg_warp.config import DeformConfig, config_from_dict, dumps_toml, load_config, loads_toml  # noqa: E402
from nvmg_warp.errors import ConfigError, InvertedTetError  # noqa: E402
from nvmg_warp.optim import IterLog, deform  # noqa: E402
from tests.reference.grid import ball_occupancy, icosphere, kuhn_template  # noqa: E402


@pytest.fixture(scope="module")
def ball():
    n = 8
    tpl = kuhn_template(ball_occupancy(n), origin=(-n / 2,) * 3, pitch=1.0)
    v, f = icosphere(3, radius=0.4 * n)
    return tpl, SurfaceClosestPoint(v, f, device="cpu"), 0.4 * n


def _dets(x, t):
    a = x[t[:, 0]]
    return np.einsum("ij,ij->i", x[t[:, 1]] - a, np.cross(x[t[:, 2]] - a, x[t[:, 3]] - a))


def test_deform_reaches_surface_without_flips(ball):
    """Surface vertices approach the sphere, every tet stays positive (default weights).

    On this coarse 8^3 ball the distortion term holds a few staircase corners back (~0.6 cell: reaching
    the sphere would flatten their tets), so the bound is 0.7 cell max and half the initial mean distance."""
    tpl, cp, radius = ball
    logs: list[IterLog] = []
    res = deform(tpl, cp, config=DeformConfig(steps=40), device="cpu", callback=logs.append, check_gradients=True)
    assert len(logs) == 40 and logs[0].step == 0
    assert all(log.min_det_ratio > 0 for log in logs)
    assert res.gradient_check is not None and max(res.gradient_check.values()) < 5e-2
    assert (_dets(res.points, tpl.mesh.tets) > 0).all()
    start = np.abs(np.linalg.norm(tpl.mesh.points[tpl.surface_vertices], axis=1) - radius)
    r = np.abs(np.linalg.norm(res.points[tpl.surface_vertices], axis=1) - radius)
    assert r.max() < 0.7 and r.mean() < 0.5 * start.mean()  # cells
    assert logs[-1].mean_distance < logs[0].mean_distance


def test_fit_weights_reach_surface_closely(ball):
    """With a weak barrier, no distortion term and the final snap the surface lands on the sphere (mean < 0.04 cell)."""
    tpl, cp, radius = ball
    cfg = DeformConfig(steps=60, barrier_v0_ratio=0.1, barrier_v0_ratio_final=0.1, weight_orientation=10.0,
                       weight_projection=5.0, weight_projection_final=5.0, weight_distortion=0.0, snap_final=True,
                       learning_rate_final=0.0005, noise_k0=0.1)
    res = deform(tpl, cp, config=cfg, device="cpu")
    d = np.linalg.norm(cp(res.points[tpl.surface_vertices]) - res.points[tpl.surface_vertices], axis=1)
    assert d.mean() < 0.04 and (_dets(res.points, tpl.mesh.tets) > 0).all()


def test_hostile_settings_still_never_flip(ball):
    """Huge steps, strong noise and no barrier weight: the exact step bound alone keeps det > 0."""
    tpl, cp, _ = ball
    cfg = DeformConfig(steps=15, learning_rate=5.0, learning_rate_final=5.0, weight_orientation=0.0, noise_k0=0.5,
                       weight_edge=0.0, weight_laplacian=0.0, weight_normal=0.0)
    mins = []
    res = deform(tpl, cp, config=cfg, device="cpu", callback=lambda log: mins.append(log.min_det_ratio))
    assert min(mins) >= 1e-3 * (1 - 1e-3) and res.min_det_ratio > 0  # the det floor (min_det_ratio) holds
    assert (_dets(res.points, tpl.mesh.tets) > 0).all()


def test_inverted_template_rejected(ball):
    tpl, cp, _ = ball
    import copy

    bad = copy.deepcopy(tpl)
    bad.mesh.tets = bad.mesh.tets.copy()
    bad.mesh.tets[0] = bad.mesh.tets[0][[1, 0, 2, 3]]
    with pytest.raises(InvertedTetError):
        deform(bad, cp, config=DeformConfig(steps=1), device="cpu")


def test_config_toml_round_trip_and_validation(tmp_path):
    cfg = DeformConfig(steps=12, weight_edge=0.25, snap_final=False)
    p = tmp_path / "c.toml"
    p.write_text(dumps_toml(cfg))
    assert load_config(p) == cfg
    assert config_from_dict(DeformConfig, loads_toml("[deform]\nsteps = 3\n")["deform"]).steps == 3
    with pytest.raises(ConfigError):
        config_from_dict(DeformConfig, {"no_such_key": 1})
    with pytest.raises(ConfigError):
        config_from_dict(DeformConfig, {"steps": "many"})
    with pytest.raises(ConfigError):
        DeformConfig(keep_fraction=1.5)
    assert DeformConfig().noise_scale(0) == DeformConfig().noise_k0
    assert DeformConfig().noise_scale(10) == DeformConfig().noise_k0 / 2


@pytest.mark.parametrize("bad", [dict(relaxation=1.5), dict(relaxation=-0.1), dict(snap_iterations=0),
                                 dict(snap_max_aspect=-1.0), dict(snap_min_dihedral=80.0)])
def test_fidelity_options_validated(bad):
    with pytest.raises(ConfigError):
        DeformConfig(**bad)


def test_relaxation_evens_out_the_surface_without_flips(ball):
    """Tangentially relaxed targets give better surface triangles than plain closest points; no tet flips."""
    from nvmg_warp.quality import tri_aspect_ratio

    tpl, cp, radius = ball
    out = {}
    for w in (0.0, 1.0):
        res = deform(tpl, cp, config=DeformConfig(steps=40, relaxation=w), device="cpu")
        assert (_dets(res.points, tpl.mesh.tets) > 0).all()
        r = np.abs(np.linalg.norm(res.points[tpl.surface_vertices], axis=1) - radius)
        out[w] = (tri_aspect_ratio(res.points, tpl.surface_faces).mean(), r.mean())
    assert out[1.0][0] < out[0.0][0] - 0.02, out
    assert out[1.0][1] < 0.3  # still on the sphere (cells)


def test_quality_kept_snap_fits_closer_and_keeps_the_tets(ball):
    """The final snap with snap_max_aspect moves the surface closer than no snap, while no tet's aspect ratio
    ends above max(limit, its pre-snap value) and no dihedral below the limit unless it was before."""
    from nvmg_warp.quality import dihedral_angles, self_intersections, tet_aspect_ratio

    tpl, cp, _ = ball
    base = DeformConfig(steps=40, relaxation=1.0)
    r0 = deform(tpl, cp, config=base, device="cpu")
    r1 = deform(tpl, cp, config=base.replace(snap_final=True, snap_max_aspect=4.0, snap_min_dihedral=12.0),
                device="cpu")
    s = tpl.surface_vertices
    d0 = np.linalg.norm(cp(r0.points[s]) - r0.points[s], axis=1).mean()
    d1 = np.linalg.norm(cp(r1.points[s]) - r1.points[s], axis=1).mean()
    assert d1 < 0.7 * d0, (d0, d1)
    t = tpl.mesh.tets
    assert (_dets(r1.points, t) > 0).all()
    ar0, ar1 = tet_aspect_ratio(r0.points, t), tet_aspect_ratio(r1.points, t)
    assert ar1.max() <= max(4.0, ar0.max()) + 1e-9
    dh0, dh1 = dihedral_angles(r0.points, t).min(), dihedral_angles(r1.points, t).min()
    assert dh1 >= min(12.0, dh0) - 1e-9
    assert len(self_intersections(r1.points, tpl.surface_faces)) <= len(self_intersections(r0.points,
                                                                                            tpl.surface_faces))


def test_continue_from_start_points_late_in_the_schedule(ball):
    """start_points + first_step run only the last steps from a given flip-free state; an inverted start raises."""
    tpl, cp, _ = ball
    cfg = DeformConfig(steps=20)
    r0 = deform(tpl, cp, config=cfg, device="cpu")
    logs: list[IterLog] = []
    r1 = deform(tpl, cp, config=cfg, device="cpu", start_points=r0.points, first_step=15, callback=logs.append)
    assert [log.step for log in logs] == [15, 16, 17, 18, 19]
    assert logs[0].learning_rate == pytest.approx(cfg.learning_rate_at(15))
    assert (_dets(r1.points, tpl.mesh.tets) > 0).all()
    bad = r0.points.copy()
    t0 = tpl.mesh.tets[0]
    bad[t0[0]], bad[t0[1]] = r0.points[t0[1]], r0.points[t0[0]]
    with pytest.raises(InvertedTetError):
        deform(tpl, cp, config=cfg, device="cpu", start_points=bad, first_step=15)


def test_two_threads_match_one(ball):
    """The CPU step split over two threads takes the same steps as one thread (float32 summation order apart).

    Step 0 sees identical energies (same per-element kernels, same targets and noise); the final points agree to
    float32 round-off grown over 20 steps (Adam's normalised step amplifies it where a gradient is near 0: a few
    1e-3 cells at most); both stay flip-free.  Also run with tangential relaxation and a host
    closest-point callable (no ``device_targets``: the main thread answers all queries)."""
    tpl, cp, _ = ball
    cfg = DeformConfig(steps=20)
    runs = {}
    for th in (1, 2):
        logs: list[IterLog] = []
        res = deform(tpl, cp, config=cfg, device="cpu", callback=logs.append, threads=th)
        assert (_dets(res.points, tpl.mesh.tets) > 0).all()
        runs[th] = (res, logs)
    (r1, l1), (r2, l2) = runs[1], runs[2]
    for k, v in l1[0].terms.items():
        assert l2[0].terms[k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert [g.step_size for g in l2] == pytest.approx([g.step_size for g in l1], abs=1e-4)
    diff = np.abs(r1.points - r2.points)
    assert diff.max() < 2e-2 and np.median(diff) < 1e-4  # cells (pitch 1)
    host = deform(tpl, lambda p: cp(p), config=cfg.replace(relaxation=0.5), device="cpu", threads=2)
    ref = deform(tpl, lambda p: cp(p), config=cfg.replace(relaxation=0.5), device="cpu", threads=1)
    assert (_dets(host.points, tpl.mesh.tets) > 0).all()
    diff = np.abs(host.points - ref.points)
    assert diff.max() < 2e-2 and np.median(diff) < 1e-4


def test_setup_topology_matches_reference(ball):
    """Setup topology: tet edges = mesh.unique_edges; each CSR row holds exactly its vertex's edge neighbours."""
    from nvmg_warp.mesh import unique_edges
    from nvmg_warp.optim import face_edges, neighbor_csr, tet_edges

    tpl = ball[0]
    t, V = tpl.mesh.tets, len(tpl.mesh.points)
    e = tet_edges(t, V)
    assert np.array_equal(e, unique_edges(t))
    off, nb = neighbor_csr(e, np.arange(V), V)
    for v in (0, V // 2, V - 1):
        ref = np.sort(np.concatenate([e[e[:, 0] == v, 1], e[e[:, 1] == v, 0]]))
        assert np.array_equal(nb[off[v]:off[v + 1]], ref)
    fe = face_edges(tpl.surface_faces)
    ref = np.unique(np.sort(tpl.surface_faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
    assert np.array_equal(fe, ref)


def test_scheduled_steps_match_plain_loop(ball):
    """The device-scheduled step (what a CUDA graph replays) gives the plain loop's points bit for bit.

    Every per-step scalar (data weight, noise scale and seed, barrier threshold, Adam step and bias corrections) is
    read from a device table instead of passed at launch; on the CPU those launches run directly.  Also with
    tangential relaxation and a continuation (``start_points``, ``first_step``)."""
    tpl, cp, _ = ball
    cfg = DeformConfig(steps=12)
    plain = deform(tpl, cp, config=cfg, device="cpu", threads=1, graph=False)
    sched = deform(tpl, cp, config=cfg, device="cpu", threads=1, graph=True)
    assert plain.graph == "serial" and sched.graph == "scheduled"
    assert np.array_equal(plain.points, sched.points)
    relaxed = cfg.replace(relaxation=0.5)
    a = deform(tpl, cp, config=relaxed, device="cpu", threads=1, graph=False, start_points=plain.points, first_step=6)
    b = deform(tpl, cp, config=relaxed, device="cpu", graph=True, start_points=plain.points, first_step=6)
    assert np.array_equal(a.points, b.points) and (_dets(b.points, tpl.mesh.tets) > 0).all()


def test_float64_det_check_matches_numpy(ball):
    """The device float64 det (final flip check) equals numpy's float64 dets of the same points (to round-off)."""
    from nvmg_warp.optim import DeformProblem, _dets64

    tpl, _, _ = ball
    prob = DeformProblem(tpl.mesh.points, tpl.mesh.tets, tpl.surface_faces, tpl.surface_vertices, 1.0,
                         DeformConfig(), "cpu")
    rng = np.random.default_rng(1)
    p = tpl.mesh.points * 3.7 + 1e3 + rng.uniform(-0.1, 0.1, tpl.mesh.points.shape)  # far from the origin
    center, scale = p.mean(axis=0), 3.7
    ref = _dets64((p - center) / scale, tpl.mesh.tets.astype(np.int64))
    got = prob.dets64(p, center, scale)
    assert got.dtype == np.float64 and np.allclose(got, ref, rtol=1e-12, atol=1e-12)
    flipped = p.copy()
    t0 = tpl.mesh.tets[0]
    flipped[t0[0]] = 2 * flipped[t0[1:]].mean(axis=0) - flipped[t0[0]]  # mirror a vertex through its face
    assert prob.dets64(flipped, center, scale)[0] < 0

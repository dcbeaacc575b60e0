"""Point-cloud distances and generation metrics against hand-computed cases and brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from nvmg_warp.errors import InvalidMeshError, NvmgError
from nvmg_warp.metrics.distances import (
    MetricInputError,
    cache_key,
    chamfer_distance,
    emd_approx,
    emd_approx_batch,
    emd_exact,
    hausdorff_distance,
    pairwise_distance_sets,
    pairwise_distances,
)
from nvmg_warp.metrics.generation import (
    RESULT_KEYS,
    coverage,
    evaluate_generation,
    metrics_from_distances,
    minimum_matching_distance,
    one_nn_accuracy,
)
from nvmg_warp.metrics.io import load_point_sets, sample_surface_points

# --------------------------------------------------------------------------- distances


pytestmark = pytest.mark.usefixtures("single_thread_torch")



def test_chamfer_hand_computed_unequal_counts():
    """CD = mean sq. NN a->b + mean sq. NN b->a: a->b (1 + 2)/2, b->a 1, total 2.5."""
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[0.0, 0, 1]])
    assert chamfer_distance(a, b) == pytest.approx(2.5, abs=1e-15)
    assert chamfer_distance(b, a) == pytest.approx(2.5, abs=1e-15)


def test_chamfer_is_squared_not_euclidean():
    """Translating a cloud by t gives CD = 2 t^2 (squared distances, PointFlow convention)."""
    rng = np.random.default_rng(0)
    a = rng.random((1, 3))
    assert chamfer_distance(a, a + [0.0, 0.0, 3.0]) == pytest.approx(18.0, rel=1e-12)
    c = rng.random((50, 3))
    assert chamfer_distance(c, c[::-1]) == 0.0


def test_emd_exact_hand_computed():
    """Two points lifted by 1: matching straight up costs 1 each; crossing would cost sqrt(2)."""
    a = np.array([[0.0, 0, 0], [1, 0, 0]])
    b = np.array([[1.0, 0, 1], [0, 0, 1]])
    assert emd_exact(a, b) == pytest.approx(1.0, abs=1e-15)
    assert emd_exact(a, a[::-1]) == 0.0


def test_emd_exact_matches_brute_force_permutations():
    """On 5 points the Hungarian result equals the minimum over all 120 bijections (mean Euclidean)."""
    rng = np.random.default_rng(1)
    for _ in range(5):
        a, b = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
        cost = np.linalg.norm(a[:, None] - b[None], axis=2)
        brute = min(cost[np.arange(5), list(p)].mean() for p in itertools.permutations(range(5)))
        np.testing.assert_allclose(emd_exact(a, b), brute, rtol=1e-12)


def test_emd_approx_within_tolerance_and_below_exact():
    """Sinkhorn dual bound: <= exact (weak duality) and within 2 % of it; the rounded plan is >= exact."""
    rng = np.random.default_rng(2)
    a = rng.random((4, 96, 3))
    b = rng.random((4, 96, 3)) * [1.0, 0.5, 1.0] + [0.2, 0.0, 0.0]
    lower, upper = emd_approx_batch(a, b, bounds=True)
    for i in range(4):
        ex = emd_exact(a[i], b[i])
        lo, up = float(lower[i]), float(upper[i])
        assert lo <= ex + 1e-9
        assert up >= ex - 1e-9
        np.testing.assert_allclose(lo, ex, rtol=0.02)
    np.testing.assert_allclose(emd_approx(a[0], b[0]), float(lower[0]), rtol=1e-12)


def test_emd_approx_of_identical_clouds_is_near_zero():
    """A cloud against a permutation of itself: the bound is ~0 (not negative beyond round-off)."""
    a = np.random.default_rng(3).random((64, 3))
    val = emd_approx(a, a[np.random.default_rng(4).permutation(64)])
    assert abs(val) < 2e-3


def test_hausdorff_hand_computed():
    """Hausdorff of {0} and {0, 3e_x} is 3 (the far point of b)."""
    assert hausdorff_distance([[0.0, 0, 0]], [[0.0, 0, 0], [3, 0, 0]]) == pytest.approx(3.0)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((4, 2)), np.full((3, 3), np.nan)])
def test_distance_input_errors(bad):
    """Empty, wrong-width and NaN clouds raise MetricInputError (an NvmgError -> CLI exit 2)."""
    with pytest.raises(MetricInputError):
        chamfer_distance(bad, np.zeros((2, 3)))
    assert issubclass(MetricInputError, NvmgError)


def test_emd_needs_equal_sizes():
    """EMD is a bijection: unequal point counts are rejected."""
    with pytest.raises(MetricInputError):
        emd_exact(np.zeros((3, 3)), np.zeros((4, 3)))


def test_pairwise_matches_single_pair_functions_and_cache(tmp_path):
    """Batched matrices equal pair-by-pair values; symmetric mode mirrors; the cache is reused."""
    rng = np.random.default_rng(5)
    a, b = rng.random((3, 20, 3)), rng.random((4, 20, 3))
    calls = []
    d = pairwise_distances(a, b, metric="cd", batch_size=3, cache_dir=tmp_path,
                           progress=lambda done, total: calls.append((done, total)))
    want = np.array([[chamfer_distance(x, y) for y in b] for x in a])
    np.testing.assert_allclose(d, want, rtol=1e-10)
    assert calls[-1] == (12, 12)
    assert len(list(tmp_path.glob("cd-*.npz"))) == 1
    calls.clear()
    d2 = pairwise_distances(a, b, metric="cd", batch_size=3, cache_dir=tmp_path,
                            progress=lambda done, total: calls.append(done))
    assert calls == []  # served from the cache
    np.testing.assert_array_equal(d, d2)
    e = pairwise_distances(a, a, metric="emd_exact", symmetric=True)
    want = np.array([[emd_exact(x, y) for y in a] for x in a])
    np.testing.assert_allclose(e, want, rtol=1e-12, atol=1e-15)
    assert cache_key(a, b, "cd", {}) != cache_key(a, b + 1e-9, "cd", {})


# --------------------------------------------------------------------------- generation metrics


def test_one_nn_hand_computed():
    """S={s0,s1}, R={r0,r1}: NN(s0)=s1 ok, NN(s1)=r1 wrong, NN(r0)=r1 ok, NN(r1)=s1 wrong -> 50 %."""
    d_ss = [[0, 1], [1, 0]]
    d_rr = [[0, 2], [2, 0]]
    d_sr = [[3, 3], [4, 0.5]]
    assert one_nn_accuracy(d_ss, d_rr, d_sr) == pytest.approx(0.5)
    assert one_nn_accuracy(d_ss, d_rr, d_sr, ties="first") == pytest.approx(0.5)


def test_one_nn_disjoint_far_sets_is_100():
    """Two tight clusters far apart: every nearest neighbour has the same label."""
    rng = np.random.default_rng(6)
    s = rng.normal(size=(6, 32, 3)) * 0.05
    r = rng.normal(size=(7, 32, 3)) * 0.05 + 10.0
    m = pairwise_distance_sets(s, r, metric="cd")
    assert one_nn_accuracy(m["ss"], m["rr"], m["sr"]) == 1.0


def test_one_nn_copies_of_the_references_is_0():
    """A generator that returns the references themselves: each copy's NN is its original -> 0 %."""
    r = np.random.default_rng(7).random((5, 32, 3))
    m = pairwise_distance_sets(r.copy(), r, metric="cd")
    assert one_nn_accuracy(m["ss"], m["rr"], m["sr"]) == 0.0


def test_one_nn_all_tied_is_about_50_fractional_and_first():
    """n identical clouds per side, all distances 0: fractional gives (n-1)/(2n-1); 'first' gives 50 %.

    'first' picks the lowest stacked index ([R, S] order): every reference finds a reference, every
    sample finds reference 0, so exactly |R|/(|R|+|S|) = 50 % are right.
    """
    n = 10
    z = np.zeros((n, n))
    assert one_nn_accuracy(z, z, z) == pytest.approx((n - 1) / (2 * n - 1))
    assert one_nn_accuracy(z, z, z, ties="first") == pytest.approx(0.5)


def test_one_nn_two_draws_of_one_distribution_is_near_50():
    """Independent draws of the same shape distribution are indistinguishable: 1-NN near 50 %."""
    rng = np.random.default_rng(8)

    def draw(k):
        scale = rng.uniform(0.5, 1.5, size=(k, 1, 3))
        return rng.normal(size=(k, 48, 3)) * scale

    m = pairwise_distance_sets(draw(40), draw(40), metric="cd")
    acc = one_nn_accuracy(m["ss"], m["rr"], m["sr"])
    assert 0.35 <= acc <= 0.65


def test_mmd_and_cov_hand_computed():
    """MMD = mean_r min_s D: [1, 2] -> 1.5. COV: argmins {r0, r1} -> 100 %, {r0} -> 50 %."""
    d_sr = np.array([[1.0, 4.0], [3.0, 2.0]])
    assert minimum_matching_distance(d_sr) == pytest.approx(1.5)
    assert coverage(d_sr) == 1.0
    assert coverage([[1.0, 4.0], [2.0, 5.0]]) == 0.5
    assert coverage([[1.0, 1.0, 9.0]]) == pytest.approx(1 / 3)  # tie -> lowest index, 1 of 3


def test_cov_of_set_against_itself_is_100_and_mmd_is_0():
    """Every reference is its own copy's nearest; and its distance to it is 0."""
    r = np.random.default_rng(9).random((6, 40, 3))
    for metric in ("cd", "emd_exact"):
        m = pairwise_distance_sets(r, r, metric=metric)
        out = metrics_from_distances(m["ss"], m["rr"], m["sr"])
        assert out["cov"] == 100.0
        assert out["mmd"] == pytest.approx(0.0, abs=1e-12)


def test_metric_matrix_shape_errors():
    """Mismatched matrix shapes raise MetricInputError."""
    with pytest.raises(MetricInputError):
        one_nn_accuracy(np.zeros((2, 2)), np.zeros((3, 3)), np.zeros((2, 2)))
    with pytest.raises(MetricInputError):
        coverage(np.zeros((0, 3)))
    with pytest.raises(MetricInputError):
        one_nn_accuracy(np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), ties="random")


def test_evaluate_generation_keys_and_units():
    """The six keys; percent for 1-NN/COV; exact and approximate EMD agree within tolerance here."""
    rng = np.random.default_rng(10)
    s = rng.random((4, 32, 3))
    r = rng.random((5, 32, 3)) + 3.0
    res = evaluate_generation(s, r, emd="exact")
    d = res.to_dict()
    assert tuple(d) == RESULT_KEYS
    assert d["1nn_cd"] == 100.0 and d["1nn_emd"] == 100.0
    assert 0.0 < d["cov_cd"] <= 100.0
    assert d["mmd_emd"] > 2.0  # the sets are ~3 sqrt(3) apart
    approx = evaluate_generation(s, r, emd="approx", cd=False).to_dict()
    assert approx["1nn_cd"] is None
    np.testing.assert_allclose(approx["mmd_emd"], d["mmd_emd"], rtol=0.02)


def test_evaluate_generation_rejects_unequal_point_counts():
    """Samples and references must have the same number of points per cloud."""
    with pytest.raises(MetricInputError):
        evaluate_generation(np.zeros((2, 8, 3)), np.zeros((2, 9, 3)), emd=None)


# --------------------------------------------------------------------------- io


def _write_cube_obj(path, scale=1.0):
    import trimesh

    trimesh.creation.box(extents=[scale] * 3).export(path)


def test_load_point_sets_from_folders_and_npz(tmp_path):
    """npy (N,3), npy (K,N,3) and npz batches load sorted and resampled; meshes are surface-sampled."""
    rng = np.random.default_rng(11)
    (tmp_path / "a").mkdir()
    np.save(tmp_path / "a" / "0.npy", rng.random((100, 3)))
    np.save(tmp_path / "a" / "1.npy", rng.random((2, 10, 3)))
    np.savez(tmp_path / "a" / "2.npz", x=rng.random((3, 64, 3)))
    sets = load_point_sets(tmp_path / "a", points=64, seed=0)
    assert sets.shape == (6, 64, 3)
    np.testing.assert_array_equal(sets, load_point_sets(tmp_path / "a", points=64, seed=0))
    np.savez(tmp_path / "b.npz", clouds=rng.random((4, 16, 3)))
    assert load_point_sets(tmp_path / "b.npz", points=None).shape == (4, 16, 3)
    (tmp_path / "m").mkdir()
    _write_cube_obj(tmp_path / "m" / "cube.obj", scale=2.0)
    pts = load_point_sets(tmp_path / "m", points=500)[0]
    assert pts.shape == (500, 3)
    np.testing.assert_allclose(np.abs(pts).max(1), 1.0, atol=1e-12)  # on the faces of the box


def test_load_point_sets_errors(tmp_path):
    """Missing path, empty folder, wrong array shape raise NvmgError subclasses."""
    with pytest.raises(MetricInputError):
        load_point_sets(tmp_path / "missing")
    with pytest.raises(MetricInputError):
        load_point_sets(tmp_path)
    np.save(tmp_path / "bad.npy", np.zeros((5, 2)))
    with pytest.raises(MetricInputError):
        load_point_sets(tmp_path)
    with pytest.raises(InvalidMeshError):
        sample_surface_points(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)

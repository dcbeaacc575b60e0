"""``nvmg-warp eval generation --category``: model samples -> surfaces -> clouds vs the held-out meshes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nvmg_warp.cli import main
from nvmg_warp.metrics.generation import RESULT_KEYS

pytest.importorskip("skimage")
shapes = pytest.importorskip("nvmg_warp.metrics.shapes")


pytestmark = pytest.mark.usefixtures("single_thread_torch")


def _in_range(d: dict, *, emd: bool) -> None:
    assert set(d) == set(RESULT_KEYS)
    for tag in ("cd", "emd") if emd else ("cd",):
        assert 0.0 <= d[f"1nn_{tag}"] <= 100.0
        assert 0.0 < d[f"cov_{tag}"] <= 100.0
        assert 0.0 < d[f"mmd_{tag}"] < 4.0  # clouds live in [-1, 1]^3


@pytest.mark.filterwarnings("ignore:.*still implausible:RuntimeWarning")  # 2 DDIM steps make blobs
def test_category_samples_the_model_and_prints_json(capsys, tmp_path):
    """--category chair --n 2 samples the shipped model, meshes by marching cubes, prints the six keys."""
    rc = main(["eval", "generation", "--category", "chair", "--n", "2", "--steps", "2", "--method", "vox",
               "--points", "256", "--emd", "exact", "--emd-points", "64", "--json", "--quiet",
               "--cache-dir", str(tmp_path / "cache")])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    _in_range(d, emd=True)
    assert len(list((tmp_path / "cache" / "clouds").glob("*.npy"))) == 4  # 2 samples + 2 references


def test_samples_npz_with_nvmg_mesher(capsys, tmp_path):
    """--samples-npz evaluates given grids (key = class) through the NVMG mesher; --emd none leaves EMD out."""
    grids = shapes.reference_grids("chair", 2, start=2)  # held-out shapes other than the 2 references
    path = tmp_path / "s.npz"
    np.savez_compressed(path, chair=grids, table=grids[:1])
    rc = main(["eval", "generation", "--category", "chair", "--n", "2", "--samples-npz", str(path),
               "--method", "nvmg", "--points", "256", "--emd", "none", "--json", "--quiet", "--device", "cpu"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    _in_range(d, emd=False)
    assert d["1nn_emd"] is None and d["mmd_emd"] is None


def test_reference_mesh_and_its_grid_share_the_unit_frame():
    """A held-out mesh mapped into its grid's unit frame spans the same voxels as its training-style grid."""
    v, _ = shapes.reference_surface("table", 0)
    grid = shapes.reference_grids("table", 1)[0]
    idx = np.argwhere(grid)
    lo_vox, hi_vox = idx.min(0), idx.max(0) + 1  # occupied voxel range, in voxels
    lo_mesh, hi_mesh = v.min(0) * shapes.RESOLUTION, v.max(0) * shapes.RESOLUTION
    np.testing.assert_allclose(lo_vox, lo_mesh, atol=1.0)  # the 0.5-voxel band: within one voxel
    np.testing.assert_allclose(hi_vox, hi_mesh, atol=1.0)
    assert np.isclose((hi_mesh - lo_mesh).max(), shapes.RESOLUTION - 2 * shapes.PADDING)


@pytest.mark.parametrize("normalize", ["box", "grid"])
def test_own_grids_give_small_cd_to_their_references(normalize):
    """The val shapes' own grids through the sample path land on their reference clouds (same frame)."""
    from nvmg_warp.metrics.parallel import distance_matrix

    ref = shapes.reference_clouds("chair", 3, points=512, normalize=normalize)
    grids = shapes.reference_grids("chair", 3)
    for method in ("vox", "nvmg"):
        clouds, failed = shapes.grid_clouds(grids, method, points=512, normalize=normalize, device="cpu")
        assert failed == {}
        d = distance_matrix(clouds, ref, metric="cd")
        own = np.diag(d)
        other = d[~np.eye(3, dtype=bool)]
        assert own.max() < 0.03, (method, own)
        assert own.max() < 0.5 * other.min(), (method, d)


def test_parallel_matrices_match_pairwise_distances_and_share_its_cache(tmp_path):
    """KD-tree CD and exact EMD on 2 processes equal pairwise_distances; its cache file is reused."""
    from nvmg_warp.metrics import parallel
    from nvmg_warp.metrics.distances import pairwise_distances
    from nvmg_warp.metrics.parallel import distance_matrix

    rng = np.random.default_rng(3)
    a, b = rng.random((21, 20, 3)), rng.random((20, 20, 3)) + 0.2
    assert a.shape[0] * b.shape[0] >= parallel._MIN_POOL_PAIRS_CD  # large enough to use the processes
    for metric in ("cd", "emd_exact"):
        want = pairwise_distances(a, b, metric=metric, symmetric=False, cache_dir=tmp_path)
        got = distance_matrix(a, b, metric=metric, workers=2)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(distance_matrix(a, a, metric=metric, symmetric=True),
                                   pairwise_distances(a, a, metric=metric, symmetric=True), rtol=1e-12, atol=1e-15)
    # a cache hit returns the stored matrix, whatever the workers
    files = sorted(tmp_path.glob("cd-*.npz"))
    assert len(files) == 1
    np.savez(files[0], distances=np.full((21, 20), 7.0), metric="cd")
    assert (distance_matrix(a, b, metric="cd", cache_dir=tmp_path) == 7.0).all()


def test_load_sample_grids_formats(tmp_path):
    """Per-class .npz keys, a single 'voxels' array, and nvmg-warp generate folders (numeric order)."""
    g = np.zeros((3, 8, 8, 8), bool)
    g[:, 2:5, 2:5, 2:5] = True
    g[1, 0, 0, 0] = True
    np.savez(tmp_path / "a.npz", chair=g, lamp=g[:1])
    assert shapes.load_sample_grids(tmp_path / "a.npz", "lamp").shape == (1, 8, 8, 8)
    np.savez(tmp_path / "b.npz", voxels=g.astype(np.uint8))
    assert shapes.load_sample_grids(tmp_path / "b.npz", "bench").dtype == bool
    d = tmp_path / "gen"
    d.mkdir()
    for i in (10, 2):
        np.save(d / f"chair_{i}.npy", g[1] if i == 2 else g[0])
    np.save(d / "chair_preview.npy", g[0])  # not a sample
    out = shapes.load_sample_grids(d, "chair")
    assert out.shape == (2, 8, 8, 8) and out[0, 0, 0, 0] and not out[1, 0, 0, 0]


def test_bad_category_exits_2(capsys):
    """An unknown class is one clear error line and exit code 2."""
    rc = main(["eval", "generation", "--category", "sofa", "--n", "2", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "unknown category 'sofa'" in err and "chair" in err


def test_samples_npz_without_the_class_key_exits_2(tmp_path, capsys):
    """An .npz lacking the class (and no single 'voxels' array) names the keys it has."""
    path = tmp_path / "s.npz"
    np.savez(path, table=np.zeros((2, 32, 32, 32), bool), lamp=np.zeros((2, 32, 32, 32), bool))
    rc = main(["eval", "generation", "--category", "chair", "--n", "2", "--samples-npz", str(path), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "no array 'chair'" in err and "table, lamp" in err


@pytest.mark.parametrize("argv, message", [
    (["--category", "chair", "--samples", "x", "--reference", "y"], "not both"),
    (["--samples", "x"], "give --samples and --reference"),
    (["--samples", "x", "--reference", "y", "--samples-npz", "z"], "--samples-npz needs --category"),
    (["--category", "chair", "--n", "0"], "argument --n: must be in"),
])
def test_inconsistent_flags_exit_2(argv, message, capsys):
    """Conflicting or missing inputs are rejected before any work."""
    assert main(["eval", "generation", "--quiet", *argv]) == 2
    assert message in capsys.readouterr().err


def test_bad_grids_in_npz_exit_2(tmp_path, capsys):
    """Grids that are not (K, r, r, r) 0/1 are refused with their shape."""
    path = tmp_path / "s.npz"
    np.savez(path, chair=np.zeros((2, 32, 32), bool))
    assert main(["eval", "generation", "--category", "chair", "--samples-npz", str(path), "--n", "1",
                 "--quiet"]) == 2
    assert "(K>0, r, r, r)" in capsys.readouterr().err


def test_chamfer_matrix_equals_pairwise_chamfer():
    """KD-tree CD matrices (threads, symmetric or not) equal the one-pair chamfer_distance to round-off."""
    from nvmg_warp.metrics.distances import chamfer_distance
    from nvmg_warp.metrics.parallel import chamfer_matrix

    rng = np.random.default_rng(4)
    a, b = rng.random((5, 40, 3)), rng.random((4, 33, 3)) * 1.5
    want = np.array([[chamfer_distance(x, y) for y in b] for x in a])
    np.testing.assert_allclose(chamfer_matrix(a, b, threads=2), want, rtol=1e-12, atol=1e-15)
    want = np.array([[chamfer_distance(x, y) for y in a] for x in a])
    np.testing.assert_allclose(chamfer_matrix(a, a, symmetric=True), want, rtol=1e-12, atol=1e-15)


def test_fps_subset_spreads_points_and_is_seeded():
    """Farthest-point subsets are subsets, seeded, and cover a cloud better than random subsets of the size."""
    from scipy.spatial import cKDTree

    from nvmg_warp.metrics.parallel import subsample

    rng = np.random.default_rng(5)
    x = rng.random((3, 500, 3))
    f = subsample(x, 40, seed=2, method="fps")
    assert f.shape == (3, 40, 3)
    np.testing.assert_array_equal(f, subsample(x, 40, seed=2, method="fps"))
    for c, s in zip(x, f):
        assert {tuple(p) for p in s} <= {tuple(p) for p in c}
        assert len({tuple(p) for p in s}) == 40
    r = subsample(x, 40, seed=2, method="random")
    cover = lambda full, sub: cKDTree(sub).query(full)[0].max()  # noqa: E731
    assert all(cover(c, s) < cover(c, q) for c, s, q in zip(x, f, r))


def test_emd_lower_bound_holds():
    """The projection / centroid bound never exceeds the exact EMD."""
    from nvmg_warp.metrics.distances import emd_exact
    from nvmg_warp.metrics.parallel import emd_lower_bounds

    rng = np.random.default_rng(6)
    x = rng.random((6, 30, 3)) * rng.random((6, 1, 3)) + rng.random((6, 1, 3))
    lb = emd_lower_bounds(x)
    for i in range(6):
        for j in range(6):
            assert lb[i, j] <= emd_exact(x[i], x[j]) + 1e-12
    assert (lb[~np.eye(6, dtype=bool)] > 0).all()


@pytest.mark.parametrize("duplicates", [False, True])
def test_pruned_emd_gives_the_metrics_of_the_full_matrices(duplicates):
    """Skipping the EMD entries no minimum can use changes none of 1-NN / MMD / COV (ties included)."""
    from nvmg_warp.metrics.distances import pairwise_distance_sets
    from nvmg_warp.metrics.generation import metrics_from_distances
    from nvmg_warp.metrics.parallel import pruned_emd_matrices

    rng = np.random.default_rng(7)
    # two families of clouds, the samples a bit off the references: a mix of near and far pairs
    base = rng.random((4, 24, 3))
    s = np.concatenate([base[rng.integers(4, size=9)] + 0.08 * rng.normal(size=(9, 24, 3))])
    r = np.concatenate([base[rng.integers(4, size=8)] + 0.05 * rng.normal(size=(8, 24, 3))])
    if duplicates:  # exact ties: copies of clouds across and within the sets
        s[1], s[4], r[2] = r[0], r[0], s[3]
    full = pairwise_distance_sets(s, r, metric="emd_exact")
    pruned, stats = pruned_emd_matrices(s, r, workers=1)
    assert stats["pairs_computed"] < stats["pairs_total"]  # something was skipped
    want = metrics_from_distances(full["ss"], full["rr"], full["sr"])
    got = metrics_from_distances(pruned["ss"], pruned["rr"], pruned["sr"])
    assert got == pytest.approx(want, rel=1e-12, abs=1e-15)
    finite = np.isfinite(pruned["sr"])
    np.testing.assert_allclose(pruned["sr"][finite], full["sr"][finite], rtol=1e-12)


def test_evaluate_clouds_reports_emd_kind_and_subset_error():
    """The default exact EMD runs on subsets, says so, and measures its error against the full clouds."""
    from nvmg_warp.metrics.parallel import evaluate_clouds

    rng = np.random.default_rng(8)
    s, r = rng.random((4, 300, 3)), rng.random((5, 300, 3)) + 0.1
    res = evaluate_clouds(s, r, emd_points=64, emd_check=2)
    m = res.meta
    assert m["emd_points"] == 64 and "64-point farthest-point subsets" in m["emd_kind"]
    assert m["emd_check"]["pairs"] == 2 and m["emd_check"]["full_points"] == 300
    assert abs(m["emd_check"]["mean_rel_error"]) < 0.5
    d = res.to_dict()
    assert d["emd"] == m["emd_kind"] and d["emd_points"] == 64
    assert 0 <= d["1nn_emd"] <= 100 and d["mmd_emd"] > 0

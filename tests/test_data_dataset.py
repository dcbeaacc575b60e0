"""Dataset builder: shard round trip, disjoint split, resume, failure reporting, loader, Dask parity."""

import json

import numpy as np
import pytest

from nvmg_warp.data.dataset import (
    ItemSpec,
    SampleConfig,
    build_dataset,
    folder_items,
    procedural_items,
    read_shard,
    split_items,
)
from nvmg_warp.data.procedural import generate_shape
from nvmg_warp.errors import NvmgError

SMALL = SampleConfig(resolution=16, samples=300, surface_points=64)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    items = procedural_items(["chair", "lamp"], 3, seed=0)
    events = []
    res = build_dataset(items, out, config=SMALL, seed=1, shard_size=2, workers=1, callback=events.append)
    return out, items, res, events


def test_voxels_round_trip_through_shards(built):
    """The unpacked shard grid equals the voxelization of the normalised mesh, placement included."""
    from nvmg_warp.tetra import voxels_to_tets
    from nvmg_warp.voxelize import normalize_unit_cube, voxelize_mesh

    out, items, res, _ = built
    assert not res.failed
    shard = read_shard(out / res.manifest["shards"][0]["file"])
    key = str(shard["keys"][0])
    cat, seed = key.split("/")
    mesh = generate_shape(cat, int(seed))
    v01, _, _ = normalize_unit_cube(mesh.vertices)
    grid = voxels_to_tets(voxelize_mesh(v01, mesh.faces, 16, device="cpu")).grid
    np.testing.assert_array_equal(shard["voxels"][0], grid.occupancy)
    np.testing.assert_allclose(shard["origin"][0], grid.origin)
    assert shard["points"].shape == (len(shard["keys"]), 300, 3) and shard["points"].dtype == np.float32
    assert shard["surface"].shape == (len(shard["keys"]), 64, 3)
    # queries stay in a band around the surface: within a few voxels of their closest point
    dist = np.linalg.norm(shard["points"] - shard["closest"], axis=-1)
    assert dist.max() < 4 * shard["pitch"].max()


def test_split_is_disjoint_and_complete(built):
    """Every item lands in exactly one split; each category has val and test items."""
    out, items, res, _ = built
    manifest = json.loads((out / "manifest.json").read_text())
    seen = {}
    for shard in manifest["shards"]:
        for key in shard["keys"]:
            assert key not in seen
            seen[key] = shard["split"]
    assert sorted(seen) == sorted(it.key for it in items)
    for cat in ("chair", "lamp"):
        assert {s for k, s in seen.items() if k.startswith(cat)} == {"train", "val", "test"}
    many = [ItemSpec(f"c/{i}", "c", seed=i) for i in range(50)]
    parts = split_items(many, seed=3)
    keys = [set(it.key for it in parts[s]) for s in ("train", "val", "test")]
    assert not (keys[0] & keys[1]) and not (keys[0] & keys[2]) and not (keys[1] & keys[2])
    assert len(parts["train"]) == 40 and split_items(many, seed=3) == parts


def test_rerun_skips_finished_shards(built):
    """A second build over the same folder writes nothing and reports every shard as skipped."""
    out, items, res, events = built
    assert events[-1]["done"] == len(items)
    again = build_dataset(items, out, config=SMALL, seed=1, shard_size=2, workers=1)
    assert again.written == [] and sorted(again.skipped) == sorted(res.written)


def test_loader_reads_shards_lazily(built):
    """VoxelShardDataset returns tensors of the stated shapes and keeps at most cache_shards decoded."""
    torch = pytest.importorskip("torch")
    from nvmg_warp.data.loader import VoxelShardDataset

    out, items, res, _ = built
    ds = VoxelShardDataset(out, "train", points_per_item=100, cache_shards=1)
    assert len(ds) == res.manifest["splits"]["train"]
    for i in ds.shard_order():
        item = ds[i]
        assert item["voxels"].shape == (1, 16, 16, 16) and item["voxels"].dtype == torch.float32
        assert item["points"].shape == (100, 3) and item["closest"].shape == (100, 3)
        assert len(ds._cache) <= 1
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["voxels"].shape == (2, 1, 16, 16, 16)
    with pytest.raises(NvmgError):
        VoxelShardDataset(out, "holdout")


def test_failed_items_are_reported_and_retried(tmp_path):
    """An unreadable mesh fails twice, is listed in the manifest, and its shard is not written."""
    src = tmp_path / "src" / "cube"
    src.mkdir(parents=True)
    generate_shape("bench", 0).export(src / "good.obj")
    (src / "bad.obj").write_text("this is not a mesh\n")
    items = folder_items(tmp_path / "src")
    assert [it.category for it in items] == ["cube", "cube"]
    events = []
    res = build_dataset(
        items,
        tmp_path / "out",
        config=SMALL,
        shard_size=1,
        workers=1,
        callback=events.append,
        fractions=(1, 0, 0),
    )
    assert [f["key"] for f in res.failed] == ["cube/bad.obj"]
    assert [e["retry"] for e in events if e["error"]] == [True, False]
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["failed"][0]["key"] == "cube/bad.obj"
    assert len(res.written) == 1


def test_dask_cluster_gives_identical_results(tmp_path, built):
    """Items run on a dask LocalCluster produce byte-identical shard arrays to the inline run."""
    distributed = pytest.importorskip("dask.distributed")
    out, items, res, _ = built
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cl:
        dres = build_dataset(
            items, tmp_path / "dask", config=SMALL, seed=1, shard_size=2, scheduler=cl.scheduler_address
        )
    assert not dres.failed and sorted(dres.written) == sorted(res.written)
    for name in res.written:
        a, b = read_shard(out / name), read_shard(tmp_path / "dask" / name)
        for k in a:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_bad_build_input():
    """Empty item lists and bad config values raise NvmgError."""
    with pytest.raises(NvmgError):
        build_dataset([], "/nonexistent/never")
    with pytest.raises(NvmgError):
        SampleConfig(voxelizer="magic").validate()
    with pytest.raises(NvmgError):
        procedural_items(["chair"], 0)

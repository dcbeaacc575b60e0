"""A sim body keeps its largest part: the CLI says so on stderr and the summary counts what was dropped."""

from __future__ import annotations

import json
import subprocess
import sys

import trimesh


def test_mesh_for_sim_warns_about_dropped_part(tmp_path):
    big = trimesh.creation.box((0.06, 0.06, 0.06))
    small = trimesh.creation.box((0.02, 0.02, 0.02))
    small.apply_translation((0.07, 0.0, 0.0))  # apart from the big box: a second part
    src = tmp_path / "two_boxes.obj"
    trimesh.util.concatenate([big, small]).export(src)
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "nvmg_warp.cli", "mesh", str(src), "-o", str(out), "--for-sim",
                        "--target-tets", "600", "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)["results"][0]
    assert res["parts"] == 2 and res["dropped_tets"] > 0
    assert 0.0 < res["dropped_volume_share"] < 0.2  # the small box: (2/6)^3 = 3.6 % of the volume
    assert "warning: two_boxes: the mesh has 2 face-connected parts" in r.stderr
    assert "PartsDroppedWarning" not in r.stderr  # the CLI's own line only, no Python warning text
    rep = json.loads((out / "two_boxes.quality.json").read_text())
    assert rep["sim"]["preparation"]["dropped_tets"] == res["dropped_tets"]
    # what is kept is the big box alone
    assert abs(rep["sim"]["volume_m3"] - 0.06**3) < 0.25 * 0.06**3


def test_generate_sim_body_warns_about_dropped_part():
    import pytest

    from nvmg_warp.errors import PartsDroppedWarning
    from nvmg_warp.pipeline import generate_sim_body

    big = trimesh.creation.box((0.06, 0.06, 0.06))
    small = trimesh.creation.box((0.02, 0.02, 0.02))
    small.apply_translation((0.07, 0.0, 0.0))
    with pytest.warns(PartsDroppedWarning, match="largest of 2 face-connected parts"):
        body = generate_sim_body(trimesh.util.concatenate([big, small]), target_tets=600, check=False)
    assert body.quality["preparation"]["dropped_tets"] > 0


def test_face_components_packed_keys_match_the_row_unique_path():
    """Face-connected labels from packed int64 face keys equal those of np.unique(axis=0), including parts that
    touch only at an edge or a corner (separate parts), and ids past the packing's 21 bits take the old path."""
    import numpy as np

    from nvmg_warp import topology

    # two tets sharing a face (one part); one sharing only an edge with them; one apart; one sharing a corner
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [3, 4, 5, 6], [7, 8, 9, 10], [10, 11, 12, 13]], dtype=np.int64)
    fast = topology.face_components(tets)
    assert fast[0] == fast[1] and len(set(fast.tolist())) == 4

    def same_partition(a, b):
        pairs = set(zip(a.tolist(), b.tolist()))
        return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))

    big = tets + (1 << 21)  # past the packing: the np.unique(axis=0) path
    assert same_partition(fast, topology.face_components(big))

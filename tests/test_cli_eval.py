"""``nvmg-warp eval generation`` and ``nvmg-warp eval quality`` through ``main([...])``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nvmg_warp.cli import main
from nvmg_warp.metrics.generation import RESULT_KEYS

pytestmark = pytest.mark.usefixtures("single_thread_torch")



@pytest.fixture
def two_sets(tmp_path):
    rng = np.random.default_rng(0)
    a, b = tmp_path / "samples", tmp_path / "reference"
    a.mkdir()
    b.mkdir()
    for i in range(4):
        np.save(a / f"{i}.npy", rng.random((40, 3)))
    np.savez(b / "batch.npz", clouds=rng.random((5, 40, 3)) + 5.0)
    return a, b


def test_eval_generation_json_keys(two_sets, capsys):
    """--json prints one object with the six keys; far-apart sets give 1-NN 100 %."""
    a, b = two_sets
    rc = main(["eval", "generation", "--samples", str(a), "--reference", str(b), "--json",
               "--points", "32", "--emd", "exact", "--quiet"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d) == set(RESULT_KEYS)
    assert d["1nn_cd"] == 100.0 and d["1nn_emd"] == 100.0
    assert 0.0 < d["cov_emd"] <= 100.0


def test_eval_generation_markdown_table(two_sets, capsys, tmp_path):
    """Without --json a markdown table is printed; --cache-dir writes content-hashed .npz matrices."""
    a, b = two_sets
    rc = main(["eval", "generation", "--samples", str(a), "--reference", str(b), "--points", "16",
               "--emd", "approx", "--cache-dir", str(tmp_path / "cache"), "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| 1-NN accuracy [%] (50 ideal) | 100.00 | 100.00 |" in out
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 6  # ss, rr, sr for CD and EMD


def test_eval_generation_missing_folder_exits_2(tmp_path, capsys):
    """A missing folder is bad input: exit code 2 and one stderr line."""
    rc = main(["eval", "generation", "--samples", str(tmp_path / "nope"), "--reference", str(tmp_path),
               "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0]


def test_eval_generation_empty_folder_exits_2(tmp_path, capsys):
    """An empty folder is bad input (exit 2)."""
    (tmp_path / "e").mkdir()
    rc = main(["eval", "generation", "--samples", str(tmp_path / "e"), "--reference", str(tmp_path / "e")])
    assert rc == 2


def _report(v, t, ar):
    return {"vertex_count": v, "tet_count": t, "inverted_tets": 0,
            "tet_aspect_ratio": {"mean": ar, "median": ar, "min": 1.0, "max": 2 * ar},
            "tri_aspect_ratio": {"mean": 1.2, "median": 1.1, "min": 1.0, "max": 3.0},
            "dihedral_deg": {"min": 20.0, "max": 140.0}, "self_intersections": 0,
            "watertight": True, "manifold": True, "chamfer": 0.01}


def test_eval_quality_reports_table_and_json(tmp_path, capsys):
    """*.quality.json files become table rows (sorted), or a JSON list with --json."""
    (tmp_path / "b.quality.json").write_text(json.dumps(_report(10, 20, 1.5)))
    (tmp_path / "a.quality.json").write_text(json.dumps(_report(8, 12, 1.25)))
    assert main(["eval", "quality", str(tmp_path)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("| file | V | T |")
    assert out[2].startswith("| a | 8 | 12 | 0 | 1.25 |") and out[3].startswith("| b | 10 | 20 |")
    assert main(["eval", "quality", str(tmp_path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["file"] for r in rows] == ["a", "b"] and rows[1]["tetAR max"] == 3.0


def test_eval_quality_measures_tet_files(tmp_path, capsys):
    """A .vtu tet mesh without a report is measured by nvmg_warp.quality.quality_report."""
    meshio = pytest.importorskip("meshio")
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    meshio.write(tmp_path / "tet.vtu", meshio.Mesh(pts, [("tetra", np.array([[0, 1, 2, 3]]))]))
    assert main(["eval", "quality", str(tmp_path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["file"] == "tet.vtu" and rows[0]["T"] == 1 and rows[0]["watertight"] is True


def test_eval_quality_empty_folder_exits_2(tmp_path):
    """No reports and no tet meshes: exit 2."""
    assert main(["eval", "quality", str(tmp_path)]) == 2

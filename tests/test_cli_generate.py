"""``nvmg-warp generate`` with the shipped default weights (fresh install, no training), few steps."""

import json

import numpy as np
import pytest

from nvmg_warp.cli import main
from nvmg_warp.generate import DEFAULT_WEIGHTS, available_categories


def test_shipped_weights_load_and_know_the_five_classes():
    assert DEFAULT_WEIGHTS.is_file(), "shipped weights missing from nvmg_warp/assets"
    assert DEFAULT_WEIGHTS.stat().st_size < 10e6  # small fp16 export
    assert available_categories() == ["chair", "table", "lamp", "bench", "airplane"]


def test_generate_cli_writes_npy_and_preview(tmp_path):
    rc = main(["generate", "--category", "chair", "-n", "2", "-o", str(tmp_path), "--steps", "3",
               "--seed", "1", "--quiet", "--no-redraw"])
    assert rc == 0
    for i in range(2):
        g = np.load(tmp_path / f"chair_{i}.npy")
        assert g.shape == (32, 32, 32) and g.dtype == bool
    assert (tmp_path / "chair_preview.png").stat().st_size > 500
    assert not list(tmp_path.glob(".*tmp*"))  # atomic writes leave no temporaries
    # same seed -> same grids
    rc = main(["generate", "--category", "chair", "-n", "1", "-o", str(tmp_path / "again"), "--steps", "3",
               "--seed", "1", "--quiet", "--no-redraw"])
    assert rc == 0
    again = np.load(tmp_path / "again" / "chair_0.npy")
    np.testing.assert_array_equal(again, np.load(tmp_path / "chair_0.npy"))


@pytest.mark.parametrize("argv, message", [
    (["--category", "spaceship"], "unknown category"),
    (["--category", "chair", "-n", "0"], "argument -n: must be in"),
    (["--category", "chair", "--weights", "/nonexistent.pt"], "not found"),
    (["--category", "chair", "--guidance", "2", "--guidance-calls", "3"], "guidance_calls"),  # > --steps 2
    (["--category", "chair", "--sampler", "ddim", "--guidance", "2", "--guidance-calls", "1"], "guidance_calls"),
    (["--category", "chair", "--guidance-calls", "1"], "without a guidance"),
])
def test_generate_cli_bad_input_exits_2(tmp_path, capsys, argv, message):
    rc = main(["generate", "-o", str(tmp_path), "--steps", "2", *argv])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_shipped_weights_few_step_samples_are_shapes_not_noise():
    """Regression: deterministic DDIM (eta=0) turns this starting noise into a full noise cube."""
    import torch

    from nvmg_warp.generate import DEFAULT_WEIGHTS, _load, grid_plausibility

    model, diffusion, _ = _load(str(DEFAULT_WEIGHTS), "cpu")
    x = diffusion.ddim_sample(model, (1, 1, 32, 32, 32), steps=20, eta=1.0, y=torch.zeros(1, dtype=torch.long),
                              generator=[torch.Generator().manual_seed(1)], class_count=5)
    s = grid_plausibility((x[0, 0] > 0).numpy())
    assert 0.002 <= s["occupancy"] <= 0.35, s
    assert s["largest_share"] >= 0.9 and s["speckle"] <= 0.35, s


def test_plausibility_rejects_a_noise_cube():
    from nvmg_warp.generate import is_plausible

    rng = np.random.default_rng(0)
    assert not is_plausible(rng.random((32, 32, 32)) < 0.5)
    box = np.zeros((32, 32, 32), bool)
    box[8:24, 4:10, 8:24] = True
    assert is_plausible(box)


def test_for_sim_neural_closest_points_follow_the_z_up_rotation(tmp_path, monkeypatch):
    """`generate --for-sim` meshes the z-up grid with the network (trained y-up) through the right rotation.

    A held-out chair's own y-up grid goes through ``_for_sim`` (which turns it z-up for MuJoCo). With the
    right rotation the body fits the true chair (turned the same way) clearly better than when the
    network is shown the grid as it lies (identity rotation: a chair on its back, which it never saw).
    """
    import meshio

    from nvmg_warp import pipeline
    from nvmg_warp.cli import generate as cli_generate
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.data.voxels import parity_voxelize
    from nvmg_warp.mesh import boundary_faces
    from nvmg_warp.options import MeshOptions
    from nvmg_warp.quality import chamfer_distance
    from nvmg_warp.voxelize import normalize_unit_cube

    s = generate_shape("chair", 1_000_001)
    v01, _, _ = normalize_unit_cube(np.asarray(s.vertices, dtype=np.float64))
    occ, _, _ = parity_voxelize(v01, np.asarray(s.faces), 32, padding=1, band=0.5)
    true = np.column_stack([v01[:, 0], -v01[:, 2], v01[:, 1]])  # (x, y, z) -> (x, -z, y), as _for_sim

    def unit(x):  # compare shapes, not placements: both to their own bounding box
        return (x - x.min(0)) / (x.max(0) - x.min(0)).max()

    fits = {}
    for name, rot in (("right", pipeline.Z_UP_TO_Y_UP), ("identity", np.eye(3))):
        monkeypatch.setattr(pipeline, "Z_UP_TO_Y_UP", rot)
        opts = MeshOptions(device="cpu", closest="neural", resolution=32).validate()
        info = cli_generate._for_sim(occ, f"chair_{name}", tmp_path / name, opts)
        m = meshio.read(info["files"]["msh"])
        tets = m.cells_dict["tetra"]
        assert info["tet_count"] == len(tets)
        fits[name] = chamfer_distance((unit(m.points), boundary_faces(tets)), (unit(true), np.asarray(s.faces)))
    assert fits["right"] < 0.85 * fits["identity"], fits


_SIM_ARGV = ["generate", "--category", "chair", "-n", "3", "--steps", "3", "--seed", "2", "--quiet", "--no-redraw",
             "--for-sim", "--target-tets", "800", "--deform-steps", "8", "--size", "0.1"]


def test_for_sim_writer_threads_write_what_the_main_thread_writes(tmp_path, monkeypatch):
    """``generate -n 3 --for-sim`` with 2 writer threads or 2 spawned writer processes (meshing shape i+1
    while shape i is written and compile-checked) gives byte-identical meshes and scenes to writing on the
    main thread."""
    for writers, pool in (("0", "thread"), ("2", "thread"), ("2", "process")):
        monkeypatch.setenv("NVMG_WRITERS", writers)
        monkeypatch.setenv("NVMG_WRITER_POOL", pool)
        assert main([*_SIM_ARGV, "-o", str(tmp_path / f"{writers}{pool}")]) == 0
    for pooled in ("2thread", "2process"):
        for i in range(3):
            for suffix in (".msh", ".xml", ".body.xml", ".vtu"):
                seq = (tmp_path / "0thread" / f"chair_{i}{suffix}").read_bytes()
                assert seq == (tmp_path / pooled / f"chair_{i}{suffix}").read_bytes(), (pooled, i, suffix)
            q = json.loads((tmp_path / pooled / f"chair_{i}.quality.json").read_text())
            assert q["sim"]["meta"]["compile_check"]["finite"]  # the check ran in the writer
        assert not list((tmp_path / pooled).glob(".*"))  # no staging folders left
        assert (tmp_path / pooled / "chair_preview.png").stat().st_size > 500


def test_for_sim_writer_failure_is_raised_and_leaves_no_part_of_that_body(tmp_path, monkeypatch, capsys):
    from nvmg_warp.errors import ExportError
    from nvmg_warp.sim import SimBody

    real_save = SimBody.save

    def failing_save(self, outdir, name, **kw):
        if name == "chair_1":
            raise ExportError("chair_1.xml fails the MuJoCo check: injected")
        return real_save(self, outdir, name, **kw)

    monkeypatch.setattr(SimBody, "save", failing_save)
    monkeypatch.setenv("NVMG_WRITERS", "2")
    rc = main([*_SIM_ARGV, "-o", str(tmp_path)])
    assert rc != 0
    assert "chair_1.xml fails the MuJoCo check" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.glob("chair_1*")) == ["chair_1.npy"]  # the grid, no sim file
    assert (tmp_path / "chair_0.quality.json").is_file()  # the body before it is whole


def test_writers_env_is_validated(monkeypatch):
    from nvmg_warp.cli.generate import default_writers
    from nvmg_warp.errors import ConfigError

    monkeypatch.setenv("NVMG_WRITERS", "three")
    with pytest.raises(ConfigError, match="NVMG_WRITERS"):
        default_writers()
    monkeypatch.setenv("NVMG_WRITERS", "-1")
    with pytest.raises(ConfigError, match=">= 0"):
        default_writers()
    monkeypatch.delenv("NVMG_WRITERS")
    assert 1 <= default_writers() <= 8
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert default_writers("thread") == 8 and default_writers("process") == 15
    monkeypatch.undo()
    from nvmg_warp.cli.generate import writer_pool_kind

    monkeypatch.setenv("NVMG_WRITER_POOL", "fork")
    with pytest.raises(ConfigError, match="NVMG_WRITER_POOL"):
        writer_pool_kind()
    # processes by default only for the command on a many-core host (a user's script may not guard its entry)
    import nvmg_warp.cli as cli

    monkeypatch.delenv("NVMG_WRITER_POOL")
    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert writer_pool_kind() == "thread"
    monkeypatch.setattr(cli, "RUNNING_AS_COMMAND", True)
    assert writer_pool_kind() == "process"
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert writer_pool_kind() == "thread"

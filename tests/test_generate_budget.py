"""`generate --for-sim --target-tets N`: the template is resampled, the network still reads the grid as generated."""

import json

import numpy as np

from nvmg_warp.cli import main


def test_for_sim_tet_budget_keeps_the_neural_closest_points(tmp_path):
    from nvmg_warp.data.procedural import generate_shape
    from nvmg_warp.data.voxels import parity_voxelize
    from nvmg_warp.options import MeshOptions
    from nvmg_warp.pipeline import Z_UP_TO_Y_UP, Source, generate_sim_body, y_up_to_z_up
    from nvmg_warp.voxelize import VoxelGrid, normalize_unit_cube

    s = generate_shape("table", 1_000_002)
    v01, _, _ = normalize_unit_cube(np.asarray(s.vertices, dtype=np.float64))
    occ, _, _ = parity_voxelize(v01, np.asarray(s.faces), 32, padding=1, band=0.5)
    assert 6 * occ.sum() > 2 * 1500  # the budget really resamples

    def body(closest):
        src = Source("grid", "t", grid=VoxelGrid.unit(y_up_to_z_up(occ)), closest_rotation=Z_UP_TO_Y_UP)
        opts = MeshOptions(device="cpu", closest=closest, target_tets=1500).validate()
        return generate_sim_body(src, opts, check=False)

    neural, smooth = body("neural"), body("smooth")
    assert neural.meta["closest"] == "neural" and abs(neural.tet_count - 1500) <= 150
    assert neural.quality["inverted_tets"] == 0
    # the network, read on the 32^3 grid, fits the true table closer than the smoothed resampled voxels
    true = np.column_stack([v01[:, 0], 1.0 - v01[:, 2], v01[:, 1]])  # y_up_to_z_up in the unit frame
    from nvmg_warp.quality import chamfer_distance

    def fit(b):
        fr = np.asarray(b.meta["frame"])
        pts = (np.asarray(b.points) - fr[:3, 3]) @ np.linalg.inv(fr[:3, :3]).T
        return chamfer_distance((pts, np.asarray(b.surface_faces)), (true, np.asarray(s.faces)))

    assert fit(neural) < 0.8 * fit(smooth), (fit(neural), fit(smooth))


def test_generate_cli_for_sim_budget_runs_neural(tmp_path):
    rc = main(["generate", "--category", "table", "-n", "1", "-o", str(tmp_path), "--steps", "4", "--seed", "0",
               "--quiet", "--no-redraw", "--for-sim", "--target-tets", "1500", "--deform-steps", "10"])
    assert rc == 0
    q = json.loads((tmp_path / "table_0.quality.json").read_text())
    assert q["sim"]["meta"]["closest"] == "neural"
    assert abs(q["tet_count"] - 1500) <= 150 and q["inverted_tets"] == 0

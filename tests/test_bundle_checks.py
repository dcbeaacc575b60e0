"""The MuJoCo checks of ``write_sim_outputs`` run beside the writing: reports kept, failures commit nothing."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import trimesh

from nvmg_warp.errors import ExportError
from nvmg_warp.export.bundle import write_sim_outputs
from nvmg_warp.export.mujoco_check import COMPILE_CHECK_STEPS
from nvmg_warp.pipeline import generate_sim_body


@pytest.fixture(scope="module")
def small_body():
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    return generate_sim_body(s, target_tets=200, device="cpu", name="ball", check=False)


def test_both_checks_reported_and_files_whole(tmp_path, small_body):
    body = replace(small_body, meta=dict(small_body.meta))
    paths = write_sim_outputs(body, tmp_path, "ball", compile_steps=20, check_steps=30, preview=False)
    rep = json.loads(paths["quality"].read_text())
    cc = rep["sim"]["meta"]["compile_check"]
    assert cc["finite"] and cc["stiffness_finite"] and cc["time_per_step_ms"] > 0
    assert rep["sim"]["mujoco_check"]["ok"] and rep["sim"]["mujoco_check"]["steps"] == 30
    assert {p.name for p in tmp_path.iterdir()} == {p.name for p in paths.values()}


def test_unstable_body_raises_and_writes_nothing(tmp_path, small_body):
    # nearly incompressible and 1e12 Pa: MuJoCo's first step fails (real MuJoCo), inside the default check
    bad = replace(small_body, material=small_body.material.with_(poisson=0.4999, young=1e12),
                  meta=dict(small_body.meta))
    out = tmp_path / "out"
    with pytest.raises(ExportError, match="unstable"):
        write_sim_outputs(bad, out, "ball", compile_steps=COMPILE_CHECK_STEPS, preview=True)
    assert list(out.iterdir()) == []  # no file, no staging folder left

"""Every example runs headless on the CPU with a few frames and passes its own test_final()."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted(p.name for p in (ROOT / "examples").glob("*.py") if not p.name.startswith("_"))


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs(name, tmp_path):
    """Runs ``examples/NAME --device cpu --headless --test --iters 2`` as a subprocess."""
    pytest.importorskip("mujoco")
    if name.startswith("fem"):
        pytest.importorskip("skfem")
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, str(ROOT / "examples" / name), "--device", "cpu", "--headless", "--test",
           "--iters", "2", "--output-dir", str(tmp_path)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=ROOT, env=env)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{name} timed out\nstdout:\n{exc.stdout}\nstderr:\n{exc.stderr}")
    assert proc.returncode == 0, f"{name} failed ({proc.returncode})\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "test_final: ok" in proc.stdout, proc.stdout
    if not name.startswith("fem"):
        assert list(tmp_path.glob("*_strip.png")), "no image strip written"

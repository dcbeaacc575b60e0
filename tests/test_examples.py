"""Every example runs headless on the CPU, shortened, and passes its own test_final().

Each example gets the fewest frames and the smallest body that still reach the part of the run its
``test_final()`` checks (the drop lands, the press squeezes, the gripper holds the bunny in the air);
``test_final()`` itself refuses a run too short to check (e.g. the gripper needs hold frames), so a
shortened run cannot pass by testing nothing. About 5-25 s each on 2 cores.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted(p.name for p in (ROOT / "examples").glob("*.py") if not p.name.startswith("_"))

#: The shortened command line of each example (besides --device cpu --headless --test --output-dir).
CI_ARGS = {
    "example_gripper_lift.py": ["--iters", "60", "--target-tets", "400"],  # close, lift, 0.75 s hold
    "example_newton_softbody.py": ["--iters", "60", "--target-tets", "800"],  # Newton VBD: lands, rests (1 s)
    "example_soft_drop.py": ["--iters", "15", "--target-tets", "300"],  # 0.3 s: falls 5 cm and lands
    "example_soft_press.py": ["--iters", "40", "--target-tets", "300"],  # plate down, squeeze, back up
    "example_soft_stack.py": ["--iters", "20", "--target-tets", "400"],  # the cube lands on the slab
    "fem_cantilever.py": ["--iters", "2"],  # 2 and 3 cells across: error below 2 % and falling
}


def test_every_example_has_ci_args():
    """A new example must say how CI runs it (no silent --iters 2 that never reaches its check)."""
    assert sorted(CI_ARGS) == EXAMPLES


@pytest.mark.parametrize("name", EXAMPLES)
def test_example_runs(name, tmp_path):
    """Runs ``examples/NAME --device cpu --headless --test CI_ARGS[NAME]`` as a subprocess."""
    pytest.importorskip("mujoco")
    if name.startswith("fem"):
        pytest.importorskip("skfem")
    if "newton" in name:
        pytest.importorskip("newton")  # a dev dependency: installed in CI
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "osmesa"), PYTHONUNBUFFERED="1")
    cmd = [sys.executable, str(ROOT / "examples" / name), "--device", "cpu", "--headless", "--test",
           *CI_ARGS.get(name, []), "--output-dir", str(tmp_path)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT, env=env)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{name} timed out\nstdout:\n{exc.stdout}\nstderr:\n{exc.stderr}")
    assert proc.returncode == 0, f"{name} failed ({proc.returncode})\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    assert "test_final: ok" in proc.stdout, proc.stdout
    if not name.startswith("fem"):
        assert list(tmp_path.glob("*_strip.png")), "no image strip written"

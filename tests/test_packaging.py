"""The top-level ``kernels/`` folder installs as ``nvmg_warp.kernels`` in a regular (non-editable) install.

(The editable install is what the test run itself uses, checked by ``test_kernels_import_name``.)
"""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_kernels_import_name():
    import nvmg_warp.kernels

    assert Path(nvmg_warp.kernels.__file__).parent.name == "kernels"
    # importing nvmg_warp itself must stay light: neither torch nor warp
    out = subprocess.run([sys.executable, "-c", "import sys, nvmg_warp; "
                          "print('torch' in sys.modules, 'warp' in sys.modules)"],
                         capture_output=True, text=True, check=True, cwd="/")
    assert out.stdout.split() == ["False", "False"]


def test_regular_install_into_fresh_target(tmp_path):
    """``pip install .`` (a wheel build, not editable) ships kernels/ as nvmg_warp/kernels plus the assets."""
    import os
    import shutil

    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", ".ci-venv", ".warp_cache", "*.egg-info",
                                                            "build", "__pycache__", ".train", ".whl", "out"))
    target = tmp_path / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                        "--target", str(target), str(src)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    env = dict(os.environ, PYTHONPATH=str(target))
    r = subprocess.run([sys.executable, "-c", "import nvmg_warp.kernels.barrier as b, os; "
                        "print(os.path.dirname(b.__file__))"], capture_output=True, text=True, cwd="/", env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    installed = Path(r.stdout.strip().splitlines()[-1])
    assert installed == target / "nvmg_warp" / "kernels"
    assert (target / "nvmg_warp" / "assets" / "meshes" / "bunny.obj").is_file(), "package data shipped"
    assert not (target / "kernels").exists(), "no top-level 'kernels' package (the name is taken on PyPI)"

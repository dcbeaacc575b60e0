"""FEM-readiness: scikit-fem linear elasticity on an exported (gmsh 4.1) mesh matches the analytic bar."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("skfem")
ROOT = Path(__file__).resolve().parents[1]


def _example():
    spec = importlib.util.spec_from_file_location("fem_cantilever", ROOT / "examples" / "fem_cantilever.py")
    mod = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(ROOT / "examples"))
    spec.loader.exec_module(mod)
    return mod


def test_bar_under_own_weight_matches_analytic(tmp_path):
    """u_z(z) = -rho g (L^2 - z^2) / (2E): relative L2 error < 2 % at 3 cells/width, and it decreases."""
    mod = _example()
    ex = mod.Example(output_dir=tmp_path)
    ex.step()  # 2 cells per width
    ex.step()  # 3 cells per width
    (n2, t2, e2), (n3, t3, e3) = ex.errors
    assert (n2, n3) == (2, 3) and t3 > t2
    assert e3 < 0.02, e3
    assert e3 < e2
    ex.test_final()
    np.testing.assert_allclose(mod.analytic_uz(np.array([mod.LENGTH])), [0.0])

"""Shared helpers of the kernel tests (imported with the repository root on sys.path)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from tests.reference import energies as ref  # noqa: E402,F401
from tests.reference.grid import kuhn_template  # noqa: E402

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])


def small_template(shape=(3, 2, 2), jitter=0.15, seed=0):
    """A Kuhn grid with T != V != F, randomly perturbed (all tets stay positive)."""
    occ = np.ones(shape, dtype=bool)
    occ[0, 0, 0] = False  # break symmetry
    tpl = kuhn_template(occ)
    rng = np.random.default_rng(seed)
    x = tpl.mesh.points + jitter * rng.uniform(-1, 1, tpl.mesh.points.shape)
    assert (ref.tet_det(x, tpl.mesh.tets) > 0).all()
    return tpl, x


def vec3(a, device):
    return wp.array(np.asarray(a, dtype=np.float32), dtype=wp.vec3, device=device)


def i32(a, device):
    a = np.ascontiguousarray(a, dtype=np.int32)
    return wp.array(a, dtype=wp.int32, device=device)


def random_tets(n, rng, kind):
    """Separate tets (4 new vertices each): 'good' (regular-ish), 'flat' (det ~ 1e-3) or 'inverted'."""
    base = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    x = base[None] + 0.2 * rng.uniform(-1, 1, (n, 4, 3))
    if kind in ("flat", "inverted"):
        # move the apex toward/through the plane of the other three
        a, b, c = x[:, 0], x[:, 1], x[:, 2]
        nrm = np.cross(b - a, c - a)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        h = np.einsum("ij,ij->i", x[:, 3] - a, nrm)
        target = rng.uniform(1e-3, 3e-3, n) if kind == "flat" else -rng.uniform(0.05, 0.5, n)
        x[:, 3] += (target - h)[:, None] * nrm
    pts = x.reshape(-1, 3)
    tets = np.arange(4 * n).reshape(n, 4)
    return pts, tets

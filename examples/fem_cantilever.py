# FEM check: linear elasticity (scikit-fem, P1 tets) on an exported nvmg-warp mesh vs an analytic answer.
#
# A bar of length L = 0.2 m (square 0.04 m section) is meshed by nvmg-warp (voxel template of a box,
# Kuhn tets), exported to gmsh 4.1 and read back with meshio, then solved with scikit-fem:
#   bar hanging under its own weight, top face z = L clamped in z (and one point fixed in x, y),
#   Poisson ratio 0 so the 1-D solution is exact:  u_z(z) = -rho g (L^2 - z^2) / (2 E).
# The relative L2 error of u_z along the bar is reported; P1 tets reproduce this quadratic field up
# to discretisation error (< 1 % at 8 cells across the length).
#
# Run:
#   python examples/fem_cantilever.py --headless --iters 1 --output-dir out/fem
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import generate_sim_body, make_parser  # noqa: E402

RHO, G, E, NU = 1000.0, 9.81, 1e5, 0.0
LENGTH, WIDTH = 0.2, 0.04


def analytic_uz(z: np.ndarray) -> np.ndarray:
    """Axial displacement [m] of a bar hanging from z = L under its own weight (nu = 0)."""
    return -RHO * G * (LENGTH**2 - z**2) / (2 * E)


class Example:
    """Mesh, export, read back, solve; ``step()`` refines once (cells per width 2, 3, 4, ...)."""

    def __init__(self, *, device=None, output_dir="example_output"):
        self.output_dir = Path(output_dir)
        self.cells_per_width = 1
        self.errors: list[tuple[int, int, float]] = []

    def mesh_path(self, n: int) -> Path:
        from nvmg_warp.export import export
        from nvmg_warp.voxelize import VoxelGrid

        pitch = WIDTH / n
        occ = np.zeros((n + 2, n + 2, 5 * n + 2), dtype=bool)
        occ[1:-1, 1:-1, 1:-1] = True
        body = generate_sim_body(VoxelGrid(occ, -pitch * np.ones(3), pitch), resolution=occ.shape[2],
                                 deform=False, check=False, name="bar")
        return export(body, self.output_dir / f"bar_{n}.msh")

    def solve(self, path: Path) -> tuple[int, float]:
        import meshio
        import skfem
        from skfem.models.elasticity import lame_parameters, linear_elasticity

        m = meshio.read(str(path))
        tets = [c.data for c in m.cells if c.type == "tetra"][0]
        mesh = skfem.MeshTet(m.points.T.copy(), tets.T.copy())
        basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
        K = skfem.asm(linear_elasticity(*lame_parameters(E, NU)), basis)

        @skfem.LinearForm
        def gravity(v, w):
            return -RHO * G * v[2]

        f = skfem.asm(gravity, basis)
        p = mesh.p
        top = np.flatnonzero(np.isclose(p[2], LENGTH))
        dofs = basis.nodal_dofs
        fixed = [dofs[2, top]]
        corner = top[np.argmin(np.abs(p[0, top]) + np.abs(p[1, top]))]
        far = top[np.argmax(p[0, top] - np.abs(p[1, top]))]
        fixed += [dofs[:2, corner], dofs[1:2, far]]  # remove rigid x/y translation and z rotation
        u = skfem.solve(*skfem.condense(K, f, D=np.concatenate([np.ravel(a) for a in fixed])))
        uz = u[dofs[2]]
        ref = analytic_uz(p[2])
        err = float(np.linalg.norm(uz - ref) / np.linalg.norm(ref))
        return int(tets.shape[0]), err

    def step(self):
        self.cells_per_width += 1
        n = self.cells_per_width
        tet_count, err = self.solve(self.mesh_path(n))
        self.errors.append((n, tet_count, err))

    def test_final(self):
        n, tet_count, err = self.errors[-1]
        tol = 0.02 if n >= 3 else 0.05
        assert err < tol, f"relative L2 error {err:.4f} >= {tol} at {n} cells per width"
        if len(self.errors) >= 2:
            assert self.errors[-1][2] <= self.errors[0][2] * 1.05, "error does not decrease under refinement"


if __name__ == "__main__":
    args = make_parser("Bar under its own weight: scikit-fem on an exported mesh vs analytic", iters=3).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir)
    for _ in range(args.iters):
        ex.step()
    for n, t, e in ex.errors:
        print(f"cells/width {n}: {t} tets, tip u_z analytic {analytic_uz(np.array(0.0)) * 1e3:.4f} mm, "
              f"relative L2 error of u_z {e * 100:.3f} %")
    if args.test:
        ex.test_final()
        print("test_final: ok")

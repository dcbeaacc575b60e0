"""Our tets in Newton (issue 11, item 7): a meshed soft body dropped onto the ground with Newton's VBD solver.

The body is what ``generate_sim_body`` returns (the shipped bunny by default, or ``--mesh FILE``):
points in metres, z up, its origin at the bottom centre, tets positively oriented. It goes into a
Newton ``ModelBuilder`` unchanged through ``add_soft_mesh`` with the Lamé parameters of the body's own
material (``mu = E / (2 (1 + nu))``, ``lambda = E nu / ((1 + nu) (1 - 2 nu))``) and density, is
dropped from ``--drop`` metres and simulated for ``--seconds`` with ``SolverVBD``. Warp runs it on
CUDA when present, else on the CPU (slower, same result checks).

Checks (``--test`` asserts them): every position finite; no tet inverted at any frame (the sign of
each tet's orientation determinant, the rest mesh's being positive); the body came to rest on the
ground: its lowest vertex within 10 % of the body's height of the ground and its centre-of-mass speed
below 5 cm/s at the end; its volume within 10 % of the rest volume.

    python examples/example_newton_softbody.py [--mesh FILE] [--size 0.3] [--target-tets 3000]
        [--iters 60 (frames at 60 fps)] [--device cpu|cuda:0] [--headless] [--test]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import StripRecorder, generate_sim_body, make_parser, tet_volumes  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class Example:
    """Drop one of our soft bodies in Newton; ``step()`` advances one frame (``substeps`` VBD substeps)."""

    fps = 60
    substeps = 10

    def __init__(self, *, mesh, device=None, output_dir="example_output", target_tets=3000, size=0.3, up="y",
                 drop=0.05, iterations=10):
        import warp as wp

        wp.config.quiet = True
        import newton

        self.output_dir = Path(output_dir)
        self.body = generate_sim_body(mesh, target_tets=target_tets, size=size, up=up, device="cpu", check=False,
                                      name="newton_body")
        self.points = np.asarray(self.body.points, np.float64)
        self.tets = np.asarray(self.body.tets, np.int64)
        mat = self.body.material
        self.height = float(np.ptp(self.points[:, 2]))
        self.v_rest = tet_volumes(self.points, self.tets)
        assert (self.v_rest > 0).all(), "the exported tets must be positively oriented"
        mu = mat.young / (2.0 * (1.0 + mat.poisson))
        lam = mat.young * mat.poisson / ((1.0 + mat.poisson) * (1.0 - 2.0 * mat.poisson))
        density = float(mat.mass / self.v_rest.sum()) if mat.mass else float(mat.density)
        self.device = device or ("cuda:0" if wp.is_cuda_available() else "cpu")
        self.newton_version = newton.__version__
        with wp.ScopedDevice(self.device):
            builder = newton.ModelBuilder()  # z up, gravity -9.81 m/s^2: our bodies' frame
            builder.add_ground_plane()
            builder.add_soft_mesh(pos=wp.vec3(0.0, 0.0, drop - float(self.points[:, 2].min())),
                                  rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
                                  vertices=[wp.vec3(*p) for p in self.points], indices=self.tets.ravel().tolist(),
                                  density=density, k_mu=mu, k_lambda=lam, k_damp=float(mat.damping) * mu,
                                  particle_radius=0.01 * self.height)
            builder.color()  # VBD solves vertex colours in parallel
            self.model = builder.finalize()
            self.model.soft_contact_ke = 1e2 * mat.young * self.height  # ~ E x contact patch [N/m]
            self.model.soft_contact_kd = 0.0
            self.model.soft_contact_mu = float(mat.friction)
            self.solver = newton.solvers.SolverVBD(model=self.model, iterations=iterations,
                                                   particle_enable_self_contact=False,
                                                   particle_enable_tile_solve=False)
            self.s0, self.s1, self.control = self.model.state(), self.model.state(), self.model.control()
            self.pipeline = newton.CollisionPipeline(self.model)
            self.contacts = self.pipeline.contacts()
        self.recorder = StripRecorder(None)  # no MuJoCo model: the matplotlib fallback
        self.frame, self.inverted_max, self.wall = 0, 0, 0.0
        self._observe()

    def _observe(self):
        self.x = self.s0.particle_q.numpy().astype(np.float64)
        self.v = self.s0.particle_qd.numpy().astype(np.float64)
        self.inverted_max = max(self.inverted_max, int((tet_volumes(self.x, self.tets) <= 0).sum()))
        self.recorder.capture(SimpleNamespace(flexvert_xpos=self.x))

    def step(self):
        import warp as wp

        t0 = time.perf_counter()
        with wp.ScopedDevice(self.device):
            for _ in range(self.substeps):
                self.s0.clear_forces()
                self.pipeline.collide(self.s0, self.contacts)
                self.solver.step(self.s0, self.s1, self.control, self.contacts, 1.0 / self.fps / self.substeps)
                self.s0, self.s1 = self.s1, self.s0
            wp.synchronize()
        self.wall += time.perf_counter() - t0
        self.frame += 1
        self._observe()

    def render(self):
        return self.recorder.save(self.output_dir / "newton_drop_strip.png")

    def checks(self) -> dict[str, bool]:
        """The run's checks, name -> passed."""
        return {
            "long enough to land and settle (>= 0.8 s)": self.frame >= 0.8 * self.fps,
            "finite": bool(np.isfinite(self.x).all() and np.isfinite(self.v).all()),
            "no tet inverted at any frame": self.inverted_max == 0,
            "resting on the ground (lowest vertex within 10 % of the height)":
                abs(float(self.x[:, 2].min())) <= 0.1 * self.height,
            "at rest (centre-of-mass speed < 5 cm/s)": float(np.linalg.norm(self.v.mean(axis=0))) < 0.05,
            "volume within 10 %": abs(tet_volumes(self.x, self.tets).sum() / self.v_rest.sum() - 1.0) <= 0.1,
        }

    def test_final(self):
        failed = [name for name, ok in self.checks().items() if not ok]
        assert not failed, f"failed: {failed}"


def main(argv=None) -> int:
    p = make_parser("Drop one of our soft bodies in Newton (VBD)", iters=60, target_tets=3000)
    p.add_argument("--mesh", default=str(ROOT / "nvmg_warp" / "assets" / "meshes" / "bunny.obj"))
    p.add_argument("--up", default="y", choices=("x", "y", "z"), help="up axis of --mesh (the bunny: y)")
    p.add_argument("--size", type=float, default=0.3, help="longest side of the body [m]")
    a = p.parse_args(argv)
    ex = Example(mesh=a.mesh, device=a.device, output_dir=a.output_dir, target_tets=a.target_tets, size=a.size,
                 up=a.up)
    for _ in range(a.iters):
        ex.step()
    strip = ex.render()
    steps = ex.frame * ex.substeps
    print(f"Newton {ex.newton_version} VBD on {ex.device}: {len(ex.tets)} tets, {len(ex.points)} vertices, "
          f"{ex.frame / ex.fps:g} s simulated in {ex.wall:.1f} s ({steps} substeps, "
          f"{1e3 * ex.wall / max(steps, 1):.2f} ms each); strip: {strip}")
    print(f"lowest vertex {1e3 * ex.x[:, 2].min():.2f} mm, height {1e3 * np.ptp(ex.x[:, 2]):.1f} mm "
          f"(rest {1e3 * ex.height:.1f}), volume ratio {tet_volumes(ex.x, ex.tets).sum() / ex.v_rest.sum():.4f}, "
          f"most inverted tets in a frame {ex.inverted_max}")
    for name, ok in ex.checks().items():
        print(f"  [{'ok' if ok else 'FAIL'}] {name}")
    if a.test:
        ex.test_final()
        print("test_final: ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())

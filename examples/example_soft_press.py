# A rigid plate pressed down onto a soft ball by a force-limited position actuator.
#
# The ball (an 8 cm icosphere, soft rubber 1e5 Pa) is meshed with the NVMG pipeline and put in one
# scene (nvmg_warp.export.scene) with the floor and a plate on a vertical slide driven by a
# position actuator whose force is limited to max(3 ball weights, 5 N), a light gripper's push;
# the plate's own weight is carried (gravity compensation). The target moves down over the first
# 60 % of the run, holds, and goes back up. Contact settings are the flex's own
# (nvmg_warp.export.mjcf.contact_for_body).
#
# test_final checks: the ball is squeezed by more than 5 % of its height, no vertex passes the
# plate or sinks into the floor by more than 2 % of the height, the state is finite and no tet
# inverts.
#
# Run:
#   python examples/example_soft_press.py --headless --iters 150 --output-dir out/press
#   python examples/example_soft_press.py --headless --test --iters 40 --target-tets 300   (CI)
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FlexVolumeWatch, StripRecorder, generate_sim_body, make_parser  # noqa: E402


class Example:
    """Press a soft ball with a rigid plate; ``step()`` advances one frame."""

    substeps = 10
    squeeze = 0.25  # actuator target: this fraction of the height below the top (the force limit stops it)
    young = 1e5  # [Pa] soft rubber
    plate_half_thickness = 0.005  # [m]

    def __init__(self, *, device=None, output_dir="example_output", iters=150, target_tets=500):
        import mujoco
        import trimesh

        from nvmg_warp.export.mjcf import load_model
        from nvmg_warp.export.scene import Scene

        self.output_dir = Path(output_dir)
        self.iters = max(int(iters), 5)
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
        self.body = generate_sim_body((sphere.vertices, sphere.faces), target_tets=target_tets, device=device,
                                      name="ball", young=self.young)
        self.height = float(np.ptp(self.body.points[:, 2]))
        self.force = max(3 * self.body.mass * 9.81, 5.0)
        scene = Scene("press")
        self.soft = scene.add_soft(self.body, name="ball", pos=(0.0, 0.0, 0.0))
        top = float(self.soft.world_points()[:, 2].max())
        self.plate_z0 = top + 0.01 + self.plate_half_thickness  # plate underside 1 cm above the ball
        self.depth = 0.01 + self.squeeze * self.height
        scene.add_box("plate", (0.06, 0.06, self.plate_half_thickness), pos=(0.0, 0.0, self.plate_z0),
                      joint="slide", axis=(0, 0, 1), kp=2000.0, force_limit=self.force,
                      ctrlrange=(-self.depth - 0.01, 0.05), damping=50.0, gravcomp=True, mass=0.2)
        self.paths = scene.write(self.output_dir)
        self.model = load_model(str(self.paths["xml"]))  # honours the body's material request (Stable Neo-Hookean)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.plate = self.model.body("plate").id
        self.watch = FlexVolumeWatch(self.model, self.data)
        self.min_height = self.height
        self.max_above_plate = -np.inf  # highest vertex above the plate's underside [m]
        self.min_z = np.inf  # lowest vertex [m]
        self.recorder = StripRecorder(self.model, camera="side")
        self.recorder.capture(self.data)
        self.frame = 0

    def target(self) -> float:
        """Actuator target [m] (displacement of the plate): down over the first 60 % of the run, then back up."""
        s = self.frame / self.iters
        return -self.depth * (min(s / 0.6, 1.0) if s < 0.8 else max(0.0, 1 - (s - 0.8) / 0.2))

    def step(self):
        import mujoco

        self.data.ctrl[0] = self.target()
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        x = self.data.flexvert_xpos
        self.watch.update(self.data)
        self.min_height = min(self.min_height, float(np.ptp(x[:, 2])))
        underside = float(self.data.xpos[self.plate][2]) - self.plate_half_thickness
        self.max_above_plate = max(self.max_above_plate, float(x[:, 2].max()) - underside)
        self.min_z = min(self.min_z, float(x[:, 2].min()))
        self.frame += 1
        self.recorder.capture(self.data)

    def render(self):
        path = self.recorder.save(self.output_dir / "press_strip.png")
        self.recorder.close()
        return path

    def test_final(self):
        assert np.isfinite(self.data.flexvert_xpos).all() and np.isfinite(self.data.qpos).all(), "non-finite state"
        assert self.watch.min_ratio > 0, f"a tet inverted (min volume ratio {self.watch.min_ratio:.3f})"
        tol = 0.02 * self.height
        assert self.max_above_plate < tol, f"a vertex passed the plate by {self.max_above_plate * 1e3:.2f} mm"
        assert self.min_z > -tol, f"the ball sank {-self.min_z * 1e3:.2f} mm into the floor"
        assert self.min_height < 0.95 * self.height, \
            f"not squeezed: height {self.height:.4f} -> min {self.min_height:.4f} m"


if __name__ == "__main__":
    args = make_parser("Press a soft ball with a rigid plate", iters=150, target_tets=500).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir, iters=args.iters, target_tets=args.target_tets)
    for _ in range(args.iters):
        ex.step()
    strip = ex.render()
    print(f"{ex.body.tet_count} tets, {ex.body.mass * 1e3:.0f} g, press force limit {ex.force:.2f} N, "
          f"{ex.frame * ex.substeps} steps of {ex.model.opt.timestep * 1e3:g} ms, "
          f"min tet volume ratio {ex.watch.min_ratio:.3f}, height {ex.height * 1e3:.2f} -> "
          f"min {ex.min_height * 1e3:.2f} mm (squeeze {100 * (1 - ex.min_height / ex.height):.1f} %), "
          f"highest vertex above the plate {ex.max_above_plate * 1e3:.2f} mm, lowest vertex {ex.min_z * 1e3:.2f} mm; "
          f"strip: {strip} ({ex.recorder.backend})")
    if args.test:
        ex.test_final()
        print("test_final: ok")

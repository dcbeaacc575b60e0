# A rigid plate pressed down onto a soft body (a deformed sphere) by a position actuator.
#
# The sphere is meshed with the NVMG pipeline, its stand-alone scene is extended with a rigid
# box on a vertical slide joint; the actuator target moves down until the sphere is squeezed by
# ~25 % of its height, then back up. Tet volumes are checked every frame (no inversion).
#
# Run:
#   python examples/example_soft_press.py --headless --iters 150 --output-dir out/press
from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FlexVolumeWatch, StripRecorder, make_parser  # noqa: E402


class Example:
    """Press a soft sphere with a rigid plate; ``step()`` advances one frame."""

    substeps = 10
    squeeze = 0.25

    def __init__(self, *, device=None, output_dir="example_output", iters=150):
        import mujoco
        import trimesh

        from nvmg_warp.export.mjcf import SceneOptions
        from nvmg_warp.sim import generate_sim_body, write_sim_outputs

        self.output_dir = Path(output_dir)
        self.iters = max(int(iters), 1)
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
        self.body = generate_sim_body(sphere, target_tets=500, device=device, name="ball")
        write_sim_outputs(self.body, self.output_dir, "ball", preview=False)
        self.height = float(np.ptp(self.body.points[:, 2]))
        root = ET.fromstring(self.body.to_mjcf(msh_file="ball.msh", options=SceneOptions(drop_height=0.0)))
        wb = root.find("worldbody")
        top = self.height + 0.02
        plate = ET.SubElement(wb, "body", {"name": "plate", "pos": f"0 0 {top:.4f}"})
        ET.SubElement(plate, "joint", {"name": "lift", "type": "slide", "axis": "0 0 1", "damping": "150"})
        ET.SubElement(plate, "geom", {"type": "box", "size": "0.06 0.06 0.005", "mass": "1.0",
                                      "rgba": "0.6 0.6 0.65 1"})
        act = ET.SubElement(root, "actuator")
        ET.SubElement(act, "position", {"joint": "lift", "kp": "20000", "ctrlrange": "-0.2 0.05"})
        self.xml_path = self.output_dir / "press.xml"
        self.xml_path.write_text(ET.tostring(root, encoding="unicode"))
        self.model = mujoco.MjModel.from_xml_path(str(self.xml_path))
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.watch = FlexVolumeWatch(self.model, self.data)
        self.plate_z0 = top
        self.min_height = self.height
        self.recorder = StripRecorder(self.model, camera="side")
        self.recorder.capture(self.data)
        self.frame = 0

    def target(self) -> float:
        """Actuator target: down over the first 60 % of the run, then back up."""
        s = self.frame / self.iters
        depth = 0.02 + self.squeeze * self.height
        return -depth * (min(s / 0.6, 1.0) if s < 0.8 else max(0.0, 1 - (s - 0.8) / 0.2))

    def step(self):
        import mujoco

        self.data.ctrl[0] = self.target()
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        x = self.data.flexvert_xpos
        self.watch.update(self.data)
        self.min_height = min(self.min_height, float(np.ptp(x[:, 2])))
        self.frame += 1
        self.recorder.capture(self.data)

    def render(self):
        path = self.recorder.save(self.output_dir / "press_strip.png")
        self.recorder.close()
        return path

    def test_final(self):
        assert np.isfinite(self.data.flexvert_xpos).all() and np.isfinite(self.data.qpos).all()
        assert self.watch.min_ratio > 0, f"a tet inverted (min volume ratio {self.watch.min_ratio:.3f})"
        # soft contact (solref timeconst 0.01 s) lets loaded vertices sink into the floor by about
        # one collision radius; more than two radii would mean the ball is falling through
        assert self.data.flexvert_xpos[:, 2].min() > -2.0 * self.model.flex_radius[0]
        if self.iters >= 100:  # long runs must actually squeeze the ball (by > 5 %)
            assert self.min_height < 0.95 * self.height, (self.min_height, self.height)


if __name__ == "__main__":
    args = make_parser("Press a soft sphere with a rigid plate", iters=150).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir, iters=args.iters)
    for _ in range(args.iters):
        ex.step()
    strip = ex.render()
    print(f"{ex.body.tet_count} tets, {ex.frame * ex.substeps} steps, min tet volume ratio {ex.watch.min_ratio:.3f}, "
          f"height {ex.height:.4f} -> min {ex.min_height:.4f} m; strip: {strip} ({ex.recorder.backend})")
    if args.test:
        ex.test_final()
        print("test_final: ok")

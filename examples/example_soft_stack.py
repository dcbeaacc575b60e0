# Two soft bodies stacked: a soft cube falls onto a soft slab lying on the floor.
#
# Both are meshed by nvmg-warp (voxel grid source for the slab, a surface for the cube), written
# as gmsh 4.1 files and combined in one MuJoCo scene: the cube's flexcomp is added to the slab's
# stand-alone scene. Flex-flex contact is on (contype/conaffinity 1), self-collision off.
#
# Run:
#   python examples/example_soft_stack.py --headless --iters 150 --output-dir out/stack
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FlexVolumeWatch, StripRecorder, make_parser  # noqa: E402


class Example:
    """Stack a soft cube on a soft slab; ``step()`` advances one frame."""

    substeps = 10

    def __init__(self, *, device=None, output_dir="example_output"):
        import mujoco
        import trimesh

        from nvmg_warp.export.mjcf import FlexMaterial, SceneOptions, flexcomp_element, scene_mjcf
        from nvmg_warp.sim import generate_sim_body, write_sim_outputs

        self.output_dir = Path(output_dir)
        occ = np.zeros((10, 10, 4), dtype=bool)
        occ[1:9, 1:9, 1:3] = True  # 8 x 8 x 2 voxels of 1.5 cm: a 12 x 12 x 3 cm slab
        from nvmg_warp.voxelize import VoxelGrid

        self.slab = generate_sim_body(VoxelGrid(occ, np.zeros(3), 0.015), resolution=10, deform=False,
                                      name="slab", young=1e5)
        cube = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
        self.cube = generate_sim_body(cube, target_tets=400, device=device, name="cube",
                                      material=FlexMaterial(rgba=(0.2, 0.5, 0.9, 1.0)))
        write_sim_outputs(self.slab, self.output_dir, "slab", preview=False)
        write_sim_outputs(self.cube, self.output_dir, "cube", preview=False)
        # cube centred above the slab, 3 cm gap
        c = 0.5 * (self.cube.points.min(0) + self.cube.points.max(0))
        top = 0.005 + np.ptp(self.slab.points[:, 2]) + 0.005
        pos = np.array([-c[0] + 0.01, -c[1], top + 0.03 - self.cube.points[:, 2].min()])
        cube_el = flexcomp_element("cube", self.cube.points, self.cube.tets, file="cube.msh",
                                   material=self.cube.material, pos=pos)
        xml = scene_mjcf("slab", self.slab.points, self.slab.tets, file="slab.msh", material=self.slab.material,
                         options=SceneOptions(drop_height=0.0), extra_bodies=[cube_el])
        self.xml_path = self.output_dir / "stack.xml"
        self.xml_path.write_text(xml)
        self.model = mujoco.MjModel.from_xml_path(str(self.xml_path))
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.watch = FlexVolumeWatch(self.model, self.data)
        self.recorder = StripRecorder(self.model, camera="side")
        self.recorder.capture(self.data)
        self.frame = 0

    def step(self):
        import mujoco

        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        self.watch.update(self.data)
        self.frame += 1
        self.recorder.capture(self.data)

    def cube_bottom(self) -> float:
        adr, n = int(self.model.flex_vertadr[1]), int(self.model.flex_vertnum[1])
        return float(self.data.flexvert_xpos[adr: adr + n, 2].min())

    def slab_top(self) -> float:
        n = int(self.model.flex_vertnum[0])
        return float(self.data.flexvert_xpos[:n, 2].max())

    def render(self):
        path = self.recorder.save(self.output_dir / "stack_strip.png")
        self.recorder.close()
        return path

    def test_final(self):
        x = self.data.flexvert_xpos
        assert self.model.nflex == 2
        assert np.isfinite(x).all(), "non-finite state"
        assert self.watch.min_ratio > 0, f"a tet inverted (min volume ratio {self.watch.min_ratio:.3f})"
        assert x[:, 2].min() > -float(self.model.flex_radius.max()), "fell through the floor"
        # the cube never passes through the slab
        assert self.cube_bottom() > self.slab_top() - 0.01, (self.cube_bottom(), self.slab_top())


if __name__ == "__main__":
    args = make_parser("Stack a soft cube on a soft slab", iters=150).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir)
    for _ in range(args.iters):
        ex.step()
    strip = ex.render()
    print(f"slab {ex.slab.tet_count} + cube {ex.cube.tet_count} tets, {ex.frame * ex.substeps} steps, "
          f"min tet volume ratio {ex.watch.min_ratio:.3f}, cube bottom {ex.cube_bottom():.4f} m, "
          f"slab top {ex.slab_top():.4f} m; strip: {strip} ({ex.recorder.backend})")
    if args.test:
        ex.test_final()
        print("test_final: ok")

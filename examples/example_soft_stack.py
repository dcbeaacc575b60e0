# Two soft bodies stacked: a soft cube falls onto a soft slab lying on the floor.
#
# Both are meshed by nvmg-warp (voxel grid source for the slab, a surface for the cube) and placed
# in one MuJoCo scene (nvmg_warp.export.scene: one XML, one gmsh 4.1 file per body). Flex-flex
# contact is on (contype/conaffinity 1), self-collision off.
#
# Run:
#   python examples/example_soft_stack.py --headless --iters 150 --output-dir out/stack
#   python examples/example_soft_stack.py --headless --test --iters 20 --target-tets 400    (CI)
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FlexVolumeWatch, StripRecorder, generate_sim_body, make_parser  # noqa: E402


class Example:
    """Stack a soft cube on a soft slab; ``step()`` advances one frame."""

    substeps = 10

    def __init__(self, *, device=None, output_dir="example_output", target_tets=400):
        import mujoco
        import trimesh

        from nvmg_warp.export.mjcf import FlexMaterial, load_model
        from nvmg_warp.export.scene import Scene
        from nvmg_warp.voxelize import VoxelGrid

        self.output_dir = Path(output_dir)
        occ = np.zeros((10, 10, 4), dtype=bool)
        occ[1:9, 1:9, 1:3] = True  # 8 x 8 x 2 voxels of 1.5 cm: a 12 x 12 x 3 cm slab
        self.slab = generate_sim_body(VoxelGrid(occ, np.zeros(3), 0.015), resolution=10, deform=False,
                                      name="slab", young=1e5)
        cube = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
        self.cube = generate_sim_body(cube, target_tets=target_tets, device=device, name="cube",
                                      material=FlexMaterial(rgba=(0.2, 0.5, 0.9, 1.0)))
        # one scene: the slab on the floor, the cube 3 cm above it and 1 cm off-centre
        scene = Scene("stack")
        slab = scene.add_soft(self.slab, pos=(0.0, 0.0, 0.0))
        top = float(slab.world_points()[:, 2].max())
        scene.add_soft(self.cube, pos=(0.01, 0.0, top + 0.03))
        self.paths = scene.write(self.output_dir)
        self.xml_path = self.paths["xml"]
        self.model = load_model(str(self.xml_path))  # honours the body's material request (Stable Neo-Hookean)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.watch = FlexVolumeWatch(self.model, self.data)
        self.recorder = StripRecorder(self.model, camera="side")
        self.recorder.capture(self.data)
        self.frame = 0
        self.landed = False  # the cube has come down onto the slab

    def step(self):
        import mujoco

        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        self.watch.update(self.data)
        gap = self.cube_bottom() - self.slab_top()
        self.landed |= bool(gap < 3 * float(self.model.flex_radius.max()))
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
        assert self.landed, "the cube never reached the slab (run longer)"
        # the cube never passes through the slab
        assert self.cube_bottom() > self.slab_top() - 0.01, (self.cube_bottom(), self.slab_top())


if __name__ == "__main__":
    args = make_parser("Stack a soft cube on a soft slab", iters=150, target_tets=400).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir, target_tets=args.target_tets)
    for _ in range(args.iters):
        ex.step()
    strip = ex.render()
    print(f"slab {ex.slab.tet_count} + cube {ex.cube.tet_count} tets, {ex.frame * ex.substeps} steps, "
          f"min tet volume ratio {ex.watch.min_ratio:.3f}, cube bottom {ex.cube_bottom():.4f} m, "
          f"slab top {ex.slab_top():.4f} m; strip: {strip} ({ex.recorder.backend})")
    if args.test:
        ex.test_final()
        print("test_final: ok")

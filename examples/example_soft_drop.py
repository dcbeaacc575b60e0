# Soft body dropped on a floor.
#
# Meshes a procedural shape (a capsule-ish "peanut" of two spheres) with the NVMG pipeline into a
# flip-free tet mesh, writes the simulation files (NAME.msh/.xml/.body.xml/.vtu/...), drops the body
# from 5 cm in MuJoCo (flexcomp dim=3) and saves an image strip.
#
# Run:
#   python examples/example_soft_drop.py --headless --iters 100 --output-dir out/drop
#   python examples/example_soft_drop.py --headless --test --iters 15 --target-tets 300     (CI)
#   MUJOCO_GL=egl python examples/example_soft_drop.py --device cuda:0 --headless   (GPU machine)
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FlexVolumeWatch, StripRecorder, generate_sim_body, make_parser  # noqa: E402


def peanut(radius: float = 0.04):
    """Two overlapping icospheres (a non-convex 0.14 m peanut), as (vertices, faces)."""
    import trimesh

    a = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    b = a.copy()
    b.apply_translation([1.5 * radius, 0.0, 0.4 * radius])
    m = trimesh.util.concatenate([a, b])  # overlapping parts: the winding-number voxelizer handles it
    return m.vertices, m.faces


class Example:
    """Drop one soft body; ``step()`` advances one frame (``substeps`` MuJoCo steps)."""

    substeps = 10

    def __init__(self, *, device=None, output_dir="example_output", target_tets=400):
        import mujoco

        from nvmg_warp.export.mjcf import load_model

        self.output_dir = Path(output_dir)
        self.body = generate_sim_body(peanut(), target_tets=target_tets, device=device, name="peanut")
        self.paths = self.body.save(self.output_dir, "peanut")
        self.model = load_model(str(self.paths["xml"]))  # honours the body's material request (Stable Neo-Hookean)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.watch = FlexVolumeWatch(self.model, self.data)
        self.recorder = StripRecorder(self.model, camera="side")
        self.recorder.capture(self.data)
        self.frame = 0
        self.min_z = np.inf  # lowest vertex over the run [m]

    def step(self):
        import mujoco

        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        self.watch.update(self.data)
        self.min_z = min(self.min_z, float(self.data.flexvert_xpos[:, 2].min()))
        self.frame += 1
        self.recorder.capture(self.data)

    def render(self):
        path = self.recorder.save(self.output_dir / "drop_strip.png")
        self.recorder.close()
        return path

    def test_final(self):
        x = self.data.flexvert_xpos
        r = float(self.model.flex_radius[0])
        assert np.isfinite(x).all(), "non-finite state"
        # the drop must have happened: the body reached the floor (rests one contact radius above it)
        assert self.min_z < 2 * r, f"body never reached the floor (lowest vertex {self.min_z:.4f} m; run longer)"
        assert self.watch.min_ratio > 0, f"a tet inverted (min volume ratio {self.watch.min_ratio:.3f})"
        assert self.min_z > -r, f"body fell through the floor (lowest vertex {self.min_z:.4f} m)"
        warnings = [int(self.data.warning[i].number) for i in range(len(self.data.warning))]
        assert not any(warnings), f"MuJoCo warnings {warnings}"


if __name__ == "__main__":
    args = make_parser("Drop a soft body on a floor", iters=100, target_tets=400).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir, target_tets=args.target_tets)
    for _ in range(args.iters):
        ex.step()
    strip = ex.render()
    print(f"{ex.body.tet_count} tets, {ex.frame * ex.substeps} steps, min tet volume ratio {ex.watch.min_ratio:.3f}, "
          f"lowest point {ex.data.flexvert_xpos[:, 2].min():.4f} m; strip: {strip} ({ex.recorder.backend})")
    if args.test:
        ex.test_final()
        print("test_final: ok")

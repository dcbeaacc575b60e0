# A two-finger parallel gripper grasps a soft bunny and lifts it off the floor.
#
# The bunny (nvmg_warp/assets/meshes/bunny.obj, 7 cm tall) is meshed by nvmg-warp into a soft body
# and put in one scene with a floor and a gripper (nvmg_warp.export.scene): a palm on a position-
# actuated vertical slide and two position-actuated finger slides, force-limited like a light
# gripper (fingers max(3 body weights, 5 N) each, lift 20 N), its own weight carried by gravity
# compensation as a robot arm would. The bunny is a soft rubber (2e5 Pa, damping 1e-2 s). The
# fingers close (squeezing at their force limit), the gripper lifts the bunny 5 cm and holds it
# for 2 s. Contact settings are the flex's own (nvmg_warp.export.mjcf.contact_for_body); the pads
# only add friction 1.0 and condim 4.
#
# test_final checks, over the whole hold: the bunny's lowest vertex stays above the floor by 40 % of
# the lift, it stays between the fingers and slips down less than 2 % of its height, no vertex
# gets inside a finger pad by more than 1 % of its height, the state is finite, no tet inverts.
#
# Run:
#   python examples/example_gripper_lift.py --headless --output-dir out/gripper          (3.2 s, 2 s hold)
#   python examples/example_gripper_lift.py --headless --test --iters 60 --target-tets 400   (CI)
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import FlexVolumeWatch, StripRecorder, generate_sim_body, make_parser  # noqa: E402

BUNNY = Path(__file__).resolve().parents[1] / "nvmg_warp" / "assets" / "meshes" / "bunny.obj"


class Example:
    """Grasp, lift and hold; ``step()`` advances one frame (``substeps`` MuJoCo steps).

    The run of ``iters`` frames is split into close (12.5 %), settle (9.4 %), lift (15.6 %) and hold
    (62.5 %); the default 160 frames of 20 ms give a 2 s hold.
    """

    substeps = 10
    size = 0.07  # bunny height [m]
    lift_height = 0.05  # [m]
    # a soft rubber toy. Flex vertices are particles, so only the spread of the contact patch resists
    # the bunny turning about the grasp axis (torsional friction acts on no flex dof): at 1e6 Pa and
    # 400 tets the 5 N grip touches 6 elements per pad and the bunny swings 30 mm down; at 2e5 Pa
    # the patch is wide enough (slip 0.4 mm)
    young = 2e5  # [Pa]
    # elastic damping [s]: at the default 1e-3 a tet under a pad edge flutters step to step (its
    # volume swings between 10 % and 80 % of rest at 1600 tets); 1e-2 damps it (stays above 59 %)
    damping = 1e-2
    phases = (0.125, 0.094, 0.156)  # close, settle, lift; the rest is the hold

    def __init__(self, *, device=None, output_dir="example_output", iters=160, target_tets=1500):
        import mujoco

        from nvmg_warp.export.mjcf import SceneOptions, load_model
        from nvmg_warp.export.scene import GripperControl, ParallelGripper, Scene

        self.output_dir = Path(output_dir)
        self.iters = max(int(iters), 8)
        self.body = generate_sim_body(str(BUNNY), target_tets=target_tets, size=self.size, device=device,
                                      name="bunny", young=self.young, damping=self.damping)
        ext = np.ptp(self.body.points, axis=0)
        self.height = float(ext[2])
        weight = self.body.mass * 9.81
        # Newton, not CG: the grasp's ~80 hard contacts (solimp 0.9999) take CG 200-1800 iterations a
        # step and Newton 4 (MuJoCo 4.1.0, 1600 tets: 23 vs 12 ms CPU a step). On 4.2.0 the gap is small:
        # 1522 tets, the whole 2 s hold, one core: Newton 4.97 ms, CG 5.10 ms, both pass test_final
        scene = Scene("gripper_lift", options=SceneOptions(solver="Newton"))
        self.soft = scene.add_soft(self.body, name="bunny", pos=(0.0, 0.0, 0.0))
        # fingers close along x (the bunny's narrow side), 1 cm clear of it on each side when open;
        # 4 x 4 cm pads centred on its centre of mass (in y and z), so its weight puts no torque
        # about the grasp axis (a few-vertex contact patch is a weak pivot), the palm 1 cm above it
        c = self.soft.world_points()[self.soft.tets].mean(axis=1).mean(0)
        zc = float(c[2])
        self.gripper = scene.add_gripper(ParallelGripper(
            pos=(0.0, float(c[1]), zc), opening=float(ext[0]) + 0.02, pad_size=(0.01, 0.04, 0.04),
            reach=self.height - zc + 0.01, finger_force=max(3 * weight, 5.0), lift_force=20.0,
            lift_range=(-0.01, 0.1)))
        self.paths = scene.write(self.output_dir)
        self.model = load_model(str(self.paths["xml"]))  # honours the body's material request (Stable Neo-Hookean)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.control = GripperControl(self.model, self.gripper)
        self.watch = FlexVolumeWatch(self.model, self.data)
        self.recorder = StripRecorder(self.model, camera="side")
        self.recorder.capture(self.data)
        self.frame = 0
        self.step_seconds = 0.0  # wall clock in mj_step [s]
        self.step_cpu_seconds = 0.0  # CPU time of this process in mj_step [s] (less inflated on a busy machine)
        self.radius = float(self.model.flex_radius[0])
        # per hold frame: time [s], lift [m], lowest vertex z [m], centroid z - lift [m], centroid x
        # offset from the pads' midpoint [m], half the pad gap [m], deepest vertex inside a pad [m]
        self.hold: list[tuple[float, ...]] = []
        self.log: list[tuple[float, ...]] = []

    def bunny_points(self) -> np.ndarray:
        """Current flex vertex positions [m], (V,3)."""
        from nvmg_warp.export.scene import Scene

        return Scene.flex_vertices(self.model, self.data, "bunny")

    def targets(self) -> tuple[float, float]:
        """(pad gap, lift) targets [m] for the current frame."""
        s = self.frame / self.iters
        close, settle, lift = self.phases
        # a gap target of 0 saturates the fingers at their force limit: a force-controlled squeeze
        width = self.gripper.opening * (1.0 - min(s / close, 1.0))
        up = self.lift_height * float(np.clip((s - close - settle) / lift, 0.0, 1.0))
        return width, up

    def in_hold(self) -> bool:
        return self.frame / self.iters >= sum(self.phases)

    def step(self):
        import mujoco

        width, up = self.targets()
        self.control.set(self.data, width=width, lift=up)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        self.step_seconds += time.perf_counter() - t0
        self.step_cpu_seconds += time.process_time() - c0
        self.frame += 1
        self.watch.update(self.data)
        x = self.bunny_points()
        lift = self.control.lift(self.data)
        pads = [self.data.geom_xpos[g] for g in self.control.pads]
        mid = 0.5 * (pads[0] + pads[1])
        c = x.mean(0)
        pen = float(self.control.pad_penetration(self.model, self.data, x).max())
        row = (float(self.data.time), lift, float(x[:, 2].min()), float(c[2] - lift),
               float(abs(c[0] - mid[0])), 0.5 * self.control.width(self.data), pen)
        self.log.append(row)
        if self.in_hold():
            self.hold.append(row)
        self.recorder.capture(self.data)

    def render(self):
        path = self.recorder.save(self.output_dir / "gripper_strip.png")
        self.recorder.close()
        return path

    def ms_per_step(self, *, cpu: bool = False) -> float:
        """Mean time per MuJoCo step [ms], wall clock (or this process's CPU time)."""
        t = self.step_cpu_seconds if cpu else self.step_seconds
        return 1e3 * t / max(self.frame * self.substeps, 1)

    def summary(self) -> dict:
        """Hold figures [m]: duration [s], lowest vertex, slip (largest drop of the centroid relative to
        the gripper below its highest point so far), centroid offset from the pads' midpoint, deepest
        vertex inside a pad over the whole run."""
        h = np.array(self.hold)
        return {"hold_s": float(h[-1, 0] - h[0, 0]) if len(h) > 1 else 0.0,
                "min_bottom_m": float(h[:, 2].min()), "slip_m": float((np.maximum.accumulate(h[:, 3]) - h[:, 3]).max()),
                "max_offset_m": float(h[:, 4].max()), "max_penetration_m": float(np.array(self.log)[:, 6].max())}

    def test_final(self):
        x = self.bunny_points()
        assert np.isfinite(x).all() and np.isfinite(self.data.qpos).all(), "non-finite state"
        assert self.watch.min_ratio > 0, f"a tet inverted (min volume ratio {self.watch.min_ratio:.3f})"
        assert len(self.hold) >= 10, f"run too short to check the hold ({len(self.hold)} frames; use --iters >= 30)"
        s = self.summary()
        lifted = 0.4 * self.lift_height  # 2 cm off the floor
        assert abs(self.hold[-1][1] - self.lift_height) < 0.1 * self.lift_height, \
            f"gripper did not reach its lift ({self.hold[-1][1]:.4f} m)"
        assert s["min_bottom_m"] > lifted, \
            f"bunny not lifted: lowest vertex at {s['min_bottom_m']:.4f} m during the hold"
        assert s["slip_m"] < 0.02 * self.height, f"bunny slips {s['slip_m'] * 1e3:.2f} mm down the fingers"
        # between the fingers: its centroid stays within the pad gap
        assert all(r[4] < r[5] for r in self.hold), "bunny left the space between the fingers"
        assert s["max_penetration_m"] < 0.01 * self.height, \
            f"a vertex is {s['max_penetration_m'] * 1e3:.2f} mm inside a finger pad"
        warnings = [int(self.data.warning[i].number) for i in range(len(self.data.warning))]
        assert not any(warnings), f"MuJoCo warnings {warnings}"


if __name__ == "__main__":
    args = make_parser("A two-finger gripper lifts a soft bunny", iters=160, target_tets=1500).parse_args()
    ex = Example(device=args.device, output_dir=args.output_dir, iters=args.iters, target_tets=args.target_tets)
    for _ in range(args.iters):
        ex.step()
    strip = ex.render()
    print(f"{ex.body.tet_count} tets, {ex.body.mass * 1e3:.1f} g, {ex.frame * ex.substeps} steps of "
          f"{ex.model.opt.timestep * 1e3:g} ms, {ex.ms_per_step():.2f} ms per step "
          f"(CPU {ex.ms_per_step(cpu=True):.2f}), min tet volume ratio {ex.watch.min_ratio:.3f}, "
          f"contact radius {ex.radius * 1e3:.2f} mm; "
          f"strip: {strip} ({ex.recorder.backend})")
    print("   t [s]  lift [mm]  bottom [mm]  centroid-lift [mm]  pad penetration [mm]")
    for r in ex.log[:: max(len(ex.log) // 16, 1)] + ex.log[-1:]:
        print(f"  {r[0]:6.2f}  {r[1] * 1e3:9.2f}  {r[2] * 1e3:11.2f}  {r[3] * 1e3:18.2f}  {r[6] * 1e3:20.2f}")
    if ex.hold:
        s = ex.summary()
        print(f"hold {s['hold_s']:.2f} s: lowest vertex >= {s['min_bottom_m'] * 1e3:.2f} mm, "
              f"slip {s['slip_m'] * 1e3:.3f} mm, centroid offset <= {s['max_offset_m'] * 1e3:.2f} mm, "
              f"max pad penetration {s['max_penetration_m'] * 1e3:.3f} mm (< 0: vertices stay outside by that much)")
    if args.test:
        ex.test_final()
        print("test_final: ok")

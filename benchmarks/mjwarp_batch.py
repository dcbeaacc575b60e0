"""Batched soft bodies on the GPU (issue 11, item 7): our flexcomp scene in MuJoCo Warp, many worlds at once.

Loads a scene MJCF (ours: ``NAME.xml`` of ``mesh --for-sim``, or ``--make`` writes the bunny's drop
scene), steps it with MuJoCo C on one CPU thread and with MuJoCo Warp (``mujoco_warp``) for several
world counts, the step captured in a CUDA graph, and prints worlds x steps per second, the speed-up
over MuJoCo C, and whether every world stays finite and above the floor.

Without ``mujoco_warp`` it says so and exits 0. Without a CUDA device (``--device cpu``, the default
there) it runs MuJoCo Warp on Warp's CPU backend instead: not for speed (about a second a step, after
~90 s of kernel compilation), but as the check that our body file loads into MuJoCo Warp unedited and
steps the same as MuJoCo C: ``--compare-steps`` steps of 2 worlds from the same state, the largest
vertex distance to MuJoCo C's after them (relative to the body's size), every tet's orientation.

MuJoCo Warp 4.0 refuses ``dof="quadratic"`` flexes (``put_model``: NotImplementedError), hence no
quadratic choice here.

Run:
    python benchmarks/mjwarp_batch.py --make out/bunny_scene.xml          # here: write the scene
    python benchmarks/mjwarp_batch.py --xml out/bunny_scene.xml --worlds 1,64,512,2048 --steps 200
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def make_scene(path: Path, target_tets: int, size: float, dof: str) -> None:
    """Write the bunny's stand-alone drop scene (inline mesh) to ``path``."""
    from nvmg_warp.export.mjcf import FlexMaterial
    from nvmg_warp.pipeline import generate_sim_body

    mesh = Path(__file__).resolve().parents[1] / "nvmg_warp" / "assets" / "meshes" / "bunny.obj"
    body = generate_sim_body(mesh, target_tets=target_tets, size=size, device="cpu", check=False,
                             material=FlexMaterial(dof=dof), name="bunny")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(body.to_mjcf())
    print(f"wrote {path}: {body.tet_count} tets, dof {dof}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--xml", default=None, help="scene MJCF to step")
    ap.add_argument("--make", default=None, help="write the bunny scene here and exit")
    ap.add_argument("--target-tets", type=int, default=3000)
    ap.add_argument("--size", type=float, default=0.08)
    ap.add_argument("--dof", default="full", choices=("full", "trilinear"))
    ap.add_argument("--worlds", default="1,64,512,2048")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--c-steps", type=int, default=200)
    ap.add_argument("--nconmax", type=int, default=None, help="contacts per world (default: from the C run)")
    ap.add_argument("--device", default=None, help="Warp device of MuJoCo Warp (default: cuda:0 if present, else cpu)")
    ap.add_argument("--compare-steps", type=int, default=10, help="steps of the MuJoCo C vs MuJoCo Warp comparison")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.make:
        make_scene(Path(args.make), args.target_tets, args.size, args.dof)
        return 0
    import mujoco

    mjm = mujoco.MjModel.from_xml_path(args.xml)
    mjd = mujoco.MjData(mjm)
    t0 = time.perf_counter()
    ncon = 0
    for _ in range(args.c_steps):
        mujoco.mj_step(mjm, mjd)
        ncon = max(ncon, int(mjd.ncon))
    c_rate = args.c_steps / (time.perf_counter() - t0)
    rows = [{"engine": "MuJoCo C (1 thread)", "worlds": 1, "steps_per_s": c_rate, "world_steps_per_s": c_rate,
             "finite": bool(np.isfinite(mjd.qpos).all()), "max_contacts": ncon}]
    print(json.dumps(rows[-1]), flush=True)
    try:
        import warp as wp

        wp.config.quiet = True  # before mujoco_warp's import loads its modules
        import mujoco_warp as mjw

        wp.init()
    except ImportError as exc:  # an optional package: the C part above is the whole run then
        print(f"MuJoCo Warp part skipped: {type(exc).__name__}: {exc}")
        return 0
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    with wp.ScopedDevice(device):
        rows.append(compare_with_c(mjm, mjw, wp, args.compare_steps))
        print(json.dumps(rows[-1]), flush=True)
        if device.startswith("cuda"):
            rows += batched_rate(mjm, mjw, wp, args, ncon, c_rate)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def _tet_dets(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    a, b, c, d = (points[tets[:, i]] for i in range(4))
    return np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)


def compare_with_c(mjm, mjw, wp, steps: int) -> dict:
    """Step 2 MuJoCo Warp worlds and MuJoCo C ``steps`` times from the same state; compare vertices."""
    import mujoco

    ref = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, ref)
    x0 = ref.flexvert_xpos.copy()
    t0 = time.perf_counter()
    m = mjw.put_model(mjm)
    d = mjw.put_data(mjm, ref, nworld=2, nconmax=4096, njmax=4 * 4096 * 3)
    mjw.step(m, d)  # kernel compilation (minutes on the CPU backend the first time)
    wp.synchronize()
    compile_s = time.perf_counter() - t0
    d = mjw.put_data(mjm, ref, nworld=2, nconmax=4096, njmax=4 * 4096 * 3)
    t0 = time.perf_counter()
    for _ in range(steps):
        mjw.step(m, d)
    wp.synchronize()
    warp_s = time.perf_counter() - t0
    for _ in range(steps):
        mujoco.mj_step(mjm, ref)
    xw = d.flexvert_xpos.numpy()  # (worlds, nflexvert, 3)
    xc = ref.flexvert_xpos.copy()
    size = float(np.ptp(xc, axis=0).max())
    tets = mjm.flex_elem.reshape(-1, 4)[: int(mjm.flex_elemnum[0])] + int(mjm.flex_vertadr[0])
    dets = [_tet_dets(x, tets) for x in (xc, *xw)]
    sign = np.sign(np.median(_tet_dets(x0, tets)))  # the flex's own element orientation at rest
    return {"engine": f"MuJoCo Warp ({wp.get_device()}) vs MuJoCo C", "worlds": 2, "steps": steps,
            "compile_s": compile_s, "warp_s_per_step": warp_s / steps,
            "max_vertex_diff_rel": float(np.abs(xw - xc[None]).max() / size),
            "worlds_identical": bool(np.array_equal(xw[0], xw[1])),
            "inverted_tets_c": int((sign * dets[0] <= 0).sum()),
            "inverted_tets_warp": int(sum((sign * q <= 0).sum() for q in dets[1:])),
            "finite": bool(np.isfinite(xw).all())}


def batched_rate(mjm, mjw, wp, args, ncon: int, c_rate: float) -> list[dict]:
    """Worlds x steps per second of MuJoCo Warp, one step captured in a CUDA graph, per world count."""
    import mujoco

    rows = []
    mjd = mujoco.MjData(mjm)
    mujoco.mj_forward(mjm, mjd)
    m = mjw.put_model(mjm)
    nconmax = args.nconmax or max(2 * ncon, 64)
    for n in (int(w) for w in args.worlds.split(",")):
        try:
            d = mjw.put_data(mjm, mjd, nworld=n, nconmax=nconmax, njmax=4 * nconmax * 3)
            mjw.step(m, d)  # compile the kernels
            with wp.ScopedCapture() as cap:
                mjw.step(m, d)
            wp.synchronize()
            t0 = time.perf_counter()
            for _ in range(args.steps):
                wp.capture_launch(cap.graph)
            wp.synchronize()
            dt = time.perf_counter() - t0
            q = d.qpos.numpy()
            xw = d.flexvert_xpos.numpy()
            z = xw[..., 2]
            tets = mjm.flex_elem.reshape(-1, 4)[: int(mjm.flex_elemnum[0])] + int(mjm.flex_vertadr[0])
            sign = np.sign(np.median(_tet_dets(mjd.flexvert_xpos, tets)))
            inverted = int(sum((sign * _tet_dets(x, tets) <= 0).sum() for x in xw))
            row = {"engine": "MuJoCo Warp", "worlds": n, "steps_per_s": args.steps / dt,
                   "world_steps_per_s": n * args.steps / dt, "speedup_vs_c": n * args.steps / dt / c_rate,
                   "finite": bool(np.isfinite(q).all()),
                   "min_vertex_z": float(z.min()), "inverted_tets_all_worlds": inverted,
                   "simulated_s": args.steps * float(mjm.opt.timestep) + 2 * float(mjm.opt.timestep)}
        except Exception as exc:  # noqa: BLE001 - record the failure, try the next size
            row = {"engine": "MuJoCo Warp", "worlds": n, "error": f"{type(exc).__name__}: {exc}"[:300]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())

"""Device job (session 13, issue 14 goal 3): 16 sim bodies from noise, meshed shape by shape or as one batch.

Run on the device from the repository root (Warp and the small wheels installed, see docs/session13_gpu/):

    python3 scripts/gen_batch_device.py OUT [N] [ROUNDS]

1. In one warm process (the library, as a robotics script calls it): ``generate_voxels`` of N chairs, then
   ``generate_sim_bodies`` of them with ``batch=1``, ``batch=N`` and ``batch=N`` with ``NVMG_GPU_TARGETS=0``
   (host targets, with reuse), alternated (after one warm-up of each, which compiles the CUDA kernels); per
   run the seconds of sampling and meshing, the tets, the smallest tet volume, and the largest distance from
   a batched body's vertex to the batch-1 body's nearest vertex.
2. The CLI as a user runs it, a fresh process each run: ``generate --category chair -n N --for-sim --device
   cuda:0`` with ``NVMG_GEN_BATCH=1`` and ``=N``, alternated, ROUNDS each (writer processes, the default on 16
   cores); wall of the whole process, a timeline of the main process (scripts/gen_timeline.py), the MuJoCo
   compile checks of the written bodies.

Writes OUT/gen_batch.json (and the timelines).
"""

import glob
import json
import os
import subprocess
import sys
import tempfile
import time

out = sys.argv[1]
n = int(sys.argv[2]) if len(sys.argv) > 2 else 16
rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 2
dev = os.environ.get("DEV", "cuda:0")
os.makedirs(out, exist_ok=True)
report = {"n": n, "device": dev, "cpus": os.cpu_count(), "library": [], "cli": []}


def save():
    with open(os.path.join(out, "gen_batch.json"), "w") as f:
        json.dump(report, f, indent=1)


def library():
    """Sampling + meshing in this process, batch 1 against batch n (no file writing)."""

    from nvmg_warp.generate import generate_voxels
    from nvmg_warp.options import MeshOptions
    from nvmg_warp.pipeline import Z_UP_TO_Y_UP, Source, generate_sim_bodies, y_up_to_z_up
    from nvmg_warp.voxelize import VoxelGrid

    opts = MeshOptions(device=dev, closest="neural", resolution=32).validate()
    points = {}
    runs = [("warmup1", 1, ""), ("warmup16", n, ""), ("warmup16host", n, "0")]
    for r in "ab":
        runs += [(f"batch1{r}", 1, ""), (f"batch{n}{r}", n, ""), (f"batch{n}host{r}", n, "0")]
    for label, batch, gpu_targets in runs:
        os.environ["NVMG_GPU_TARGETS"] = gpu_targets  # "": the default (on CUDA: on), "0": host targets
        if dev.startswith("cuda"):
            import torch

            torch.cuda.synchronize()
        t0 = time.perf_counter()
        grids = generate_voxels("chair", n, seed=0, device="cuda" if dev.startswith("cuda") else "cpu")
        t1 = time.perf_counter()
        srcs = [Source("grid", f"chair_{i}", grid=VoxelGrid.unit(y_up_to_z_up(g)), closest_rotation=Z_UP_TO_Y_UP)
                for i, g in enumerate(grids)]
        bodies = generate_sim_bodies(srcs, opts, names=[s.name for s in srcs], check=False, batch=batch)
        t2 = time.perf_counter()
        key = "1" if batch == 1 else "n" + gpu_targets
        pts = [b.points for b in bodies]
        diff = None
        if key != "1" and "1" in points:
            # the sim preparation welds vertices in coordinate order, so compare point sets, not rows
            from scipy.spatial import cKDTree

            diff = max(float(cKDTree(a).query(b)[0].max()) for a, b in zip(points["1"], pts))
        points.setdefault(key, pts)
        row = {"label": label, "batch": batch, "gpu_targets": gpu_targets or "default", "sampling_s": t1 - t0,
               "meshing_s": t2 - t1, "total_s": t2 - t0,
               "tets": int(sum(b.tet_count for b in bodies)),
               "inverted": int(sum(b.quality["inverted_tets"] for b in bodies)),
               "min_tet_volume_m3": min(b.quality["min_tet_volume_m3"] for b in bodies),
               "max_point_diff_vs_batch1_m": diff,
               "deform_s_per_shape": [round(b.meta["timings"].get("deform", 0), 4) for b in bodies[:4]],
               "timings_0": bodies[0].meta["timings"]}
        print(json.dumps(row), flush=True)
        report["library"].append(row)
        save()


def cli(label, batch):
    env = dict(os.environ)
    env["NVMG_GEN_BATCH"] = str(batch)
    env.pop("NVMG_GPU_TARGETS", None)  # the command's default
    env.setdefault("NVMG_WRITER_POOL", "process")  # the nvmg-warp command's default on 16 cores
    tl = os.path.join(out, f"timeline_{len(report['cli'])}_{label}.json")
    d = tempfile.mkdtemp(prefix="gbb_")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "scripts/gen_timeline.py", tl, "--", "generate", "--category", "chair",
                        "-n", str(n), "--seed", "0", "-o", d, "--for-sim", "--device", dev, "--quiet", "--json"],
                       env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    qs = [json.load(open(p)) for p in sorted(glob.glob(f"{d}/*.quality.json"))]
    row = {"label": label, "batch": batch, "rc": r.returncode, "wall_s": wall, "shapes": len(qs),
           "tets": sum(q["tet_count"] for q in qs),
           "finite": all(q["sim"]["meta"]["compile_check"]["finite"] for q in qs),
           "check_ms_per_step_max": max((q["sim"]["meta"]["compile_check"]["time_per_step_ms"] for q in qs), default=0),
           "stderr_tail": r.stderr[-1200:]}
    print(json.dumps({k: v for k, v in row.items() if k != "stderr_tail"}), flush=True)
    report["cli"].append(row)
    save()


if __name__ == "__main__":
    sys.path.insert(0, os.getcwd())
    t = time.perf_counter()
    library()
    report["library_s"] = time.perf_counter() - t
    cli("warmup", n)
    for _ in range(rounds):
        cli("batch1", 1)
        cli(f"batch{n}", n)
    save()

"""Device job (session 9): `generate -n N --for-sim` wall time, writers inline / threads / processes, alternated.

Run on the device from the repository root (Warp installed, see docs/session9_gpu.md):

    python3 scripts/gen_writers_device.py OUT [N] [ROUNDS]

A warm-up run (kernel cache, CUDA init), then ROUNDS x (inline, threads, processes, 8 processes, 4 processes);
per run: wall of the whole process, the summed per-shape generate_sim_body seconds, the compile-check step
times (quality files) and a timeline of the main process (scripts/gen_timeline.py). Writes OUT/gen_ab.json.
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
runs = []


def one(label, writers, pool="thread"):
    env = dict(os.environ)
    env.pop("NVMG_WRITERS", None)
    env["NVMG_WRITER_POOL"] = pool
    if writers is not None:
        env["NVMG_WRITERS"] = str(writers)
    tl = os.path.join(out, f"timeline_{len(runs)}_{label}.json")
    os.makedirs(out, exist_ok=True)
    d = tempfile.mkdtemp(prefix="gab_")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "scripts/gen_timeline.py", tl, "--", "generate", "--category", "chair",
                        "-n", str(n), "--seed", "0", "-o", d, "--for-sim", "--device", dev, "--quiet", "--json"],
                       env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    qs = [json.load(open(p)) for p in sorted(glob.glob(f"{d}/*.quality.json"))]
    summ = json.loads(r.stdout) if r.returncode == 0 else None
    row = {"label": label, "writers": writers, "pool": pool, "rc": r.returncode, "wall_s": wall, "shapes": len(qs),
           "tets": [q["tet_count"] for q in qs],
           "sim_body_s_sum": sum(q["sim"]["meta"]["timings"].get("generate_sim_body_s", 0) for q in qs),
           "check_ms_per_step": [q["sim"]["meta"]["compile_check"]["time_per_step_ms"] for q in qs],
           "sampling_s_per_shape": (summ or {}).get("categories", {}).get("chair", {}).get("sampling_s_per_shape"),
           "stderr_tail": r.stderr[-1500:], "cpus": os.cpu_count()}
    print(json.dumps({k: v for k, v in row.items() if k not in ("tets", "check_ms_per_step", "stderr_tail")}),
          flush=True)
    runs.append(row)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "gen_ab.json"), "w") as f:
        json.dump(runs, f, indent=1)


one("warmup", None)
for _ in range(rounds):
    one("sequential", 0)
    one("threads", None)
    one("processes", None, "process")
    one("processes8", 8, "process")
    one("processes4", 4, "process")

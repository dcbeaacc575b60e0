"""The first ``generate --for-sim`` of a fresh install on a CPU: cold Warp kernel cache against warm (issue 14 goal 3).

    python benchmarks/gen_first_run.py [--rounds 3] [--category chair] [--json OUT.json]

Each round runs, for ``NVMG_PREFETCH_KERNELS=1`` (the default: the prefetch thread loads the deformation and
quality kernels while the model samples) and ``=0`` (they load at their first launch), in turn:
``nvmg-warp generate --category C -n 1 --seed 0 -o TMP --for-sim`` with an empty ``WARP_CACHE_PATH`` (the first
run of a fresh install: every kernel module compiles) and again with that cache filled (every later run).
Prints wall seconds per run and the median of each setting. Session 13, 2 cores: cold 15.1-16.9 s -> 11.1-11.5 s,
warm 7.1-8.1 s -> 6.9-7.2 s.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _run(category: str, cache: Path, prefetch: str) -> float:
    out = Path(tempfile.mkdtemp(prefix="nvmg_first_"))
    env = dict(os.environ, WARP_CACHE_PATH=str(cache), NVMG_PREFETCH_KERNELS=prefetch)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "nvmg_warp.cli", "generate", "--category", category, "-n", "1",
                        "--seed", "0", "-o", str(out), "--for-sim", "--quiet"], env=env, capture_output=True,
                       text=True)
    wall = time.perf_counter() - t0
    shutil.rmtree(out, ignore_errors=True)
    if r.returncode != 0:
        raise SystemExit(f"generate failed ({r.returncode}): {r.stderr[-800:]}")
    return wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--category", default="chair")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    rows = []
    for r in range(args.rounds):
        for prefetch in ("1", "0"):
            cache = Path(tempfile.mkdtemp(prefix="nvmg_warpcache_"))
            try:
                cold = _run(args.category, cache, prefetch)
                warm = _run(args.category, cache, prefetch)
            finally:
                shutil.rmtree(cache, ignore_errors=True)
            rows.append({"round": r, "prefetch_kernels": prefetch, "cold_s": cold, "warm_s": warm})
            print(f"round {r} prefetch_kernels={prefetch}: cold {cold:.2f} s, warm {warm:.2f} s", flush=True)
    print("\n| kernels loaded | cold cache (first run) [s] | warm cache [s] |\n|---|---|---|")
    for prefetch, label in (("1", "on the prefetch thread (default)"), ("0", "at first launch")):
        sel = [x for x in rows if x["prefetch_kernels"] == prefetch]
        cold = statistics.median(x["cold_s"] for x in sel)
        warm = statistics.median(x["warm_s"] for x in sel)
        print(f"| {label} | {cold:.2f} ({min(x['cold_s'] for x in sel):.2f}-{max(x['cold_s'] for x in sel):.2f}) "
              f"| {warm:.2f} ({min(x['warm_s'] for x in sel):.2f}-{max(x['warm_s'] for x in sel):.2f}) |")
    if args.json:
        Path(args.json).write_text(json.dumps({"cpus": os.cpu_count(), "load": os.getloadavg(), "rows": rows},
                                              indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Peak host memory of voxelize + template + deform (+ quality) of a full box, to calibrate
``nvmg_warp.voxelize.template_memory_bytes``.

Each resolution runs in a fresh subprocess: the modules and Warp kernels are loaded and warmed on a
4^3 grid first, then a thread samples VmRSS every 2 ms while ``pipeline.mesh_surface`` meshes a box
that fills the grid (the worst case: every inner cell filled, 6 Kuhn tets each). tracemalloc shows
the share that numpy/Python allocate (Warp's CPU arrays are not traced).

    python benchmarks/template_memory.py [--resolutions 16 32 64] [--steps 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys, threading, time, tracemalloc
import numpy as np, trimesh
from nvmg_warp._warp import init_warp
init_warp()
from nvmg_warp.config import DeformConfig
from nvmg_warp.pipeline import mesh_surface
from nvmg_warp.voxelize import template_memory_bytes

def rss():
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
r, steps = int(sys.argv[1]), int(sys.argv[2])
box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
cfg = DeformConfig(steps=steps)
mesh_surface(box.vertices, box.faces, resolution=4, config=cfg, device="cpu")  # load kernels, warm up
base = rss(); peak = [base]; stop = False
def sample():
    while not stop:
        peak[0] = max(peak[0], rss()); time.sleep(0.002)
th = threading.Thread(target=sample, daemon=True); th.start()
tracemalloc.start()
t = time.perf_counter()
res = mesh_surface(box.vertices, box.faces, resolution=r, config=cfg, device="cpu")
wall = time.perf_counter() - t
traced = tracemalloc.get_traced_memory()[1]
stop = True; th.join()
peak[0] = max(peak[0], rss())
print(json.dumps(dict(r=r, cells=r**3, tets=int(len(res.mesh.tets)), rss_growth=peak[0] - base,
                      traced_peak=traced, estimate=template_memory_bytes(r), wall_s=wall)))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()
    print(f"{'r':>4} {'cells':>9} {'tets':>9} {'RSS growth MiB':>15} {'traced MiB':>11} "
          f"{'estimate MiB':>13} {'est/RSS':>8} {'B/tet (RSS)':>12} {'wall s':>7}")
    for r in args.resolutions:
        out = subprocess.run([sys.executable, "-c", CHILD, str(r), str(args.steps)], capture_output=True,
                             text=True, check=True)
        d = json.loads(out.stdout.strip().splitlines()[-1])
        mib = 2**20
        print(f"{d['r']:>4} {d['cells']:>9} {d['tets']:>9} {d['rss_growth'] / mib:>15.1f} "
              f"{d['traced_peak'] / mib:>11.1f} {d['estimate'] / mib:>13.1f} "
              f"{d['estimate'] / max(d['rss_growth'], 1):>8.2f} {d['rss_growth'] / d['tets']:>12.0f} "
              f"{d['wall_s']:>7.1f}")


if __name__ == "__main__":
    main()

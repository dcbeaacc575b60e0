"""Least-squares stage on or off for sim bodies (session 10): bottom flatness, Chamfer, MuJoCo solver work.

For each corpus mesh: ``generate_sim_body(target_tets=3000, size=0.08)`` with the close fit's least-squares
stage (the default, ``targets.LS_STAGE``) and without it (``fit_surface(ls=None)``, patched in for this
run only: there is no user option), then

* ``flat01`` / ``flat05``: surface vertices within 0.1 / 0.5 mm of the body's lowest point (a flat base
  resting on the floor touches it at all of them);
* ``chamfer_m``: symmetric point-to-point Chamfer [m] between 20,000 samples of the input (mapped into the
  body frame by ``meta["frame"]``) and of the body's surface;
* the stand-alone drop scene of ``benchmarks/step_time.py`` for 600 steps: solver iterations and contacts
  a step (independent of the machine's load) and CPU ms a step.

Run (MuJoCo 4.2.0 in session 10; rows as JSON lines, then the table):
    OMP_NUM_THREADS=1 python benchmarks/ls_sim_ab.py cad_cube,mw_coffee_mug,rs_bottle
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

MODE = {"ls": True}


def _patch_fit_surface() -> None:
    """Route ``targets.fit_surface`` through a wrapper that drops the least-squares stage when asked."""
    import nvmg_warp.targets as targets

    orig = targets.fit_surface

    def wrapped(*a, **k):
        if not MODE["ls"]:
            k["ls"] = None
        return orig(*a, **k)

    targets.fit_surface = wrapped  # pipeline imports it at call time


def chamfer(points, faces, v, f, n: int = 20000, seed: int = 0) -> float:
    """Symmetric mean point-to-point distance [units of the inputs] between ``n`` samples of each surface."""
    import trimesh
    from scipy.spatial import cKDTree

    pa, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, f, process=False), n, seed=seed)
    pb, _ = trimesh.sample.sample_surface(trimesh.Trimesh(points, faces, process=False), n, seed=seed)
    return float(0.5 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean()))


def measure(path: str) -> dict:
    from step_time import run, scene_xml

    from nvmg_warp.pipeline import generate_sim_body
    from nvmg_warp.surface import load_surface

    v0, f = load_surface(path)
    v0 = np.asarray(v0, dtype=np.float64)
    row = {"mesh": Path(path).stem}
    for ls in (True, False):
        MODE["ls"] = ls
        b = generate_sim_body(path, target_tets=3000, size=0.08, device="cpu", check=False)
        z = b.points[:, 2] - b.points[:, 2].min()
        frame = np.asarray(b.meta["frame"], dtype=np.float64)  # input -> body frame
        v = v0 @ frame[:3, :3].T + frame[:3, 3]
        r = run(scene_xml(b.points, b.tets, "base"), 600)
        row["ls" if ls else "nols"] = {
            "tets": int(len(b.tets)), "flat01": int((z < 1e-4).sum()), "flat05": int((z < 5e-4).sum()),
            "chamfer_m": chamfer(b.points, b.surface_faces, v, f), "iters": r["solver_iter"],
            "contacts": r["contacts"], "cpu_ms": r["cpu_ms"], "rest_cpu_ms": r["rest_cpu_ms"]}
    return row


def main() -> int:
    from corpus import corpus_dir

    _patch_fit_surface()
    rows = []
    for name in sys.argv[1].split(","):
        cand = sorted(corpus_dir().glob(f"{name}.*"))
        row = measure(str(cand[0]) if cand else name)
        print(json.dumps(row), flush=True)
        rows.append(row)
    print("| mesh | tets | base verts < 0.1 mm, LS / no LS | Chamfer [mm] | solver it. | contacts | CPU ms/step |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        a, b = r["ls"], r["nols"]
        print(f"| {r['mesh']} | {a['tets']} | {a['flat01']} / {b['flat01']} | {1e3 * a['chamfer_m']:.3f} / "
              f"{1e3 * b['chamfer_m']:.3f} | {a['iters']:.1f} / {b['iters']:.1f} | {a['contacts']:.0f} / "
              f"{b['contacts']:.0f} | {a['cpu_ms']:.2f} / {b['cpu_ms']:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How much of a Hausdorff change is the estimator (issue 13): the sampled Hausdorff of one mesh over several
sample seeds, with and without the crease flips (nvmg_warp.creases).

    python benchmarks/hausdorff_noise.py tray_tray_textured thin_plate mw_drawer_handle [--seeds 4]

Names are the fidelity meshes (``benchmarks/fidelity.py``: dev meshes, ``--cad`` parts, corpus stems).
Prints one line per mesh: the figure in cells for each seed, flips off then on.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="+")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--samples", type=int, default=20000)
    args = ap.parse_args(argv)
    import fidelity as F
    from corpus import load_corpus

    from nvmg_warp import creases
    from nvmg_warp.surface import load_surface
    from nvmg_warp.targets import fit_config

    F.FIT_ARGS["trim"] = "auto"
    paths = dict(load_corpus())
    paths.update({os.path.basename(p)[len("pybullet__"):-4]: p for p in glob.glob(F.DEV + "/*.obj")})
    cad = F.cad_shapes()
    for name in args.names:
        if name not in cad and name not in paths:
            raise SystemExit(f"unknown mesh {name!r}")
        v, f = cad[name] if name in cad else load_surface(paths[name])
        extent = float(np.ptp(v[np.unique(f)], axis=0).max())
        line = []
        for on in (False, True):
            creases.ENABLED = on
            row, (p, _, sf, _) = F.mesh_one(v, f, resolution=32, config=fit_config(), targets="fit", thin=False,
                                            device="cpu", seed=0)
            hs = [F.hausdorff((p, sf), (v, f), samples=args.samples, seed=s) / extent / row["cell"]
                  for s in range(args.seeds)]
            line.append(f"flips {'on ' if on else 'off'}: " + " ".join(f"{h:.3f}" for h in hs)
                        + f" (mean {np.mean(hs):.3f})")
        print(f"{name:28s} " + " | ".join(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

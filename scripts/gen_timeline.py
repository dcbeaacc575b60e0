"""Device job (session 9): a timeline of one `generate -n N --for-sim` process (where the wall time goes).

python3 devjob/gen_timeline.py OUTFILE -- generate ARGS...: patches a few stages with (start, end, thread) stamps
relative to the interpreter start, runs the CLI in this process, writes OUTFILE (JSON).
"""
import functools
import json
import os
import sys
import threading
import time

T0 = time.perf_counter()
events = []


def stamp(name, t0, t1):
    events.append({"stage": name, "t0": round(t0 - T0, 4), "t1": round(t1 - T0, 4),
                   "thread": threading.current_thread().name})


if __name__ == "__main__":
    out = sys.argv[1]
    argv = sys.argv[3:]
    t = time.perf_counter()
    import torch  # noqa: E402,F401

    stamp("import torch", t, time.perf_counter())
    t = time.perf_counter()
    import nvmg_warp.cli as cli  # noqa: E402

    stamp("import nvmg_warp.cli", t, time.perf_counter())


    def timed(mod, attr, name):
        import importlib
        m = importlib.import_module(mod)
        owner, leaf = m, attr
        if "." in attr:
            cls, leaf = attr.split(".")
            owner = getattr(m, cls)
        f = getattr(owner, leaf)

        @functools.wraps(f)  # picklable by name (the grids' preview goes to writer processes)
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                stamp(name, t0, time.perf_counter())
        setattr(owner, leaf, wrapper)


    for mod, attr, name in [
            ("nvmg_warp.generate", "_load_full", "model load"),
            ("nvmg_warp.generate", "generate_voxels", "sampling"),
            ("nvmg_warp.generate", "save_preview", "grid preview"),
            ("nvmg_warp._warp", "init_warp", "warp init"),
            ("nvmg_warp.neural_closest", "NeuralClosestPoint.__init__", "closest encode"),
            ("nvmg_warp.pipeline", "mesh_source", "mesh_source"),
            ("nvmg_warp.pipeline", "generate_sim_body", "generate_sim_body"),
            ("nvmg_warp.pipeline", "generate_sim_bodies", "generate_sim_bodies"),
            ("nvmg_warp.batch", "mesh_voxels_batch", "mesh_voxels_batch"),
            ("nvmg_warp.neural_closest", "NeuralClosestBatch.__init__", "closest encode batch"),
            ("nvmg_warp.export.mujoco_check", "compile_check", "compile check"),
            ("nvmg_warp.export.preview", "render_preview", "body preview"),
            ("nvmg_warp.sim", "SimBody.save", "save"),
    ]:
        timed(mod, attr, name)
    rc = 1
    try:
        rc = cli.main(argv)
    finally:
        stamp("main", T0, time.perf_counter())
        with open(out, "w") as fh:
            json.dump({"rc": rc, "events": events, "writers": os.environ.get("NVMG_WRITERS")}, fh, indent=0)
    sys.exit(rc)

"""Time of one ``nvmg-warp generate --for-sim`` shape per class, each in a fresh process (issue 14 goal 3).

    python benchmarks/gen_speed.py [--classes chair,table,lamp,bench,airplane] [--seed 0] [--nice 5]
        [--threads N] [--stages] [--extra "--target-tets 3000"] [--out docs/session6_gen_speed.json]

Each class runs ``nvmg-warp generate --category C -n 1 --seed S -o TMP --for-sim --quiet --json`` as a
child process (under ``nice``); wall time, CPU time (user + sys of the child, ``RUSAGE_CHILDREN``), the load
average before and after, the tet count and the body's own timings (``quality.json``) are recorded.
``--stages`` runs the CLI through a wrapper that times (wall and process CPU) the stages of the run:
imports, model load, sampling, meshing (template, encoder, deformation), MuJoCo check, writing and the
previews. ``--onednn-check N`` instead samples N grids per class at batch 1, with torch's own
convolutions and with :func:`nvmg_warp.networks.unet3d.prefer_onednn_convs` (the default on the CPU),
and counts the voxels in which they differ, the plausible grids of each, and the CPU time of each.
``--threads N`` sets ``OMP_NUM_THREADS`` (torch's intra-op threads; default: torch's own).
The machine this was written on is a shared 2-core VM: read CPU time, not wall, when the load is > 2.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLASSES = ("chair", "table", "lamp", "bench", "airplane")

# The stage wrapper run in the child: patches module attributes with timers, then runs the CLI.
_WRAPPER = r"""
import json, os, sys, time
T0w, T0c = time.perf_counter(), time.process_time()
# the environment defaults nvmg_warp.cli.main sets before numpy and torch load (this wrapper imports them
# first, to time them): read from the CLI's own source, so the wrapper follows the code under test
import importlib.util, re
_src = open(importlib.util.find_spec("nvmg_warp").submodule_search_locations[0] + "/cli/__init__.py").read()
for _k, _v in re.findall(r'os\.environ\.setdefault\("(\w+)", "(\w+)"\)', _src):
    os.environ.setdefault(_k, _v)
stages = {}
def add(name, w, c):
    s = stages.setdefault(name, [0.0, 0.0, 0])
    s[0] += w; s[1] += c; s[2] += 1
def timed(mod, attr, name):
    import importlib
    m = importlib.import_module(mod)
    owner, leaf = m, attr
    if "." in attr:
        cls, leaf = attr.split(".")
        owner = getattr(m, cls)
    f = getattr(owner, leaf)
    def wrapper(*a, **k):
        w, c = time.perf_counter(), time.process_time()
        try:
            return f(*a, **k)
        finally:
            add(name, time.perf_counter() - w, time.process_time() - c)
    setattr(owner, leaf, wrapper)
w, c = time.perf_counter(), time.process_time()
import numpy
add("import numpy", time.perf_counter() - w, time.process_time() - c)
w, c = time.perf_counter(), time.process_time()
import nvmg_warp.cli as cli
add("import nvmg_warp.cli", time.perf_counter() - w, time.process_time() - c)
w, c = time.perf_counter(), time.process_time()
import torch
add("import torch", time.perf_counter() - w, time.process_time() - c)
w, c = time.perf_counter(), time.process_time()
import warp, mujoco, scipy.ndimage, scipy.spatial
add("import warp, mujoco, scipy", time.perf_counter() - w, time.process_time() - c)
for mod, attr, name in [
        ("nvmg_warp.generate", "_load_full", "model load"),
        ("nvmg_warp.generate", "generate_voxels", "sampling (generate_voxels)"),
        ("nvmg_warp.generate", "is_plausible", "  of which plausibility"),
        ("nvmg_warp.generate", "save_preview", "grid preview png"),
        ("nvmg_warp._warp", "init_warp", "warp init"),
        ("nvmg_warp.pipeline", "voxels_to_tets", "template (voxels_to_tets)"),
        ("nvmg_warp.pipeline", "fit_tet_budget", "tet budget search"),
        ("nvmg_warp.neural_closest", "NeuralClosestPoint.__init__", "closest: load + encode"),
        ("nvmg_warp.neural_closest", "NeuralClosestPoint.offsets", "closest: decode (network)"),
        ("nvmg_warp.pipeline", "mesh_source", "meshing (mesh_source)"),
        ("nvmg_warp.pipeline", "prepare_sim_mesh", "prepare_sim_mesh"),
        ("nvmg_warp.pipeline", "sim_quality", "sim_quality"),
        ("nvmg_warp.export.mujoco_check", "compile_check", "MuJoCo check"),
        ("nvmg_warp.pipeline", "generate_sim_body", "generate_sim_body (all)"),
        ("nvmg_warp.export.preview", "render_preview", "body preview png"),
        ("nvmg_warp.sim", "SimBody.save", "write sim files (all)"),
]:
    try:
        timed(mod, attr, name)
    except (ImportError, AttributeError) as e:
        print(f"stage {name}: not timed ({e})", file=sys.stderr)
try:
    rc = cli.main(sys.argv[1:])
finally:
    add("total in process", time.perf_counter() - T0w, time.process_time() - T0c)
    with open(os.environ["NVMG_GEN_STAGES"], "w") as fh:
        json.dump({"stages": {k: {"wall_s": v[0], "cpu_s": v[1], "calls": v[2]} for k, v in stages.items()},
                   "package": os.path.dirname(cli.__file__), "torch_threads": torch.get_num_threads(),
                   "env": {k: os.environ.get(k)
                           for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "OPENBLAS_NUM_THREADS")}},
                  fh)
sys.exit(rc)
"""


def run_one(cat: str, seed: int, extra: list[str], *, nice: int, threads: int | None, stages: bool) -> dict:
    with tempfile.TemporaryDirectory(prefix="gen_speed_") as tmp:
        out = Path(tmp) / "out"
        args = ["generate", "--category", cat, "-n", "1", "--seed", str(seed), "-o", str(out), "--for-sim",
                "--quiet", "--json", *extra]
        env = dict(os.environ)
        if threads is not None:
            env["OMP_NUM_THREADS"] = str(threads)
        stage_file = Path(tmp) / "stages.json"
        if stages:
            env["NVMG_GEN_STAGES"] = str(stage_file)
            cmd = [sys.executable, "-c", _WRAPPER, *args]
        else:
            cmd = [sys.executable, "-m", "nvmg_warp.cli", *args]
        if nice:
            cmd = ["nice", "-n", str(nice), *cmd]
        load0 = os.getloadavg()[0]
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        stdout, stderr = proc.communicate()
        wall = time.perf_counter() - t
        # the CPU time of the child is read by run_with_rusage (RUSAGE_CHILDREN of the forked runner)
        load1 = os.getloadavg()[0]
        if proc.returncode != 0:
            raise RuntimeError(f"{cat}: exit {proc.returncode}\n{stderr[-3000:]}")
        summary = json.loads(stdout)
        shape = summary["categories"][cat]["shapes"][0]
        q = json.loads(Path(shape["files"]["quality"]).read_text())
        row = {"category": cat, "seed": seed, "wall_s": wall, "load_before": load0, "load_after": load1,
               "tets": shape["tet_count"], "filled_voxels": shape["filled_voxels"],
               "sampling_s": summary["categories"][cat]["sampling_s_per_shape"],
               "body_timings": q.get("sim", {}).get("meta", {}).get("timings"),
               "mj_step_ms": (q.get("sim", {}).get("meta", {}).get("compile_check") or {}).get("time_per_step_ms"),
               "chamfer": q.get("chamfer"), "self_intersections": q.get("self_intersections"),
               "inverted_tets": q.get("inverted_tets"), "closest": q.get("sim", {}).get("meta", {}).get("closest"),
               "command": " ".join(["nvmg-warp", *args[:6], "-o D", *args[8:]])}
        if stages:
            info = json.loads(stage_file.read_text())
            row["stages"] = info.pop("stages")
            row.update(info)
        return row


def run_with_rusage(cat, seed, extra, **kw) -> dict:
    """``run_one`` in a forked child so that os.wait4 gives the CPU time of the whole subtree."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        try:
            row = run_one(cat, seed, extra, **kw)
            # the grandchild's CPU time, from this child's view of its reaped children
            import resource

            ru = resource.getrusage(resource.RUSAGE_CHILDREN)
            row["cpu_s"] = ru.ru_utime + ru.ru_stime
            row["user_s"], row["sys_s"] = ru.ru_utime, ru.ru_stime
            data = json.dumps(row).encode()
        except Exception as e:  # noqa: BLE001 - reported to the parent
            data = json.dumps({"category": cat, "error": str(e)}).encode()
        os.write(w, data)
        os._exit(0)
    os.close(w)
    chunks = []
    while True:
        b = os.read(r, 1 << 16)
        if not b:
            break
        chunks.append(b)
    os.wait4(pid, 0)
    return json.loads(b"".join(chunks))


def compare_settings(classes, n: int, seed: int, threads: int, kinds: tuple[str, str], apply, progress=None) -> dict:
    """Grids sampled under two settings of the shipped UNet, at batch 1: differing voxels, plausibility, CPU-s a shape.

    ``apply(model, kind)`` puts the model into setting ``kind`` (one of ``kinds``) before its grids are drawn;
    the model is left in the second setting.
    """
    import torch

    from nvmg_warp import generate as G

    torch.set_num_threads(threads)
    model = G._load_full(str(G.default_weights_path()), "cpu")[0]
    a, b = kinds
    out = {}
    for cat in classes:
        grids, cpu = {}, {}
        for kind in kinds:
            apply(model, kind)
            c = time.process_time()
            grids[kind] = G.generate_voxels(cat, n, seed=seed, batch_size=1, redraw=False, clean=False)
            cpu[kind] = (time.process_time() - c) / n
        diff = (grids[a] != grids[b]).reshape(n, -1).sum(1)
        out[cat] = {"n": n, "differing_voxels": diff.tolist(), "identical": int((diff == 0).sum()),
                    **{f"plausible_{k}": int(sum(G.is_plausible(g) for g in grids[k])) for k in kinds},
                    **{f"cpu_s_per_shape_{k}": cpu[k] for k in kinds}, "load_after": os.getloadavg()[0]}
        print(f"{cat}: {out[cat]['identical']}/{n} identical, plausible {out[cat][f'plausible_{a}']} / "
              f"{out[cat][f'plausible_{b}']}, CPU-s a shape {cpu[a]:.2f} -> {cpu[b]:.2f}, "
              f"load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)
        if progress is not None:
            progress(out)
    return out


def onednn_check(classes, n: int, seed: int, threads: int, progress=None) -> dict:
    """torch's own convolutions vs oneDNN's (:func:`~nvmg_warp.networks.unet3d.prefer_onednn_convs`)."""
    import torch

    from nvmg_warp import generate as G

    model = G._load_full(str(G.default_weights_path()), "cpu")[0]
    patched = {m: m.__dict__["forward"] for m in model.modules()
               if isinstance(m, torch.nn.Conv3d) and "forward" in m.__dict__}

    def apply(_model, kind):
        for m, f in patched.items():
            if kind == "onednn":
                m.forward = f
            else:
                m.__dict__.pop("forward", None)

    return compare_settings(classes, n, seed, threads, ("torch", "onednn"), apply, progress)


def layout_check(classes, n: int, seed: int, threads: int, progress=None) -> dict:
    """The UNet's weights in torch's default layout vs ``channels_last_3d`` (oneDNN convolutions both)."""
    import torch

    def apply(model, kind):
        model.to(memory_format=torch.channels_last_3d if kind == "channels_last" else torch.contiguous_format)

    return compare_settings(classes, n, seed, threads, ("contiguous", "channels_last"), apply, progress)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--classes", default=",".join(CLASSES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--nice", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--stages", action="store_true")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--extra", default="", help="extra flags of generate, one string")
    ap.add_argument("--out", default=None)
    ap.add_argument("--onednn-check", type=int, default=0, metavar="N")
    ap.add_argument("--layout-check", type=int, default=0, metavar="N",
                    help="N grids per class with the UNet in the default vs channels_last_3d layout")
    a = ap.parse_args(argv)
    if a.onednn_check or a.layout_check:
        res = {"n": a.onednn_check, "seed": a.seed, "threads": a.threads or 1, "batch_size": 1,
               "time": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}

        def save(classes):  # after each class, so a cut-short run keeps what it measured
            res["classes"] = classes
            if a.out:
                Path(a.out).write_text(json.dumps(res, indent=1))

        if a.layout_check:
            res["n"] = a.layout_check
            layout_check(a.classes.split(","), a.layout_check, a.seed, a.threads or 1, progress=save)
        else:
            onednn_check(a.classes.split(","), a.onednn_check, a.seed, a.threads or 1, progress=save)
        return 0
    rows = []
    for _ in range(a.repeat):
        for cat in a.classes.split(","):
            row = run_with_rusage(cat, a.seed, a.extra.split(), nice=a.nice, threads=a.threads, stages=a.stages)
            rows.append(row)
            if "error" in row:
                print(f"{cat}: ERROR {row['error']}", file=sys.stderr)
                continue
            print(f"{cat:9s} wall {row['wall_s']:6.1f} s  cpu {row['cpu_s']:6.1f} s  tets {row['tets']:6d}  "
                  f"sampling {row['sampling_s']:5.1f} s  mj {row['mj_step_ms'] or 0:5.1f} ms/step  "
                  f"load {row['load_before']:.1f}->{row['load_after']:.1f}", file=sys.stderr, flush=True)
            if a.stages:
                print(f"    package {row['package']}, torch threads {row['torch_threads']}, {row['env']}, "
                      f"closest {row['closest']}", file=sys.stderr)
                for k, v in row["stages"].items():
                    print(f"    {k:34s} wall {v['wall_s']:6.2f}  cpu {v['cpu_s']:6.2f}  x{v['calls']}", file=sys.stderr)
    result = {"argv": sys.argv[1:], "threads": a.threads, "nice": a.nice, "extra": a.extra,
              "cpu_count": os.cpu_count(), "time": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
              "rows": rows}
    if a.out:
        Path(a.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

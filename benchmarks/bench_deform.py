"""Deformation benchmark: Warp kernels vs a torch-autograd implementation of the same energy (CPU or CUDA).

Prints one table: per resolution (filled ball in an r^3 grid, Kuhn template, BVH closest points to an
icosphere), the time of one energy+gradient evaluation and of the full deformation (``--steps``,
default 80), for Warp and for torch autograd.  Where ``--max-steps-at`` limits the steps actually run
at a resolution, the full time is extrapolated linearly from the measured steps (marked ``*``); what
``deform()`` pays once (its final float64 check) is not scaled.

    /work/venv/bin/python benchmarks/bench_deform.py [--res 32 64 128] [--device cpu] [--threads 2]
    python benchmarks/bench_deform.py --device cuda:0 --max-steps-at ""      # GPU: Warp CUDA vs torch CUDA

On CUDA it also prints a memory-traffic floor per step: every array that a step's kernels read or write,
counted once per launch (recorded by wrapping ``wp.launch`` during one step; BVH traversal and cache
re-reads of gathered vertices not counted), divided by the card's peak DRAM bandwidth.  Real kernels
gather vertices through the tet/edge indices, so this floor is optimistic: it says how far the step is
from streaming its data once, not what a perfect kernel would reach.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nvmg_warp.closest import SurfaceClosestPoint  # noqa: E402
from nvmg_warp.config import DeformConfig  # noqa: E402
from nvmg_warp.optim import DeformProblem, adjacent_face_pairs, deform, face_edges, neighbor_csr, unique_edges  # noqa: E402
from tests.reference.grid import ball_occupancy, icosphere, kuhn_template  # noqa: E402


# ------------------------------------------------------------------------------------------ torch
class TorchEnergy:
    """The same energy as :class:`nvmg_warp.optim.DeformProblem`, in torch (autograd gradients)."""

    def __init__(self, prob: DeformProblem, tets, faces, svert, cfg: DeformConfig, device: str = "cpu"):
        import torch

        self.torch = torch
        self.cfg = cfg
        self.dev = torch.device("cuda" if str(device).startswith("cuda") else "cpu")
        t = torch.as_tensor(np.asarray(tets, dtype=np.int64))
        self.tets = t
        V = prob.vertex_count
        e = unique_edges(np.asarray(tets, dtype=np.int64))
        self.edges = torch.as_tensor(e)
        self.s = torch.as_tensor(np.asarray(svert, dtype=np.int64))
        self.faces = torch.as_tensor(np.asarray(faces, dtype=np.int64))
        self.pairs = torch.as_tensor(adjacent_face_pairs(np.asarray(faces)))
        self.lap_v = self._mean_matrix(*neighbor_csr(e, np.arange(V), V), V, V)
        off_s, nb_s = neighbor_csr(face_edges(np.asarray(faces, dtype=np.int64)), np.asarray(svert), V)
        self.lap_s = self._mean_matrix(off_s, nb_s, len(svert), V)
        self.v0 = cfg.barrier_v0_ratio
        x0 = torch.as_tensor(prob.x.numpy().astype(np.float64))  # the template = rest shape of the distortion
        self.dm_inv = torch.linalg.inv(self._edge_matrix(x0)).to(torch.float32)
        d = self.dev
        self.tets, self.edges, self.s, self.faces, self.pairs = (
            a.to(d) for a in (self.tets, self.edges, self.s, self.faces, self.pairs))
        self.lap_v = tuple(a.to(d) if hasattr(a, "to") else a for a in self.lap_v)
        self.lap_s = tuple(a.to(d) if hasattr(a, "to") else a for a in self.lap_s)
        self.dm_inv = self.dm_inv.to(d)

    def _edge_matrix(self, x):
        """``D = [b - a, c - a, d - a]`` (edges as columns), shape (T, 3, 3)."""
        t = self.tets
        a = x[t[:, 0]]
        return self.torch.stack([x[t[:, 1]] - a, x[t[:, 2]] - a, x[t[:, 3]] - a], dim=2)

    def _mean_matrix(self, off, nb, rows, cols):
        """(row_of_nnz, neighbor, 1/count per row) for a gather + index_add neighbour mean."""
        torch = self.torch
        cnt = np.diff(off).astype(np.int64)
        row_of = torch.as_tensor(np.repeat(np.arange(rows), cnt))
        inv = torch.as_tensor((1.0 / np.maximum(cnt, 1)).astype(np.float32))[:, None]
        return rows, row_of, torch.as_tensor(nb.astype(np.int64)), inv

    def _mean(self, lap, x):
        rows, row_of, nb, inv = lap
        return self.torch.zeros((rows, 3), dtype=x.dtype, device=x.device).index_add_(0, row_of, x[nb]) * inv

    #: term groups, as the Warp side launches them (edge + volume Laplacian, barrier + distortion fused)
    GROUPS = ("projection", "edge + volume Laplacian", "surface Laplacian", "normal", "barrier + distortion")

    def group(self, name, x, targets, noise, k):
        """Energy of one term group (torch scalar)."""
        torch = self.torch
        c = self.cfg
        if name == "projection":
            r = x[self.s] - targets + k * noise
            return c.weight_projection * (torch.sqrt((r * r).sum(1) + c.projection_eps**2) - c.projection_eps).sum()
        if name == "edge + volume Laplacian":
            d = x[self.edges[:, 0]] - x[self.edges[:, 1]]
            rv = self._mean(self.lap_v, x) - x
            return c.weight_edge * (d * d).sum() + c.weight_laplacian * c.laplacian_alpha * (rv * rv).sum()
        if name == "surface Laplacian":
            rs = self._mean(self.lap_s, x) - x[self.s]
            return c.weight_laplacian * c.laplacian_beta * (rs * rs).sum()
        if name == "normal":
            f = self.faces
            m = torch.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]], dim=1)
            n = m / m.norm(dim=1, keepdim=True).clamp_min(1e-30)
            return c.weight_normal * (1 - (n[self.pairs[:, 0]] * n[self.pairs[:, 1]]).sum(1)).sum()
        a = x[self.tets[:, 0]]
        det = ((x[self.tets[:, 1]] - a) * torch.cross(x[self.tets[:, 2]] - a, x[self.tets[:, 3]] - a, dim=1)).sum(1)
        dd = det[det < self.v0]
        e = c.weight_orientation * (-(dd - self.v0) ** 2 * torch.log(dd / self.v0)).sum()
        if c.weight_distortion > 0:
            F = self._edge_matrix(x) @ self.dm_inv
            j = torch.linalg.det(F)
            e = e + c.weight_distortion * ((F * F).sum((1, 2)) / (3.0 * j.pow(2.0 / 3.0)) - 1.0).sum()
        return e

    def __call__(self, x, targets, noise, k):
        return sum(self.group(g, x, targets, noise, k) for g in self.GROUPS)

    def step_bound(self, x, p, keep, alpha_max=1.0):
        """Vectorised version of the Warp flip-free bound (same concave lower bound + bisection)."""
        torch = self.torch
        t = self.tets
        a, pa = x[t[:, 0]], p[t[:, 0]]
        e1, e2, e3 = (x[t[:, i]] - a for i in (1, 2, 3))
        f1, f2, f3 = (p[t[:, i]] - pa for i in (1, 2, 3))

        def dot(u, v):
            return (u * v).sum(1)

        cr = torch.cross
        c0 = dot(e1, cr(e2, e3, dim=1))
        c1 = dot(f1, cr(e2, e3, dim=1)) + dot(e1, cr(f2, e3, dim=1)) + dot(e1, cr(e2, f3, dim=1))
        c2 = (dot(e1, cr(f2, f3, dim=1)) + dot(f1, cr(e2, f3, dim=1)) + dot(f1, cr(f2, e3, dim=1))).abs()
        c3 = dot(f1, cr(f2, f3, dim=1)).abs()
        tgt = keep * c0

        def g(s):
            return c0 + c1 * s - c2 * s * s - c3 * s * s * s

        bad = g(torch.full_like(c0, alpha_max)) < tgt
        if not bool(bad.any()):
            return alpha_max
        c0, c1, c2, c3, tgt = c0[bad], c1[bad], c2[bad], c3[bad], tgt[bad]
        lo, hi = torch.zeros_like(c0), torch.full_like(c0, alpha_max)
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            ok = g(mid) >= tgt
            lo = torch.where(ok, mid, lo)
            hi = torch.where(ok, hi, mid)
        return float(lo.min())


def torch_deform(prob: DeformProblem, te: TorchEnergy, cp, cfg: DeformConfig, steps: int, seed=0):
    """Adam + the same flip-free bound, energy/gradient by torch autograd; returns seconds."""
    torch = te.torch
    gen = torch.Generator(device=te.dev).manual_seed(seed)
    dev = te.dev
    x = torch.tensor(prob.x.numpy().copy(), requires_grad=True, device=dev)
    opt_m = torch.zeros_like(x)
    opt_v = torch.zeros_like(x)
    S = len(prob.surface_vertices_np)
    s_idx = te.s
    t0 = time.perf_counter()
    c0 = time.process_time()
    for step in range(steps):
        xs = prob.to_world(x.detach()[s_idx].cpu().numpy())
        h = torch.as_tensor(prob.to_local(cp(xs)).astype(np.float32), device=dev)
        k = cfg.noise_scale(step) * prob.extent
        n = torch.randn((S, 3), generator=gen, device=dev)
        x.grad = None
        e = te(x, h, n, k)
        e.backward()
        with torch.no_grad():
            g = x.grad
            b1, b2 = 0.9, 0.999
            opt_m.mul_(b1).add_((1 - b1) * g)
            opt_v.mul_(b2).add_((1 - b2) * g * g)
            lr = cfg.learning_rate_at(step)
            d = -lr * (opt_m / (1 - b1 ** (step + 1))) / ((opt_v / (1 - b2 ** (step + 1))).sqrt() + 1e-8)
            alpha = te.step_bound(x, d, cfg.keep_fraction)
            x.add_(alpha * d)
    if dev.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0, time.process_time() - c0


def warp_group_launcher(prob: DeformProblem, name: str):
    """One term group of :meth:`DeformProblem.evaluate` (gradient on), as a callable, for per-term timing."""
    from nvmg_warp.kernels import distortion, projection, smoothness

    c, x, g, e = prob.config, prob.x, prob.grad, prob.e
    if name == "projection":
        return lambda: projection.launch_projection_energy_grad(x, prob.surface_vertices, prob.targets, prob.noise,
                                                                prob.noise_k, c.projection_eps,
                                                                prob.weight_projection, e["projection"], g)
    if name == "edge + volume Laplacian":
        return lambda: smoothness.launch_laplacian_edge_energy_grad(
            x, prob.off_v, prob.nb_v, c.weight_laplacian * c.laplacian_alpha, c.weight_edge,
            e["laplacian_volume"], e["edge_rows"], g)
    if name == "surface Laplacian":
        return lambda: smoothness.launch_laplacian_energy_grad(x, prob.rows_s, prob.off_s, prob.nb_s,
                                                               c.weight_laplacian * c.laplacian_beta,
                                                               e["laplacian_surface"], g)
    if name == "normal":
        return lambda: smoothness.launch_normal_energy_grad(x, prob.faces, prob.pairs, c.weight_normal, e["normal"], g)
    return lambda: distortion.launch_tet_barrier_distortion_energy_grad(
        x, prob.tets, prob.rest_inverse, prob.v0, c.weight_orientation, c.weight_distortion,
        e["orientation"], e["distortion"], g)


class LaunchTraffic:
    """Context manager wrapping ``wp.launch``: bytes of every array argument, summed over the launches."""

    def __init__(self, wp):
        self.wp, self.bytes, self.launches = wp, 0, 0

    def __enter__(self):
        wp = self.wp
        self._orig = wp.launch

        def launch(kernel, dim, inputs=(), outputs=(), *a, **kw):
            for arg in list(inputs) + list(outputs):
                if isinstance(arg, wp.array):
                    self.bytes += arg.size * wp.types.type_size_in_bytes(arg.dtype)
            self.launches += 1
            return self._orig(kernel, dim, inputs, outputs, *a, **kw)

        wp.launch = launch
        return self

    def __exit__(self, *exc):
        self.wp.launch = self._orig


def peak_bandwidth(device: str) -> tuple[str, float]:
    """(card name, peak DRAM bandwidth [B/s]) from the vendor data sheets; NaN when unknown."""
    import torch

    if not str(device).startswith("cuda") or not torch.cuda.is_available():
        return "cpu", float("nan")
    name = torch.cuda.get_device_name(torch.device(device))
    for key, bw in (("H200", 4.8e12), ("H100 PCIe", 2.0e12), ("H100 NVL", 3.9e12), ("H100", 3.35e12),
                    ("A100", 2.0e12)):
        if key in name:
            return name, bw
    return name, float("nan")


def timed(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--res", type=int, nargs="+", default=[32, 64, 128])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--max-steps-at", type=str, default="64:20,128:4",
                    help="res:steps pairs; the full-run time is extrapolated from this many steps")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--no-torch", action="store_true")
    ap.add_argument("--warp-threads", type=int, default=None,
                    help="deform(threads=) of the Warp CPU loop (default: deform's own choice, 2 on >= 2 cores)")
    args = ap.parse_args(argv)
    import torch
    import warp as wp

    torch.set_num_threads(args.threads)
    wp.config.log_level = 30  # warnings only
    wp.init()
    limits = {int(a): int(b) for a, b in (p.split(":") for p in args.max_steps_at.split(",") if p)}
    cfg = DeformConfig(steps=args.steps)
    rows = []
    for r in args.res:
        occ = ball_occupancy(r, 0.45)
        tpl = kuhn_template(occ, origin=(-r / 2,) * 3, pitch=1.0)
        v, f = icosphere(5, radius=0.45 * r)
        cp = SurfaceClosestPoint(v, f, device=args.device)
        prob = DeformProblem(tpl.mesh.points, tpl.mesh.tets, tpl.surface_faces, tpl.surface_vertices, 1.0, cfg,
                             args.device)
        c_setup = time.process_time()  # a second, warm setup: the CPU of deform()'s own, taken off its total below
        DeformProblem(tpl.mesh.points, tpl.mesh.tets, tpl.surface_faces, tpl.surface_vertices, 1.0, cfg, args.device)
        c_setup = time.process_time() - c_setup
        S = len(tpl.surface_vertices)
        prob.set_targets(cp(prob.surface_points_world()))
        prob.set_noise(np.random.default_rng(0).standard_normal((S, 3)), 0.1)
        prob.evaluate(prob.x, grad=True)
        wp.synchronize()

        def warp_eval():
            prob.evaluate(prob.x, grad=True)
            wp.synchronize()

        t_w_eval = timed(warp_eval)
        n_steps = min(args.steps, limits.get(r, args.steps))
        kw = {} if args.warp_threads is None else {"threads": args.warp_threads}
        deform(tpl, cp, config=cfg.replace(steps=2, snap_final=False), device=args.device, **kw)  # compile/warm
        with LaunchTraffic(wp) as traffic:
            deform(tpl, cp, config=cfg.replace(steps=1, snap_final=False), device=args.device, **kw)
        wp.synchronize()
        t = time.perf_counter()
        c = time.process_time()
        res = deform(tpl, cp, config=cfg.replace(steps=n_steps, snap_final=False), device=args.device, **kw)
        wp.synchronize()
        c_all = time.process_time() - c
        # the loop scales with the steps; setup, snap and the final float64 check are paid once
        once = time.perf_counter() - t - res.setup_seconds - res.loop_seconds
        t_w_full = res.loop_seconds * args.steps / n_steps + once
        c_w_full = max(c_all - c_setup - once, 0.0) * args.steps / n_steps + once
        row = dict(res=r, V=prob.vertex_count, T=prob.tet_count, S=S, w_eval=t_w_eval, w_full=t_w_full,
                   w_full_cpu=c_w_full, setup_cpu=c_setup, w_full_with_setup=res.setup_seconds + t_w_full,
                   extrap=n_steps < args.steps, step_bytes=traffic.bytes, step_launches=traffic.launches,
                   setup=res.setup_seconds, loop=res.loop_seconds * args.steps / n_steps)
        if str(args.device).startswith("cuda"):  # Warp's pool high-water mark (all arrays of this process so far)
            row["warp_mem_high_mb"] = wp.get_mempool_used_mem_high(args.device) / 2**20
        if not args.no_torch:
            te = TorchEnergy(prob, tpl.mesh.tets, tpl.surface_faces, tpl.surface_vertices, cfg, args.device)
            x = torch.tensor(prob.x.numpy().copy(), requires_grad=True, device=te.dev)
            h = torch.as_tensor(prob.targets.numpy().copy(), device=te.dev)
            nz = torch.as_tensor(prob.noise.numpy().copy(), device=te.dev)
            e_t = te(x, h, nz, 0.1)
            e_w = sum(prob.evaluate(prob.x, grad=True).values())
            e_t.backward()
            gdiff = float((x.grad - torch.as_tensor(prob.grad.numpy(), device=te.dev)).abs().max() / x.grad.abs().max())
            row["energy_rel_diff"] = abs(float(e_t.detach()) - e_w) / abs(e_w)
            row["grad_rel_diff"] = gdiff

            def torch_eval():
                x.grad = None
                te(x, h, nz, 0.1).backward()
                if te.dev.type == "cuda":
                    torch.cuda.synchronize()

            row["t_eval"] = timed(torch_eval)
            row["terms"] = {}
            for name in TorchEnergy.GROUPS:
                launch = warp_group_launcher(prob, name)

                def w_term():
                    launch()
                    wp.synchronize()

                def t_term():
                    x.grad = None
                    te.group(name, x, h, nz, 0.1).backward()
                    if te.dev.type == "cuda":
                        torch.cuda.synchronize()

                row["terms"][name] = (timed(w_term), timed(t_term))
            tw, tc = torch_deform(prob, te, cp, cfg, n_steps)
            row["t_full"], row["t_full_cpu"] = tw * args.steps / n_steps, tc * args.steps / n_steps
        rows.append(row)
        print(_fmt_row(row), flush=True) if len(rows) == 1 else None
    print()
    if any("terms" in r for r in rows):
        print()
        print("per term group, energy + gradient (Warp launch | torch forward+backward):")
        print(f"{'res':>4} " + " ".join(f"{g:>30}" for g in TorchEnergy.GROUPS))
        for r in rows:
            if "terms" in r:
                cells = [f"{w * 1e3:8.2f} | {t * 1e3:8.2f} ms ({t / w:5.1f}x)" for w, t in
                         (r["terms"][g] for g in TorchEnergy.GROUPS)]
                print(f"{r['res']:>4} " + " ".join(f"{c:>30}" for c in cells))
    card, bw = peak_bandwidth(args.device)
    print(f"device={args.device} ({card}) steps={args.steps} torch_threads={args.threads} "
          f"warp_threads={args.warp_threads or 'auto'} (* = extrapolated from fewer steps)")
    hdr = f"{'res':>4} {'V':>8} {'T':>9} {'S':>7} | {'warp eval':>10} {'torch eval':>10} {'x':>5} | " \
          f"{'warp 80-step':>12} {'torch 80-step':>13} {'x':>5} | {'E/grad rel diff':>16}"
    print(hdr)
    print("-" * len(hdr))
    for row in rows:
        print(_fmt_row(row))
    print("(80-step columns: the whole deform() call after problem setup, i.e. the loop plus the final float64 "
          "det check; setup [s]: " + ", ".join(f"{r['res']}^3 {r['setup']:.2f}" for r in rows) + ")")
    print()
    print("CPU time (all threads, time.process_time) of the same runs (Warp: deform() less the CPU of its setup), "
          "and the whole Warp deform() with its setup:")
    print(f"{'res':>4} | {'warp deform CPU':>15} {'torch CPU':>10} {'x':>5} | {'setup CPU':>9} | "
          f"{'warp deform+setup wall':>22} {'x torch':>7}")
    for row in rows:
        wc, tc = row["w_full_cpu"], row.get("t_full_cpu", float("nan"))
        tw = row.get("t_full", float("nan"))
        print(f"{row['res']:>4} | {wc:>14.2f}s {tc:>9.2f}s {tc / wc:>5.1f} | {row['setup_cpu']:>8.2f}s | "
              f"{row['w_full_with_setup']:>21.2f}s {tw / row['w_full_with_setup']:>7.1f}")
    import json

    print("JSON " + json.dumps(rows))
    if bw == bw:  # known card: the memory-traffic floor of one step
        print()
        print(f"memory-traffic floor at {bw / 1e12:.2f} TB/s peak ({card}):")
        print(f"{'res':>4} {'launches/step':>13} {'MB/step':>9} {'floor/step':>11} {'measured/step':>14} "
              f"{'x floor':>8} {'Warp pool peak':>15}   (measured/step: the 80-step loop only)")
        for row in rows:
            floor = row["step_bytes"] / bw
            step = row["loop"] / args.steps
            print(f"{row['res']:>4} {row['step_launches']:>13} {row['step_bytes'] / 1e6:>9.1f} {floor * 1e3:>9.3f}ms "
                  f"{step * 1e3:>12.3f}ms {step / floor:>8.1f} {row.get('warp_mem_high_mb', float('nan')):>12.0f} MB")


def _fmt_row(row):
    star = "*" if row["extrap"] else " "
    te = row.get("t_eval", float("nan"))
    tf = row.get("t_full", float("nan"))
    return (f"{row['res']:>4} {row['V']:>8} {row['T']:>9} {row['S']:>7} | {row['w_eval'] * 1e3:>8.1f}ms "
            f"{te * 1e3:>8.1f}ms {te / row['w_eval']:>5.1f} | {row['w_full']:>10.2f}s{star} {tf:>11.2f}s{star} "
            f"{tf / row['w_full']:>5.1f} | {row.get('energy_rel_diff', float('nan')):.1e}/"
            f"{row.get('grad_rel_diff', float('nan')):.1e}")


if __name__ == "__main__":
    main()

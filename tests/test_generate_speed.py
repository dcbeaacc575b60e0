"""The CPU speed work of issue 14 goal 3: oneDNN convolutions in the sampler, the meshing-module prefetch."""

import importlib.util
import sys

import torch

from nvmg_warp.networks.unet3d import build_model, prefer_onednn_convs

CFG = {"arch": "unet", "resolution": 8, "class_count": 2, "base_channels": 8, "channel_mult": [1, 2]}


def _conv_kernels(fn) -> set[str]:
    """Names of the aten convolution kernels ``fn()`` runs."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return {e.key for e in prof.key_averages() if "conv" in e.key and e.key.startswith("aten::")}


def _random_unet():
    torch.manual_seed(0)
    m = build_model(CFG).eval()
    with torch.no_grad():
        for p in m.parameters():  # the zero-initialised output convs would make every output 0
            p.normal_(0.0, 0.2)
    return m


def test_onednn_convs_give_torch_outputs_without_the_slow_kernel():
    m = _random_unet()
    x = torch.randn(1, 1, 8, 8, 8, generator=torch.Generator().manual_seed(1))
    t, y = torch.tensor([300]), torch.tensor([1])
    with torch.no_grad():
        ref = m(x, t, y)
        assert "aten::slow_conv3d_forward" in _conv_kernels(lambda: m(x, t, y))  # what batch 1 gets from torch
    convs = sum(type(mod) is torch.nn.Conv3d for mod in m.modules())
    assert prefer_onednn_convs(m) == convs > 10
    assert prefer_onednn_convs(m) == 0  # already switched
    with torch.no_grad():
        out = m(x, t, y)
        kernels = _conv_kernels(lambda: m(x, t, y))
    assert "aten::slow_conv3d_forward" not in kernels and "aten::mkldnn_convolution" in kernels, kernels
    assert ref.abs().max() > 1.0  # a real signal, not zeros
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)


def test_onednn_convs_leave_training_to_torch():
    m = _random_unet().train()
    prefer_onednn_convs(m)
    x = torch.randn(2, 1, 8, 8, 8, generator=torch.Generator().manual_seed(2))
    loss = m(x, torch.tensor([10, 900]), torch.tensor([0, 1])).square().mean()
    loss.backward()  # mkldnn_convolution has no autograd here: a gradient needs torch's own path
    grads = [p.grad for p in m.parameters() if p.grad is not None]
    assert len(grads) == sum(1 for _ in m.parameters())
    assert all(torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_shipped_sampler_runs_onednn_and_samples_the_same_grid():
    """The CPU model of ``generate`` has its convolutions switched; a batch-1 grid matches torch's own convs."""
    from nvmg_warp import generate as G

    model = G._load_full(str(G.default_weights_path()), "cpu")[0]
    convs = [m for m in model.modules() if type(m) is torch.nn.Conv3d]
    assert convs and all("forward" in m.__dict__ for m in convs)
    kw = {"steps": 3, "seed": 3, "batch_size": 1, "redraw": False, "clean": False}
    onednn = G.generate_voxels("table", 1, **kw)
    saved = {m: m.__dict__.pop("forward") for m in convs}
    try:
        own = G.generate_voxels("table", 1, **kw)
    finally:
        for m, f in saved.items():
            m.forward = f
    assert own.sum() > 100
    # the same sums in another order: equal here; allow a few voxels at |x| ~ 1e-6 on another CPU
    assert int((own != onednn).sum()) <= 5


def test_prefetch_imports_in_the_background_and_swallows_failures(tmp_path, monkeypatch):
    from nvmg_warp.generate import SIM_MODULES, prefetch_modules

    (tmp_path / "nvmg_prefetch_probe.py").write_text("VALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "nvmg_prefetch_probe", raising=False)
    thread = prefetch_modules(["nvmg_prefetch_probe_missing", "nvmg_prefetch_probe"])
    assert thread.daemon
    thread.join(timeout=30)
    assert not thread.is_alive()
    assert sys.modules["nvmg_prefetch_probe"].VALUE == 42  # imported after the failing name
    missing = [name for name in SIM_MODULES if importlib.util.find_spec(name) is None]
    assert not missing, missing  # every module it prefetches for --for-sim exists



def test_prefetch_loads_the_sim_kernels_on_the_cpu_and_skips_a_cuda_caller():
    """generate --for-sim's prefetch thread loads (on a fresh install: compiles) the CPU kernels of the
    deformation and quality before the meshing needs them; for a CUDA caller it leaves them alone."""
    import warp as wp  # noqa: F401
    from warp._src.context import get_module

    from nvmg_warp.generate import SIM_KERNELS, prefetch_modules

    for name in SIM_KERNELS:
        importlib.import_module(name)
        get_module(name).unload()
    thread = prefetch_modules([], kernels=SIM_KERNELS, kernel_device="cuda:0")
    thread.join(timeout=120)
    assert all(not get_module(n).execs for n in SIM_KERNELS)  # a CUDA caller: nothing loaded for the CPU
    thread = prefetch_modules([], kernels=(*SIM_KERNELS, "nvmg_prefetch_no_such_kernels"), kernel_device="cpu")
    thread.join(timeout=600)
    assert not thread.is_alive()
    assert all(get_module(n).execs for n in SIM_KERNELS)

"""Voxel diffusion (networks/): schedule, forward process, loss, samplers, EMA. Tiny models, CPU."""

import numpy as np
import pytest
import torch

from nvmg_warp.networks.diffusion import GaussianDiffusion
from nvmg_warp.networks.ema import EMA
from nvmg_warp.networks.unet3d import build_model, timestep_embedding

TINY_UNET = {"arch": "unet", "resolution": 8, "class_count": 2, "base_channels": 4, "channel_mult": [1, 2],
             "attention": True}
TINY_PAPER = {"arch": "paper", "resolution": 8, "class_count": 2, "widths": [4, 4, 4, 8, 8, 4, 4, 4], "emb_dim": 8}


def _tiny(cfg=TINY_UNET, seed=0):
    torch.manual_seed(seed)
    return build_model(cfg).eval()


def test_schedule_is_paper_linear_beta():
    """T=1000 linear betas 1e-4..0.02; abar is the cumulative product of 1-beta."""
    d = GaussianDiffusion()
    assert d.timesteps == 1000
    np.testing.assert_allclose(d.betas[[0, -1]].numpy(), [1e-4, 0.02], rtol=1e-12)
    np.testing.assert_allclose(d.alphas_cumprod.numpy(), np.cumprod(1 - np.linspace(1e-4, 0.02, 1000)), rtol=1e-10)
    assert 0 < d.alphas_cumprod[-1] < 1e-4  # x_T is (almost) pure noise


@pytest.mark.parametrize("t", [0, 250, 999])
def test_q_sample_matches_closed_form_moments(t):
    """q(x_t|x_0) = N(sqrt(abar_t) x0, (1-abar_t) I): sample mean/variance over many draws."""
    d = GaussianDiffusion()
    gen = torch.Generator().manual_seed(t)
    x0 = torch.tensor([-1.0, 1.0, 0.3]).repeat(200_000, 1)
    noise = torch.randn(x0.shape, generator=gen)
    xt = d.q_sample(x0, torch.full((x0.shape[0],), t), noise)
    abar = float(d.alphas_cumprod[t])
    se = (1 - abar) ** 0.5 / 200_000**0.5
    np.testing.assert_allclose(xt.mean(0).numpy(), abar**0.5 * np.array([-1.0, 1.0, 0.3]), atol=5 * se + 1e-6)
    np.testing.assert_allclose(xt.var(0).numpy(), np.full(3, 1 - abar), rtol=0.02, atol=1e-7)


def test_q_sample_equals_iterated_forward_steps():
    """The closed form agrees with composing q(x_t|x_{t-1}) step by step (in distribution: variance)."""
    d = GaussianDiffusion(timesteps=50)
    gen = torch.Generator().manual_seed(0)
    x = torch.ones(100_000)
    for t in range(50):
        x = (1 - d.betas[t]).sqrt().float() * x + d.betas[t].sqrt().float() * torch.randn(x.shape, generator=gen)
    abar = float(d.alphas_cumprod[-1])
    np.testing.assert_allclose(float(x.mean()), abar**0.5, atol=0.01)
    np.testing.assert_allclose(float(x.var()), 1 - abar, rtol=0.03)


def test_timestep_embedding_shape_dtype():
    e = timestep_embedding(torch.tensor([0, 5, 999]), 16)
    assert e.shape == (3, 16) and e.dtype == torch.float32
    assert not torch.allclose(e[0], e[1])


@pytest.mark.parametrize("cfg", [TINY_UNET, TINY_PAPER, dict(TINY_UNET, class_count=0)])
def test_denoiser_output_shape_and_dtype(cfg):
    """eps_phi(x_t, t, y) has the shape and dtype of x_t, for both architectures, with/without labels."""
    m = _tiny(cfg)
    x = torch.randn(3, 1, 8, 8, 8)
    y = torch.tensor([0, 1, 2]) if cfg["class_count"] else None
    out = m(x, torch.tensor([0, 10, 999]), y)
    assert out.shape == x.shape and out.dtype == torch.float32
    assert m(x, torch.tensor([0, 10, 999]), None).shape == x.shape  # "no class" also works


def _fixed_batch():
    g = np.indices((8, 8, 8)).transpose(1, 2, 3, 0)
    occ = np.stack([((g - 3.5) ** 2).sum(-1) < 9, (np.abs(g - 3.5) < 2).all(-1)] * 2)
    return torch.from_numpy(occ).float().mul(2).sub(1)[:, None], torch.tensor([0, 1, 0, 1])


def test_training_steps_reduce_loss_on_fixed_batch():
    """A few Adam steps on one fixed (x0, t, noise) batch lower L_ddpm (the model can fit it)."""
    d = GaussianDiffusion()
    model = _tiny().train()
    x0, y = _fixed_batch()
    gen = torch.Generator().manual_seed(0)
    t = torch.randint(0, 1000, (4,), generator=gen)
    noise = torch.randn(x0.shape, generator=gen)

    def loss_fn():
        return torch.nn.functional.mse_loss(model(d.q_sample(x0, t, noise), t, y), noise)

    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    with torch.no_grad():
        before = float(loss_fn())
    for _ in range(25):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = float(loss_fn())
    assert after < 0.7 * before, (before, after)


def test_loss_is_scalar_and_near_one_at_init():
    """With zero-initialised output layers eps_phi = 0, so L_ddpm starts at E[eps²] = 1."""
    d = GaussianDiffusion()
    x0, y = _fixed_batch()
    with torch.no_grad():
        loss = d.loss(_tiny(), x0, y, generator=torch.Generator().manual_seed(0))
    assert loss.shape == () and 0.8 < float(loss) < 1.2


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sampling_deterministic_per_seed(sampler):
    """Same seed -> identical samples; another seed -> different samples."""
    d = GaussianDiffusion(timesteps=1000)
    m = _tiny()
    y = torch.tensor([0, 1])

    def draw(seed):
        g = torch.Generator().manual_seed(seed)
        if sampler == "ddim":
            return d.ddim_sample(m, (2, 1, 8, 8, 8), steps=4, y=y, generator=g, class_count=2)
        small = GaussianDiffusion(timesteps=8)
        return small.ddpm_sample(m, (2, 1, 8, 8, 8), y=y, generator=g, class_count=2)

    a, b, c = draw(1), draw(1), draw(2)
    assert a.shape == (2, 1, 8, 8, 8) and a.dtype == torch.float32
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert (a - c).abs().max() > 1e-3
    assert a.abs().max() <= 1.0 + 1e-5  # clipped x0 keeps the final sample in range


def test_per_sample_generators_make_samples_batch_independent():
    """With one generator per sample, sample i does not depend on what else is in the batch."""
    d = GaussianDiffusion()
    m = _tiny()
    gens = lambda seeds: [torch.Generator().manual_seed(s) for s in seeds]  # noqa: E731
    both = d.ddim_sample(m, (2, 1, 8, 8, 8), steps=3, y=torch.tensor([0, 0]), generator=gens([5, 6]), class_count=2)
    one = d.ddim_sample(m, (1, 1, 8, 8, 8), steps=3, y=torch.tensor([0]), generator=gens([6]), class_count=2)
    torch.testing.assert_close(both[1:], one, rtol=1e-5, atol=1e-5)


def test_ddim_timesteps_and_guidance():
    d = GaussianDiffusion()
    ts = d.ddim_timesteps(50)
    assert len(ts) == 50 and ts[0] == 999 and ts[-1] == 0 and ts == sorted(ts, reverse=True)
    with pytest.raises(ValueError):
        d.ddim_timesteps(0)
    m = _tiny()
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    a = d.ddim_sample(m, (1, 1, 8, 8, 8), steps=2, y=torch.tensor([1]), generator=g(), class_count=2, guidance=3.0)
    assert a.shape == (1, 1, 8, 8, 8) and torch.isfinite(a).all()


def test_ema_tracks_weights():
    """EMA moves towards the live weights and equals them when the model stops changing."""
    m = _tiny()
    ema = EMA(m, decay=0.5)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(1.0)
    for _ in range(40):
        ema.update(m)
    for (n, p), (_, q) in zip(m.named_parameters(), ema.model.named_parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-5)
    assert ema.updates == 40


def _point_mass_denoiser(d: GaussianDiffusion, c: torch.Tensor):
    """The exact noise predictor for data that is the single grid ``c``: eps = (x_t - sqrt(abar) c) / sqrt(1-abar)."""

    def model(x, t, y=None):
        ab = d.alphas_cumprod[t].float().reshape(-1, *([1] * (x.dim() - 1)))
        return (x - ab.sqrt() * c) / (1 - ab).sqrt()

    return model


@pytest.mark.parametrize("steps", [1, 2, 10])
def test_dpm_solver_recovers_a_point_mass_and_is_deterministic(steps):
    """With the exact denoiser of one-grid data, DPM-Solver++(2M) lands on that grid at any step count."""
    d = GaussianDiffusion()
    c = torch.full((1, 1, 4, 4, 4), 0.5)
    c[0, 0, 0] = -0.7
    model = _point_mass_denoiser(d, c)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    x = d.dpm_sample(model, (2, 1, 4, 4, 4), steps=steps, generator=g())
    torch.testing.assert_close(x, c.expand(2, -1, -1, -1, -1), atol=1e-3, rtol=0)
    torch.testing.assert_close(x, d.dpm_sample(model, (2, 1, 4, 4, 4), steps=steps, generator=g()), atol=0, rtol=0)


def test_dpm_solver_second_order_beats_first_order_on_gaussian_data():
    """On N(mu, s²) data (closed-form denoiser) the 2M update reaches the ODE's end point closer than DDIM."""
    d = GaussianDiffusion()
    mu, s2 = 0.3, 0.25

    def model(x, t, y=None):  # E[eps | x_t] for x0 ~ N(mu, s2): eps = sqrt(1-ab) (x - sqrt(ab) mu) / (ab s2 + 1 - ab)
        ab = d.alphas_cumprod[t].float().reshape(-1, 1, 1, 1, 1)
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * s2 + 1 - ab)

    kw = {"generator": torch.Generator().manual_seed(0), "clip": False}
    ref = d.ddim_sample(model, (1, 1, 8, 8, 8), steps=1000, eta=0.0, **kw)
    kw["generator"] = torch.Generator().manual_seed(0)
    dpm = d.dpm_sample(model, (1, 1, 8, 8, 8), steps=8, **kw)
    kw["generator"] = torch.Generator().manual_seed(0)
    ddim = d.ddim_sample(model, (1, 1, 8, 8, 8), steps=8, eta=0.0, **kw)
    err_dpm, err_ddim = (dpm - ref).abs().max().item(), (ddim - ref).abs().max().item()
    assert err_dpm < 0.5 * err_ddim, (err_dpm, err_ddim)


def test_prior_start_has_the_data_marginal_mean():
    """start_noise with a prior: sqrt(abar_T) * mean + sqrt(1 - abar_T) * the centred plain draw."""
    d = GaussianDiffusion()
    mean = torch.full((2, 1, 4, 4, 4), -0.9)
    plain = d.start_noise((2, 1, 4, 4, 4), torch.Generator().manual_seed(1), "cpu")
    shifted = d.start_noise((2, 1, 4, 4, 4), torch.Generator().manual_seed(1), "cpu", mean)
    ab = float(d.alphas_cumprod[-1])
    centred = plain - plain.mean(dim=(1, 2, 3, 4), keepdim=True)
    torch.testing.assert_close(shifted, (1 - ab) ** 0.5 * centred + ab**0.5 * mean)
    # every start's mean is the prior's share exactly: the fill signal the model saw in training
    torch.testing.assert_close(shifted.mean(dim=(1, 2, 3, 4)), torch.full((2,), -0.9 * ab**0.5), atol=1e-6, rtol=0)


def test_generate_voxels_uses_the_checkpoint_prior_and_rejects_a_bad_one(tmp_path):
    """A checkpoint's prior_mean shifts the start noise (other grids than pure noise); a wrong shape is refused."""
    from nvmg_warp.errors import CheckpointError
    from nvmg_warp.generate import class_prior_mean, generate_voxels
    from nvmg_warp.networks.checkpoint import save_checkpoint

    cfg = dict(TINY_UNET, channel_mult=[1, 2])
    full = {"model": cfg, "diffusion": GaussianDiffusion().config(), "classes": ["a", "b"], "resolution": 8}
    m = _tiny(cfg)
    occ = np.zeros((4, 8, 8, 8), bool)
    occ[:2, 2:6, 2:6, 2:6] = True  # class a: a cube; class b: empty
    prior = torch.from_numpy(class_prior_mean(occ, np.array([0, 0, 1, 1]), 2))
    assert float(prior[0, 3, 3, 3]) == 1.0 and float(prior[1].max()) == -1.0
    with torch.no_grad():  # a model whose sample follows its start noise closely shows the shift
        m.out.bias.fill_(0.0)
    plain, with_prior = tmp_path / "plain.pt", tmp_path / "prior.pt"
    for path, extra in ((plain, {}), (with_prior, {"prior_mean": (prior * 60.0).half()})):
        save_checkpoint(path, config=full, model_state=m.state_dict(), step=1, extra=extra)
    kw = {"steps": 3, "sampler": "dpm", "redraw": False, "clean": False, "seed": 1}
    a = generate_voxels("a", 2, weights=plain, **kw)
    b = generate_voxels("a", 2, weights=with_prior, **kw)
    c = generate_voxels("a", 2, weights=with_prior, prior=False, **kw)
    assert a.shape == (2, 32, 32, 32)  # 8^3 model, repeated up to 32^3
    np.testing.assert_array_equal(a, c)  # prior=False ignores it
    assert b[:, 8:24, 8:24, 8:24].mean() > a[:, 8:24, 8:24, 8:24].mean()  # the cube's prior pulls voxels in
    bad = tmp_path / "bad.pt"
    save_checkpoint(bad, config=full, model_state=m.state_dict(), step=1, extra={"prior_mean": torch.zeros(2, 4, 4, 4)})
    with pytest.raises(CheckpointError, match="prior_mean"):
        generate_voxels("a", 1, weights=bad, **kw)


def test_redraws_get_new_noise():
    """Each redraw of a sample starts from new noise (torch's CPU generator keeps 32 bits of its seed: an
    attempt counter above bit 32 repeated the first draw), and the first draw keeps its old seed."""
    import torch

    from nvmg_warp.generate import sample_generator

    first = [torch.randn(8, generator=sample_generator(3, 7, k)) for k in range(8)]
    for a in range(8):
        for b in range(a):
            assert not torch.equal(first[a], first[b]), (a, b)
    old = torch.Generator().manual_seed(3 * 1_000_003 + 7)
    assert torch.equal(first[0], torch.randn(8, generator=old))
    assert not torch.equal(torch.randn(8, generator=sample_generator(3, 8, 1)), first[1])


def test_dpm_guidance_interval_guides_only_the_first_calls():
    """guidance_calls=k: the first k calls are guided (2 model calls each), the rest plain; k = steps is full
    guidance, k = 0 none, and a k out of range is refused."""
    d = GaussianDiffusion()
    m = _tiny()
    calls = []

    def net(x, t, y):  # a denoiser whose answer depends on the label (a fresh tiny UNet's barely does)
        calls.append(int(y[0]))
        return m(x, t, y) + 0.1 * y.float().view(-1, 1, 1, 1, 1)

    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    kw = {"y": torch.tensor([1]), "class_count": 2, "guidance": 3.0, "clip": False}

    def run(k=None, **extra):
        return d.dpm_sample(net, (1, 1, 8, 8, 8), steps=4, generator=g(), **dict(kw, **extra), guidance_calls=k)

    full, none = run(), run(guidance=1.0)
    torch.testing.assert_close(run(4), full)
    torch.testing.assert_close(run(0), none)
    calls.clear()
    part = run(2)
    assert calls == [1, 2, 1, 2, 1, 1]  # conditional + "no class" on the first two calls only
    assert not torch.allclose(part, full) and not torch.allclose(part, none)
    with pytest.raises(ValueError, match="guidance_calls"):
        run(5)

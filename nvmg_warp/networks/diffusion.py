"""Gaussian diffusion for occupancy grids (Ho et al. 2020; NVMG §3.1): schedule, loss, samplers.

Occupancy is encoded as ±1 (``x0 = 2*occ - 1``). The network predicts the noise ``eps``
(ε-parameterisation) and is trained with ``L_ddpm = E ||eps - eps_phi(sqrt(abar_t) x0 +
sqrt(1-abar_t) eps, t)||²``. Timesteps are 0-based here: index ``t`` in ``[0, T)`` is the paper's
step ``t+1``.

Samplers:

* :meth:`GaussianDiffusion.ddpm_sample`: ancestral sampling over all ``T`` steps, variance ``beta_t``
  (the paper's choice) or the posterior variance;
* :meth:`GaussianDiffusion.ddim_sample`: DDIM (Song et al. 2021) on an evenly spaced sub-sequence of
  ``steps`` timesteps; ``eta=0`` is deterministic given the initial noise;
* :meth:`GaussianDiffusion.dpm_sample`: DPM-Solver++(2M) (Lu et al. 2022), the second-order multistep
  solver of the probability-flow ODE in its data-prediction form (clipped ``x0``), deterministic,
  made for 10-20 network calls.

Every sampler takes an optional ``x_T``: the start noise (default a standard normal draw). With
``prior_mean`` (a per-class mean of the ±1 training grids) the start is ``sqrt(abar_T) prior_mean +
sqrt(1 - abar_T) noise``, the moment-matched marginal ``q(x_T)`` of the data: the linear schedule
keeps ``sqrt(abar_T) = 0.0064`` of the signal, and over 32³ voxels that is the size of the noise's
own mean, so a model trained on the data's ``x_T`` reads the mean of a pure-noise start as "filled"
or "half filled" (Lin et al. 2024, "Common diffusion noise schedules and sample steps are flawed").

All random draws come from a CPU ``torch.Generator`` and are moved to the model's device, so a seed
gives the same noise on every device. This module imports torch only.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

Denoiser = Callable[[torch.Tensor, torch.Tensor, "torch.Tensor | None"], torch.Tensor]


class GaussianDiffusion:
    """Linear-β DDPM schedule with its closed-form forward process and two reverse samplers.

    Args:
        timesteps: Number of diffusion steps ``T``.
        beta_start: ``beta_1``.
        beta_end: ``beta_T``.

    Attributes:
        betas, alphas, alphas_cumprod: Schedules, shape (T,), float64 (CPU).
    """

    def __init__(self, timesteps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02):
        if timesteps < 1:
            raise ValueError(f"timesteps must be >= 1, got {timesteps}")
        if not 0.0 < beta_start <= beta_end < 1.0:
            raise ValueError(f"need 0 < beta_start <= beta_end < 1, got {beta_start}, {beta_end}")
        self.timesteps = timesteps
        self.beta_start = beta_start
        self.beta_end = beta_end
        self.betas = torch.linspace(beta_start, beta_end, timesteps, dtype=torch.float64)
        self.alphas = 1.0 - self.betas
        self.alphas_cumprod = torch.cumprod(self.alphas, dim=0)
        prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])
        self.alphas_cumprod_prev = prev
        self.posterior_variance = self.betas * (1.0 - prev) / (1.0 - self.alphas_cumprod)

    def config(self) -> dict:
        """Plain-dict description (stored in checkpoints)."""
        return {"timesteps": self.timesteps, "beta_start": self.beta_start, "beta_end": self.beta_end}

    @staticmethod
    def _gather(values: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """``values[t]`` broadcast to ``like``'s rank, in ``like``'s dtype and device."""
        out = values.to(like.device)[t.to(like.device)].to(torch.float32)
        return out.reshape(-1, *([1] * (like.dim() - 1)))

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Draw ``x_t ~ q(x_t | x_0) = N(sqrt(abar_t) x0, (1 - abar_t) I)`` in closed form.

        Args:
            x0: Clean data, shape (batch, ...), float32.
            t: Timesteps in ``[0, T)``, shape (batch,), int64.
            noise: Standard normal noise, shape of ``x0``.

        Returns:
            Noisy data, shape of ``x0``, float32.
        """
        abar = self._gather(self.alphas_cumprod, t, x0)
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise

    def loss(
        self,
        model: nn.Module | Denoiser,
        x0: torch.Tensor,
        y: torch.Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The simple loss ``L_ddpm``: mean squared error of the predicted noise, t ~ U{0..T-1}.

        Args:
            model: Denoiser ``(x_t, t, y) -> eps``.
            x0: Clean data in ±1, shape (batch, 1, R, R, R), float32.
            y: Class labels, shape (batch,), int64, or None.
            generator: Optional generator for ``t`` and the noise (on ``x0``'s device).

        Returns:
            Scalar loss, float32.
        """
        b = x0.shape[0]
        t = torch.randint(0, self.timesteps, (b,), device=x0.device, generator=generator)
        noise = torch.randn(x0.shape, device=x0.device, generator=generator, dtype=x0.dtype)
        eps = model(self.q_sample(x0, t, noise), t, y)
        return F.mse_loss(eps.float(), noise)

    # ------------------------------------------------------------------ sampling helpers
    @staticmethod
    def _randn(shape, generator, device) -> torch.Tensor:
        """Standard normal draw on the CPU, moved to ``device``.

        ``generator`` may be one ``torch.Generator`` for the whole batch, or a list with one per sample
        (then sample ``i`` does not depend on the batch it is drawn in).
        """
        if isinstance(generator, (list, tuple)):
            if len(generator) != shape[0]:
                raise ValueError(f"got {len(generator)} generators for a batch of {shape[0]}")
            x = torch.stack([torch.randn(shape[1:], generator=g, dtype=torch.float32) for g in generator])
        else:
            x = torch.randn(shape, generator=generator, dtype=torch.float32)
        return x.to(device)

    def start_noise(self, shape, generator, device, prior_mean: torch.Tensor | None = None) -> torch.Tensor:
        """``x_T``: a standard normal draw, or ``sqrt(abar_T) prior_mean + sqrt(1-abar_T) (noise - mean(noise))``.

        Args:
            shape: (n, 1, R, R, R).
            generator: CPU generator, or one per sample.
            device: Device of the result.
            prior_mean: Mean of the ±1 data, broadcastable to ``shape`` (e.g. (n, 1, R, R, R) per
                sample's class), or None.

        Returns:
            float32 tensor of ``shape`` on ``device``.
        """
        x = self._randn(shape, generator, device)
        if prior_mean is None:
            return x
        # the noise's own mean is as large as the data's share of x_T's mean (and read the same way):
        # centred, the start's mean is the class's typical fill (measured: the one start noise in six that
        # gave a noise cube in every class had a mean of +1.6 sigma)
        x = x - x.mean(dim=tuple(range(1, x.dim())), keepdim=True)
        abar = float(self.alphas_cumprod[-1])
        return (1.0 - abar) ** 0.5 * x + abar**0.5 * prior_mean.to(device=x.device, dtype=x.dtype)

    @staticmethod
    def _eps(model, x, t_scalar: int, y, guidance: float, class_count: int) -> torch.Tensor:
        """Model noise prediction, with classifier-free guidance when ``guidance != 1``."""
        t = torch.full((x.shape[0],), t_scalar, device=x.device, dtype=torch.long)
        eps = model(x, t, y).float()
        if guidance != 1.0 and y is not None:
            null = torch.full_like(y, class_count)
            eps_u = model(x, t, null).float()
            eps = eps_u + guidance * (eps - eps_u)
        return eps

    def predict_x0(self, x_t: torch.Tensor, t: int, eps: torch.Tensor) -> torch.Tensor:
        """``x0 = (x_t - sqrt(1-abar_t) eps) / sqrt(abar_t)``, same shape as ``x_t``."""
        abar = float(self.alphas_cumprod[t])
        return (x_t - (1.0 - abar) ** 0.5 * eps) / abar**0.5

    @torch.no_grad()
    def ddpm_sample(
        self,
        model: nn.Module | Denoiser,
        shape: tuple[int, ...],
        *,
        y: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        device: str | torch.device = "cpu",
        variance: str = "beta",
        clip: bool = True,
        guidance: float = 1.0,
        class_count: int = 0,
        callback: Callable[[int, int], None] | None = None,
        prior_mean: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Ancestral sampling ``x_T -> x_0`` over all ``T`` steps.

        ``mu = 1/sqrt(alpha_t) (x_t - beta_t/sqrt(1-abar_t) eps)`` (paper eq. for ``mu_phi``); with
        ``clip`` the implied ``x0`` is clipped to [-1, 1] and ``mu`` is the posterior mean of that
        clipped ``x0`` (Ho et al.'s implementation), which keeps the chain inside the data range.

        Args:
            model: Denoiser ``(x_t, t, y) -> eps``.
            shape: Output shape, e.g. (n, 1, 32, 32, 32).
            y: Class labels, shape (n,), int64, or None.
            generator: CPU generator for every draw (determinism per seed), or one per sample.
            device: Device of the model.
            variance: ``"beta"`` (sigma² = beta_t, the paper) or ``"posterior"`` (beta tilde).
            clip: Clip the predicted ``x0`` to [-1, 1].
            guidance: Classifier-free guidance scale (1 = plain conditional).
            class_count: Number of classes (the "no class" label), for guidance.
            callback: Called as ``callback(step_done, step_total)``.
            prior_mean: Data mean for the start noise (see :meth:`start_noise`), or None.

        Returns:
            Samples, shape ``shape``, float32 on ``device``, roughly in [-1, 1].
        """
        if variance not in ("beta", "posterior"):
            raise ValueError(f"variance must be 'beta' or 'posterior', got {variance!r}")
        if y is not None:
            y = y.to(device)
        x = self.start_noise(shape, generator, device, prior_mean)
        total = self.timesteps
        for i, t in enumerate(reversed(range(total))):
            eps = self._eps(model, x, t, y, guidance, class_count)
            abar, abar_prev = float(self.alphas_cumprod[t]), float(self.alphas_cumprod_prev[t])
            beta, alpha = float(self.betas[t]), float(self.alphas[t])
            if clip:
                x0 = self.predict_x0(x, t, eps).clamp(-1.0, 1.0)
                c0 = abar_prev**0.5 * beta / (1 - abar)
                ct = alpha**0.5 * (1 - abar_prev) / (1 - abar)
                mean = c0 * x0 + ct * x
            else:
                mean = (x - beta / (1 - abar) ** 0.5 * eps) / alpha**0.5
            if t > 0:
                var = beta if variance == "beta" else float(self.posterior_variance[t])
                x = mean + var**0.5 * self._randn(shape, generator, device)
            else:
                x = mean
            if callback is not None:
                callback(i + 1, total)
        return x

    def ddim_timesteps(self, steps: int) -> list[int]:
        """Evenly spaced decreasing timesteps for DDIM, from ``T-1`` down to 0, length ``steps``."""
        if not 1 <= steps <= self.timesteps:
            raise ValueError(f"steps must be in [1, {self.timesteps}], got {steps}")
        ts = torch.linspace(0, self.timesteps - 1, steps, dtype=torch.float64).round().long().tolist()
        return sorted(set(ts), reverse=True)

    @torch.no_grad()
    def ddim_sample(
        self,
        model: nn.Module | Denoiser,
        shape: tuple[int, ...],
        *,
        steps: int = 50,
        eta: float = 0.0,
        y: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        device: str | torch.device = "cpu",
        clip: bool = True,
        guidance: float = 1.0,
        class_count: int = 0,
        callback: Callable[[int, int], None] | None = None,
        prior_mean: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """DDIM sampling on ``steps`` timesteps; deterministic given the initial noise when ``eta=0``.

        Args:
            model: Denoiser ``(x_t, t, y) -> eps``.
            shape: Output shape, e.g. (n, 1, 32, 32, 32).
            steps: Number of denoising steps (1..T).
            eta: 0 = deterministic DDIM, 1 = DDPM-like stochasticity.
            y: Class labels, shape (n,), int64, or None.
            generator: CPU generator for the draws, or one per sample.
            device: Device of the model.
            clip: Clip the predicted ``x0`` to [-1, 1].
            guidance: Classifier-free guidance scale (1 = plain conditional).
            class_count: Number of classes, for guidance.
            callback: Called as ``callback(step_done, step_total)``.
            prior_mean: Data mean for the start noise (see :meth:`start_noise`), or None.

        Returns:
            Samples, shape ``shape``, float32 on ``device``, in [-1, 1] when ``clip``.
        """
        if y is not None:
            y = y.to(device)
        ts = self.ddim_timesteps(steps)
        x = self.start_noise(shape, generator, device, prior_mean)
        for i, t in enumerate(ts):
            t_prev = ts[i + 1] if i + 1 < len(ts) else -1
            eps = self._eps(model, x, t, y, guidance, class_count)
            abar = float(self.alphas_cumprod[t])
            abar_prev = float(self.alphas_cumprod[t_prev]) if t_prev >= 0 else 1.0
            x0 = self.predict_x0(x, t, eps)
            if clip:
                x0 = x0.clamp(-1.0, 1.0)
                eps = (x - abar**0.5 * x0) / (1.0 - abar) ** 0.5
            sigma = eta * ((1 - abar_prev) / (1 - abar) * (1 - abar / abar_prev)) ** 0.5
            x = abar_prev**0.5 * x0 + max(1 - abar_prev - sigma**2, 0.0) ** 0.5 * eps
            if sigma > 0 and t_prev >= 0:
                x = x + sigma * self._randn(shape, generator, device)
            if callback is not None:
                callback(i + 1, len(ts))
        return x

    def dpm_timesteps(self, steps: int) -> list[int]:
        """Decreasing timesteps from ``T-1`` to 0, evenly spaced in ``lambda = log(alpha/sigma)``.

        Even spacing in t (DDIM's) makes the last ``lambda`` steps many times the first ones, and the
        second-order multistep update, whose step ratio ``r`` is then far from 1, lost to first order
        (measured on Gaussian data with its exact denoiser: max error 0.66 vs 0.38 for DDIM at 15 steps;
        0.048 even in log-SNR).
        """
        if not 1 <= steps <= self.timesteps:
            raise ValueError(f"steps must be in [1, {self.timesteps}], got {steps}")
        abar = self.alphas_cumprod
        lam = 0.5 * (torch.log(abar) - torch.log1p(-abar))  # increasing as t decreases
        want = torch.linspace(float(lam[-1]), float(lam[0]), steps, dtype=torch.float64)
        ts = [int(torch.argmin((lam - w).abs())) for w in want]
        return sorted(set(ts), reverse=True)

    @torch.no_grad()
    def dpm_sample(
        self,
        model: nn.Module | Denoiser,
        shape: tuple[int, ...],
        *,
        steps: int = 15,
        y: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        device: str | torch.device = "cpu",
        clip: bool = True,
        guidance: float = 1.0,
        class_count: int = 0,
        callback: Callable[[int, int], None] | None = None,
        prior_mean: torch.Tensor | None = None,
        guidance_calls: int | None = None,
    ) -> torch.Tensor:
        """DPM-Solver++(2M): ``steps`` network calls from ``t = T-1`` to the clean data, deterministic.

        With ``alpha_t = sqrt(abar_t)``, ``sigma_t = sqrt(1 - abar_t)``, ``lambda_t = log(alpha_t /
        sigma_t)``, ``h_i = lambda_{i+1} - lambda_i`` and ``D_i`` the (clipped) data prediction at
        step ``i``, each step is ``x_{i+1} = (sigma_{i+1}/sigma_i) x_i - alpha_{i+1} (e^{-h_i} - 1) D``
        with ``D = D_0`` on the first step (first order) and ``D = (1 + 1/(2 r_i)) D_i - D_{i-1} / (2
        r_i)``, ``r_i = h_{i-1}/h_i``, after it (second order, multistep: one call per step). The last
        call is at ``t = 0`` and returns its data prediction (the step to ``sigma = 0``).

        Args:
            model: Denoiser ``(x_t, t, y) -> eps``.
            shape: Output shape, e.g. (n, 1, 32, 32, 32).
            steps: Network calls (1..T); the timesteps are :meth:`dpm_timesteps` (even in log-SNR).
            y: Class labels, shape (n,), int64, or None.
            generator: CPU generator for the start noise, or one per sample.
            device: Device of the model.
            clip: Clip the data prediction to [-1, 1] (thresholding).
            guidance: Classifier-free guidance scale.
            class_count: Number of classes, for guidance.
            callback: Called as ``callback(step_done, step_total)``.
            prior_mean: Data mean for the start noise (see :meth:`start_noise`), or None.
            guidance_calls: Apply ``guidance`` on the first this many calls only (the noisiest steps, where
                the layout of the shape is decided), plain conditional after: ``steps + guidance_calls``
                network calls instead of ``2 * steps``. None: on every call.

        Returns:
            Samples, shape ``shape``, float32 on ``device``, in [-1, 1] when ``clip``.
        """
        if not 1 <= steps <= self.timesteps:
            raise ValueError(f"steps must be in [1, {self.timesteps}], got {steps}")
        if guidance_calls is not None and not 0 <= int(guidance_calls) <= steps:
            raise ValueError(f"guidance_calls must be in [0, steps={steps}], got {guidance_calls}")
        if y is not None:
            y = y.to(device)
        ts = self.dpm_timesteps(steps)  # T-1 ... 0, the last call at t = 0
        abar = self.alphas_cumprod
        alpha = [float(abar[t]) ** 0.5 for t in ts]
        sigma = [(1.0 - float(abar[t])) ** 0.5 for t in ts]
        lam = [math.log(a / s_) for a, s_ in zip(alpha, sigma)]
        x = self.start_noise(shape, generator, device, prior_mean)
        prev = None
        for i in range(len(ts)):
            g = guidance if guidance_calls is None or i < int(guidance_calls) else 1.0
            eps = self._eps(model, x, ts[i], y, g, class_count)
            d = (x - sigma[i] * eps) / alpha[i]
            if clip:
                d = d.clamp(-1.0, 1.0)
            if i == len(ts) - 1:  # to the clean data: sigma = 0, h = inf, the first-order step is x = D
                x = d
            else:
                h = lam[i + 1] - lam[i]
                dd = d
                if prev is not None:
                    r = (lam[i] - lam[i - 1]) / h
                    dd = (1.0 + 0.5 / r) * d - (0.5 / r) * prev
                x = (sigma[i + 1] / sigma[i]) * x - alpha[i + 1] * math.expm1(-h) * dd
            prev = d
            if callback is not None:
                callback(i + 1, len(ts))
        return x

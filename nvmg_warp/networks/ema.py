"""Exponential moving average of model weights (Polyak averaging), as used for DDPM sampling."""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    """Keeps ``shadow = decay * shadow + (1 - decay) * param`` after each :meth:`update`.

    Warm-up: the effective decay is ``min(decay, (1 + n) / (10 + n))`` after ``n`` updates, so early
    averages are not dominated by the random initialisation.

    Args:
        model: The trained model (its parameters and buffers are copied).
        decay: Target decay in [0, 1).
    """

    def __init__(self, model: nn.Module, decay: float = 0.999):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        self.decay = decay
        self.updates = 0
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Blend the current weights of ``model`` into the average."""
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        src = dict(model.named_parameters())
        names = [n for n, _ in self.model.named_parameters()]
        dst = [p for _, p in self.model.named_parameters()]
        torch._foreach_lerp_(dst, [src[n].detach() for n in names], 1.0 - d)
        src_b = dict(model.named_buffers())
        for name, b in self.model.named_buffers():
            b.copy_(src_b[name])

    def state_dict(self) -> dict:
        """Averaged weights (a model ``state_dict``)."""
        return self.model.state_dict()

    def load_state_dict(self, state: dict, updates: int = 0) -> None:
        """Restore averaged weights and the update count."""
        self.model.load_state_dict(state)
        self.updates = updates

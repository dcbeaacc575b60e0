"""ResNet-18 image encoder (He et al. 2016), written here and trained from scratch (paper §4.2).

The topology is ResNet-18's: a 7x7 stride-2 stem and a 3x3 stride-2 max-pool, then four stages of two
basic blocks (3x3 conv, BatchNorm, ReLU, 3x3 conv, BatchNorm, identity or 1x1-projection shortcut), the
last three stages starting with stride 2; 17 convolutions and the head make 18 layers. ``width`` is the
first stage's channel count (64 in the original, 11.2 M parameters); the stages have ``width * (1, 2,
4, 8)`` channels. The shipped image model uses ``width=32`` (2.8 M parameters) so its weights stay small.

Inputs: RGB images, shape (batch, 3, H, W), float32 in [0, 1] (H = W = 96 for the training renders; any
size >= 32 works). Outputs: the global-average-pooled feature (batch, 8 * width) and the last stage's
feature map as tokens (batch, (H/32) * (W/32), 8 * width). This module imports torch only.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

#: Per-channel mean and spread used to standardise [0, 1] inputs (of the training renders: white
#: background, mid-grey shapes).
PIXEL_MEAN = (0.85, 0.85, 0.85)
PIXEL_STD = (0.25, 0.25, 0.25)


class BasicBlock(nn.Module):
    """Two 3x3 convs with BatchNorm and a shortcut (1x1 conv + BN when the shape changes)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        nn.init.zeros_(self.bn2.weight)  # each block starts as the identity (Goyal et al. 2017)
        self.short = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.short = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Output, shape (batch, c_out, H/stride, W/stride)."""
        h = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(h)) + self.short(x))


class ResNet18(nn.Module):
    """ResNet-18 feature extractor (no classifier; see the module docstring).

    Args:
        width: Channels of the first stage (64 = the original network).
        in_channels: Image channels.

    Attributes:
        feature_dim: Size of the pooled feature and of each token, ``8 * width``.
    """

    def __init__(self, width: int = 32, in_channels: int = 3):
        super().__init__()
        self.width = width
        self.stem = nn.Sequential(nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False),
                                  nn.BatchNorm2d(width), nn.ReLU(inplace=True), nn.MaxPool2d(3, stride=2, padding=1))
        stages = []
        c = width
        for i, m in enumerate((1, 2, 4, 8)):
            co = width * m
            stages.append(nn.Sequential(BasicBlock(c, co, 1 if i == 0 else 2), BasicBlock(co, co)))
            c = co
        self.stages = nn.ModuleList(stages)
        self.feature_dim = c
        self.register_buffer("mean", torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(PIXEL_STD).view(1, 3, 1, 1), persistent=False)
        for mod in self.modules():
            if isinstance(mod, nn.Conv2d):
                nn.init.kaiming_normal_(mod.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode images.

        Args:
            images: RGB, shape (batch, 3, H, W), float in [0, 1].

        Returns:
            ``(pooled (batch, feature_dim), tokens (batch, H/32 * W/32, feature_dim))``, float32.
        """
        h = self.stem((images - self.mean) / self.std)
        for stage in self.stages:
            h = stage(h)
        return h.mean(dim=(2, 3)), h.flatten(2).transpose(1, 2)


def conv_layer_count(model: ResNet18) -> int:
    """Number of 3x3/7x7 convolutions (the "18" minus the head: 17), not counting 1x1 shortcuts."""
    return sum(1 for m in model.modules() if isinstance(m, nn.Conv2d) and m.kernel_size[0] > 1)

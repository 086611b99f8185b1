"""ResNet-18 with GroupNorm in place of BatchNorm: the image encoder of the learned baselines.

GroupNorm makes an image's feature depend on that image alone (the same in a training batch and a one-image
query, no running statistics fitted to augmented views). The baselines differ only in how many channels share
a group, so the norm is the caller's: `channels_per_group(16)` is Diffusion Policy's replace_bn_with_gn,
`fixed_groups(32)` the common GroupNorm(32, C).
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from r2diff.model import data as data_io

Norm = Callable[[int], nn.Module]


def channels_per_group(size: int) -> Norm:
    return lambda channels: nn.GroupNorm(max(1, channels // size), channels)


def fixed_groups(groups: int) -> Norm:
    return lambda channels: nn.GroupNorm(groups, channels)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, norm: Norm) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = norm(cout)
        self.shortcut = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), norm(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.shortcut(x))


class ResNet18GN(nn.Module):
    """(B, in_channels, S, S) -> (B, 8 width): the ResNet-18 layout (7x7/2 stem, max pool, 4 stages of 2 basic
    blocks of widths w, 2w, 4w, 8w), global average pool."""

    def __init__(self, in_channels: int, width: int, norm: Norm, depth_clip: float = 0.0) -> None:
        super().__init__()
        self.depth_clip = depth_clip  # metres, as R2-Diff's (data_io.clip_depth); 0: depth as given
        self.stem = nn.Sequential(nn.Conv2d(in_channels, width, 7, 2, 3, bias=False), norm(width), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, cin = [], width
        for i, cout in enumerate(width * 2**k for k in range(4)):
            stages += [BasicBlock(cin, cout, 1 if i == 0 else 2, norm), BasicBlock(cout, cout, 1, norm)]
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.feature_dim = cin

    def feature_map(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 8 width, S / 32, S / 32): the last stage's cells, before the pool."""
        return self.stages(self.stem(data_io.clip_depth(image, self.depth_clip)))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.feature_map(image).mean(dim=(2, 3))

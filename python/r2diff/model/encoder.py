"""The U-Net-like image encoder of R2-Diff: ConvNeXt stages down to 1/32, a decoder with skip connections back
to 1/4, and a transposed convolution to a full-resolution feature map F (B, C, H, W).

Module and parameter names follow the authors' `Resnet_Like_Encoder` / `Resnet_Like_Decoder` so that their
checkpoints map key for key (docs/architecture.md lists the few renames).
"""

from __future__ import annotations

import torch
from torch import nn

from r2diff.model.config import ModelConfig


class DropPath(nn.Module):
    """Stochastic depth on the residual branch during training; the identity at inference."""

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0.0:
            return x
        keep = 1.0 - self.rate
        mask = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep)
        return x * mask / keep


class ConvNeXtBlock(nn.Module):
    """x + gamma * Linear(GELU(Linear(LayerNorm_C(DWConv7x7(x))))), the norm and linears over channels-last."""

    def __init__(self, dim: int, drop_path: float, layer_scale_init: float, norm_eps: float) -> None:
        super().__init__()
        self.dwconv = nn.Conv2d(dim, dim, kernel_size=7, padding=3, groups=dim)
        self.norm = nn.LayerNorm(dim, eps=norm_eps)
        self.pwconv1 = nn.Linear(dim, 4 * dim)
        self.act = nn.GELU(approximate="none")
        self.pwconv2 = nn.Linear(4 * dim, dim)
        self.gamma = nn.Parameter(torch.full((dim,), layer_scale_init))
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.dwconv(x).permute(0, 2, 3, 1)  # (B, H, W, C)
        y = self.pwconv2(self.act(self.pwconv1(self.norm(y))))
        y = (self.gamma * y).permute(0, 3, 1, 2)
        return x + self.drop_path(y)


class PatchConvTranspose2d(nn.Module):
    """ConvTranspose2d with kernel = stride = k: every input pixel writes its own k x k output patch.

    Same parameters and math as nn.ConvTranspose2d(cin, cout, k, stride=k) (weight (cin, cout, k, k), bias
    (cout,)), computed as one matrix product per pixel, which is several times faster on CPU than the
    generic transposed convolution.
    """

    def __init__(self, cin: int, cout: int, k: int) -> None:
        super().__init__()
        reference = nn.ConvTranspose2d(cin, cout, k, stride=k)  # for its default initialisation
        self.k = k
        self.weight = nn.Parameter(reference.weight.detach().clone())
        self.bias = nn.Parameter(reference.bias.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, cin, h, w = x.shape
        cout, k = self.weight.shape[1], self.k
        y = x.permute(0, 2, 3, 1).reshape(b * h * w, cin) @ self.weight.reshape(cin, cout * k * k)
        y = y.reshape(b, h, w, cout, k, k).permute(0, 3, 1, 4, 2, 5).reshape(b, cout, h * k, w * k)
        return y + self.bias[None, :, None, None]


def _group_norm(dim: int, cfg: ModelConfig) -> nn.GroupNorm:
    # GroupNorm with one group: mean and variance over all of (C, H, W) of a sample, then a per-channel affine.
    # The authors' norm='layer' is this, not ConvNeXt's per-pixel channels-first LayerNorm.
    return nn.GroupNorm(1, dim, eps=cfg.group_norm_eps)


class Encoder(nn.Module):
    """Stem (3x3 conv + GELU at full resolution), then per stage i a down-sampling layer and ConvNeXt blocks.

    Returns the feature of every stage: strides 4, 8, 16, 32 for four stages.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        dims = cfg.dims
        self.stem = nn.Sequential(nn.Conv2d(cfg.in_channels, dims[0], 3, 1, 1), nn.GELU(approximate="none"))
        self.downsample_layers = nn.ModuleList([nn.Sequential(nn.Conv2d(dims[0], dims[0], 4, 4), _group_norm(dims[0], cfg))])
        for i in range(len(dims) - 1):
            self.downsample_layers.append(nn.Sequential(_group_norm(dims[i], cfg), nn.Conv2d(dims[i], dims[i + 1], 2, 2)))
        rates = torch.linspace(0, cfg.drop_path_rate, sum(cfg.enc_depths)).tolist()
        self.stages = nn.ModuleList()
        cur = 0
        for i, depth in enumerate(cfg.enc_depths):
            blocks = [ConvNeXtBlock(dims[i], rates[cur + j], cfg.layer_scale_init, cfg.block_norm_eps) for j in range(depth)]
            self.stages.append(nn.Sequential(*blocks))
            cur += depth

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(image)
        features = []
        for down, stage in zip(self.downsample_layers, self.stages):
            x = stage(down(x))
            features.append(x)
        return features


class Decoder(nn.Module):
    """From the deepest feature up: per level, GroupNorm + 2x2 transposed conv halving the channels,
    concatenation [upsampled, skip], a 1x1 conv to the skip's channels and ConvNeXt blocks; finally a 4x4
    stride-4 transposed conv from dims[0] to feature_dim at the input resolution.

    upsample_layers[i] and stages[i] belong to level i (the output has dims[i] channels); they run from the
    deepest level (len(dims) - 2) down to 0.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        dims = cfg.dims
        self.upsample_layers = nn.ModuleList(
            nn.Sequential(_group_norm(dims[i + 1], cfg), PatchConvTranspose2d(dims[i + 1], dims[i + 1] // 2, 2))
            for i in range(len(dims) - 1)
        )
        # Drop-path rates run from the rate down to 0 in construction order (level 0 first), as the authors'.
        rates = torch.linspace(cfg.drop_path_rate, 0, sum(cfg.dec_depths)).tolist()
        self.stages = nn.ModuleList()
        cur = 0
        for i, depth in enumerate(cfg.dec_depths):
            fuse = nn.Conv2d(dims[i + 1] // 2 + dims[i], dims[i], 1, 1, 0)
            blocks = [ConvNeXtBlock(dims[i], rates[cur + j], cfg.layer_scale_init, cfg.block_norm_eps) for j in range(depth)]
            self.stages.append(nn.Sequential(fuse, *blocks))
            cur += depth
        self.last_upsample = nn.Sequential(PatchConvTranspose2d(dims[0], cfg.feature_dim, 4))

    def coarse(self, features: list[torch.Tensor]) -> torch.Tensor:
        """The decoder up to, not including, the last transposed conv: (B, dims[0], S/4, S/4)."""
        x = features[-1]
        for level in reversed(range(len(self.stages))):
            x = self.upsample_layers[level](x)
            x = torch.cat([x, features[level]], dim=1)
            x = self.stages[level](x)
        return x

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        return self.last_upsample(self.coarse(features))

"""Spatially-aligned Temporal Encoding: the feature map F sampled along a motion's image positions.

F (B, C, H, W) is sampled bilinearly at one point per motion state with `grid_sample(mode="bilinear",
padding_mode="zeros", align_corners=True)`: grid x = -1 is the centre of column 0, x = +1 the centre of
column W-1 (y likewise for rows); outside the image the samples fade to zero.

The motion reaches the network normalised to [-1, 1] per dimension; its (u, v) in grid coordinates are an
affine function of the normalised (u, v), held by the denoiser as `grid_scale` and `grid_offset`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def sample_features(feature_map: torch.Tensor, grid_xy: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of feature_map (B, C, H, W) at grid_xy (B, T, 2) in [-1, 1]; returns (B, T, C)."""
    if feature_map.dim() != 4 or grid_xy.dim() != 3 or grid_xy.shape[-1] != 2:
        raise ValueError(f"sample_features: need F (B,C,H,W) and grid (B,T,2), got {tuple(feature_map.shape)} and {tuple(grid_xy.shape)}")
    if feature_map.shape[0] != grid_xy.shape[0]:
        feature_map = feature_map.expand(grid_xy.shape[0], -1, -1, -1)
    sampled = F.grid_sample(feature_map, grid_xy.unsqueeze(1), mode="bilinear", padding_mode="zeros", align_corners=True)
    return sampled[:, :, 0, :].transpose(1, 2)  # (B, C, 1, T) -> (B, T, C)


def sample_patch_expanded(coarse: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, grid_xy: torch.Tensor) -> torch.Tensor:
    """sample_features(PatchConvTranspose2d(coarse), grid_xy) without building the full-resolution map.

    With kernel = stride = k, full-resolution pixel (y, x) is coarse[:, y // k, x // k] @ weight[:, :, y % k, x % k]
    + bias, so the four bilinear corners of each sample are computed directly: the same math as the dense
    path (up to float rounding), at a fraction of the cost when only T points per image are needed (training).
    """
    b, cin, hc, wc = coarse.shape
    k = weight.shape[-1]
    h, w = hc * k, wc * k
    px = (grid_xy[..., 0] + 1) * 0.5 * (w - 1)
    py = (grid_xy[..., 1] + 1) * 0.5 * (h - 1)
    x0, y0 = torch.floor(px), torch.floor(py)
    ax, ay = px - x0, py - y0
    x0, y0 = x0.long(), y0.long()
    cout = weight.shape[1]
    w_all = weight.permute(0, 2, 3, 1).reshape(cin, k * k * cout)  # columns: (y % k, x % k, cout)
    flat = coarse.permute(0, 2, 3, 1).reshape(b, hc * wc, cin)
    out = 0.0
    for dy, dx, wt in ((0, 0, (1 - ax) * (1 - ay)), (0, 1, ax * (1 - ay)), (1, 0, (1 - ax) * ay), (1, 1, ax * ay)):
        xs, ys = x0 + dx, y0 + dy
        inside = ((xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)).to(coarse.dtype)
        xs, ys = xs.clamp(0, w - 1), ys.clamp(0, h - 1)
        cell = torch.gather(flat, 1, ((ys // k) * wc + xs // k)[..., None].expand(-1, -1, cin))  # (B, T, cin)
        patch = (cell @ w_all).reshape(b, -1, k * k, cout)  # the whole k x k output patch of that coarse pixel
        sub = ((ys % k) * k + xs % k)[..., None, None].expand(-1, -1, 1, cout)
        value = torch.gather(patch, 2, sub)[:, :, 0] + bias
        out = out + value * (wt * inside)[..., None]
    return out


def grid_transform(uv_min: np.ndarray, uv_max: np.ndarray, stored_size: int, image_size: int) -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset), each (2,), with grid = scale * uv_normalised + offset.

    uv_normalised in [-1, 1] maps to pixels of the stored image by the normaliser (uv_min, uv_max); the stored
    image is box down-sampled by factor f = stored_size / image_size, under which a stored pixel centre u lies
    at (u + 0.5) / f - 0.5 in the network image, whose centres span [-1, 1] with align_corners=True.
    """
    if stored_size % image_size:
        raise ValueError(f"stored image size {stored_size} is not a multiple of the network input size {image_size}")
    factor = stored_size / image_size
    uv_min = np.asarray(uv_min, dtype=np.float64)
    uv_max = np.asarray(uv_max, dtype=np.float64)
    half_range = (uv_max - uv_min) / 2.0
    to_grid = 2.0 / (factor * (image_size - 1))
    # pixel = half_range * x + (uv_min + half_range); net = pixel / f + (0.5 / f - 0.5); grid = net * 2/(S-1) - 1
    scale = half_range * to_grid
    offset = (uv_min + half_range + 0.5) * to_grid - 0.5 * 2.0 / (image_size - 1) - 1.0
    return scale, offset

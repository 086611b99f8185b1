"""The R2-Diff network (R2DiffNetwork): the image encoder and the Denoiser,
output = r_n x_n + Head(Transformer([motion tokens, step token, image tokens])).

Names as in the engine: Denoiser is the transformer and heads (C++ r2diff::Denoiser, state-dict prefix
"predictor." as in the authors' code); R2DiffNetwork is the whole network (the engine's Model without the
retrieval index), stored in a model file under the prefix "denoiser." (docs/model-format.md).

The output is the noise (the paper, r_n = 1), the clean motion (r_n = 1 / sqrt(alpha_bar_n)) or v (r_n = 0),
as the config's prediction_type says (model/scheduler.py). `encode` runs the U-Net once per image;
`model_output` samples the STE features along the current (noisy) motion and runs the transformer, once per
denoising step. docs/architecture.md is the op-by-op spec.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from r2diff.model.config import HEAD_GROUPS, RGB_CHANNELS, RGBD_CHANNELS, ModelConfig
from r2diff.model.data import clip_depth
from r2diff.model.encoder import Decoder, Encoder
from r2diff.model.motion_basis import motion_basis, project, shape
from r2diff.model.ste import sample_features, sample_patch_expanded


def step_embedding(steps: torch.Tensor, dim: int, max_period: float, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """[sin(n w_i), cos(n w_i)] for i < dim/2, w_i = exp(-i ln(max_period) / (dim/2 - 1)); float64 math, rounded to dtype."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, dtype=torch.float64) * (-math.log(max_period) / (half - 1)))
    args = steps.to(torch.float64)[:, None] * freqs[None, :]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1).to(dtype)


def position_encoding(length: int, dim: int, max_period: float, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """pe[p, 2i] = sin(p w_i), pe[p, 2i+1] = cos(p w_i), w_i = exp(-2i ln(max_period) / dim); float64 math, rounded to dtype."""
    pos = torch.arange(length, dtype=torch.float64)[:, None]
    freqs = torch.exp(torch.arange(0, dim, 2, dtype=torch.float64) * (-math.log(max_period) / dim))
    pe = torch.zeros(length, dim, dtype=torch.float64)
    pe[:, 0::2] = torch.sin(pos * freqs)
    pe[:, 1::2] = torch.cos(pos * freqs)
    return pe.to(dtype)


def _mlp(in_dim: int, dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, dim), nn.GELU(), nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))


class SelfAttention(nn.Module):
    """Multi-head softmax attention with nn.MultiheadAttention's parameter layout (packed q, k, v projection)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, length, dim = x.shape
        head_dim = dim // self.heads
        qkv = torch.nn.functional.linear(x, self.in_proj_weight, self.in_proj_bias)
        q, k, v = (t.reshape(b, length, self.heads, head_dim).transpose(1, 2) for t in qkv.split(dim, dim=-1))
        # softmax(q k^T / sqrt(head_dim)) v per head, no mask; the fused kernel computes exactly this math.
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v)  # (B, h, L, head_dim)
        return self.out_proj(out.transpose(1, 2).reshape(b, length, dim))


class TransformerLayer(nn.Module):
    """Post-norm encoder layer, nn.TransformerEncoderLayer(norm_first=False, activation="gelu", dropout=0) math."""

    def __init__(self, dim: int, heads: int, ff_dim: int, eps: float) -> None:
        super().__init__()
        self.self_attn = SelfAttention(dim, heads)
        self.linear1 = nn.Linear(dim, ff_dim)
        self.linear2 = nn.Linear(ff_dim, dim)
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.act = nn.GELU(approximate="none")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.self_attn(x))
        return self.norm2(x + self.linear2(self.act(self.linear1(x))))


class HeadLinear(nn.Module):
    """Linear followed by a PReLU with one learnt slope (the authors' LinearBlock default)."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim, out_dim)
        self.act = nn.PReLU(num_parameters=1, init=0.25)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.linear(x))


def _head(dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    return nn.Sequential(HeadLinear(dim, hidden), nn.GELU(), HeadLinear(hidden, hidden), nn.GELU(), HeadLinear(hidden, out_dim))


class Denoiser(nn.Module):
    """Tokens -> transformer -> per-group heads, added to a multiple of the noisy motion (its residual)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.feature_dim
        self.cfg = cfg
        self.motion_embed = _mlp(cfg.state_dim, d)
        k = cfg.motion_conv_kernel
        self.motion_conv = nn.Conv1d(cfg.state_dim, d, k, padding=k // 2) if k else None
        self.step_embed = _mlp(d, d)
        self.layers = nn.ModuleList(
            TransformerLayer(d, cfg.num_heads, cfg.ff_dim, cfg.transformer_norm_eps) for _ in range(cfg.num_layers)
        )
        self.heads = nn.ModuleDict({name: _head(d, cfg.head_hidden, stop - start) for name, start, stop in HEAD_GROUPS})

    def forward(self, image_tokens: torch.Tensor, motion: torch.Tensor, steps: torch.Tensor,
                residual_scale: torch.Tensor | None = None) -> torch.Tensor:
        """residual_scale: (B,) multiples of the noisy motion added to the heads' output; None for 1 (epsilon)."""
        t, d = motion.shape[1], self.cfg.feature_dim
        # Both tables are computed in float64 and rounded to the model's dtype (never stored).
        pe = position_encoding(t + 1, d, self.cfg.pos_max_period, motion.dtype).to(motion.device)
        motion_tokens = self.motion_embed(motion) + pe[:t]
        if self.motion_conv is not None:
            motion_tokens = motion_tokens + self.motion_conv(motion.transpose(1, 2)).transpose(1, 2)
        step_token = self.step_embed(step_embedding(steps, d, self.cfg.step_max_period, motion.dtype).to(motion.device))
        step_token = (step_token + pe[t])[:, None, :]
        image_tokens = image_tokens + pe[:t]
        x = torch.cat([motion_tokens, step_token, image_tokens], dim=1)  # (B, 2T + 1, d)
        for layer in self.layers:
            x = layer(x)
        out = x[:, :t]
        heads = torch.cat([self.heads[name](out) for name, _, _ in HEAD_GROUPS], dim=-1)
        if residual_scale is None:
            return motion + heads
        return residual_scale.to(motion.dtype)[:, None, None] * motion + heads


class R2DiffNetwork(nn.Module):
    """The whole network: image (B, 4, S, S) and noisy normalised motion (B, T, 10) at step n -> its output
    (B, T, 10) of the config's prediction type, projected onto the motion basis when the config has one."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.enc = Encoder(cfg)
        self.dec = Decoder(cfg)
        self.predictor = Denoiser(cfg)
        # Normalised (u, v) -> grid_sample coordinates (see ste.grid_transform); identity until set from data.
        self.register_buffer("grid_scale", torch.ones(2))
        self.register_buffer("grid_offset", torch.zeros(2))
        if cfg.center_image:
            self.register_buffer("image_mean", torch.zeros(cfg.in_channels, cfg.image_size, cfg.image_size))
        # Derived from the config alone, in float64 and rounded to the motion's dtype at use (as the engine does);
        # never stored in a checkpoint or model file.
        self._basis64 = (torch.from_numpy(motion_basis(cfg.motion_basis_kind, cfg.motion_length, cfg.motion_basis))
                         if cfg.motion_basis else None)
        self._spectrum64 = torch.tensor(cfg.noise_spectrum, dtype=torch.float64) if cfg.noise_spectrum else None
        # r_n per step n = 0..N (Scheduler.residual_scales), set by use_scheduler; epsilon needs none (r_n = 1).
        self.residual_scales: torch.Tensor | None = None

    def use_scheduler(self, scheduler) -> "R2DiffNetwork":
        """Take the residual multiples r_n of the scheduler the network is trained or sampled with."""
        if scheduler.prediction_type != self.cfg.prediction_type:
            raise ValueError(f"the scheduler predicts {scheduler.prediction_type}, the network {self.cfg.prediction_type}")
        self.residual_scales = None if self.cfg.prediction_type == "epsilon" else scheduler.residual_scales.clone()
        return self

    def _residual_scale(self, steps: torch.Tensor) -> torch.Tensor | None:
        if self.cfg.prediction_type == "epsilon":
            return None
        if self.residual_scales is None:
            raise RuntimeError(f"a {self.cfg.prediction_type} denoiser needs use_scheduler() before it runs")
        return self.residual_scales.to(steps.device)[steps]

    def set_grid_transform(self, scale, offset) -> None:
        self.grid_scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
        self.grid_offset.copy_(torch.as_tensor(offset, dtype=torch.float32))

    def _input(self, image: torch.Tensor) -> torch.Tensor:
        """The channels the network reads of an image batch: all four of RGB-D, depth clipped at depth_clip when the
        config sets one, or the RGB of an RGB-only model (which takes RGB-D batches too: the one place where depth
        is dropped)."""
        expected = (self.cfg.in_channels, self.cfg.image_size, self.cfg.image_size)
        if image.dim() == 4 and self.cfg.in_channels == RGB_CHANNELS and image.shape[1] == RGBD_CHANNELS:
            image = image[:, :RGB_CHANNELS]
        if image.dim() != 4 or tuple(image.shape[1:]) != expected:
            needs = " (an RGB-D model needs depth)" if image.dim() == 4 and image.shape[1] == RGB_CHANNELS else ""
            raise ValueError(f"R2DiffNetwork: expected images (B, {expected[0]}, {expected[1]}, {expected[2]}), "
                             f"got {tuple(image.shape)}{needs}")
        return clip_depth(image, self.cfg.depth_clip)

    def _check(self, motion: torch.Tensor, steps: torch.Tensor) -> None:
        if motion.dim() != 3 or motion.shape[1:] != (self.cfg.motion_length, self.cfg.state_dim):
            raise ValueError(
                f"R2DiffNetwork: expected motions (B, {self.cfg.motion_length}, {self.cfg.state_dim}), got {tuple(motion.shape)}"
            )
        if steps.shape != (motion.shape[0],):
            raise ValueError(f"R2DiffNetwork: expected one step per motion ({motion.shape[0]},), got {tuple(steps.shape)}")

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """Feature map F (B, feature_dim, S, S) of an image batch (B, 4, S, S)."""
        return self.dec(self.enc(self._centre(self._input(image))))

    def set_image_mean(self, images: torch.Tensor) -> None:
        """The per-pixel mean (C, S, S) of the training images (B, C or 4, S, S), for center_image."""
        self.image_mean.copy_(self._input(images).to(torch.float64).mean(dim=0).to(self.image_mean.dtype))

    def _centre(self, image: torch.Tensor) -> torch.Tensor:
        return image - self.image_mean if self.cfg.center_image else image

    def project(self, motion: torch.Tensor) -> torch.Tensor:
        """Motions (..., T, 10) onto the config's motion basis; unchanged without one."""
        if not self.cfg.motion_basis:
            return motion
        return project(motion, self._basis64.to(motion.dtype).to(motion.device))

    def keep_correction(self, start: torch.Tensor, refined: torch.Tensor, terms: int | None = None) -> torch.Tensor:
        """start + P (refined - start), P the projection onto the first `terms` DCT terms (default: the config's
        correction_terms): the refinement's correction of a start motion (..., T, 10) without its fast terms;
        refined itself when there are none."""
        terms = self.cfg.correction_terms if terms is None else terms
        if not terms:
            return refined
        basis = torch.from_numpy(motion_basis("dct", self.cfg.motion_length, terms))  # float64, rounded once
        return start + project(refined - start, basis.to(refined.dtype).to(refined.device))

    def shape_noise(self, z: torch.Tensor) -> torch.Tensor:
        """A standard normal draw z (..., T, 10) as the diffusion's noise: B diag(s) B^T z with the config's noise
        spectrum s; z itself without one (training projects it, the reverse process projects each result)."""
        if self._spectrum64 is None:
            return z
        basis = self._basis64.to(z.dtype).to(z.device)
        return shape(z, basis, self._spectrum64.to(z.dtype).to(z.device))

    def ste(self, feature_map: torch.Tensor, motion: torch.Tensor) -> torch.Tensor:
        """STE features (B, T, C) of F along the (u, v) of a normalised motion (B, T, 10)."""
        grid = motion[..., 0:2] * self.grid_scale + self.grid_offset
        return sample_features(feature_map, grid)

    def model_output(self, feature_map: torch.Tensor, motion: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """The output (B, T, 10) from a feature map of encode() (batch B, or 1 shared by all motions)."""
        self._check(motion, steps)
        return self.project(self.predictor(self.ste(feature_map, motion), motion, steps, self._residual_scale(steps)))

    def forward(self, image: torch.Tensor, motion: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        """Training path: the same output as model_output(encode(image), ...), but F is only evaluated at the
        STE sample points (ste.sample_patch_expanded), never materialised at full resolution."""
        self._check(motion, steps)
        coarse = self.dec.coarse(self.enc(self._centre(self._input(image))))
        last = self.dec.last_upsample[0]
        grid = motion[..., 0:2] * self.grid_scale + self.grid_offset
        return self.project(self.predictor(sample_patch_expanded(coarse, last.weight, last.bias, grid), motion, steps,
                                           self._residual_scale(steps)))

"""Writes the per-op golden vectors of the C++ engine's parity tests, computed by PyTorch in float64.

Each case stores its inputs and parameters (feature maps channels-last, as the engine holds them), the
reference output `<case>.expected`, and its hyper-parameters as JSON in the metadata under the case name.
Usage: python tests/golden/make_op_goldens.py OUT_DIR   (writes OUT_DIR/ops.safetensors)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import save_file

torch.manual_seed(20240607)
torch.set_default_dtype(torch.float64)

tensors: dict[str, torch.Tensor] = {}
metadata: dict[str, str] = {}


def hwc(x: torch.Tensor) -> torch.Tensor:
    """(1, C, H, W) -> (H, W, C), the engine's layout."""
    return x[0].permute(1, 2, 0).contiguous()


def add_case(name: str, params: dict, **named: torch.Tensor) -> None:
    metadata[name] = json.dumps(params)
    for key, value in named.items():
        tensors[f"{name}.{key}"] = value.detach().clone().contiguous()


def add_module(name: str, module: torch.nn.Module) -> None:
    for key, value in module.state_dict().items():
        tensors[f"{name}.params.{key}"] = value.detach().clone().contiguous()


def linear_case() -> None:
    layer = torch.nn.Linear(13, 5)
    x = torch.randn(7, 13)
    add_module("linear", layer)
    add_case("linear", {"in": 13, "out": 5}, x=x, expected=layer(x))


def conv_case(name: str, cin: int, cout: int, kernel: int, stride: int, padding: int, groups: int, h: int, w: int):
    layer = torch.nn.Conv2d(cin, cout, kernel, stride=stride, padding=padding, groups=groups)
    x = torch.randn(1, cin, h, w)
    add_module(name, layer)
    params = dict(in_channels=cin, out_channels=cout, kernel=kernel, stride=stride, padding=padding, groups=groups, h=h, w=w)
    add_case(name, params, x=hwc(x), expected=hwc(layer(x)))


def conv_transpose_case(name: str, cin: int, cout: int, kernel: int, stride: int, padding: int, output_padding: int, h: int, w: int):
    layer = torch.nn.ConvTranspose2d(cin, cout, kernel, stride=stride, padding=padding, output_padding=output_padding)
    x = torch.randn(1, cin, h, w)
    add_module(name, layer)
    params = dict(in_channels=cin, out_channels=cout, kernel=kernel, stride=stride, padding=padding,
                  output_padding=output_padding, h=h, w=w)
    add_case(name, params, x=hwc(x), expected=hwc(layer(x)))


def conv1d_case(name: str, cin: int, cout: int, kernel: int, batch: int, length: int) -> None:
    """Sequences as the engine holds them: (batch, length, channels)."""
    layer = torch.nn.Conv1d(cin, cout, kernel, padding=kernel // 2)
    x = torch.randn(batch, length, cin)
    add_module(name, layer)
    params = dict(in_channels=cin, out_channels=cout, kernel=kernel, batch=batch, length=length)
    add_case(name, params, x=x, expected=layer(x.transpose(1, 2)).transpose(1, 2))


def layer_norm_case() -> None:
    layer = torch.nn.LayerNorm(16, eps=1e-6)
    with torch.no_grad():
        layer.weight.copy_(torch.randn(16))
        layer.bias.copy_(torch.randn(16))
    x = 3 * torch.randn(9, 16) + 1
    add_module("layer_norm", layer)
    add_case("layer_norm", {"channels": 16, "eps": 1e-6}, x=x, expected=layer(x))


def activation_cases() -> None:
    x = 4 * torch.randn(257)
    add_case("gelu", {}, x=x, expected=F.gelu(x))
    add_case("silu", {}, x=x, expected=F.silu(x))
    add_case("relu", {}, x=x, expected=F.relu(x))
    logits = 5 * torch.randn(5, 17)
    add_case("softmax", {"rows": 5, "cols": 17}, x=logits, expected=torch.softmax(logits, dim=-1))
    # The attention's row length (2T + 1 tokens), scores spread so widely that some terms underflow.
    wide = 40 * torch.randn(3, 201)
    add_case("softmax_wide", {"rows": 3, "cols": 201}, x=wide, expected=torch.softmax(wide, dim=-1))


def attention_case() -> None:
    layer = torch.nn.MultiheadAttention(16, 4, batch_first=True)
    x = torch.randn(2, 7, 16)
    add_module("attention", layer)
    out, _ = layer(x, x, x, need_weights=False)
    add_case("attention", {"dim": 16, "heads": 4, "batch": 2, "length": 7}, x=x, expected=out)


def encoder_layer_case(name: str, norm_first: bool, activation: str) -> None:
    layer = torch.nn.TransformerEncoderLayer(16, 4, 40, dropout=0.0, activation=activation, batch_first=True,
                                             norm_first=norm_first)
    layer.eval()
    x = torch.randn(3, 6, 16)
    add_module(name, layer)
    params = {"dim": 16, "heads": 4, "feedforward": 40, "norm_first": norm_first, "activation": activation,
              "batch": 3, "length": 6}
    # The fast path of nn.TransformerEncoderLayer is skipped for float64 inputs: this is the plain math.
    add_case(name, params, x=x, expected=layer(x))


def grid_sample_case(name: str, padding: str) -> None:
    feature = torch.randn(1, 5, 6, 7)
    grid = 2.6 * torch.rand(1, 1, 40, 2) - 1.3  # a third of the points fall outside the map
    grid[0, 0, :4] = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [1.0, -1.0], [0.0, 0.0]])  # exact corners
    out = F.grid_sample(feature, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    add_case(name, {"h": 6, "w": 7, "c": 5, "points": 40, "padding": padding},
             map=hwc(feature), grid=grid[0, 0], expected=out[0, :, 0, :].T)


def scheduler_cases() -> None:
    """Scheduler.step (held to diffusers in tests/python/test_scheduler.py) for each prediction type and
    sampler, on a tuned schedule of 40 steps: a plain step, a strided one, and the last one (to 0)."""
    from r2diff.model.scheduler import PREDICTION_TYPES, Scheduler
    from r2diff.schedule import tuned_schedule

    schedule = tuned_schedule(0.4, steps=40)
    tensors["scheduler.betas"] = torch.from_numpy(schedule.betas)
    for kind in PREDICTION_TYPES:
        scheduler = Scheduler(schedule, kind, torch.float64)
        for sampler in ("ddpm", "ddim"):
            for t, prev in ((17, 16), (33, 25), (4, 0)):
                output, x, z = torch.randn(3, 6, 10), torch.randn(3, 6, 10), torch.randn(3, 6, 10)
                add_case(f"scheduler_{kind}_{sampler}_{t}_{prev}",
                         {"prediction_type": kind, "sampler": sampler, "t": t, "t_prev": prev, "count": 180},
                         output=output, x=x, z=z, expected=scheduler.step(output, t, prev, x, z, sampler))
    x0, z = torch.randn(2, 6, 10), torch.randn(2, 6, 10)
    add_case("scheduler_add_noise", {"n": 23, "count": 120}, x0=x0, z=z,
             expected=Scheduler(schedule, "epsilon", torch.float64).add_noise(x0, z, 23))


def avg_pool2d_case(name: str, channels: int, side: int, window: int) -> None:
    x = torch.randn(1, channels, side, side)
    add_case(name, {"channels": channels, "side": side, "window": window}, x=hwc(x), expected=hwc(F.avg_pool2d(x, window)))


def main() -> None:
    out_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "build/golden")
    out_dir.mkdir(parents=True, exist_ok=True)
    linear_case()
    conv_case("conv_dense", 3, 6, 3, 2, 1, 1, 9, 11)
    conv_case("conv_patchify", 4, 8, 4, 4, 0, 1, 16, 12)
    conv_case("conv_depthwise", 8, 8, 7, 1, 3, 8, 10, 9)
    # 12 channels: one register chunk of 8 and a tail of 4; 11 columns: blocks of 4 outputs and a remainder.
    conv_case("conv_depthwise_tail", 12, 12, 7, 1, 3, 12, 6, 11)
    conv_transpose_case("conv_transpose_k2s2", 6, 4, 2, 2, 0, 0, 5, 4)
    conv_transpose_case("conv_transpose_k3s2p1", 5, 3, 3, 2, 1, 1, 4, 6)
    conv1d_case("conv1d_k5", 10, 12, 5, 2, 9)
    conv1d_case("conv1d_k1", 3, 4, 1, 1, 5)
    conv1d_case("conv1d_k7_short", 10, 6, 7, 2, 3)  # the kernel longer than the sequence
    layer_norm_case()
    activation_cases()
    attention_case()
    encoder_layer_case("encoder_post_norm", False, "gelu")
    encoder_layer_case("encoder_pre_norm", True, "relu")
    grid_sample_case("grid_sample_zeros", "zeros")
    grid_sample_case("grid_sample_border", "border")
    avg_pool2d_case("avg_pool2d_w4", 5, 12, 4)
    avg_pool2d_case("avg_pool2d_w1", 3, 4, 1)  # a window of one pixel: the map itself
    scheduler_cases()
    save_file(tensors, str(out_dir / "ops.safetensors"), metadata=metadata)
    print(f"wrote {len(metadata)} op cases to {out_dir / 'ops.safetensors'}")


if __name__ == "__main__":
    main()

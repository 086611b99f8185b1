"""Architecture configuration of the R2-Diff denoiser, with the `paper` and `cpu` presets.

The config is stored whole in every checkpoint and model file, so a model is rebuilt from its file alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass

# Per-state layout of a motion (the dataset contract): [u, v, z, r6d(6), g].
from r2diff.motion_state import ROTATION_COLUMNS, ROTATION_CONVENTIONS, STATE_DIM

# Kinds of motion basis (model/motion_basis.py) and the degree of its B-splines: cubic, the lowest with a
# continuous acceleration.
BASIS_KINDS = ("dct", "bspline")
BSPLINE_DEGREE = 3
# Output head groups of the authors' model, each predicting a slice of the state, in state order.
HEAD_GROUPS = (("uv", 0, 2), ("z", 2, 3), ("rotation", 3, 9), ("grasp_state", 9, 10))


# Network input channels: RGB + depth, or an RGB-only model's colour alone.
RGB_CHANNELS, RGBD_CHANNELS = 3, 4


def is_depth_clip(value) -> bool:
    """Whether `value` can be a depth clip: finite metres >= 0 (0: no clip)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


@dataclass(frozen=True)
class ModelConfig:
    """Every number that shapes the denoiser. See docs/architecture.md for the op sequence."""

    preset: str
    # Network input: a square image of `image_size` pixels with 4 channels (RGB in [0,1], depth in metres), or 3
    # for an RGB-only model, obtained from the stored image by an integer box down-sampling (stored size = factor *
    # image_size).
    image_size: int
    in_channels: int = 4
    # U-Net encoder (ConvNeXt blocks) and decoder.
    dims: tuple[int, ...] = (96, 192, 384, 768)
    enc_depths: tuple[int, ...] = (3, 3, 9, 3)
    dec_depths: tuple[int, ...] = (3, 3, 3)
    drop_path_rate: float = 0.1
    layer_scale_init: float = 1e-6
    # Channels of the full-resolution feature map F; also the transformer width (the authors feed the
    # sampled STE features into the transformer without a projection).
    feature_dim: int = 128
    # Transformer encoder (post-norm, GELU, no dropout).
    num_layers: int = 8
    num_heads: int = 4
    ff_dim: int = 1024
    # Motion length T (states per motion); set from the dataset.
    motion_length: int = 101
    state_dim: int = STATE_DIM
    # Sinusoidal step embedding: frequencies exp(-i ln(step_max_period) / (half - 1)).
    step_max_period: float = 5000.0
    # Sinusoidal position encoding: frequencies exp(-2i ln(pos_max_period) / d).
    pos_max_period: float = 10000.0
    # Epsilons of the three norm kinds.
    block_norm_eps: float = 1e-6  # LayerNorm over channels inside ConvNeXt blocks
    group_norm_eps: float = 1e-5  # GroupNorm(1, C) of the down/up-sampling layers
    transformer_norm_eps: float = 1e-5  # LayerNorm of the transformer layers
    # K > 0: diffuse in the span of K smooth functions over the T states (model/motion_basis.py), so that a
    # refinement cannot leave per-state white residuals; 0: the T raw states (the paper).
    motion_basis: int = 0
    # Which functions: "dct", the first K DCT-II vectors; "bspline", K clamped uniform cubic B-splines,
    # orthonormalised (no ringing: a projected demonstration is as smooth as the demonstration).
    motion_basis_kind: str = "dct"
    # With a motion basis: one scale per DCT term (K values in (0, 1]) of the diffusion's noise, so the forward
    # process moves a motion as retrieval errors differ (mostly in the slow terms, model/motion_basis.py
    # neighbour_spectrum) instead of as much in every term; empty: the same noise in every term.
    noise_spectrum: tuple[float, ...] = ()
    # K' > 0: a refinement from a given motion (a retrieved one, Cheat's) keeps only the first K' DCT terms of
    # its correction to that motion: the result is the start with its K' slowest terms replaced by the refined
    # motion's, and everything faster is the start's own. The denoiser's residual noise lives in the fast terms
    # (docs/results/refinement); 0: the refined motion itself (the paper). Inference only: training ignores it.
    correction_terms: int = 0
    # K > 0: a 1-D convolution of kernel K (odd, zero padded) over neighbouring states of the noisy motion, added to
    # the per-state motion MLP's tokens, so that noise on one state stands out against its neighbours; 0: the paper's
    # per-state MLP alone.
    motion_conv_kernel: int = 0
    # What the network outputs (model/scheduler.py): "epsilon" (the paper), "sample" (x_0) or "v_prediction".
    prediction_type: str = "epsilon"
    # Subtract the training images' per-pixel mean (the `image_mean` buffer) before the encoder: the scenes of
    # one task share their background, so what is left is what differs between them (objects, their places).
    center_image: bool = False
    # > 0: the network reads depth clipped at `depth_clip` metres (after the box average, before centring). A
    # simulator's background lies at its far plane (~80 m in Meta-World) and would otherwise swamp the workspace's
    # metre or two and the colour channels (docs/results/rgb-only); r2diff train sets it from the training motions
    # (model/train.py workspace_depth). 0: depth as rendered (files written before it).
    depth_clip: float = 0.0
    # How the network reads the 6-D rotation (motion_state.py): "columns", as our datasets store it, or "rows",
    # a network trained by the authors' code (r2diff import-checkpoint). The normaliser converts at the boundary.
    rotation_6d: str = ROTATION_COLUMNS
    notes: str = ""

    def __post_init__(self) -> None:
        self._check_types()
        if len(self.dims) != len(self.enc_depths) or len(self.dec_depths) != len(self.dims) - 1:
            raise ValueError(
                f"config: {len(self.dims)} dims need {len(self.dims)} encoder depths and {len(self.dims) - 1} "
                f"decoder depths, got {len(self.enc_depths)} and {len(self.dec_depths)}"
            )
        if self.in_channels not in (RGB_CHANNELS, RGBD_CHANNELS):
            raise ValueError(f"config: in_channels must be {RGBD_CHANNELS} (RGB-D) or {RGB_CHANNELS} (RGB only), got {self.in_channels}")
        reduction = 4 * 2 ** (len(self.dims) - 1)
        if self.image_size % reduction:
            raise ValueError(f"config: image_size {self.image_size} must be a multiple of {reduction} (the encoder's total stride)")
        if self.feature_dim % self.num_heads or self.feature_dim % 4:
            raise ValueError(f"config: feature_dim {self.feature_dim} must be divisible by num_heads {self.num_heads} and by 4")
        if any(d % 2 for d in self.dims[1:]):
            raise ValueError(f"config: dims {self.dims} must be even (the decoder halves them)")
        if self.motion_length < 2:
            raise ValueError(f"config: motion_length must be at least 2, got {self.motion_length}")
        if self.prediction_type not in ("epsilon", "sample", "v_prediction"):
            raise ValueError(f"config: prediction_type must be epsilon, sample or v_prediction, got {self.prediction_type!r}")
        if self.rotation_6d not in ROTATION_CONVENTIONS:
            raise ValueError(f"config: rotation_6d must be one of {ROTATION_CONVENTIONS}, got {self.rotation_6d!r}")
        if self.motion_conv_kernel < 0 or (self.motion_conv_kernel and self.motion_conv_kernel % 2 == 0):
            raise ValueError(f"config: motion_conv_kernel must be 0 or a positive odd number, got {self.motion_conv_kernel}")
        if not 0 <= self.motion_basis <= self.motion_length:
            raise ValueError(f"config: motion_basis must lie in 0..motion_length = {self.motion_length}, got {self.motion_basis}")
        if not 0 <= self.correction_terms <= self.motion_length:
            raise ValueError(f"config: correction_terms must lie in 0..motion_length = {self.motion_length}, "
                             f"got {self.correction_terms}")
        if self.motion_basis_kind not in BASIS_KINDS:
            raise ValueError(f"config: motion_basis_kind must be one of {BASIS_KINDS}, got {self.motion_basis_kind!r}")
        if self.motion_basis_kind == "bspline" and self.motion_basis and self.motion_basis <= BSPLINE_DEGREE:
            raise ValueError(f"config: a bspline motion basis needs motion_basis > {BSPLINE_DEGREE} (cubic B-splines), "
                             f"got {self.motion_basis}")
        if self.motion_basis_kind != "dct" and self.noise_spectrum:
            raise ValueError("config: noise_spectrum scales the terms of a dct motion basis, not of a "
                             f"{self.motion_basis_kind} one")
        if self.noise_spectrum and len(self.noise_spectrum) != self.motion_basis:
            raise ValueError(f"config: noise_spectrum needs one scale per term of the motion basis ({self.motion_basis}), "
                             f"got {len(self.noise_spectrum)}")
        if not is_depth_clip(self.depth_clip):
            raise ValueError(f"config: depth_clip must be a finite number of metres >= 0 (0: no clip), got {self.depth_clip!r}")
        if not all(isinstance(s, (int, float)) and math.isfinite(s) and 0 < s <= 1 for s in self.noise_spectrum):
            raise ValueError(f"config: noise_spectrum scales must lie in (0, 1], got {list(self.noise_spectrum)}")

    def _check_types(self) -> None:
        """Each field holds the kind of value its annotation names (an int is a float too, a bool is no number), so
        a JSON override of the wrong kind is named here rather than deep in a layer."""
        numbers = {"int": (int,), "float": (int, float)}
        for f in dataclasses.fields(self):
            value, kind = getattr(self, f.name), str(f.type)
            if kind in numbers:
                ok = isinstance(value, numbers[kind]) and not isinstance(value, bool)
            elif kind.startswith("tuple["):
                element = numbers[kind[len("tuple["):].split(",")[0]]
                ok = isinstance(value, (tuple, list)) and all(isinstance(v, element) and not isinstance(v, bool) for v in value)
            else:
                ok = isinstance(value, {"bool": bool, "str": str}[kind])
            if not ok:
                raise ValueError(f"config: {f.name} must be {kind.replace('tuple[', 'a list of ').rstrip(', ...]')}, got {value!r}")

    @property
    def head_hidden(self) -> int:
        return self.feature_dim // 2

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> "ModelConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"config: unknown keys {unknown}")
        values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**values)

    @classmethod
    def from_json(cls, text: str) -> "ModelConfig":
        return cls.from_dict(json.loads(text))


# Same family as the authors' model, sized for a 2-core CPU: 64 px input (a 256 px dataset image box-averaged by
# 4), a four-stage encoder of 8/16/32/64 channels with one block per stage, a 32-d feature map and a 2-layer
# transformer. T stays the dataset's (100): the engine predicts the motion the executor tracks.
_CPU = ModelConfig(
    preset="cpu",
    image_size=64,
    dims=(8, 16, 32, 64),
    enc_depths=(1, 1, 1, 1),
    dec_depths=(1, 1, 1),
    drop_path_rate=0.0,
    feature_dim=32,
    num_layers=2,
    num_heads=4,
    ff_dim=128,
    # Chosen on validation (docs/results/refinement/README.md): without them the encoder ignored the scene
    # and refinement made retrieved motions worse. 24 DCT terms, whatever T: a motion is resampled to T
    # states, so its content in cycles per motion does not grow with T.
    center_image=True,
    motion_basis=24,
    notes="cpu preset: 64 px input (box down-sampled), centred on the training images' mean, dims 8/16/32/64, "
    "depths 1/1/1/1 and 1/1/1, feature_dim 32, 2 transformer layers of 4 heads, ff 128, no drop-path, "
    "diffusion within 24 DCT terms over the states",
)

PRESETS = {
    # The authors' Denoising_Diffusion with their RLBench defaults: ConvNeXt-T encoder at 256 px, decoder
    # depths 3/3/3, 128-d features, 8 post-norm layers of 4 heads, ff 1024, 101 states.
    "paper": ModelConfig(preset="paper", image_size=256),
    "cpu": _CPU,
    # The cpu preset with the transformer the toy study found 35x smoother after a round trip (d 64, 4
    # layers, against d 32, 2): 2x the cpu preset's cost per training iteration here (docs/training/README.md,
    # "Samples per second"), so a plateau of 10,000 iterations fits in 2 hours on two cores.
    "mid": _CPU.replace(
        preset="mid",
        feature_dim=64,
        num_layers=4,
        ff_dim=256,
        notes="mid preset: the cpu preset's 64 px centred input and encoder (dims 8/16/32/64), feature_dim 64, "
        "4 transformer layers of 4 heads, ff 256, diffusion within 24 DCT terms over the states",
    ),
}


def preset(name: str, **overrides) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    base = PRESETS[name]
    if "motion_basis" not in overrides and "motion_length" in overrides:
        # A basis of as many terms as the motion has states would project onto everything: none is the same.
        overrides["motion_basis"] = base.motion_basis if base.motion_basis < overrides["motion_length"] else 0
    return base.replace(**overrides)

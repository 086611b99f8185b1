"""Golden vectors for the engine's parity tests, from a small random model regenerated from a seed.

`write_golden(DIR)` writes
  DIR/model.safetensors        a complete model file (docs/model-format.md) of the small model, with self-test
  DIR/layers_f32.safetensors   inputs and the output of every layer, float32
  DIR/layers_f64.safetensors   the same computation in float64 (same weights, widened), for the double build
  DIR/model_<variant>.safetensors  the same weights under each of VARIANTS (a motion basis of 3 DCT terms, the
                               sample and v prediction types, centred images, a convolution over neighbouring
                               states, whose weights are the only new ones, the basis with a noise spectrum, 4
                               B-splines, and a refinement that keeps 2 DCT terms of its correction),
                               each with its own self-test
  DIR/model_mean.safetensors   model.safetensors' weights and motion section under the feature-map-mean
                               retrieval rule (GOLDEN_MEAN_RULE)
  DIR/model_pixels.safetensors model_depth_clip.safetensors' network (centred images, depth clipped) and
                               model.safetensors' motion section under the pixels-mean rule (GOLDEN_PIXELS_RULE)
Tensor names: `input.*`, `layer.<module path>` (PyTorch layouts: feature maps NCHW, tokens (B, L, d)),
`ste`, `tokens` (the transformer's input), `eps`, and `e2e.*` (retrieval and DDPM refinement). The
`order` metadata lists the layer tensors in execution order.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import save_file

from r2diff.model import data as data_io
from r2diff.model.config import RGB_CHANNELS, ModelConfig
from r2diff.model.network import R2DiffNetwork
from r2diff.model.export import make_selftest, write_model_file
from r2diff.model.predict import predict
from r2diff.model.retrieval import PixelIndex, RetrievalRule, SteRetriever, index_features, index_pooled_maps
from r2diff.model.scheduler import Scheduler
from r2diff.model.ste import grid_transform
from r2diff.motion_state import STATE_DIM
from r2diff.schedule import Normaliser, tune

GOLDEN_CONFIG = ModelConfig(
    preset="golden", image_size=32, dims=(8, 16, 32), enc_depths=(1, 2, 1), dec_depths=(1, 2), drop_path_rate=0.0,
    feature_dim=16, num_layers=2, num_heads=2, ff_dim=24, motion_length=6,
    notes="golden: a small random model for parity tests, norms, layer scales and PReLU slopes randomised",
)
STORED_SIZE = 64
INDEX_SIZE = 8
# model.safetensors' motion section: motions of the commanded position, each index entry its own length.
GOLDEN_DURATIONS = np.array([61.0, 99.0, 45.0, 130.0, 77.0, 88.0, 52.0, 140.0])
REFINE_STEP = 4
# model_mean.safetensors: the mean of 3 of the 8 index motions, by feature maps pooled to 8 x 8 cells.
GOLDEN_MEAN_RULE = RetrievalRule("feature-map-mean", neighbours=3, pool=4)
# model_pixels.safetensors: the mean of 3, by pixels pooled to 16 x 16 cells, on the network that centres its
# images and clips their depth: the pixel codes must read the clipped, uncentred pixels.
GOLDEN_PIXELS_RULE = RetrievalRule("pixels-mean", neighbours=3, pool=2)
PIXELS_NETWORK = "model_depth_clip"
DIFFUSION_STEPS = 50
# Model files of the same weights under other options: name -> config change. Only the motion convolution
# adds weights (seeded, see write_golden).
VARIANTS = {"model_basis": {"motion_basis": 3}, "model_sample": {"prediction_type": "sample"},
            "model_v": {"prediction_type": "v_prediction"}, "model_centred": {"center_image": True},
            # Depth clipped at 1.25 m: about half the golden scene's box-averaged depth (0.5-2 m per pixel) is farther.
            "model_depth_clip": {"center_image": True, "depth_clip": 1.25},
            "model_conv": {"motion_conv_kernel": 3},
            "model_spectrum": {"motion_basis": 3, "noise_spectrum": (1.0, 0.4, 0.05)},
            # 4 clamped cubic B-splines without interior knots: the cubic polynomials over the motion.
            "model_bspline": {"motion_basis": 4, "motion_basis_kind": "bspline"},
            # Refinement keeps the first 2 DCT terms of its correction to the retrieved motion.
            "model_correction": {"correction_terms": 2},
            # An RGB-only model: the stem reads the colour channels alone (the first three of the stem's weights).
            "model_rgb": {"in_channels": RGB_CHANNELS}}


def golden_model(seed: int) -> R2DiffNetwork:
    """The random model, with every norm, layer scale and slope moved away from its identity-like init."""
    torch.manual_seed(seed)
    model = R2DiffNetwork(GOLDEN_CONFIG)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (torch.nn.LayerNorm, torch.nn.GroupNorm)):
                module.weight.copy_(torch.rand(module.weight.shape, generator=gen) + 0.5)
                module.bias.copy_(torch.randn(module.bias.shape, generator=gen) * 0.1)
            elif isinstance(module, torch.nn.PReLU):
                module.weight.copy_(torch.rand(module.weight.shape, generator=gen) * 0.3 + 0.1)
        for name, p in model.named_parameters():
            if name.endswith("gamma"):
                p.copy_(torch.rand(p.shape, generator=gen) * 0.8 + 0.2)
    return model.eval()


def _scene(seed: int):
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(INDEX_SIZE + 1, STORED_SIZE, STORED_SIZE, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 2.0, size=(INDEX_SIZE + 1, STORED_SIZE, STORED_SIZE)).astype(np.float32)
    t = GOLDEN_CONFIG.motion_length
    uv = rng.uniform(4, STORED_SIZE - 5, size=(INDEX_SIZE, 1, 2)) + np.cumsum(rng.normal(0, 2, (INDEX_SIZE, t, 2)), axis=1)
    rest = rng.uniform(-1, 1, size=(INDEX_SIZE, t, 8))
    motions = np.concatenate([uv, rest], axis=-1)
    return rgb, depth, motions


def _layer_outputs(model: R2DiffNetwork, image: torch.Tensor, motion: torch.Tensor, steps: torch.Tensor) -> dict:
    names = [n for n, _ in model.named_modules() if _captured(n)]
    out: dict[str, torch.Tensor] = {}
    hooks = [model.get_submodule(n).register_forward_hook(lambda m, i, o, n=n: out.__setitem__(f"layer.{n}", o)) for n in names]
    hooks.append(model.predictor.layers[0].register_forward_pre_hook(lambda m, i: out.__setitem__("tokens", i[0])))
    with torch.no_grad():
        fmap = model.encode(image)
        out["ste"] = model.ste(fmap, motion)
        out["eps"] = model.model_output(fmap, motion, steps)
    for h in hooks:
        h.remove()
    return out


def _captured(name: str) -> bool:
    parts = name.split(".")
    if name in ("enc.stem", "dec.last_upsample", "predictor.motion_embed", "predictor.step_embed"):
        return True
    if len(parts) == 3 and parts[1] in ("downsample_layers", "upsample_layers") or (len(parts) == 3 and parts[1] == "layers"):
        return True
    if len(parts) == 4 and parts[1] == "stages":
        return True
    return len(parts) == 3 and parts[1] == "heads"


def write_golden(directory: str, seed: int = 0) -> list[Path]:
    out_dir = Path(directory)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = golden_model(seed)
    rgb, depth, raw_motions = _scene(seed)
    normaliser = Normaliser.from_motions(raw_motions)
    scale, offset = grid_transform(normaliser.minimum[:2], normaliser.maximum[:2], STORED_SIZE, GOLDEN_CONFIG.image_size)
    model.set_grid_transform(scale, offset)
    motions64 = torch.from_numpy(normaliser.normalise(raw_motions))
    schedule = tune(motions64.numpy(), steps=DIFFUSION_STEPS, lower_beta0=True).schedule
    schedule_info = {"kind": "tuned", "beta0": schedule.beta0, "gamma": schedule.gamma,
                     "beta0_requested": schedule.beta0_requested, "target_alpha_bar": schedule.target_alpha_bar,
                     "refine_step": REFINE_STEP}
    steps = torch.tensor([1, 37])
    written = []
    for dtype, suffix in ((torch.float32, "f32"), (torch.float64, "f64")):
        net = copy.deepcopy(model).to(dtype)
        images = data_io.preprocess_images(rgb, depth, GOLDEN_CONFIG.image_size, dtype)
        index_motions = motions64.to(dtype)
        tensors = {"input.rgb": rgb[-1], "input.depth": depth[-1], "input.image": images[-1:], "input.motion": index_motions[:2],
                   "input.steps": steps}
        layers = _layer_outputs(net, images[-1:].expand(2, -1, -1, -1), index_motions[:2], steps)
        tensors.update(layers)
        feats = index_features(net, images[:-1], index_motions)
        noise = torch.randn((REFINE_STEP + 1, 1, GOLDEN_CONFIG.motion_length, STATE_DIM), generator=torch.Generator().manual_seed(seed + 2))
        pred = predict(net, images[-1:], Scheduler(schedule, "epsilon", dtype), SteRetriever(net, index_motions, feats),
                       n=REFINE_STEP, noise=noise.to(dtype))
        tensors.update({"e2e.index_motions": index_motions, "e2e.index_features": feats, "e2e.noise": noise[:, 0].to(dtype),
                        "e2e.distances": pred.distances, "e2e.retrieved": pred.indices, "e2e.output": pred.motion[0],
                        "e2e.betas": torch.from_numpy(schedule.betas)})
        arrays = {k: (v.detach().contiguous().numpy() if isinstance(v, torch.Tensor) else np.ascontiguousarray(v)) for k, v in tensors.items()}
        meta = {"format_version": "1", "config": GOLDEN_CONFIG.to_json(), "seed": str(seed), "dtype": suffix,
                "order": json.dumps([k for k in layers]), "refine_step": str(REFINE_STEP),
                "stored_image_size": str(STORED_SIZE)}
        path = out_dir / f"layers_{suffix}.safetensors"
        save_file(arrays, str(path), metadata=meta)
        written.append(path)
        if dtype == torch.float32:
            selftest = make_selftest(net, schedule, normaliser, rgb[-1], depth[-1], index_motions, feats, REFINE_STEP, seed + 2)
            camera = {"name": "golden", "intrinsics": np.array([[70.0, 0, 31.5], [0, 70.0, 31.5], [0, 0, 1]]),
                      "extrinsics": np.eye(4), "stored_image_size": STORED_SIZE}
            path = out_dir / "model.safetensors"
            write_model_file(str(path), net, schedule, schedule_info, normaliser, camera, index_motions, feats, selftest,
                             {"golden_seed": seed}, "mocap", GOLDEN_DURATIONS)
            written.append(path)
            pooled = index_pooled_maps(net, images[:-1], GOLDEN_MEAN_RULE.pool)
            selftest = make_selftest(net, schedule, normaliser, rgb[-1], depth[-1], index_motions, feats, REFINE_STEP,
                                     seed + 2, rule=GOLDEN_MEAN_RULE, index_pooled=pooled)
            path = out_dir / "model_mean.safetensors"
            write_model_file(str(path), net, schedule, schedule_info, normaliser, camera, index_motions, feats, selftest,
                             {"golden_seed": seed}, "mocap", GOLDEN_DURATIONS, GOLDEN_MEAN_RULE, pooled)
            written.append(path)
            # The same network under a motion basis, read as predicting the clean motion or v, on centred
            # images, and with a motion convolution; each file's self-test holds the engine to PyTorch. They
            # carry no motion section, as files written before it.
            for name, change in VARIANTS.items():
                torch.manual_seed(seed + 3)  # the weights only a variant has (the motion convolution's)
                variant = R2DiffNetwork(GOLDEN_CONFIG.replace(**change)).use_scheduler(Scheduler(schedule, change.get("prediction_type", "epsilon")))
                weights = net.state_dict()
                if variant.cfg.in_channels == RGB_CHANNELS:
                    weights["enc.stem.0.weight"] = weights["enc.stem.0.weight"][:, :RGB_CHANNELS]
                variant.load_state_dict({**variant.state_dict(), **weights})
                if variant.cfg.center_image:
                    variant.set_image_mean(images[:-1])
                variant.eval()
                selftest = make_selftest(variant, schedule, normaliser, rgb[-1],
                                         depth[-1] if variant.cfg.in_channels != RGB_CHANNELS else None, index_motions,
                                         feats, REFINE_STEP, seed + 2)
                path = out_dir / f"{name}.safetensors"
                write_model_file(str(path), variant, schedule, schedule_info, normaliser, camera, index_motions, feats,
                                 selftest, {"golden_seed": seed})
                written.append(path)
                if name == PIXELS_NETWORK:
                    pixels = PixelIndex.of_images(variant, images[:-1], GOLDEN_PIXELS_RULE.pool)
                    selftest = make_selftest(variant, schedule, normaliser, rgb[-1], depth[-1], index_motions, feats,
                                             REFINE_STEP, seed + 2, rule=GOLDEN_PIXELS_RULE, index_pixels=pixels)
                    path = out_dir / "model_pixels.safetensors"
                    write_model_file(str(path), variant, schedule, schedule_info, normaliser, camera, index_motions,
                                     feats, selftest, {"golden_seed": seed}, "mocap", GOLDEN_DURATIONS,
                                     GOLDEN_PIXELS_RULE, index_pixels=pixels)
                    written.append(path)
    return written

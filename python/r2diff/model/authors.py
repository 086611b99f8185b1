"""A checkpoint of the authors' R2-Diff (Obat2343/R2Diff, `Denoising_Diffusion`) as a run of ours.

docs/architecture.md, "Mapping from the authors' checkpoints", is the table followed here: key renames, the
motion MLP's input columns (they concatenate the state groups in sorted name order), their stored position
table (checked against ours, then dropped: ours is computed), their normalisation (only u, v, by the image
side; the other dimensions raw) and their row 6-D rotation (config rotation_6d = "rows", converted by the
normaliser). The DDPM schedule is rebuilt from the forward_config.json their training script writes.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import torch

from r2diff.errors import InputError
from r2diff.model.config import ModelConfig, preset
from r2diff.model.network import R2DiffNetwork, position_encoding
from r2diff.model.ste import grid_transform
from r2diff.motion_state import GRIP, ROT, ROTATION_ROWS, STATE_DIM, UV, Z
from r2diff.schedule import Normaliser, Schedule, ddpm_schedule

# Their motion MLP reads the state groups concatenated in sorted key order: grasp_state, rotation, uv, z.
# Input column j of their first Linear holds our state dimension AUTHORS_COLUMNS[j].
AUTHORS_COLUMNS = (GRIP, *range(ROT.start, ROT.stop), UV.start, UV.start + 1, Z)
MOTION_INPUT = "predictor.motion_embed.0.weight"
POSITION_TABLE = "predictor.sequence_pos_encoder.pe"
# Buffers of ours that their network does not have: set from the normaliser instead.
NOT_IN_AUTHORS = ("grid_scale", "grid_offset")
# Their key prefix -> ours; every other key is equal by name.
KEY_RENAMES = (
    (re.compile(r"^dec\.stages\.(\d+)\.0\.conv\."), r"dec.stages.\1.0."),
    (re.compile(r"^predictor\.query_emb_model\.query_emb_model\."), "predictor.motion_embed."),
    (re.compile(r"^predictor\.steps_encoder\.linear_layer\."), "predictor.step_embed."),
    (re.compile(r"^predictor\.seqTransEncoder\.layers\."), "predictor.layers."),
    (re.compile(r"^predictor\.output_module_dict\."), "predictor.heads."),
)
# Their position table is float32 math; ours is float64 rounded to float32.
POSITION_TOLERANCE = 1e-4
AUTHORS_IMAGE_SIZE = 256
AUTHORS_MOTION_LENGTH = 101


def our_key(theirs: str) -> str:
    for pattern, replacement in KEY_RENAMES:
        if pattern.match(theirs):
            return pattern.sub(replacement, theirs, count=1)
    return theirs


def read_authors_checkpoint(path: str) -> tuple[dict[str, torch.Tensor], dict]:
    """The state_dict of their checkpoint file (their save_checkpoint writes it under 'model', beside
    'optimizer', 'epoch' and 'iteration'; a bare state_dict is taken too) and what else it says."""
    if not Path(path).is_file():
        raise InputError(f"{path}: no such checkpoint file")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # pickle, zip and torch errors alike: not a checkpoint we can read safely
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise InputError(f"{path}: not a PyTorch checkpoint torch.load can read with weights_only=True ({first})") from None
    if isinstance(raw, dict) and isinstance(raw.get("model"), dict):
        state, info = raw["model"], {k: raw[k] for k in ("epoch", "iteration") if k in raw}
    elif isinstance(raw, dict) and raw and all(isinstance(v, torch.Tensor) for v in raw.values()):
        state, info = raw, {}
    else:
        raise InputError(f"{path}: neither the authors' checkpoint (a dict with 'model') nor a state_dict")
    # Saved from nn.DataParallel: every key starts with 'module.'.
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return dict(state), info


def authors_config(motion_length: int = AUTHORS_MOTION_LENGTH) -> ModelConfig:
    """Their network is our paper preset; it reads the 6-D rotation as rows."""
    return preset("paper", motion_length=motion_length, rotation_6d=ROTATION_ROWS)


def state_dict_from_authors(theirs: dict[str, torch.Tensor], cfg: ModelConfig, source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Their state_dict in our names and layout, without grid_scale / grid_offset. Refuses, naming the key,
    one that ours does not have, a shape that differs, or a key of ours that theirs lacks."""
    expected = {k: v.shape for k, v in R2DiffNetwork(cfg).state_dict().items() if k not in NOT_IN_AUTHORS}
    ours: dict[str, torch.Tensor] = {}
    if POSITION_TABLE not in theirs:
        raise InputError(f"{source}: key {POSITION_TABLE!r} (their stored position table) is missing")
    for key, value in theirs.items():
        if key == POSITION_TABLE:
            check_position_table(value, cfg, source)
            continue
        name = our_key(key)
        if name not in expected:
            raise InputError(f"{source}: key {key!r} is not a parameter of the authors' R2-Diff network (paper preset)")
        if tuple(value.shape) != tuple(expected[name]):
            raise InputError(f"{source}: key {key!r} has shape {tuple(value.shape)}, the paper preset needs {tuple(expected[name])}")
        ours[name] = value.detach().to(torch.float32).clone()
    missing = [k for k in expected if k not in ours]
    if missing:
        inverse = {our_key(k): k for k in theirs}
        raise InputError(f"{source}: {len(missing)} keys of the authors' network are missing, first {inverse.get(missing[0], missing[0])!r} "
                         f"(ours {missing[0]!r})")
    # Their column j is our state dimension AUTHORS_COLUMNS[j]: put each column in our place.
    reordered = torch.empty_like(ours[MOTION_INPUT])
    reordered[:, list(AUTHORS_COLUMNS)] = ours[MOTION_INPUT]
    ours[MOTION_INPUT] = reordered
    return ours


def check_position_table(pe: torch.Tensor, cfg: ModelConfig, source: str) -> None:
    """Their `pe` buffer (max_len, 1, d) must be the interleaved sinusoid table ours computes."""
    d, needed = cfg.feature_dim, cfg.motion_length + 1
    if pe.dim() != 3 or pe.shape[1] != 1 or pe.shape[2] != d or pe.shape[0] < needed:
        raise InputError(f"{source}: key {POSITION_TABLE!r} has shape {tuple(pe.shape)}, expected (L >= {needed}, 1, {d})")
    ours = position_encoding(needed, d, cfg.pos_max_period, torch.float64)
    error = float((pe[:needed, 0].to(torch.float64) - ours).abs().max())
    if not error <= POSITION_TOLERANCE:
        raise InputError(f"{source}: key {POSITION_TABLE!r} differs from the sinusoid position table by {error:.3g} "
                         f"(tolerance {POSITION_TOLERANCE}); this is not the authors' position encoding")


def authors_schedule(forward_config: dict, source: str = "forward_config.json") -> tuple[Schedule, dict]:
    """Their DDPM schedule from their forward_config.json: 'normal' (max_steps, start, end: betas linear from
    start to end) or 'improved' (max_steps, s, bias: the offset cosine alpha_bar), in their float32 math."""
    try:
        steps = int(forward_config["max_steps"])
        if "end" in forward_config:
            start, end = float(forward_config["start"]), float(forward_config["end"])
            betas = torch.abs(torch.cat([torch.tensor([0.0]), torch.linspace(start, end, steps)]))
            info = {"kind": "authors-linear", "beta_start": start, "beta_end": end}
        elif "bias" in forward_config:
            s, bias = float(forward_config["s"]), float(forward_config["bias"])
            t = torch.arange(0, steps + 1) / steps
            f = torch.cos((t + s) / (1 + s) * (math.pi / 2)) ** 2
            alpha_bar = bias + (1 - bias) * (f / f[0])
            betas = torch.clip(1 - alpha_bar / torch.cat([torch.tensor([1.0]), alpha_bar[:-1]]), max=0.9999)
            info = {"kind": "authors-cosine", "s": s, "bias": bias}
        else:
            raise KeyError("end (normal) or bias (improved)")
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"{source}: not the authors' forward_config.json (max_steps with start/end or s/bias): {error}") from None
    try:
        schedule = ddpm_schedule(betas.to(torch.float64).numpy(), info["kind"])
    except ValueError as error:
        raise InputError(f"{source}: {error}") from None
    info.update(steps=schedule.steps, alpha_bar_N=schedule.alpha_bar_N)
    return schedule, info


def authors_normaliser(stored_image_size: int, image_size: int = AUTHORS_IMAGE_SIZE) -> Normaliser:
    """Their normalisation in ours: u, v -> 2 u / (S - 1) - 1 over the network image (the stored pixels of the
    first and last network pixel centres map to -1 and 1), every other dimension passed as it is."""
    if stored_image_size < image_size or stored_image_size % image_size:
        raise InputError(f"stored image size {stored_image_size} is not a multiple of the authors' {image_size} px input")
    f = stored_image_size // image_size
    minimum, maximum = -np.ones(STATE_DIM), np.ones(STATE_DIM)
    minimum[UV] = (f - 1) / 2.0
    maximum[UV] = f * (image_size - 1) + (f - 1) / 2.0
    return Normaliser(minimum, maximum, ROTATION_ROWS)


def import_checkpoint(checkpoint: str, forward_config: str, out: str, motion_length: int = AUTHORS_MOTION_LENGTH,
                      stored_image_size: int = AUTHORS_IMAGE_SIZE) -> Path:
    """Write OUT/checkpoint.pt and OUT/run.json: the imported network as a run that `r2diff export` turns into
    a model file. Returns OUT/checkpoint.pt."""
    from r2diff.model.train import CHECKPOINT, atomic_save

    theirs, info = read_authors_checkpoint(checkpoint)
    if not Path(forward_config).is_file():
        raise InputError(f"{forward_config}: no such file (their training run writes forward_config.json beside its model/ folder)")
    try:
        forward = json.loads(Path(forward_config).read_text())
    except json.JSONDecodeError as error:
        raise InputError(f"{forward_config}: not JSON ({error})") from None
    schedule, schedule_info = authors_schedule(forward, forward_config)
    cfg = authors_config(motion_length)
    state = state_dict_from_authors(theirs, cfg, checkpoint)
    normaliser = authors_normaliser(stored_image_size, cfg.image_size)
    scale, offset = grid_transform(normaliser.minimum[:2], normaliser.maximum[:2], stored_image_size, cfg.image_size)
    if not (np.allclose(scale, 1.0, atol=1e-12) and np.allclose(offset, 0.0, atol=1e-12)):
        raise AssertionError(f"their normalisation must be the grid coordinate itself, got scale {scale}, offset {offset}")
    state["grid_scale"], state["grid_offset"] = torch.ones(2), torch.zeros(2)
    imported = {"checkpoint": str(Path(checkpoint).resolve()), "forward_config": forward, "stored_image_size": stored_image_size,
                **{f"authors_{k}": int(v) for k, v in info.items()}}
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / CHECKPOINT
    atomic_save({"iteration": int(info.get("iteration", 0)), "config": cfg.to_dict(), "model": state, "ema": state,
                 "schedule": schedule_info, "betas": torch.from_numpy(schedule.betas),
                 "normaliser_min": torch.from_numpy(normaliser.minimum), "normaliser_max": torch.from_numpy(normaliser.maximum),
                 "options": {}, "imported": imported}, path)
    (out_dir / "run.json").write_text(json.dumps({"imported": imported, "config": cfg.to_dict(), "schedule": schedule_info},
                                                 indent=2, default=str))
    return path

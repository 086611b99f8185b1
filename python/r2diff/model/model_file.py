"""Reading a model file's header and single tensors without PyTorch (docs/model-format.md): the one place
that decodes the safetensors metadata. r2diff.model.export builds the whole PyTorch model on top of it."""

from __future__ import annotations

import json
import os

import numpy as np
from safetensors import safe_open

from r2diff.errors import InputError

FORMAT_VERSION = "1"
# The fields of each metadata section the loaders read, (required, optional), as the engine's Model checks them
# (include/r2diff/model.hpp, check_section_fields): an unknown or missing field would otherwise fall back to a
# default and change the prediction without a word. `schedule` and `training` keep free provenance fields.
SECTION_FIELDS = {
    "normaliser": (("min", "max"), ()),
    "camera": (("intrinsics", "extrinsics"), ("name", "stored_image_size")),
    "preprocess": (("stored_image_size",), ("network_image_size", "box_factor", "rgb_scale", "depth")),
    "retrieval": (("count", "motions", "features"),
                  ("distance", "rule", "neighbours", "pool", "pooled_maps", "pixel_codes", "pixel_mean", "pixel_std")),
    "selftest": (("refine_step", "retrieved_index", "tolerance"), ("mode", "top_k", "neighbours")),
    "motion": (("point",), ("durations",)),
}
REQUIRED_SECTIONS = ("config", "schedule", "normaliser", "camera", "preprocess", "retrieval", "selftest")


def check_sections(path: str, meta: dict) -> None:
    """Every section the loaders need is there, an object with its required fields and no unknown ones."""
    for name in REQUIRED_SECTIONS:
        if name not in meta:
            raise InputError(f"{path}: missing metadata field '{name}'")
    for name, (required, optional) in SECTION_FIELDS.items():
        if name not in meta:
            continue
        section, where = meta[name], f"{path}: metadata field '{name}'"
        if not isinstance(section, dict):
            raise InputError(f"{where} is not a JSON object")
        for key in section:
            if key not in required and key not in optional:
                raise InputError(f"{where} has an unknown field '{key}' (known: {', '.join((*required, *optional))})")
        for key in required:
            if key not in section:
                raise InputError(f"{where} lacks its field '{key}'")


def read_metadata(path: str) -> dict:
    """The metadata, each JSON entry decoded; a file that is not a model file of this format is an InputError."""
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, not a model file")
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such model file (r2diff export writes one)")
    try:
        with safe_open(path, "np") as f:
            raw = f.metadata() or {}
    except Exception as err:  # safetensors raises its own error types for a corrupt header
        raise InputError(f"{path}: not a safetensors model file ({err})") from None
    if raw.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{path}: format_version {raw.get('format_version')!r}, this reader knows {FORMAT_VERSION!r}")
    meta = {}
    for key, value in raw.items():
        try:
            meta[key] = json.loads(value) if key != "format_version" else value
        except ValueError:
            raise InputError(f"{path}: metadata field '{key}' is not valid JSON") from None
    check_sections(path, meta)
    return meta


def permissions_as_open(path: str) -> None:
    """Give a file the permissions open() would (0666 less the umask): safetensors writes its files 0600."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def read_tensor(path: str, name: str) -> np.ndarray:
    with safe_open(path, "np") as f:
        return f.get_tensor(name)


def alpha_bar_N(path: str) -> float:
    """alpha_bar_N of a model file's schedule."""
    return float(np.prod(1.0 - read_tensor(path, "schedule.betas").astype(np.float64)))

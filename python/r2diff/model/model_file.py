"""Reading a model file's header and single tensors without PyTorch (docs/model-format.md): the one place
that decodes the safetensors metadata. r2diff.model.export builds the whole PyTorch model on top of it."""

from __future__ import annotations

import json
import os

import numpy as np
from safetensors import safe_open

from r2diff.errors import InputError

FORMAT_VERSION = "1"


def read_metadata(path: str) -> dict:
    """The metadata, each JSON entry decoded; a file that is not a model file of this format is an InputError."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such model file (r2diff export writes one)")
    try:
        with safe_open(path, "np") as f:
            raw = f.metadata() or {}
    except Exception as err:  # safetensors raises its own error types for a corrupt header
        raise InputError(f"{path}: not a safetensors model file ({err})") from None
    if raw.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{path}: format_version {raw.get('format_version')!r}, this reader knows {FORMAT_VERSION!r}")
    return {k: json.loads(v) if k != "format_version" else v for k, v in raw.items()}


def read_tensor(path: str, name: str) -> np.ndarray:
    with safe_open(path, "np") as f:
        return f.get_tensor(name)


def alpha_bar_N(path: str) -> float:
    """alpha_bar_N of a model file's schedule."""
    return float(np.prod(1.0 - read_tensor(path, "schedule.betas").astype(np.float64)))

"""Learned baselines of the evaluation (issue: Evaluation on Meta-World), each trained on a dataset's train split.

Every baseline module offers the same two things, so `r2diff eval` treats them alike (and `r2diff baseline
KIND`, in r2diff.commands.baseline, trains each):

- ``train(opts)``: train on ``opts.data`` into ``opts.out`` (atomic checkpoints, ``resume`` continues to the
  same weights), writing ``baseline.json`` (kind, options, normaliser, image size) next to the checkpoint;
- ``load(run_dir)``: the trained policy, an object with ``predict(image, generator) -> Prediction`` (a (T, 10)
  normalised motion, and the training episodes it was retrieved from, if any) for one preprocessed image
  ``(1, 4, S, S)`` (r2diff.model.data.preprocess_images), an ``image_size`` and a ``normaliser``
  (r2diff.schedule.Normaliser) that maps the motion back to the dataset's units.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

# kind -> the module that trains and loads it; its `r2diff eval` method has the kind's name and reads
# `--<kind>-run`.
MODULES = {"rt1": "r2diff.baselines.rt1", "vinn": "r2diff.baselines.vinn", "dmo-ebm": "r2diff.baselines.dmo_ebm",
           "dp": "r2diff.baselines.diffusion_policy"}
KINDS = tuple(MODULES)
# The suite's default training iterations of each kind (a smoke-sized budget; the results' commands set their own).
BASELINE_ITERATIONS = {"rt1": 150, "vinn": 60, "dmo-ebm": 150, "dp": 150}
RUN_INFO = "baseline.json"


def trained_episodes(run_dir: str) -> int:
    """How many leading train episodes the baseline in RUN_DIR trained on: its validation episodes follow them."""
    with open(os.path.join(run_dir, RUN_INFO)) as f:
        dataset = json.load(f).get("dataset", {})
    if "train_episodes" not in dataset:
        raise ValueError(f"{os.path.join(run_dir, RUN_INFO)} does not say how many episodes it trained on")
    return int(dataset["train_episodes"])


@dataclass
class Prediction:
    motion: "torch.Tensor"  # (T, 10), normalised
    # The training episodes the motion was retrieved from, nearest first (None: it was retrieved from none).
    neighbours: list[int] | None = None
    # Env steps it is executed over, from the run's own training episodes: the mean of its neighbours' demonstration
    # lengths, as R2-Diff's retrieved starts, or the training split's upper median (the engine's fallback).
    duration: float | None = None


def load(run_dir: str):
    """The trained baseline in RUN_DIR, whichever kind its baseline.json names."""
    import importlib

    path = os.path.join(run_dir, RUN_INFO)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir}: no {RUN_INFO} (train it with `r2diff baseline {'|'.join(KINDS)}`)")
    with open(path) as f:
        kind = json.load(f)["kind"]
    if kind not in MODULES:
        raise ValueError(f"{path}: unknown baseline kind {kind!r}; known: {', '.join(KINDS)}")
    return importlib.import_module(MODULES[kind]).load(run_dir)


@dataclass
class BaselineOptions:
    """Options every baseline trainer takes, named as in `r2diff train`; each kind subclasses it, overriding
    the defaults that differ (iterations, lr) and adding its own."""

    data: str
    out: str
    iterations: int = 1000
    batch_size: int = 64
    lr: float = 1e-4
    seed: int = 0
    image_size: int = 64
    checkpoint_every: int = 100
    max_minutes: float | None = None
    limit_episodes: int | None = None
    # Train episodes after the first limit_episodes, held out: their loss is logged at every checkpoint.
    val_episodes: int = 0
    resume: bool = False
    progress: bool = True
    threads: int = 1  # torch CPU threads, as --threads
    # Metres the encoder clips depth at (R2-Diff's ModelConfig.depth_clip); None: the training motions' workspace
    # (data_io.workspace_depth), as r2diff train's default; 0: depth as rendered.
    depth_clip: float | None = None

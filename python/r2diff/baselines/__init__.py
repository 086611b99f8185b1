"""Learned baselines of the evaluation (issue: Evaluation on Meta-World), each trained on a dataset's train split.

Every baseline module offers the same three things, so `r2diff eval` treats them alike:

- ``train(opts)``: train on ``opts.data`` into ``opts.out`` (atomic checkpoints, ``resume`` continues to the
  same weights), writing ``baseline.json`` (kind, options, normaliser, image size) next to the checkpoint;
- ``load(run_dir)``: the trained policy, an object with ``predict(image, generator) -> (T, 10)`` normalised
  motion for one preprocessed image ``(1, 4, S, S)`` (r2diff.model.data.preprocess_images) and a
  ``normaliser`` (r2diff.schedule.Normaliser) that maps it back to the dataset's units;
- ``register(subparsers)``: its ``r2diff baseline <kind>`` training command.
"""

from __future__ import annotations

import json
import os

KINDS = ("dp", "vinn")
RUN_INFO = "baseline.json"


def load(run_dir: str):
    """The trained baseline in RUN_DIR, whichever kind its baseline.json names."""
    path = os.path.join(run_dir, RUN_INFO)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir}: no {RUN_INFO} (train it with `r2diff baseline dp|vinn`)")
    with open(path) as f:
        kind = json.load(f)["kind"]
    if kind == "dp":
        from r2diff.baselines import diffusion_policy as module
    elif kind == "vinn":
        from r2diff.baselines import vinn as module
    else:
        raise ValueError(f"{path}: unknown baseline kind {kind!r}; known: {', '.join(KINDS)}")
    return module.load(run_dir)

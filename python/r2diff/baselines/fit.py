"""The training loop the learned baselines share: optimisation steps to a fixed count (or a wall-clock cap), a
CSV log with the validation loss at every checkpoint, atomic checkpoints a resumed run continues from.

A baseline supplies one optimisation step, a checkpoint writer and, when it holds out validation episodes
(`--val-episodes`), a deterministic validation loss: the suite judges from it whether a run reached its plateau.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from r2diff.model import data as data_io
from r2diff.model.config import is_depth_clip
from r2diff.model.train_log import LOG_CSV, CpuBudget, append_csv, truncate_csv

CSV_FIELDS = ["iteration", "loss", "val_loss", "s_per_it", "elapsed_s", "cpu_s"]


@dataclass
class FitResult:
    iteration: int
    last_loss: float
    val_loss: float  # at the last checkpoint; nan without validation episodes
    seconds_per_iteration: float
    wall_s: float


def fit(opts, out: Path, iteration: int, step: Callable[[], float], checkpoint: Callable[[int], None],
        validate: Callable[[], float] | None, desc: str) -> FitResult:
    """Run `step` (one optimisation step, returning its loss) from `iteration` to opts.iterations, or until
    opts.max_minutes of one core for the whole run (CpuBudget: a resumed run's earlier segments included),
    logging every step and checkpointing every opts.checkpoint_every steps and at the end.

    A non-finite loss stops the run with a FloatingPointError before anything of that step is saved.
    """
    kept = truncate_csv(out / LOG_CSV, iteration, CSV_FIELDS)  # drops rows past the checkpoint (all, when fresh)
    start = time.perf_counter()
    budget = CpuBudget(opts.max_minutes, kept)
    rows: list[dict] = []
    last_loss = val_loss = float("nan")
    steps_run = 0
    bar = tqdm(total=opts.iterations, initial=iteration, desc=desc, unit="it", disable=not opts.progress, dynamic_ncols=True)
    while iteration < opts.iterations:
        t0 = time.perf_counter()
        loss = step()
        if not math.isfinite(loss):
            raise FloatingPointError(f"{desc}: loss is {loss} at iteration {iteration + 1}; try a lower --lr (now {opts.lr:g})")
        iteration += 1
        steps_run += 1
        last_loss = loss
        now = time.perf_counter()
        row = {"iteration": iteration, "loss": f"{loss:.6g}", "val_loss": "", "s_per_it": f"{now - t0:.3f}",
               "elapsed_s": f"{now - start:.1f}", "cpu_s": f"{budget.used_s():.1f}"}
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}")
        stop = budget.spent()
        if iteration % opts.checkpoint_every == 0 or iteration == opts.iterations or stop:
            if validate is not None:
                val_loss = validate()
                row["val_loss"] = f"{val_loss:.6g}"
            rows.append(row)
            append_csv(out / LOG_CSV, rows, CSV_FIELDS)
            rows = []
            checkpoint(iteration)
        else:
            rows.append(row)
        if stop:
            break
    bar.close()
    wall = time.perf_counter() - start
    return FitResult(iteration, last_loss, val_loss, wall / steps_run if steps_run else float("nan"), wall)


def resumed_checkpoint(ckpt_path: Path, opts, keys: tuple[str, ...]) -> dict:
    """The training state `--resume` continues from: a missing checkpoint, or one whose options named in `keys`
    differ from this run's, is an error that names them."""
    if not ckpt_path.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
    ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    differ = [key for key in keys if ckpt["options"].get(key) != getattr(opts, key)]
    if differ:
        raise ValueError(f"--resume: {', '.join(differ)} differ from the checkpoint's ({ckpt_path})")
    return ckpt


def depth_clip_for(opts, motions) -> float:
    """The depth a baseline's encoder clips at: opts.depth_clip, or R2-Diff's rule on the training motions (raw
    (E, T, 10)) when it is None, so that every method sees the same image."""
    if opts.depth_clip is None:
        return data_io.workspace_depth(motions)
    if not is_depth_clip(opts.depth_clip):
        raise ValueError(f"--depth-clip must be a finite number of metres >= 0 (0: no clip), got {opts.depth_clip}")
    return float(opts.depth_clip)


def validation_split(opts, image_size: int, train_count: int) -> data_io.Split | None:
    """The opts.val_episodes train episodes after the `train_count` a run trains on, or None without them."""
    if not opts.val_episodes:
        return None
    split = data_io.read_validation(opts.data, image_size, train_count, opts.val_episodes)
    if len(split.motions) < opts.val_episodes:
        raise ValueError(f"{opts.data}: --val-episodes {opts.val_episodes} after the {train_count} training episodes, "
                         f"but the train split holds only {len(split.motions)} more")
    return split

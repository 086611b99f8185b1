"""The CSV log a training run writes beside its checkpoint (one row per logged step, `elapsed_s` counted from the
start of its process), and the wall-clock cap read from it: the R2-Diff trainer and the baselines share both.
Free of torch, so that the suite reads logs without loading it."""

from __future__ import annotations

import csv
from pathlib import Path

LOG_CSV = "train.csv"


def append_csv(path: Path, rows: list[dict], fields: list[str]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        if new:
            writer.writeheader()
        writer.writerows(rows)


def truncate_csv(path: Path, iteration: int, fields: list[str]) -> list[dict]:
    """Drop rows logged after the checkpoint a resumed run restarts from (all of them for a fresh run); the rows
    kept."""
    if not path.exists():
        return []
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["iteration"]) <= iteration]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    return rows


def logged_seconds(rows: list[dict]) -> float:
    """The wall seconds a training log covers: elapsed_s restarts with each process of a resumed run, so the
    total is the sum of each segment's last elapsed_s."""
    elapsed = [float(r["elapsed_s"]) for r in rows if r.get("elapsed_s")]
    return sum(a for a, b in zip(elapsed, elapsed[1:] + [0.0]) if b < a)


def deadline_after(start: float, max_minutes: float | None, earlier_s: float) -> float | None:
    """When a run started at `start` must stop: --max-minutes caps the whole run, so the earlier segments of a
    resumed run (earlier_s, their logged seconds) count against it."""
    return start + 60 * max_minutes - earlier_s if max_minutes else None

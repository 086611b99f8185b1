"""The CSV log a training run writes beside its checkpoint (one row per logged step, `elapsed_s` and, for the
baselines, `cpu_s` counted from the start of its process), and the time cap read from it: the R2-Diff trainer caps
wall clock, the CPU-only baselines their CPU time. Free of torch, so that the suite reads logs without loading it."""

from __future__ import annotations

import csv
import time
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


def logged_seconds(rows: list[dict], clock: str = "elapsed_s") -> float:
    """The seconds a training log covers: its columns restart with each process of a resumed run, so the total is
    the sum of each segment's last value. `clock` "cpu_s" counts, in a segment that logs it, the process's CPU
    seconds, and the wall seconds (elapsed_s) of a segment that does not."""
    total, last = 0.0, None
    for row in rows:
        if not row.get("elapsed_s"):
            continue
        if last is not None and float(row["elapsed_s"]) < float(last["elapsed_s"]):  # a new process
            total += _segment_seconds(last, clock)
        last = row
    return total + (_segment_seconds(last, clock) if last is not None else 0.0)


def _segment_seconds(row: dict, clock: str) -> float:
    return float(row[clock]) if row.get(clock) else float(row["elapsed_s"])


class CpuBudget:
    """--max-minutes as minutes of one core for a whole run: the CPU seconds of this process (so a run paused with
    SIGSTOP, or waiting for a crowded core, is not charged for time it did not compute; a run of N threads is
    charged N core-minutes a minute) plus those a resumed run's earlier segments logged."""

    def __init__(self, max_minutes: float | None, earlier_rows: list[dict]):
        self.limit_s = 60 * max_minutes if max_minutes else None
        self.earlier_s = logged_seconds(earlier_rows, "cpu_s")
        self.start = time.process_time()

    def used_s(self) -> float:
        """CPU seconds of this segment."""
        return time.process_time() - self.start

    def spent(self) -> bool:
        return self.limit_s is not None and self.earlier_s + self.used_s() > self.limit_s


def deadline_after(start: float, max_minutes: float | None, earlier_s: float) -> float | None:
    """When a run started at `start` must stop: --max-minutes caps the whole run, so the earlier segments of a
    resumed run (earlier_s, their logged seconds) count against it."""
    return start + 60 * max_minutes - earlier_s if max_minutes else None

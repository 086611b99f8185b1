"""A training run killed mid-way and resumed ends with the same weights as an uninterrupted run."""

import csv
import json
import signal
import subprocess
import sys
import time

import pytest
import torch

from r2diff.model.synthetic import write_synthetic_dataset

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}


def _train_cmd(data, out, iterations, *extra):
    return [sys.executable, "-m", "r2diff.cli", "train", "--data", str(data), "--out", str(out), "--iterations", str(iterations),
            "--batch-size", "4", "--checkpoint-every", "3", "--log-every", "1", "--diffusion-steps", "50", "--seed", "3",
            "--threads", "1", "--no-progress", "--model-config", json.dumps(TINY), *extra]


def _load(run):
    return torch.load(run / "checkpoint.pt", map_location="cpu", weights_only=False)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_synthetic_dataset(str(tmp_path_factory.mktemp("data") / "syn.h5"), train=12, test=4, image_size=32, motion_length=8)


def test_killed_and_resumed_run_matches_uninterrupted(dataset, tmp_path):
    killed = tmp_path / "killed"
    proc = subprocess.Popen(_train_cmd(dataset, killed, 100000), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while not (killed / "checkpoint.pt").exists():
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.time() < deadline, "no checkpoint within 120 s"
        time.sleep(0.05)
    time.sleep(0.3)  # let it run on past the checkpoint, so the kill lands mid-way between two
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    reached = _load(killed)["iteration"]
    assert 3 <= reached < 100000 and reached % 3 == 0
    final = reached + 4
    subprocess.run(_train_cmd(dataset, killed, final, "--resume"), check=True, capture_output=True)
    fresh = tmp_path / "fresh"
    subprocess.run(_train_cmd(dataset, fresh, final), check=True, capture_output=True)
    a, b = _load(killed), _load(fresh)
    assert a["iteration"] == b["iteration"] == final
    for part in ("model", "ema"):
        assert a[part].keys() == b[part].keys()
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs after resume"
    # The log of the resumed run has each iteration once, in order.
    with open(killed / "train.csv", newline="") as f:
        its = [int(r["iteration"]) for r in csv.DictReader(f)]
    assert its == list(range(1, final + 1))


def test_resume_without_checkpoint_is_a_clear_error(dataset, tmp_path):
    result = subprocess.run(_train_cmd(dataset, tmp_path / "none", 5, "--resume"), capture_output=True, text=True)
    assert result.returncode != 0 and "no checkpoint" in result.stderr


def _lr_column(run):
    with open(run / "train.csv", newline="") as f:
        return {int(r["iteration"]): float(r["lr"]) for r in csv.DictReader(f)}


def test_cosine_schedule_resumes_to_the_same_weights_and_follows_the_formula(dataset, tmp_path):
    import math

    stopped, fresh = tmp_path / "stopped", tmp_path / "fresh"
    cosine = ["--lr-schedule", "cosine", "--lr", "0.002"]
    # A deadline that has passed after the first step stops the run there, with a checkpoint.
    subprocess.run(_train_cmd(dataset, stopped, 8, *cosine, "--max-minutes", "1e-9"), check=True, capture_output=True)
    assert _load(stopped)["iteration"] == 1
    subprocess.run(_train_cmd(dataset, stopped, 8, *cosine, "--resume"), check=True, capture_output=True)
    subprocess.run(_train_cmd(dataset, fresh, 8, *cosine), check=True, capture_output=True)
    a, b = _load(stopped), _load(fresh)
    for part in ("model", "ema"):
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key]), f"{part}.{key} differs after resume"
    lrs = _lr_column(fresh)
    assert lrs == _lr_column(stopped)
    for i, lr in lrs.items():  # the lr logged after step i is the one the next step uses
        assert lr == pytest.approx(0.002 * (1 + math.cos(math.pi * i / 8)) / 2, rel=1e-5, abs=1e-12)


def test_cosine_run_refuses_a_changed_budget_or_schedule(dataset, tmp_path):
    run = tmp_path / "run"
    subprocess.run(_train_cmd(dataset, run, 3, "--lr-schedule", "cosine"), check=True, capture_output=True)
    longer = subprocess.run(_train_cmd(dataset, run, 6, "--lr-schedule", "cosine", "--resume"), capture_output=True, text=True)
    assert longer.returncode != 0 and "spans the run's --iterations" in longer.stderr
    other = subprocess.run(_train_cmd(dataset, run, 3, "--resume"), capture_output=True, text=True)
    assert other.returncode != 0 and "--lr-schedule cosine" in other.stderr

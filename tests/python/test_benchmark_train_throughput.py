"""benchmarks/train_throughput.py times the trainer's iteration and updates the network it times."""

import importlib.util
from pathlib import Path

import torch

from r2diff.model.config import preset

ROOT = Path(__file__).resolve().parents[2]


def test_timed_iterations_train_the_network(monkeypatch):
    spec = importlib.util.spec_from_file_location("train_throughput", ROOT / "benchmarks" / "train_throughput.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    cfg = preset("cpu", image_size=32, feature_dim=16, num_layers=1, num_heads=2, ff_dim=32, motion_length=12, motion_basis=4)
    steps = []
    real_step = torch.optim.Adam.step
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, *a, **k: (steps.append(1), real_step(self, *a, **k))[1])
    times = bench.iteration_seconds(cfg, batch=2, iterations=2, compiled=False, warmup=1)
    assert len(times) == 2 and all(t > 0 for t in times)
    assert len(steps) == 3  # warm-up and timed iterations each take an optimiser step

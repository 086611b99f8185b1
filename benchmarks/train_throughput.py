"""Training samples per second of a preset on this machine: what a recipe's iteration budget costs.

  python benchmarks/train_throughput.py [--preset cpu] [--model-config '{"num_layers": 4}'] [--threads 1 2]
      [--batch-size 64] [--iterations 20] [--compile]

Times the trainer's own iteration (model/train.py's optimisation_step: noising, forward through the image encoder and STE patch
sampling, the loss, backward, Adam and the EMA update) on random images and motions of the preset's shapes,
T = 100, after warm-up iterations, for each torch thread count, eager and (with --compile) under
torch.compile. Prints the median seconds per iteration and samples/s. The load average before the run is
printed: figures are only comparable on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import time

import torch

from r2diff.model.config import PRESETS, preset
from r2diff.model.network import R2DiffNetwork
from r2diff.model.scheduler import Scheduler
from r2diff.model.train import ema_update, optimisation_step
from r2diff.schedule import linear_schedule


def iteration_seconds(cfg, batch: int, iterations: int, compiled: bool, warmup: int = 3) -> list[float]:
    torch.manual_seed(0)
    scheduler = Scheduler(linear_schedule(1000), cfg.prediction_type)
    model = R2DiffNetwork(cfg).use_scheduler(scheduler).train()
    ema = copy.deepcopy(model).eval().requires_grad_(False)
    net = torch.compile(model) if compiled else model
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    images = torch.rand(batch, cfg.in_channels, cfg.image_size, cfg.image_size)
    motions = torch.rand(batch, cfg.motion_length, cfg.state_dim) * 2 - 1
    times = []
    for i in range(warmup + iterations):
        start = time.perf_counter()
        x0 = model.project(motions)
        steps = torch.randint(1, 1001, (batch,))
        eps = model.project(torch.randn(x0.shape))
        optimisation_step(net, scheduler, optimizer, images, x0, eps, steps)
        ema_update(ema, model, 0.999, i)
        if i >= warmup:
            times.append(time.perf_counter() - start)
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="architecture preset")
    p.add_argument("--model-config", default="{}", help="JSON object of ModelConfig overrides, e.g. '{\"num_layers\": 4}'")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to time")
    p.add_argument("--batch-size", type=int, default=64, help="motions per iteration (r2diff train's default)")
    p.add_argument("--iterations", type=int, default=20, help="timed iterations per setting (after 3 warm-up ones)")
    p.add_argument("--compile", action="store_true", help="also time the network under torch.compile")
    args = p.parse_args()
    cfg = preset(args.preset, motion_length=100, **json.loads(args.model_config))
    load = os.getloadavg()
    print(f"preset {args.preset} {args.model_config}: d {cfg.feature_dim}, {cfg.num_layers} layers, ff {cfg.ff_dim}, "
          f"{cfg.image_size} px, dims {list(cfg.dims)}, batch {args.batch_size}, T {cfg.motion_length}; torch {torch.__version__}; "
          f"load average before {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f}")
    for compiled in (False, True) if args.compile else (False,):
        for threads in args.threads:
            torch.set_num_threads(threads)
            times = iteration_seconds(cfg, args.batch_size, args.iterations, compiled)
            median = statistics.median(times)
            print(f"  {'compiled' if compiled else 'eager':8s} {threads} thread{'s' if threads > 1 else ' '}: "
                  f"{1000 * median:7.1f} ms / iteration, {args.batch_size / median:7.1f} samples/s "
                  f"(min {1000 * min(times):.1f}, max {1000 * max(times):.1f} ms)")


if __name__ == "__main__":
    main()

"""Writes a model file with the shapes of a real one (random weights and index) for the speed benchmarks.

Speed does not depend on the weights' values, so the benchmarks need no training run:
  python benchmarks/make_benchmark_model.py OUT.safetensors [--preset cpu] [--motion-length 100]
      [--index-size 1000] [--stored-size 256] [--diffusion-steps 1000]
The file is complete (config, schedule, normaliser, camera, index, self-test) and loads like any other.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from r2diff.model.config import preset
from r2diff.model.network import R2DiffNetwork
from r2diff.model.export import make_selftest, write_model_file
from r2diff.model.ste import grid_transform
from r2diff.schedule import Normaliser, linear_schedule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", help="path of the model file to write")
    parser.add_argument("--preset", default="cpu", help="architecture preset (default: %(default)s)")
    parser.add_argument("--motion-length", type=int, default=100, help="states per motion T (default: %(default)s)")
    parser.add_argument("--index-size", type=int, default=1000, help="retrieval index entries J (default: %(default)s)")
    parser.add_argument("--stored-size", type=int, default=256, help="side of the stored image (default: %(default)s)")
    parser.add_argument("--diffusion-steps", type=int, default=1000, help="diffusion steps N (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of weights, index and self-test (default: %(default)s)")
    parser.add_argument("--model-config", default="{}", help='JSON object of ModelConfig overrides, e.g. \'{"motion_basis": 0}\'')
    args = parser.parse_args()

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    cfg = preset(args.preset, motion_length=args.motion_length, **json.loads(args.model_config))
    model = R2DiffNetwork(cfg).eval()
    t, s = args.motion_length, args.stored_size
    raw = np.concatenate([rng.uniform(0, s - 1, (args.index_size, t, 2)), rng.uniform(0.5, 2.0, (args.index_size, t, 1)),
                          rng.uniform(-1, 1, (args.index_size, t, 6)), rng.uniform(0, 1, (args.index_size, t, 1))], axis=-1)
    normaliser = Normaliser.from_motions(raw)
    scale, offset = grid_transform(normaliser.minimum[:2], normaliser.maximum[:2], s, cfg.image_size)
    model.set_grid_transform(scale, offset)
    motions = torch.from_numpy(normaliser.normalise(raw)).to(torch.float32)
    features = torch.randn(args.index_size, t, cfg.feature_dim)
    rgb = rng.integers(0, 256, (s, s, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 2.0, (s, s)).astype(np.float32)
    schedule = linear_schedule(args.diffusion_steps)
    selftest = make_selftest(model, schedule, normaliser, rgb, depth, motions, features, 3, args.seed)
    camera = {"name": "benchmark", "intrinsics": np.array([[300.0, 0, (s - 1) / 2], [0, 300.0, (s - 1) / 2], [0, 0, 1]]),
              "extrinsics": np.eye(4), "stored_image_size": s}
    write_model_file(args.out, model, schedule, {"kind": "linear"}, normaliser, camera, motions, features, selftest,
                     {"benchmark": True, "preset": args.preset})
    print(f"wrote {args.out}: preset {args.preset}, T = {t}, J = {args.index_size}, N = {args.diffusion_steps}")


if __name__ == "__main__":
    main()

"""Effect of float16 storage of the retrieval index on STE retrieval, through the engine's bindings.

For every test image of each dataset, retrieves all J entries with the index in float32 and in float16 and
reports the fraction of images whose top-1 entry is the same, the largest relative change of any entry's
distance, and how many images have a top-2 gap wider than the float16 rounding bound (where top-1 is
guaranteed to agree):
  python benchmarks/index_precision.py MODEL.safetensors DATASET.h5 [MODEL2 DATASET2 ...] [--limit N]
"""

from __future__ import annotations

import argparse
import os

import h5py
import numpy as np
from safetensors import safe_open

from r2diff import _engine


def compare(model: str, dataset: str, limit: int | None) -> dict:
    if not os.path.exists(dataset):
        raise FileNotFoundError(f"dataset not found: {dataset}")
    full = _engine.Predictor(model, index_precision=_engine.IndexPrecision.float32)
    half = _engine.Predictor(model, index_precision=_engine.IndexPrecision.float16)
    J = full.index_size
    with safe_open(model, "numpy") as f:
        features = f.get_tensor("retrieval.features").astype(np.float64)
    n = features[0].size
    norms = np.linalg.norm(features.reshape(J, -1), axis=1)
    with h5py.File(dataset, "r") as f:
        rgb, depth = f["test/rgb"][:limit], f["test/depth"][:limit]
    agree = separated = 0
    max_relative = 0.0
    for image, d in zip(rgb, depth):
        distances = []
        for predictor in (full, half):
            order, dist = predictor.retrieve(predictor.encode(image, d), J)
            by_index = np.empty(J)
            by_index[order] = dist
            distances.append((order[0], by_index))
        (top32, d32), (top16, d16) = distances
        agree += int(top32 == top16)
        max_relative = max(max_relative, float(np.max(np.abs(d16 - d32) / d32)))
        bound = np.ldexp(norms, -11) + np.ldexp(np.sqrt(n), -25) + n * np.ldexp(d32, -24)
        first, second = np.argsort(d32, kind="stable")[:2]
        separated += int(d32[second] - d32[first] > bound[first] + bound[second])
    return {"images": len(rgb), "top1_agreement": agree / len(rgb), "max_relative_change": max_relative,
            "separated": separated}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pairs", nargs="+", metavar="MODEL DATASET", help="model files, each followed by its dataset")
    parser.add_argument("--limit", type=int, default=None, help="test images per dataset (default: all)")
    args = parser.parse_args()
    if len(args.pairs) % 2:
        parser.error("give a dataset after every model file")
    for model, dataset in zip(args.pairs[::2], args.pairs[1::2]):
        r = compare(model, dataset, args.limit)
        print(f"{model} on {dataset}: {r['images']} test images, top-1 agreement {r['top1_agreement']:.3f}, "
              f"max relative distance change {r['max_relative_change']:.2e}, "
              f"top-2 gap beyond the rounding bound in {r['separated']}/{r['images']}")


if __name__ == "__main__":
    main()

"""The fuzzer's seed: the smallest complete model file (docs/model-format.md), a few kilobytes, so that each
mutated input is cheap to load and the fuzzer spends its executions on the loader's logic.

Usage: python make_seed_model.py OUT.safetensors [PIXELS_OUT.safetensors]
With PIXELS_OUT, also the same model under the pixels-mean rule, so its fields and codes are fuzzed as well.
"""

import sys
from pathlib import Path

import numpy as np
import torch

from r2diff.model import data as data_io
from r2diff.model.config import ModelConfig
from r2diff.model.export import make_selftest, write_model_file
from r2diff.model.network import R2DiffNetwork
from r2diff.model.retrieval import PixelIndex, RetrievalRule, index_features, index_pooled_maps
from r2diff.schedule import Normaliser, linear_schedule

# One encoder level of one ConvNeXt block, one transformer layer: every kind of tensor the loader checks, and
# a header of a few kilobytes; the export default's retrieval rule, so its fields and pooled maps are fuzzed too.
TINY = ModelConfig(preset="fuzz-seed", image_size=8, dims=(4,), enc_depths=(1,), dec_depths=(), drop_path_rate=0.0,
                   feature_dim=4, num_layers=1, num_heads=1, ff_dim=4, motion_length=2, notes="fuzz seed")


def main() -> None:
    Path(sys.argv[1]).parent.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    model = R2DiffNetwork(TINY).eval()
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 2.0, (2, 8, 8)).astype(np.float32)
    motions = rng.uniform(0.0, 7.0, (1, 2, 10))
    normaliser = Normaliser.from_motions(motions)
    schedule = linear_schedule(steps=4)
    index_motions = torch.from_numpy(normaliser.normalise(motions)).to(torch.float32)
    images = data_io.preprocess_images(rgb[:1], depth[:1], TINY.image_size)
    feats = index_features(model, images, index_motions)
    rule = RetrievalRule("feature-map-mean", neighbours=1, pool=2)
    pooled = index_pooled_maps(model, images, rule.pool)
    selftest = make_selftest(model, schedule, normaliser, rgb[1], depth[1], index_motions, feats, refine_step=1, seed=0,
                             top_k=1, rule=rule, index_pooled=pooled)
    camera = {"name": "seed", "intrinsics": np.array([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]), "extrinsics": np.eye(4),
              "stored_image_size": 8}
    write_model_file(sys.argv[1], model, schedule, {"kind": "linear", "refine_step": 1}, normaliser, camera, index_motions,
                     feats, selftest, {"fuzz_seed": 0}, rule=rule, index_pooled=pooled)
    if len(sys.argv) > 2:
        rule = RetrievalRule("pixels-mean", neighbours=1, pool=2)
        pixels = PixelIndex.of_images(model, images, rule.pool)
        selftest = make_selftest(model, schedule, normaliser, rgb[1], depth[1], index_motions, feats, refine_step=1,
                                 seed=0, top_k=1, rule=rule, index_pixels=pixels)
        write_model_file(sys.argv[2], model, schedule, {"kind": "linear", "refine_step": 1}, normaliser, camera,
                         index_motions, feats, selftest, {"fuzz_seed": 0}, rule=rule, index_pixels=pixels)


if __name__ == "__main__":
    main()

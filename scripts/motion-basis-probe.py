"""How well a motion basis of K terms represents a dataset's demonstrations, before any training.

A refinement inside a basis can be no smoother and no closer than the demonstrations projected onto it, so
this bounds what `r2diff train --motion-basis K` can reach: per basis kind and K, the projected validation
motions' mean hand-position error and roughness (world frame, as `r2diff denoise-check` reports them) against
the demonstrations' own roughness, for both kinds of python/r2diff/model/motion_basis.py (`--motion-basis-kind`):
the DCT-II vectors and the clamped uniform cubic B-splines, orthonormalised.

Usage: python scripts/motion-basis-probe.py data/reach-v3.h5 [data/pick-place-v3.h5 ...] [--terms 8 12 16 24 32]
"""

from __future__ import annotations

import argparse

import numpy as np

from r2diff.data import storage
from r2diff.evaluation.harness import motion_errors
from r2diff.model.data import read_validation
from r2diff.model.motion_basis import bspline_basis, dct_basis


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("datasets", nargs="+", help="dataset HDF5 files (r2diff collect)")
    parser.add_argument("--terms", type=int, nargs="+", default=[8, 12, 16, 24, 32], help="basis sizes K")
    parser.add_argument("--train-episodes", type=int, default=400,
                        help="train episodes before the validation ones (as r2diff train --limit-episodes)")
    parser.add_argument("--episodes", type=int, default=100, help="validation episodes")
    args = parser.parse_args()
    for path in args.datasets:
        camera = storage.read_camera(path)
        motions = read_validation(path, 64, args.train_episodes, args.episodes).motions
        length = motions.shape[1]
        own = np.mean([motion_errors(m, m, camera)["roughness"] for m in motions])
        print(f"{path}: {len(motions)} validation motions of T = {length}, roughness {1000 * own:.3f} mm")
        for kind, make in (("dct", dct_basis), ("bspline", bspline_basis)):
            for terms in args.terms:
                basis = make(length, terms)
                projected = np.einsum("tk,sk,esd->etd", basis, basis, motions)
                errors = [motion_errors(p, m, camera) for p, m in zip(projected, motions)]
                print(f"  {kind:8s} K = {terms:2d}: position error {1000 * np.mean([e['position_error'] for e in errors]):5.2f} mm, "
                      f"roughness {1000 * np.mean([e['roughness'] for e in errors]):.3f} mm")


if __name__ == "__main__":
    main()

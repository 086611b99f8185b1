"""`r2diff baseline dp|vinn`: train a learned baseline of the evaluation on a dataset."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from r2diff.baselines import diffusion_policy, vinn

    parser = subparsers.add_parser(
        "baseline",
        help="train an evaluation baseline (Diffusion-Policy-style or VINN)",
        description="Trains one of the learned baselines that `r2diff eval` compares R2-Diff with, on the train "
        "split of a dataset, into a run directory that `r2diff eval --dp-run` or `--vinn-run` reads.",
    )
    kinds = parser.add_subparsers(dest="kind", metavar="KIND", required=True)
    diffusion_policy.register(kinds)
    vinn.register(kinds)

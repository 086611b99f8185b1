"""The `r2diff` command. Each subcommand lives in its own module that defines `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib
import sys

from r2diff import __version__
from r2diff.errors import InputError

# One module per subcommand family, in the order of the data flow: data -> train -> export -> engine -> eval.
SUBCOMMAND_MODULES = [
    "r2diff.doctor",
    "r2diff.data.collect",
    "r2diff.data.dataset_cli",
    "r2diff.data.replay",
    "r2diff.data.replay_table",
    "r2diff.schedule",
    "r2diff.train",
    "r2diff.import_checkpoint",
    "r2diff.export",
    "r2diff.baselines.cli",
    "r2diff.predict_cli",
    "r2diff.demo",
    "r2diff.evaluation.cli",
    "r2diff.evaluation.denoise_check",
    "r2diff.evaluation.suite",
    "r2diff.evaluation.ablation",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="r2diff",
        description="R2-Diff: predict a robot motion from one RGB-D image by retrieving a demonstrated "
        "motion and refining it with a diffusion model whose noise schedule is tuned to the data.",
    )
    parser.add_argument("--version", action="version", version=f"r2diff {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except InputError as err:
        print(f"r2diff {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

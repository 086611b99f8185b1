"""The `r2diff` subcommands, one module each in this package: the table of them with their one-line summaries, and
the help format and shared options they use.

Each module defines `register(subparsers)` (its argparse options) and `run(args)`, which turns the options into
calls of the library (r2diff.data, r2diff.schedule, r2diff.model, r2diff.evaluation, r2diff.baselines); no library
module parses arguments. This module imports nothing of the toolchain, so `r2diff --help` lists every command at
once and `r2diff CMD` imports the modules of CMD alone.
"""

from __future__ import annotations

import argparse
import math

# In the order of the data flow: data -> train -> export -> engine -> evaluation.
COMMANDS = {
    "doctor": ("r2diff.commands.doctor", "check the installation: engine bindings, PyTorch, headless Meta-World rendering"),
    "collect": ("r2diff.commands.collect", "collect expert demonstrations of a Meta-World v3 task into an HDF5 dataset"),
    "dataset": ("r2diff.commands.dataset", "summarise, validate or draw a dataset; convert it to and from LeRobot v3.0"),
    "replay": ("r2diff.commands.replay", "replay a dataset's ground-truth motions open-loop and print the success rate"),
    "replay-table": ("r2diff.commands.replay_table",
                     "collect a small dataset of every Meta-World v3 task and tabulate open-loop replay success"),
    "schedule": ("r2diff.commands.schedule", "tune the R2-Diff noise schedule of a dataset to its nearest-neighbour distances"),
    "train": ("r2diff.commands.train", "train the denoiser under a tuned, linear or cosine schedule"),
    "import-checkpoint": ("r2diff.commands.import_checkpoint",
                          "import a checkpoint of the authors' R2-Diff (Obat2343/R2Diff) into the paper preset"),
    "export": ("r2diff.commands.export", "write the model file (docs/model-format.md) of a run, or golden vectors for the engine tests"),
    "baseline": ("r2diff.commands.baseline", "train an evaluation baseline (rt1, vinn, dmo-ebm, dp)"),
    "predict": ("r2diff.commands.predict", "predict a motion from RGB-D image files with the C++ engine"),
    "demo": ("r2diff.commands.demo", "predict motions for fresh Meta-World scenes with the C++ engine and execute them"),
    "eval": ("r2diff.commands.eval", "evaluate R2-Diff and baselines on a dataset's test starts in Meta-World"),
    "denoise-check": ("r2diff.commands.denoise_check",
                      "measure a model's noise-prediction error per step band and its refinement of ground-truth motions"),
    "suite": ("r2diff.commands.suite", "collect, train, export and evaluate several tasks; write the result tables and charts"),
    "ablation": ("r2diff.commands.ablation", "write the table and chart of a recipe ablation from its results"),
}


def summary(command: str) -> str:
    return COMMANDS[command][1]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, where it has one: not for required options, flags or options whose
    absence means something the help says (default None)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "%(default)" in text or action.required or action.default in (None, False, argparse.SUPPRESS) \
                or isinstance(action, (argparse._StoreTrueAction, argparse._HelpAction, argparse._VersionAction)) \
                or not action.option_strings:
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """Every parse error as one line that names the command and the problem, exit 2 (argparse prints the usage too)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


def at_least(lowest: int):
    """An argparse type: an integer no smaller than `lowest`."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lowest:
            raise argparse.ArgumentTypeError(f"must be at least {lowest}, got {value}")
        return value

    parse.__name__ = f"integer >= {lowest}"
    return parse


def positive_number(text: str) -> float:
    """An argparse type: a finite number above zero (NaN, inf, 0 and below are refused)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number above 0, got {text}")
    return value


def add_threads(parser: argparse.ArgumentParser) -> None:
    """--threads, the same in every command: the CPU threads of the engine and of PyTorch."""
    parser.add_argument("--threads", type=at_least(1), default=1, help="CPU threads of the engine and of PyTorch")

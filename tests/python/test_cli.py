import subprocess
import sys
from pathlib import Path

import pytest

import r2diff
from r2diff import cli


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert "usage: r2diff" in out
    assert "doctor" in out


def test_version_matches_engine_bindings(capsys):
    from r2diff import _engine

    with pytest.raises(SystemExit):
        cli.main(["--version"])
    assert capsys.readouterr().out.strip() == f"r2diff {r2diff.__version__}"
    assert _engine.__version__ == r2diff.__version__


def test_console_script_answers():
    script = Path(sys.executable).with_name("r2diff")
    assert script.exists(), "the r2diff console script is not installed"
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "R2-Diff" in result.stdout


def test_no_subcommand_prints_help_and_fails(capsys):
    assert cli.main([]) == 2
    assert "usage: r2diff" in capsys.readouterr().out


def test_train_options_come_from_the_dataclass():
    """`r2diff train` with no options gives TrainOptions' defaults, and each option lands in its field."""
    from r2diff.model.train import TrainOptions
    from r2diff.commands.train import options_from_args

    parser = cli.build_parser()
    assert options_from_args(parser.parse_args(["train", "--data", "d.h5", "--out", "run"]), {}) == TrainOptions(data="d.h5", out="run")
    args = parser.parse_args(["train", "--data", "d.h5", "--out", "run", "--lr-schedule", "cosine", "--w-rot", "0.5",
                              "--limit-episodes", "7", "--lower-beta0", "--no-progress"])
    opts = options_from_args(args, {"num_layers": 1})
    assert (opts.lr_schedule, opts.w_rot, opts.limit_episodes, opts.lower_beta0, opts.progress, opts.model_overrides) == \
        ("cosine", 0.5, 7, True, False, {"num_layers": 1})


@pytest.mark.parametrize("kind", ["rt1", "vinn", "dmo-ebm", "dp"])
def test_baseline_options_come_from_the_dataclass(kind):
    """`r2diff baseline KIND` with no options gives the kind's options dataclass defaults; its own options land in
    their fields."""
    from r2diff.commands.baseline import options_class, options_from_args

    parser = cli.build_parser("baseline")
    cls = options_class(kind)
    assert options_from_args(parser.parse_args(["baseline", kind, "--data", "d.h5", "--out", "run"])) == cls("d.h5", "run")
    own = {"rt1": (["--bins", "17"], "bins", 17), "vinn": (["--k", "3"], "k", 3),
           "dmo-ebm": (["--candidates", "2"], "candidates", 2), "dp": (["--down-dims", "8", "16"], "down_dims", (8, 16))}
    flags, name, value = own[kind]
    opts = options_from_args(parser.parse_args(["baseline", kind, "--data", "d.h5", "--out", "run", *flags, "--no-progress"]))
    assert getattr(opts, name) == value and opts.progress is False


def test_every_command_module_registers_its_command():
    """The table of commands names one module of r2diff.commands per command, and that module registers the
    command of its name, with a function to run (or subcommands that each have one)."""
    import argparse

    from r2diff.commands import COMMANDS

    def runs(parser: argparse.ArgumentParser) -> bool:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if subs:
            return all(runs(p) for p in subs[0].choices.values())
        return callable(parser.get_default("func"))

    for name, (module, _) in COMMANDS.items():
        assert module.startswith("r2diff.commands."), (name, module)
        parser = cli.build_parser(name)
        command = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[name]
        assert runs(command), name

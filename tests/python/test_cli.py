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

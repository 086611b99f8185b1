"""The `r2diff` command. Each subcommand lives in its own module that defines `register(subparsers)`; only the
module of the command given is imported (r2diff.commands lists them), so the listing and each command start fast."""

from __future__ import annotations

import importlib
import sys

from r2diff import __version__
from r2diff.commands import COMMANDS, Parser
from r2diff.errors import InputError


def build_parser(command: str | None = None) -> Parser:
    """The parser with every command listed, and COMMAND's (all of them when None) with its own options."""
    parser = Parser(
        prog="r2diff",
        description="R2-Diff: predict a robot motion from one RGB-D image by retrieving a demonstrated "
        "motion and refining it with a diffusion model whose noise schedule is tuned to the data.",
    )
    parser.add_argument("--version", action="version", version=f"r2diff {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for name, (module, text) in COMMANDS.items():
        if command is None or command == name:
            importlib.import_module(module).register(subparsers)
        else:
            subparsers.add_parser(name, help=text)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in COMMANDS else "")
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

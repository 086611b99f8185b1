"""The argument list of an `r2diff` command from option values named as its parser stores them (each option's dest,
the name its `run` reads), read from the command's own parser, so every flag stays defined once: in its module's
register(). The studies that run commands as subprocesses (the suite's stages, an ablation's rows) are handed
`command_line` and never spell a flag.
"""

from __future__ import annotations

import argparse
import functools


@functools.cache
def _actions(path: tuple[str, ...]) -> dict[str, argparse.Action]:
    """The actions by dest of the parser of `path` (a command, then the choice of each of its subcommand levels)."""
    from r2diff.cli import build_parser

    parser: argparse.ArgumentParser = build_parser(path[0])
    for choice in path:
        parser = _subcommands(parser._actions).choices[choice]
    return {action.dest: action for action in parser._actions if not isinstance(action, argparse._HelpAction)}


def _subcommands(actions) -> argparse._SubParsersAction | None:
    """The subcommand level among a parser's actions (None: it has none)."""
    return next((a for a in actions if isinstance(a, argparse._SubParsersAction)), None)


def _text(value) -> str:
    """A value as the command line writes it: a float as short as it reads back exactly (45, 0.003, 1e-05)."""
    if isinstance(value, float):
        short = f"{value:g}"
        return short if float(short) == value else repr(value)
    return str(value)


def _flag(action: argparse.Action) -> str:
    return next((s for s in action.option_strings if s.startswith("--")), action.option_strings[0])


def command_line(command: str, /, *extra: str, **options) -> list[str]:
    """["COMMAND", ...] setting each of `options` by its dest, in the order given, then `extra` (flags a user wrote,
    passed on as they are). None leaves an option at its default; a flag (store_true) is set by True and left out by
    False; a --x/--no-x option is written either way; a subcommand (`baseline`'s KIND) is named by its dest too.
    A dest the command does not have, or a value its action cannot take, is a ValueError naming both."""
    path, args = (command,), [command]
    while (sub := _subcommands((actions := _actions(path)).values())) is not None:
        if options.get(sub.dest) not in sub.choices:
            raise ValueError(f"r2diff {' '.join(path)} needs {sub.dest}, one of {', '.join(sub.choices)}")
        choice = options.pop(sub.dest)
        path, args = path + (choice,), args + [choice]
    for dest, value in options.items():
        if dest not in actions:
            raise ValueError(f"r2diff {' '.join(path)} has no option {dest!r}")
        action = actions[dest]
        if value is None:
            continue
        if not action.option_strings:  # a positional argument
            args.append(_text(value))
        elif isinstance(action, argparse._StoreConstAction):  # store_true too: its const is True
            if value is False:
                continue
            if type(value) is not type(action.const) or value != action.const:
                raise ValueError(f"r2diff {' '.join(path)} {_flag(action)} is a flag: {action.const!r} or False, got {value!r}")
            args.append(_flag(action))
        elif isinstance(action, argparse.BooleanOptionalAction):
            if not isinstance(value, bool):
                raise ValueError(f"r2diff {' '.join(path)} {_flag(action)} takes True or False, got {value!r}")
            args.append(action.option_strings[0] if value else action.option_strings[1])
        elif action.nargs in ("+", "*") or isinstance(action.nargs, int):
            args += [_flag(action), *map(_text, value)]
        else:
            if isinstance(value, bool):
                raise ValueError(f"r2diff {' '.join(path)} {_flag(action)} takes a value, not {value!r}")
            args += [_flag(action), _text(value)]
    return args + list(extra)

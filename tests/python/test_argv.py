"""command_line builds an `r2diff` command's arguments from option values by dest, out of the command's own parser:
what it writes parses back to the values it was given, and a dest or value the command does not take is refused."""

import pytest

from r2diff.cli import build_parser
from r2diff.commands.argv import command_line


def parsed(args: list[str]):
    return build_parser(args[0]).parse_args(args)


def test_the_arguments_parse_back_to_the_values_given():
    values = dict(data="d.h5", out="run", preset="mid", lr=0.003, lr_schedule="cosine", iterations=3600, threads=1,
                  depth_clip=2.251, motion_conv_kernel=5, in_channels=3, center_image=False, lower_beta0=True,
                  no_progress=True, resume=False)
    args = command_line("train", **values)
    assert args[:3] == ["train", "--data", "d.h5"] and "--resume" not in args and "--no-center-image" in args
    back = parsed(args)
    assert all(getattr(back, dest) == value for dest, value in values.items() if dest not in ("no_progress", "resume"))
    assert back.no_progress is True and back.resume is False


def test_positionals_subcommands_lists_and_flags_a_user_wrote():
    args = command_line("baseline", "--lr", "0.003", kind="dp", data="d.h5", out="o", max_minutes=45.0,
                        down_dims=[64, 128], limit_episodes=None)
    assert args == ["baseline", "dp", "--data", "d.h5", "--out", "o", "--max-minutes", "45", "--down-dims", "64", "128",
                    "--lr", "0.003"]
    back = parsed(args)
    assert (back.kind, back.max_minutes, back.down_dims, back.lr, back.limit_episodes) == ("dp", 45.0, [64, 128], 0.003, None)
    assert command_line("export", run_dir="runs/x", out="m.safetensors", refine_step=250)[:2] == ["export", "runs/x"]
    assert parsed(command_line("export", run_dir="runs/x", out="m.safetensors")).run_dir == "runs/x"
    # A float that no short form reads back exactly keeps every digit.
    assert float(command_line("train", lr=0.1 + 0.2)[-1]) == 0.1 + 0.2


@pytest.mark.parametrize("command, options, message", [
    ("train", {"learning_rate": 0.1}, "r2diff train has no option 'learning_rate'"),
    ("train", {"resume": 1}, "--resume is a flag"),
    ("train", {"in_channels": 4}, "--rgb-only is a flag"),
    ("train", {"center_image": "yes"}, "--center-image takes True or False"),
    ("train", {"iterations": True}, "--iterations takes a value"),
    ("baseline", {"data": "d.h5"}, "r2diff baseline needs kind, one of rt1"),
    ("baseline", {"kind": "vinn", "bins": 3}, "r2diff baseline vinn has no option 'bins'"),
])
def test_a_dest_or_value_the_command_does_not_take_is_named(command, options, message):
    with pytest.raises(ValueError, match=message):
        command_line(command, **options)

"""`r2diff import-checkpoint`: a trained network of the authors' code as a run of ours, and optionally its model file."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from r2diff.commands import HelpFormatter, summary
from r2diff.errors import InputError, check_output_path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "import-checkpoint",
        help=summary("import-checkpoint"),
        description="Read the state_dict of the authors' Denoising_Diffusion (their key names, the input-column "
        "order of their motion MLP, the position table they store) and their forward_config.json (the DDPM schedule), "
        "and write RUN/checkpoint.pt, a run that `r2diff export` turns into a model file. The network keeps reading "
        "the 6-D rotation as rows and (u, v) normalised by the image side, as it was trained; its model file converts "
        "to the dataset's columns on output. With --data and --model-file it also writes the model file, whose "
        "retrieval index holds that dataset's train motions. A checkpoint whose keys or shapes differ from the "
        "paper preset is refused, naming the key.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("checkpoint", help="the authors' checkpoint file (their save_checkpoint: a dict with 'model'), or a bare state_dict")
    p.add_argument("--out", required=True, help="run directory to write (checkpoint.pt, run.json)")
    p.add_argument("--forward-config", default=None,
                   help="their forward_config.json (max_steps with start/end, or s/bias); default: the one beside the "
                   "checkpoint or in its parent folder, where their training script writes it")
    p.add_argument("--data", default=None, help="dataset HDF5 (r2diff collect): sets the motion length and stored image size, "
                   "and with --model-file gives the retrieval index, camera and self-test image")
    p.add_argument("--model-file", default=None, help="also write this model file (.safetensors); needs --data")
    p.add_argument("--motion-length", type=int, default=None, help="states per motion T without --data (theirs: 101)")
    p.add_argument("--stored-image-size", type=int, default=None,
                   help="side of the stored images the (u, v) pixels refer to, without --data (theirs: 256)")
    p.add_argument("--selftest-episode", type=int, default=0, help="test-split episode whose image is the model file's self-test input")
    p.add_argument("--selftest-steps", type=int, default=3, help="refinement steps n of the model file's self-test")
    p.add_argument("--seed", type=int, default=0, help="seed of the self-test noise")
    p.add_argument("--force", action="store_true", help="replace an existing run in --out (default: refuse)")
    p.set_defaults(func=run)


def find_forward_config(checkpoint: str) -> str:
    """forward_config.json beside the checkpoint or in its parent folder: beside the path given first, then beside
    the file a symlink points to."""
    given, target = Path(checkpoint).absolute().parent, Path(checkpoint).resolve().parent
    for folder in dict.fromkeys((given, given.parent, target, target.parent)):
        if (folder / "forward_config.json").is_file():
            return str(folder / "forward_config.json")
    raise InputError(f"no forward_config.json beside {checkpoint} or in its parent folder; give --forward-config")


def run(args: argparse.Namespace) -> int:
    from r2diff.model import authors

    if args.model_file and not args.data:
        raise InputError("--model-file needs --data (the retrieval index, camera and self-test come from a dataset)")
    motion_length, stored = args.motion_length, args.stored_image_size
    if args.data:
        from r2diff.model import data as data_io

        info = data_io.read_info(args.data)
        for name, given, found in (("--motion-length", motion_length, info.motion_length),
                                   ("--stored-image-size", stored, info.stored_image_size)):
            if given is not None and given != found:
                raise InputError(f"{name} {given}, but {args.data} has {found}")
        motion_length, stored = info.motion_length, info.stored_image_size
    motion_length = authors.AUTHORS_MOTION_LENGTH if motion_length is None else motion_length
    stored = authors.AUTHORS_IMAGE_SIZE if stored is None else stored
    if motion_length < 2:
        raise InputError(f"--motion-length must be at least 2, got {motion_length}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{args.out}: is a file; --out is the run directory to write")
    if out.is_dir() and any(out.iterdir()) and not args.force:
        raise InputError(f"{args.out}: holds a run already; give another --out or --force to replace it")
    if args.model_file:
        check_output_path(args.model_file, "model file", create_parents=False)
    forward_config = args.forward_config or find_forward_config(args.checkpoint)
    made = not out.exists()
    path = authors.import_checkpoint(args.checkpoint, forward_config, args.out, motion_length, stored)
    default = "" if args.data or args.motion_length else " (the authors'; give --data or --motion-length for another)"
    print(f"wrote {path}: paper preset, T = {motion_length}{default}, rotation read as rows, schedule from {forward_config}")
    if args.model_file:
        from r2diff.model.export import export_run, run_selftest

        # Written under another name and moved into place once its self-test passed: a failed import changes nothing.
        staged = f"{args.model_file}.importing.safetensors"
        try:
            mf = export_run(args.out, args.data, staged, args.selftest_episode, args.selftest_steps, args.seed)
            error = run_selftest(mf)
        except (ValueError, FileNotFoundError) as err:
            import shutil

            if made:
                shutil.rmtree(out, ignore_errors=True)
            Path(staged).unlink(missing_ok=True)
            raise InputError(f"{err}") from None
        os.replace(staged, args.model_file)
        print(f"wrote {args.model_file}: {mf.index_motions.shape[0]} retrieval entries, alpha_bar_N "
              f"{mf.schedule.alpha_bar_N:.6g}; self-test max abs error {error:.2g} after reload")
    return 0

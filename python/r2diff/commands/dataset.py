"""`r2diff dataset info|check|show|export-lerobot|import-lerobot`: inspect a dataset, and move it to and from LeRobot."""

from __future__ import annotations

import argparse
import os

from r2diff.commands import HelpFormatter, summary
from r2diff.data import storage
from r2diff.data.import_lerobot import POSITION_UNITS, ROTATION_FORMATS, Mapping
from r2diff.data.lerobot_format import RGB_VIDEO
from r2diff.errors import InputError, check_output_path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("dataset", help=summary("dataset"), formatter_class=HelpFormatter,
                                   description="Inspect an HDF5 dataset written by `r2diff collect`, or convert it to and from LeRobot v3.0.")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    p = actions.add_parser("info", formatter_class=HelpFormatter, help="print the collection parameters and per-split summaries")
    p.add_argument("path", help="dataset file (.h5)")
    p.set_defaults(func=run_info)

    p = actions.add_parser("check", formatter_class=HelpFormatter, help="validate shapes, ranges, NaNs and train/test disjointness",
                           description="Exits 1 and names every problem found, or prints 'ok'.")
    p.add_argument("path", help="dataset file (.h5)")
    p.set_defaults(func=run_check)

    p = actions.add_parser("show", formatter_class=HelpFormatter, help="draw an episode's motion on its first frame into a PNG")
    p.add_argument("path", help="dataset file (.h5)")
    p.add_argument("--split", default="train", choices=storage.SPLITS, help="split (default: %(default)s)")
    p.add_argument("--index", type=int, default=0, help="episode index within the split (default: %(default)s)")
    p.add_argument("--out", required=True, help="output PNG path")
    p.set_defaults(func=run_show)

    p = actions.add_parser("export-lerobot", formatter_class=HelpFormatter, help="write a collected dataset as a LeRobot v3.0 dataset",
                           description="Runs every episode's expert again from its stored seed (Meta-World is deterministic; "
                           "each rerun is checked against the stored trajectory) to render a frame per state, and writes "
                           "the states, actions, RGB and depth videos, tasks, splits, statistics and the camera "
                           "calibration as LeRobot v3.0 (docs/own-robot.md).")
    p.add_argument("path", help="dataset file (.h5) written by `r2diff collect`")
    p.add_argument("out_dir", help="folder to write (must not exist, or be empty)")
    p.add_argument("--crf", type=int, default=RGB_VIDEO.crf, help="H.264 4:4:4 quality of the RGB video, 0 (lossless) .. 51; "
                   "the default keeps >= 40 dB PSNR (default: %(default)s)")
    p.add_argument("--force", action="store_true", help="replace an existing OUT_DIR")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_export_lerobot)

    p = actions.add_parser("import-lerobot", formatter_class=HelpFormatter,
                           help="write a LeRobot v3.0 dataset with an end-effector pose as a dataset to train on",
                           description="Each episode becomes one example: its first RGB-D frame (centre-cropped to a square, "
                           "resized) and its end-effector poses resampled to T states through the camera calibration, its "
                           "length kept. Columns are FEATURE:SELECTION, the selection indices or the feature's dimension names. "
                           "The defaults read a dataset that `r2diff dataset export-lerobot` wrote (docs/own-robot.md).")
    p.add_argument("dataset_dir", help="LeRobot v3.0 dataset folder (with meta/info.json)")
    p.add_argument("out", help="dataset file (.h5) to write")
    p.add_argument("--image-key", help="RGB video feature (default: the dataset's only RGB video)")
    p.add_argument("--depth-key", help="depth video feature, marked is_depth_map; 'none' for RGB only, which trains an "
                   "RGB-only model (default: the dataset's only depth video, or none when it has none)")
    p.add_argument("--position", default=Mapping.position, help="end-effector position columns, metres, in the frame the "
                   "calibration's extrinsics map to the camera (default: %(default)s)")
    p.add_argument("--position-unit", default=Mapping.position_unit, choices=POSITION_UNITS, help="unit of the position "
                   "columns (default: %(default)s)")
    p.add_argument("--rotation", default=Mapping.rotation, help="end-effector orientation columns, in the same frame; "
                   "'none' for a fixed orientation (default: %(default)s)")
    p.add_argument("--rotation-format", default=Mapping.rotation_format, choices=ROTATION_FORMATS,
                   help="how --rotation is written: quaternion x,y,z,w or w,x,y,z, a row-major 3x3 matrix, a rotation "
                   "vector, or Euler angles (lower case extrinsic, upper case intrinsic axes) (default: %(default)s)")
    p.add_argument("--degrees", action="store_true", help="Euler angles and rotation vectors are in degrees (default: radians)")
    p.add_argument("--gripper", default=Mapping.gripper, help="gripper column (default: %(default)s)")
    p.add_argument("--gripper-open", type=float, default=Mapping.gripper_open, help="its value when open (default: %(default)s)")
    p.add_argument("--gripper-closed", type=float, default=Mapping.gripper_closed, help="its value when closed (default: %(default)s)")
    p.add_argument("--calibration", help="camera calibration JSON (width, height, intrinsics, extrinsics world -> camera, "
                   "docs/own-robot.md; default: the one an r2diff export stored in meta/info.json)")
    p.add_argument("--train", help="training episodes START:STOP (default: the dataset's `train` split)")
    p.add_argument("--test", help="test episodes START:STOP (default: the dataset's `test` split)")
    p.add_argument("--image-size", type=int, help="side of the stored square image (default: the shorter side of the video)")
    p.add_argument("-T", "--motion-length", type=int, default=100, help="states per motion (default: %(default)s)")
    p.add_argument("--task", help="task name stored in the dataset (default: the dataset's first task)")
    p.add_argument("--force", action="store_true", help="replace an existing OUT")
    p.set_defaults(func=run_import_lerobot)


def run_info(args: argparse.Namespace) -> int:
    print(storage.info(args.path))
    return 0


def run_check(args: argparse.Namespace) -> int:
    if not os.path.isfile(args.path):
        raise InputError(f"{args.path}: {'is a directory, not' if os.path.isdir(args.path) else 'no such'} dataset file")
    problems = storage.check(args.path)
    for problem in problems:
        print(f"problem: {problem}")
    if problems:
        return 1
    print(f"ok: {args.path}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from r2diff.data.show import overlay

    check_output_path(args.out, "overlay PNG")
    try:
        overlay(args.path, args.split, args.index, args.out)
    except ValueError as error:
        raise InputError(str(error)) from None
    print(f"wrote {args.out}")
    return 0


def run_export_lerobot(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from r2diff.data.export_lerobot import export_lerobot

    if not 0 <= args.crf <= 51:
        raise InputError(f"--crf {args.crf}: H.264 quality is 0..51")
    counts = export_lerobot(args.path, args.out_dir, replace(RGB_VIDEO, crf=args.crf), force=args.force,
                            progress=not args.no_progress)
    print(f"wrote {args.out_dir}: {counts['episodes']} episodes, {counts['frames']} frames at {counts['fps']} fps")
    return 0


def run_import_lerobot(args: argparse.Namespace) -> int:
    from r2diff.data.import_lerobot import import_lerobot

    check_output_path(args.out, "dataset file")
    mapping = Mapping(args.image_key, args.depth_key, args.position, args.position_unit,
                      None if args.rotation == "none" else args.rotation,
                      args.rotation_format, args.degrees, args.gripper, args.gripper_open, args.gripper_closed)
    counts = import_lerobot(args.dataset_dir, args.out, mapping, args.calibration, args.train, args.test, args.image_size,
                            args.motion_length, args.task, args.force)
    print(f"wrote {args.out}: {counts['train']} train and {counts['test']} test episodes")
    return 0

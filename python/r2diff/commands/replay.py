"""`r2diff replay`: execute a dataset's ground-truth motions open-loop and print the success rate
(r2diff.data.replay); the executor's options, shared with `r2diff replay-table`."""

from __future__ import annotations

import argparse
import os

from r2diff.commands import HelpFormatter, summary
from r2diff.data import storage
from r2diff.data.replay import replay
from r2diff.errors import InputError


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    """The executor's options (data/executor.py Controller), shared by replay and replay-table."""
    from r2diff.data.executor import CONTROLLER_MODES, Controller

    default = Controller()
    parser.add_argument("--kp", type=float, default=default.kp, help="hand position gain")
    parser.add_argument("--steps-per-waypoint", type=int, default=default.steps_per_waypoint,
                        help="env steps per motion state (mode commanded: only where the motion's duration is unknown)")
    parser.add_argument("--no-feedforward", action="store_true",
                        help="drop the planned-displacement feed-forward term (proportional control only)")
    parser.add_argument("--hold-steps", type=int, default=default.hold_steps,
                        help="steps the last waypoint is held")
    parser.add_argument("--mode", default=default.mode, choices=CONTROLLER_MODES,
                        help="auto: commanded for motions that follow the mocap (schema 2), hand for motions that "
                        "follow the hand (schema 1); commanded: move the mocap along the motion at the demo's pace; "
                        "hand: P + feed-forward on the hand position; mocap: command the mocap through the "
                        "hand-lag model with an integral and reach-then-advance pacing (docs/data.md)")
    parser.add_argument("--correction-gain", type=float, default=default.correction_gain,
                        help="mocap mode: proportional gain on the hand tracking error")
    parser.add_argument("--integral-gain", type=float, default=default.integral_gain,
                        help="mocap mode: integral gain on the hand tracking error, per step")
    parser.add_argument("--offset-limit", type=float, default=default.offset_limit,
                        help="mocap mode: clamp (m) of the integral while the path runs")
    parser.add_argument("--advance-tolerance", type=float, default=default.advance_tolerance,
                        help="mocap mode: slow the plan while the hand is farther than this (m) from its target; "
                        "0: fixed pace")
    parser.add_argument("--slow-rate", type=float, default=default.slow_rate,
                        help="mocap mode: the plan's pace while the hand lags, as a fraction")


def controller_from_args(args: argparse.Namespace):
    from r2diff.data.executor import Controller

    return Controller(kp=args.kp, steps_per_waypoint=args.steps_per_waypoint, hold_steps=args.hold_steps,
                      feedforward=not args.no_feedforward, mode=args.mode, correction_gain=args.correction_gain,
                      integral_gain=args.integral_gain, offset_limit=args.offset_limit,
                      advance_tolerance=args.advance_tolerance or None, slow_rate=args.slow_rate)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "replay",
        help=summary("replay"),
        description="Rebuilds each episode's start state, maps its stored motion (u, v, z) back to world "
        "waypoints through the stored camera and tracks them with the open-loop executor (docs/data.md).",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("path", help="dataset file (.h5)")
    parser.add_argument("--split", default="test", choices=storage.SPLITS, help="split")
    parser.add_argument("--limit", type=int, help="replay only the first LIMIT episodes")
    add_controller_arguments(parser)
    parser.add_argument("--strips", type=int, default=0, help="save frame strips of the first N episodes")
    parser.add_argument("--strip-dir", default=".", help="folder for the frame strip PNGs")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.strips and os.path.exists(args.strip_dir) and not os.path.isdir(args.strip_dir):
        raise InputError(f"--strip-dir {args.strip_dir}: is a file, not a folder")
    try:
        controller = controller_from_args(args)
        if args.strips:
            os.makedirs(args.strip_dir, exist_ok=True)
        result = replay(args.path, args.split, args.limit, controller, args.strip_dir, args.strips,
                        not args.no_progress)
    except ValueError as error:
        raise InputError(str(error)) from None
    print(f"{result['task']} {result['split']} (motion follows the {result['motion_point']}, mode {result['mode']}): "
          f"replay success {result['success_rate']:.1%} of "
          f"{result['episodes']} episodes, mean final obj_to_target {result['mean_final_distance']:.4f} m, "
          f"object-goal {result['mean_object_goal_distance']:.4f} m, "
          f"tracking error {1000 * result['mean_tracking_error']:.1f} mm, "
          f"{result['wall_s']:.1f} s")
    if result["failed_indices"]:
        print(f"failed indices: {result['failed_indices']}")
    return 0

"""`r2diff collect`: expert demonstrations of one Meta-World v3 task into an HDF5 dataset (r2diff.data.collect)."""

from __future__ import annotations

import argparse

from r2diff.commands import HelpFormatter, summary
from r2diff.data import storage
from r2diff.data.collect import collect
from r2diff.errors import InputError, check_output_path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect",
        help=summary("collect"), formatter_class=HelpFormatter,
        description="Runs the task's scripted Meta-World policy from distinct seeded start states, keeps the "
        "episodes where it succeeded and stores, per episode, the start state, the first RGB-D frame of a "
        "fixed camera, full-rate hand/fingertip/gripper trajectories and the resampled motion (docs/data.md).",
    )
    parser.add_argument("--task", required=True, help="Meta-World v3 task name, e.g. reach-v3")
    parser.add_argument("--out", required=True, help="output HDF5 path, e.g. data/reach-v3.h5")
    parser.add_argument("--train", type=int, default=1000, help="successful training episodes (default: %(default)s)")
    parser.add_argument("--test", type=int, default=100, help="successful test episodes (default: %(default)s)")
    parser.add_argument("--image-size", type=int, default=256, help="square image side in pixels (default: %(default)s)")
    parser.add_argument("--camera", default="corner",
                        help="fixed Meta-World camera; upside-down (corner) cameras are turned upright; the default sees the whole hand workspace (default: %(default)s)")
    parser.add_argument("-T", "--motion-length", type=int, default=100,
                        help="states per stored motion (default: %(default)s)")
    parser.add_argument("--seed-base", type=int, default=0,
                        help="train seeds are base+2k, test seeds base+2k+1 (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes, one env each (default: %(default)s)")
    parser.add_argument("--post-success-steps", type=int, default=10,
                        help="expert steps kept after its first success (default: %(default)s)")
    parser.add_argument("--motion-point", default="mocap", choices=storage.MOTION_POINTS,
                        help="what the motion follows: mocap, the position the expert commanded (replays at 98 %% over "
                        "the 50 tasks), or hand, the hand body that trails it (schema 1's choice) (default: %(default)s)")
    parser.add_argument("--resume", action="store_true", help="continue the interrupted collection in OUT.partial")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT once the new dataset is complete")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_output_path(args.out, "dataset", create_parents=True)
    try:
        result = collect(args.task, args.out, args.train, args.test, args.image_size, args.camera,
                         args.motion_length, args.seed_base, args.workers, args.post_success_steps,
                         args.resume, args.overwrite, progress=not args.no_progress,
                         motion_point=args.motion_point)
    except (ValueError, FileExistsError) as error:
        raise InputError(str(error)) from None
    for split in storage.SPLITS:
        c = result[split]
        rate = c["episodes"] / max(c["candidates"], 1)
        print(f"{split}: kept {c['episodes']} of {c['candidates']} candidates "
              f"({c['expert_failures']} expert failures, expert success {rate:.1%})")
    print(f"wrote {result['path']} in {result['wall_s']:.1f} s")
    return 0

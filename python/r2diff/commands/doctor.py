"""`r2diff doctor`: checks that every layer of the installation works, from the C++ engine to the simulator."""

from __future__ import annotations

import argparse
import os
import time

from r2diff.commands import HelpFormatter, summary


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "doctor",
        help=summary("doctor"), formatter_class=HelpFormatter,
        description="Imports the C++ engine bindings and PyTorch, then builds one Meta-World scene, "
        "renders its first frame headless and reports what each step took. Exits non-zero on the first "
        "layer that does not work.",
    )
    parser.add_argument("--task", default="reach-v3", help="Meta-World v3 task to render (default: %(default)s)")
    parser.add_argument("--camera", default="corner", help="Meta-World camera name (default: %(default)s)")
    parser.add_argument("--size", type=int, default=128, help="rendered image side in pixels (default: %(default)s)")
    parser.set_defaults(func=run)


def _step(label: str, fn):
    start = time.perf_counter()
    value = fn()
    print(f"  ok  {label:<34} {1000 * (time.perf_counter() - start):8.1f} ms  {value}")
    return value


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    print("r2diff doctor")

    def engine():
        from r2diff import _engine

        return f"engine {_engine.__version__}, built with {_engine.simd_flags or 'default flags'} ({_engine.simd})"

    def torch_version():
        import torch

        return f"torch {torch.__version__}, {torch.get_num_threads()} threads"

    def render():
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World environments)
        import numpy as np

        env = gym.make("Meta-World/MT1", env_name=args.task, render_mode="rgb_array",
                       camera_name=args.camera, width=args.size, height=args.size)
        env.reset(seed=0)
        frame = np.asarray(env.render())
        env.close()
        return f"{args.task} frame {frame.shape} {frame.dtype}, mean {frame.mean():.1f}"

    _step("C++ engine bindings", engine)
    _step("PyTorch", torch_version)
    _step("Meta-World headless render (EGL)", render)
    print("all layers work")
    return 0

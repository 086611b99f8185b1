"""`r2diff collect`: expert demonstrations of one Meta-World v3 task into an HDF5 dataset.

Seeds: train episode candidates use seed_base + 2k, test candidates seed_base + 2k + 1 (k = 0, 1, ...), so
the splits never share a seed whatever their sizes; candidates whose expert fails are skipped and counted.
Each worker process owns one env; results are written in seed order, so a run with any number of workers
(or a resumed run) produces the same file.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor

from r2diff.commands import HelpFormatter, summary
from r2diff.data import storage
from r2diff.errors import InputError, check_output_path

SEED_STRIDE = 2
SPLIT_OFFSET = {"train": 0, "test": 1}
COMMIT_EVERY = 50

_worker = {}


def seed_of(split: str, seed_base: int, index: int) -> int:
    return seed_base + SEED_STRIDE * index + SPLIT_OFFSET[split]


def _init_worker(task: str, camera_name: str, image_size: int, motion_length: int, post_success_steps: int,
                 motion_point: str):
    from r2diff.data import camera, sim

    env = sim.make_env(task, camera_name, image_size)
    _worker.update(env=env, task=task, camera_name=camera_name, motion_length=motion_length,
                   post_success_steps=post_success_steps, motion_point=motion_point,
                   camera=camera.camera_model(env.model, env.data, camera_name, image_size, image_size))


def _episode(seed: int) -> dict:
    from r2diff.data.episode import run_expert

    w = _worker
    return run_expert(w["env"], w["task"], seed, w["camera_name"], w["camera"], w["motion_length"],
                      w["post_success_steps"], w["motion_point"])


class _InlinePool:
    """The single-worker case, run in this process."""

    def submit(self, fn, *args):
        future = Future()
        future.set_result(fn(*args))
        return future

    def shutdown(self, cancel_futures: bool = False):
        pass


def collect(task: str, out: str, train: int = 1000, test: int = 100, image_size: int = 256,
            camera_name: str = "corner", motion_length: int = 100, seed_base: int = 0, workers: int = 1,
            post_success_steps: int = 10, resume: bool = False, overwrite: bool = False,
            progress: bool = True, motion_point: str = "mocap") -> dict:
    """Collect `train` + `test` successful expert episodes into `out`; returns counts and the wall time."""
    from tqdm import tqdm

    from r2diff.data import camera, sim

    sim.check_task(task)
    if motion_point not in storage.MOTION_POINTS:
        raise ValueError(f"motion_point must be one of {storage.MOTION_POINTS}, got {motion_point!r}")
    for name, value, low in (("train", train, 1), ("test", test, 1), ("image_size", image_size, 8),
                             ("motion_length", motion_length, 2), ("workers", workers, 1),
                             ("post_success_steps", post_success_steps, 0)):
        if value < low:
            raise ValueError(f"{name} must be at least {low}, got {value}")
    if os.path.exists(out) and not overwrite:
        raise FileExistsError(f"{out} exists; pass --overwrite to replace it (the old file stays until the new "
                              "one is complete)")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)

    probe = sim.make_env(task)
    cam = camera.camera_model(probe.model, probe.data, camera_name, image_size, image_size)
    sizes = dict(image_size=image_size, motion_length=motion_length, rand_vec_dim=probe._random_reset_space.shape[0],
                 nq=probe.model.nq, nv=probe.model.nv)
    probe.close()
    params = dict(task=task, train=train, test=test, image_size=image_size, camera_name=camera_name,
                  motion_length=motion_length, seed_base=seed_base, post_success_steps=post_success_steps,
                  seed_rule=f"train seed_base+{SEED_STRIDE}k, test seed_base+{SEED_STRIDE}k+1",
                  motion_point=motion_point, resampling="linear in time, T instants evenly spaced over the demo")
    attrs = dict(task=task, camera_name=camera_name, image_size=image_size, motion_length=motion_length,
                 seed_base=seed_base, collection=json.dumps(params))
    writer = storage.Writer(out, attrs, sizes, cam.intrinsics, cam.extrinsics, resume=resume)

    init = (task, camera_name, image_size, motion_length, post_success_steps, motion_point)
    if workers == 1:
        _init_worker(*init)
        pool = _InlinePool()
    else:
        import multiprocessing

        pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_init_worker, initargs=init)
    targets = {"train": train, "test": test}
    done = sum(min(writer.episodes(s), targets[s]) for s in storage.SPLITS)
    start = time.perf_counter()
    bar = tqdm(total=train + test, initial=done, unit="ep", desc=f"collect {task}", disable=not progress,
               dynamic_ncols=True)
    try:
        for split in storage.SPLITS:
            index, failed = writer.next_index(split), writer.failed_seeds(split)
            submitted = index
            pending: deque = deque()
            since_commit = 0
            while writer.episodes(split) + since_commit < targets[split]:
                while len(pending) < 2 * workers:
                    pending.append(pool.submit(_episode, seed_of(split, seed_base, submitted)))
                    submitted += 1
                result = pending.popleft().result()
                index += 1
                if result["success"]:
                    writer.append(split, result)
                    since_commit += 1
                    bar.update(1)
                else:
                    failed.append(result["seed"])
                    bar.set_postfix(expert_failures=len(failed), refresh=False)
                if since_commit >= COMMIT_EVERY:
                    writer.commit(split, index, failed)
                    since_commit = 0
            writer.commit(split, index, failed)
            for future in pending:
                future.cancel()
        counts = {s: dict(episodes=writer.episodes(s), expert_failures=len(writer.failed_seeds(s)),
                          candidates=writer.next_index(s)) for s in storage.SPLITS}
        writer.finish()
    finally:
        bar.close()
        pool.shutdown(cancel_futures=True)
        writer.close()
        if workers == 1:
            _worker.pop("env").close()
    return dict(counts, wall_s=time.perf_counter() - start, path=out)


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

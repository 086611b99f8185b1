"""`r2diff collect`: expert demonstrations of one Meta-World v3 task into an HDF5 dataset.

Seeds: train episode candidates use seed_base + 2k, test candidates seed_base + 2k + 1 (k = 0, 1, ...), so
the splits never share a seed whatever their sizes; candidates whose expert fails are skipped and counted.
Each worker process owns one env; results are written in seed order, so a run with any number of workers
(or a resumed run) produces the same file.
"""

from __future__ import annotations

import json
import os
import time
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor

from r2diff.data import storage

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

"""Execute a dataset's ground-truth motions open-loop and measure the success rate (`r2diff replay`)."""

from __future__ import annotations

import os
import time

import numpy as np

from r2diff.data import storage


def replay(path: str, split: str = "test", limit: int | None = None, controller=None, strip_dir: str | None = None,
           strips: int = 0, progress: bool = True) -> dict:
    from tqdm import tqdm

    from r2diff.data.executor import Controller, Executor, frame_strip

    with storage.open_dataset(path, storage.SIMULATION) as f:
        task, camera_name, size = f.attrs["task"], f.attrs["camera_name"], int(f.attrs["image_size"])
    data = storage.read_stored_split(path, split)
    camera = storage.read_camera(path)
    n = len(data.seed) if limit is None else min(limit, len(data.seed))
    executor = Executor(task, controller or Controller(), camera_name if strips else None, size, data.motion_point)
    results = []
    start = time.perf_counter()
    try:
        for i in tqdm(range(n), unit="ep", desc=f"replay {task} {split}", disable=not progress, dynamic_ncols=True):
            result = executor.run(data.motion[i], data.rand_vec[i], camera, frames=8 if i < strips else 0,
                                  duration=float(data.length[i]))
            if i < strips:
                import matplotlib.image

                matplotlib.image.imsave(os.path.join(strip_dir, f"{task}-{split}-{i}.png"), frame_strip(result.frames))
            results.append(result)
    finally:
        executor.close()
    success = np.array([r.success for r in results])
    return dict(task=task, split=split, episodes=n, motion_point=data.motion_point, mode=executor.controller.mode,
                success_rate=float(success.mean()),
                failed_indices=np.nonzero(~success)[0].tolist(),
                mean_final_distance=float(np.mean([r.final_distance for r in results])),
                mean_object_goal_distance=float(np.mean([r.object_goal_distance for r in results])),
                mean_tracking_error=float(np.mean([r.tracking_error for r in results])),
                wall_s=time.perf_counter() - start)

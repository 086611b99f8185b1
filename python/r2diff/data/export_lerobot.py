"""`r2diff dataset export-lerobot`: a collected dataset as a LeRobot v3.0 dataset (docs/own-robot.md).

A project dataset stores each episode's first RGB-D frame beside its full-rate states. A LeRobot episode has a
frame per state, so every episode is run again from its stored seed: Meta-World's scripted experts and MuJoCo
are deterministic, and each rerun must reproduce the stored trajectory exactly (checked, or the export stops
naming the episode). Each state becomes one row:

- `observation.state` (float64): x, y, z, the position the motion follows (the commanded mocap position for
  schema 2, the hand for schema 1) in the world frame, metres; qx, qy, qz, qw, the hand's orientation in the world
  frame; gripper_opening, Meta-World's normalised finger distance.
- `action` (float64): x, y, z, the commanded position of the next state (the last row repeats its own); gripper, the
  gripper command in [-1, 1] applied from this state on (+1 closes).
- `observation.images.<camera>`: RGB video; `observation.images.<camera>_depth`: depth video (metres, 12-bit log
  codes). The camera calibration of the dataset is in the RGB feature's info, `camera_calibration`.

float64 keeps a round trip through `import-lerobot` exact: the motions it rebuilds equal the stored ones.
"""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np

from r2diff.data import lerobot_format as fmt
from r2diff.data import storage
from r2diff.errors import InputError

STATE_NAMES = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper_opening"]
ACTION_NAMES = ["x", "y", "z", "gripper"]
# A rerun's positions may differ from the stored ones by float rounding on another CPU, not by more.
RERUN_TOLERANCE_M = 1e-6
# Image statistics from every STATS_FRAME_STRIDE-th frame: LeRobot also computes them on a sample of frames.
STATS_FRAME_STRIDE = 5


def _quaternions_xyzw(rotations: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotations).as_quat(canonical=True)


def _rows(episode: dict, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An episode's (L+1, 8) states and (L+1, 4) actions."""
    state = np.concatenate([position, _quaternions_xyzw(episode["hand_rotation"]),
                            np.asarray(episode["gripper_opening"])[:, None]], axis=1)
    target = np.concatenate([position[1:], position[-1:]], axis=0)
    action = np.concatenate([target, np.asarray(episode["gripper_command"])[:, None]], axis=1)
    return state, action


def _tasks_table(tasks: list[str]):
    """meta/tasks.parquet as LeRobot writes it with pandas: the task string is the frame's index."""
    import pyarrow as pa

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


class _Videos:
    """One camera's mp4 files, a new file once the current one passes LeRobot's file size."""

    def __init__(self, root: str, key: str, settings: fmt.VideoSettings, size: int, fps: int):
        self.root, self.key, self.settings, self.size, self.fps = root, key, settings, size, fps
        self.file_index, self.writer = -1, None

    def start_episode(self) -> dict:
        if self.writer is None or self.writer.size_mb() > fmt.VIDEO_FILE_SIZE_IN_MB:
            if self.writer is not None:
                self.writer.close()
            self.file_index += 1
            path = os.path.join(self.root, fmt.VIDEO_PATH.format(video_key=self.key, **self.location()))
            self.writer = fmt.VideoFileWriter(path, self.settings, self.size, self.size, self.fps)
        return {f"videos/{self.key}/chunk_index": self.location()["chunk_index"],
                f"videos/{self.key}/file_index": self.location()["file_index"],
                f"videos/{self.key}/from_timestamp": self.writer.seconds}

    def location(self) -> dict:
        return {"chunk_index": self.file_index // fmt.CHUNKS_SIZE, "file_index": self.file_index % fmt.CHUNKS_SIZE}

    def end_episode(self) -> dict:
        return {f"videos/{self.key}/to_timestamp": self.writer.seconds}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _depth_codec(f) -> fmt.DepthCodec:
    """Quantisation up to the deepest stored value (rounded up to a metre, plus one): no depth is clipped."""
    deepest = max(float(f[split]["depth"][i].max()) for split in storage.SPLITS for i in range(f[split]["depth"].shape[0]))
    return fmt.DepthCodec(depth_max=float(math.ceil(deepest) + 1))


def export_lerobot(path: str, out: str, rgb_video: fmt.VideoSettings = fmt.RGB_VIDEO, force: bool = False,
                   progress: bool = True) -> dict:
    """Write the LeRobot v3.0 dataset of the collected dataset at `path` into the folder `out`; returns counts."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from r2diff.data import camera as camera_lib
    from r2diff.data import sim
    from r2diff.data.episode import run_expert

    if os.path.exists(out) and not (os.path.isdir(out) and not os.listdir(out)) and not force:
        raise InputError(f"{out}: exists and is not an empty folder (--force replaces it)")
    needs = (*storage.SIMULATION, "traj", "success_step")
    with storage.open_dataset(path, needs) as f:
        task, camera_name = str(f.attrs["task"]), str(f.attrs["camera_name"])
        size, T = int(f.attrs["image_size"]), int(f.attrs["motion_length"])
        collection = json.loads(f.attrs["collection"])
        point = storage.motion_point_of(f)
        calibration = fmt.Calibration(f["camera/intrinsics"][()], f["camera/extrinsics"][()], size, size)
        depth_codec = _depth_codec(f)
        splits = {split: {"seed": f[split]["seed"][()], "length": f[split]["length"][()],
                          "position": f[split]["traj"][f"{point}_pos"][()], "start": f[split]["traj_start"][()]}
                  for split in storage.SPLITS}
    try:
        sim.check_task(task)
    except ValueError as error:
        raise InputError(f"{path}: {error}") from None
    env = sim.make_env(task, camera_name, size)
    camera = camera_lib.camera_model(env.model, env.data, camera_name, size, size)
    fps = round(1.0 / env.dt)
    if abs(fps * env.dt - 1.0) > 1e-9:
        raise InputError(f"{task}: its control period {env.dt} s is not a whole number of frames a second")

    tmp = out.rstrip("/") + ".partial"
    shutil.rmtree(tmp, ignore_errors=True)
    rgb_key, depth_key = f"observation.images.{camera_name}", f"observation.images.{camera_name}_depth"
    videos = {rgb_key: _Videos(tmp, rgb_key, rgb_video, size, fps), depth_key: _Videos(tmp, depth_key, fmt.DEPTH_VIDEO, size, fps)}
    columns = {name: [] for name in ("observation.state", "action", *fmt.INDEX_COLUMNS)}
    episodes = []
    # Image statistics from the code counts of every episode's sampled frames: summed, the dataset's.
    rgb_levels, depth_levels = np.arange(256) / 255.0, depth_codec.dequantise(np.arange(fmt.DEPTH_QMAX + 1))
    rgb_counts, depth_counts, sampled_frames = 0, 0, 0
    total = sum(len(s["seed"]) for s in splits.values())
    bar = tqdm(total=total, desc=f"export {task}", unit="episode", disable=not progress)
    try:
        for split in storage.SPLITS:
            s = splits[split]
            for i, seed in enumerate(s["seed"]):
                index = len(episodes)
                length = int(s["length"][i])
                stored = s["position"][s["start"][i]: s["start"][i] + length + 1]
                episode = run_expert(env, task, int(seed), camera_name, camera, T, int(collection.get("post_success_steps", 10)),
                                     point, render_states=True)
                rerun = episode.get(f"{point}_pos")
                if not episode["success"] or rerun.shape != stored.shape or np.abs(rerun - stored).max() > RERUN_TOLERANCE_M:
                    raise InputError(f"{path}: {split} episode {i} (seed {int(seed)}) does not run again as stored "
                                     "(another Meta-World or MuJoCo version than the dataset's `versions`?); nothing written")
                state, action = _rows(episode, stored)
                first = len(columns["index"])
                record = {"episode_index": index, "tasks": [task], "length": length + 1, "data/chunk_index": 0,
                          "data/file_index": 0, "dataset_from_index": first, "dataset_to_index": first + length + 1,
                          "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
                record |= videos[rgb_key].start_episode() | videos[depth_key].start_episode()
                depth_codes = depth_codec.quantise(episode["frames_depth"])
                for rgb, codes in zip(episode["frames_rgb"], depth_codes):
                    videos[rgb_key].writer.add(rgb)
                    videos[depth_key].writer.add(codes)
                record |= videos[rgb_key].end_episode() | videos[depth_key].end_episode()
                columns["observation.state"] += list(state)
                columns["action"] += list(action)
                timestamps = np.arange(length + 1, dtype=np.float32) / np.float32(fps)
                columns["timestamp"] += list(timestamps)
                columns["frame_index"] += list(range(length + 1))
                columns["episode_index"] += [index] * (length + 1)
                columns["index"] += list(range(first, first + length + 1))
                columns["task_index"] += [0] * (length + 1)
                frames = len(episode["frames_rgb"][::STATS_FRAME_STRIDE])
                episode_rgb = fmt.code_counts(episode["frames_rgb"][::STATS_FRAME_STRIDE], 256)
                episode_depth = fmt.code_counts(depth_codes[::STATS_FRAME_STRIDE][..., None], fmt.DEPTH_QMAX + 1)
                rgb_counts, depth_counts, sampled_frames = rgb_counts + episode_rgb, depth_counts + episode_depth, sampled_frames + frames
                record |= _episode_stats(state, action, timestamps, first, index,
                                         {rgb_key: fmt.image_stats(episode_rgb, rgb_levels, frames),
                                          depth_key: fmt.image_stats(episode_depth, depth_levels, frames)})
                episodes.append(record)
                bar.update(1)
    finally:
        bar.close()
        env.close()
        for video in videos.values():
            video.close()

    vector = lambda rows, width: pa.array([np.asarray(r, dtype=np.float64) for r in rows], pa.list_(pa.float64(), width))
    data = pa.table({"observation.state": vector(columns["observation.state"], len(STATE_NAMES)),
                     "action": vector(columns["action"], len(ACTION_NAMES)),
                     "timestamp": pa.array(columns["timestamp"], pa.float32()),
                     **{name: pa.array(columns[name], pa.int64()) for name in fmt.INDEX_COLUMNS[1:]}})
    os.makedirs(os.path.dirname(os.path.join(tmp, fmt.DATA_PATH.format(chunk_index=0, file_index=0))), exist_ok=True)
    pq.write_table(data, os.path.join(tmp, fmt.DATA_PATH.format(chunk_index=0, file_index=0)))
    os.makedirs(os.path.join(tmp, os.path.dirname(fmt.EPISODES_PATH.format(chunk_index=0, file_index=0))), exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), os.path.join(tmp, fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)))
    pq.write_table(_tasks_table([task]), os.path.join(tmp, fmt.TASKS_PATH))

    train = len(splits["train"]["seed"])
    info = {
        "codebase_version": fmt.CODEBASE_VERSION, "robot_type": "sawyer", "fps": fps,
        "total_episodes": len(episodes), "total_frames": len(columns["index"]), "total_tasks": 1,
        "chunks_size": fmt.CHUNKS_SIZE, "data_files_size_in_mb": fmt.DATA_FILE_SIZE_IN_MB,
        "video_files_size_in_mb": fmt.VIDEO_FILE_SIZE_IN_MB, "data_path": fmt.DATA_PATH, "video_path": fmt.VIDEO_PATH,
        "splits": {"train": f"0:{train}", "test": f"{train}:{len(episodes)}"},
        "features": {
            "observation.state": {"dtype": "float64", "shape": [len(STATE_NAMES)], "names": STATE_NAMES},
            "action": {"dtype": "float64", "shape": [len(ACTION_NAMES)], "names": ACTION_NAMES},
            rgb_key: {"dtype": "video", "shape": [size, size, 3], "names": ["height", "width", "channels"],
                      "info": rgb_video.info(size, size, 3, fps) | {"is_depth_map": False,
                                                                   fmt.CALIBRATION_KEY: calibration.to_json()}},
            depth_key: {"dtype": "video", "shape": [size, size, 1], "names": ["height", "width", "channels"],
                        "info": fmt.DEPTH_VIDEO.info(size, size, 1, fps) | depth_codec.info()
                        | {"is_depth_map": True, "depth_unit": "m"}},
            "timestamp": {"dtype": "float32", "shape": [1], "names": None},
            **{name: {"dtype": "int64", "shape": [1], "names": None} for name in fmt.INDEX_COLUMNS[1:]},
        },
    }
    stats = {"observation.state": fmt.feature_stats(np.array(columns["observation.state"])),
             "action": fmt.feature_stats(np.array(columns["action"])),
             rgb_key: fmt.image_stats(rgb_counts, rgb_levels, sampled_frames),
             depth_key: fmt.image_stats(depth_counts, depth_levels, sampled_frames),
             **{name: fmt.feature_stats(np.array(columns[name])[:, None]) for name in fmt.INDEX_COLUMNS}}
    for name, content in ((fmt.INFO_PATH, info), (fmt.STATS_PATH, stats)):
        with open(os.path.join(tmp, name), "w") as handle:
            json.dump(content, handle, indent=2)
    if os.path.exists(out):
        shutil.rmtree(out)
    os.replace(tmp, out)
    return {"episodes": len(episodes), "frames": len(columns["index"]), "fps": fps}


def _episode_stats(state, action, timestamps, first, index, images: dict) -> dict:
    """The per-episode `stats/<feature>/<statistic>` columns of meta/episodes; `images`: each video's image_stats."""
    rows = len(timestamps)
    per_feature = {"observation.state": fmt.feature_stats(state), "action": fmt.feature_stats(action), **images,
                   "timestamp": fmt.feature_stats(timestamps[:, None]),
                   "frame_index": fmt.feature_stats(np.arange(rows)[:, None]),
                   "episode_index": fmt.feature_stats(np.full((rows, 1), index)),
                   "index": fmt.feature_stats(np.arange(first, first + rows)[:, None]),
                   "task_index": fmt.feature_stats(np.zeros((rows, 1)))}
    return {f"stats/{feature}/{name}": value for feature, stats in per_feature.items() for name, value in stats.items()}

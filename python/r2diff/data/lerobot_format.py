"""LeRobot dataset format v3.0: its paths, its video and depth encodings and its camera calibration, as the
exporter and importer of `r2diff dataset` share them (docs/own-robot.md).

Facts of the format (huggingface/lerobot, src/lerobot/datasets/ and src/lerobot/configs/video.py): one
`meta/info.json` (codebase_version "v3.0", fps, features, path templates, splits); frames as rows of
`data/chunk-CCC/file-FFF.parquet`, every row with timestamp (float32, seconds within its episode),
frame_index, episode_index, index (global) and task_index (int64); episodes in
`meta/episodes/chunk-CCC/file-FFF.parquet` (length, the rows `dataset_from_index`..`dataset_to_index`, and per
video key the file and the `from_timestamp`/`to_timestamp` of its frames in that file); `meta/tasks.parquet`
(the task strings, column task_index); `meta/stats.json`. Episodes are concatenated into one mp4 per camera
and file. A depth map is a video of 12-bit codes, logarithmically quantised between `depth_min` and
`depth_max` metres after a `shift` (`info`: `is_depth_map`, `depth_unit` and `video.depth_min`, ...).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import numpy as np

from r2diff.errors import InputError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_SIZE_IN_MB = 100
VIDEO_FILE_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# Where the exporter writes the camera calibration: in the RGB feature's `info` (LeRobot keeps a feature's
# info as written and ignores keys it does not know).
CALIBRATION_KEY = "camera_calibration"
# Timestamps locate frames in a video; LeRobot's own tolerance.
TIMESTAMP_TOLERANCE_S = 1e-4

# Depth quantisation: LeRobot's defaults except depth_max, which the exporter raises to the deepest value
# stored (Meta-World's background lies at up to ~85 m; a clipped depth would not come back).
DEPTH_QMAX = 4095
DEPTH_MIN = 0.01
DEPTH_SHIFT = 3.5


@dataclass(frozen=True)
class DepthCodec:
    """12-bit codes <-> metres: q = round(4095 (log(d + shift) - log(min + shift)) / (log(max + shift) -
    log(min + shift))) for use_log, else linear between min and max."""

    depth_min: float = DEPTH_MIN
    depth_max: float = 10.0
    shift: float = DEPTH_SHIFT
    use_log: bool = True

    def _range(self):
        if self.use_log:
            return math.log(self.depth_min + self.shift), math.log(self.depth_max + self.shift)
        return self.depth_min, self.depth_max

    def quantise(self, depth: np.ndarray) -> np.ndarray:
        low, high = self._range()
        depth = np.asarray(depth, dtype=np.float64)
        norm = ((np.log(depth + self.shift) if self.use_log else depth) - low) / (high - low)
        return np.rint(norm * DEPTH_QMAX).clip(0, DEPTH_QMAX).astype(np.uint16)

    def dequantise(self, codes: np.ndarray) -> np.ndarray:
        low, high = self._range()
        value = np.asarray(codes, dtype=np.float64) / DEPTH_QMAX * (high - low) + low
        return ((np.exp(value) - self.shift) if self.use_log else value).astype(np.float32)

    def info(self) -> dict:
        return {"video.depth_min": self.depth_min, "video.depth_max": self.depth_max, "video.shift": self.shift,
                "video.use_log": self.use_log}

    @classmethod
    def from_info(cls, info: dict, key: str) -> DepthCodec:
        """The codec a depth feature's `info` names; LeRobot's defaults for what it leaves out."""
        values = {name: info.get(f"video.{name}", getattr(cls, name)) for name in ("depth_min", "depth_max", "shift", "use_log")}
        for name in ("depth_min", "depth_max", "shift"):
            if not isinstance(values[name], (int, float)) or not math.isfinite(values[name]):
                raise InputError(f"depth feature {key!r}: info video.{name} is {values[name]!r}, not a number")
        if values["depth_max"] <= values["depth_min"] or (values["use_log"] and values["depth_min"] + values["shift"] <= 0):
            raise InputError(f"depth feature {key!r}: its quantisation range ({values}) is empty or has no logarithm")
        return cls(float(values["depth_min"]), float(values["depth_max"]), float(values["shift"]), bool(values["use_log"]))


@dataclass(frozen=True)
class VideoSettings:
    """How a camera's frames are encoded. The RGB default is H.264 4:4:4 at CRF 6: its worst frame of a push,
    basketball and assembly demonstration keeps 41.4 dB PSNR at 128 px and 43.4 dB at 256 px (CRF 10: 38.4 and
    40.6); LeRobot's own default (AV1 4:2:0, CRF 30) leaves 35 dB on these renders, its chroma subsampling alone
    ~37 dB."""

    codec: str = "libx264"
    pix_fmt: str = "yuv444p"
    crf: int | None = 6
    gop: int = 2
    options: tuple[tuple[str, str], ...] = ()

    def info(self, height: int, width: int, channels: int, fps: int) -> dict:
        return {"video.height": height, "video.width": width, "video.codec": self.codec, "video.pix_fmt": self.pix_fmt,
                "video.fps": fps, "video.channels": channels, "video.g": self.gop, "video.crf": self.crf,
                "has_audio": False}


RGB_VIDEO = VideoSettings()
DEPTH_VIDEO = VideoSettings(codec="libx265", pix_fmt="gray12le", crf=None, options=(("x265-params", "lossless=1:log-level=error"),))


class VideoFileWriter:
    """Frames appended to one mp4 (episodes one after another); `seconds` is the time of the next frame.

    Every encoder call runs on the writer's own thread: the x265 that PyAV bundles returns from its MMX code without
    EMMS, which leaves the calling thread's x87 registers full, and LAPACK's x87 code in that thread then computes
    NaN (numpy.linalg.qr of a 100 x 24 matrix, measured; tests/python/test_lerobot.py checks it)."""

    def __init__(self, path: str, settings: VideoSettings, width: int, height: int, fps: int):
        from concurrent.futures import ThreadPoolExecutor

        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.path, self.settings, self.frames, self.fps = path, settings, 0, fps
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="video-encoder")
        self._run(self._open, width, height)

    def _run(self, fn, *args):
        return self._thread.submit(fn, *args).result()

    def _open(self, width: int, height: int) -> None:
        import av

        self.container = av.open(self.path, "w", format="mp4")
        self.stream = self.container.add_stream(self.settings.codec, rate=self.fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, self.settings.pix_fmt
        options = dict(self.settings.options)
        if self.settings.crf is not None:
            options["crf"] = str(self.settings.crf)
        self.stream.options = options
        self.stream.codec_context.gop_size = self.settings.gop

    @property
    def seconds(self) -> float:
        return self.frames / self.fps

    def add(self, frame: np.ndarray) -> None:
        """An RGB uint8 (H, W, 3) frame, or 12-bit codes uint16 (H, W) for a gray12le stream."""
        self._run(self._encode, frame)
        self.frames += 1

    def _encode(self, frame: np.ndarray) -> None:
        import av

        image = av.VideoFrame.from_ndarray(frame, format="rgb24" if frame.ndim == 3 else "gray12le")
        image.pts = self.frames
        for packet in self.stream.encode(image):
            self.container.mux(packet)

    def size_mb(self) -> float:
        return os.path.getsize(self.path) / 2**20 if os.path.exists(self.path) else 0.0

    def close(self) -> None:
        self._run(self._close)
        self._thread.shutdown()

    def _close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def read_video_frames(path: str, timestamps: list[float], depth: bool = False) -> list[np.ndarray]:
    """The frames of an mp4 shown at `timestamps` (seconds, LeRobot's tolerance): RGB uint8 (H, W, 3), or for a
    depth video its codes as uint16 (H, W). Decodes the file once, in order."""
    import av

    if not os.path.isfile(path):
        raise InputError(f"{path}: video file missing")
    wanted = sorted(set(timestamps))
    found: dict[float, np.ndarray] = {}
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            position = 0
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                seconds = float(frame.pts * stream.time_base)
                while position < len(wanted) and wanted[position] < seconds - TIMESTAMP_TOLERANCE_S:
                    position += 1  # no frame at that time: reported below
                if position < len(wanted) and abs(wanted[position] - seconds) <= TIMESTAMP_TOLERANCE_S:
                    found[wanted[position]] = frame.to_ndarray() if depth else frame.to_ndarray(format="rgb24")
                    position += 1
                if position == len(wanted):
                    break
    except av.error.FFmpegError as error:
        raise InputError(f"{path}: cannot decode the video ({error})") from None
    missing = [t for t in wanted if t not in found]
    if missing:
        raise InputError(f"{path}: no frame at {missing[0]:.4f} s ({len(missing)} timestamps without a frame)")
    return [found[t] for t in timestamps]


@dataclass(frozen=True)
class Calibration:
    """A pinhole camera for images of width x height: intrinsics K (3x3, pixel (0, 0) the centre of the top-left
    pixel) and extrinsics world -> camera (4x4, OpenCV axes: x right, y down, z forward), the world being the frame
    the end-effector poses are given in."""

    intrinsics: np.ndarray
    extrinsics: np.ndarray
    width: int
    height: int

    def to_json(self) -> dict:
        return {"width": self.width, "height": self.height, "intrinsics": self.intrinsics.tolist(),
                "extrinsics": self.extrinsics.tolist()}

    @classmethod
    def from_json(cls, data, source: str) -> Calibration:
        if not isinstance(data, dict):
            raise InputError(f"{source}: a calibration is a JSON object with width, height, intrinsics, extrinsics")
        missing = [key for key in ("width", "height", "intrinsics", "extrinsics") if key not in data]
        if missing:
            raise InputError(f"{source}: calibration lacks {', '.join(missing)}")
        for key in ("width", "height"):
            if not isinstance(data[key], int) or isinstance(data[key], bool) or data[key] < 1:
                raise InputError(f"{source}: calibration {key} is {data[key]!r}, not a positive integer")
        arrays = {}
        for key, shape in (("intrinsics", (3, 3)), ("extrinsics", (4, 4))):
            try:
                value = np.array(data[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError(f"{source}: calibration {key} is not a matrix of numbers") from None
            if value.shape != shape:
                raise InputError(f"{source}: calibration {key} has shape {value.shape}, expected {shape}")
            if not np.all(np.isfinite(value)):
                raise InputError(f"{source}: calibration {key} has NaN or infinite entries")
            arrays[key] = value
        K, E = arrays["intrinsics"], arrays["extrinsics"]
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or np.any(K[2] != (0, 0, 1)) or K[1, 0] != 0:
            raise InputError(f"{source}: calibration intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        R = E[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or np.any(E[3] != (0, 0, 0, 1)):
            raise InputError(f"{source}: calibration extrinsics must be a rigid world -> camera transform "
                             "(a proper rotation and a translation, last row 0 0 0 1)")
        return cls(K, E, int(data["width"]), int(data["height"]))

    @classmethod
    def read(cls, path: str) -> Calibration:
        if not os.path.isfile(path):
            raise InputError(f"{path}: no such calibration file")
        try:
            with open(path) as f:
                data = json.load(f)
        except (UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputError(f"{path}: not a JSON calibration file ({error})") from None
        return cls.from_json(data, path)

    def square(self, size: int) -> tuple[Calibration, tuple[int, int, int]]:
        """The calibration of the centred square crop resized to size x size, and the crop (top, left, side)."""
        side = min(self.width, self.height)
        top, left = (self.height - side) // 2, (self.width - side) // 2
        scale = size / side
        K = self.intrinsics.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[0, 2] = (K[0, 2] - left + 0.5) * scale - 0.5
        K[1, 2] = (K[1, 2] - top + 0.5) * scale - 0.5
        return Calibration(K, self.extrinsics, size, size), (top, left, side)


def feature_stats(values: np.ndarray) -> dict:
    """LeRobot's statistics of one feature over rows (first axis): min, max, mean, std, count and quantiles."""
    values = np.asarray(values, dtype=np.float64)
    stats = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
             "count": np.array([values.shape[0]])}
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = np.quantile(values, q, axis=0)
    return {name: np.asarray(value).tolist() for name, value in stats.items()}


def code_counts(codes: np.ndarray, levels: int) -> np.ndarray:
    """(..., C) integer codes in 0..levels-1 (8-bit colour, 12-bit depth codes) -> their counts per channel (C, levels)."""
    flat = np.asarray(codes).reshape(-1, codes.shape[-1])
    return np.stack([np.bincount(flat[:, c], minlength=levels) for c in range(flat.shape[1])])


def image_stats(counts: np.ndarray, values: np.ndarray, frames: int) -> dict:
    """LeRobot's per-channel statistics, shaped (C, 1, 1), of pixels that take one of `values` (L,), from their counts
    (C, L) (code_counts): the same numbers as over the pixels themselves (quantiles interpolated between order
    statistics as numpy's), in memory that does not grow with the frames; counts of episodes add up."""
    counts, values = np.asarray(counts, dtype=np.int64), np.asarray(values, dtype=np.float64)
    total = counts.sum(axis=1)
    mean = counts @ values / total
    stats = {"min": [values[np.flatnonzero(c)[0]] for c in counts], "max": [values[np.flatnonzero(c)[-1]] for c in counts],
             "mean": mean, "std": np.sqrt((counts * (values[None] - mean[:, None]) ** 2).sum(axis=1) / total)}
    cumulative = np.cumsum(counts, axis=1)

    def order_statistic(channel: int, k: int) -> float:  # the k-th smallest pixel (from 0) of a channel
        return values[np.searchsorted(cumulative[channel], k, side="right")]

    for q in QUANTILES:
        row = []
        for channel, n in enumerate(total):
            position = q * (n - 1)
            low = int(np.floor(position))
            a, b = order_statistic(channel, low), order_statistic(channel, min(low + 1, n - 1))
            row.append(a + (b - a) * (position - low))
        stats[f"q{round(q * 100):02d}"] = row
    return {name: np.reshape(value, (-1, 1, 1)).tolist() for name, value in stats.items()} | {"count": [frames]}

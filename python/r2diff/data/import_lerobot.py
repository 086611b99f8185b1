"""`r2diff dataset import-lerobot`: a LeRobot v3.0 dataset that holds an end-effector pose, as a project
dataset a model trains on (docs/own-robot.md).

Each episode gives one training example, as a collected one does: its first frame (RGB from a video or an image
feature, and depth where the dataset has a depth video; an RGB-only dataset trains an RGB-only model), cropped to a
centred square and resized to `image_size`) and its motion, the end-effector's L + 1 poses resampled to T states
[u, v, z, r6d, g] through the camera calibration, with its length L kept as the motion's duration. Columns are
named `FEATURE:SELECTION`, the selection being indices or the feature's dimension names, e.g.
`observation.state:x,y,z` or `action:0,1,2`. Every check runs before anything is written: a missing key, a
selection of the wrong width, a convention that does not fit or a frame that is not there is one line naming it.
"""

from __future__ import annotations

import glob
import io
import json
import os
from dataclasses import dataclass

import numpy as np

from r2diff.data import lerobot_format as fmt
from r2diff.data import motion as motion_lib
from r2diff.data import storage
from r2diff.data.camera import Camera
from r2diff.errors import InputError

NO_DEPTH = "none"
ROTATION_FORMATS = ("quat-xyzw", "quat-wxyz", "matrix", "rotvec", "euler-xyz", "euler-XYZ", "euler-zyx", "euler-ZYX")
POSITION_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
NUMERIC_DTYPES = ("float32", "float64", "int32", "int64")
# The features a colour image is read from: a video, or an image stored in the data rows (PNG/JPEG bytes).
IMAGE_DTYPES = ("video", "image")
ROTATION_WIDTH = {"quat-xyzw": 4, "quat-wxyz": 4, "matrix": 9, "rotvec": 3}


@dataclass(frozen=True)
class Column:
    """Some dimensions of one feature of the data rows."""

    feature: str
    indices: tuple[int, ...]

    @classmethod
    def parse(cls, text: str, option: str, features: dict, width: int | None) -> Column:
        feature, _, selection = text.partition(":")
        if feature not in features:
            numeric = sorted(k for k, v in features.items() if v.get("dtype") in NUMERIC_DTYPES)
            raise InputError(f"{option} {text}: the dataset has no feature {feature!r} (its numeric features: {', '.join(numeric)})")
        spec = features[feature]
        if spec.get("dtype") not in NUMERIC_DTYPES:
            raise InputError(f"{option} {text}: feature {feature!r} is {spec.get('dtype')}, not numeric")
        size = int(np.prod(spec.get("shape", [1])))
        names = spec.get("names")
        names = list(names) if isinstance(names, list) and all(isinstance(n, str) for n in names) else []
        indices = []
        for item in (selection.split(",") if selection else [str(i) for i in range(size)]):
            item = item.strip()
            if item in names:
                indices.append(names.index(item))
            elif item.isdigit() and int(item) < size:
                indices.append(int(item))
            else:
                known = f"names {', '.join(names)} or " if names else ""
                raise InputError(f"{option} {text}: {item!r} is not a dimension of {feature!r} ({known}indices 0..{size - 1})")
        if width is not None and len(indices) != width:
            raise InputError(f"{option} {text}: selects {len(indices)} values, {width} are needed")
        return cls(feature, tuple(indices))


@dataclass(frozen=True)
class Mapping:
    """What the importer takes from each row, and how to read it."""

    image_key: str | None = None  # None: the dataset's only RGB video
    depth_key: str | None = None  # None: its only depth video, or none; NO_DEPTH: RGB only
    position: str = "observation.state:x,y,z"
    position_unit: str = "m"
    rotation: str | None = "observation.state:qx,qy,qz,qw"  # None: a fixed orientation
    rotation_format: str = "quat-xyzw"
    degrees: bool = False
    gripper: str = "action:gripper"
    gripper_open: float = -1.0
    gripper_closed: float = 1.0


def _rotations(values: np.ndarray, rotation_format: str, degrees: bool) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    if rotation_format == "quat-xyzw":
        rotation = Rotation.from_quat(values)
    elif rotation_format == "quat-wxyz":
        rotation = Rotation.from_quat(values[:, [1, 2, 3, 0]])
    elif rotation_format == "matrix":
        matrices = values.reshape(-1, 3, 3)
        if np.abs(matrices @ np.swapaxes(matrices, 1, 2) - np.eye(3)).max() > 1e-3 or np.linalg.det(matrices).min() < 0:
            raise ValueError("the rotation matrices (row-major) are not proper rotations")
        return matrices
    elif rotation_format == "rotvec":
        rotation = Rotation.from_rotvec(values, degrees=degrees)
    else:
        rotation = Rotation.from_euler(rotation_format.removeprefix("euler-"), values, degrees=degrees)
    return rotation.as_matrix()


def _is_depth(spec: dict) -> bool:
    info = spec.get("info") or {}
    return bool(info.get("is_depth_map") or info.get("video.is_depth_map"))


def _with_camera_keys(mapping: Mapping, features: dict, root: str) -> Mapping:
    """The mapping with its image and depth keys chosen where it leaves them out: the dataset's only colour image
    (video or image feature) and only depth video."""
    from dataclasses import replace

    for field, option, depth in (("image_key", "--image-key", False), ("depth_key", "--depth-key", True)):
        if getattr(mapping, field) is None:
            dtypes = ("video",) if depth else IMAGE_DTYPES
            keys = sorted(k for k, v in features.items() if v.get("dtype") in dtypes and _is_depth(v) == depth)
            if depth and not keys:
                keys = [NO_DEPTH]  # an RGB camera: the dataset trains an RGB-only model
            if len(keys) != 1:
                kind = "depth videos" if depth else "colour images (video or image features)"
                raise InputError(f"{root}: {len(keys)} {kind} ({', '.join(keys) or 'none'}); name one with {option}")
            mapping = replace(mapping, **{field: keys[0]})
    return mapping


def _decode_image(cell, root: str, where: str) -> np.ndarray:
    """One image feature's value (LeRobot stores {bytes, path}) -> (H, W, 3) uint8; RGBA loses its alpha, any other
    mode is refused."""
    from PIL import Image, UnidentifiedImageError

    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if data is None and isinstance(cell, dict) and cell.get("path"):
        path = cell["path"] if os.path.isabs(cell["path"]) else os.path.join(root, cell["path"])
        if not os.path.isfile(path):
            raise InputError(f"{where}: its image {path} is missing")
        with open(path, "rb") as f:
            data = f.read()
    if not isinstance(data, (bytes, bytearray)):
        raise InputError(f"{where}: the image holds neither bytes nor a path")
    try:
        image = Image.open(io.BytesIO(data))
        image.load()
    except (UnidentifiedImageError, OSError) as error:
        raise InputError(f"{where}: not a readable image ({error})") from None
    if image.mode not in ("RGB", "RGBA"):
        raise InputError(f"{where}: a {image.mode} image; the colour image must be 8-bit RGB")
    return np.asarray(image.convert("RGB"))


def _read_image_frames(paths: list[str], key: str, wanted: list[tuple[int, int]], root: str) -> dict:
    """The image feature `key` of the data rows (episode, frame) in `wanted` -> {(episode, frame): (H, W, 3) uint8};
    only those rows' images are read."""
    import pyarrow.parquet as pq

    frames, wanted_set = {}, set(wanted)
    for path in paths:
        table = pq.read_table(path, columns=["episode_index", "frame_index", key],
                              filters=[("frame_index", "in", sorted({f for _, f in wanted}))])
        for e, f, cell in zip(table["episode_index"].to_pylist(), table["frame_index"].to_pylist(), table[key].to_pylist()):
            if (e, f) in wanted_set:
                frames[(e, f)] = _decode_image(cell, root, f"{path}: {key} of episode {e}, frame {f}")
    missing = [w for w in wanted if w not in frames]
    if missing:
        raise InputError(f"{root}: no {key} image in the data rows of episode {missing[0][0]}, frame {missing[0][1]}")
    return frames


def _read_json(path: str, what: str):
    if not os.path.isfile(path):
        raise InputError(f"{path}: missing ({what})")
    try:
        with open(path) as f:
            return json.load(f)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise InputError(f"{path}: not JSON ({error})") from None


def _read_parquet(paths: list[str], columns: list[str] | None, what: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not paths:
        raise InputError(f"no {what} parquet files")
    tables = []
    for path in paths:
        try:
            names = pq.read_schema(path).names
            missing = [c for c in columns or () if c not in names]
            if missing:
                raise InputError(f"{path}: {what} has no column {', '.join(missing)}")
            table = pq.read_table(path, columns=columns)  # only these: image features can be most of the file
        except (pa.ArrowInvalid, OSError) as error:
            raise InputError(f"{path}: not a readable parquet file ({error})") from None
        tables.append(table)
    return pa.concat_tables(tables, promote_options="default")


def _episode_range(text: str, option: str, total: int) -> range:
    start, sep, stop = str(text).partition(":")
    try:
        first, last = int(start), int(stop)
    except ValueError:
        raise InputError(f"{option} {text}: an episode range is START:STOP, e.g. 0:400") from None
    if not sep or not 0 <= first < last <= total:
        raise InputError(f"{option} {text}: not a range of episodes within 0:{total}")
    return range(first, last)


def _square(frames: np.ndarray, crop: tuple[int, int, int], size: int) -> np.ndarray:
    """(N, H, W[, C]) frames -> their centred square crop resized to size x size (area average; float32)."""
    import torch
    import torch.nn.functional as F

    top, left, side = crop
    cropped = np.asarray(frames[:, top: top + side, left: left + side], dtype=np.float32)
    if side == size:
        return cropped
    tensor = torch.from_numpy(cropped if cropped.ndim == 4 else cropped[..., None]).permute(0, 3, 1, 2)
    resized = F.interpolate(tensor, size=(size, size), mode="area" if side > size else "bilinear")
    result = resized.permute(0, 2, 3, 1).numpy()
    return result if cropped.ndim == 4 else result[..., 0]


def import_lerobot(root: str, out: str, mapping: Mapping, calibration_path: str | None = None, train: str | None = None,
                   test: str | None = None, image_size: int | None = None, motion_length: int = 100,
                   task: str | None = None, force: bool = False) -> dict:
    """Write the project dataset of the LeRobot v3.0 dataset in the folder `root` to `out`; returns counts."""
    import h5py

    if not os.path.isdir(root):
        raise InputError(f"{root}: not a folder (a LeRobot dataset is a folder with meta/info.json)")
    if os.path.exists(out) and not force:
        raise InputError(f"{out}: exists (--force replaces it)")
    if motion_length < 2:
        raise InputError(f"--motion-length {motion_length}: a motion has at least 2 states")
    info = _read_json(os.path.join(root, fmt.INFO_PATH), "the dataset's info")
    if not isinstance(info, dict) or info.get("codebase_version") != fmt.CODEBASE_VERSION:
        found = info.get("codebase_version") if isinstance(info, dict) else None
        raise InputError(f"{root}: codebase_version {found!r}; this importer reads LeRobot {fmt.CODEBASE_VERSION} datasets")
    features, fps = info.get("features"), info.get("fps")
    if not isinstance(features, dict) or not isinstance(fps, (int, float)) or fps <= 0:
        raise InputError(f"{root}/{fmt.INFO_PATH}: needs a features object and a positive fps")

    mapping = _with_camera_keys(mapping, features, root)
    camera_keys = [mapping.image_key] + ([] if mapping.depth_key == NO_DEPTH else [mapping.depth_key])
    for key, what, dtypes in zip(camera_keys, ("--image-key", "--depth-key"), (IMAGE_DTYPES, ("video",))):
        spec = features.get(key)
        if spec is None:
            images = sorted(k for k, v in features.items() if v.get("dtype") in IMAGE_DTYPES)
            raise InputError(f"{what} {key}: the dataset has no feature {key!r} (its images and videos: "
                             f"{', '.join(images) or 'none'})")
        if spec.get("dtype") not in dtypes:
            raise InputError(f"{what} {key}: feature {key!r} is {spec.get('dtype')!r}; the importer reads "
                             f"{' or '.join(dtypes)} features here")
    video_keys = [k for k in camera_keys if features[k].get("dtype") == "video"]
    depth_codec = None
    if mapping.depth_key != NO_DEPTH:
        if not _is_depth(features[mapping.depth_key]):
            raise InputError(f"--depth-key {mapping.depth_key}: the feature is not marked is_depth_map")
        depth_codec = fmt.DepthCodec.from_info(features[mapping.depth_key].get("info") or {}, mapping.depth_key)
    position = Column.parse(mapping.position, "--position", features, 3)
    if mapping.position_unit not in POSITION_UNITS:
        raise InputError(f"--position-unit {mapping.position_unit}: one of {', '.join(POSITION_UNITS)}")
    if mapping.rotation_format not in ROTATION_FORMATS:
        raise InputError(f"--rotation-format {mapping.rotation_format}: one of {', '.join(ROTATION_FORMATS)}")
    rotation = (Column.parse(mapping.rotation, "--rotation", features, ROTATION_WIDTH.get(mapping.rotation_format, 3))
                if mapping.rotation else None)
    gripper = Column.parse(mapping.gripper, "--gripper", features, 1)
    if not (np.isfinite(mapping.gripper_open) and np.isfinite(mapping.gripper_closed)) or mapping.gripper_open == mapping.gripper_closed:
        raise InputError(f"--gripper-open {mapping.gripper_open} and --gripper-closed {mapping.gripper_closed}: two different numbers")

    height, width = (int(v) for v in features[mapping.image_key].get("shape", [0, 0])[:2])
    if calibration_path:
        calibration = fmt.Calibration.read(calibration_path)
    else:
        stored = (features[mapping.image_key].get("info") or {}).get(fmt.CALIBRATION_KEY)
        if stored is None:
            raise InputError(f"{root}: --calibration is needed: the feature {mapping.image_key!r} carries no "
                             f"{fmt.CALIBRATION_KEY} (docs/own-robot.md describes the file)")
        calibration = fmt.Calibration.from_json(stored, f"{root}/{fmt.INFO_PATH} {mapping.image_key}")
    if (calibration.width, calibration.height) != (width, height):
        raise InputError(f"the calibration is for {calibration.width}x{calibration.height} images, "
                         f"{mapping.image_key} is {width}x{height}")
    size = image_size or min(width, height)
    if size < 8:
        raise InputError(f"--image-size {size}: at least 8")
    square, crop = calibration.square(size)
    camera = Camera(square.intrinsics, square.extrinsics, size, size)

    episodes = _read_parquet(sorted(glob.glob(os.path.join(root, "meta/episodes/*/*.parquet"))), None, "episodes")
    video_columns = [f"videos/{k}/{c}" for k in video_keys
                     for c in ("chunk_index", "file_index", "from_timestamp")]
    missing = [c for c in ("episode_index", "length", *video_columns) if c not in episodes.column_names]
    if missing:
        raise InputError(f"{root}/meta/episodes: no column {', '.join(missing)}")
    episodes = sorted(episodes.select(["episode_index", "length", *video_columns]).to_pylist(), key=lambda e: e["episode_index"])
    if [e["episode_index"] for e in episodes] != list(range(len(episodes))):
        raise InputError(f"{root}/meta/episodes: episode_index is not 0..{len(episodes) - 1}")
    splits_info = info.get("splits") or {}
    chosen = {}
    for split, text in (("train", train), ("test", test)):
        text = text if text is not None else splits_info.get(split)
        if text is None:
            raise InputError(f"{root}: its info.json names no {split!r} split; choose it with --{split} START:STOP")
        chosen[split] = _episode_range(text, f"--{split}", len(episodes))
    if set(chosen["train"]) & set(chosen["test"]):
        raise InputError(f"--train {chosen['train'].start}:{chosen['train'].stop} and --test "
                         f"{chosen['test'].start}:{chosen['test'].stop} share episodes")

    columns = sorted({"episode_index", "frame_index", position.feature, gripper.feature} | ({rotation.feature} if rotation else set()))
    data_paths = sorted(glob.glob(os.path.join(root, "data/*/*.parquet")))
    data = _read_parquet(data_paths, columns, "data").to_pydict()
    order = np.lexsort((np.asarray(data["frame_index"]), np.asarray(data["episode_index"])))
    episode_of = np.asarray(data["episode_index"])[order]
    frame_of = np.asarray(data["frame_index"])[order]
    values = {name: np.asarray(data[name], dtype=np.float64)[order].reshape(len(order), -1)
              for name in columns if name not in ("episode_index", "frame_index")}
    present, starts, counts = np.unique(episode_of, return_index=True, return_counts=True)
    bounds = {int(e): (int(a), int(a + n)) for e, a, n in zip(present, starts, counts)}

    result = {}
    for split, indices in chosen.items():
        motions, lengths = [], []
        firsts = {key: {} for key in video_keys}
        for e in indices:
            if e not in bounds or bounds[e][1] - bounds[e][0] < 2:
                raise InputError(f"{root}: episode {e} has {0 if e not in bounds else bounds[e][1] - bounds[e][0]} "
                                 "data rows; a demonstration needs at least 2")
            a, b = bounds[e]
            if episodes[e]["length"] != b - a:
                raise InputError(f"{root}: episode {e}: meta/episodes says {episodes[e]['length']} frames, the data rows "
                                 f"hold {b - a}")
            pos = values[position.feature][a:b][:, list(position.indices)] * POSITION_UNITS[mapping.position_unit]
            rot = (values[rotation.feature][a:b][:, list(rotation.indices)] if rotation else None)
            grip = values[gripper.feature][a:b][:, gripper.indices[0]]
            for name, array in (("position", pos), ("rotation", rot), ("gripper", grip)):
                if array is not None and not np.all(np.isfinite(array)):
                    raise InputError(f"{root}: episode {e}: the {name} columns hold NaN or infinite values")
            try:
                rotations = (_rotations(rot, mapping.rotation_format, mapping.degrees) if rot is not None
                             else np.tile(np.eye(3), (b - a, 1, 1)))
            except ValueError as error:
                raise InputError(f"--rotation {mapping.rotation} ({mapping.rotation_format}): episode {e}: {error}") from None
            g = (grip - mapping.gripper_closed) / (mapping.gripper_open - mapping.gripper_closed)
            try:
                motion = motion_lib.encode(camera, pos, rotations, motion_lib.g_to_gripper_command(g), motion_length)
            except ValueError as error:
                raise InputError(f"{root}: episode {e}: {error} (are the position and the calibration in one world frame?)") from None
            motions.append(motion)
            lengths.append(b - a - 1)
            for key in firsts:
                ep = episodes[e]
                location = (ep[f"videos/{key}/chunk_index"], ep[f"videos/{key}/file_index"])
                firsts[key].setdefault(location, []).append((len(motions) - 1, float(ep[f"videos/{key}/from_timestamp"])))
        frames = {}
        if mapping.image_key not in video_keys:  # an image feature of the data rows: each episode's first row
            first_rows = [(int(e), int(frame_of[bounds[e][0]])) for e in indices]
            images = _read_image_frames(data_paths, mapping.image_key, first_rows, root)
            frames[mapping.image_key] = [images[row] for row in first_rows]
        for key, by_file in firsts.items():
            frames[key] = [None] * len(motions)
            for (chunk, file), wanted in by_file.items():
                path = os.path.join(root, (info.get("video_path") or fmt.VIDEO_PATH).format(
                    video_key=key, chunk_index=chunk, file_index=file))
                decoded = fmt.read_video_frames(path, [t for _, t in wanted], depth=key == mapping.depth_key)
                for (slot, _), frame in zip(wanted, decoded):
                    frames[key][slot] = frame
        for key, stack in frames.items():
            for e, frame in zip(indices, stack):
                if frame.shape[:2] != (height, width):
                    raise InputError(f"{root}: the {key} frame of episode {e} is {frame.shape[1]}x{frame.shape[0]}, "
                                     f"the feature says {width}x{height}")
        rgb = np.clip(np.rint(_square(np.stack(frames[mapping.image_key]), crop, size)), 0, 255).astype(np.uint8)
        arrays = {"rgb": rgb}
        if depth_codec is not None:
            arrays["depth"] = _square(depth_codec.dequantise(np.stack(frames[mapping.depth_key])), crop, size).astype(np.float32)
        uv = np.stack(motions)[..., :2]
        if np.mean((uv < -0.5) | (uv > size - 0.5)) > 0.5:
            raise InputError(f"{split}: most end-effector positions project outside the image: check the calibration "
                             "(world -> camera) and the position columns")
        result[split] = arrays | dict(motion=np.stack(motions), seed=np.asarray(list(indices), dtype=np.int64),
                                      length=np.asarray(lengths, dtype=np.int32))

    tasks_path = os.path.join(root, fmt.TASKS_PATH)
    task_name = task or (_read_parquet([tasks_path], None, "tasks").column("task")[0].as_py()
                         if os.path.isfile(tasks_path) else os.path.basename(os.path.abspath(root)))
    tmp = out + ".partial"
    with h5py.File(tmp, "w") as f:
        f.attrs.update(schema_version=2, task=str(task_name), camera_name=mapping.image_key, image_size=size,
                       motion_length=motion_length, seed_base=0, complete=True,
                       collection=json.dumps({"source": storage.IMPORTED_SOURCE, "dataset": os.path.abspath(root), "motion_point": "mocap",
                                              "fps": fps, "mapping": mapping.__dict__, "train": f"{chosen['train'].start}:{chosen['train'].stop}",
                                              "test": f"{chosen['test'].start}:{chosen['test'].stop}"}),
                       versions=json.dumps(storage.package_versions()))
        f["camera/intrinsics"], f["camera/extrinsics"] = square.intrinsics, square.extrinsics
        for split, arrays in result.items():
            group = f.create_group(split)
            for name, array in arrays.items():
                options = dict(compression="gzip", compression_opts=4, shuffle=True) if name in ("rgb", "depth") else {}
                group.create_dataset(name, data=array, **options)
    os.replace(tmp, out)
    return {split: len(arrays["seed"]) for split, arrays in result.items()}

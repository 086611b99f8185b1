"""The HDF5 dataset: schema, atomic and resumable writing, reading, and the consistency check.

Layout (schema_version 2, docs/data.md): root attributes describe the collection; /camera holds K and the
world->camera transform; /train and /test hold per-episode arrays (first axis = episode) and the full-rate
trajectories concatenated along their first axis, episode e occupying rows
traj_start[e] .. traj_start[e] + length[e] (length[e] + 1 states). Schema 2 adds the full-rate commanded
(mocap) position and lets the motion follow it (`motion_point` "mocap"); schema 1 files, whose motions
follow the hand, are still read.

Writing goes to PATH + ".partial" and becomes PATH by an atomic rename only once both splits are complete,
so a killed collection never touches an existing PATH. Episodes are committed in batches: the datasets are
flushed first, then the split's `episodes`, `next_index` and `failed_seeds` attributes; on --resume
anything past the last commit is cut off and collection continues at `next_index`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import metadata

import h5py
import numpy as np

from r2diff.errors import InputError
from r2diff.motion_state import GRIP, ROT, STATE_DIM, U, V, Z

SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)
MOTION_POINTS = ("mocap", "hand")
SPLITS = ("train", "test")
# Per-episode arrays: name -> (dtype, shape after the episode axis given the file's sizes).
_PER_EPISODE = {
    "rgb": (np.uint8, lambda s: (s["image_size"], s["image_size"], 3)),
    "depth": (np.float32, lambda s: (s["image_size"], s["image_size"])),
    "motion": (np.float32, lambda s: (s["motion_length"], STATE_DIM)),
    "seed": (np.int64, lambda s: ()),
    "rand_vec": (np.float64, lambda s: (s["rand_vec_dim"],)),
    "start_qpos": (np.float64, lambda s: (s["nq"],)),
    "start_qvel": (np.float64, lambda s: (s["nv"],)),
    "object_pos": (np.float64, lambda s: (3,)),
    "goal_pos": (np.float64, lambda s: (3,)),
    "length": (np.int32, lambda s: ()),
    "success_step": (np.int32, lambda s: ()),
    "traj_start": (np.int64, lambda s: ()),
}
# Full-rate trajectories, one row per state.
_FULL_RATE = {
    "hand_pos": (np.float64, (3,)),
    "tcp_pos": (np.float64, (3,)),
    "gripper_opening": (np.float64, ()),
    "gripper_command": (np.float64, ()),
    "mocap_pos": (np.float64, (3,)),
}
# Schema 1 had no commanded position.
_FULL_RATE_V1 = ("hand_pos", "tcp_pos", "gripper_opening", "gripper_command")
_COMPRESSED = {"rgb", "depth"}
# What a dataset imported from another robot's demonstrations holds (`collection` source "lerobot"): no
# simulator start states, no full-rate trajectories; enough to train and predict, not to replay in Meta-World.
# `depth` too, unless the camera had none.
IMPORTED_PER_EPISODE = ("rgb", "motion", "seed", "length")
IMPORTED_SOURCE = "lerobot"  # the `collection` source of such a dataset


def package_versions() -> dict[str, str]:
    versions = {}
    for name in ("r2diff", "metaworld", "mujoco", "gymnasium", "numpy", "h5py"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def partial_path(path: str) -> str:
    return str(path) + ".partial"


class Writer:
    """Appends episodes to PATH.partial; `finish()` renames it to PATH."""

    def __init__(self, path: str, attrs: dict, sizes: dict, intrinsics: np.ndarray, extrinsics: np.ndarray,
                 resume: bool = False):
        self.path = str(path)
        self.tmp = partial_path(path)
        if resume and os.path.exists(self.tmp):
            self.file = h5py.File(self.tmp, "a")
            if int(self.file.attrs.get("schema_version", 0)) != SCHEMA_VERSION:
                found = self.file.attrs.get("schema_version")
                self.file.close()
                raise ValueError(f"cannot resume {self.tmp}: it is schema {found}, this r2diff writes schema "
                                 f"{SCHEMA_VERSION}; collect it again without --resume")
            stored, wanted = json.loads(self.file.attrs["collection"]), json.loads(attrs["collection"])
            if stored != wanted:
                self.file.close()
                differ = {k: (stored.get(k), wanted.get(k)) for k in set(stored) | set(wanted)
                          if stored.get(k) != wanted.get(k)}
                raise ValueError(f"cannot resume {self.tmp}: it was collected with other parameters "
                                 f"(stored, requested): {differ}")
            self._truncate_to_commit()
        else:
            if resume:
                print(f"nothing to resume at {self.tmp}; starting a new collection")
            self.file = h5py.File(self.tmp, "w")
            self._create(attrs, sizes, intrinsics, extrinsics)

    def _create(self, attrs, sizes, intrinsics, extrinsics):
        f = self.file
        f.attrs["schema_version"] = SCHEMA_VERSION
        for key, value in attrs.items():
            f.attrs[key] = value
        f.attrs["versions"] = json.dumps(package_versions())
        f.attrs["complete"] = False
        cam = f.create_group("camera")
        cam.create_dataset("intrinsics", data=np.asarray(intrinsics, dtype=np.float64))
        cam.create_dataset("extrinsics", data=np.asarray(extrinsics, dtype=np.float64))
        for split in SPLITS:
            g = f.create_group(split)
            for name, (dtype, shape_of) in _PER_EPISODE.items():
                shape = shape_of(sizes)
                kwargs = dict(compression="gzip", compression_opts=4, shuffle=True) if name in _COMPRESSED else {}
                g.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                 chunks=(1,) + shape if name in _COMPRESSED else True, **kwargs)
            t = g.create_group("traj")
            for name, (dtype, shape) in _FULL_RATE.items():
                t.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype, chunks=True)
            g.attrs["episodes"] = 0
            g.attrs["next_index"] = 0
            g.attrs["failed_seeds"] = "[]"
        f.flush()

    def _truncate_to_commit(self):
        for split in SPLITS:
            g = self.file[split]
            episodes = int(g.attrs["episodes"])
            for name in _PER_EPISODE:
                g[name].resize(episodes, axis=0)
            rows = int(g["traj_start"][-1] + g["length"][-1] + 1) if episodes else 0
            for name in _FULL_RATE:
                g["traj"][name].resize(rows, axis=0)

    def episodes(self, split: str) -> int:
        return int(self.file[split].attrs["episodes"])

    def next_index(self, split: str) -> int:
        return int(self.file[split].attrs["next_index"])

    def failed_seeds(self, split: str) -> list[int]:
        return json.loads(self.file[split].attrs["failed_seeds"])

    def append(self, split: str, episode: dict) -> None:
        g = self.file[split]
        n = g["seed"].shape[0]
        rows = g["traj"]["hand_pos"].shape[0]
        episode = dict(episode, traj_start=rows)
        for name in _PER_EPISODE:
            g[name].resize(n + 1, axis=0)
            g[name][n] = episode[name]
        states = episode["length"] + 1
        for name in _FULL_RATE:
            g["traj"][name].resize(rows + states, axis=0)
            g["traj"][name][rows:] = episode[name]

    def commit(self, split: str, next_index: int, failed_seeds: list[int]) -> None:
        """Make everything appended so far durable, then record it as committed."""
        self.file.flush()
        g = self.file[split]
        g.attrs["episodes"] = g["seed"].shape[0]
        g.attrs["next_index"] = next_index
        g.attrs["failed_seeds"] = json.dumps([int(s) for s in failed_seeds])
        self.file.flush()

    def finish(self) -> None:
        self.file.attrs["complete"] = True
        self.file.close()
        os.replace(self.tmp, self.path)

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()


@dataclass
class StoredSplit:
    """What replay and evaluation need of one split, as stored (no images: r2diff.model.data.read_split
    gives the network's inputs)."""

    seed: np.ndarray
    rand_vec: np.ndarray
    motion: np.ndarray
    length: np.ndarray  # L, the demonstration's steps: the duration the executor replays a motion over
    motion_point: str  # what the motion's (u, v, z) follow: "mocap" (commanded) or "hand" (schema 1)


# What a reader needs of each split: training and prediction read the first frame (and its depth, where the
# camera gave one: an RGB-D model asks for it) and the motion; replaying and evaluating in the simulator also the
# depth, the start state and the demonstration's length.
FRAMES_AND_MOTIONS = ("rgb", "motion", "seed")
SIMULATION = (*FRAMES_AND_MOTIONS, "depth", "rand_vec", "length")
_ROOT_ATTRS = ("task", "camera_name", "image_size", "motion_length", "collection")


def layout_problem(f: h5py.File, needs: tuple[str, ...]) -> str | None:
    """The first part of the layout a reader needs (`needs` of each split; with the images, also the root attributes
    and the camera they are read with) that an open dataset lacks, or None."""
    for key in _ROOT_ATTRS if "rgb" in needs else ():
        if key not in f.attrs:
            return f"root attribute {key!r} is missing"
    for name in ("camera/intrinsics", "camera/extrinsics") if "rgb" in needs else ():
        if name not in f:
            return f"{name} is missing"
    for split in SPLITS:
        if split not in f or not isinstance(f[split], h5py.Group):
            return f"split {split!r} is missing (an r2diff dataset has {' and '.join(SPLITS)})"
        missing = [name for name in needs if name not in f[split]]
        if missing:
            return f"{split}: datasets missing: {', '.join(missing)}"
    return None


def open_dataset(path: str, needs: tuple[str, ...] = FRAMES_AND_MOTIONS) -> h5py.File:
    """A dataset file opened for reading. A path that is missing, a folder, not HDF5, a dataset of another schema
    or one that lacks the attributes, camera or per-split datasets `needs` names is an InputError naming the path
    and the problem."""
    if os.path.isdir(path):
        raise InputError(f"{path}: is a directory, not a dataset file")
    if not os.path.exists(path):
        raise InputError(f"{path}: no such dataset (write one with `r2diff collect`)")
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: not an HDF5 file (r2diff datasets are written by `r2diff collect`)")
    f = h5py.File(path, "r")
    version = f.attrs.get("schema_version")
    if version is None or int(version) not in READABLE_SCHEMAS:
        f.close()
        found = "no schema_version attribute: not an r2diff dataset" if version is None else f"dataset schema {version}"
        raise InputError(f"{path}: {found}; this r2diff reads schemas {', '.join(map(str, READABLE_SCHEMAS))} "
                         "(collect it again)")
    problem = layout_problem(f, needs)
    if problem:
        imported = _is_imported(f)
        f.close()
        if imported and any(name in needs for name in SIMULATION[len(FRAMES_AND_MOTIONS):]):
            raise InputError(f"{path}: imported from a LeRobot dataset, it holds no Meta-World start states: it trains "
                             "and predicts, but cannot be replayed or evaluated in the simulator")
        raise InputError(f"{path}: {problem}: not a complete r2diff dataset (`r2diff dataset check` lists every problem)")
    return f


def _is_imported(f: h5py.File) -> bool:
    """A dataset `r2diff dataset import-lerobot` wrote (its collection's source is "lerobot")."""
    try:
        collection = json.loads(f.attrs.get("collection", "{}"))
    except (TypeError, ValueError):
        return False
    return isinstance(collection, dict) and collection.get("source") == IMPORTED_SOURCE


def motion_point_of(f: h5py.File) -> str:
    """What an open dataset's motions follow: its collection's `motion_point` ("hand" for schema 1)."""
    try:
        collection = json.loads(f.attrs["collection"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{f.filename}: root attribute 'collection' is missing or not JSON") from None
    point = collection.get("motion_point", "hand") if isinstance(collection, dict) else None
    if point not in MOTION_POINTS:
        raise InputError(f"{f.filename}: collection motion_point {point!r} is not one of {', '.join(MOTION_POINTS)}")
    return point


def read_camera(path: str):
    from r2diff.data.camera import Camera

    with open_dataset(path) as f:
        size = int(f.attrs["image_size"])
        return Camera(f["camera/intrinsics"][()], f["camera/extrinsics"][()], size, size)


def read_stored_split(path: str, split: str) -> StoredSplit:
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; a dataset has {' and '.join(SPLITS)}")
    with open_dataset(path, SIMULATION) as f:
        g = f[split]
        return StoredSplit(g["seed"][()], g["rand_vec"][()], g["motion"][()], g["length"][()], motion_point_of(f))



# What a dataset's episodes are, without their images: the simulator's starts and the demonstrations. Two
# collections with the same digest start and move alike, whatever rendered their frames.
EPISODE_CONTENT = ("seed", "rand_vec", "motion", "length")


def episodes_digest(path: str) -> str:
    """sha256 of every split's EPISODE_CONTENT (an imported dataset has no start states: its seeds, motions and
    lengths), so a dataset collected again can be told apart from the one a result was measured on."""
    import hashlib

    digest = hashlib.sha256()
    with open_dataset(path, ("motion", "seed", "length")) as f:
        for split in SPLITS:
            for name in (n for n in EPISODE_CONTENT if n in f[split]):
                array = np.ascontiguousarray(f[split][name][()])
                digest.update(f"{split}/{name}:{array.dtype.str}:{array.shape}".encode())
                digest.update(array.tobytes())
    return digest.hexdigest()

def info(path: str) -> str:
    """A human-readable summary of a dataset file."""
    lines = [f"{path}"]
    with open_dataset(path, (*FRAMES_AND_MOTIONS, "length")) as f:
        a = f.attrs
        lines.append(f"  schema {a['schema_version']}  task {a['task']}  motion follows {motion_point_of(f)}  "
                     f"camera {a['camera_name']}  "
                     f"image {a['image_size']}x{a['image_size']}  T {a['motion_length']}  seed base {a.get('seed_base', '?')}"
                     f"  complete {bool(a.get('complete', False))}")
        lines.append(f"  collection {a['collection']}")
        lines.append(f"  versions {a.get('versions', '?')}")
        for split in SPLITS:
            g = f[split]
            n = g["seed"].shape[0]
            failed = json.loads(g.attrs.get("failed_seeds", "[]"))
            line = f"  {split:5s} {n} episodes, {len(failed)} expert failures"
            if n:
                length = g["length"][()]
                seeds = g["seed"][()]
                motion = g["motion"][()]
                line += (f", length {length.min()}-{length.max()} (mean {length.mean():.1f}) steps, "
                         f"seeds {seeds.min()}-{seeds.max()}, u {motion[..., U].min():.1f}..{motion[..., U].max():.1f}"
                         f" v {motion[..., V].min():.1f}..{motion[..., V].max():.1f}"
                         f" z {motion[..., Z].min():.3f}..{motion[..., Z].max():.3f} m"
                         f", closed-gripper share {(motion[..., GRIP] < 0.5).mean():.2f}")
            lines.append(line)
    return "\n".join(lines)


def check(path: str) -> list[str]:
    """Every problem found in a dataset file, each named; an empty list means it is valid."""
    problems = []
    try:
        f = h5py.File(path, "r")
    except OSError as error:
        return [f"cannot open {path} as HDF5: {error}"]
    with f:
        for key in ("schema_version", "task", "camera_name", "image_size", "motion_length", "seed_base",
                    "collection", "versions"):
            if key not in f.attrs:
                problems.append(f"root attribute {key!r} is missing")
        if problems:
            return problems
        version = int(f.attrs["schema_version"])
        if version not in READABLE_SCHEMAS:
            problems.append(f"schema_version is {version}, expected one of {READABLE_SCHEMAS}")
        full_rate = _FULL_RATE_V1 if version == 1 else tuple(_FULL_RATE)
        try:
            point = motion_point_of(f)
        except ValueError:
            problems.append("root attribute 'collection' is not JSON")
            return problems
        simulated = not _is_imported(f)
        per_episode = tuple(_PER_EPISODE) if simulated else IMPORTED_PER_EPISODE
        full_rate = full_rate if simulated else ()
        if point not in MOTION_POINTS or (version == 1 and point != "hand"):
            problems.append(f"collection motion_point is {point!r}; schema {version} allows "
                            f"{'hand' if version == 1 else ' or '.join(MOTION_POINTS)}")
        size, T = int(f.attrs["image_size"]), int(f.attrs["motion_length"])
        for name, shape in (("camera/intrinsics", (3, 3)), ("camera/extrinsics", (4, 4))):
            if name not in f:
                problems.append(f"{name} is missing")
            elif f[name].shape != shape:
                problems.append(f"{name} has shape {f[name].shape}, expected {shape}")
        if not problems:
            R = f["camera/extrinsics"][()][:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
                problems.append("camera/extrinsics does not hold a proper rotation")
        seeds, vecs = {}, {}
        for split in SPLITS:
            if split not in f:
                problems.append(f"split {split!r} is missing")
                continue
            g = f[split]
            missing = [n for n in per_episode if n not in g] + [f"traj/{n}" for n in full_rate if f"traj/{n}" not in g]
            if missing:
                problems.append(f"{split}: datasets missing: {', '.join(missing)}")
                continue
            n = g["seed"].shape[0]
            if n == 0:
                problems.append(f"{split}: no episodes")
                continue
            expected = {"rgb": (n, size, size, 3), "motion": (n, T, STATE_DIM)} | \
                ({"depth": (n, size, size)} if "depth" in g else {})
            for name in per_episode:
                if g[name].shape[0] != n:
                    problems.append(f"{split}/{name} has {g[name].shape[0]} episodes, {split}/seed has {n}")
            for name, shape in expected.items():
                if g[name].shape != shape:
                    problems.append(f"{split}/{name} has shape {g[name].shape}, expected {shape}")
            if g["rgb"].dtype != np.uint8:
                problems.append(f"{split}/rgb has dtype {g['rgb'].dtype}, expected uint8")
            bad_depth, low_depth = 0, np.inf
            for first in range(0, n if "depth" in g else 0, 100):  # in blocks: a split's depth maps do not need to fit in memory
                depth = g["depth"][first:first + 100]
                finite = np.isfinite(depth)
                bad_depth += int(np.sum(~finite))
                low_depth = min(low_depth, float(depth[finite].min())) if finite.any() else low_depth
            if bad_depth:
                problems.append(f"{split}/depth has {bad_depth} NaN or infinite values")
            if low_depth <= 0:
                problems.append(f"{split}/depth has non-positive values (min {low_depth})")
            motion = g["motion"][()]
            if not np.all(np.isfinite(motion)):
                problems.append(f"{split}/motion has {np.sum(~np.isfinite(motion))} NaN or infinite values")
            else:
                for dim, label, low, high in ((U, "u", -0.5, size - 0.5), (V, "v", -0.5, size - 0.5)):
                    outside = np.sum((motion[..., dim] < low) | (motion[..., dim] > high))
                    if outside:
                        problems.append(f"{split}/motion: {outside} states have {label} outside the image "
                                        f"[{low}, {high}]")
                if motion[..., Z].min() <= 0:
                    problems.append(f"{split}/motion: depth z <= 0 in some state")
                columns = motion[..., ROT].reshape(-1, 2, 3)
                norms = np.linalg.norm(columns, axis=-1)
                if np.abs(norms - 1).max() > 1e-3:
                    problems.append(f"{split}/motion: rotation columns are not unit vectors "
                                    f"(largest error {np.abs(norms - 1).max():.2e})")
                if motion[..., GRIP].min() < 0 or motion[..., GRIP].max() > 1:
                    problems.append(f"{split}/motion: g outside [0, 1]")
            length = g["length"][()]
            if length.min() < 1:
                problems.append(f"{split}/length has episodes with no steps")
            if simulated:  # the simulator's start states and full-rate trajectories
                start = g["traj_start"][()]
                rows = g["traj/hand_pos"].shape[0]
                if np.any(start != np.concatenate([[0], np.cumsum(length + 1)[:-1]])) or rows != int(np.sum(length + 1)):
                    problems.append(f"{split}/traj_start and length do not tile the {rows} full-rate rows")
                for name in full_rate:
                    data = g["traj"][name][()]
                    if data.shape[0] != rows:
                        problems.append(f"{split}/traj/{name} has {data.shape[0]} rows, traj/hand_pos has {rows}")
                    if not np.all(np.isfinite(data)):
                        problems.append(f"{split}/traj/{name} has NaN or infinite values")
                step = g["success_step"][()]
                if np.any(step < 1) or np.any(step > length):
                    problems.append(f"{split}/success_step outside 1..length")
            seed = g["seed"][()]
            if len(np.unique(seed)) != n:
                problems.append(f"{split}/seed has repeated seeds")
            seeds[split] = seed
            if simulated:
                vecs[split] = g["rand_vec"][()]
        if len(seeds) == 2:
            shared = np.intersect1d(seeds["train"], seeds["test"])
            if shared.size:
                problems.append(f"train and test share {shared.size} seeds (e.g. {shared[:5].tolist()})")
            if vecs:  # simulated datasets: their start states
                same = (vecs["train"][:, None, :] == vecs["test"][None, :, :]).all(-1)
                if same.any():
                    problems.append(f"train and test share {int(same.any(1).sum())} start states (identical rand_vec)")
    return problems

"""`r2diff predict`: the C++ engine from the command line, on image files instead of a dataset.

Colour: PNG or JPEG (8-bit). Depth: 16-bit PNG (millimetres), .npy (float metres, or uint16 millimetres)
or .exr (float metres). A square frame of any size is resampled to the model's stored image size by the
engine's own FrameResampler; the predicted (u, v) are written in the input frame's pixels. World poses use
the model's camera, or --camera's (intrinsics of the input frame, world->camera extrinsics).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time

import numpy as np

from r2diff.commands import HelpFormatter, add_threads, summary
from r2diff.errors import InputError, check_output_path, engine_message

COLOUR_SUFFIXES = (".png", ".jpg", ".jpeg")
DEPTH_SUFFIXES = (".png", ".npy", ".exr")
COLUMNS = ["t", "u", "v", "z", *(f"r6d_{i}" for i in range(6)), "g", "x", "y", "z_world", "qw", "qx", "qy", "qz"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "predict",
        help=summary("predict"),
        description="Loads MODEL with the C++ engine, reads the colour and depth images (or every pair of two "
        "directories, matched by file name stem), predicts the motion (retrieve, noise to n, refine) and "
        "prints the latency; writes the motion as JSON or CSV and an overlay PNG of the retrieved and refined "
        "motion on the colour image. " + __doc__.split("\n\n")[1].replace("\n", " "),
        formatter_class=HelpFormatter,
    )
    p.add_argument("--model", required=True, help="model file (r2diff export)")
    p.add_argument("--rgb", required=True,
                   help="colour image, 8-bit RGB (or RGBA) PNG/JPEG, square, any size; or a directory of them")
    p.add_argument("--depth",
                   help="(an RGB-D model: required; an RGB-only model reads none) depth image of the same size: 16-bit PNG or uint16 .npy in millimetres, or float .npy/.exr in "
                   "metres; or a directory with one per colour image (same file stem)")
    p.add_argument("--camera", default=None,
                   help="camera.json with 'intrinsics' (3x3, pixels of the input frame) and 'extrinsics' (4x4 world->camera) "
                   "for the world poses (default: the model's camera)")
    p.add_argument("--out", default=None,
                   help="motion file, .json or .csv; with directories, a directory that gets one <stem>.json per image")
    p.add_argument("--overlay", default=None,
                   help="overlay PNG (retrieved dashed, refined solid); with directories, a directory of <stem>.png")
    p.add_argument("--sampler", choices=["ddpm", "ddim"], default="ddpm", help="reverse process")
    p.add_argument("--ddim-steps", type=int, default=10, help="DDIM steps S (with --sampler ddim)")
    p.add_argument("--start-step", type=int, default=-1, help="noising step n; 0 executes the retrieved motion; -1: the file's")
    p.add_argument("--top-k", type=int, default=1,
                   help="retrieved candidates refined together (STE rule); the nearest one's motion is written")
    p.add_argument("--seed", type=int, default=0, help="seed of the engine's noise (>= 0): one seed gives one motion")
    add_threads(p)
    p.add_argument("--index-fp16", action="store_true",
                   help="hold the retrieval index features as float16 (half the memory, docs/engine.md)")
    p.add_argument("--no-self-test", action="store_true", help="skip the model file's self-test at load")
    p.add_argument("--no-progress", action="store_true", help="no progress bar over a directory")
    p.set_defaults(func=run)


# A 16-bit PNG holds at most 65535 mm: a pixel at that value was clipped when the image was written.
DEPTH_PNG_MAX_MM = 65535
# Below this largest value (mm) a uint16 depth image is metres written as integers, not millimetres; above this
# median (m) a float one is millimetres, not metres: no camera in front of a robot sees either.
SMALLEST_PLAUSIBLE_MM, LARGEST_PLAUSIBLE_MEDIAN_M = 100, 50.0


def read_colour(path: str) -> np.ndarray:
    """8-bit RGB (an RGBA image's alpha is dropped); grayscale, palette and other modes are refused, not converted."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            if image.mode not in ("RGB", "RGBA"):
                raise InputError(f"{path}: colour image mode {image.mode} is not 8-bit RGB (or RGBA); the model sees "
                                 "colour: write the camera's RGB frame")
            return np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError) as err:
        raise InputError(f"{path}: not a readable PNG/JPEG colour image ({err.__class__.__name__})") from None


def check_depth_units(path: str, depth: np.ndarray) -> None:
    """Refuse depth that was clipped or written in the wrong unit: either gives a plausible wrong motion."""
    if depth.dtype == np.uint16:
        clipped = int(np.count_nonzero(depth == DEPTH_PNG_MAX_MM))
        if clipped:
            raise InputError(f"{path}: {clipped} pixels at {DEPTH_PNG_MAX_MM} mm, the largest 16-bit value: their depth "
                             "was clipped when written; write the depth as .npy or .exr float metres")
        if int(depth.max()) < SMALLEST_PLAUSIBLE_MM:
            raise InputError(f"{path}: the largest depth is {int(depth.max())} mm: this looks like metres written as "
                             "integers; 16-bit depth must be millimetres (or write float metres to .npy/.exr)")
    elif np.isfinite(depth).any() and float(np.nanmedian(depth)) > LARGEST_PLAUSIBLE_MEDIAN_M:
        raise InputError(f"{path}: the median depth is {float(np.nanmedian(depth)):.4g} m: this looks like millimetres "
                         "written as floats; float depth must be metres (or write uint16 millimetres)")


def read_depth(path: str) -> np.ndarray:
    """Depth as float32 metres or uint16 millimetres (the engine converts the latter)."""
    suffix = os.path.splitext(path)[1].lower()
    if suffix == ".npy":
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":
                raise InputError(f"{path}: not a .npy array (no NumPy header; write it with numpy.save)")
        try:
            depth = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as err:
            raise InputError(f"{path}: not a readable .npy array ({str(err).splitlines()[0]})") from None
    elif suffix == ".exr":
        depth = _read_exr(path)
    elif suffix == ".png":
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as image:
                depth = np.asarray(image)
        except (UnidentifiedImageError, OSError):
            raise InputError(f"{path}: not a readable PNG depth image") from None
        # PIL reads 16-bit grayscale PNGs as I;16 (uint16) or I (int32 holding 0..65535).
        if depth.dtype not in (np.uint16, np.int32) or depth.ndim != 2 or (depth.dtype == np.int32 and
                                                                        (depth.min() < 0 or depth.max() > DEPTH_PNG_MAX_MM)):
            raise InputError(f"{path}: a PNG depth image must be 16-bit single-channel millimetres, got {depth.dtype} {depth.shape}")
        depth = depth.astype(np.uint16)
    else:
        raise InputError(f"{path}: depth must be .png (16-bit mm), .npy or .exr (metres)")
    if depth.ndim != 2:
        raise InputError(f"{path}: depth must be one channel (H, W), got shape {depth.shape}")
    if depth.dtype != np.uint16 and not np.issubdtype(depth.dtype, np.floating):
        raise InputError(f"{path}: depth must be float metres or uint16 millimetres, got {depth.dtype}")
    check_depth_units(path, depth)
    return depth if depth.dtype == np.uint16 else depth.astype(np.float32)


def _read_exr(path: str) -> np.ndarray:
    import OpenEXR

    try:
        with OpenEXR.File(path, separate_channels=True) as f:
            channels = f.channels()
            name = next((c for c in ("Z", "Y", "R", "depth") if c in channels), None) or next(iter(channels))
            return np.asarray(channels[name].pixels, dtype=np.float32)
    except (OSError, RuntimeError, StopIteration) as err:
        raise InputError(f"{path}: not a readable single-channel .exr ({err})") from None


def read_camera(path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        with open(path) as f:
            doc = json.load(f)
        intrinsics, extrinsics = np.asarray(doc["intrinsics"], float), np.asarray(doc["extrinsics"], float)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InputError(f"{path}: not a camera JSON with 'intrinsics' (3x3) and 'extrinsics' (4x4) ({err})") from None
    if intrinsics.shape != (3, 3) or extrinsics.shape != (4, 4):
        raise InputError(f"{path}: intrinsics must be 3x3 and extrinsics 4x4, got {intrinsics.shape} and {extrinsics.shape}")
    if not (np.isfinite(intrinsics).all() and np.isfinite(extrinsics).all()):
        raise InputError(f"{path}: the camera holds a NaN or infinite value")
    if not (intrinsics[0, 0] > 0 and intrinsics[1, 1] > 0 and np.allclose(intrinsics[2], [0, 0, 1])):
        raise InputError(f"{path}: intrinsics must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
    rotation = extrinsics[:3, :3]
    if not np.allclose(extrinsics[3], [0, 0, 0, 1]) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) \
            or not np.linalg.det(rotation) > 0:
        raise InputError(f"{path}: extrinsics must be a rigid world->camera transform [[R, t], [0, 0, 0, 1]] with R a "
                         "rotation (orthonormal, det +1)")
    return intrinsics, extrinsics


def pairs(rgb: str, depth: str | None) -> list[tuple[str, str, str | None]]:
    """(stem, colour path, depth path) of one image pair or of every pair of two directories; without depth (an
    RGB-only model), the colour images with None."""
    if depth is not None and os.path.isdir(rgb) != os.path.isdir(depth):
        raise InputError("--rgb and --depth must both be files or both be directories")
    if not os.path.isdir(rgb):
        for path in (rgb, depth) if depth is not None else (rgb,):
            if not os.path.isfile(path):
                raise InputError(f"{path}: no such file")
        return [(os.path.splitext(os.path.basename(rgb))[0], rgb, depth)]
    depths = {}
    for name in sorted(os.listdir(depth)) if depth is not None else ():
        stem, suffix = os.path.splitext(name)
        if suffix.lower() in DEPTH_SUFFIXES:
            depths.setdefault(stem, os.path.join(depth, name))
    found = []
    for name in sorted(os.listdir(rgb)):
        stem, suffix = os.path.splitext(name)
        if suffix.lower() in COLOUR_SUFFIXES:
            if depth is not None and stem not in depths:
                raise InputError(f"{os.path.join(rgb, name)}: no depth image {stem}.(png|npy|exr) in {depth}")
            found.append((stem, os.path.join(rgb, name), depths.get(stem)))
    if not found:
        raise InputError(f"{rgb}: no PNG/JPEG colour images")
    return found


def check_output(path: str | None, many: bool, suffixes: tuple[str, ...], option: str) -> None:
    """--out / --overlay: a file with one of `suffixes`, or with directories of images a directory (made
    here if missing); either way in a folder that exists."""
    if path is None:
        return
    if many:
        if os.path.isdir(path):
            return
        if os.path.exists(path):
            raise InputError(f"{option} {path}: with directories of images this must be a directory")
        check_output_path(path, f"{option} directory")  # its folder must exist
    else:
        if not path.lower().endswith(suffixes):
            raise InputError(f"{option} {path}: must end in {' or '.join(suffixes)}")
        check_output_path(path, option)


def world_poses(motion: np.ndarray, camera: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Frame-pixel motion (T, 10) -> world positions (T, 3) and quaternions (T, 4, w x y z) with a user camera."""
    from scipy.spatial.transform import Rotation

    from r2diff.data.camera import Camera
    from r2diff.motion_state import rot6d_to_matrix

    intrinsics, extrinsics = camera
    user = Camera(intrinsics, extrinsics, 0, 0)
    # As the engine does: unprojected whatever z is (an untrained model can predict z <= 0).
    positions = user.backproject(motion[:, :3])
    rotations = user.rotation_to_world(rot6d_to_matrix(motion[:, 3:9]))
    xyzw = Rotation.from_matrix(rotations).as_quat()
    return positions, np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)


def rows(motion: np.ndarray, positions: np.ndarray, quaternions: np.ndarray) -> list[list[float]]:
    return [[t, *motion[t], *positions[t], *quaternions[t]] for t in range(len(motion))]


def write_motion(path: str, result: dict) -> None:
    table = rows(result["motion"], result["position"], result["quaternion"])
    tmp = path + ".partial"
    if path.lower().endswith(".csv"):
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(COLUMNS)
            writer.writerows([[int(r[0]), *(f"{v:.9g}" for v in r[1:])] for r in table])
    else:
        doc = {"retrieved": result["retrieved"], "distance": result["distance"], "retrieval_rule": result["retrieval_rule"],
               "neighbours": result["neighbours"], "start_step": result["start_step"],
               "latency_ms": result["latency_ms"], "pixels": "u, v in pixels of the input colour image",
               "motion": [dict(zip(COLUMNS, [int(r[0]), *map(float, r[1:])])) for r in table]}
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
    os.replace(tmp, path)


def write_overlay(path: str, rgb: np.ndarray, start: np.ndarray, motion: np.ndarray, title: str) -> None:
    """The colour image enlarged by an integer factor to at least 512 px with the retrieved start (dashed) and the refined
    motion (solid, coloured by time) drawn on it, and the legend and title in a panel beside the scene."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = rgb.shape[:2]
    scale = max(1, -(-512 // max(h, w)))
    panel, dpi = 260, 100
    fig = plt.figure(figsize=((w * scale + panel) / dpi, h * scale / dpi), dpi=dpi)
    ax = fig.add_axes([0, 0, w * scale / (w * scale + panel), 1])
    ax.imshow(rgb, interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    ax.plot(start[:, 0], start[:, 1], "--", color="tab:cyan", lw=2, label="retrieved start")
    time = np.linspace(0, 1, len(motion))
    for i in range(len(motion) - 1):
        ax.plot(motion[i : i + 2, 0], motion[i : i + 2, 1], color=plt.cm.plasma(time[i]), lw=2.5)
    ax.plot([], [], color=plt.cm.plasma(0.5), lw=2.5, label="refined (start -> end: dark -> bright)")
    ax.scatter(motion[:1, 0], motion[:1, 1], c="white", edgecolors="black", s=40, zorder=3, label="first waypoint")
    closes = np.flatnonzero((motion[:-1, 9] >= 0.5) & (motion[1:, 9] < 0.5)) + 1
    opens = np.flatnonzero((motion[:-1, 9] < 0.5) & (motion[1:, 9] >= 0.5)) + 1
    ax.scatter(motion[closes, 0], motion[closes, 1], marker="x", c="white", s=70, linewidths=2, zorder=4, label="gripper closes")
    ax.scatter(motion[opens, 0], motion[opens, 1], marker="s", facecolors="none", edgecolors="white", s=70, linewidths=2,
               zorder=4, label="gripper opens")
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_axis_off()
    handles, labels = ax.get_legend_handles_labels()
    side = fig.add_axes([w * scale / (w * scale + panel), 0, panel / (w * scale + panel), 1])
    side.set_axis_off()
    fig.patch.set_facecolor("#202020")  # the panel: dark, so that the white markers of the legend show
    side.legend(handles, labels, loc="upper left", fontsize=8, frameon=False, labelcolor="white")
    import textwrap

    side.text(0.05, 0.45, "\n".join(textwrap.wrap(title, 40)), fontsize=8, va="top", color="white",
              transform=side.transAxes)
    tmp = path + ".partial.png"
    fig.savefig(tmp, dpi=dpi, facecolor=fig.get_facecolor())
    plt.close(fig)
    os.replace(tmp, path)


def open_predictor(path: str, sampler: str = "ddpm", **options):
    """The engine's Predictor (sampler by name); a file or an option it refuses is an InputError naming the file."""
    from r2diff import _engine

    if not os.path.isfile(path):
        raise InputError(f"{path}: no such model file (r2diff export writes one)")
    try:
        return _engine.Predictor(path, sampler=getattr(_engine.Sampler, sampler), **options)
    except (_engine.EngineError, ValueError) as err:
        raise InputError(engine_message(path, err)) from None


def predict_pair(predictor, side: int, rgb: np.ndarray, rgb_path: str, depth_path: str, camera) -> tuple[dict, np.ndarray]:
    """The engine's best motion for one image pair (rgb already read), in the frame's pixels, and its
    retrieved start in the same pixels."""
    from r2diff import _engine

    depth = None if depth_path is None else read_depth(depth_path)
    if depth is not None and depth.shape != rgb.shape[:2]:
        raise InputError(f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]}, the colour image {rgb.shape[1]}x{rgb.shape[0]}")
    if rgb.shape[0] != rgb.shape[1]:
        raise InputError(f"{rgb_path}: the image is {rgb.shape[1]}x{rgb.shape[0]}; the model takes square images "
                         f"({side}x{side}, or any square size, resampled)")
    start_time = time.perf_counter()
    stored_rgb, stored_depth = _engine.resample_frame(rgb, depth, side)
    try:
        out = predictor.predict(stored_rgb, stored_depth)
    except ValueError as err:  # NaN or out-of-range depth: the engine's status
        raise InputError(f"{depth_path or rgb_path}: {err}") from None
    latency = (time.perf_counter() - start_time) * 1e3
    scale = np.array([rgb.shape[1] / side, rgb.shape[0] / side])

    def to_frame(motion: np.ndarray) -> np.ndarray:  # stored pixels -> frame pixels, pixel centres aligned
        frame = np.array(motion, dtype=np.float64)
        frame[:, :2] = (frame[:, :2] + 0.5) * scale - 0.5
        return frame

    motion = to_frame(out["motion"][0])
    positions, quaternions = (out["position"][0], out["quaternion"][0]) if camera is None else world_poses(motion, camera)
    result = {"motion": motion, "position": positions, "quaternion": quaternions, "retrieved": int(out["retrieved"][0]),
              "distance": float(out["distances"][0]), "retrieval_rule": predictor.retrieval_rule,
              "neighbours": [int(i) for i in out["neighbours"]], "start_step": predictor.start_step, "latency_ms": latency}
    return result, to_frame(predictor.denormalise(out["start"][0]))  # the retrieved start, in the same pixels


def describe_start(result: dict) -> str:
    """The start a prediction refined, by its model file's retrieval rule."""
    if result["neighbours"]:
        return f"start the mean of index entries {result['neighbours']} (nearest pooled feature maps)"
    return f"retrieved index entry {result['retrieved']} (STE distance {result['distance']:.4g})"


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    for flag, value, lowest in (("--seed", args.seed, 0), ("--start-step", args.start_step, -1), ("--top-k", args.top_k, 1),
                                ("--threads", args.threads, 1), ("--ddim-steps", args.ddim_steps, 1)):
        if value < lowest:
            raise InputError(f"{flag} must be at least {lowest}, got {value}")
    found = pairs(args.rgb, args.depth)
    many = os.path.isdir(args.rgb)
    check_output(args.out, many, (".json", ".csv"), "--out")
    check_output(args.overlay, many, (".png",), "--overlay")
    camera = read_camera(args.camera) if args.camera else None
    from r2diff import _engine

    predictor = open_predictor(args.model, threads=args.threads, seed=args.seed, start_step=args.start_step,
                               sampler=args.sampler, ddim_steps=args.ddim_steps, top_k=args.top_k,
                               self_test=not args.no_self_test,
                               index_precision=_engine.IndexPrecision.float16 if args.index_fp16 else _engine.IndexPrecision.float32)
    side = predictor.stored_image_size
    if args.depth is None and predictor.reads_depth:
        raise InputError(f"{args.model}: an RGB-D model: --depth is needed")
    for directory in (args.out, args.overlay) if many else ():
        if directory:
            os.makedirs(directory, exist_ok=True)
    latencies = []
    for stem, rgb_path, depth_path in tqdm(found, unit="image", disable=args.no_progress or not many):
        rgb = read_colour(rgb_path)
        result, start = predict_pair(predictor, side, rgb, rgb_path, depth_path, camera)
        latencies.append(result["latency_ms"])
        if args.out:
            write_motion(os.path.join(args.out, f"{stem}.json") if many else args.out, result)
        if args.overlay:
            write_overlay(os.path.join(args.overlay, f"{stem}.png") if many else args.overlay, rgb, start,
                          result["motion"], f"{stem}: {describe_start(result)}, n = {result['start_step']}")
        if not many:
            first, last = result["position"][0], result["position"][-1]
            print(f"{stem}: {describe_start(result)}, "
                  f"refined from n = {result['start_step']} ({args.sampler}); world position "
                  f"({first[0]:.4f}, {first[1]:.4f}, {first[2]:.4f}) -> ({last[0]:.4f}, {last[1]:.4f}, {last[2]:.4f}) m")
    print(f"{len(found)} image(s): latency median {np.median(latencies):.1f} ms (engine predict with resampling, "
          f"{args.threads} thread(s))")
    return 0

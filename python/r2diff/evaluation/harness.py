"""`r2diff eval`'s loop: every test start, every method, executed open-loop; results saved after each episode.

The starts are the test split's, or the validation episodes (the train episodes after the ones a model
trained on), on which recipes and settings are chosen without touching the test starts.

The results file is rewritten atomically after each test episode, so a killed evaluation resumes where it
stopped (same settings required) and a finished one is not run again.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import MISSING, asdict, dataclass, field, fields

import numpy as np
from tqdm import tqdm

from r2diff.evaluation.methods import METHODS, DiffusionModel, MethodOutput, MethodRunner, Query

RESULTS_VERSION = 1


@dataclass
class EvalSettings:
    """What determines the numbers: a results file is resumed only under the same settings."""

    data: str
    methods: list[str]
    engine: str = "cpp"
    episodes: int | None = None  # first E episodes of the split (None: all)
    split: str = "test"  # test, or validation: the train-split episodes from first_episode on
    first_episode: int = 0
    start_step: int | None = None  # n of the refining R2-Diff methods (None: the model file's N/2)
    seed: int = 0
    sampler: str = "ddpm"  # of the diffusion methods: ddpm, or ddim over ddim_steps (eta 0)
    ddim_steps: int = 10
    neighbours: int = 5  # k of the mse-mean methods
    models: dict = field(default_factory=dict)  # model, basic_model, <kind>_run -> path


def motion_errors(motion: np.ndarray, truth: np.ndarray, camera) -> dict:
    """How far the executed motion is from the demonstration, and how rough it is (world frame, metres).

    position_error: mean hand-position distance to the ground truth over the T states; roughness: mean
    norm of the second difference of positions (a jittery motion is tracked badly by the executor).
    """
    from r2diff.data import motion as motion_lib

    positions, true_positions = motion_lib.decode(camera, motion)[0], motion_lib.decode(camera, truth)[0]
    return {"position_error": float(np.linalg.norm(positions - true_positions, axis=1).mean()),
            "roughness": float(np.linalg.norm(np.diff(positions, 2, axis=0), axis=1).mean())}


def duration_of(output: MethodOutput, test_length: int) -> float:
    """Env steps the executor spreads a method's motion over (mode commanded): what the model that made it says (its
    retrieved demonstration's length, the mean of the averaged ones', else its training split's upper median), or
    the test demonstration's own length for replay."""
    return float(test_length) if output.duration is None else float(output.duration)


def summarise(records: list[dict]) -> dict:
    success = [r["success"] for r in records]
    final = [r["final_success"] for r in records if "final_success" in r]  # results written before it have none
    return {
        "mean_position_error": float(np.mean([r["position_error"] for r in records])) if records else float("nan"),
        "mean_roughness": float(np.mean([r["roughness"] for r in records])) if records else float("nan"),
        "episodes": len(records),
        "successes": int(sum(success)),
        "success_rate": float(np.mean(success)) if records else float("nan"),
        "final_success_rate": float(np.mean(final)) if final else float("nan"),
        "mean_final_distance": float(np.nanmean([r["final_distance"] for r in records])) if records else float("nan"),
        "latency_ms_median": float(np.median([r["latency_ms"] for r in records])) if records else float("nan"),
    }


def read_json(path: str) -> dict | None:
    """The JSON object at path, or None where there is no file (a result not written yet)."""
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def write_json_atomic(path: str, obj: dict) -> None:
    """Write obj as JSON through a temporary file, so a kill never leaves a half-written file."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


def load_results(path: str, settings: EvalSettings) -> dict:
    """The results file to resume, keeping the records of the first `settings.episodes` test starts.

    Episodes run in order with noise seeded per episode, so the records of a run over more (or fewer)
    episodes are those of this one: only the episode count may differ.
    """
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        results = json.load(f)
    stored = dict(results.get("settings") or {})
    for f in fields(EvalSettings):  # settings added since a file was written take their defaults
        if f.name not in stored and f.default is not MISSING:
            stored[f.name] = f.default
    wanted = asdict(settings)
    if {k: v for k, v in stored.items() if k != "episodes"} != {k: v for k, v in wanted.items() if k != "episodes"}:
        raise ValueError(f"{path} holds results of other settings ({results.get('settings')}); "
                         "use another --out or delete it")
    results["settings"] = wanted
    results.pop("finished", None)
    if settings.episodes is not None:
        for method in results["methods"].values():
            del method["records"][settings.episodes:]
    return results


def model_digests(models: dict) -> dict:
    """The SHA-256 of each model a results file was made with (a model file, or a baseline run's checkpoint.pt):
    the settings name the paths, these say whether the files there are still the same."""
    import hashlib

    digests = {}
    for key, path in sorted(models.items()):
        path = os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path
        if os.path.isfile(path):
            digest = hashlib.sha256()
            with open(path, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    digest.update(chunk)
            digests[key] = digest.hexdigest()
    return digests


def evaluate(settings: EvalSettings, runner: MethodRunner, out: str, overlay_dir: str | None = None,
             overlay_count: int = 0, progress: bool = True, command: str = "") -> dict:
    """Run every method on every test start; returns (and writes to `out`) the results document."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from r2diff.data import storage
    from r2diff.data.executor import Executor
    from r2diff.model.data import read_info

    for method in settings.methods:
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; known: {', '.join(METHODS)}")
    if settings.split not in ("test", "validation"):
        raise ValueError(f"unknown split {settings.split!r}; use test or validation")
    info = read_info(settings.data)
    group = "test" if settings.split == "test" else "train"
    first = settings.first_episode
    starts = storage.read_stored_split(settings.data, group)
    available = len(starts.seed) - first
    if available <= 0:
        raise ValueError(f"{settings.data}: the {group} split holds {len(starts.seed)} episodes, none from {first} on "
                         f"for the {settings.split} starts")
    count = available if settings.episodes is None else min(settings.episodes, available)
    results = load_results(out, settings) or {
        "version": RESULTS_VERSION, "task": info.task, "command": command, "settings": asdict(settings),
        "methods": {m: {"description": METHODS[m].description, "records": []} for m in settings.methods},
    }
    digests = model_digests(settings.models)
    changed = [key for key, digest in results.get("model_digests", {}).items() if digests.get(key) != digest]
    if changed:  # results written before digests were recorded have none, and resume as before
        raise ValueError(f"{out} holds results of another {', '.join(changed)} than the file now at "
                         f"{', '.join(settings.models[k] for k in changed)} (exported again since?); use another --out or "
                         "delete it")
    results["model_digests"] = digests
    # The start each model file's prediction refines (its retrieval rule): R2-Diff (ret) means that start.
    results["retrieval"] = {key: model.file.retrieval.metadata() for key, model in runner.models.items()
                            if isinstance(model, DiffusionModel)}
    done = min(len(results["methods"][m]["records"]) for m in settings.methods)
    camera = storage.read_camera(settings.data)
    import h5py

    executor = Executor(info.task, camera_name=info.camera_name, image_size=info.stored_image_size,
                        motion_point=starts.motion_point)
    results["executor"] = {"motion_point": starts.motion_point, "mode": executor.controller.mode}
    try:
        with h5py.File(settings.data, "r") as f:
            bar = tqdm(range(done, count), initial=done, total=count, unit="episode", desc=info.task, disable=not progress)
            for i in bar:
                episode = first + i  # index in the split's group
                query = Query(np.asarray(f[f"{group}/rgb"][episode]), np.asarray(f[f"{group}/depth"][episode], dtype=np.float32),
                              np.asarray(starts.motion[episode], dtype=np.float64), int(starts.seed[episode]))
                outputs = {}
                for method in settings.methods:
                    records = results["methods"][method]["records"]
                    if len(records) > i:
                        continue
                    output = runner.run(method, query)
                    outputs[method] = output
                    duration = duration_of(output, int(starts.length[episode]))
                    result = executor.run(output.motion, starts.rand_vec[episode], camera, duration=duration)
                    records.append({"episode": episode, "seed": query.seed, "success": bool(result.success),
                                    "final_success": result.final_success,
                                    "duration": duration,
                                    "final_distance": result.final_distance, "latency_ms": output.latency_ms,
                                    "retrieved": output.index,
                                    **({"neighbours": output.neighbours} if output.neighbours is not None else {}),
                                    **motion_errors(output.motion, query.truth, camera)})
                for method in settings.methods:
                    results["methods"][method].update(summarise(results["methods"][method]["records"]))
                write_json_atomic(out, results)
                if overlay_dir and i < overlay_count:
                    from r2diff.evaluation.overlay import save_overlay

                    save_overlay(os.path.join(overlay_dir, f"{info.task}-{settings.split}-{i}.png"), query, outputs,
                                 f"{info.task}, {settings.split} episode {i}")
                bar.set_postfix({m: f"{results['methods'][m]['successes']}" for m in settings.methods[:4]})
    finally:
        executor.close()
    for method in settings.methods:
        results["methods"][method].update(summarise(results["methods"][method]["records"]))
    results["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    write_json_atomic(out, results)
    return results

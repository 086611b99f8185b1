"""`r2diff suite`: collect -> train -> export -> eval for each task, then the tables and charts of the results.

Every stage is an `r2diff` command that is idempotent and resumable by itself (collect --resume, train
--resume to a fixed iteration count, export skipped when newer than its checkpoint, eval resuming its results
file), so after a kill at any point the same suite command continues where it stopped. Tasks run in
parallel (--jobs), one single-threaded process each; a lock per task directory keeps two suites apart.

A finished task's results (the small JSON files the report reads) are also recorded in RESULTS/runs/<task>/
with the options that produced them. A later suite with the same options takes them from there instead of
running the task again, so a suite longer than one machine's lifetime finishes across machines that share
only the results directory (e.g. through version control), without its datasets, checkpoints or model files.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from r2diff.errors import InputError

PAPER_TASKS = ("reach-v3,push-v3,pick-place-v3,drawer-open-v3,drawer-close-v3,button-press-topdown-v3,"
               "door-open-v3,window-open-v3")
# The N / rank sweep of --sweep-schedule-task: run name, train flags, table label.
SCHEDULE_VARIANTS = (("N100", ["--diffusion-steps", "100"], "N = 100, rank 1"),
                     ("N500", ["--diffusion-steps", "500"], "N = 500, rank 1"),
                     ("rank5", ["--rank", "5"], "N = 1000, rank 5"),
                     ("rank10", ["--rank", "10"], "N = 1000, rank 10"))
# What a task leaves for the report; the record of a finished task is these files and RECORD_FILE.
RESULT_FILES = ("eval.json", "eval-baselines.json", "retrieval-mean.json", "denoise-check.json", "alpha-bar.json")
RESULT_PREFIXES = ("sweep-", "ddim-", "validate-n-", "choose-n", "choose-correction")
RECORD_FILE = "task.json"
# K' of --choose-correction: the DCT terms of each refinement's correction that the model file keeps (0: the
# whole correction, the paper's), and the roughness the ground-truth round trip may reach, as a multiple of the
# demonstrations' own, for a K' to be eligible.
CORRECTION_CANDIDATES = (0, 2, 4, 6, 8, 12)
ROUGHNESS_LIMIT = 2.0
CORRECTION_RULE = (f"least retrieved-start distance after refinement among the K' whose every ground-truth round trip "
                   f"is at most {ROUGHNESS_LIMIT:g}x as rough as the demonstrations; ties to the smaller K'; when none is, "
                   "the smoothest")
# k of the mse-mean start (the mean of the k feature-map-MSE-nearest training motions), chosen on validation by
# denoise-check's retrieval rules (docs/results/retrieval-mean).
RETRIEVAL_MEAN_NEIGHBOURS = 5
MAIN_METHODS = ["replay", "r2diff-ret", "r2diff-start", "r2diff-rand", "basic-rand", "basic-ret", "ste", "mse", "cheat",
                "cheat-refine"]


@dataclass
class SuiteOptions:
    tasks: list[str]
    out: str
    data_dir: str
    results: str
    train_episodes: int = 400
    # Train episodes after the first train_episodes, held out: denoise-check runs on them (on the test
    # split when 0).
    val_episodes: int = 100
    test_episodes: int = 100
    eval_episodes: int | None = 50
    iterations: int = 1000
    batch_size: int = 64
    lr: float = 1e-3
    lr_schedule: str = "step"
    baseline_tasks: tuple[str, ...] = ()
    dp_iterations: int = 150
    vinn_iterations: int = 60
    sweep_n_tasks: tuple[str, ...] = ()
    # R2-Diff's start step n chosen per task on the validation episodes, written into its model file.
    choose_n: bool = False
    # The kept correction terms K' chosen per task on the validation episodes (denoise-check's sweep), written
    # into its model file.
    choose_correction: bool = False
    sweep_schedule_task: str | None = None
    ddim_steps: int = 10  # R2-Diff (ret) is also evaluated with DDIM over this many steps (0: not)
    jobs: int = 2
    ship: tuple[str, ...] = ()
    ship_dir: str = "models"
    collect_workers: int = 1
    preset: str = "cpu"  # of both diffusion models
    train_flags: tuple[str, ...] = ()  # more `r2diff train` options of both, e.g. ("--motion-conv", "5")


def r2diff_command() -> list[str]:
    return [sys.executable, "-m", "r2diff.cli"]


class Stage:
    """Runs one command of the suite, logging to a file; fails loudly with the log's tail."""

    lock = threading.Lock()

    def __init__(self, log_dir: str):
        self.log_dir = log_dir

    def __call__(self, name: str, args: list[str]) -> None:
        log = os.path.join(self.log_dir, f"{name}.log")
        with Stage.lock:
            print(f"[suite] {os.path.basename(self.log_dir)}: {name}: r2diff {' '.join(shlex.quote(a) for a in args)}", flush=True)
        with open(log, "a") as f:
            f.write(f"$ r2diff {' '.join(shlex.quote(a) for a in args)}\n")
            f.flush()
            code = subprocess.call(r2diff_command() + args, stdout=f, stderr=subprocess.STDOUT,
                                   env=dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")))
        if code != 0:
            with open(log) as f:
                tail = f.read()[-2000:]
            raise RuntimeError(f"{name} failed (exit {code}); log {log}:\n{tail}")


def dataset_ready(path: str, train: int, test: int) -> bool:
    if not os.path.isfile(path):
        return False
    import h5py

    with h5py.File(path, "r") as f:
        return f["train/motion"].shape[0] >= train and f["test/motion"].shape[0] >= test


def train_args(data: str, out: str, schedule: str, opts: SuiteOptions, extra: list[str] = ()) -> list[str]:
    args = ["train", "--data", data, "--preset", opts.preset, "--schedule", schedule, "--lr", str(opts.lr), "--lr-schedule", opts.lr_schedule,
            "--iterations", str(opts.iterations), "--batch-size", str(opts.batch_size), "--limit-episodes", str(opts.train_episodes),
            "--val-episodes", str(opts.val_episodes), "--threads", "1", "--checkpoint-every", "100", "--no-progress", "--out", out, *opts.train_flags, *extra]
    return args + (["--resume"] if os.path.isfile(os.path.join(out, "checkpoint.pt")) else [])


def is_stale(output: str, source: str) -> bool:
    """True when `output` is missing or older than the `source` it is made from."""
    return not os.path.isfile(output) or os.path.getmtime(output) < os.path.getmtime(source)


def export_if_stale(stage: Stage, run_dir: str, data: str, model: str) -> None:
    if not is_stale(model, os.path.join(run_dir, "checkpoint.pt")):
        return
    stage(f"export-{os.path.basename(run_dir)}", ["export", run_dir, "--data", data, "--out", model])


def export_with(stage: Stage, name: str, run_dir: str, data: str, model: str, refine_step: int | None = None,
                correction_terms: int | None = None) -> None:
    """Re-export a run with the choices made on validation so far: those not given are the model file's."""
    from r2diff.model.export import load_model_file

    current = load_model_file(model)
    refine_step = current.refine_step if refine_step is None else refine_step
    correction_terms = current.model.cfg.correction_terms if correction_terms is None else correction_terms
    stage(name, ["export", run_dir, "--data", data, "--out", model, "--refine-step", str(refine_step),
                 "--correction-terms", str(correction_terms)])


def task_options(task: str, opts: SuiteOptions) -> dict:
    """The options that decide one task's numbers: its record is reused only under the same ones."""
    from r2diff.model.export import DEFAULT_RETRIEVAL

    baselines = task in opts.baseline_tasks
    return {"train_episodes": opts.train_episodes, "val_episodes": opts.val_episodes, "test_episodes": opts.test_episodes,
            "eval_episodes": opts.eval_episodes, "iterations": opts.iterations, "batch_size": opts.batch_size,
            "lr": opts.lr, "lr_schedule": opts.lr_schedule, "ddim_steps": opts.ddim_steps, "baselines": baselines,
            "dp_iterations": opts.dp_iterations if baselines else None,
            "vinn_iterations": opts.vinn_iterations if baselines else None,
            "sweep_n": task in opts.sweep_n_tasks, "sweep_schedule": task == opts.sweep_schedule_task,
            # The start R2-Diff (ret) refines: records made under the STE rule, before the key, no longer match.
            "retrieval": DEFAULT_RETRIEVAL,
            # Only when not the defaults, so records made before these options still match.
            **({"choose_n": True} if opts.choose_n else {}),
            **({"choose_correction": list(CORRECTION_CANDIDATES)} if opts.choose_correction else {}),
            **({"preset": opts.preset} if opts.preset != "cpu" else {}),
            **({"train_flags": list(opts.train_flags)} if opts.train_flags else {})}


def start_step_candidates(steps: int) -> list[int]:
    return sorted({steps // 4, steps // 2, 3 * steps // 4, steps})


def choose_start_step(validation: dict[int, dict], steps: int) -> int:
    """The n of the most validation successes; a tie goes to the n nearest the paper's N/2, then to the smaller."""
    return max(validation, key=lambda n: (validation[n]["successes"], -abs(n - steps // 2), -n))


def choose_refine_step(stage: Stage, run_dir: str, task_dir: str, data: str, model: str, opts: SuiteOptions) -> int:
    """R2-Diff (ret) on the held-out validation episodes from each candidate n; the chosen n goes into the model
    file (export --refine-step), so the evaluation, denoise-check and a shipped file start from it."""
    from r2diff.evaluation.harness import write_json_atomic
    from r2diff.model.export import load_model_file

    model_file = load_model_file(model)
    steps = model_file.schedule.steps
    validation = {}
    for n in start_step_candidates(steps):
        out = os.path.join(task_dir, f"validate-n-{n}.json")
        stage(f"validate-n-{n}", ["eval", "--model", model, "--data", data, "--split", "validation", "--methods", "r2diff-ret",
                                  "--start-step", str(n), "--episodes", str(opts.val_episodes), "--out", out, "--no-progress"])
        with open(out) as f:
            validation[n] = json.load(f)["methods"]["r2diff-ret"]
    chosen = choose_start_step(validation, steps)
    write_json_atomic(os.path.join(task_dir, "choose-n.json"),
                      {"steps": steps, "chosen": chosen, "validation_episodes": opts.val_episodes,
                       "rule": "most validation successes; ties to the n nearest N/2, then the smaller",
                       "validation": {str(n): {k: r[k] for k in ("successes", "success_rate", "mean_final_distance")}
                                      for n, r in validation.items()}})
    if model_file.refine_step != chosen:
        export_with(stage, "export-r2diff-chosen-n", run_dir, data, model, refine_step=chosen)
    return chosen


def roughest_round_trip(row: dict, truth_roughness: float) -> float:
    """The roughest ground-truth round trip of one K' of a denoise-check sweep, as a multiple of the demonstrations'."""
    return max(t["roughness_m"] for t in row["round_trips"]) / truth_roughness


def choose_correction(check: dict) -> int:
    """K' of a denoise-check sweep by CORRECTION_RULE."""
    truth = check["truth_roughness_m"]
    rows = check["correction_sweep"]
    if not rows:
        raise ValueError("the denoise-check result holds no correction sweep (--correction-terms)")
    ratio = {r["terms"]: roughest_round_trip(r, truth) for r in rows}
    smooth = [r for r in rows if ratio[r["terms"]] <= ROUGHNESS_LIMIT]
    if not smooth:
        return min(rows, key=lambda r: (ratio[r["terms"]], r["terms"]))["terms"]
    return min(smooth, key=lambda r: (r["refined"]["position_error_m"], r["terms"]))["terms"]


def choose_correction_terms(stage: Stage, run_dir: str, task_dir: str, data: str, model: str, opts: SuiteOptions) -> int:
    """denoise-check's K' sweep on the validation episodes (round trips and the retrieved start's refinement
    from the model file's n, all from the same refinements); the chosen K' goes into the model file."""
    from r2diff.evaluation.harness import write_json_atomic
    from r2diff.model.export import load_model_file

    model_file = load_model_file(model)
    candidates = [k for k in CORRECTION_CANDIDATES if k <= model_file.model.cfg.motion_length]
    sweep = os.path.join(task_dir, "choose-correction-sweep.json")
    if is_stale(sweep, os.path.join(run_dir, "checkpoint.pt")):
        stage("choose-correction", ["denoise-check", model, "--data", data, "--split", "validation",
                                    "--episodes", str(opts.val_episodes), "--correction-terms", ",".join(map(str, candidates)),
                                    "--out", sweep])
    with open(sweep) as f:
        check = json.load(f)
    chosen = choose_correction(check)
    truth = check["truth_roughness_m"]
    write_json_atomic(os.path.join(task_dir, "choose-correction.json"),
                      {"chosen": chosen, "validation_episodes": check["episodes"], "start_step": check["retrieval"]["start_step"],
                       "roughness_limit": ROUGHNESS_LIMIT,
                       "rule": CORRECTION_RULE,
                       "retrieved_position_error_m": check["retrieval"]["retrieved"]["position_error_m"],
                       "truth_roughness_m": truth,
                       "candidates": {str(r["terms"]): {"refined_position_error_m": r["refined"]["position_error_m"],
                                                        "round_trip_roughness_ratio": roughest_round_trip(r, truth)}
                                      for r in check["correction_sweep"]}})
    if model_file.model.cfg.correction_terms != chosen:
        export_with(stage, "export-r2diff-chosen-correction", run_dir, data, model, correction_terms=chosen)
    return chosen


def is_result_file(name: str) -> bool:
    return name.endswith(".json") and (name in RESULT_FILES or name.startswith(RESULT_PREFIXES))


def restore_record(task: str, opts: SuiteOptions, task_dir: str) -> bool:
    """Copy a finished task's recorded results into its work directory; False when there is no record
    made under the same options."""
    record_dir = os.path.join(opts.results, "runs", task)
    try:
        with open(os.path.join(record_dir, RECORD_FILE)) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return False
    if record.get("options") != task_options(task, opts):
        return False
    for name in os.listdir(record_dir):
        if is_result_file(name) and not os.path.isfile(os.path.join(task_dir, name)):
            shutil.copyfile(os.path.join(record_dir, name), os.path.join(task_dir, name))
    return True


def write_record(task: str, opts: SuiteOptions, task_dir: str, data: str) -> None:
    """Record a finished task's results; RECORD_FILE is written last, so a half-copied record is ignored."""
    from r2diff.evaluation.report import alpha_bar_of
    from r2diff.model.model_file import alpha_bar_N

    # alpha_bar_N of the dataset by neighbour rank and of each model file's schedule: the report needs
    # both and a record holds neither the dataset nor the model files.
    models = {name[: -len(".safetensors")]: alpha_bar_N(os.path.join(task_dir, name))
              for name in sorted(os.listdir(task_dir)) if name.endswith(".safetensors")}
    with open(os.path.join(task_dir, "alpha-bar.json"), "w") as f:
        json.dump({"by_rank": alpha_bar_of(data, opts.train_episodes), "models": models}, f, indent=1)
    record_dir = os.path.join(opts.results, "runs", task)
    os.makedirs(record_dir, exist_ok=True)
    stale = os.path.join(record_dir, RECORD_FILE)
    if os.path.exists(stale):
        os.remove(stale)
    for name in sorted(os.listdir(task_dir)):
        if is_result_file(name):
            shutil.copyfile(os.path.join(task_dir, name), os.path.join(record_dir, name))
    with open(stale, "w") as f:
        json.dump({"task": task, "options": task_options(task, opts)}, f, indent=1)


def run_task(task: str, opts: SuiteOptions) -> None:
    task_dir = os.path.join(opts.out, task)
    os.makedirs(task_dir, exist_ok=True)
    with open(os.path.join(task_dir, ".lock"), "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{task_dir} is in use by another r2diff suite")
        if restore_record(task, opts, task_dir):
            with Stage.lock:
                print(f"[suite] {task}: finished earlier, results taken from {os.path.join(opts.results, 'runs', task)}", flush=True)
            return
        stage = Stage(task_dir)
        data = os.path.join(opts.data_dir, f"{task}.h5")
        collected = opts.train_episodes + opts.val_episodes
        if not dataset_ready(data, collected, opts.test_episodes):
            if os.path.isfile(data):
                raise RuntimeError(f"{data} holds fewer than {collected}/{opts.test_episodes} train/test episodes; "
                                   "collect it again or lower --train-episodes/--val-episodes/--test-episodes")
            resume = ["--resume"] if os.path.exists(data + ".partial") else []
            stage("collect", ["collect", "--task", task, "--out", data, "--train", str(collected),
                              "--test", str(opts.test_episodes), "--workers", str(opts.collect_workers), "--no-progress", *resume])
        models = {}
        for name, schedule in (("r2diff", "tuned"), ("basic", "linear")):
            run_dir = os.path.join(task_dir, name)
            # Tasks whose demonstrations nearly repeat need a lower beta_0 to reach their tuned alpha_bar_N;
            # train reports the lowering and the model file records it.
            stage(f"train-{name}", train_args(data, run_dir, schedule, opts, ["--lower-beta0"] if schedule == "tuned" else []))
            models[name] = os.path.join(task_dir, f"{name}.safetensors")
            export_if_stale(stage, run_dir, data, models[name])
        if opts.choose_correction:
            choose_correction_terms(stage, os.path.join(task_dir, "r2diff"), task_dir, data, models["r2diff"], opts)
        if opts.choose_n:
            choose_refine_step(stage, os.path.join(task_dir, "r2diff"), task_dir, data, models["r2diff"], opts)
        episodes = [] if opts.eval_episodes is None else ["--episodes", str(opts.eval_episodes)]
        stage("eval", ["eval", "--model", models["r2diff"], "--basic-model", models["basic"], "--data", data,
                       "--methods", ",".join(MAIN_METHODS), *episodes, "--out", os.path.join(task_dir, "eval.json"),
                       "--overlays", os.path.join(opts.results, "overlays"), "--overlay-count", "3", "--no-progress"])
        if opts.ddim_steps:
            stage(f"eval-ddim-{opts.ddim_steps}", ["eval", "--model", models["r2diff"], "--data", data, "--methods", "r2diff-ret",
                                                   "--sampler", "ddim", "--ddim-steps", str(opts.ddim_steps), *episodes,
                                                   "--out", os.path.join(task_dir, f"ddim-{opts.ddim_steps}.json"), "--no-progress"])
        # A results file of its own, like the baselines': the main evaluation stays valid without it.
        stage("eval-retrieval-mean", ["eval", "--model", models["r2diff"], "--data", data, "--methods", "mse-mean,mse-mean-refine",
                                      "--neighbours", str(RETRIEVAL_MEAN_NEIGHBOURS), *episodes,
                                      "--out", os.path.join(task_dir, "retrieval-mean.json"), "--no-progress"])
        check = os.path.join(task_dir, "denoise-check.json")
        if is_stale(check, models["r2diff"]):
            split = "validation" if opts.val_episodes else "test"
            stage("denoise-check", ["denoise-check", models["r2diff"], "--data", data, "--split", split, "--out", check])
        if task in opts.baseline_tasks:
            # A results file of their own: adding baselines later does not invalidate the main evaluation.
            runs = []
            for kind in ("dp", "vinn"):
                run_dir = os.path.join(task_dir, kind)
                resume = ["--resume"] if os.path.isfile(os.path.join(run_dir, "checkpoint.pt")) else []
                iterations = opts.dp_iterations if kind == "dp" else opts.vinn_iterations
                stage(f"train-{kind}", ["baseline", kind, "--data", data, "--out", run_dir, "--iterations", str(iterations), "--limit-episodes", str(opts.train_episodes),
                                        "--threads", "1", "--no-progress", *resume])
                runs += [f"--{kind}-run", run_dir]
            stage("eval-baselines", ["eval", *runs, "--data", data, "--methods", "dp,vinn", *episodes,
                                     "--out", os.path.join(task_dir, "eval-baselines.json"), "--no-progress"])
        if task in opts.sweep_n_tasks:
            from r2diff.model.export import load_model_file

            steps = load_model_file(models["r2diff"]).schedule.steps
            for n in sorted({0, *start_step_candidates(steps)}):
                stage(f"sweep-n-{n}", ["eval", "--model", models["r2diff"], "--data", data, "--methods", "r2diff-ret",
                                       "--start-step", str(n), *episodes, "--out", os.path.join(task_dir, f"sweep-n-{n}.json"),
                                       "--no-progress"])
        if task == opts.sweep_schedule_task:
            for name, flags, _ in SCHEDULE_VARIANTS:
                run_dir = os.path.join(task_dir, f"r2diff-{name}")
                stage(f"train-r2diff-{name}", train_args(data, run_dir, "tuned", opts, [*flags, "--lower-beta0"]))
                model = os.path.join(task_dir, f"r2diff-{name}.safetensors")
                export_if_stale(stage, run_dir, data, model)
                stage(f"sweep-{name}", ["eval", "--model", model, "--data", data, "--methods", "r2diff-ret", *episodes,
                                        "--out", os.path.join(task_dir, f"sweep-{name}.json"), "--no-progress"])
        write_record(task, opts, task_dir, data)


def register(subparsers: argparse._SubParsersAction) -> None:
    from r2diff.model.config import PRESETS

    p = subparsers.add_parser(
        "suite",
        help="collect, train, export and evaluate several tasks; write the result tables and charts",
        description="For each task: collect the dataset (kept if DATA_DIR/<task>.h5 already holds enough episodes), "
        "train R2-Diff (tuned schedule) and Basic diffusion (linear schedule) at a preset (default cpu), export both, "
        "measure R2-Diff's denoising of ground-truth motions (r2diff denoise-check), optionally train the Diffusion-Policy-style and VINN baselines, and run `r2diff eval`; then write "
        "RESULTS/README.md (tables in the paper's layout), RESULTS/results.json and PNG charts. Resumable: "
        "run the same command again after a kill. A finished task's results are recorded in RESULTS/runs/<task>/ "
        "and reused by a later suite with the same options, on this machine or another one.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--tasks", default=PAPER_TASKS, help="comma-separated Meta-World v3 tasks")
    p.add_argument("--out", default="runs/suite", help="work directory: runs, model files, eval results, logs")
    p.add_argument("--data-dir", default="data", help="datasets DATA_DIR/<task>.h5 (collected when missing)")
    p.add_argument("--results", default="docs/results", help="where the tables, JSON and charts go")
    p.add_argument("--train-episodes", type=int, default=400, help="training demonstrations per task")
    p.add_argument("--val-episodes", type=int, default=100,
                   help="demonstrations after the training ones, held out for validation (denoise-check; collected into the train split)")
    p.add_argument("--test-episodes", type=int, default=100, help="test starts collected per task")
    p.add_argument("--eval-episodes", type=int, default=50, help="test starts evaluated per task (0: all)")
    p.add_argument("--iterations", type=int, default=1000, help="training iterations of each diffusion model")
    p.add_argument("--batch-size", type=int, default=64, help="batch size of the diffusion models")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="architecture preset of the diffusion models")
    p.add_argument("--train-flags", default="", help="more r2diff train options of both diffusion models, one string "
                   "(e.g. '--motion-conv 5 --snr-gamma 5'); recorded with the task's results")
    p.add_argument("--lr", type=float, default=1e-3, help="learning rate of the diffusion models")
    p.add_argument("--lr-schedule", default="step", choices=["step", "cosine"],
                   help="learning-rate schedule of the diffusion models (see r2diff train --help)")
    p.add_argument("--baseline-tasks", default="", help="tasks that also train and evaluate dp and vinn")
    p.add_argument("--dp-iterations", type=int, default=150, help="training iterations of the Diffusion-Policy-style model")
    p.add_argument("--vinn-iterations", type=int, default=60, help="BYOL training iterations of VINN's encoder")
    p.add_argument("--sweep-n-tasks", default="", help="tasks whose r2diff-ret is swept over n = 0, N/4, N/2, 3N/4, N")
    p.add_argument("--choose-n", action="store_true",
                   help="choose R2-Diff's start step n per task on the validation episodes (R2-Diff (ret) from N/4, N/2, "
                   "3N/4 and N; the most successes, ties to N/2) and write it into the model file, which every "
                   "evaluation then starts from (default: the paper's N/2)")
    p.add_argument("--choose-correction", action="store_true",
                   help="choose the kept correction terms K' of R2-Diff per task on the validation episodes "
                   f"(r2diff denoise-check --correction-terms {','.join(map(str, CORRECTION_CANDIDATES))}; the "
                   f"{CORRECTION_RULE}) and write it into the model file (r2diff export --correction-terms); with "
                   "--choose-n, n is chosen after it (default: the whole correction, the paper's)")
    p.add_argument("--sweep-schedule-task", default=None, help="task that trains N = 100, 500 and rank 5, 10 variants")
    p.add_argument("--ddim-steps", type=int, default=10,
                   help="also evaluate R2-Diff (ret) with DDIM over this many steps (success and latency; 0: not)")
    p.add_argument("--jobs", type=int, default=2, help="tasks processed in parallel (one process each)")
    p.add_argument("--collect-workers", type=int, default=1, help="simulator workers of each collection")
    p.add_argument("--ship", default="", help="tasks whose R2-Diff model file is copied to SHIP_DIR/<task>.safetensors")
    p.add_argument("--ship-dir", default="models", help="where --ship puts the model files (the README's default model)")
    p.add_argument("--report-only", action="store_true",
                   help="only rewrite the tables and charts from finished results (runs and ships nothing)")
    p.set_defaults(func=run)


def split(text: str) -> tuple[str, ...]:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def run(args: argparse.Namespace) -> int:
    from r2diff.evaluation.report import write_report

    opts = SuiteOptions(tasks=list(split(args.tasks)), out=args.out, data_dir=args.data_dir, results=args.results,
                        train_episodes=args.train_episodes, val_episodes=args.val_episodes, test_episodes=args.test_episodes,
                        eval_episodes=args.eval_episodes or None, iterations=args.iterations, batch_size=args.batch_size, lr=args.lr, lr_schedule=args.lr_schedule,
                        baseline_tasks=split(args.baseline_tasks), dp_iterations=args.dp_iterations, vinn_iterations=args.vinn_iterations,
                        sweep_n_tasks=split(args.sweep_n_tasks), choose_n=args.choose_n, choose_correction=args.choose_correction, sweep_schedule_task=args.sweep_schedule_task, ddim_steps=args.ddim_steps,
                        jobs=args.jobs, collect_workers=args.collect_workers, ship=split(args.ship), ship_dir=args.ship_dir,
                        preset=args.preset, train_flags=tuple(shlex.split(args.train_flags)))
    if not opts.tasks:
        raise InputError("--tasks is empty")
    for flag, on in (("--choose-n", opts.choose_n), ("--choose-correction", opts.choose_correction)):
        if on and not opts.val_episodes:
            raise InputError(f"{flag} chooses on the validation episodes: it needs --val-episodes > 0")
    os.makedirs(opts.out, exist_ok=True)
    # The tables are those of the suite command itself, also when --report-only rewrites them.
    command = "r2diff " + " ".join(shlex.quote(a) for a in sys.argv[1:] if a != "--report-only")
    with open(os.path.join(opts.out, "suite.json"), "w") as f:
        json.dump({"command": command, "options": opts.__dict__}, f, indent=1, default=list)
    failures = {}
    if not args.report_only:
        with ThreadPoolExecutor(max_workers=max(1, opts.jobs)) as pool:
            futures = {task: pool.submit(run_task, task, opts) for task in opts.tasks}
            for task, future in futures.items():
                try:
                    future.result()
                    print(f"[suite] {task}: done", flush=True)
                except Exception as err:  # one task's failure must not lose the others' results
                    failures[task] = str(err)
                    print(f"[suite] {task}: FAILED: {err}", file=sys.stderr, flush=True)
    write_report(opts, command)
    for task in () if args.report_only else opts.ship:
        model = os.path.join(opts.out, task, "r2diff.safetensors")
        if task in failures or not os.path.isfile(model):
            print(f"[suite] not shipping {task}: no finished model", file=sys.stderr)
            continue
        os.makedirs(opts.ship_dir, exist_ok=True)
        shutil.copyfile(model, os.path.join(opts.ship_dir, f"{task}.safetensors"))
        print(f"[suite] shipped {model} -> {os.path.join(opts.ship_dir, f'{task}.safetensors')}")
    if failures:
        raise SystemExit(f"suite: {len(failures)} task(s) failed: {', '.join(failures)} (rerun the same command to resume)")
    return 0

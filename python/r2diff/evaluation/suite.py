"""The suite (`r2diff suite`): collect -> train -> export -> eval for each task, then the tables and charts of the results.

Every stage is an `r2diff` command that is idempotent and resumable by itself (collect --resume, train
--resume to a fixed iteration count, export skipped when newer than its checkpoint, eval resuming its results
file), so after a kill at any point the same suite command continues where it stopped. Tasks run in
parallel (--jobs), one single-threaded process each; a lock per task directory keeps two suites apart.

A task's work comes in parts (its diffusion rows, each learned baseline, each sweep), run phase by phase over
all tasks. A finished part's results (the small JSON files the report reads, per-episode records as compact
columns) are recorded in RESULTS/runs/<task>/<part>.json with the options and the commit that produced them. A
later suite with the same options takes them from there instead of running the part again, so a suite longer
than one machine's lifetime finishes across machines that share only the results directory (e.g. through
version control), without its datasets, checkpoints or model files. Such a machine collects the datasets again;
each is checked against the task's records (the digest of its starts and motions) before a part runs on it.
"""

from __future__ import annotations

import csv
import fcntl
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from r2diff.evaluation.protocol import (CORRECTION_CANDIDATES, CORRECTION_RULE, DIFFUSION_MODELS, MAIN_METHODS, PLATEAU_DROP,
                                        PLATEAU_SHARE, RETRIEVAL_CANDIDATES, RETRIEVAL_MEAN_NEIGHBOURS, RETRIEVAL_RULE,
                                        ROUGHNESS_LIMIT, SCHEDULE_VARIANTS, SWEEP_ALPHA_BAR, choices_folder)
from r2diff.model.train_log import LOG_CSV, logged_seconds

# Named task sets, so one command reproduces a whole comparison. easy8: the eight tasks of the first
# evaluations, five of which every reasonable method solves; hard16: sixteen tasks of Meta-World's medium, hard
# and very-hard tiers (Seo et al., "Masked World Models", 2022) whose demonstrations replay at >= 95 % under the
# commanded executor (docs/results/replay-all-commanded.md), where the paper's claims are decided.
TASK_SETS = {
    "easy8": ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "drawer-close-v3", "button-press-topdown-v3",
              "door-open-v3", "window-open-v3"),
    "hard16": ("basketball-v3", "bin-picking-v3", "box-close-v3", "coffee-pull-v3", "coffee-push-v3", "hammer-v3",
               "peg-insert-side-v3", "sweep-into-v3", "assembly-v3", "hand-insert-v3", "pick-out-of-hole-v3",
               "pick-place-v3", "push-v3", "disassemble-v3", "shelf-place-v3", "stick-push-v3"),
}

@dataclass
class SuiteOptions:
    tasks: list[str]
    out: str = "runs/suite"
    data_dir: str = "data"
    results: str = "docs/results"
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
    # The learned baselines trained on each of baseline_tasks, and the iterations of each.
    baselines: tuple[str, ...] = ()
    baseline_iterations: dict = field(default_factory=dict)
    # More `r2diff baseline KIND` options of each kind, e.g. {"vinn": ("--batch-size", "32")}.
    baseline_flags: dict = field(default_factory=dict)
    # The common cap of wall clock (minutes, one core) of each baseline's training; None: none.
    baseline_minutes: float | None = None
    sweep_n_tasks: tuple[str, ...] = ()
    # R2-Diff's start step n chosen per task on the validation episodes, written into its model file.
    choose_n: bool = False
    # The kept correction terms K' chosen per task on the validation episodes (denoise-check's sweep), written
    # into its model file.
    choose_correction: bool = False
    # The model file's retrieval rule chosen per task among RETRIEVAL_CANDIDATES on the validation episodes, after
    # K' and n.
    choose_retrieval: bool = False
    sweep_schedule_tasks: tuple[str, ...] = ()
    schedule_variants: tuple[str, ...] = tuple(name for name, _, _ in SCHEDULE_VARIANTS)
    # Tasks whose R2-Diff (ret), Basic diffusion (rand) and demonstration_baseline are trained again on the first
    # E demonstrations, for each E of demonstration_sizes.
    demonstration_tasks: tuple[str, ...] = ()
    demonstration_sizes: tuple[int, ...] = ()
    demonstration_baseline: str | None = None
    ddim_steps: int = 10  # R2-Diff (ret) is also evaluated with DDIM over this many steps (0: not)
    retrieval_mean: bool = True  # also evaluate the MSE-mean start and its refinement
    basic_same_start: bool = False  # also evaluate Basic diffusion refining R2-Diff's start (basic-same-start)
    overlay_count: int = 3  # test episodes per task drawn into RESULTS/overlays
    jobs: int = 2
    ship: tuple[str, ...] = ()
    ship_dir: str = "models"
    collect_workers: int = 1
    preset: str = "cpu"  # of both diffusion models
    train_flags: tuple[str, ...] = ()  # more `r2diff train` options of both, e.g. ("--motion-conv", "5")


def r2diff_command() -> list[str]:
    return [sys.executable, "-m", "r2diff.cli"]


# command_line(COMMAND, *extra, **options) -> ["COMMAND", flags...]: the argument list of an `r2diff` command
# from its options by dest (r2diff.commands.argv, which `r2diff suite` and `r2diff ablation` hand in), so the
# studies name options and never spell a flag.
CommandLine = Callable[..., list[str]]


class Stage:
    """Runs one command of the suite, logging to a file; fails loudly with the log's tail."""

    lock = threading.Lock()

    def __init__(self, log_dir: str, command_line: CommandLine, label: str | None = None):
        self.log_dir, self.command_line = log_dir, command_line
        self.label = label or os.path.basename(log_dir)  # the task, in the progress lines

    def __call__(self, name: str, command: str, /, *extra: str, **options) -> None:
        """Stage `name`: `r2diff COMMAND` with `options` by dest, then the flags of `extra` as a user wrote them."""
        args = self.command_line(command, *extra, **options)
        log = os.path.join(self.log_dir, f"{name}.log")
        with Stage.lock:
            print(f"[suite] {self.label}: {name}: r2diff {' '.join(shlex.quote(a) for a in args)}", flush=True)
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


def recorded_dataset_problem(opts: SuiteOptions, task: str, data: str, digest: str) -> str | None:
    """Why `data`, whose episodes_digest is `digest`, is not the dataset that the task's records of the same
    demonstrations and starts were measured on, or None. A record names its dataset's digest; one written before
    records did is checked through the test demonstrations' lengths its replay row executed. A part run on another
    collection would not be comparable with the recorded ones, so a machine that collects a dataset again checks it
    first."""
    import glob

    from r2diff.data.storage import read_stored_split

    sizes = {k: v for k, v in split_options(opts).items() if k != "eval_episodes"}
    lengths = None
    for path in sorted(glob.glob(os.path.join(opts.results, "runs", task, "*.json"))):
        try:
            with open(path) as f:
                record = json.load(f)
        except (OSError, ValueError):
            continue  # a record cut short: restore_part ignores it too
        if any(record.get("options", {}).get(k) != v for k, v in sizes.items()):
            continue
        if "dataset" in record:
            if record["dataset"] != digest:
                return (f"{data} is not the dataset {path} was measured on: its episodes' sha256 is {digest[:12]}, the "
                        f"record's {record['dataset'][:12]}")
            continue
        for name, doc in record.get("files", {}).items():
            replay = doc.get("methods", {}).get("replay") if isinstance(doc, dict) else None
            if not replay or "duration" not in replay.get("columns", {}):
                continue
            if lengths is None:
                lengths = [int(n) for n in read_stored_split(data, "test").length]
            first = int(doc.get("settings", {}).get("first_episode") or 0)
            recorded = [int(n) for n in replay["columns"]["duration"]]
            if lengths[first : first + len(recorded)] != recorded:
                return (f"{data} is not the dataset {path} was measured on: the test demonstrations' lengths differ from "
                        f"those its {name} replayed")
    return None


def resumes(run_dir: str) -> bool:
    """Whether a training stage continues a run: its checkpoint exists."""
    return os.path.isfile(os.path.join(run_dir, "checkpoint.pt"))


def train_options(data: str, out: str, schedule: str, opts: SuiteOptions, episodes: int | None = None) -> dict:
    """`r2diff train`'s options of one diffusion model of the suite, on the first `episodes` (default: train_episodes)."""
    return dict(data=data, preset=opts.preset, schedule=schedule, lr=opts.lr, lr_schedule=opts.lr_schedule,
                iterations=opts.iterations, batch_size=opts.batch_size,
                limit_episodes=opts.train_episodes if episodes is None else episodes, val_episodes=opts.val_episodes,
                threads=1, checkpoint_every=100, no_progress=True, out=out)


def baseline_options(kind: str, data: str, out: str, opts: SuiteOptions, episodes: int) -> dict:
    """`r2diff baseline KIND`'s options in the suite: on the first `episodes`, the validation episodes after them held
    out (their loss judges the plateau), at most opts.baseline_minutes of wall clock."""
    return dict(kind=kind, data=data, out=out, iterations=opts.baseline_iterations[kind], limit_episodes=episodes,
                val_episodes=opts.val_episodes, threads=1, no_progress=True, max_minutes=opts.baseline_minutes or None,
                resume=resumes(out))


def is_stale(output: str, source: str) -> bool:
    """True when `output` is missing or older than the `source` it is made from."""
    return not os.path.isfile(output) or os.path.getmtime(output) < os.path.getmtime(source)


def made_with_other_models(results: str, models: dict[str, str]) -> bool:
    """True when the results file `results` records the digest of another model than the one now at a path of
    `models` (eval's model keys -> model files or baseline run directories); a file with no digests (written before
    eval recorded them) by its age against the model files."""
    from r2diff.evaluation.harness import model_digests

    with open(results) as f:
        recorded = json.load(f).get("model_digests")
    if recorded is None:
        return any(os.path.isfile(m) and is_stale(results, m) for m in models.values())
    now = model_digests(models)
    return any(now.get(key) != digest for key, digest in recorded.items())


def export_if_stale(stage: Stage, run_dir: str, data: str, model: str) -> None:
    if not is_stale(model, os.path.join(run_dir, "checkpoint.pt")):
        return
    stage(f"export-{os.path.basename(run_dir)}", "export", run_dir=run_dir, data=data, out=model)


def export_with(stage: Stage, name: str, run_dir: str, data: str, model: str, refine_step: int | None = None,
                correction_terms: int | None = None, retrieval: str | None = None, out: str | None = None) -> None:
    """Re-export a run with the choices made on validation so far (into `out`, default the model file itself):
    those not given are the model file's, its retrieval rule's neighbours and pool with the rule kept."""
    from r2diff.model.export import load_model_file

    current = load_model_file(model)
    refine_step = current.refine_step if refine_step is None else refine_step
    correction_terms = current.model.cfg.correction_terms if correction_terms is None else correction_terms
    rule = {"retrieval": retrieval}
    if retrieval is None:
        kept = current.retrieval
        rule = {"retrieval": kept.name}
        if kept.averages:
            rule.update(neighbours=kept.neighbours, pool=kept.pool)
    stage(name, "export", run_dir=run_dir, data=data, out=out or model, refine_step=refine_step,
          correction_terms=correction_terms, **rule)


def split_options(opts: SuiteOptions) -> dict:
    """What every part of a task shares: the demonstrations, the starts and how many are evaluated."""
    return {"train_episodes": opts.train_episodes, "val_episodes": opts.val_episodes, "test_episodes": opts.test_episodes,
            "eval_episodes": opts.eval_episodes}


def diffusion_options(opts: SuiteOptions) -> dict:
    """The options that decide the diffusion part's numbers (and those of every part that uses its models)."""
    from r2diff.model.export import DEFAULT_RETRIEVAL

    return {**split_options(opts), "iterations": opts.iterations, "batch_size": opts.batch_size, "lr": opts.lr,
            "lr_schedule": opts.lr_schedule, "preset": opts.preset, "train_flags": list(opts.train_flags),
            "ddim_steps": opts.ddim_steps, "retrieval_mean": opts.retrieval_mean,
            # The start R2-Diff (ret) refines.
            "retrieval": DEFAULT_RETRIEVAL, "choose_n": opts.choose_n,
            "choose_correction": list(CORRECTION_CANDIDATES) if opts.choose_correction else None,
            # Only where chosen: the records of runs without the choice keep their options.
            **({"choose_retrieval": list(RETRIEVAL_CANDIDATES)} if opts.choose_retrieval else {})}


def task_parts(run: "TaskRun") -> list[list[Part]]:
    """A task's parts by phase: the diffusion rows first (a partial run already answers the diffusion table), then
    Basic diffusion from R2-Diff's start where asked (a part of its own, so adding it keeps the diffusion records),
    then the learned baselines, then the sweeps."""
    opts, task = run.opts, run.task
    diffusion = diffusion_options(opts)
    # The sweeps' R2-Diff models get the main model's choices on validation, each its own (choose_on_validation).
    chosen = {"choices_per_model": True} if opts.choose_correction or opts.choose_n or opts.choose_retrieval else {}
    baselines = [Part(f"baseline-{kind}", {**split_options(opts), "iterations": opts.baseline_iterations[kind],
                                           "cap_minutes": opts.baseline_minutes, "flags": list(opts.baseline_flags.get(kind, ()))},
                      lambda kind=kind: run.baseline(kind))
                 for kind in opts.baselines if task in opts.baseline_tasks]
    sweeps = []
    if task in opts.sweep_n_tasks:
        sweeps.append(Part("sweep-n", diffusion, run.sweep_n))
    if task in opts.sweep_schedule_tasks:
        sweeps.append(Part("sweep-schedule", {**diffusion, **chosen, "variants": list(opts.schedule_variants)}, run.sweep_schedule))
    if task in opts.demonstration_tasks:
        kind = opts.demonstration_baseline
        sweeps += [Part(f"demonstrations-{e}", {**diffusion, **chosen, "episodes": e, "baseline": kind,
                                                "baseline_iterations": opts.baseline_iterations.get(kind),
                                                "baseline_flags": list(opts.baseline_flags.get(kind, ())),
                                                "cap_minutes": opts.baseline_minutes},
                        lambda e=e: run.demonstrations(e))
                   for e in opts.demonstration_sizes]
    same_start = [[Part("basic-same-start", diffusion, run.basic_same_start)]] if opts.basic_same_start else []
    return [[Part("diffusion", diffusion, run.diffusion)], *same_start, baselines, sweeps]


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
        stage(f"validate-n-{n}", "eval", model=model, data=data, split="validation", methods="r2diff-ret", start_step=n,
              episodes=opts.val_episodes, out=out, no_progress=True)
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
        stage("choose-correction", "denoise-check", model=model, data=data, split="validation", episodes=opts.val_episodes,
              correction_terms=",".join(map(str, candidates)), out=sweep)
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


def choose_retrieval(validation: dict[str, dict]) -> str:
    """The rule of RETRIEVAL_RULE among the evaluated candidates (in RETRIEVAL_CANDIDATES' order)."""
    order = [rule for rule in RETRIEVAL_CANDIDATES if rule in validation]
    return max(order, key=lambda rule: (validation[rule]["successes"], -order.index(rule)))


def choose_retrieval_rule(stage: Stage, run_dir: str, task_dir: str, data: str, model: str, opts: SuiteOptions) -> str:
    """R2-Diff (ret) on the validation episodes from a model file under each of RETRIEVAL_CANDIDATES (each with the
    model file's n and K'); the chosen rule goes into the model file."""
    from r2diff.evaluation.harness import write_json_atomic
    from r2diff.model.export import load_model_file

    current = load_model_file(model)
    choices = (current.refine_step, current.model.cfg.correction_terms)
    validation = {}
    for rule in RETRIEVAL_CANDIDATES:
        candidate = os.path.join(task_dir, f"retrieval-{rule}.safetensors")
        stale = is_stale(candidate, os.path.join(run_dir, "checkpoint.pt"))
        if not stale:
            made = load_model_file(candidate)
            stale = (made.refine_step, made.model.cfg.correction_terms) != choices or made.retrieval.name != rule
        if stale:
            export_with(stage, f"export-retrieval-{rule}", run_dir, data, model, *choices, retrieval=rule, out=candidate)
        out = os.path.join(task_dir, f"validate-retrieval-{rule}.json")
        if is_stale(out, candidate):
            stage(f"validate-retrieval-{rule}", "eval", model=candidate, data=data, split="validation",
                  methods="r2diff-ret", episodes=opts.val_episodes, out=out, no_progress=True)
        with open(out) as f:
            validation[rule] = json.load(f)["methods"]["r2diff-ret"]
    chosen = choose_retrieval(validation)
    write_json_atomic(os.path.join(task_dir, "choose-retrieval.json"),
                      {"chosen": chosen, "validation_episodes": opts.val_episodes, "rule": RETRIEVAL_RULE,
                       "start_step": choices[0], "correction_terms": choices[1],
                       "validation": {r: {k: v[k] for k in ("episodes", "successes", "success_rate", "mean_final_distance")}
                                      for r, v in validation.items()}})
    if current.retrieval.name != chosen:
        export_with(stage, "export-r2diff-chosen-retrieval", run_dir, data, model, *choices, retrieval=chosen)
    return chosen


# --------------------------------------------------------------------------------------------------
# Parts and their records
# --------------------------------------------------------------------------------------------------


def code_version(results: str | None = None, checkout: str | None = None) -> dict:
    """The commit of the r2diff checkout that runs (default: this package's), and whether tracked files other than
    those under `results` differ from it: a suite writes its records into a results directory that may be tracked,
    and those changes say nothing about the code."""
    here = checkout or os.path.dirname(os.path.abspath(__file__))

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", "-C", here, *args], capture_output=True, text=True, timeout=30).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    outside_results = []
    top = git("rev-parse", "--show-toplevel")
    if results and top:
        relative = os.path.relpath(os.path.realpath(results), os.path.realpath(top))
        if relative != "." and not relative.startswith(os.pardir):
            outside_results = ["--", ":(top)", f":(top,exclude){relative}"]
    return {"commit": git("rev-parse", "HEAD") or None,
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no", *outside_results))}


def _round(value, digits: int = 5):
    return float(f"{value:.{digits}g}") if isinstance(value, float) and math.isfinite(value) else value


def compact_results(doc: dict) -> dict:
    """An eval results document with its per-episode records as columns of rounded values (a few KB per method
    and 100 starts instead of ~35); the summaries stay exact. expand_results gives the records back."""
    if "methods" not in doc or not all("records" in m for m in doc["methods"].values()):
        return doc
    methods = {}
    for name, method in doc["methods"].items():
        records = method["records"]
        keys = sorted({k for r in records for k in r})
        columns = {k: [_round(r.get(k)) for r in records] for k in keys}
        methods[name] = {**{k: v for k, v in method.items() if k != "records"}, "columns": columns}
    return {**doc, "methods": methods, "compact": True}


def expand_results(doc: dict) -> dict:
    if not doc.get("compact"):
        return doc
    methods = {}
    for name, method in doc["methods"].items():
        columns = method["columns"]
        count = len(next(iter(columns.values()), []))
        records = [{k: v[i] for k, v in columns.items() if v[i] is not None or k == "retrieved"} for i in range(count)]
        methods[name] = {**{k: v for k, v in method.items() if k != "columns"}, "records": records}
    return {**{k: v for k, v in doc.items() if k != "compact"}, "methods": methods}


def training_summary(run_dir: str) -> dict:
    """Iterations, minutes of one core (and the clock they were read from) and whether the run reached its
    plateau: the validation loss (logged at every checkpoint) fell by less than PLATEAU_DROP over the last
    PLATEAU_SHARE of the run."""
    path = os.path.join(run_dir, LOG_CSV)
    if not os.path.isfile(path):
        return {}
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    last = rows[-1]
    # Minutes of one core: a segment's CPU seconds where it logs them (the baselines), its wall seconds otherwise.
    logs_cpu = [bool(r.get("cpu_s")) for r in rows if r.get("elapsed_s")]
    out = {"iterations": int(last["iteration"]), "minutes": round(logged_seconds(rows, "cpu_s") / 60, 2),
           "clock": "cpu" if all(logs_cpu) else "cpu and wall" if any(logs_cpu) else "wall"}
    val = [(int(r["iteration"]), float(r["val_loss"])) for r in rows if r.get("val_loss")]
    out["plateau"] = None  # unknown: fewer than two validation losses
    if len(val) >= 2:
        end_it, end_loss = val[-1]
        mark = (1 - PLATEAU_SHARE) * end_it
        before = min(val, key=lambda p: abs(p[0] - mark))
        drop = (before[1] - end_loss) / before[1] if before[1] else float("nan")
        out.update(val_loss=end_loss, val_loss_at=before[0], val_loss_then=before[1], val_drop=_round(drop, 4),
                   plateau=bool(drop < PLATEAU_DROP))
    return out


@dataclass
class Part:
    """A piece of one task's work whose numbers are recorded together: its options decide them, `run` makes
    its result files in the task's work directory, and a record of the same options replaces running it."""

    name: str
    options: dict
    run: Callable[[], list[str]]  # -> the names of its result files in the task directory


def record_path(opts: SuiteOptions, task: str, part: str) -> str:
    return os.path.join(opts.results, "runs", task, f"{part}.json")


def restore_part(opts: SuiteOptions, task: str, part: Part, task_dir: str) -> bool:
    """Write a finished part's recorded files into the task directory (where a file there differs, the record
    wins: it may come from a later run of the part, e.g. on another machine); False when no record of the same
    options exists."""
    try:
        with open(record_path(opts, task, part.name)) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return False
    if record.get("options") != part.options:
        return False
    from r2diff.evaluation.harness import write_json_atomic

    for name, doc in record["files"].items():
        path = os.path.join(task_dir, name)
        os.makedirs(os.path.dirname(path), exist_ok=True)  # a sweep model's choices lie in a folder of their own
        # Compared as recorded (records round the per-episode values), so the run's own full-precision files stay.
        if not os.path.isfile(path) or _recorded_form(path) != doc:
            write_json_atomic(path, expand_results(doc))
    return True


def _recorded_form(path: str):
    """The file as a record holds it; None for a file cut short by a kill (the record replaces it)."""
    try:
        with open(path) as f:
            return json.loads(json.dumps(compact_results(json.load(f))))
    except ValueError:
        return None


def write_part_record(opts: SuiteOptions, task: str, part: Part, task_dir: str, files: list[str],
                      dataset: str | None = None) -> None:
    docs = {}
    for name in files:
        with open(os.path.join(task_dir, name)) as f:
            docs[name] = compact_results(json.load(f))
    path = record_path(opts, task, part.name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    # `dataset`: its episodes_digest, so that a machine collecting it again can tell whether it measures the same.
    record = {"task": task, "part": part.name, "options": part.options, **code_version(opts.results),
              **({"dataset": dataset} if dataset else {}), "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), "files": docs}
    with open(f"{path}.tmp", "w") as f:  # one line of compact JSON: records are written once, read by machines
        json.dump(record, f, separators=(",", ":"))
        f.write("\n")
    os.replace(f"{path}.tmp", path)


class TaskRun:
    """One task's parts and the stages they share: the dataset and the two diffusion models are made once,
    by whichever part needs them first (a part restored from its record needs neither)."""

    def __init__(self, task: str, opts: SuiteOptions, command_line: CommandLine):
        self.task, self.opts = task, opts
        self.dir = os.path.join(opts.out, task)
        os.makedirs(self.dir, exist_ok=True)
        self.stage = Stage(self.dir, command_line)
        self.data = os.path.join(opts.data_dir, f"{task}.h5")
        self._models: dict[str, str] = {}
        self._digest: str | None = None  # the dataset's, once it is checked against the records
        self._choices: list[str] = []

    def path(self, name: str) -> str:
        return os.path.join(self.dir, name)

    def dataset(self) -> str:
        opts = self.opts
        collected = opts.train_episodes + opts.val_episodes
        if not dataset_ready(self.data, collected, opts.test_episodes):
            if os.path.isfile(self.data):
                raise RuntimeError(f"{self.data} holds fewer than {collected}/{opts.test_episodes} train/test episodes; "
                                   "collect it again or lower --train-episodes/--val-episodes/--test-episodes")
            self.stage("collect", "collect", task=self.task, out=self.data, train=collected, test=opts.test_episodes,
                       workers=opts.collect_workers, no_progress=True, resume=os.path.exists(self.data + ".partial"))
        if self._digest is None:
            from r2diff.data.storage import episodes_digest

            digest = episodes_digest(self.data)
            problem = recorded_dataset_problem(opts, self.task, self.data, digest)
            if problem:
                raise RuntimeError(f"{problem}; parts run on it would not be comparable with the recorded ones: bring "
                                   "back that dataset, or move the task's records away to measure the task anew")
            self._digest = digest
        return self.data

    def dataset_digest(self) -> str | None:
        """The episodes_digest of the dataset the parts of this run used (None: none did)."""
        return self._digest

    def train_diffusion(self, name: str, schedule: str, episodes: int | None = None, variant: dict | None = None) -> str:
        """Train (resumably) and export one diffusion model, with a schedule variant's options; returns its model file."""
        data = self.dataset()
        run_dir = self.path(name)
        # The user's --train-flags come after the suite's options, then the variant's and the lowering of beta_0:
        # tasks whose demonstrations nearly repeat need a lower one to reach their tuned alpha_bar_N (train reports
        # the lowering and the model file records it).
        tail = self.stage.command_line("train", **(variant or {}), lower_beta0=schedule == "tuned", resume=resumes(run_dir))
        self.stage(f"train-{name}", "train", *self.opts.train_flags, *tail[1:],
                   **train_options(data, run_dir, schedule, self.opts, episodes))
        model = self.path(f"{name}.safetensors")
        export_if_stale(self.stage, run_dir, data, model)
        return model

    def models(self, *names: str) -> dict[str, str]:
        """R2-Diff ("r2diff") and Basic diffusion ("basic"), or those of `names`, each trained when first asked for,
        with the choices made on validation written into R2-Diff's file. A part that needs one model alone (the n
        sweep) does not train the other: on a machine without the run directory, a record restored the rest."""
        for name in names or DIFFUSION_MODELS:
            if name not in self._models:
                model = self.train_diffusion(name, DIFFUSION_MODELS[name])
                if name == "r2diff":
                    self._choices = self.choose_on_validation(name, model)
                self._models[name] = model
                self._compare_with_record(name, model)
        return {name: self._models[name] for name in names or DIFFUSION_MODELS}

    def _compare_with_record(self, name: str, model: str) -> None:
        """Say so in the log where a diffusion model trained here differs from the one the task's diffusion record
        measured (a sweep on another machine trains it again); the n sweep's table marks its rows then."""
        from r2diff.evaluation.harness import model_digests

        try:
            with open(record_path(self.opts, self.task, "diffusion")) as f:
                record = json.load(f)
        except (OSError, ValueError):
            return
        key = {"r2diff": "model", "basic": "basic_model"}[name]
        recorded = record["files"].get("eval.json", {}).get("model_digests", {}).get(key)
        if record.get("options") != diffusion_options(self.opts) or recorded is None:
            return
        now = model_digests({key: model})[key]
        if now != recorded:
            with Stage.lock:
                print(f"[suite] {self.task}: {model}, trained again, is not the model its diffusion record measured "
                      f"(sha256 {now[:12]}, recorded {recorded[:12]}): parts run with it measure another model",
                      file=sys.stderr, flush=True)

    def choose_on_validation(self, name: str, model: str) -> list[str]:
        """The suite's choices on the validation episodes (K', then n, then the retrieval rule) for the R2-Diff run
        `name`, written into its model file `model`; returns the files they leave, relative to the task directory.
        The main run's lie in the task directory, a sweep model's in a folder of its own: each R2-Diff model of a
        sweep is chosen for by the same rules as the main one, so a sweep varies only what it names."""
        own = choices_folder(name)
        folder = self.path(own) if own else self.dir
        os.makedirs(folder, exist_ok=True)
        stage = Stage(folder, self.stage.command_line, label=self.task) if own else self.stage
        run_dir, opts = self.path(name), self.opts
        if opts.choose_correction:
            choose_correction_terms(stage, run_dir, folder, self.data, model, opts)
        if opts.choose_n:
            choose_refine_step(stage, run_dir, folder, self.data, model, opts)
        if opts.choose_retrieval:
            choose_retrieval_rule(stage, run_dir, folder, self.data, model, opts)
        made = [n for n in ("choose-correction.json", "choose-correction-sweep.json", "choose-n.json", "choose-retrieval.json")
                if os.path.isfile(os.path.join(folder, n))]
        made += sorted(n for n in os.listdir(folder) if n.startswith(("validate-n-", "validate-retrieval-")) and n.endswith(".json"))
        return [os.path.relpath(os.path.join(folder, n), self.dir) for n in made]

    def eval(self, name: str, out: str, models: dict[str, str], methods: list[str], **options) -> str:
        """`r2diff eval` of `methods` with `models` (eval's options by dest: model, basic_model, a baseline's run_key)
        on the suite's test starts (all of them when eval_episodes is 0), into the task's `out`."""
        count, path = self.opts.eval_episodes, self.path(out)
        # eval resumes a results file of the same settings and refuses one of other models: the results of a model
        # file exported again since (a choice on validation changed it) or of a baseline trained further (a part
        # run again under more iterations) are evaluated anew.
        if os.path.isfile(path) and made_with_other_models(path, models):
            os.remove(path)
        self.stage(name, "eval", **models, data=self.dataset(), methods=",".join(methods), episodes=count or None,
                   out=path, **options, no_progress=True)
        return out

    # The parts -----------------------------------------------------------------------------------------

    def diffusion(self) -> list[str]:
        """R2-Diff, Basic diffusion and the retrievals on the test starts, DDIM, the MSE mean, denoise-check."""
        opts, models = self.opts, self.models()
        r2diff = {"model": models["r2diff"]}
        files = [self.eval("eval", "eval.json", {**r2diff, "basic_model": models["basic"]}, MAIN_METHODS,
                           overlays=os.path.join(opts.results, "overlays"), overlay_count=opts.overlay_count)]
        if opts.ddim_steps:
            files.append(self.eval(f"eval-ddim-{opts.ddim_steps}", f"ddim-{opts.ddim_steps}.json", r2diff, ["r2diff-ret"],
                                   sampler="ddim", ddim_steps=opts.ddim_steps))
        if opts.retrieval_mean:
            # A results file of its own: the main evaluation stays valid without it.
            files.append(self.eval("eval-retrieval-mean", "retrieval-mean.json", r2diff, ["mse-mean", "mse-mean-refine"],
                                   neighbours=RETRIEVAL_MEAN_NEIGHBOURS))
        check = self.path("denoise-check.json")
        if is_stale(check, models["r2diff"]):
            split = "validation" if opts.val_episodes else "test"
            self.stage("denoise-check", "denoise-check", model=models["r2diff"], data=self.data, split=split, out=check)
        files.append("denoise-check.json")
        with open(self.path("alpha-bar.json"), "w") as f:
            # alpha_bar_N of the dataset by neighbour rank and of each model file's schedule: the report needs both
            # and a record holds neither the dataset nor the model files.
            from r2diff.evaluation.report import alpha_bar_of
            from r2diff.model.model_file import alpha_bar_N

            json.dump({"by_rank": alpha_bar_of(self.data, opts.train_episodes),
                       "models": {name: alpha_bar_N(path) for name, path in models.items()}}, f, indent=1)
        with open(self.path("training.json"), "w") as f:
            json.dump({name: training_summary(self.path(name)) for name in models}, f, indent=1)
        return files + ["alpha-bar.json", "training.json", *self._choices]

    def basic_same_start(self) -> list[str]:
        """Basic diffusion refining R2-Diff's start on the test starts: the paper's Basic diffusion (ret)."""
        models = self.models()
        return [self.eval("eval-basic-same-start", "basic-same-start.json",
                          {"model": models["r2diff"], "basic_model": models["basic"]}, ["basic-same-start"])]

    def baseline(self, kind: str) -> list[str]:
        """One learned baseline trained on the same demonstrations and evaluated on the same test starts."""
        from r2diff.evaluation.methods import run_key

        run_dir = self.path(kind)
        self.train_baseline(f"train-{kind}", kind, run_dir, self.opts.train_episodes)
        with open(self.path(f"training-{kind}.json"), "w") as f:
            json.dump({kind: training_summary(run_dir)}, f, indent=1)
        return [self.eval(f"eval-{kind}", f"eval-{kind}.json", {run_key(kind): run_dir}, [kind]), f"training-{kind}.json"]

    def train_baseline(self, name: str, kind: str, run_dir: str, episodes: int) -> None:
        """`r2diff baseline KIND` on the first `episodes`, with the user's --baseline-flags of KIND."""
        self.stage(name, "baseline", *self.opts.baseline_flags.get(kind, ()),
                   **baseline_options(kind, self.dataset(), run_dir, self.opts, episodes))

    def sweep_n(self) -> list[str]:
        model = self.models("r2diff")["r2diff"]
        from r2diff.model.export import load_model_file

        steps = load_model_file(model).schedule.steps
        return [self.eval(f"sweep-n-{n}", f"sweep-n-{n}.json", {"model": model}, ["r2diff-ret"], start_step=n)
                for n in sorted({0, *start_step_candidates(steps)})]

    def sweep_schedule(self) -> list[str]:
        from r2diff.model.model_file import alpha_bar_N

        files, alpha = [], {}
        for name, variant, _ in SCHEDULE_VARIANTS:
            if name in self.opts.schedule_variants:
                model = self.train_diffusion(f"r2diff-{name}", "tuned", variant=variant)
                files += self.choose_on_validation(f"r2diff-{name}", model)
                alpha[f"r2diff-{name}"] = alpha_bar_N(model)
                files.append(self.eval(f"sweep-{name}", f"sweep-{name}.json", {"model": model}, ["r2diff-ret"]))
        with open(self.path(SWEEP_ALPHA_BAR), "w") as f:  # the report's alpha_bar_N of each variant
            json.dump({"models": alpha}, f, indent=1)
        return files + [SWEEP_ALPHA_BAR]

    def demonstrations(self, episodes: int) -> list[str]:
        """R2-Diff (ret), Basic diffusion (rand) and the chosen baseline trained on the first E demonstrations,
        evaluated on the same test starts as the full runs."""
        r2diff = self.train_diffusion(f"r2diff-E{episodes}", "tuned", episodes)
        choices = self.choose_on_validation(f"r2diff-E{episodes}", r2diff)
        basic = self.train_diffusion(f"basic-E{episodes}", "linear", episodes)
        files = choices + [self.eval(f"eval-E{episodes}", f"demonstrations-{episodes}.json", {"model": r2diff, "basic_model": basic},
                           ["r2diff-ret", "basic-rand"])]
        kind = self.opts.demonstration_baseline
        if kind:
            from r2diff.evaluation.methods import run_key

            run_dir = self.path(f"{kind}-E{episodes}")
            self.train_baseline(f"train-{kind}-E{episodes}", kind, run_dir, episodes)
            files.append(self.eval(f"eval-{kind}-E{episodes}", f"demonstrations-{episodes}-{kind}.json",
                                   {run_key(kind): run_dir}, [kind]))
        with open(self.path(f"training-E{episodes}.json"), "w") as f:
            json.dump({name: training_summary(self.path(f"{name}-E{episodes}")) for name in ("r2diff", "basic", *([kind] if kind else []))},
                      f, indent=1)
        return files + [f"training-E{episodes}.json"]


def run_parts(run: TaskRun, parts: list[Part], lock: threading.Lock, report_only: bool = False) -> None:
    """Each part of one phase of a task: restored from its record, or run and recorded. Parts of one task never run
    at once (they share its dataset and run directories); a lock file keeps two suites apart."""
    with lock, open(os.path.join(run.dir, ".lock"), "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{run.dir} is in use by another r2diff suite")
        for part in parts:
            if restore_part(run.opts, run.task, part, run.dir):
                with Stage.lock:
                    print(f"[suite] {run.task}: {part.name} finished earlier, taken from {record_path(run.opts, run.task, part.name)}",
                          flush=True)
            elif not report_only:
                files = part.run()
                write_part_record(run.opts, run.task, part, run.dir, files, run.dataset_digest())
                with Stage.lock:
                    print(f"[suite] {run.task}: {part.name} done", flush=True)


def run_suite(opts: SuiteOptions, command: str, command_line: CommandLine, report: str = "suite",
              report_only: bool = False) -> None:
    """Every part of every task, phase by phase (resumed from the records), then the report; `command` is the suite
    command the tables name, `command_line` builds its stages' commands. With report_only, the tables come from the
    records of these options alone, restored into an empty directory: files in the run directory that no such record
    holds (a part run under other options, or not finished) stay out of them."""
    if report_only:
        import dataclasses
        import tempfile

        with tempfile.TemporaryDirectory(prefix="r2diff-report-") as view:
            _run_suite(dataclasses.replace(opts, out=view), command, command_line, report, report_only=True)
    else:
        _run_suite(opts, command, command_line, report, report_only=False)


def _run_suite(opts: SuiteOptions, command: str, command_line: CommandLine, report: str, report_only: bool) -> None:
    os.makedirs(opts.out, exist_ok=True)
    with open(os.path.join(opts.out, "suite.json"), "w") as f:
        json.dump({"command": command, "options": opts.__dict__}, f, indent=1, default=list)
    runs = {task: TaskRun(task, opts, command_line) for task in opts.tasks}
    locks = {task: threading.Lock() for task in opts.tasks}
    phases = [(task, parts) for phase in zip(*(task_parts(runs[t]) for t in opts.tasks)) for task, parts in zip(opts.tasks, phase)]
    failures = {}
    # Phase by phase over all tasks (a later phase of a task waits for its earlier ones through the task's lock).
    with ThreadPoolExecutor(max_workers=1 if report_only else opts.jobs) as pool:
        futures = [(task, pool.submit(run_parts, runs[task], parts, locks[task], report_only))
                   for task, parts in phases if parts]
        for task, future in futures:
            try:
                future.result()
            except Exception as err:  # one task's failure must not lose the others' results
                failures.setdefault(task, str(err))
                print(f"[suite] {task}: FAILED: {err}", file=sys.stderr, flush=True)
    if report == "comparison":
        from r2diff.evaluation.comparison import write_comparison_report

        write_comparison_report(opts, command)
    else:
        from r2diff.evaluation.report import write_report

        write_report(opts, command)
    for task in () if report_only else opts.ship:
        model = os.path.join(opts.out, task, "r2diff.safetensors")
        if task in failures or not os.path.isfile(model):
            print(f"[suite] not shipping {task}: no finished model", file=sys.stderr)
            continue
        os.makedirs(opts.ship_dir, exist_ok=True)
        shutil.copyfile(model, os.path.join(opts.ship_dir, f"{task}.safetensors"))
        print(f"[suite] shipped {model} -> {os.path.join(opts.ship_dir, f'{task}.safetensors')}")
    if failures:
        raise SystemExit(f"suite: {len(failures)} task(s) failed: {', '.join(failures)} (rerun the same command to resume)")

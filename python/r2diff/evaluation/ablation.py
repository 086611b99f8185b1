"""A recipe ablation: its rows run (`r2diff ablation --run`), and its table and chart from their denoise-check and
eval results (`r2diff ablation`).

A manifest (JSON) lists one row per (task, recipe): the commands that made it, its `r2diff denoise-check`
result on the validation episodes (what recipes are chosen on) and its `r2diff eval` result on the test
starts (what is reported). Paths are relative to the manifest's folder. A row's recipe is the cpu default's
training with some flags added (REFINEMENT_RECIPES); each of its four stages (train, export, check, eval) is
skipped when its output exists, and training resumes from its checkpoint, so a run continues where it stopped.
"""

from __future__ import annotations

import json
import os
import shlex
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

from r2diff.evaluation.harness import write_json_atomic
from r2diff.evaluation.report import success_chart
from r2diff.evaluation.suite import CommandLine, Stage, resumes

SUCCESS_COLUMNS = [("r2diff-ret", "R2-Diff (ret)"), ("ste", "STE"), ("mse", "MSE"), ("cheat", "Cheat"),
                   ("cheat-refine", "Cheat + ref.")]


def _mm(metres: float) -> str:
    return f"{1000 * metres:.1f}"


def _band(check: dict, lo: int) -> dict:
    return next(b for b in check["bands"] if b["steps"][0] == lo)


def table(manifest: dict, root: str) -> tuple[list[str], dict]:
    """Markdown lines of the ablation and the eval results keyed by row label (for the chart)."""
    head = ["task", "recipe", "retrieved -> refined, mm", "round trip from N/2: error, roughness (demo), mm",
            "x0 error n 251-500 (other image)", *(label for _, label in SUCCESS_COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    evals = {}
    for row in manifest["rows"]:
        with open(os.path.join(root, row["check"])) as f:
            check = json.load(f)
        with open(os.path.join(root, row["eval"])) as f:
            ev = json.load(f)
        ret, trip, band = check["retrieval"], check["round_trips"][-1], _band(check, check["steps"] // 4 + 1)
        success = [f"{100 * ev['methods'][m]['success_rate']:.0f}" if m in ev["methods"] else "-" for m, _ in SUCCESS_COLUMNS]
        lines.append("| " + " | ".join([
            row["task"], row["recipe"],
            f"{_mm(ret['retrieved']['position_error_m'])} -> {_mm(ret['refined']['position_error_m'])}",
            f"{_mm(trip['position_error_m'])}, {1000 * trip['roughness_m']:.2f} ({1000 * check['truth_roughness_m']:.2f})",
            f"{band['x0_abs_error']:.4f} ({band['x0_abs_error_other_image']:.4f})", *success]) + " |")
        evals[f"{row['task'].replace('-v3', '')}: {row.get('short', row['recipe'])}"] = ev
    return lines, evals


ROW_FIELDS = ("task", "recipe", "train", "check", "eval")


def add_row(manifest_path: str, row: dict) -> None:
    """Put a row into the manifest after its task's last row, replacing one with the same check file (a row
    re-run), so that a script can record each row as it finishes."""
    missing = [key for key in ROW_FIELDS if key not in row]
    if missing:
        raise ValueError(f"the row to add lacks {', '.join(missing)}")
    root = os.path.dirname(os.path.abspath(manifest_path))
    absent = [row[key] for key in ("check", "eval") if not os.path.isfile(os.path.join(root, row[key]))]
    if absent:  # a row whose step failed: the manifest keeps only rows it can show
        raise ValueError(f"the row's results {', '.join(absent)} do not exist in {root}; nothing was added")
    with open(manifest_path) as f:
        manifest = json.load(f)
    rows = [r for r in manifest["rows"] if r["check"] != row["check"]]
    last = max((i for i, r in enumerate(rows) if r["task"] == row["task"]), default=len(rows) - 1)
    manifest["rows"] = rows[: last + 1] + [row] + rows[last + 1 :]
    write_json_atomic(manifest_path, manifest)


def write(manifest_path: str, out: str, chart: str | None) -> None:
    with open(manifest_path) as f:
        manifest = json.load(f)
    root = os.path.dirname(os.path.abspath(manifest_path))
    lines, evals = table(manifest, root)
    text = [f"# {manifest['title']}", "", *manifest.get("intro", []), "", *lines, ""]
    if chart:
        success_chart(evals, SUCCESS_COLUMNS, chart, manifest["title"])
        text += [f"![success per recipe]({os.path.relpath(chart, os.path.dirname(os.path.abspath(out)))})", ""]
    text += ["## Commands", "", "```bash", *(f"# {r['task']}, {r['recipe']}\n{r['train']}" for r in manifest["rows"]), "```", "",
             *manifest.get("notes", [])]
    with open(out, "w") as f:
        f.write("\n".join(text).rstrip() + "\n")


@dataclass(frozen=True)
class Recipe:
    """A row's recipe: the `r2diff train` options (by dest) it adds to the cpu default's training; or, with `base`,
    another recipe's trained run exported with the `r2diff export` options `export` (no training of its own)."""

    name: str
    train: dict = field(default_factory=dict)
    base: str | None = None
    export: dict = field(default_factory=dict)


# The refinement levers of docs/results/refinement, each alone on top of the cpu default, in the order they run.
REFINEMENT_RECIPES = (
    Recipe("default"),  # the cpu default itself: the reference row of a new dataset
    Recipe("conv5", {"motion_conv_kernel": 5}),
    Recipe("sample", {"prediction_type": "sample"}),
    Recipe("seed1", {"seed": 1}),  # the default from other weights, batch order and noise: the rows' noise floor
    Recipe("spectrum", {"noise_spectrum": "neighbours"}),  # noise per DCT term as the neighbour differences spread
    Recipe("spectrum30", {"noise_spectrum": "neighbours", "spectrum_floor": 0.3}),  # every term keeps >= 30 %
    Recipe("basis12", {"motion_basis": 12}),  # half the DCT terms: the fast ones, where roughness lives, are gone
    Recipe("bspline24", {"motion_basis_kind": "bspline"}),  # 24 cubic B-splines for the 24 DCT terms: no ringing
    Recipe("bspline12", {"motion_basis": 12, "motion_basis_kind": "bspline"}),
    Recipe("mid", {"preset": "mid"}),  # d 64 x 4 layers (the later --preset wins), 2x the cost per iteration
    Recipe("v", {"prediction_type": "v_prediction"}),
    Recipe("snr5", {"snr_gamma": 5.0}),
    Recipe("l2", {"loss": "l2"}),
    # Keep the first K DCT terms of each refinement's correction to the retrieved motion.
    Recipe("correct4", base="default", export={"correction_terms": 4}),
    Recipe("correct6", base="default", export={"correction_terms": 6}),
)
RECIPES = {recipe.name: recipe for recipe in REFINEMENT_RECIPES}


def trained_recipe(recipe: Recipe) -> Recipe:
    """The recipe whose run a row exports: its own, or its base's for a derived row."""
    return RECIPES[recipe.base] if recipe.base else recipe

DEFAULT_RECIPE_TEXT = "basis 24 + centred (the cpu default)"
NEW_MANIFEST = {"title": "Refinement levers on top of the cpu default", "rows": []}


@dataclass
class AblationRun:
    manifest: str  # results go beside it
    out: str  # its README
    chart: str | None
    tasks: tuple[str, ...]
    recipes: tuple[Recipe, ...]
    data_dir: str = "data"
    run_dir: str = "runs/ablation"
    iterations: int = 3600  # the rows' budget; smaller only to try a run
    episodes: int = 100  # validation episodes and test starts
    jobs: int = 2  # rows at once, one torch thread each


@dataclass(frozen=True)
class RowPaths:
    data: str  # the task's dataset
    run_dir: str  # the trained recipe's run (the base's, for a derived row)
    model: str
    check: str
    eval: str


def row_paths(run: AblationRun, task: str, recipe: Recipe) -> RowPaths:
    results = os.path.dirname(run.manifest)
    return RowPaths(os.path.join(run.data_dir, f"{task}.h5"),
                    os.path.join(run.run_dir, f"{task}-{trained_recipe(recipe).name}"),
                    os.path.join(run.run_dir, "models", f"{task}-{recipe.name}.safetensors"),
                    os.path.join(results, f"{task}-{recipe.name}-check.json"),
                    os.path.join(results, f"{task}-{recipe.name}-eval.json"))


def recipe_flags(command_line: CommandLine, recipe: Recipe) -> tuple[list[str], list[str]]:
    """The flags a recipe adds to `r2diff train` (its base's, for a derived row) and to `r2diff export`."""
    return command_line("train", **trained_recipe(recipe).train)[1:], command_line("export", **recipe.export)[1:]


def row_commands(run: AblationRun, task: str, recipe: Recipe, command_line: CommandLine) -> dict[str, list[str]]:
    """The four `r2diff` commands of one row, as the manifest records them (progress and resume flags aside); the
    recipe's flags come last, so that they win over the default's (--preset)."""
    at = row_paths(run, task, recipe)
    train_flags, export_flags = recipe_flags(command_line, recipe)
    return {
        # lr as the committed rows write it.
        "train": command_line("train", *train_flags, data=at.data, preset="cpu", schedule="tuned", lower_beta0=True,
                              lr="1e-3", lr_schedule="cosine", iterations=run.iterations, threads=1, limit_episodes=400,
                              val_episodes=100, checkpoint_every=100, out=at.run_dir),
        "export": command_line("export", *export_flags, run_dir=at.run_dir, data=at.data, out=at.model),
        "check": command_line("denoise-check", model=at.model, data=at.data, episodes=run.episodes, out=at.check),
        "eval": command_line("eval", model=at.model, data=at.data, methods="r2diff-ret,ste,mse,cheat,cheat-refine",
                             episodes=run.episodes, threads=1, out=at.eval),
    }


def row_entry(run: AblationRun, task: str, recipe: Recipe, schema: int, command_line: CommandLine) -> dict:
    """The manifest row of a finished (task, recipe); a row on data of another schema than 1 says so (it is read
    only against rows on the same data)."""
    commands = row_commands(run, task, recipe, command_line)
    train_flags, export_flags = recipe_flags(command_line, recipe)
    flags = " ".join(train_flags) + (f" exported with {' '.join(export_flags)}" if export_flags else "")
    text, short = DEFAULT_RECIPE_TEXT + (f" {flags.lstrip()}" if flags else ""), recipe.name
    if schema != 1:
        text, short = f"schema-{schema} data: {text}", f"{recipe.name} (schema {schema})"
    lines = ["# r2diff ablation --run runs these four:", *(f"r2diff {shlex.join(commands[k])}" for k in commands)]
    at = row_paths(run, task, recipe)
    return {"task": task, "recipe": text, "short": short, "train": "\n".join(lines),
            "check": os.path.basename(at.check), "eval": os.path.basename(at.eval)}


def run_row(run: AblationRun, task: str, recipe: Recipe, stage: Stage, lock: threading.Lock) -> None:
    """One row's stages, each skipped when its output exists; then the row goes into the manifest and the table is
    rewritten (one writer at a time)."""
    import h5py

    commands, at = row_commands(run, task, recipe, stage.command_line), row_paths(run, task, recipe)
    name = f"{task}-{recipe.name}"

    def run_stage(step: str, **more) -> None:
        """The row's command of `step` as recorded, then `more` options (progress, resume) by dest."""
        stage(f"{name}-{step}", *commands[step], *stage.command_line(commands[step][0], **more)[1:])

    if not os.path.isfile(at.model):
        run_stage("train", no_progress=True, resume=resumes(at.run_dir))
        run_stage("export")
    if not os.path.isfile(at.check):
        run_stage("check")
    if not os.path.isfile(at.eval):
        run_stage("eval", no_progress=True)
    with h5py.File(at.data, "r") as f:
        schema = int(f.attrs["schema_version"])
    with lock:
        add_row(run.manifest, row_entry(run, task, recipe, schema, stage.command_line))
        write(run.manifest, run.out, run.chart)


def run_ablation(run: AblationRun, command_line: CommandLine) -> None:
    """Every (task, recipe) row, JOBS at once: the trained recipes first, then the rows that export one of them;
    `command_line` builds their commands."""
    missing = [task for task in run.tasks if not os.path.isfile(os.path.join(run.data_dir, f"{task}.h5"))]
    if missing:
        raise FileNotFoundError(f"no dataset {', '.join(os.path.join(run.data_dir, f'{t}.h5') for t in missing)} "
                                f"(r2diff collect --task TASK --out {run.data_dir}/TASK.h5 --train 500 --test 100)")
    os.makedirs(run.run_dir, exist_ok=True)
    os.makedirs(os.path.dirname(os.path.abspath(run.manifest)), exist_ok=True)
    if not os.path.isfile(run.manifest):
        write_json_atomic(run.manifest, NEW_MANIFEST)
    stage, lock = Stage(run.run_dir, command_line), threading.Lock()
    for phase in ([r for r in run.recipes if r.base is None], [r for r in run.recipes if r.base]):
        with ThreadPoolExecutor(max_workers=run.jobs) as pool:
            for future in [pool.submit(run_row, run, task, recipe, stage, lock) for task in run.tasks for recipe in phase]:
                future.result()

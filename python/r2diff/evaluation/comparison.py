"""The paper's comparison as a report (`r2diff suite --report comparison`): its tables with every method's success on
every task, the task average with its binomial standard error beside the paper's RLBench average, the training
budgets each learned method ran under, the demonstration sweep and the targets, as README.md, results.json and one
chart per table. Every sentence that states a result is written from the numbers it states."""

from __future__ import annotations

import json
import math
import os

import numpy as np

from r2diff.evaluation.harness import read_json
from r2diff.evaluation.protocol import (COMPARISON_TARGETS, DEMONSTRATION_TARGET, DIFFUSION_MODELS, RETRIEVAL_CANDIDATES,
                                        RETRIEVAL_RULE, SCHEDULE_VARIANTS, choices_folder, target_met, target_name)

# The paper's averages over its sixteen RLBench tasks (Tables 1-4 of seed/r2-diff-paper.tex).
PAPER_AVERAGE = {"rt1": 20.5, "vinn": 18.7, "dmo-ebm": 56.6, "dp": 46.0, "r2diff-ret": 62.9, "basic-rand": 54.4,
                 "basic-ret": 52.2, "basic-same-start": 52.2, "r2diff-rand": 21.6, "cheat": 60.6, "ste": 58.5, "mse": 58.2,
                 "cheat-refine": 70.4}
LABELS = {
    "rt1": "RT1", "vinn": "VINN", "dmo-ebm": "DMO-EBM", "dp": "Diffusion-Policy-style", "r2diff-ret": "R2-Diff (ret)",
    "basic-rand": "Basic diffusion (rand)", "basic-ret": "Basic diffusion (ret), its own start",
    "basic-same-start": "Basic diffusion (ret), R2-Diff's start", "r2diff-rand": "R2-Diff (rand)",
    "r2diff-start": "R2-Diff's start (unrefined)", "ste": "Retrieval only (STE)", "mse": "Retrieval only (MSE)",
    "cheat": "Cheat retrieval", "cheat-refine": "Cheat + R2-Diff refinement", "replay": "Ground-truth replay (ceiling)",
    "r2diff-ret-ddim": "R2-Diff (ret), DDIM",
}
# The tables, in the paper's layout: (title, file stem, methods).
TABLES = (
    ("Table 1: the five methods", "table1", ("rt1", "vinn", "dmo-ebm", "dp", "r2diff-ret")),
    ("Table 2: diffusion from noise and from a retrieved motion, the same denoiser architecture", "table2",
     ("basic-rand", "basic-ret", "basic-same-start", "r2diff-rand", "r2diff-ret")),
    ("Retrieval executed as retrieved, and refinement of the oracle's retrieval", "retrieval",
     ("cheat", "ste", "mse", "r2diff-start", "cheat-refine")),
)
# What a reader needs to read a table: (the methods it must hold for the note to apply, the note).
TABLE_NOTES = {"table2": (("basic-ret", "basic-same-start"),
                          "Basic diffusion (ret) two ways: refining R2-Diff's start (the same retrieved motion, so it "
                          "differs from R2-Diff (ret) in the schedule alone) and refining its own model file's start; the "
                          "paper's average is beside both.")}
LEARNED = (*DIFFUSION_MODELS, "rt1", "vinn", "dmo-ebm", "dp")  # the trained models of a task
BASELINES = ("rt1", "vinn", "dmo-ebm", "dp")
DEMONSTRATION_METHODS = ("r2diff-ret", "basic-rand")


def _counts(result: dict) -> dict:
    return {"episodes": result["episodes"], "successes": result["successes"], "success_rate": result["success_rate"]}


def task_results(opts, task: str) -> dict:
    """method -> {episodes, successes, success_rate, ...} of one task's finished evaluations."""
    folder = os.path.join(opts.out, task)
    out = {}
    if main := read_json(os.path.join(folder, "eval.json")):
        for method, r in main["methods"].items():
            out[method] = {**_counts(r), "latency_ms_median": r["latency_ms_median"]}
    if opts.ddim_steps and (ddim := read_json(os.path.join(folder, f"ddim-{opts.ddim_steps}.json"))):
        r = ddim["methods"]["r2diff-ret"]
        out["r2diff-ret-ddim"] = {**_counts(r), "latency_ms_median": r["latency_ms_median"], "steps": opts.ddim_steps}
    from r2diff.evaluation.report import EXTRA_RESULTS

    for name, _ in EXTRA_RESULTS:  # the baselines' results, the MSE mean's, Basic diffusion from R2-Diff's start
        if result := read_json(os.path.join(folder, name)):
            for method, r in result["methods"].items():
                out[method] = {**_counts(r), "latency_ms_median": r["latency_ms_median"]}
    return out


def training_results(opts, task: str) -> dict:
    """model -> {iterations, minutes, plateau, ...} of one task's trained models."""
    folder = os.path.join(opts.out, task)
    out = dict(read_json(os.path.join(folder, "training.json")) or {})
    for kind in BASELINES:
        out.update(read_json(os.path.join(folder, f"training-{kind}.json")) or {})
    return out


def choices(opts, task: str, model: str = "r2diff") -> dict:
    """What the suite chose for one of a task's R2-Diff files on validation (the main one, or a sweep's `model`):
    K', n and the retrieval rule, each with what it was chosen from (absent where the suite did not choose it)."""
    folder = os.path.join(opts.out, task, choices_folder(model))
    out = {}
    if correction := read_json(os.path.join(folder, "choose-correction.json")):
        out["correction_terms"] = correction["chosen"]
    if n := read_json(os.path.join(folder, "choose-n.json")):
        out["start_step"] = n["chosen"]
    if retrieval := read_json(os.path.join(folder, "choose-retrieval.json")):  # it records the file's K' and n as well
        out.setdefault("correction_terms", retrieval["correction_terms"])
        out.setdefault("start_step", retrieval["start_step"])
        out["retrieval"] = retrieval["chosen"]
        out["retrieval_validation"] = {rule: _counts(r) for rule, r in retrieval["validation"].items()}
    return out


def sweep_choices(opts) -> dict:
    """task -> sweep model label -> choices(): those of the schedule variants' and the demonstration sweep's R2-Diff
    files, made on validation by the main file's rules."""
    out = {}
    for task in opts.tasks:
        models = [(f"r2diff-{name}", label) for name, _, label in SCHEDULE_VARIANTS
                  if task in opts.sweep_schedule_tasks and name in opts.schedule_variants]
        models += [(f"r2diff-E{e}", f"E = {e}") for e in opts.demonstration_sizes if task in opts.demonstration_tasks]
        if found := {label: c for model, label in models if (c := choices(opts, task, model))}:
            out[task] = found
    return out


def _choice_rows(chosen: dict, order: list[str], models: bool = False) -> list[str]:
    """The choices table: one row per task of `order` (with `models`, chosen[task] holds one row per sweep model)."""
    rows = [(task, label, c) for task in order if task in chosen
            for label, c in (chosen[task].items() if models else [(None, chosen[task])])]
    found = {rule for _, _, c in rows for rule in c.get("retrieval_validation", {})}
    # The candidates' order (that of the choice's ties), then any rule an older record holds.
    rules = [r for r in RETRIEVAL_CANDIDATES if r in found] + sorted(found - set(RETRIEVAL_CANDIDATES))
    lines = ["| task | " + ("model | " if models else "") + "K' | n | " + " | ".join(f"{rule} (validation)" for rule in rules)
             + " | retrieval |", "|" + "---|" * (4 + models + len(rules))]
    for task, label, c in rows:
        cells = [_cell(c.get("retrieval_validation", {}).get(rule)) for rule in rules]
        k = c.get("correction_terms")
        lines.append(f"| {task.replace('-v3', '')} | " + (f"{label} | " if models else "")
                     + f"{'–' if k is None else 'whole' if k == 0 else k} | {c.get('start_step', 'N/2')} | "
                     + " | ".join(cells) + f" | {c.get('retrieval', 'feature-map-mean')} |")
    return lines


def sweep_sections(opts, summary: dict) -> list[str]:
    """The paper's sweeps on their tasks (R2-Diff (ret) on the test starts): the start step n and the schedule
    variants, as the suite report writes them, with the variants' own choices on validation."""
    from r2diff.evaluation.report import Report, n_sweep_section, schedule_sweep_section, finished_evaluations

    report = Report(opts, finished_evaluations(opts)[0], [], {"sweeps": {}}, {})
    lines = n_sweep_section(report) + schedule_sweep_section(report)
    summary["sweeps"] = report.summary["sweeps"]
    if chosen := sweep_choices(opts):
        summary["sweep_choices"] = chosen
        lines += ["", "## Choices made on validation, the sweeps' models", "",
                  "Each R2-Diff file of a sweep (a schedule variant, a model of the demonstration sweep) has K', n and "
                  "the retrieval rule chosen by the main file's rules, on the validation episodes after its own training "
                  "demonstrations (for a model trained on the first E, the episodes from E on), so a sweep varies only "
                  "what it names.", "", *_choice_rows(chosen, [t for t in opts.tasks if t in chosen], models=True)]
    return lines + ([""] if lines else [])


def demonstration_results(opts) -> dict:
    """task -> method -> E -> counts, the full runs' E = train_episodes included."""
    out = {}
    for task in opts.demonstration_tasks:
        folder = os.path.join(opts.out, task)
        full = task_results(opts, task)
        rows: dict[str, dict] = {}
        for e in (*opts.demonstration_sizes, opts.train_episodes):
            if e == opts.train_episodes:
                found = {m: full[m] for m in (*DEMONSTRATION_METHODS, opts.demonstration_baseline) if m and m in full}
            else:
                found = {m: _counts(r) for m, r in ((read_json(os.path.join(folder, f"demonstrations-{e}.json")) or {})
                                                    .get("methods", {})).items()}
                kind = opts.demonstration_baseline
                if kind and (b := read_json(os.path.join(folder, f"demonstrations-{e}-{kind}.json"))):
                    found[kind] = _counts(b["methods"][kind])
            for method, counts in found.items():
                rows.setdefault(method, {})[str(e)] = {k: counts[k] for k in ("episodes", "successes", "success_rate")}
        if rows:
            out[task] = rows
    return out


def average(tasks: dict, method: str, over: list[str]) -> dict | None:
    """The mean success (%) of `method` over the tasks `over` and its binomial standard error; None unless every one
    of them has it."""
    if not over or any(method not in tasks.get(t, {}) for t in over):
        return None
    rates = np.array([tasks[t][method]["success_rate"] for t in over])
    counts = np.array([tasks[t][method]["episodes"] for t in over])
    se = math.sqrt(float(np.sum(rates * (1 - rates) / counts))) / len(over)
    return {"mean": 100 * float(rates.mean()), "se": 100 * se, "tasks": len(over)}


def _cell(result: dict | None) -> str:
    return "–" if result is None else f"{100 * result['success_rate']:.0f}"


def _avg_cell(a: dict | None) -> str:
    return "–" if a is None else f"{a['mean']:.1f} ± {a['se']:.1f}"


def _table(tasks: dict, order: list[str], methods: tuple[str, ...], averages: dict) -> list[str]:
    """Methods as rows, tasks as columns in blocks of eight (the paper's layout); the first block carries the average
    with its standard error and the paper's RLBench average."""
    lines = []
    for block in range(0, len(order), 8):
        names = order[block : block + 8]
        head = ["method", *(["average ± SE", "paper (RLBench)"] if block == 0 else []), *(t.replace("-v3", "") for t in names)]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for m in methods:
            lead = [_avg_cell(averages.get(m)), f"{PAPER_AVERAGE[m]:.1f}" if m in PAPER_AVERAGE else "–"] if block == 0 else []
            lines.append("| " + " | ".join([LABELS[m], *lead, *(_cell(tasks.get(t, {}).get(m)) for t in names)]) + " |")
        lines.append("")
    return lines


def targets(averages: dict, demonstration_averages: dict, size: int) -> list[dict]:
    """The comparison's targets on the task averages; `met` is None where a side is not measured yet."""
    rows = []

    def compare(target: tuple, of: dict, prefix: str = "") -> None:
        method, _, other, _ = target
        a, b = of.get(method), of.get(other)
        name = prefix + target_name(target, LABELS)
        if a is None or b is None:
            rows.append({"target": name, "measured": "not yet measured", "met": None})
            return
        rows.append({"target": name, "measured": f"{a['mean']:.1f} against {b['mean']:.1f}",
                     "met": target_met(target, a["mean"], b["mean"]), "difference": round(a["mean"] - b["mean"], 1)})

    for target in COMPARISON_TARGETS:
        compare(target, averages)
    compare(DEMONSTRATION_TARGET, demonstration_averages, f"with {size} demonstrations, the sweep tasks' average: ")
    return rows


def _budget_rows(training: dict, order: list[str], cap: float | None) -> list[str]:
    lines = ["| task | " + " | ".join(LABELS.get(m, m) if m not in DIFFUSION_MODELS else
                                     {"r2diff": "R2-Diff", "basic": "Basic diffusion"}[m] for m in LEARNED) + " |",
             "|" + "---|" * (len(LEARNED) + 1)]
    for task in order:
        cells = []
        for model in LEARNED:
            t = training.get(task, {}).get(model)
            if not t:
                cells.append("–")
                continue
            plateau = {True: "plateau", False: "not at plateau", None: "plateau unknown"}[t.get("plateau")]
            capped = model not in DIFFUSION_MODELS and cap is not None and t["minutes"] >= 0.98 * cap
            clock = "" if model in DIFFUSION_MODELS else {"cpu": "", "cpu and wall": " (partly wall clock)"}.get(
                t.get("clock"), " of wall clock")
            cells.append(f"{t['iterations']} it, {t['minutes']:.0f} min{clock}, {plateau}{', stopped by the cap' if capped else ''}")
        lines.append(f"| {task.replace('-v3', '')} | " + " | ".join(cells) + " |")
    return lines


def demonstration_chart(demonstrations: dict, path: str, labels: dict) -> None:
    """Success against the number of demonstrations, one line per method (mean over the sweep's tasks, bars of one
    binomial standard error) and a thin line per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = sorted({m for rows in demonstrations.values() for m in rows})
    sizes = sorted({int(e) for rows in demonstrations.values() for r in rows.values() for e in r})
    colours = plt.get_cmap("tab10").colors
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    for i, method in enumerate(methods):
        means, errors, shown = [], [], []
        for e in sizes:
            at = {t: {method: rows[method][str(e)]} for t, rows in demonstrations.items() if str(e) in rows.get(method, {})}
            if len(at) == len(demonstrations) and (a := average(at, method, list(at))):
                means.append(a["mean"])
                errors.append(a["se"])
                shown.append(e)
        if shown:
            ax.errorbar(shown, means, yerr=errors, marker="o", capsize=3, color=colours[i % 10], label=labels.get(method, method))
    ax.set_xscale("log")
    ax.set_xticks(sizes, [str(e) for e in sizes])
    ax.set_xlabel("training demonstrations E")
    ax.set_ylabel(f"success %, mean over {len(demonstrations)} tasks (± SE)")
    ax.set_ylim(0, 105)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("How many demonstrations it takes")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_comparison_report(opts, command: str) -> dict:
    from r2diff.evaluation.report import success_chart

    os.makedirs(opts.results, exist_ok=True)
    tasks = {t: r for t in opts.tasks if (r := task_results(opts, t))}
    training = {t: r for t in opts.tasks if (r := training_results(opts, t))}
    order = [t for t in opts.tasks if t in tasks]
    finished = [t for t in order if "r2diff-ret" in tasks[t]]
    methods = sorted({m for r in tasks.values() for m in r})
    averages = {m: a for m in methods if (a := average(tasks, m, finished))}
    demonstrations = demonstration_results(opts)
    # The target is the paper's question at 50 demonstrations; a sweep without that size is judged at its first.
    size = 50 if 50 in opts.demonstration_sizes or not opts.demonstration_sizes else opts.demonstration_sizes[0]
    at = {t: {m: r[str(size)] for m, r in rows.items() if str(size) in r} for t, rows in demonstrations.items()}
    sweep_tasks = [t for t in at if all(m in at[t] for m in DEMONSTRATION_METHODS)]
    demonstration_averages = {m: a for m in DEMONSTRATION_METHODS if (a := average(at, m, sweep_tasks))}
    goals = targets(averages, demonstration_averages, size)
    summary = {"command": command, "tasks": tasks, "averages": averages, "averaged_over": finished,
               "paper_average": PAPER_AVERAGE, "training": training, "baseline_cap_minutes": opts.baseline_minutes,
               "demonstrations": demonstrations, "targets": goals,
               "choices": (chosen := {t: c for t in order if (c := choices(opts, t))})}

    lines = [f"# The paper's comparison on {len(opts.tasks)} Meta-World tasks", "", "Produced by:", "", "```bash", command, "```", ""]
    pending = [t for t in opts.tasks if t not in finished]
    lines += [f"Success % on {opts.test_episodes} test starts per task (evaluated: "
              f"{'all' if not opts.eval_episodes else f'the first {opts.eval_episodes}'}), every learned method trained on the "
              f"same {opts.train_episodes} demonstrations, {opts.val_episodes} more held out for validation. Averages over the "
              f"{len(finished)} tasks whose diffusion rows are finished; a row without every one of them has no average. "
              "SE: the binomial standard error of the average.", ""]
    if pending:
        lines += [f"**Partial: {len(finished)} of {len(opts.tasks)} tasks finished**; still to run: {', '.join(pending)}. "
                  "The same command resumes them.", ""]
    for title, stem, rows in TABLES:
        # A baseline the command trains keeps its row before any task has it, so a pending method reads as pending.
        present = tuple(m for m in rows if m in methods or m in opts.baselines)
        if not present:
            continue
        needs, note = TABLE_NOTES.get(stem, ((), None))
        lines += [f"## {title}", "", *([note, ""] if note and all(m in present for m in needs) else []),
                  *_table(tasks, order, present, averages), f"![{title}]({stem}.png)", ""]
        chart = {t: {"methods": {m: tasks[t][m] for m in (*present, "replay") if m in tasks[t]}} for t in order}
        success_chart(chart, [(m, LABELS[m]) for m in (*present, "replay")], os.path.join(opts.results, f"{stem}.png"),
                      title.split(":")[0] + f" ({len(order)} Meta-World tasks)")
    ceiling = tuple(m for m in ("replay", "r2diff-ret", "r2diff-ret-ddim") if m in methods)
    if ceiling:
        lines += ["## The ceiling and the sampler", "", *_table(tasks, order, ceiling, averages)]
    latency = {m: float(np.median([tasks[t][m]["latency_ms_median"] for t in finished]))
               for m in ("r2diff-ret", "r2diff-ret-ddim") if m in averages}
    if len(latency) == 2:
        lines += [f"Median prediction latency over the tasks' medians (ms, one thread, through the engine's bindings): DDPM "
                  f"{latency['r2diff-ret']:.0f}, DDIM-{opts.ddim_steps} {latency['r2diff-ret-ddim']:.0f}.", ""]
    summary["latency_ms"] = latency
    lines += ["## Training budgets", "",
              f"Iterations, minutes of one core and whether the validation loss reached its plateau (it fell by less than 1 % "
              f"over the last 20 % of the run). Common cap: {f'{opts.baseline_minutes:g} minutes' if opts.baseline_minutes else 'none'} "
              "per baseline; R2-Diff and Basic diffusion train their fixed recipe of "
              f"{opts.iterations} iterations. A baseline's minutes (and its cap) are the CPU time of its one-thread "
              "process, summed over the segments of a resumed run, so a pause or a crowded core is not charged; "
              "R2-Diff's and Basic diffusion's, and a baseline's marked so (segments logged before train.csv had CPU time), "
              "are wall clock, pauses included.", "", *_budget_rows(training, order, opts.baseline_minutes), ""]
    if chosen:
        lines += ["## Choices made on validation", "",
                  "Per task, what the suite wrote into R2-Diff's model file from its validation episodes (never the test "
                  "starts): the kept correction terms K' (`--choose-correction`), the start step n (`--choose-n`; N/2 "
                  "otherwise) and the retrieval rule (`--choose-retrieval`: R2-Diff (ret) success under each candidate "
                  f"rule, the {RETRIEVAL_RULE}). Every R2-Diff figure above refines that file's start.", "", *_choice_rows(chosen, order), ""]
    lines += sweep_sections(opts, summary)
    if demonstrations:
        lines += ["## How many demonstrations it takes", "",
                  "The same test starts, each method trained on the first E demonstrations"
                  + ("; R2-Diff's choices on validation for each E are in the table above" if summary.get("sweep_choices") else "")
                  + "; success %:", "",
                  "| task | method | " + " | ".join(f"E = {e}" for e in (*opts.demonstration_sizes, opts.train_episodes)) + " |",
                  "|" + "---|" * (2 + len(opts.demonstration_sizes) + 1)]
        for task, rows in demonstrations.items():
            for method, r in rows.items():
                cells = [_cell(r.get(str(e))) for e in (*opts.demonstration_sizes, opts.train_episodes)]
                lines.append(f"| {task.replace('-v3', '')} | {LABELS.get(method, method)} | " + " | ".join(cells) + " |")
        demonstration_chart(demonstrations, os.path.join(opts.results, "demonstrations.png"), LABELS)
        lines += ["", "![success against demonstrations](demonstrations.png)", ""]
    lines += ["## Targets", "", "| target | measured | met |", "|---|---|---|"]
    lines += [f"| {g['target']} | {g['measured']} | {'–' if g['met'] is None else 'yes' if g['met'] else '**no**'} |" for g in goals]
    with open(os.path.join(opts.results, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(opts.results, "results.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary

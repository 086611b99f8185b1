"""The suite's report: markdown tables in the paper's layout, the JSON behind them, PNG charts."""

from __future__ import annotations

import json
import math
import os
import shlex
from dataclasses import dataclass, field

import numpy as np

from r2diff.baselines import KINDS
from r2diff.evaluation.harness import read_json
from r2diff.evaluation.methods import METHODS
from r2diff.evaluation.protocol import (CORRECTION_RULE, REFINEMENT_LOWERS_SHARE, RETRIEVAL_MEAN_NEIGHBOURS,
                                        ROUGHNESS_LIMIT, SCHEDULE_VARIANTS, SUITE_TARGETS, SWEEP_ALPHA_BAR, target_met,
                                        target_name)
from r2diff.model import model_file

# Rows of the main table, in the paper's order: baselines first, R2-Diff last; replay is the ceiling.
TABLE_ROWS = [
    ("basic-rand", "Basic diffusion (rand)"), ("basic-ret", "Basic diffusion (ret)"),
    ("basic-same-start", "Basic diffusion (ret), R2-Diff's start"), ("rt1", "RT1"),
    ("dp", "Diffusion-Policy-style"), ("vinn", "VINN"), ("dmo-ebm", "DMO-EBM"), ("mse", "Retrieval only (MSE)"),
    ("mse-mean", f"Retrieval only (MSE, mean of {RETRIEVAL_MEAN_NEIGHBOURS})"), ("ste", "Retrieval only (STE)"),
    ("r2diff-start", "Retrieval only (R2-Diff's start)"),
    ("r2diff-rand", "R2-Diff (rand)"), ("r2diff-ret", "R2-Diff (ret)"),
    ("mse-mean-refine", f"R2-Diff refining the MSE mean of {RETRIEVAL_MEAN_NEIGHBOURS}"),
    ("cheat", "Cheat retrieval"), ("cheat-refine", "Cheat + R2-Diff refinement"),
    ("replay", "Ground-truth replay (ceiling)"),
]
# Results files a task's evaluation is completed by (their own, so adding one leaves eval.json valid), and the
# key of results.json that names each one's command.
EXTRA_RESULTS = (*((f"eval-{kind}.json", f"{kind.replace('-', '_')}_eval_command") for kind in KINDS),
                 ("retrieval-mean.json", "retrieval_mean_eval_command"),
                 ("basic-same-start.json", "basic_same_start_eval_command"))


def _pct(x: float) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{100 * x:.0f}"


def alpha_bar_of(data: str, train_episodes: int) -> dict:
    """alpha_bar_N of a dataset's training motions, rank 1 / 5 / 10 (paper formula, max statistic)."""
    import h5py

    from r2diff import schedule as sched
    from r2diff.model import data as data_io

    with h5py.File(data, "r") as f:
        motions = np.asarray(f["train/motion"][:train_episodes], dtype=np.float64)
    normalised = data_io.normaliser_for(motions).normalise(motions)
    out = {}
    for rank in (r for r in (1, 5, 10) if r < len(motions)):
        stats = sched.nearest_neighbours(normalised, rank)
        distance = sched.reduce_statistic(sched.statistic_values(stats, "paper"), "max")
        out[str(rank)] = sched.target_alpha_bar(distance, "paper")
    return out


def alpha_bar_table(opts) -> dict:
    """Per task: alpha_bar_N by rank, as the finished task recorded it, else from its dataset."""
    out = {}
    for task in opts.tasks:
        recorded = (read_json(os.path.join(opts.out, task, "alpha-bar.json")) or {}).get("by_rank")
        data = os.path.join(opts.data_dir, f"{task}.h5")
        if recorded is None and os.path.isfile(data):
            recorded = alpha_bar_of(data, opts.train_episodes)
        if recorded is not None:
            out[task] = {int(rank): value for rank, value in recorded.items()}
    return out


def refinement_effect(evals: dict) -> dict:
    """Per task: what refining a retrieved motion changed, episode by episode (same test starts). R2-Diff's
    start is its model file's (r2diff-start; results recorded before that method, STE's): key "start"."""
    out = {}
    for task, result in evals.items():
        methods = result["methods"]
        start = "r2diff-start" if "r2diff-start" in methods else "ste"
        for name, before, after in (("start", start, "r2diff-ret"), ("cheat", "cheat", "cheat-refine")):
            if before not in methods or after not in methods:
                continue
            a, b = methods[before]["records"], methods[after]["records"]
            count = min(len(a), len(b))
            if not count or "position_error" not in a[0]:
                continue
            gained = [i for i in range(count) if b[i]["success"] and not a[i]["success"]]

            def on_gained(records: list[dict], key: str) -> float | None:
                values = [records[i][key] for i in gained if records[i].get(key) is not None]
                return float(np.mean(values)) if values else None

            out.setdefault(task, {})[name] = {
                "method": before,
                "lost": sum(a[i]["success"] and not b[i]["success"] for i in range(count)),
                "gained": len(gained),
                "error_before": float(np.mean([a[i]["position_error"] for i in range(count)])),
                "error_after": float(np.mean([b[i]["position_error"] for i in range(count)])),
                # On the starts refinement turned into successes: a nearer motion, or a rougher one that
                # brushed the goal (success counts at any step)?
                "gained_starts": {f"{key}_{when}": on_gained(records, key)
                                  for key in ("position_error", "final_distance", "roughness")
                                  for when, records in (("before", a), ("after", b))},
            }
    return out


def refinement_targets(averages: dict, checks: dict) -> list[dict]:
    """Whether refinement pays for itself: the success averages (over the same tasks) against the retrieval
    alone and against diffusion from noise, and on the checked (validation) motions whether refinement lowers
    the retrieved start's distance to the demonstration and keeps the ground-truth round trip smooth."""
    rows, labels = [], dict(TABLE_ROWS)
    for target in SUITE_TARGETS:
        method, _, other, margin = target
        a, b = averages.get(method), averages.get(other)
        if a is not None and b is not None:
            rows.append({"target": target_name(target, labels),
                         "measured": f"{_pct(a)} against {_pct(b)}{f' + {margin:g}' if margin else ''}",
                         "met": target_met(target, 100 * a, 100 * b)})
    retrieval = {t: c["retrieval"] for t, c in checks.items() if c.get("retrieval")}
    if retrieval:
        lowered = [t for t, r in retrieval.items() if r["refined"]["position_error_m"] < r["retrieved"]["position_error_m"]]
        need = math.ceil(REFINEMENT_LOWERS_SHARE * len(retrieval))
        rows.append({"target": f"refinement lowers the retrieved start's distance on >= {need} of {len(retrieval)} tasks (validation)",
                     "measured": f"{len(lowered)} of {len(retrieval)}", "met": len(lowered) >= need})
        ratios = {}
        for t, c in checks.items():
            trips = [trip for trip in c["round_trips"] if trip["start_step"] == c.get("retrieval", {}).get("start_step")]
            if trips and c["truth_roughness_m"] > 0:
                ratios[t] = trips[0]["roughness_m"] / c["truth_roughness_m"]
        if ratios:
            rows.append({"target": f"ground-truth round trip's roughness <= {ROUGHNESS_LIMIT:g}x the demonstration's (validation, every task)",
                         "measured": ", ".join(f"{t.replace('-v3', '')} {r:.1f}x" for t, r in ratios.items()),
                         "met": all(r <= ROUGHNESS_LIMIT for r in ratios.values())})
    return rows


@dataclass
class Report:
    """What every section of a suite report reads (the options, each finished task's evaluation, the methods they
    hold) and the JSON summary the sections add their figures to."""

    opts: object
    evals: dict
    present: list[str]
    summary: dict
    checks: dict  # each task's denoise-check.json
    averages: dict = field(default_factory=dict)

    @property
    def pending(self) -> list[str]:
        return [t for t in self.opts.tasks if t not in self.evals]

    def load(self, task: str, name: str) -> dict | None:
        return read_json(os.path.join(self.opts.out, task, name))

    def header(self, *columns: str) -> list[str]:
        """A table's first two lines: the method column, one per finished task, then `columns`."""
        names = ["method", *self.evals, *columns]
        return ["| " + " | ".join(names) + " |", "|" + "---|" * len(names)]


def finished_evaluations(opts) -> tuple[dict, dict]:
    """Each task's eval.json completed by its EXTRA_RESULTS files, and results.json's tasks: each method's figures
    (not its per-episode records) and the commands behind them."""
    evals = {t: r for t in opts.tasks if (r := read_json(os.path.join(opts.out, t, "eval.json")))}
    tasks = {}
    for task, result in evals.items():
        commands = {"eval_command": result.get("command")}
        for name, key in EXTRA_RESULTS:
            if extra := read_json(os.path.join(opts.out, task, name)):
                result["methods"].update(extra["methods"])
                if extra.get("command"):
                    commands[key] = extra["command"]
        tasks[task] = {m: {k: v for k, v in r.items() if k not in ("records", "description")}
                       for m, r in result["methods"].items()}
        tasks[task].update(commands)
    return evals, tasks


def write_report(opts, command: str) -> dict:
    """README.md, results.json and success.png of a suite's results directory, section by section."""
    os.makedirs(opts.results, exist_ok=True)
    evals, tasks = finished_evaluations(opts)
    present = [m for m, _ in TABLE_ROWS if any(m in r["methods"] for r in evals.values())]
    checks = {task: c for task in opts.tasks if (c := read_json(os.path.join(opts.out, task, "denoise-check.json")))}
    report = Report(opts, evals, present, {"command": command, "tasks": tasks, "sweeps": {}, "alpha_bar_N": {}}, checks)
    lines = []
    for section in SECTIONS:
        lines += section(report)
    with open(os.path.join(opts.results, "README.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.join(opts.results, "results.json"), "w") as f:
        json.dump(report.summary, f, indent=1, default=str)
    return report.summary


def _introduction(r: Report) -> list[str]:
    opts, evals = r.opts, r.evals
    lines = [
        f"# Evaluation on Meta-World ({opts.preset} preset)", "",
        "Produced by:", "", "```bash", r.summary["command"], "```", "",
        "Each task: R2-Diff (tuned schedule) and Basic diffusion (linear schedule, same architecture) trained at the "
        f"{opts.preset} preset{f' ({shlex.join(opts.train_flags)})' if opts.train_flags else ''} for {opts.iterations} iterations on {opts.train_episodes} demonstrations, exported, and evaluated "
        f"by `r2diff eval` on {f'the first {opts.eval_episodes}' if opts.eval_episodes else 'all'} test starts through the C++ engine (DDPM, "
        "n = N/2 for the refining methods). The per-task eval commands are in results.json. Success rate in %.", "",
    ]
    by_executor: dict[str, list[str]] = {}
    for task, result in evals.items():  # results written before the executor was recorded ran mode hand
        executor = result.get("executor", {"motion_point": "hand", "mode": "hand"})
        by_executor.setdefault(f"motions of the {executor['motion_point']}, executor mode {executor['mode']}", []).append(task)
    if evals:
        lines += ["Executed open-loop with " + "; ".join(f"{k} ({', '.join(v)})" for k, v in by_executor.items())
                  + " (docs/data.md, \"Executor\").", ""]
    if "mse-mean" in r.present or "mse-mean-refine" in r.present:
        lines += [f"The MSE-mean rows start from the mean of the {RETRIEVAL_MEAN_NEIGHBOURS} training motions whose images' "
                  "feature maps are nearest in mean squared difference (`r2diff eval --methods mse-mean,mse-mean-refine`; "
                  "its retrieval runs in PyTorch, the refinement in the engine).", ""]
    if evals and r.pending:
        lines += [f"**Partial: {len(evals)} of {len(opts.tasks)} tasks finished**; still to run: {', '.join(r.pending)} "
                  "(the same command resumes them). Averages are over the finished tasks only.", ""]
    if not evals:
        lines += ["No task has finished its evaluation yet.", ""]
    return lines


def _success(r: Report) -> list[str]:
    """Success at any step (the main table) and at the last step."""
    lines = r.header("average") if r.evals else []
    table, r.averages = success_table(r.evals, r.present, "success_rate")
    lines += table
    r.summary["averages"] = r.averages
    final_table, final_averages = success_table(r.evals, r.present, "final_success_rate")
    if any(a is not None for a in final_averages.values()):
        r.summary["final_step_averages"] = final_averages
        lines += ["", "Success at the last step (the task's success flag when the motion has ended; results recorded "
                  "before it was measured show –). Meta-World, and the table above, count success at any step, so a "
                  "motion that passes through the goal region and leaves it counts there and not here:", "",
                  *r.header("average"), *final_table]
    return lines


def _baseline_subsets(r: Report) -> list[str]:
    """Baselines trained on some of the tasks only, against R2-Diff and the retrievals on the same tasks."""
    lines = []
    for method in ("dp", "vinn"):
        values = [e["methods"][method]["success_rate"] for e in r.evals.values() if method in e["methods"]]
        if values:
            tasks_with = [t for t, e in r.evals.items() if method in e["methods"]]
            ref = {m: float(np.mean([r.evals[t]["methods"][m]["success_rate"] for t in tasks_with if m in r.evals[t]["methods"]]))
                   for m in ("r2diff-ret", "ste", "basic-rand")}
            r.summary.setdefault("baseline_subsets", {})[method] = {"tasks": tasks_with, "average": float(np.mean(values)), **ref}
            lines += ["", f"{METHODS[method].description}: average {_pct(float(np.mean(values)))} % over {', '.join(tasks_with)} "
                      f"(same tasks: R2-Diff (ret) {_pct(ref['r2diff-ret'])}, STE {_pct(ref['ste'])}, Basic (rand) {_pct(ref['basic-rand'])})."]
    return lines


def _distance_and_latency(r: Report) -> list[str]:
    if not r.evals:
        return []
    lines = ["", "Mean final distance (the task's own obj_to_target at the last step) and median prediction latency "
             f"(one thread, through the bindings, while the suite ran {r.opts.jobs} tasks at once on this machine: "
             "for comparing methods with each other, not as the engine's speed, which benchmarks/ measures):",
             "", *r.header("latency ms")]
    for method, label in TABLE_ROWS:
        if method not in r.present:
            continue
        cells = [f"{e['methods'][method]['mean_final_distance']:.3f}" if method in e["methods"] else "–" for e in r.evals.values()]
        latency = [e["methods"][method]["latency_ms_median"] for e in r.evals.values() if method in e["methods"]]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {np.median(latency):.0f} |")
    return lines


def _position_and_roughness(r: Report) -> list[str]:
    if not r.evals:
        return []
    lines = ["", "Mean hand-position distance of the predicted motion to the demonstration (cm) / mean norm of its "
             "second difference, the roughness the executor has to track (mm per step^2):", "", *r.header()]
    for method, label in TABLE_ROWS:
        if method in r.present and method != "replay":
            cells = [f"{100 * e['methods'][method]['mean_position_error']:.1f} / {1000 * e['methods'][method]['mean_roughness']:.2f}"
                     if method in e["methods"] and "mean_roughness" in e["methods"][method] else "–" for e in r.evals.values()]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    replay = [f"{1000 * e['methods']['replay']['mean_roughness']:.2f}" if "replay" in e["methods"] and "mean_roughness" in e["methods"]["replay"]
              else "–" for e in r.evals.values()]
    lines.append("| Ground truth (roughness only) | " + " | ".join(f"0 / {c}" for c in replay) + " |")
    return lines


def _targets(r: Report) -> list[str]:
    targets = refinement_targets(r.averages, {t: c for t, c in r.checks.items() if t in r.evals})
    if not targets:
        return []
    r.summary["targets"] = targets
    return _section("Targets of the refinement", "Averages over the tasks above (success on the test starts); the "
                    "last two on the checked motions of `r2diff denoise-check` (validation episodes)"
                    + (" — partial: not every task has finished" if r.pending else "") + ".",
                    ["target", "measured", "met"],
                    [[t["target"], t["measured"], "yes" if t["met"] else "no"] for t in targets])


def _refinement_effect(r: Report) -> list[str]:
    """Per test start, what refining a start lost and gained, and the starts it gained."""
    effect = refinement_effect(r.evals)
    if not effect:
        return []
    r.summary["refinement_effect"] = effect

    def cheat_cells(e):
        if "cheat" not in e:
            return ["–", "–"]
        return [f"{e['cheat']['lost']} / {e['cheat']['gained']}",
                f"{100 * e['cheat']['error_before']:.1f} -> {100 * e['cheat']['error_after']:.1f}"]

    lines = _section(
        "What refinement does",
        "Per test start, the start executed as it is (R2-Diff's own: r2diff-start, or STE for results recorded "
        "before it; Cheat) against the same start refined by R2-Diff from n: successes only without refinement / "
        "only with it, and the mean hand-position distance to the demonstration (cm) before -> after.",
        ["task", "start", "start: lost / gained by refining", "start position error -> R2-Diff (ret)",
         "Cheat: lost / gained", "Cheat -> Cheat+refine error"],
        [[task, e["start"]["method"], f"{e['start']['lost']} / {e['start']['gained']}",
          f"{100 * e['start']['error_before']:.1f} -> {100 * e['start']['error_after']:.1f}", *cheat_cells(e)]
         for task, e in effect.items()])

    def gained_cells(e: dict, key: str, scale: float, digits: int) -> str:
        before, after = e["gained_starts"][f"{key}_before"], e["gained_starts"][f"{key}_after"]
        return "–" if before is None or after is None else f"{scale * before:.{digits}f} -> {scale * after:.{digits}f}"

    gained_rows = [[task, str(e["start"]["gained"]), gained_cells(e["start"], "position_error", 100, 1),
                    gained_cells(e["start"], "final_distance", 1, 3), gained_cells(e["start"], "roughness", 1000, 2)]
                   for task, e in effect.items() if e["start"]["gained"]]
    if gained_rows:
        lines += _section(
            "The starts refinement gained",
            "The test starts that R2-Diff's start (the table above's) fails when executed as it is and R2-Diff (ret) "
            "solves, start -> refined: mean "
            "hand-position distance to the demonstration (cm), the task's final distance, roughness (mm per "
            "step^2). A nearer motion and final distance is a corrected motion; an equal distance with a rougher "
            "motion is a near miss whose jitter brushed the goal (success counts at any step).",
            ["task", "gained", "hand distance (cm)", "final distance", "roughness (mm)"], gained_rows)
    return lines


def _denoise_check(r: Report) -> list[str]:
    """r2diff denoise-check's round trips of the ground truth and refinements of the retrieved start."""
    checks = r.checks
    if not checks:
        return []
    r.summary["denoise_check"] = checks
    lines = _section(
        "Refining the ground truth (r2diff denoise-check)",
        "R2-Diff with a perfect retrieval: the checked motions (the held-out validation episodes, or the first test "
        "episodes when the suite holds none out) noised to n and refined by DDPM (PyTorch, seeded), "
        "against the demonstration; and the mean |eps error| of the noise prediction on the smallest-noise band "
        "(n up to N/10) and the largest (from 3N/4).",
        ["task", "ground-truth roughness (mm)", "n", "position error (mm)", "roughness (mm)", "eps error, small n",
         "eps error, large n"],
        [[task, f"{1000 * c['truth_roughness_m']:.2f}", str(trip["start_step"]), f"{1000 * trip['position_error_m']:.1f}",
          f"{1000 * trip['roughness_m']:.1f}", f"{c['bands'][0]['eps_abs_error']:.3f}", f"{c['bands'][-1]['eps_abs_error']:.3f}"]
         for task, c in checks.items() for trip in c["round_trips"]])
    retrieval = {task: c["retrieval"] for task, c in checks.items() if c.get("retrieval")}
    if retrieval:
        lines += _section(
            "Refining the retrieved motion, on the checked motions (r2diff denoise-check)",
            "The start the model file retrieves for each checked image (its retrieval rule; STE for files made before "
            "the rule) before and after R2-Diff's refinement from n: "
            "mean hand-position distance to the demonstration and roughness (mm). The validation target: refinement "
            "lowers the distance.",
            ["task", "n", "distance retrieved -> refined (mm)", "roughness retrieved -> refined (mm)", "lowered"],
            [[task, str(x["start_step"]), f"{1000 * x['retrieved']['position_error_m']:.1f} -> {1000 * x['refined']['position_error_m']:.1f}",
              f"{1000 * x['retrieved']['roughness_m']:.2f} -> {1000 * x['refined']['roughness_m']:.2f}",
              "yes" if x["refined"]["position_error_m"] < x["retrieved"]["position_error_m"] else "no"]
             for task, x in retrieval.items()])
    return lines


def n_sweep_section(r: Report) -> list[str]:
    rows, other_model = [], False
    for task in r.opts.sweep_n_tasks:
        directory = os.path.join(r.opts.out, task)
        main = ((r.load(task, "eval.json") or {}).get("model_digests") or {}).get("model")
        found = []
        for name in sorted(os.listdir(directory)) if os.path.isdir(directory) else []:
            if name.startswith("sweep-n-") and name.endswith(".json") and (result := r.load(task, name)):
                # A sweep run where the task's model file was trained again (a run resumed on another machine) that
                # did not reproduce it measures another model than the task's other rows.
                other = main is not None and (result.get("model_digests") or {}).get("model") not in (None, main)
                found.append((int(name[8:-5]), result["methods"]["r2diff-ret"], other))
        if found:
            found.sort(key=lambda f: f[0])
            other_model |= any(other for *_, other in found)
            r.summary["sweeps"][f"{task} n"] = {n: x["success_rate"] for n, x, _ in found}
            rows.append([task, *(f"{_pct(x['success_rate'])}{' †' if other else ''} (n = {n})" for n, x, other in found)])
    if not rows:
        return []
    note = (" †: measured with a model file other than the one of the task's other rows (its digest differs: the model "
            "was trained again and did not come out the same).") if other_model else ""
    return _section("Start step n of R2-Diff (ret)", "n = 0 executes the retrieved motion; n = N starts from "
                    f"the retrieved motion noised to alpha_bar_N. Success %:{note}", ["task", "n = 0", "N/4", "N/2", "3N/4", "N"], rows)


def _chosen_n(r: Report) -> list[str]:
    chosen = {task: x for task in r.evals if (x := r.load(task, "choose-n.json"))}
    if not chosen:
        return []
    r.summary["chosen_n"] = chosen
    return _section("Start step n chosen on validation", "R2-Diff (ret) from each candidate n on the validation "
                    "episodes (`r2diff suite --choose-n`): the most successes wins, a tie goes to the n nearest N/2. "
                    "The chosen n is in the model file; every R2-Diff figure above starts from it. Validation success %:",
                    ["task", "N/4", "N/2", "3N/4", "N", "chosen n"],
                    [[task, *(f"{_pct(v['success_rate'])} (n = {n})" for n, v in x["validation"].items()), str(x["chosen"])]
                     for task, x in chosen.items()])


def _chosen_correction_terms(r: Report) -> list[str]:
    corrections = {task: x for task in r.evals if (x := r.load(task, "choose-correction.json"))}
    if not corrections:
        return []
    r.summary["chosen_correction_terms"] = corrections
    candidates = sorted({int(k) for x in corrections.values() for k in x["candidates"]})

    def cell(x: dict, k: int) -> str:
        c = x["candidates"].get(str(k))
        return "–" if c is None else f"{1000 * c['refined_position_error_m']:.1f} mm, {c['round_trip_roughness_ratio']:.1f}x"

    return _section("Kept correction terms K' chosen on validation",
                    "`r2diff suite --choose-correction`: `r2diff denoise-check --correction-terms` on the validation "
                    "episodes. Per candidate K' (the DCT terms of each refinement's correction the model file keeps; "
                    "whole: the paper's refinement), the retrieved start's distance to the demonstration after "
                    "refinement, and the roughest ground-truth round trip as a multiple of the demonstrations' roughness. "
                    f"Chosen: the {CORRECTION_RULE}; the chosen K' is in the model file and every R2-Diff figure "
                    "above refines with it.",
                    ["task", "retrieved", *("whole" if k == 0 else f"K' = {k}" for k in candidates), "chosen K'"],
                    [[task, f"{1000 * x['retrieved_position_error_m']:.1f} mm", *(cell(x, k) for k in candidates),
                      "whole" if x["chosen"] == 0 else str(x["chosen"])] for task, x in corrections.items()])


def _sampler(r: Report) -> list[str]:
    steps, evals = r.opts.ddim_steps, r.evals
    ddim = {task: x["methods"]["r2diff-ret"] for task in evals if (x := r.load(task, f"ddim-{steps}.json"))}
    if not ddim:
        return []
    r.summary["sampler"] = {task: {"ddpm": {k: evals[task]["methods"]["r2diff-ret"][k] for k in ("success_rate", "latency_ms_median")},
                                   f"ddim-{steps}": {k: x[k] for k in ("success_rate", "latency_ms_median")}}
                            for task, x in ddim.items()}
    return _section(f"DDPM against DDIM-{steps}, R2-Diff (ret)",
                    f"The same model, retrieval and start step; DDIM (eta 0) over {steps} steps instead of "
                    "every step from n. Success % / median prediction latency (ms, one thread, through the bindings):",
                    ["task", "DDPM", f"DDIM-{steps}"],
                    [[task, f"{_pct(evals[task]['methods']['r2diff-ret']['success_rate'])} / "
                            f"{evals[task]['methods']['r2diff-ret']['latency_ms_median']:.0f}",
                      f"{_pct(x['success_rate'])} / {x['latency_ms_median']:.0f}"] for task, x in ddim.items()])


def schedule_sweep_section(r: Report) -> list[str]:
    lines = []
    for task in r.opts.sweep_schedule_tasks:
        rows = []
        variants = [("r2diff", "N = 1000, rank 1 (main)", r.evals.get(task))]
        variants += [(f"r2diff-{name}", label, r.load(task, f"sweep-{name}.json")) for name, _, label in SCHEDULE_VARIANTS]
        for model, label, x in variants:
            result = (x or {}).get("methods", {}).get("r2diff-ret")
            if result:
                rows.append((label, result, _alpha_bar_N(r.opts.out, task, model)))
        if rows:
            r.summary["sweeps"][f"{task} schedule"] = {label: {"success_rate": x["success_rate"], "alpha_bar_N": a,
                                                               "mean_position_error": x["mean_position_error"],
                                                               "mean_roughness": x["mean_roughness"]} for label, x, a in rows}
            lines += _section(f"Diffusion steps N and neighbour rank k, {task}, R2-Diff (ret)", None,
                              ["variant", "alpha_bar_N", "success %", "position error (mm)", "roughness (mm)"],
                              [[label, f"{a:.4f}", _pct(x["success_rate"]), f"{1000 * x['mean_position_error']:.1f}",
                                f"{1000 * x['mean_roughness']:.1f}"] for label, x, a in rows])
    return lines


def _alpha_bars(r: Report) -> list[str]:
    alpha = alpha_bar_table(r.opts)
    r.summary["alpha_bar_N"] = alpha
    if not alpha:
        return []
    return _section(f"alpha_bar_N of the tuned schedule ({r.opts.train_episodes} training motions, paper formula, max)", None,
                    ["task", "rank 1", "rank 5", "rank 10"],
                    [[t, *(f"{a[k]:.4f}" if k in a else "–" for k in (1, 5, 10))] for t, a in alpha.items()])


def _chart(r: Report) -> list[str]:
    if not r.evals:
        return []
    success_chart(r.evals, [(m, label) for m, label in TABLE_ROWS if m in r.present], os.path.join(r.opts.results, "success.png"),
                  f"Meta-World success per task ({r.opts.preset} preset)")
    return ["", "![success per task and method](success.png)", "",
            "Overlays of the first test episodes (first frame; ground truth, retrieved, refined): `overlays/`."]


# The report's sections in order; each returns its markdown lines and adds its figures to the summary.
SECTIONS = (_introduction, _success, _baseline_subsets, _distance_and_latency, _position_and_roughness, _targets,
            _refinement_effect, _denoise_check, n_sweep_section, _chosen_n, _chosen_correction_terms, _sampler,
            schedule_sweep_section, _alpha_bars, _chart)


def success_table(evals: dict, present: list[str], key: str) -> tuple[list[str], dict]:
    """One row per method present, success % per task and the average (only over tasks where the method has the
    figure on every one, so rows are comparable)."""
    lines, averages = [], {}
    for method, label in TABLE_ROWS:
        if method not in present:
            continue
        values = [r["methods"][method].get(key) if method in r["methods"] else None for r in evals.values()]
        known = [v for v in values if v is not None]
        average = float(np.mean(known)) if len(known) == len(evals) else None
        averages[method] = average
        lines.append(f"| {label} | " + " | ".join(_pct(v) for v in values)
                     + f" | {_pct(average)}{'' if average is not None else ' (not all tasks)'} |")
    return lines, averages


def _section(title: str, intro: str | None, columns: list[str], rows: list[list[str]]) -> list[str]:
    """Markdown lines of one report section: heading, optional intro paragraph, one table."""
    return ["", f"## {title}", "", *([intro, ""] if intro else []), "| " + " | ".join(columns) + " |",
            "|" + "---|" * len(columns), *("| " + " | ".join(cells) + " |" for cells in rows)]


def _alpha_bar_N(out: str, task: str, model: str) -> float:
    """A task's model's alpha_bar_N: from its model file, else as the task's record stored it."""
    path = os.path.join(out, task, f"{model}.safetensors")
    if os.path.isfile(path):
        return model_file.alpha_bar_N(path)
    for name in ("alpha-bar.json", SWEEP_ALPHA_BAR):
        recorded = (read_json(os.path.join(out, task, name)) or {}).get("models", {})
        if model in recorded:
            return recorded[model]
    return float("nan")


def success_chart(evals: dict, methods: list[tuple[str, str]], path: str, title: str) -> None:
    """Grouped bars of success per task and method (method key, label), each with its binomial standard
    error; the ground-truth replay ceiling, where evaluated, is a mark per task rather than a bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(evals)
    bars = [(m, label) for m, label in methods if m != "replay"]
    width = 0.8 / max(len(bars), 1)
    colours = plt.get_cmap("tab10" if len(bars) <= 10 else "tab20").colors
    fig, ax = plt.subplots(figsize=(max(7, 1.3 * len(tasks) + 3), 4.8), dpi=110)
    x = np.arange(len(tasks))
    for i, (method, label) in enumerate(bars):
        rates = np.array([evals[t]["methods"][method]["success_rate"] if method in evals[t]["methods"] else np.nan for t in tasks])
        counts = np.array([evals[t]["methods"][method]["episodes"] if method in evals[t]["methods"] else 0 for t in tasks])
        stderr = np.sqrt(rates * (1 - rates) / np.maximum(counts, 1))
        ax.bar(x + i * width - 0.4 + width / 2, 100 * rates, width, yerr=100 * stderr, capsize=1.5,
               color=colours[i % len(colours)], label=label, error_kw={"elinewidth": 0.6})
    if any("replay" in evals[t]["methods"] for t in tasks):
        replay = [100 * evals[t]["methods"]["replay"]["success_rate"] if "replay" in evals[t]["methods"] else np.nan for t in tasks]
        ax.scatter(x, replay, marker="_", s=900, color="black", linewidths=1.5, zorder=3, label="ground-truth replay (ceiling)")
    ax.set_xticks(x, [t.replace("-v3", "") for t in tasks], rotation=20, fontsize=8)
    ax.set_ylabel("success %  (bars: ± one binomial standard error)")
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)

"""The table and chart of a recipe ablation, from its denoise-check and eval results (`r2diff ablation`).

A manifest (JSON) lists one row per (task, recipe): the command that trained it, its `r2diff denoise-check`
result on the validation episodes (what recipes are chosen on) and its `r2diff eval` result on the test
starts (what is reported). Paths are relative to the manifest's folder.
"""

from __future__ import annotations

import json
import os

from r2diff.evaluation.harness import write_json_atomic
from r2diff.evaluation.report import success_chart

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

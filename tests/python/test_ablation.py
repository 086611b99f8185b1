"""`r2diff ablation` turns denoise-check and eval results into the table and chart a reader compares."""

import json
import subprocess
import sys


def _check(retrieved, refined):
    band = lambda lo, hi: {"steps": [lo, hi], "eps_abs_error": 0.3, "zero_eps_abs_error": 0.4, "x0_abs_error": 0.05,
                           "x0_abs_error_other_image": 0.1}
    return {"steps": 1000, "bands": [band(1, 100), band(101, 250), band(251, 500)], "truth_roughness_m": 0.0004,
            "round_trips": [{"start_step": 500, "position_error_m": 0.006, "roughness_m": 0.001}],
            "retrieval": {"start_step": 500, "retrieved": {"position_error_m": retrieved, "roughness_m": 0.0004},
                          "refined": {"position_error_m": refined, "roughness_m": 0.001}}}


def _eval(rates):
    return {"methods": {m: {"success_rate": r, "episodes": 100} for m, r in rates.items()}}


def test_ablation_table_and_chart(tmp_path):
    (tmp_path / "a-check.json").write_text(json.dumps(_check(0.0153, 0.0078)))
    (tmp_path / "a-eval.json").write_text(json.dumps(_eval({"r2diff-ret": 0.98, "ste": 0.78, "replay": 1.0})))
    manifest = {"title": "Levers", "intro": ["Why."], "notes": ["Left alone."],
                "rows": [{"task": "push-v3", "recipe": "basis + centred", "train": "r2diff train --center-image",
                          "check": "a-check.json", "eval": "a-eval.json"}]}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    out, chart = tmp_path / "README.md", tmp_path / "chart.png"
    subprocess.run([sys.executable, "-m", "r2diff.cli", "ablation", str(tmp_path / "manifest.json"), "--out", str(out),
                    "--chart", str(chart)], check=True)
    text = out.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| push-v3"))
    # retrieved -> refined in mm, round trip and roughness against the demonstration's, x0 errors, success %.
    assert "| 15.3 -> 7.8 |" in row and "| 6.0, 1.00 (0.40) |" in row and "| 0.0500 (0.1000) |" in row
    assert row.endswith("| 98 | 78 | - | - | - |")
    assert "r2diff train --center-image" in text and "Left alone." in text and "chart.png" in text
    assert chart.stat().st_size > 10_000
    bad = subprocess.run([sys.executable, "-m", "r2diff.cli", "ablation", str(tmp_path / "none.json"), "--out", str(out)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "none.json" in bad.stderr


def test_added_rows_join_their_task_and_replace_a_rerun(tmp_path):
    for name in ("a", "b", "c"):
        (tmp_path / f"{name}-check.json").write_text(json.dumps(_check(0.03, 0.02)))
        (tmp_path / f"{name}-eval.json").write_text(json.dumps(_eval({"r2diff-ret": 0.5})))
    row = lambda task, name, recipe: {"task": task, "recipe": recipe, "train": "r2diff train", "check": f"{name}-check.json",  # noqa: E731
                                      "eval": f"{name}-eval.json"}
    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"title": "Levers", "rows": [row("push-v3", "a", "first"), row("reach-v3", "b", "second")]}))
    command = [sys.executable, "-m", "r2diff.cli", "ablation", str(manifest), "--out", str(tmp_path / "README.md"), "--add-row"]
    subprocess.run(command + [json.dumps(row("push-v3", "c", "third"))], check=True)
    subprocess.run(command + [json.dumps(row("push-v3", "c", "third, re-run"))], check=True)
    rows = json.loads(manifest.read_text())["rows"]
    assert [(r["task"], r["recipe"]) for r in rows] == [("push-v3", "first"), ("push-v3", "third, re-run"), ("reach-v3", "second")]
    assert "| push-v3 | third, re-run |" in (tmp_path / "README.md").read_text()
    bad = subprocess.run(command + ['{"task": "push-v3"}'], capture_output=True, text=True)
    assert bad.returncode == 2 and "lacks recipe, train, check, eval" in bad.stderr
    assert len(json.loads(manifest.read_text())["rows"]) == 3
    # A row whose denoise-check or eval did not run is refused, and the manifest keeps what it had.
    failed = subprocess.run(command + [json.dumps(row("push-v3", "d", "failed"))], capture_output=True, text=True)
    assert failed.returncode == 2 and "d-check.json, d-eval.json do not exist" in failed.stderr
    assert len(json.loads(manifest.read_text())["rows"]) == 3

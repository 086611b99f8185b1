"""`r2diff ablation` turns denoise-check and eval results into the table and chart a reader compares."""

import json
import os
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


MANIFEST = "docs/results/refinement/manifest.json"


def test_a_run_records_the_rows_the_committed_manifest_holds():
    """row_entry writes what the shell script that made docs/results/refinement wrote: the recipe text, its label and
    the train and export commands of each of its rows (schema-1 and schema-2 data), derived rows (correct4) included."""
    from r2diff.commands.argv import command_line
    from r2diff.evaluation.ablation import RECIPES, AblationRun, row_entry

    with open(MANIFEST) as f:
        rows = [r for r in json.load(f)["rows"] if "bash scripts/" in r["train"]]
    run = AblationRun(MANIFEST, "README.md", None, ("reach-v3", "pick-place-v3"), tuple(RECIPES.values()))
    checked = 0
    for row in rows:
        name = row["short"].split(" ")[0]
        entry = row_entry(run, row["task"], RECIPES[name], 2 if "(schema 2)" in row["short"] else 1, command_line)
        assert (entry["recipe"], entry["short"]) == (row["recipe"], row["short"])
        assert entry["train"].splitlines()[1:3] == row["train"].splitlines()[1:3]  # train, export
        assert (entry["check"], entry["eval"]) == (row["check"], row["eval"])
        checked += 1
    assert checked >= 15 and any(r["short"].startswith("correct4") for r in rows)


def test_a_run_trains_each_recipe_once_exports_derived_rows_after_it_and_resumes(tmp_path, monkeypatch):
    """The stages of every row (a fake Stage writes what each command would), trained recipes before the rows that
    export them, the manifest and table written; a second run finds every output and runs nothing."""
    import h5py

    from r2diff.commands.argv import command_line
    from r2diff.evaluation import ablation

    calls = []

    class FakeStage:
        def __init__(self, log_dir, command_line):
            self.command_line = command_line

        def __call__(self, name, command, *extra, **options):
            args = self.command_line(command, *extra, **options)
            calls.append(name)
            out = args[args.index("--out") + 1]
            os.makedirs(os.path.dirname(out), exist_ok=True)
            if args[0] == "train":
                os.makedirs(out, exist_ok=True)
                open(os.path.join(out, "checkpoint.pt"), "w").close()
            elif args[0] == "export":
                open(out, "w").close()
            else:
                doc = _check(0.015, 0.008) if args[0] == "denoise-check" else _eval({"r2diff-ret": 0.9, "ste": 0.7})
                with open(out, "w") as f:
                    json.dump(doc, f)

    monkeypatch.setattr(ablation, "Stage", FakeStage)
    for task in ("a-v3", "b-v3"):
        with h5py.File(tmp_path / f"{task}.h5", "w") as f:
            f.attrs["schema_version"] = 2
    recipes = tuple(ablation.RECIPES[n] for n in ("correct4", "default", "conv5"))
    run = ablation.AblationRun(str(tmp_path / "results" / "manifest.json"), str(tmp_path / "results" / "README.md"), None,
                               ("a-v3", "b-v3"), recipes, data_dir=str(tmp_path), run_dir=str(tmp_path / "runs"), jobs=1)
    ablation.run_ablation(run, command_line)
    assert calls.index("a-v3-correct4-export") > calls.index("a-v3-default-check")  # after its base's row
    assert calls.count("a-v3-default-train") == 1  # correct4 only resumes the finished run (nothing to do)
    with open(run.manifest) as f:
        rows = json.load(f)["rows"]
    assert [(r["task"], r["short"]) for r in rows] == [
        (t, f"{n} (schema 2)") for t in ("a-v3", "b-v3") for n in ("default", "conv5", "correct4")]
    assert "| a-v3 |" in open(run.out).read() or "a-v3" in open(run.out).read()
    calls.clear()
    ablation.run_ablation(run, command_line)
    assert calls == []


def test_a_run_names_a_missing_dataset_and_an_unknown_recipe(tmp_path):
    for flags, message in ((["--tasks", "nope-v3"], "no dataset"), (["--recipes", "default,huge"], "unknown recipe huge")):
        result = subprocess.run([sys.executable, "-m", "r2diff.cli", "ablation", str(tmp_path / "m.json"), "--out",
                                 str(tmp_path / "README.md"), "--run", "--data-dir", str(tmp_path), *flags],
                                capture_output=True, text=True)
        assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []

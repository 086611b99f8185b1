"""`r2diff eval` and `r2diff suite` on a small real Meta-World dataset and tiny trained models.

The C++ engine and the PyTorch reference get the same injected noise, so they must give the same motions
(within the parity tolerance) and therefore the same retrievals and successes in the simulator.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from r2diff.commands.argv import command_line
from r2diff.evaluation.harness import EvalSettings, evaluate, model_digests
from r2diff.evaluation.methods import DiffusionModel, MethodRunner, Query, open_diffusion_model
from r2diff.model.export import export_run
from r2diff.model.train import TrainOptions, train

TINY = {"image_size": 32, "dims": [8, 16, 32, 64], "feature_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}
DIFFUSION_METHODS = ["r2diff-ret", "r2diff-start", "r2diff-rand", "basic-rand", "basic-ret", "basic-same-start", "ste", "mse", "mse-mean", "mse-mean-refine",
                     "pixels-mean", "pixels-mean-refine",
                     "cheat", "cheat-refine"]
R2DIFF = [sys.executable, "-m", "r2diff.cli"]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluation")
    data = str(root / "reach.h5")
    # 11 training motions: the suite test trains a rank-10 tuned schedule.
    subprocess.run(R2DIFF + ["collect", "--task", "reach-v3", "--out", data, "--train", "11", "--test", "3",
                             "--image-size", "64", "--no-progress"], check=True, capture_output=True,
                   env=dict(os.environ, MUJOCO_GL="egl"), timeout=600)
    models = {}
    for name, schedule in (("model", "tuned"), ("basic_model", "linear")):
        run = str(root / name)
        train(TrainOptions(data=data, out=run, schedule=schedule, iterations=4, batch_size=4, checkpoint_every=4,
                           diffusion_steps=30, progress=False, model_overrides=TINY, lower_beta0=True))
        models[name] = str(root / f"{name}.safetensors")
        export_run(run, data, models[name])
    export_run(str(root / "model"), data, str(root / "model-ste.safetensors"), retrieval="ste")
    export_run(str(root / "model"), data, str(root / "model-pixels.safetensors"), retrieval="pixels-mean")
    return root, data, models


def runner(models: dict, engine: str, data: str, start_step=None) -> MethodRunner:
    return MethodRunner({k: open_diffusion_model(v, engine) for k, v in models.items()}, data, start_step, seed=7)


def queries(data: str):
    import h5py

    with h5py.File(data, "r") as f:
        for i in range(f["test/rgb"].shape[0]):
            yield Query(f["test/rgb"][i], f["test/depth"][i].astype(np.float32), f["test/motion"][i].astype(np.float64),
                        int(f["test/seed"][i]))


def test_cpp_and_torch_give_the_same_motions(setup):
    _, data, models = setup
    cpp, torch_ = runner(models, "cpp", data), runner(models, "torch", data)
    for query in queries(data):
        for method in DIFFUSION_METHODS:
            a, b = cpp.run(method, query), torch_.run(method, query)
            assert a.index == b.index, method
            np.testing.assert_allclose(a.normalised, b.normalised, atol=1e-4, rtol=0, err_msg=method)
            assert np.all(np.isfinite(a.motion))


def test_methods_differ_where_they_should(setup):
    _, data, models = setup
    run = runner(models, "cpp", data)
    query = next(queries(data))
    ste, cheat = run.run("ste", query), run.run("cheat", query)
    refined = run.run("r2diff-ret", query)
    index = run.models["model"].index_motions.numpy()
    # Retrieval only returns the index motion itself; refinement changes its start (the default rule's: the
    # mean of 5 neighbours' motions); Cheat is the oracle's pick.
    np.testing.assert_allclose(ste.motion, ste.retrieved)
    assert len(refined.neighbours) == 5 and refined.index == refined.neighbours[0]
    assert np.abs(refined.normalised - index[refined.neighbours].mean(0)).max() > 1e-3
    truth_n = run.models["model"].normaliser.normalise(query.truth)
    weights = np.ones(10)
    weights[3:9], weights[9] = 0.01, 0.0
    assert cheat.index == int(np.argmin((((index - truth_n) ** 2) * weights).sum(axis=(1, 2))))
    # start step 0 refines nothing: the start comes back unchanged, that of r2diff-start.
    unchanged = runner(models, "cpp", data, start_step=0).run("r2diff-ret", query)
    start = run.run("r2diff-start", query)
    assert unchanged.neighbours == start.neighbours
    np.testing.assert_allclose(unchanged.normalised, index[unchanged.neighbours].mean(0), atol=1e-6)
    np.testing.assert_allclose(start.normalised, unchanged.normalised, atol=1e-6)


def test_basic_same_start_refines_r2diffs_start_with_basic_diffusion(setup):
    """The paper's Basic diffusion (ret): R2-Diff's file's start (here under the STE rule, which Basic diffusion's own
    file does not use), refined by Basic diffusion's denoiser and schedule from its own file's n."""
    import torch

    from r2diff.evaluation.methods import noise_seed

    root, data, models = setup
    pair = {"model": str(root / "model-ste.safetensors"), "basic_model": models["basic_model"]}
    for engine in ("cpp", "torch"):
        run = runner(pair, engine, data)
        basic = run.models["basic_model"]
        for query in queries(data):
            same, start, own = run.run("basic-same-start", query), run.run("r2diff-start", query), run.run("basic-ret", query)
            assert same.index == start.index and same.neighbours is None and own.neighbours is not None
            np.testing.assert_allclose(same.retrieved, start.motion, atol=1e-5)
            assert same.duration == run.models["model"].file.duration(start.index)
            generator = torch.Generator().manual_seed(noise_seed(7, query.seed, "basic-same-start"))
            n, (t, d) = basic.refine_step, basic.index_motions.shape[1:]
            noise = torch.randn((n + 1, 1, t, d), generator=generator)
            first = torch.from_numpy(basic.normaliser.normalise(start.motion)).to(basic.index_motions.dtype)
            expected = basic.refine(basic.encode(query), first, n, noise)
            np.testing.assert_allclose(same.normalised, expected, atol=1e-5, rtol=0)
    # Without R2-Diff's file, eval names what it lacks.
    result = subprocess.run(R2DIFF + ["eval", "--basic-model", models["basic_model"], "--data", data, "--methods",
                                      "basic-same-start", "--out", str(root / "x.json"), "--no-progress"],
                            capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="egl"), timeout=300)
    assert result.returncode == 2 and "methods basic-same-start need --model" in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr and not (root / "x.json").exists()


def test_basic_same_start_refuses_models_whose_motions_differ(setup, tmp_path):
    """R2-Diff's start cannot be refined by a Basic diffusion file of another motion shape: eval names both shapes
    before any episode runs, and writes nothing."""
    from r2diff.model.synthetic import write_synthetic_dataset

    root, data, models = setup
    other = write_synthetic_dataset(str(tmp_path / "syn.h5"), train=8, test=2, motion_length=16)
    train(TrainOptions(data=other, out=str(tmp_path / "basic16"), schedule="linear", iterations=2, batch_size=4,
                       checkpoint_every=2, diffusion_steps=30, progress=False, model_overrides=TINY))
    export_run(str(tmp_path / "basic16"), other, str(tmp_path / "basic16.safetensors"))
    out = tmp_path / "x.json"
    result = subprocess.run(R2DIFF + ["eval", "--model", models["model"], "--basic-model", str(tmp_path / "basic16.safetensors"),
                                      "--data", data, "--methods", "basic-same-start", "--out", str(out), "--no-progress"],
                            capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="egl"), timeout=300)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "refines the start of --model with --basic-model, but their motions differ" in result.stderr
    assert "(100, 10) against (16, 10)" in result.stderr and "Traceback" not in result.stderr and not out.exists()


def test_a_file_under_the_ste_rule_refines_its_ste_retrieval(setup):
    root, data, models = setup
    ste_models = {"model": str(root / "model-ste.safetensors")}
    cpp, torch_ = runner(ste_models, "cpp", data), runner(ste_models, "torch", data)
    for query in queries(data):
        start, ste = cpp.run("r2diff-start", query), cpp.run("ste", query)
        assert start.neighbours is None and start.index == ste.index
        np.testing.assert_array_equal(start.normalised, ste.normalised)
        a, b = cpp.run("r2diff-ret", query), torch_.run("r2diff-ret", query)
        assert a.index == b.index == ste.index
        np.testing.assert_allclose(a.normalised, b.normalised, atol=1e-4, rtol=0)


def test_a_file_under_the_pixels_rule_starts_where_evals_pixels_method_starts(setup):
    """The file's pixels-mean rule (its stored codes, the engine's search) picks the neighbours that eval's
    pixels-mean method computes from the training images, and both engines refine that start alike."""
    root, data, models = setup
    pixel_models = {"model": str(root / "model-pixels.safetensors")}
    cpp, torch_ = runner(pixel_models, "cpp", data), runner(pixel_models, "torch", data)
    by_method = MethodRunner({"model": DiffusionModel(models["model"])}, data, neighbours=5)
    for query in queries(data):
        start, reference = cpp.run("r2diff-start", query), by_method.run("pixels-mean", query)
        assert len(start.neighbours) == 5 and start.neighbours == reference.neighbours
        np.testing.assert_allclose(start.normalised, reference.normalised, atol=1e-6)
        a, b = cpp.run("r2diff-ret", query), torch_.run("r2diff-ret", query)
        assert a.neighbours == b.neighbours == start.neighbours
        np.testing.assert_allclose(a.normalised, b.normalised, atol=1e-4, rtol=0)
    # denoise-check's start of the file (its rule, from the stored codes) is that of its own pixels-mean row (from
    # the training images).
    from r2diff.evaluation.denoise_check import check

    result = check(pixel_models["model"], data, 3, None, 0, "test")
    row = next(r for r in result["retrieval_rules"] if (r["rule"], r["neighbours"]) == ("pixels-mean", 5))
    assert result["retrieval"]["rule"] == "pixels-mean"
    assert result["retrieval"]["retrieved"]["position_error_m"] == pytest.approx(row["position_error_m"], rel=1e-6)


def test_mse_mean_averages_the_k_nearest_feature_maps(setup):
    import torch

    from r2diff.evaluation.harness import duration_of
    from r2diff.model import data as data_io

    _, data, models = setup
    run = runner(models, "cpp", data)
    model = run.models["model"]
    query = next(queries(data))
    # Reference: every training image encoded on its own, ranked by the mean squared feature-map difference.
    train = data_io.read_split(data, "train", model.model.cfg.image_size, len(model.index_motions))
    with torch.no_grad():
        q = model.model.encode(data_io.preprocess_images(query.rgb[None], query.depth[None], model.model.cfg.image_size))
        mse = [float(((model.model.encode(train.images[i : i + 1]) - q) ** 2).mean()) for i in range(len(train.images))]
    nearest = [int(i) for i in np.argsort(mse, kind="stable")[:3]]
    run = MethodRunner(run.models, data, neighbours=3)
    mean = run.run("mse-mean", query)
    assert mean.neighbours == nearest and mean.index == nearest[0] == run.run("mse", query).index
    index = model.index_motions.numpy().astype(np.float64)
    np.testing.assert_allclose(mean.normalised, index[nearest].mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(mean.motion, mean.retrieved, atol=1e-9)
    # The executor spreads the mean over the mean length of the episodes it averages, as the model file records them.
    lengths = data_io.read_split(data, "train", model.model.cfg.image_size, len(model.index_motions)).lengths
    assert duration_of(mean, 99) == pytest.approx(lengths[nearest].mean()) == model.file.mean_duration(nearest)
    # Refinement starts from that mean: n = 0 returns it unchanged.
    unchanged = MethodRunner(run.models, data, 0, seed=7, neighbours=3).run("mse-mean-refine", query)
    np.testing.assert_allclose(unchanged.normalised, mean.normalised, atol=1e-6)
    # k = 1 is MSE retrieval itself.
    single = MethodRunner(run.models, data, neighbours=1)
    np.testing.assert_allclose(single.run("mse-mean", query).normalised, single.run("mse", query).normalised, atol=0)


def test_cpp_and_torch_evaluations_agree_and_resume(setup, tmp_path):
    _, data, models = setup
    methods = ["replay", "r2diff-ret", "r2diff-rand", "ste", "cheat-refine"]
    docs = {}
    for engine in ("cpp", "torch"):
        settings = EvalSettings(data=data, methods=methods, engine=engine, seed=7, models=models)
        out = str(tmp_path / f"{engine}.json")
        docs[engine] = evaluate(settings, runner(models, engine, data), out, progress=False)
    for method in methods:
        a, b = (docs[e]["methods"][method]["records"] for e in ("cpp", "torch"))
        assert [r["success"] for r in a] == [r["success"] for r in b], method
        assert [r["retrieved"] for r in a] == [r["retrieved"] for r in b], method
        np.testing.assert_allclose([r["final_distance"] for r in a], [r["final_distance"] for r in b], atol=1e-3)
        assert [r["final_success"] for r in a] == [r["final_success"] for r in b], method
    # The demonstrations themselves succeed (the ceiling): every kept expert episode was a success, and a motion
    # counted at its last step never succeeds more often than at any step.
    assert docs["cpp"]["methods"]["replay"]["success_rate"] == 1.0
    # The results name the start each model file refines (its retrieval rule: the export default here).
    assert docs["cpp"]["retrieval"]["model"] == {"rule": "feature-map-mean", "neighbours": 5, "pool": 4,
                                                 "pooled_maps": "retrieval.pooled_maps"}
    # Every neighbour the start averaged is recorded per start, so its duration is theirs.
    assert all(len(r["neighbours"]) == 5 for r in docs["cpp"]["methods"]["r2diff-ret"]["records"])
    for summary in docs["cpp"]["methods"].values():
        assert 0 <= summary["final_success_rate"] <= summary["success_rate"]

    # A run killed after the first episode resumes to the same records.
    out = str(tmp_path / "cpp.json")
    full = json.loads(Path(out).read_text())
    partial = json.loads(Path(out).read_text())
    for method in methods:
        partial["methods"][method]["records"] = partial["methods"][method]["records"][:1]
    Path(out).write_text(json.dumps(partial))
    settings = EvalSettings(data=data, methods=methods, engine="cpp", seed=7, models=models)
    resumed = evaluate(settings, runner(models, "cpp", data), out, progress=False)

    def strip(records):
        return [{k: v for k, v in r.items() if k != "latency_ms"} for r in records]

    for method in methods:
        assert strip(resumed["methods"][method]["records"]) == strip(full["methods"][method]["records"])
    # Fewer episodes keep the first records; more extend them again to the same records.
    settings.episodes = 1
    first = evaluate(settings, runner(models, "cpp", data), out, progress=False)
    assert all(len(first["methods"][m]["records"]) == 1 for m in methods)
    settings.episodes = None
    extended = evaluate(settings, runner(models, "cpp", data), out, progress=False)
    for method in methods:
        assert strip(extended["methods"][method]["records"]) == strip(full["methods"][method]["records"])
    with pytest.raises(ValueError, match="other settings"):
        evaluate(EvalSettings(data=data, methods=methods, engine="cpp", seed=8, models=models),
                 runner(models, "cpp", data), out, progress=False)
    # The settings name the model files; the digests say they are the same files: one exported again since (here
    # another file copied over it) is refused, and nothing is written.
    assert extended["model_digests"] == model_digests(models) and set(extended["model_digests"]) == {"model", "basic_model"}
    moved = {**models, "model": str(tmp_path / "model.safetensors")}
    shutil.copyfile(models["model"], moved["model"])
    again = str(tmp_path / "again.json")
    evaluate(EvalSettings(data=data, methods=["ste"], engine="cpp", episodes=1, models=moved), runner(moved, "cpp", data),
             again, progress=False)
    shutil.copyfile(models["basic_model"], moved["model"])
    before = Path(again).read_text()
    with pytest.raises(ValueError, match="holds results of another model than the file now at"):
        evaluate(EvalSettings(data=data, methods=["ste"], engine="cpp", episodes=2, models=moved), runner(moved, "cpp", data),
                 again, progress=False)
    assert Path(again).read_text() == before


def test_eval_command_names_bad_input(setup, tmp_path):
    _, data, models = setup
    base = R2DIFF + ["eval", "--data", data, "--out", str(tmp_path / "r.json")]
    cases = [
        (["--model", models["model"], "--methods", "r2diff-ret,nope"], "unknown method"),
        (["--model", models["model"], "--methods", "basic-rand"], "need --basic-model"),
        (["--model", str(tmp_path / "none.safetensors"), "--methods", "ste"], "does not exist"),
    ]
    for extra, message in cases:
        result = subprocess.run(base + extra, capture_output=True, text=True)
        assert result.returncode != 0 and message in result.stderr, (extra, result.stderr[-500:])
    result = subprocess.run(R2DIFF + ["eval", "--data", str(tmp_path / "none.h5"), "--model", models["model"],
                                      "--methods", "ste", "--out", str(tmp_path / "r.json")], capture_output=True, text=True)
    assert result.returncode != 0 and "no such dataset" in result.stderr


def test_suite_runs_every_stage_writes_tables_and_resumes(setup, tmp_path):
    root, data, _ = setup
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    os.symlink(data, data_dir / "reach-v3.h5")
    command = R2DIFF + ["suite", "--tasks", "reach-v3", "--out", str(tmp_path / "work"), "--data-dir", str(data_dir),
                        "--results", str(tmp_path / "results"), "--train-episodes", "11", "--val-episodes", "0", "--test-episodes", "3",
                        "--eval-episodes", "2", "--iterations", "2", "--batch-size", "4", "--jobs", "1",
                        "--sweep-n-tasks", "reach-v3", "--sweep-schedule-tasks", "reach-v3", "--schedule-variants", "N100,rank5",
                        "--baseline-tasks", "reach-v3", "--baselines", "vinn", "--vinn-iterations", "2", "--vinn-flags", "--batch-size 4",
                        "--demonstration-tasks", "reach-v3", "--demonstration-sizes", "5", "--demonstration-baseline", "vinn",
                        "--basic-same-start", "--ship", "reach-v3", "--ship-dir", str(tmp_path / "ship")]
    env = dict(os.environ, MUJOCO_GL="egl")
    first = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert first.returncode == 0, first.stderr[-3000:]
    shipped = tmp_path / "ship" / "reach-v3.safetensors"
    assert shipped.read_bytes() == (tmp_path / "work" / "reach-v3" / "r2diff.safetensors").read_bytes()
    # --report-only rewrites the tables and ships nothing.
    shipped.unlink()
    report_only = subprocess.run(command + ["--report-only"], capture_output=True, text=True, env=env, timeout=300)
    assert report_only.returncode == 0 and not shipped.exists(), report_only.stderr[-3000:]
    result = json.loads((tmp_path / "work" / "reach-v3" / "eval.json").read_text())
    assert result["methods"]["replay"]["episodes"] == 2
    table = (tmp_path / "results" / "README.md").read_text()
    rate = 100 * result["methods"]["r2diff-ret"]["success_rate"]
    assert f"| R2-Diff (ret) | {rate:.0f} | {rate:.0f} |" in table
    final = 100 * result["methods"]["r2diff-ret"]["final_success_rate"]
    last_step = table.split("Success at the last step", 1)[1]
    assert f"| R2-Diff (ret) | {final:.0f} | {final:.0f} |" in last_step.split("\n\n", 2)[1]
    assert result["executor"] == {"motion_point": "mocap", "mode": "commanded"}
    assert "motions of the mocap, executor mode commanded (reach-v3)" in table
    assert (tmp_path / "results" / "success.png").stat().st_size > 0
    assert len(list((tmp_path / "results" / "overlays").glob("reach-v3-test-*.png"))) == 2
    summary = json.loads((tmp_path / "results" / "results.json").read_text())
    assert summary["tasks"]["reach-v3"]["r2diff-ret"]["success_rate"] == result["methods"]["r2diff-ret"]["success_rate"]
    check = json.loads((tmp_path / "work" / "reach-v3" / "denoise-check.json").read_text())
    assert summary["denoise_check"]["reach-v3"] == check and "## Refining the ground truth" in table
    assert "## Targets of the refinement" in table and summary["targets"][0]["target"].startswith("R2-Diff (ret) >= Retrieval only (STE)")
    # Both sweeps ran: n at 0, N/4, N/2, 3N/4, N, and the chosen N and rank variants, each in its table.
    assert list(summary["sweeps"]["reach-v3 n"]) == ["0", "250", "500", "750", "1000"]
    variants = summary["sweeps"]["reach-v3 schedule"]
    assert list(variants) == ["N = 1000, rank 1 (main)", "N = 100, rank 1", "N = 1000, rank 5"]
    n100 = json.loads((tmp_path / "work" / "reach-v3" / "sweep-N100.json").read_text())["methods"]["r2diff-ret"]
    assert variants["N = 100, rank 1"]["success_rate"] == n100["success_rate"]
    assert f"| N = 100, rank 1 | {variants['N = 100, rank 1']['alpha_bar_N']:.4f} | {100 * n100['success_rate']:.0f} |" in table
    from r2diff.model.export import load_model_file

    assert load_model_file(str(tmp_path / "work" / "reach-v3" / "r2diff-N100.safetensors")).schedule.steps == 100
    # Resume: a second run finds every stage done (no new export, eval results untouched).
    model = tmp_path / "work" / "reach-v3" / "r2diff.safetensors"
    stamp = model.stat().st_mtime
    second = subprocess.run(command, capture_output=True, text=True, env=env, timeout=900)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "export" not in second.stdout and "denoise-check" not in second.stdout and model.stat().st_mtime == stamp
    assert json.loads((tmp_path / "work" / "reach-v3" / "eval.json").read_text())["methods"] == result["methods"]
    # DDIM-10 against DDPM for R2-Diff (ret): its own results file and table.
    ddim = json.loads((tmp_path / "work" / "reach-v3" / "ddim-10.json").read_text())
    assert ddim["settings"]["sampler"] == "ddim" and ddim["settings"]["ddim_steps"] == 10
    assert summary["sampler"]["reach-v3"]["ddim-10"]["success_rate"] == ddim["methods"]["r2diff-ret"]["success_rate"]
    assert "## DDPM against DDIM-10, R2-Diff (ret)" in table
    # The MSE-mean start and its refinement: a results file of their own, merged into the tables.
    means = json.loads((tmp_path / "work" / "reach-v3" / "retrieval-mean.json").read_text())
    assert means["settings"]["neighbours"] == 5 and set(means["methods"]) == {"mse-mean", "mse-mean-refine"}
    rate = 100 * means["methods"]["mse-mean-refine"]["success_rate"]
    assert f"| R2-Diff refining the MSE mean of 5 | {rate:.0f} | {rate:.0f} |" in table
    assert summary["tasks"]["reach-v3"]["mse-mean"]["success_rate"] == means["methods"]["mse-mean"]["success_rate"]
    # Basic diffusion refining R2-Diff's start: its own results file, its row in the tables.
    same = json.loads((tmp_path / "work" / "reach-v3" / "basic-same-start.json").read_text())["methods"]["basic-same-start"]
    assert summary["tasks"]["reach-v3"]["basic-same-start"]["success_rate"] == same["success_rate"]
    assert f"| Basic diffusion (ret), R2-Diff's start | {100 * same['success_rate']:.0f} |" in table
    # Another machine that has only the results directory (no datasets, no work directory) takes the
    # finished task from its record and writes the same tables.
    records = tmp_path / "results" / "runs" / "reach-v3"
    assert sorted(p.name for p in records.iterdir()) == ["baseline-vinn.json", "basic-same-start.json", "demonstrations-5.json",
                                                         "diffusion.json", "sweep-n.json", "sweep-schedule.json"]
    baseline = json.loads((records / "baseline-vinn.json").read_text())
    assert set(baseline["files"]) == {"eval-vinn.json", "training-vinn.json"}
    assert baseline["files"]["training-vinn.json"]["vinn"]["iterations"] == 2
    assert summary["tasks"]["reach-v3"]["vinn"]["episodes"] == 2  # the baseline's rows join the tables
    record = json.loads((records / "diffusion.json").read_text())
    assert {"eval.json", "retrieval-mean.json", "ddim-10.json", "denoise-check.json", "training.json"} <= set(record["files"])
    assert len(record["commit"]) == 40 and record["options"]["iterations"] == 2
    # Per-episode records as compact columns, which give the records back.
    from r2diff.evaluation.suite import expand_results

    compact = record["files"]["eval.json"]
    assert compact["compact"] and "records" not in compact["methods"]["r2diff-ret"]
    assert [r["success"] for r in expand_results(compact)["methods"]["r2diff-ret"]["records"]] == \
        [r["success"] for r in result["methods"]["r2diff-ret"]["records"]]
    training = record["files"]["training.json"]
    assert training["r2diff"]["iterations"] == 2 and training["r2diff"]["plateau"] is None  # one validation loss
    elsewhere = [str(tmp_path / "other") if a in (str(tmp_path / "work"), str(data_dir)) else a for a in command]
    third = subprocess.run(elsewhere, capture_output=True, text=True, env=env, timeout=900)
    assert third.returncode == 0, third.stderr[-3000:]
    assert all(f"{part} finished earlier" in third.stdout
               for part in ("diffusion", "basic-same-start", "baseline-vinn", "sweep-n", "sweep-schedule", "demonstrations-5"))
    assert "train" not in third.stdout and not (tmp_path / "other" / "reach-v3.h5").exists()
    def without_command(text):
        return [line for line in text.splitlines() if not line.startswith("r2diff suite")]

    assert without_command((tmp_path / "results" / "README.md").read_text()) == without_command(table)
    # The demonstration sweep: R2-Diff (ret), Basic diffusion (rand) and VINN trained on the first 5 demonstrations,
    # on the same test starts, beside the full runs' 11; the comparison report tabulates it and the paper's sweeps.
    e5 = json.loads((tmp_path / "work" / "reach-v3" / "demonstrations-5.json").read_text())
    assert set(e5["methods"]) == {"r2diff-ret", "basic-rand"} and e5["methods"]["r2diff-ret"]["episodes"] == 2
    assert load_model_file(str(tmp_path / "work" / "reach-v3" / "r2diff-E5.safetensors")).index_durations.shape[0] == 5
    comparison = subprocess.run(elsewhere + ["--report-only", "--report", "comparison"], capture_output=True, text=True, env=env,
                                timeout=300)
    assert comparison.returncode == 0, comparison.stderr[-3000:]
    summary = json.loads((tmp_path / "results" / "results.json").read_text())
    sweep = summary["demonstrations"]["reach-v3"]
    assert sweep["r2diff-ret"]["5"]["successes"] == e5["methods"]["r2diff-ret"]["successes"]
    assert sweep["r2diff-ret"]["11"]["successes"] == result["methods"]["r2diff-ret"]["successes"] and "5" in sweep["vinn"]
    assert list(summary["sweeps"]["reach-v3 n"]) == ["0", "250", "500", "750", "1000"]
    assert list(summary["sweeps"]["reach-v3 schedule"]) == ["N = 1000, rank 1 (main)", "N = 100, rank 1", "N = 1000, rank 5"]
    table = (tmp_path / "results" / "README.md").read_text()
    assert "## Start step n of R2-Diff (ret)" in table and "## Diffusion steps N and neighbour rank k, reach-v3" in table
    assert "| task | method | E = 5 | E = 11 |" in table and (tmp_path / "results" / "demonstrations.png").stat().st_size > 0
    # A record made under other options is not reused.
    from r2diff.evaluation.suite import SuiteOptions, TaskRun, restore_part, task_parts

    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path / "x"), data_dir="", results=str(tmp_path / "results"),
                        train_episodes=11, val_episodes=0, test_episodes=3, eval_episodes=2, iterations=2, batch_size=4,
                        sweep_n_tasks=("reach-v3",), sweep_schedule_tasks=("reach-v3",))
    diffusion = task_parts(TaskRun("reach-v3", opts, command_line))[0][0]
    assert restore_part(opts, "reach-v3", diffusion, str(tmp_path / "x"))
    restored = json.loads((tmp_path / "x" / "eval.json").read_text())["methods"]["r2diff-ret"]
    assert {k: v for k, v in restored.items() if k != "records"} == {k: v for k, v in result["methods"]["r2diff-ret"].items() if k != "records"}
    assert [r["episode"] for r in restored["records"]] == [r["episode"] for r in result["methods"]["r2diff-ret"]["records"]]
    opts.iterations = 3
    assert not restore_part(opts, "reach-v3", task_parts(TaskRun("reach-v3", opts, command_line))[0][0], str(tmp_path / "x"))
    # --report-only of other options reports no row of the run directory's results, which no record of them holds.
    i = command.index("--iterations")
    other = command[:i + 1] + ["3"] + command[i + 2:] + ["--report-only"]
    report_other = subprocess.run(other, capture_output=True, text=True, env=env, timeout=300)
    assert report_other.returncode == 0, report_other.stderr[-3000:]
    assert "diffusion finished earlier" not in report_other.stdout
    assert "r2diff-ret" not in json.loads((tmp_path / "results" / "results.json").read_text())["tasks"].get("reach-v3", {})
    assert (tmp_path / "work" / "reach-v3" / "eval.json").is_file()  # the run directory is left as it was


@pytest.mark.parametrize("losses, plateau", [((1.0, 0.9, 0.8, 0.7, 0.65), False), ((1.0, 0.8, 0.7, 0.699, 0.695), True),
                                             ((1.0, float("nan")), False)])
def test_training_summary_judges_the_plateau_on_the_last_fifth_of_the_validation_loss(tmp_path, losses, plateau):
    from r2diff.evaluation.suite import training_summary

    rows = ["iteration,loss,val_loss,elapsed_s"] + [f"{100 * (i + 1)},1,{v},{60 * (i + 1)}" for i, v in enumerate(losses)]
    (tmp_path / "train.csv").write_text("\n".join(rows) + "\n")
    summary = training_summary(str(tmp_path))
    assert summary["plateau"] is plateau and summary["iterations"] == 100 * len(losses)
    assert summary["minutes"] == len(losses)
    assert training_summary(str(tmp_path / "missing")) == {}


def test_the_suite_evaluates_anew_the_results_of_a_baseline_trained_further(tmp_path):
    """A baseline part run again under more iterations resumes its run directory: the results file of the shorter
    run (which eval refuses to resume, its checkpoint's digest changed) is made again; that of the same checkpoint
    resumes."""
    from r2diff.evaluation.harness import model_digests
    from r2diff.evaluation.suite import made_with_other_models

    run_dir = tmp_path / "vinn"
    run_dir.mkdir()
    (run_dir / "checkpoint.pt").write_bytes(b"470 iterations")
    models = {"vinn_run": str(run_dir)}
    results = tmp_path / "eval-vinn.json"
    results.write_text(json.dumps({"methods": {}, "model_digests": model_digests(models)}))
    assert not made_with_other_models(str(results), models)
    (run_dir / "checkpoint.pt").write_bytes(b"1800 iterations")
    assert made_with_other_models(str(results), models)


@pytest.mark.parametrize("steps", [1, 2, 7, 30, 1000])
def test_denoise_check_bands_partition_the_steps(steps):
    from r2diff.evaluation.denoise_check import noise_bands

    covered = [n for lo, hi in noise_bands(steps) for n in range(lo, hi + 1)]
    assert covered == list(range(1, steps + 1))


def test_denoise_check_refines_ground_truth_and_names_bad_input(setup, tmp_path):
    _, data, models = setup
    out = tmp_path / "check.json"
    result = subprocess.run(R2DIFF + ["denoise-check", "--model", models["model"], "--data", data, "--split", "test",
                                      "--start-steps", "1,30", "--out", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "ground truth noised to n and refined" in result.stdout
    r = json.loads(out.read_text())
    assert r["episodes"] == 3 and r["steps"] == 30
    assert [b["steps"] for b in r["bands"]][0][0] == 1 and r["bands"][-1]["steps"][1] == 30
    assert all(np.isfinite(b["eps_abs_error"]) and b["eps_abs_error"] > 0 for b in r["bands"])
    one, full = r["round_trips"]
    # One step of noise and refinement keeps the ground truth near (an untrained tiny denoiser moves it by
    # about sqrt(beta_1) per coordinate); thirty steps of it move it much further.
    assert one["start_step"] == 1 and one["position_error_m"] < 0.02
    assert full["position_error_m"] > 5 * one["position_error_m"]
    assert "feature-map-mean start (k = 5, pool 4) against the demonstration" in result.stdout
    assert r["retrieval"]["start_step"] == 15 and r["retrieval"]["retrieved"]["position_error_m"] > 0
    assert (r["retrieval"]["rule"], r["retrieval"]["neighbours"], r["retrieval"]["pool"]) == ("feature-map-mean", 5, 4)
    # The retrieval rules' starts are the eval methods' motions (another implementation of the same retrieval).
    from r2diff.data import storage
    from r2diff.evaluation.harness import motion_errors

    rules = {(x["rule"], x["neighbours"]): x for x in r["retrieval_rules"]}
    assert sorted(k for rule, k in rules if rule == "mse-mean") == [1, 3, 5, 10]
    camera = storage.read_camera(data)
    run = MethodRunner({"model": DiffusionModel(models["model"])}, data)
    assert "Cheat start (the training motion nearest the demonstration)" in result.stdout
    assert r["cheat"]["start_step"] == 15 and np.isfinite(r["cheat"]["refined"]["position_error_m"])
    for method, figures in (("r2diff-start", r["retrieval"]["retrieved"]), ("ste", rules[("ste", 1)]), ("cheat", r["cheat"]["retrieved"])):
        errs = [motion_errors(run.run(method, q).motion, q.truth, camera) for q in queries(data)]
        assert figures["position_error_m"] == pytest.approx(np.mean([e["position_error"] for e in errs]), rel=1e-5)
    for k in (1, 3):
        run = MethodRunner({"model": DiffusionModel(models["model"])}, data, neighbours=k)
        errs = [motion_errors(run.run("mse-mean", q).motion, q.truth, camera) for q in queries(data)]
        for key in ("position_error", "roughness"):
            assert rules[("mse-mean", k)][f"{key}_m"] == pytest.approx(np.mean([e[key] for e in errs]), rel=1e-5)
    assert "mse-mean k =  3" in result.stdout
    # The pixels rule, recomputed in numpy: 2 x 2 blocks of the 32-pixel images averaged to 16 x 16 cells, depth
    # clipped as the network clips it, each cell standardised over the training images, Euclidean nearest.
    from r2diff.model import data as data_io
    from r2diff.model.export import load_model_file

    model_file = load_model_file(models["model"])
    size, clip = model_file.model.cfg.image_size, model_file.model.cfg.depth_clip

    def cells(split) -> np.ndarray:
        x = split.images.numpy().astype(np.float64)
        x[:, 3] = np.minimum(x[:, 3], clip) if clip else x[:, 3]
        return x.reshape(len(x), 4, 16, size // 16, 16, size // 16).mean(axis=(3, 5)).reshape(len(x), -1)

    train = cells(data_io.read_split(data, "train", size, len(model_file.index_motions)))
    test_split = data_io.read_split(data, "test", size)
    mean, std = train.mean(0), np.maximum(train.std(0, ddof=1), 1e-3)
    standardised_test, standardised_train = (cells(test_split) - mean) / std, (train - mean) / std
    nearest = np.linalg.norm(standardised_test[:, None] - standardised_train[None], axis=-1).argsort(1, kind="stable")
    index = model_file.normaliser.denormalise(model_file.index_motions.numpy().astype(np.float64))
    for k in (1, 3):
        errs = [motion_errors(index[order[:k]].mean(0), truth, camera) for order, truth in zip(nearest, test_split.motions)]
        assert rules[("pixels-mean", k)]["position_error_m"] == pytest.approx(np.mean([e["position_error"] for e in errs]), rel=1e-4)
        # eval's pixels-mean method retrieves the same starts
        run = MethodRunner({"model": DiffusionModel(models["model"])}, data, neighbours=k)
        assert [run.run("pixels-mean", q).neighbours for q in queries(data)] == [order[:k].tolist() for order in nearest]
    assert "pixels-mean k =  5" in result.stdout
    bad = subprocess.run(R2DIFF + ["denoise-check", "--model", models["model"], "--data", data, "--split", "test", "--start-steps", "31"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "outside 1..N = 30" in bad.stderr
    missing = subprocess.run(R2DIFF + ["denoise-check", "--model", str(tmp_path / "none.safetensors"), "--data", data],
                             capture_output=True, text=True)
    assert missing.returncode != 0 and "none.safetensors" in missing.stderr
    # A model trained on the whole train split has no validation episodes, and says so.
    no_val = subprocess.run(R2DIFF + ["denoise-check", "--model", models["model"], "--data", data], capture_output=True, text=True)
    assert no_val.returncode != 0 and "no validation episodes" in no_val.stderr


def test_denoise_check_on_the_held_out_validation_episodes(setup, tmp_path):
    _, data, _ = setup
    run, model = str(tmp_path / "run"), str(tmp_path / "val.safetensors")
    train(TrainOptions(data=data, out=run, iterations=2, batch_size=4, checkpoint_every=2, diffusion_steps=30,
                       progress=False, model_overrides=dict(TINY, motion_basis=20, motion_conv_kernel=5), lower_beta0=True,
                       val_episodes=3))
    export_run(run, data, model)
    from r2diff import _engine

    _engine.Predictor(model)  # loading runs the file's self-test: the engine's motion convolution equals PyTorch's
    out = tmp_path / "val.json"
    result = subprocess.run(R2DIFF + ["denoise-check", "--model", model, "--data", data, "--out", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    r = json.loads(out.read_text())
    # Trained on the first 8 train episodes; the last 3 are the validation split.
    assert r["split"] == "validation" and r["episodes"] == 3 and r["motion_basis"] == 20 and r["motion_conv_kernel"] == 5
    assert "demonstrations projected onto the basis" in result.stdout
    assert 0 < r["basis"]["position_error_m"] < 0.005  # 20 DCT terms hold a reach motion to millimetres
    for trip in r["round_trips"]:
        assert np.isfinite(trip["position_error_m"]) and np.isfinite(trip["roughness_m"])

    # A file that keeps 3 DCT terms of each correction (export --correction-terms): the engine's refinement equals
    # PyTorch's at load, and denoise-check's sweep from the same refinements gives the plain file's figures at
    # K = 0 (the whole correction) and the kept file's at K = 3.
    kept = str(tmp_path / "kept.safetensors")
    exported = subprocess.run(R2DIFF + ["export", run, "--data", data, "--out", kept, "--correction-terms", "3"],
                              capture_output=True, text=True)
    assert exported.returncode == 0, exported.stderr
    assert "keeping 3 DCT terms of its correction" in exported.stdout
    _engine.Predictor(kept)
    sweep_out = tmp_path / "sweep.json"
    result = subprocess.run(R2DIFF + ["denoise-check", "--model", model, "--data", data, "--correction-terms", "0,3",
                                      "--out", str(sweep_out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "keeping the first K DCT terms" in result.stdout
    sweep = json.loads(sweep_out.read_text())["correction_sweep"]
    assert [row["terms"] for row in sweep] == [0, 3]
    assert sweep[0]["refined"] == r["retrieval"]["refined"] and sweep[0]["round_trips"] == r["round_trips"]
    check_kept = tmp_path / "kept.json"
    assert subprocess.run(R2DIFF + ["denoise-check", "--model", kept, "--data", data, "--out", str(check_kept)]).returncode == 0
    k = json.loads(check_kept.read_text())
    assert k["correction_terms"] == 3 and k["retrieval"]["refined"] == sweep[1]["refined"]
    assert k["round_trips"] == sweep[1]["round_trips"]
    bad = subprocess.run(R2DIFF + ["export", run, "--data", data, "--out", str(tmp_path / "x.safetensors"),
                                   "--correction-terms", "999"], capture_output=True, text=True)
    assert bad.returncode != 0 and "correction_terms must lie in 0..motion_length" in bad.stderr

    # r2diff eval on the same validation episodes: the train split's episodes 8-10, executed from their own seeds.
    import h5py

    out = tmp_path / "val-eval.json"
    result = subprocess.run(R2DIFF + ["eval", "--model", model, "--data", data, "--split", "validation", "--methods", "replay,ste",
                                      "--out", str(out), "--no-progress"], capture_output=True, text=True,
                            env=dict(os.environ, MUJOCO_GL="egl"))
    assert result.returncode == 0, result.stderr[-2000:]
    assert "3 validation starts (train episodes from 8)" in result.stdout
    ev = json.loads(out.read_text())
    with h5py.File(data, "r") as f:
        seeds = [int(s) for s in f["train/seed"][8:]]
    for method in ("replay", "ste"):
        records = ev["methods"][method]["records"]
        assert [r["episode"] for r in records] == [8, 9, 10] and [r["seed"] for r in records] == seeds
    assert ev["settings"]["split"] == "validation" and ev["settings"]["first_episode"] == 8
    # The replayed demonstration is the validation episode's own: its motion error is zero.
    assert all(r["position_error"] == 0 for r in ev["methods"]["replay"]["records"])
    whole = subprocess.run(R2DIFF + ["eval", "--model", setup[2]["model"], "--data", data, "--split", "validation",
                                     "--methods", "ste", "--out", str(tmp_path / "none.json")], capture_output=True, text=True)
    assert whole.returncode != 0 and "none from 11 on for the validation starts" in whole.stderr  # it trained on all 11


def test_each_method_is_executed_over_the_duration_its_model_gives(setup):
    """Replay over its own demo's length; every other method over what the model that made it says: the retrieved
    entry's length from the model file, the rest the index's upper median (the engine's MotionTiming::fallback)."""
    from r2diff.evaluation.harness import duration_of
    from r2diff.evaluation.methods import MethodOutput
    from r2diff.model.export import fallback_duration

    _, data, models = setup
    run = runner(models, "cpp", data)
    query = next(queries(data))
    durations = run.models["model"].file.index_durations
    assert duration_of(run.run("replay", query), 77) == 77.0
    ste = run.run("ste", query)
    assert duration_of(ste, 77) == durations[ste.index]
    assert duration_of(run.run("r2diff-rand", query), 77) == fallback_duration(durations)
    assert duration_of(MethodOutput(np.zeros((4, 10)), np.zeros((4, 10)), None, None, 0.0, None, 61.5), 77) == 61.5


def test_refinement_targets_compare_averages_and_validation_checks():
    from r2diff.evaluation.report import refinement_targets

    averages = {"r2diff-ret": 0.80, "ste": 0.74, "mse": 0.81, "cheat": 0.84, "cheat-refine": 0.98, "basic-rand": 0.70}

    def check(before, after, trip_roughness):
        return {"truth_roughness_m": 0.001, "retrieval": {"start_step": 500, "retrieved": {"position_error_m": before},
                                                          "refined": {"position_error_m": after}},
                "round_trips": [{"start_step": 250, "roughness_m": 0.009}, {"start_step": 500, "roughness_m": trip_roughness}]}

    checks = {f"t{i}-v3": check(0.03, 0.02 if i < 6 else 0.04, 0.0015) for i in range(8)}
    rows = {r["target"]: r for r in refinement_targets(averages, checks)}
    assert rows["R2-Diff (ret) >= Retrieval only (STE) + 5"]["met"]  # 80 >= 74 + 5
    assert not rows["R2-Diff (ret) >= Retrieval only (MSE)"]["met"]
    assert rows["Cheat + R2-Diff refinement >= Cheat retrieval"]["met"]
    assert rows["R2-Diff (ret) >= Basic diffusion (rand) + 10"]["met"]
    lowered = rows["refinement lowers the retrieved start's distance on >= 6 of 8 tasks (validation)"]
    assert lowered["met"] and lowered["measured"] == "6 of 8"
    # The round trip from the deployed start step (500), not another one: 1.5x on every task.
    assert rows["ground-truth round trip's roughness <= 2x the demonstration's (validation, every task)"]["met"]
    checks["t0-v3"]["round_trips"][1]["roughness_m"] = 0.0025
    checks["t1-v3"]["retrieval"]["refined"]["position_error_m"] = 0.05
    rows = {r["target"]: r for r in refinement_targets(averages, checks)}
    assert not rows["refinement lowers the retrieved start's distance on >= 6 of 8 tasks (validation)"]["met"]
    assert "t0 2.5x" in rows["ground-truth round trip's roughness <= 2x the demonstration's (validation, every task)"]["measured"]


def test_refinement_effect_describes_the_starts_refinement_gained():
    from r2diff.evaluation.report import refinement_effect

    def record(success, error, final, rough):
        return {"success": success, "position_error": error, "final_distance": final, "roughness": rough}

    # Start 0 fails retrieved and succeeds refined (gained), start 1 the reverse (lost), start 2 both succeed.
    ste = [record(False, 0.02, 0.10, 0.0004), record(True, 0.01, 0.02, 0.0004), record(True, 0.01, 0.02, 0.0004)]
    refined = [record(True, 0.01, 0.03, 0.0012), record(False, 0.03, 0.09, 0.0012), record(True, 0.01, 0.02, 0.0010)]
    effect = refinement_effect({"t-v3": {"methods": {"ste": {"records": ste}, "r2diff-ret": {"records": refined}}}})["t-v3"]["start"]
    assert effect["method"] == "ste"  # results recorded before r2diff-start measure against STE
    assert (effect["lost"], effect["gained"]) == (1, 1)
    assert effect["error_before"] == pytest.approx(0.04 / 3) and effect["error_after"] == pytest.approx(0.05 / 3)
    assert effect["gained_starts"] == {"position_error_before": 0.02, "position_error_after": 0.01, "final_distance_before": 0.10,
                                       "final_distance_after": 0.03, "roughness_before": 0.0004, "roughness_after": 0.0012}
    # With the model file's own start recorded, refinement is measured against it, not against STE.
    start = [record(True, 0.01, 0.02, 0.0004)] * 3
    effect = refinement_effect({"t-v3": {"methods": {"ste": {"records": ste}, "r2diff-start": {"records": start},
                                                     "r2diff-ret": {"records": refined}}}})["t-v3"]["start"]
    assert (effect["method"], effect["lost"], effect["gained"]) == ("r2diff-start", 1, 0)


def test_a_part_that_needs_r2diff_alone_trains_no_basic_diffusion(tmp_path):
    """On a machine where records restored the diffusion rows, the n sweep trains R2-Diff and chooses for it on
    validation once, and Basic diffusion only when a part asks for it."""
    from r2diff.evaluation.suite import SuiteOptions, TaskRun

    run, trained, chosen = TaskRun("reach-v3", SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=""), command_line), [], []
    run.train_diffusion = lambda name, schedule: trained.append((name, schedule)) or f"{name}.safetensors"
    run.choose_on_validation = lambda name, model: chosen.append(model) or ["choose-n.json"]
    assert run.models("r2diff") == {"r2diff": "r2diff.safetensors"}
    assert trained == [("r2diff", "tuned")] and chosen == ["r2diff.safetensors"]
    assert run.models() == {"r2diff": "r2diff.safetensors", "basic": "basic.safetensors"}
    assert run.models("r2diff") == {"r2diff": "r2diff.safetensors"}
    assert trained == [("r2diff", "tuned"), ("basic", "linear")] and chosen == ["r2diff.safetensors"]
    assert run._choices == ["choose-n.json"]


def test_a_diffusion_model_trained_again_is_compared_with_the_one_its_record_measured(tmp_path, capsys):
    """A sweep on a machine without the run directory trains R2-Diff again: the log says when the file is not the one
    the task's diffusion rows measured, and the n sweep's table marks the rows measured with it."""
    from r2diff.evaluation.report import Report, n_sweep_section
    from r2diff.evaluation.suite import Part, SuiteOptions, TaskRun, diffusion_options, write_part_record

    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path / "runs"), data_dir="", results=str(tmp_path / "results"),
                        sweep_n_tasks=("reach-v3",))
    recorded, retrained = tmp_path / "recorded.safetensors", tmp_path / "retrained.safetensors"
    recorded.write_bytes(b"the model the rows measured")
    retrained.write_bytes(b"another model")
    task_dir = Path(opts.out) / "reach-v3"
    task_dir.mkdir(parents=True)
    (task_dir / "eval.json").write_text(json.dumps({"model_digests": model_digests({"model": str(recorded)})}))
    write_part_record(opts, "reach-v3", Part("diffusion", diffusion_options(opts), lambda: []), str(task_dir), ["eval.json"])

    for model, differs in ((recorded, False), (retrained, True)):
        run = TaskRun("reach-v3", opts, command_line)
        run.train_diffusion = lambda name, schedule, model=model: str(model)
        run.choose_on_validation = lambda name, model: []
        run.models("r2diff")
        said = capsys.readouterr().err
        assert ("is not the model its diffusion record measured" in said) == differs, said

    for n, model in ((0, retrained), (500, recorded)):
        (task_dir / f"sweep-n-{n}.json").write_text(json.dumps({"model_digests": model_digests({"model": str(model)}),
                                                                "methods": {"r2diff-ret": {"success_rate": 0.5}}}))
    report = Report(opts, evals={}, present=[], summary={"sweeps": {}}, checks={})
    table = "\n".join(n_sweep_section(report))
    assert "| reach-v3 | 50 † (n = 0) | 50 (n = 500) |" in table and "†: measured with a model file other than" in table
    (task_dir / "sweep-n-0.json").write_text(json.dumps({"model_digests": model_digests({"model": str(recorded)}),
                                                         "methods": {"r2diff-ret": {"success_rate": 0.5}}}))
    assert "†" not in "\n".join(n_sweep_section(Report(opts, evals={}, present=[], summary={"sweeps": {}}, checks={})))


def test_suite_trains_the_chosen_preset_and_flags_and_records_them_in_the_parts_they_decide(tmp_path):
    from r2diff.cli import build_parser
    from r2diff.evaluation.suite import SuiteOptions, TaskRun, diffusion_options, task_parts

    def stage_commands(opts: SuiteOptions, **train) -> list[list[str]]:
        """The commands train_diffusion's stages run (recorded, not run), each parsed by its command's parser."""
        run, calls = TaskRun("reach-v3", opts, command_line), []
        run.dataset = lambda: "d.h5"
        run.stage = lambda name, command, *extra, **options: calls.append(command_line(command, *extra, **options))
        run.stage.command_line = command_line
        run.train_diffusion("r2diff", "tuned", **train)
        for args in calls:
            build_parser(args[0]).parse_args(args)
        return calls

    base = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=str(tmp_path))
    args, export = stage_commands(base)
    assert args[args.index("--preset") + 1] == "cpu" and args[args.index("--limit-episodes") + 1] == "400"
    assert export[:2] == ["export", str(tmp_path / "reach-v3" / "r2diff")]
    recorded = diffusion_options(base)
    assert recorded["preset"] == "cpu" and recorded["train_flags"] == [] and recorded["retrieval"] == "feature-map-mean"
    mid = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=str(tmp_path), preset="mid",
                       train_flags=("--motion-conv", "5"))
    args, _ = stage_commands(mid, episodes=25, variant={"rank": 5})
    # The user's flags after the suite's, then the variant's, which win over both.
    assert args[args.index("--preset") + 1] == "mid" and args[-5:] == ["--motion-conv", "5", "--rank", "5", "--lower-beta0"]
    assert args[args.index("--limit-episodes") + 1] == "25"
    assert diffusion_options(mid) == {**recorded, "preset": "mid", "train_flags": ["--motion-conv", "5"]}
    # A baseline's part does not depend on the diffusion models' options; each phase holds its own parts.
    full = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=str(tmp_path), baseline_tasks=("reach-v3",),
                        baselines=("dp", "vinn"), baseline_iterations={"dp": 5, "vinn": 6}, demonstration_tasks=("reach-v3",),
                        demonstration_sizes=(25, 50), demonstration_baseline="vinn")
    phases = task_parts(TaskRun("reach-v3", full, command_line))
    assert [[p.name for p in phase] for phase in phases] == [["diffusion"], ["baseline-dp", "baseline-vinn"],
                                                             ["demonstrations-25", "demonstrations-50"]]
    # Basic diffusion from R2-Diff's start: a phase of its own after the diffusion rows, whose record it leaves as it was.
    same = task_parts(TaskRun("reach-v3", SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=str(tmp_path),
                                                       basic_same_start=True), command_line))
    assert [[p.name for p in phase] for phase in same] == [["diffusion"], ["basic-same-start"], [], []]
    assert same[0][0].options == same[1][0].options == recorded
    assert phases[1][0].options == {"train_episodes": 400, "val_episodes": 100, "test_episodes": 100, "eval_episodes": 50,
                                    "iterations": 5, "cap_minutes": None, "flags": []}
    assert phases[2][1].options["episodes"] == 50 and phases[2][1].options["baseline_iterations"] == 6


def validated_run(root, data: str, task_dir: str = "reach-v3"):
    """A 2-iteration R2-Diff run holding out 3 validation episodes, and its model file, in ROOT/task_dir: what the
    suite's choices on validation start from."""
    folder = root / task_dir
    folder.mkdir(exist_ok=True)
    run, model = str(folder / "r2diff"), str(folder / "r2diff.safetensors")
    train(TrainOptions(data=data, out=run, iterations=2, batch_size=4, checkpoint_every=2, diffusion_steps=30,
                       progress=False, model_overrides=TINY, lower_beta0=True, val_episodes=3))
    export_run(run, data, model)
    return folder, run, model


def test_choose_start_step_takes_the_most_validation_successes_and_breaks_ties_towards_half():
    from r2diff.evaluation.suite import choose_start_step, start_step_candidates

    assert start_step_candidates(1000) == [250, 500, 750, 1000] and start_step_candidates(2) == [0, 1, 2]
    wins = lambda *counts: {n: {"successes": c} for n, c in zip((250, 500, 750, 1000), counts)}
    assert choose_start_step(wins(40, 47, 52, 55), 1000) == 1000
    assert choose_start_step(wins(45, 54, 52, 53), 1000) == 500
    assert choose_start_step(wins(100, 100, 100, 100), 1000) == 500  # all tied: the paper's N/2
    assert choose_start_step(wins(60, 50, 50, 60), 1000) == 250  # tied at equal distance from N/2: the smaller


def test_suite_chooses_the_start_step_on_validation_and_writes_it_into_the_model(setup, tmp_path):
    from r2diff.evaluation.suite import Stage, SuiteOptions, choose_refine_step, choose_start_step
    from r2diff.model.export import load_model_file

    _, data, _ = setup
    _, run, model = validated_run(tmp_path, data, task_dir="")
    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results="", val_episodes=3, choose_n=True)
    chosen = choose_refine_step(Stage(str(tmp_path), command_line), run, str(tmp_path), data, model, opts)
    record = json.loads((tmp_path / "choose-n.json").read_text())
    assert record["chosen"] == chosen and list(record["validation"]) == ["7", "15", "22", "30"]
    validation = {}
    for n in (7, 15, 22, 30):
        ev = json.loads((tmp_path / f"validate-n-{n}.json").read_text())
        assert ev["settings"]["split"] == "validation" and ev["settings"]["start_step"] == n
        validation[n] = ev["methods"]["r2diff-ret"]
        assert record["validation"][str(n)]["successes"] == validation[n]["successes"] and validation[n]["episodes"] == 3
    assert chosen == choose_start_step(validation, 30)
    assert load_model_file(model).refine_step == chosen  # what eval, denoise-check and a shipped file start from


def sweep_row(terms: int, refined_mm: float, *round_trip_mm: float) -> dict:
    return {"terms": terms, "refined": {"position_error_m": refined_mm / 1000},
            "round_trips": [{"start_step": n, "roughness_m": r / 1000} for n, r in zip((250, 500), round_trip_mm)]}


def test_choose_correction_takes_the_nearest_refinement_among_the_smooth_ones():
    from r2diff.evaluation.suite import choose_correction

    check = lambda *rows: {"truth_roughness_m": 0.001, "correction_sweep": list(rows)}
    # The whole correction (0) is nearest but 24x as rough: the nearest of the smooth ones wins.
    assert choose_correction(check(sweep_row(0, 37.2, 24, 24), sweep_row(2, 38.5, 1.0, 1.0),
                                   sweep_row(4, 36.7, 1.0, 1.9), sweep_row(6, 36.6, 1.2, 2.1))) == 4
    assert choose_correction(check(sweep_row(0, 30, 1.5, 1.5), sweep_row(4, 31, 1.0, 1.0))) == 0  # smooth enough
    assert choose_correction(check(sweep_row(2, 31, 1, 1), sweep_row(4, 31, 1, 1))) == 2  # a tie: the smaller K'
    # None within 2x: the smoothest, whatever its distance.
    assert choose_correction(check(sweep_row(0, 30, 9, 9), sweep_row(2, 40, 3, 2.5), sweep_row(4, 35, 4, 4))) == 2
    with pytest.raises(ValueError, match="no correction sweep"):
        choose_correction(check())


def test_suite_chooses_the_correction_terms_on_validation_writes_them_into_the_model_and_reports_them(setup, tmp_path):
    from r2diff.evaluation.denoise_check import check
    from r2diff.evaluation.report import write_report
    from r2diff.evaluation.suite import (CORRECTION_CANDIDATES, Stage, SuiteOptions, choose_correction,
                                         choose_correction_terms, export_with)
    from r2diff.model.export import load_model_file

    _, data, _ = setup
    task_dir, run, model = validated_run(tmp_path, data)
    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=str(tmp_path / "results"),
                        val_episodes=3, choose_correction=True)
    stage = Stage(str(task_dir), command_line)
    chosen = choose_correction_terms(stage, run, str(task_dir), data, model, opts)
    record = json.loads((task_dir / "choose-correction.json").read_text())
    # The record is the rule applied to denoise-check's own sweep, recomputed here from the model file.
    sweep = check(model, data, 3, None, 0, "validation", correction_terms=list(CORRECTION_CANDIDATES))
    assert chosen == record["chosen"] == choose_correction(sweep) and record["validation_episodes"] == 3
    assert list(record["candidates"]) == [str(k) for k in CORRECTION_CANDIDATES]
    for row in sweep["correction_sweep"]:
        np.testing.assert_allclose(record["candidates"][str(row["terms"])]["refined_position_error_m"],
                                   row["refined"]["position_error_m"], rtol=1e-6)
    assert load_model_file(model).model.cfg.correction_terms == chosen
    # A later choice (here the start step, as --choose-n does) keeps the chosen K' in the file.
    export_with(stage, "export-n", run, data, model, refine_step=7)
    reloaded = load_model_file(model)
    assert reloaded.refine_step == 7 and reloaded.model.cfg.correction_terms == chosen
    # The report's section: one cell per candidate, the chosen K'.
    rates = {"episodes": 4, "successes": 2, "success_rate": 0.5, "final_success_rate": 0.25, "mean_final_distance": 0.1, "latency_ms_median": 1.0,
             "mean_position_error": 0.01, "mean_roughness": 0.001, "records": []}
    (task_dir / "eval.json").write_text(json.dumps({"methods": {"r2diff-ret": rates, "ste": rates}}))
    summary = write_report(opts, "r2diff suite")
    table = (tmp_path / "results" / "README.md").read_text()
    assert summary["chosen_correction_terms"]["reach-v3"] == record and "## Kept correction terms K' chosen on validation" in table
    label = "whole" if chosen == 0 else str(chosen)
    row = next(line for line in table.splitlines() if line.startswith("| reach-v3 |") and line.endswith(f"| {label} |"))
    assert row.count(" mm") == 1 + len(CORRECTION_CANDIDATES)
    assert summary["final_step_averages"]["r2diff-ret"] == 0.25


def test_choose_retrieval_takes_the_most_validation_successes_and_ties_to_the_learned_rule():
    from r2diff.evaluation.suite import choose_retrieval

    def wins(learned, ste, pixels):
        return {"feature-map-mean": {"successes": learned}, "ste": {"successes": ste}, "pixels-mean": {"successes": pixels}}

    assert choose_retrieval(wins(62, 60, 99)) == "pixels-mean"
    assert choose_retrieval(wins(61, 94, 57)) == "ste"
    assert choose_retrieval(wins(93, 80, 90)) == "feature-map-mean"
    assert choose_retrieval(wins(75, 75, 75)) == "feature-map-mean"  # a tie: the learned rule, the export default
    assert choose_retrieval(wins(70, 75, 75)) == "ste"  # then the paper's rule
    # Records written before STE was a candidate hold two rules; the choice among them is unchanged.
    assert choose_retrieval({"feature-map-mean": {"successes": 62}, "pixels-mean": {"successes": 99}}) == "pixels-mean"


def test_suite_chooses_the_retrieval_rule_on_validation_keeps_the_earlier_choices_and_reports_it(setup, tmp_path):
    from r2diff.evaluation.comparison import write_comparison_report
    from r2diff.evaluation.suite import Stage, SuiteOptions, choose_retrieval, choose_retrieval_rule, export_with
    from r2diff.model.export import load_model_file

    _, data, _ = setup
    task_dir, run, model = validated_run(tmp_path, data)
    stage = Stage(str(task_dir), command_line)
    export_with(stage, "export-choices", run, data, model, refine_step=7, correction_terms=2)  # as K' and n chose
    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir="", results=str(tmp_path / "results"),
                        val_episodes=3, choose_retrieval=True)
    chosen = choose_retrieval_rule(stage, run, str(task_dir), data, model, opts)
    record = json.loads((task_dir / "choose-retrieval.json").read_text())
    validation = {}
    for rule in ("feature-map-mean", "ste", "pixels-mean"):
        candidate = load_model_file(str(task_dir / f"retrieval-{rule}.safetensors"))
        assert candidate.retrieval.name == rule and (candidate.refine_step, candidate.model.cfg.correction_terms) == (7, 2)
        ev = json.loads((task_dir / f"validate-retrieval-{rule}.json").read_text())
        assert ev["settings"]["split"] == "validation" and ev["methods"]["r2diff-ret"]["episodes"] == 3
        validation[rule] = ev["methods"]["r2diff-ret"]
        assert record["validation"][rule]["successes"] == validation[rule]["successes"]
    assert chosen == record["chosen"] == choose_retrieval(validation)
    written = load_model_file(model)
    assert written.retrieval.name == chosen and (written.refine_step, written.model.cfg.correction_terms) == (7, 2)
    # Resumed, nothing is exported or evaluated again.
    stamps = {p.name: p.stat().st_mtime for p in task_dir.iterdir() if p.name.startswith(("retrieval-", "validate-"))}
    assert choose_retrieval_rule(stage, run, str(task_dir), data, model, opts) == chosen
    assert stamps == {p.name: p.stat().st_mtime for p in task_dir.iterdir() if p.name.startswith(("retrieval-", "validate-"))}
    # A later re-export keeps the chosen rule; the comparison report lists the choice.
    export_with(stage, "export-n", run, data, model, refine_step=15)
    assert load_model_file(model).retrieval.name == chosen
    rates = {"episodes": 4, "successes": 2, "success_rate": 0.5, "latency_ms_median": 1.0}
    (task_dir / "eval.json").write_text(json.dumps({"methods": {"r2diff-ret": rates}}))
    summary = write_comparison_report(opts, "r2diff suite")
    assert summary["choices"]["reach-v3"]["retrieval"] == chosen
    table = (tmp_path / "results" / "README.md").read_text()
    assert "## Choices made on validation" in table
    section = table.split("## Choices made on validation")[1]
    row = next(line for line in section.splitlines() if line.startswith("| reach |"))
    cells = [f"{100 * record['validation'][rule]['success_rate']:.0f}" for rule in ("feature-map-mean", "ste", "pixels-mean")]
    assert "| task | K' | n | feature-map-mean (validation) | ste (validation) | pixels-mean (validation) | retrieval |" in section
    assert row == f"| reach | 2 | 7 | {' | '.join(cells)} | {chosen} |"


def test_suite_evaluates_a_model_file_exported_again_since_its_results_anew(tmp_path, monkeypatch):
    """eval resumes by settings, which name the model file but not its contents: the suite drops results older than
    the model file they were made with, and keeps those that are newer."""
    from r2diff.evaluation.suite import SuiteOptions, TaskRun

    run = TaskRun("reach-v3", SuiteOptions(tasks=["reach-v3"], out=str(tmp_path), data_dir=str(tmp_path), results=""),
                  command_line)
    seen = []
    run.stage = lambda name, command, **options: seen.append(os.path.exists(options["out"]))
    monkeypatch.setattr(run, "dataset", lambda: "data.h5")
    model, results = tmp_path / "r2diff.safetensors", tmp_path / "reach-v3" / "eval.json"
    results.write_text("{}")
    model.write_bytes(b"model")
    os.utime(results, (1000, 1000))  # written before the model file
    run.eval("eval", "eval.json", {"model": str(model)}, ["r2diff-ret"])
    results.write_text("{}")  # written after it
    run.eval("eval", "eval.json", {"model": str(model)}, ["r2diff-ret"])
    assert seen == [False, True]


def test_a_restored_record_replaces_a_different_file_and_leaves_the_runs_own_copy(tmp_path):
    """restore_part: a file that differs from the record (an earlier run's) is replaced by the record's; the run's
    own full-precision file, which the record holds rounded, is left as it is."""
    from r2diff.evaluation.suite import Part, SuiteOptions, compact_results, restore_part, write_part_record

    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path / "runs"), data_dir="", results=str(tmp_path / "results"))
    task_dir = tmp_path / "runs" / "reach-v3"
    task_dir.mkdir(parents=True)
    precise = {"methods": {"r2diff-ret": {"successes": 9, "records": [{"success": True, "position_error": 0.0123456789}]}}}
    (task_dir / "eval.json").write_text(json.dumps(precise))
    part = Part("diffusion", {"iterations": 3}, lambda: ["eval.json"])
    write_part_record(opts, "reach-v3", part, str(task_dir), ["eval.json"])
    stamp = (task_dir / "eval.json").stat().st_mtime_ns
    assert restore_part(opts, "reach-v3", part, str(task_dir))
    assert json.loads((task_dir / "eval.json").read_text()) == precise and (task_dir / "eval.json").stat().st_mtime_ns == stamp
    earlier = {"methods": {"r2diff-ret": {"successes": 4, "records": [{"success": False, "position_error": 0.2}]}}}
    (task_dir / "eval.json").write_text(json.dumps(earlier))
    assert restore_part(opts, "reach-v3", part, str(task_dir))
    restored = json.loads((task_dir / "eval.json").read_text())
    assert restored["methods"]["r2diff-ret"]["successes"] == 9 and compact_results(restored) == compact_results(precise)
    assert not restore_part(opts, "reach-v3", Part("diffusion", {"iterations": 4}, lambda: []), str(task_dir))


def test_a_record_calls_its_code_dirty_for_changed_code_and_not_for_its_own_results(tmp_path):
    """code_version: a suite writing its records into a tracked results directory leaves the code clean; a tracked
    file changed elsewhere makes it dirty, and so does a results directory outside the checkout."""
    from r2diff.evaluation.suite import code_version

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    (tmp_path / "python").mkdir()
    (tmp_path / "results" / "runs").mkdir(parents=True)
    (tmp_path / "python" / "code.py").write_text("x = 1\n")
    (tmp_path / "results" / "runs" / "record.json").write_text("{}\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "start")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    inside = str(tmp_path / "python")
    assert code_version(str(tmp_path / "results"), inside) == {"commit": head, "dirty": False}
    (tmp_path / "results" / "runs" / "record.json").write_text('{"finished": 1}\n')
    assert code_version(str(tmp_path / "results"), inside)["dirty"] is False
    assert code_version(None, inside)["dirty"] is True
    assert code_version(str(tmp_path.parent / "elsewhere"), inside)["dirty"] is True
    (tmp_path / "python" / "code.py").write_text("x = 2\n")
    assert code_version(str(tmp_path / "results"), inside)["dirty"] is True


def test_a_sweep_model_gets_the_main_models_choices_on_validation_in_a_folder_of_its_own(setup, tmp_path):
    """A model of the demonstration sweep (trained on the first E demonstrations) is chosen for by the same rules as
    the main model, on the validation episodes after its own; its files travel in its part's record and reach the report."""
    import shutil

    from r2diff.evaluation.comparison import sweep_choices, write_comparison_report
    from r2diff.evaluation.suite import SuiteOptions, TaskRun, restore_part, task_parts, write_part_record
    from r2diff.model.export import load_model_file

    _, data, _ = setup
    (tmp_path / "work").mkdir()
    task_dir, run, model = validated_run(tmp_path / "work", data)
    shutil.move(run, task_dir / "r2diff-E5")
    model = str(task_dir / "r2diff-E5.safetensors")
    shutil.move(str(task_dir / "r2diff.safetensors"), model)
    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path / "work"), data_dir="", results=str(tmp_path / "results"),
                        val_episodes=3, choose_correction=True, choose_retrieval=True, demonstration_tasks=("reach-v3",),
                        demonstration_sizes=(5,))
    task = TaskRun("reach-v3", opts, command_line)
    task.data = data
    files = task.choose_on_validation("r2diff-E5", model)
    folder = task_dir / "r2diff-E5-choices"
    assert files[:3] == ["r2diff-E5-choices/choose-correction.json", "r2diff-E5-choices/choose-correction-sweep.json",
                         "r2diff-E5-choices/choose-retrieval.json"]
    assert sorted(files[3:]) == [f"r2diff-E5-choices/validate-retrieval-{r}.json" for r in ("feature-map-mean", "pixels-mean", "ste")]
    assert not any(p.name.startswith(("choose-", "validate-")) for p in task_dir.iterdir())  # the main model's are its own
    correction = json.loads((folder / "choose-correction.json").read_text())
    retrieval = json.loads((folder / "choose-retrieval.json").read_text())
    written = load_model_file(model)
    assert written.model.cfg.correction_terms == correction["chosen"] == retrieval["correction_terms"]
    assert written.retrieval.name == retrieval["chosen"]
    settings = json.loads((folder / "validate-retrieval-ste.json").read_text())["settings"]
    assert settings["split"] == "validation" and settings["first_episode"] == written.validation_offset(model) == 8
    # The part's record carries them; restored on a machine without the work directory, the folder comes back.
    part = next(p for p in task_parts(task)[2] if p.name == "demonstrations-5")
    assert part.options["choices_per_model"] is True
    write_part_record(opts, "reach-v3", part, str(task_dir), files)
    elsewhere = tmp_path / "elsewhere" / "reach-v3"
    elsewhere.mkdir(parents=True)
    assert restore_part(opts, "reach-v3", part, str(elsewhere))
    assert json.loads((elsewhere / "r2diff-E5-choices" / "choose-retrieval.json").read_text()) == retrieval
    chosen = sweep_choices(opts)["reach-v3"]["E = 5"]
    assert chosen["retrieval"] == retrieval["chosen"] and chosen["correction_terms"] == correction["chosen"]
    (task_dir / "eval.json").write_text(json.dumps({"methods": {"r2diff-ret": {"episodes": 4, "successes": 2, "success_rate": 0.5,
                                                                               "latency_ms_median": 1.0}}}))
    summary = write_comparison_report(opts, "r2diff suite")
    assert summary["sweep_choices"]["reach-v3"]["E = 5"]["retrieval"] == retrieval["chosen"]
    table = (tmp_path / "results" / "README.md").read_text()
    k = correction["chosen"]
    assert f"| reach | E = 5 | {'whole' if k == 0 else k} | {retrieval['start_step']} |" in table.split("## Choices made on validation, the sweeps' models")[1]


def test_comparison_report_averages_with_standard_errors_and_judges_the_targets(tmp_path):
    from r2diff.evaluation.comparison import write_comparison_report
    from r2diff.evaluation.suite import SuiteOptions

    def result(successes: dict) -> dict:
        return {"methods": {m: {"episodes": 100, "successes": s, "success_rate": s / 100, "latency_ms_median": 10.0}
                            for m, s in successes.items()}}

    runs = {"a-v3": {"r2diff-ret": 90, "basic-rand": 70, "r2diff-start": 80, "mse": 60, "cheat": 50, "cheat-refine": 60,
                     "r2diff-rand": 10, "replay": 100},
            "b-v3": {"r2diff-ret": 50, "basic-rand": 50, "r2diff-start": 50, "mse": 60, "cheat": 40, "cheat-refine": 50,
                     "r2diff-rand": 40, "replay": 100}}
    for task, successes in runs.items():
        (tmp_path / "work" / task).mkdir(parents=True)
        (tmp_path / "work" / task / "eval.json").write_text(json.dumps(result(successes)))
    (tmp_path / "work" / "a-v3" / "eval-rt1.json").write_text(json.dumps(result({"rt1": 20})))
    for task, same in (("a-v3", 80), ("b-v3", 40)):  # Basic diffusion refining R2-Diff's start: a results file of its own
        (tmp_path / "work" / task / "basic-same-start.json").write_text(json.dumps(result({"basic-same-start": same})))
    (tmp_path / "work" / "a-v3" / "training.json").write_text(json.dumps(
        {"r2diff": {"iterations": 3600, "minutes": 44.5, "plateau": True}}))
    (tmp_path / "work" / "a-v3" / "training-rt1.json").write_text(json.dumps(
        {"rt1": {"iterations": 900, "minutes": 45.0, "plateau": False, "clock": "cpu"}}))
    (tmp_path / "work" / "b-v3" / "training-rt1.json").write_text(json.dumps(  # logged before CPU time was
        {"rt1": {"iterations": 900, "minutes": 40.0, "plateau": True}}))
    (tmp_path / "work" / "b-v3" / "training-vinn.json").write_text(json.dumps(  # resumed after CPU time was logged
        {"vinn": {"iterations": 1800, "minutes": 32.0, "plateau": False, "clock": "cpu and wall"}}))
    opts = SuiteOptions(tasks=["a-v3", "b-v3", "c-v3"], out=str(tmp_path / "work"), data_dir="", results=str(tmp_path / "res"),
                        ddim_steps=0, baseline_minutes=45, baselines=("rt1", "dp"))
    summary = write_comparison_report(opts, "r2diff suite --task-set x")
    ret = summary["averages"]["r2diff-ret"]
    assert ret["mean"] == pytest.approx(70.0) and ret["tasks"] == 2
    assert ret["se"] == pytest.approx(100 * np.sqrt(0.9 * 0.1 / 100 + 0.5 * 0.5 / 100) / 2)
    assert "rt1" not in summary["averages"]  # on one of the two finished tasks only: no average
    assert summary["tasks"]["a-v3"]["rt1"]["successes"] == 20
    met = {g["target"]: g["met"] for g in summary["targets"]}
    assert met["R2-Diff (ret) >= Basic diffusion (rand) + 8.5"] is True  # 70 against 60
    assert met["R2-Diff (ret) >= R2-Diff's start (unrefined) + 5"] is True  # 70 against 65
    assert met["Cheat + R2-Diff refinement >= Cheat retrieval + 5"] is True and met["R2-Diff (ret) >= Retrieval only (MSE)"] is True
    assert met["R2-Diff (rand) <= R2-Diff (ret) - 20"] is True  # 25 against 70
    assert met["R2-Diff (ret) >= RT1 + 6"] is None  # not measured on every task
    readme = (tmp_path / "res" / "README.md").read_text()
    assert "| R2-Diff (ret) | 70.0 ± 2.9 | 62.9 | 90 | 50 |" in readme
    assert "| Basic diffusion (ret), R2-Diff's start | 60.0 ± 3.2 | 52.2 | 80 | 40 |" in readme
    assert "Basic diffusion (ret) two ways" not in readme  # the note explains two rows; only one is measured
    assert "**Partial: 2 of 3 tasks finished**" in readme
    # A baseline the command trains has its row before any task has it; one it does not train has none.
    assert "| Diffusion-Policy-style | – | 46.0 | – | – |" in readme and "\n| DMO-EBM |" not in readme
    # The cap binds the baselines only: R2-Diff's fixed recipe near the cap's length is not marked stopped by it.
    assert "| 3600 it, 44 min, plateau | – | 900 it, 45 min, not at plateau, stopped by the cap |" in readme
    assert "| b | – | – | 900 it, 40 min of wall clock, plateau | 1800 it, 32 min (partly wall clock), not at plateau |" in readme
    assert (tmp_path / "res" / "table2.png").stat().st_size > 0
    assert json.loads((tmp_path / "res" / "results.json").read_text())["tasks"]["b-v3"]["mse"]["success_rate"] == 0.6


def test_eval_on_a_dataset_the_model_did_not_train_on_takes_everything_from_the_model(setup, tmp_path):
    """Fresh scenes (another seed base, one training episode): durations come from the model file's index, MSE retrieval
    from the images the model trained on, and without those an error that names them."""
    from r2diff.evaluation.methods import is_training_dataset
    from r2diff.model.export import load_model_file

    root, data, models = setup
    fresh = str(tmp_path / "fresh.h5")
    subprocess.run(R2DIFF + ["collect", "--task", "reach-v3", "--out", fresh, "--train", "1", "--test", "2", "--seed-base",
                             "5000", "--image-size", "64", "--no-progress"], check=True, capture_output=True,
                   env=dict(os.environ, MUJOCO_GL="egl"), timeout=600)
    model_file = load_model_file(models["model"])
    assert is_training_dataset(model_file, data) and not is_training_dataset(model_file, fresh)
    out = tmp_path / "fresh.json"
    result = subprocess.run(R2DIFF + ["eval", "--model", models["model"], "--data", fresh, "--methods", "ste,cheat,mse,r2diff-ret",
                                      "--out", str(out), "--no-progress"], capture_output=True, text=True,
                            env=dict(os.environ, MUJOCO_GL="egl"), timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    methods = json.loads(out.read_text())["methods"]
    for method in ("ste", "cheat", "mse"):
        for r in methods[method]["records"]:
            assert r["duration"] == model_file.index_durations[r["retrieved"]], method
    # Without the training dataset, MSE retrieval is refused by name.
    copy = tmp_path / "copy.h5"
    copy.write_bytes(open(data, "rb").read())
    moved = str(tmp_path / "moved.safetensors")
    export_run(str(root / "model"), str(copy), moved)
    copy.unlink()
    result = subprocess.run(R2DIFF + ["eval", "--model", moved, "--data", fresh, "--methods", "mse", "--out",
                                      str(tmp_path / "mse.json"), "--no-progress"], capture_output=True, text=True,
                            env=dict(os.environ, MUJOCO_GL="egl"), timeout=600)
    assert result.returncode == 2 and "not the model's training dataset" in result.stderr, result.stderr[-2000:]
    assert "Traceback" not in result.stderr
    # Validation episodes are the model's training dataset's: on another dataset they are refused.
    result = subprocess.run(R2DIFF + ["eval", "--model", models["model"], "--data", fresh, "--split", "validation",
                                      "--methods", "ste", "--out", str(tmp_path / "v.json"), "--no-progress"],
                            capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="egl"), timeout=600)
    assert result.returncode == 2 and "not the model's training dataset" in result.stderr, result.stderr[-2000:]


def test_the_eight_task_report_rebuilds_from_its_committed_records(tmp_path):
    """docs/results/cpu-100-s2 holds compact records only; its own command with --report-only writes its README again."""
    import shlex
    import shutil

    source = Path(__file__).parents[2] / "docs" / "results" / "cpu-100-s2"
    shutil.copytree(source, tmp_path / "results")
    readme = (source / "README.md").read_text()
    command = readme.split("```bash\n", 1)[1].split("\n", 1)[0]
    args = shlex.split(command)[2:]
    args[args.index("--results") + 1] = str(tmp_path / "results")
    args[args.index("--out") + 1] = str(tmp_path / "work")
    result = subprocess.run(R2DIFF + ["suite", *args, "--report-only"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]

    def body(text):
        return [line for line in text.splitlines() if not line.startswith("r2diff suite")]

    assert body((tmp_path / "results" / "README.md").read_text()) == body(readme)


def test_a_dataset_collected_again_is_checked_against_the_records_before_a_part_runs_on_it(setup, tmp_path):
    """A suite resumed on another machine collects its datasets again: its parts must run on the episodes the
    recorded parts were measured on. Records name the dataset's digest of its starts and motions (not its images);
    older ones are checked through their replay row's demonstration lengths."""
    import threading

    import h5py

    from r2diff.data.storage import episodes_digest
    from r2diff.evaluation.suite import Part, SuiteOptions, TaskRun, recorded_dataset_problem, run_parts

    _, data, _ = setup
    opts = SuiteOptions(tasks=["reach-v3"], out=str(tmp_path / "runs"), data_dir=str(tmp_path), results=str(tmp_path / "results"),
                        train_episodes=11, val_episodes=0, test_episodes=3, eval_episodes=0)
    copy = tmp_path / "reach-v3.h5"
    shutil.copyfile(data, copy)
    digest = episodes_digest(str(copy))
    with h5py.File(copy, "r+") as f:
        f["train/rgb"][0] = 255 - f["train/rgb"][0]
        lengths = [int(n) for n in f["test/length"][()]]
    assert episodes_digest(str(copy)) == digest  # the frames are not the episodes

    # A part run by the suite records the digest.
    run = TaskRun("reach-v3", opts, command_line)

    def probe() -> list[str]:
        run.dataset()
        Path(run.path("probe.json")).write_text("{}")
        return ["probe.json"]

    run_parts(run, [Part("probe", {"train_episodes": 11, "val_episodes": 0, "test_episodes": 3}, probe)], threading.Lock())
    record_file = tmp_path / "results" / "runs" / "reach-v3" / "probe.json"
    assert json.loads(record_file.read_text())["dataset"] == digest
    assert recorded_dataset_problem(opts, "reach-v3", str(copy), episodes_digest(str(copy))) is None

    # An older record without a digest: its replay lengths.
    replay = {"settings": {"first_episode": 1}, "methods": {"replay": {"columns": {"duration": [float(n) for n in lengths[1:]]}}}}
    older = tmp_path / "results" / "runs" / "reach-v3" / "diffusion.json"
    older.write_text(json.dumps({"options": {"train_episodes": 11, "val_episodes": 0, "test_episodes": 3}, "files": {"eval.json": replay}}))
    assert recorded_dataset_problem(opts, "reach-v3", str(copy), episodes_digest(str(copy))) is None

    with h5py.File(copy, "r+") as f:
        f["test/length"][2] += 1
    problem = recorded_dataset_problem(opts, "reach-v3", str(copy), episodes_digest(str(copy)))
    assert problem.startswith(f"{copy} is not the dataset {tmp_path / 'results' / 'runs' / 'reach-v3' / 'diffusion.json'}")
    assert "lengths differ" in problem
    older.unlink()
    problem = recorded_dataset_problem(opts, "reach-v3", str(copy), episodes_digest(str(copy)))
    assert "probe.json was measured on: its episodes' sha256" in problem and digest[:12] in problem
    # A record of other demonstrations or starts says nothing about this dataset.
    assert recorded_dataset_problem(SuiteOptions(**{**opts.__dict__, "train_episodes": 10}), "reach-v3", str(copy), "0" * 64) is None

    # The suite refuses to run a part on it, and writes nothing.
    run = TaskRun("reach-v3", opts, command_line)
    with pytest.raises(RuntimeError, match="not be comparable with the recorded ones"):
        run_parts(run, [Part("other", {}, lambda: [run.dataset()])], threading.Lock())
    assert sorted(p.name for p in record_file.parent.iterdir()) == ["probe.json"]

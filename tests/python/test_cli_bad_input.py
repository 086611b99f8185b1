"""Every command against the inputs a user gets wrong: a missing path, a directory, an empty file, a text file, an HDF5
file without the dataset's groups, and bad numbers. Each must exit 2 with one line that names the problem, print no
traceback and write nothing."""

import os

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from r2diff import cli
from r2diff.model.golden import write_golden


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    (root / "folder").mkdir()
    (root / "empty.h5").write_bytes(b"")
    (root / "text.h5").write_text("not a dataset\n")
    (root / "text.npy").write_text("1 2 3\n")
    (root / "empty.safetensors").write_bytes(b"")
    (root / "text.safetensors").write_text("not a model\n")
    with h5py.File(root / "groupless.h5", "w") as f:  # the schema's attributes, none of its groups
        f.attrs.update(schema_version=2, task="reach-v3", camera_name="corner", image_size=64, motion_length=8,
                       collection='{"motion_point": "mocap"}')
    with h5py.File(root / "no-test.h5", "w") as f:
        f.attrs.update(schema_version=2, task="reach-v3", camera_name="corner", image_size=64, motion_length=8,
                       collection='{"motion_point": "mocap"}')
        f["camera/intrinsics"], f["camera/extrinsics"] = np.eye(3), np.eye(4)
        for name, shape, dtype in (("rgb", (1, 64, 64, 3), np.uint8), ("depth", (1, 64, 64), np.float32),
                                   ("motion", (1, 8, 10), np.float32), ("seed", (1,), np.int64),
                                   ("rand_vec", (1, 3), np.float64), ("length", (1,), np.int32)):
            f[f"train/{name}"] = np.zeros(shape, dtype)
    write_golden(str(root / "golden"))
    from r2diff.model.synthetic import write_synthetic_dataset

    write_synthetic_dataset(str(root / "synthetic.h5"), train=4, test=2, image_size=64, motion_length=8)
    return root


BAD_DATA = ["missing.h5", "folder", "empty.h5", "text.h5", "groupless.h5", "no-test.h5"]
BAD_MODELS = ["missing.safetensors", "folder", "empty.safetensors", "text.safetensors"]


def commands_with_data(data: str, out: str) -> list[list[str]]:
    return [["dataset", "info", data], ["dataset", "show", data, "--out", f"{out}/show.png"], ["replay", data],
            ["dataset", "export-lerobot", data, f"{out}/lerobot"],
            ["schedule", data], ["train", "--data", data, "--out", f"{out}/run", "--iterations", "1"],
            ["baseline", "rt1", "--data", data, "--out", f"{out}/rt1", "--iterations", "1"],
            ["baseline", "dmo-ebm", "--data", data, "--out", f"{out}/dmo", "--iterations", "1"]]


def commands_with_model(model: str, inputs, out: str) -> list[list[str]]:
    golden = inputs / "golden"
    return [["predict", "--model", model, "--rgb", str(golden / "input_rgb.png"), "--depth", str(golden / "input_depth.npy"),
             "--out", f"{out}/m.json"],
            ["eval", "--model", model, "--data", str(inputs / "synthetic.h5"), "--methods", "ste", "--out", f"{out}/e.json"],
            ["denoise-check", "--model", model, "--data", str(inputs / "synthetic.h5"), "--out", f"{out}/d.json"],
            ["demo", "--model", model, "--episodes", "1"]]


def run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = cli.main([str(a) for a in argv])  # an uncaught exception is a traceback: it fails the test here
    except SystemExit as exit:  # argparse's errors end the parse this way
        code = exit.code
    captured = capsys.readouterr()
    return code, captured.err


def assert_named_error(argv, code: int, err: str, *names: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2, (argv, code, err)
    assert len(lines) == 1 and "Traceback" not in err, (argv, err)
    assert any(name in lines[0] for name in names), (argv, lines[0])


def test_every_data_command_names_a_bad_dataset(inputs, tmp_path, capsys):
    for bad in BAD_DATA:
        path = str(inputs / bad)
        for argv in commands_with_data(path, str(tmp_path)):
            code, err = run(argv, capsys)
            assert_named_error(argv, code, err, bad)
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_every_model_command_names_a_bad_model_file(inputs, tmp_path, capsys):
    if not (inputs / "golden" / "input_rgb.png").exists():
        from PIL import Image
        from safetensors.numpy import load_file

        layers = load_file(str(inputs / "golden" / "layers_f32.safetensors"))
        Image.fromarray(layers["input.rgb"]).save(inputs / "golden" / "input_rgb.png")
        np.save(inputs / "golden" / "input_depth.npy", layers["input.depth"])
    for bad in BAD_MODELS:
        for argv in commands_with_model(str(inputs / bad), inputs, str(tmp_path)):
            code, err = run(argv, capsys)
            assert_named_error(argv, code, err, bad)
    assert list(tmp_path.iterdir()) == []


def test_a_text_file_named_npy_is_called_what_it_is(inputs, tmp_path, capsys):
    golden = inputs / "golden"
    argv = ["predict", "--model", golden / "model.safetensors", "--rgb", golden / "input_rgb.png", "--depth", inputs / "text.npy"]
    code, err = run(argv, capsys)
    assert_named_error(argv, code, err, "not a .npy array (no NumPy header")


BAD_NUMBERS = [
    (["predict", "--model", "m", "--rgb", "r", "--depth", "d", "--threads", "0"], "--threads: must be at least 1"),
    (["predict", "--model", "m", "--rgb", "r", "--depth", "d", "--threads", "two"], "--threads: expected an integer"),
    (["predict", "--model", "m", "--rgb", "r", "--depth", "d", "--seed", "-1"], "--seed must be at least 0"),
    (["predict", "--model", "m", "--rgb", "r", "--depth", "d", "--start-step", "-2"], "--start-step must be at least -1"),
    (["predict", "--model", "m", "--rgb", "r", "--depth", "d", "--top-k", "0"], "--top-k must be at least 1"),
    (["eval", "--data", "d", "--out", "o", "--threads", "-3"], "--threads: must be at least 1"),
    (["train", "--data", "d", "--out", "o", "--threads", "0"], "--threads: must be at least 1"),
    (["train", "--data", "d", "--out", "o", "--depth-clip", "nan"], "depth_clip must be a finite number of metres"),
    (["train", "--data", "d", "--out", "o", "--model-config", '{"num_layers": "2"}'], "num_layers must be int"),
    (["train", "--data", "d", "--out", "o", "--model-config", '{"layers": 2}'], "unknown ModelConfig fields ['layers']"),
    (["train", "--data", "d", "--out", "o", "--max-minutes", "nan"], "--max-minutes: must be a finite number above 0"),
    (["baseline", "vinn", "--data", "d", "--out", "o", "--max-minutes", "0"], "--max-minutes: must be a finite number above 0"),
    (["baseline", "rt1", "--data", "d", "--out", "o", "--max-minutes", "soon"], "--max-minutes: expected a number"),
    (["suite", "--iterations", "0"], "--iterations must be at least 1"),
    (["suite", "--baseline-minutes", "nan"], "--baseline-minutes must be a positive number"),
    (["suite", "--demonstration-tasks", "reach-v3", "--demonstration-sizes", "400"], "--demonstration-sizes must lie in"),
    (["suite", "--tasks", "reach-v3,reach-v3"], "names reach-v3 twice"),
    (["suite", "--baselines", "svm"], "unknown baseline 'svm'"),
]


@pytest.mark.parametrize("argv, message", BAD_NUMBERS)
def test_bad_numbers_are_named_before_any_work(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, err = run(argv, capsys)
    assert_named_error(argv, code, err, message)
    assert list(tmp_path.iterdir()) == []


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--threads", "--seed", "--start-step", "--top-k", "--ddim-steps"]),
       value=st.one_of(st.integers(-10**12, 10**12).map(str), st.text(max_size=6)))
def test_any_numeric_option_is_taken_or_refused_in_one_line(option, value, capsys, tmp_path_factory):
    """predict's numeric options: a value is refused in one named line, or taken and the command goes on to the
    files (here missing, so it stops at them)."""
    if value.startswith("-") and not value.lstrip("-").isdigit():
        value = "x" + value  # argparse would read it as another option
    argv = ["predict", "--model", "missing.safetensors", "--rgb", "missing.png", "--depth", "missing.npy", option, value]
    code, err = run(argv, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)
    assert option in err or "missing" in err, (argv, err)


def test_the_listing_starts_without_the_toolchain(capsys):
    import subprocess
    import sys

    code = ("import sys\nfrom r2diff import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('torch' in sys.modules, 'h5py' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=dict(os.environ))
    assert result.stdout.strip().splitlines()[-1] == "False False", result.stdout + result.stderr


def test_outputs_that_cannot_be_written_and_unknown_names_are_refused(inputs, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    data, text = str(inputs / "synthetic.h5"), str(inputs / "text.h5")
    cases = [(["train", "--data", data, "--out", text], "is a file; it is the run directory"),
             (["baseline", "rt1", "--data", data, "--out", text], "is a file; it is the run directory"),
             # Refused after reading the dataset, before the run directory is made.
             (["train", "--data", data, "--out", "run", "--batch-size", "64"], "batch size 64 exceeds the 4 training episodes"),
             (["train", "--data", data, "--out", "run", "--batch-size", "2", "--resume"], "--resume: no checkpoint"),
             (["train", "--data", data, "--out", "run", "--batch-size", "2", "--val-episodes", "9"], "--val-episodes 9"),
             (["baseline", "vinn", "--data", data, "--out", "run", "--k", "100"], "k = 100 must be between 1 and the 4"),
             (["collect", "--task", "reach-v3", "--out", str(inputs / "folder")], "is a directory"),
             (["collect", "--task", "nosuch-v3", "--out", "x.h5"], "unknown Meta-World v3 task 'nosuch-v3'"),
             (["suite", "--tasks", "nosuch-v3", "--report-only"], "nosuch-v3 not among the"),
             (["ablation", str(inputs / "missing.json"), "--out", "x.md"], "missing.json: No such file"),
             (["ablation", text, "--out", "x.md"], "not a JSON manifest"),
             (["dataset", "show", data, "--index", "99", "--out", "s.png"], "index 99 is outside train")]
    for argv, message in cases:
        code, err = run(argv, capsys)
        assert_named_error(argv, code, err, message)
    assert list(tmp_path.iterdir()) == []

"""Runs an example program and checks what it produced; exits non-zero with the reason on any mismatch.

usage: check_example_outputs.py csv OUT.csv MODEL -- COMMAND...
       check_example_outputs.py json OUT.json MODEL LAYERS_F32 -- COMMAND...
       check_example_outputs.py overlay OUT.png MODEL RGB.png -- COMMAND...
       check_example_outputs.py schedule MODEL STEPS -- COMMAND...  (tune_schedule agrees with Python's tune())
       check_example_outputs.py succeeds REGEX -- COMMAND...   (exit 0, output matches REGEX)
       check_example_outputs.py fails REGEX -- COMMAND...      (non-zero exit, one line matching REGEX)
"""

import csv
import json
import math
import pathlib
import re
import subprocess
import sys

COLUMNS = ["t", "u", "v", "z"] + [f"r6d_{i}" for i in range(6)] + ["g", "x", "y", "z_world", "qw", "qx", "qy", "qz"]


def fail(message: str) -> None:
    sys.exit(f"check failed: {message}")


def run(command: list[str]) -> subprocess.CompletedProcess:
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    sys.stdout.write(result.stdout)
    sys.stderr.write(result.stderr)
    return result


def model_meta(model: str) -> dict:
    from safetensors import safe_open

    with safe_open(model, "np") as f:
        return {k: json.loads(v) for k, v in f.metadata().items()}


def check_rows(rows: list[dict], states: int) -> None:
    if len(rows) != states:
        fail(f"{len(rows)} waypoints, expected T = {states}")
    for i, row in enumerate(rows):
        if list(row) != COLUMNS:
            fail(f"waypoint {i} has fields {list(row)}, expected {COLUMNS}")
        if int(float(row["t"])) != i:
            fail(f"waypoint {i} has t = {row['t']}")
        values = [float(row[c]) for c in COLUMNS]
        if not all(math.isfinite(v) for v in values):
            fail(f"waypoint {i} holds a non-finite value: {values}")
        if abs(math.hypot(*(values[14:18])) - 1) > 1e-6:
            fail(f"waypoint {i}: quaternion is not unit length")


def produced(path: pathlib.Path, command: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)  # a file left by an earlier run must not pass
    result = run(command)
    if result.returncode != 0:
        fail(f"exit code {result.returncode}")
    if not path.is_file():
        fail(f"{path} was not written")


def main(argv: list[str]) -> None:
    if "--" not in argv or len(argv) < 3:
        sys.exit(__doc__)
    split = argv.index("--")
    kind, args, command = argv[0], argv[1:split], argv[split + 1 :]
    if kind == "csv":
        out, model = pathlib.Path(args[0]), args[1]
        produced(out, command)
        with out.open(newline="") as f:
            check_rows(list(csv.DictReader(f)), model_meta(model)["config"]["motion_length"])
    elif kind == "json":
        out, model, layers = pathlib.Path(args[0]), args[1], args[2]
        produced(out, command)
        doc = json.loads(out.read_text())
        check_rows(doc["motion"], model_meta(model)["config"]["motion_length"])
        from safetensors.numpy import load_file

        expected = int(load_file(layers)["e2e.retrieved"].reshape(-1)[0])
        if doc["retrieved"] != expected:
            fail(f"retrieved index entry {doc['retrieved']}, the golden e2e.retrieved is {expected}")
        if not (math.isfinite(doc["distance"]) and doc["distance"] >= 0):
            fail(f"distance {doc['distance']}")
    elif kind == "overlay":
        out, model = pathlib.Path(args[0]), args[1]
        produced(out, command)
        from PIL import Image

        with Image.open(out) as image, Image.open(args[2]) as rgb:
            # The scene enlarged by an integer factor to >= 512 px on its left, a legend panel on its right.
            scale = max(1, -(-512 // max(rgb.size)))
            w, h = rgb.size[0] * scale, rgb.size[1] * scale
            if image.format != "PNG" or image.size[1] != h or image.size[0] <= w:
                fail(f"overlay is {image.format} {image.size}, expected PNG of height {h} and wider than {w} "
                     "(the enlarged scene and the legend beside it)")
            scene = image.convert("RGB").crop((0, 0, w, h))
            enlarged = rgb.convert("RGB").resize((w, h), Image.NEAREST)
            if scene.tobytes() == enlarged.tobytes():
                fail("overlay is the colour image unchanged: no motion was drawn")
            if len(set(image.convert("RGB").crop((w, 0, image.size[0], h)).getdata())) < 3:
                fail("overlay has no legend beside the scene")
    elif kind == "schedule":
        model, steps = args[0], int(args[1])
        result = run(command)
        if result.returncode != 0:
            fail(f"exit code {result.returncode}: {result.stderr.strip()}")
        import numpy as np
        from safetensors.numpy import load_file

        from r2diff.schedule import tune

        reference = tune(load_file(model)["retrieval.motions"].astype(np.float64), steps=steps, lower_beta0=True)
        printed = dict(re.findall(r"(D|beta0|gamma|alpha_bar_N) = ([-0-9.e+]+)", result.stdout))
        expected = {"D": reference.distance, "beta0": reference.schedule.beta0, "gamma": reference.schedule.gamma,
                    "alpha_bar_N": reference.schedule.alpha_bar_N}
        for name, value in expected.items():
            if name not in printed or not math.isclose(float(printed[name]), value, rel_tol=1e-9):
                fail(f"{name} = {printed.get(name)}, python/r2diff/schedule.py's tune() gives {value!r}")
        if f"N = {steps}," not in result.stdout:
            fail(f"the output names no N = {steps}: {result.stdout!r}")
    elif kind in ("succeeds", "fails"):
        result = run(command)
        output = result.stdout + result.stderr
        if kind == "succeeds" and result.returncode != 0:
            fail(f"exit code {result.returncode}")
        if kind == "fails":
            if result.returncode == 0:
                fail("exit code 0, expected an error")
            if len(result.stderr.strip().splitlines()) != 1:
                fail(f"expected a one-line error message, got {result.stderr!r}")
        if not re.search(args[0], output):
            fail(f"output does not match {args[0]!r}")
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])

"""The README's main job on the shipped model: fresh scenes, engine predictions, executed in Meta-World."""

import re
import subprocess
import sys
from pathlib import Path

MODEL = Path(__file__).resolve().parents[2] / "models" / "push-v3.safetensors"


def test_demo_runs_fresh_scenes_and_reports_success_and_latency():
    script = Path(sys.executable).with_name("r2diff")
    result = subprocess.run([str(script), "demo", "--model", str(MODEL), "--episodes", "2", "--sampler", "ddim"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    match = re.search(r"success (\d+)/2 = \d+%; engine latency median ([\d.]+) ms", result.stdout)
    assert match, result.stdout
    assert float(match.group(2)) > 0


def test_demo_names_a_missing_model(tmp_path):
    script = Path(sys.executable).with_name("r2diff")
    result = subprocess.run([str(script), "demo", "--model", str(tmp_path / "none.safetensors")],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert "no such model file" in result.stderr and len(result.stderr.strip().splitlines()) == 1

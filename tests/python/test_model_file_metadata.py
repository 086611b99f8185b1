"""The PyTorch loader checks a model file's metadata sections as the engine's does: the same malformed files
(tests/golden/make_malformed_models.py) are refused by both, with the same words."""

import subprocess
import sys
from pathlib import Path

import pytest

from r2diff import _engine
from r2diff.errors import InputError
from r2diff.model.export import load_model_file
from r2diff.model.golden import write_golden

SCRIPT = Path(__file__).parents[1] / "golden" / "make_malformed_models.py"
# case -> what both loaders say
METADATA_CASES = {
    "unknown_motion_field": "metadata field 'motion' has an unknown field 'a'",
    "motion_without_point": "metadata field 'motion' lacks its field 'point'",
    "unknown_retrieval_field": "metadata field 'retrieval' has an unknown field 'neighbors'",
}


@pytest.fixture(scope="module")
def malformed(tmp_path_factory):
    root = tmp_path_factory.mktemp("malformed")
    write_golden(str(root / "golden"))
    subprocess.run([sys.executable, str(SCRIPT), str(root / "golden" / "model.safetensors"), str(root / "files"),
                    str(root / "golden" / "model_mean.safetensors")],
                   check=True, capture_output=True)
    return root / "files"


@pytest.mark.parametrize("case, message", METADATA_CASES.items())
def test_both_loaders_refuse_a_metadata_section_they_would_misread(malformed, case, message):
    path = str(malformed / f"{case}.safetensors")
    with pytest.raises(InputError, match=message):
        load_model_file(path)
    with pytest.raises(_engine.EngineError, match=message):
        _engine.Predictor(path)


def test_a_directory_is_named_as_one_by_both_loaders(tmp_path):
    with pytest.raises(InputError, match="is a directory, not a model file"):
        load_model_file(str(tmp_path))
    with pytest.raises(_engine.EngineError, match="is a directory, not a model file"):
        _engine.Predictor(str(tmp_path))

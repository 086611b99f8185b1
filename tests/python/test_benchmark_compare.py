"""benchmarks/compare.py rewrites only the measured part of docs/performance.md."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def load_compare():
    spec = importlib.util.spec_from_file_location("compare", ROOT / "benchmarks" / "compare.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_measured_section_is_replaced_and_prose_kept(tmp_path):
    compare = load_compare()
    page = tmp_path / "performance.md"
    compare.write_between_markers(page, "first table")
    assert page.read_text() == f"{compare.BEGIN}\nfirst table\n{compare.END}\n"
    page.write_text("# Title\n\nprose before\n\n" + page.read_text() + "\nprose after\n")
    compare.write_between_markers(page, "second table")
    text = page.read_text()
    assert text == f"# Title\n\nprose before\n\n{compare.BEGIN}\nsecond table\n{compare.END}\n\nprose after\n"
    assert "first table" not in text


def test_the_committed_page_has_one_measured_section():
    text = (ROOT / "docs" / "performance.md").read_text()
    compare = load_compare()
    assert text.count(compare.BEGIN) == 1 and text.count(compare.END) == 1
    assert "| 2 | denoise step | r2diff |" in text

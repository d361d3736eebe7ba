"""One formatter for the whole tree: the ruff configuration of pyproject.toml (line length 120)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RUFF = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")


@pytest.mark.skipif(RUFF is None, reason="ruff is installed with the test extras (pip install -e '.[test]')")
def test_the_tree_is_formatted():
    """``ruff format --check`` passes: no file needs reformatting, and no line opts out of it with a skip marker."""
    paths = ["src", "tests", "benchmarks", "scripts"]
    result = subprocess.run([RUFF, "format", "--check", "--no-cache", *paths], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    marked = [
        str(p.relative_to(ROOT)) for d in paths for p in (ROOT / d).rglob("*.py") if "fmt" + ": skip" in p.read_text()
    ]
    assert marked == []

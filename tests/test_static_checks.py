"""The linter and the type checker are part of the test run: `ruff check` and `mypy` (settings in pyproject.toml).

mypy keeps its cache in `.mypy_cache/` at the repository root: the first run of a fresh clone checks everything
(numpy's and torch's stubs included), later runs only what changed.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600,
                          check=False)


def test_that_ruff_finds_nothing() -> None:
    res = _run("ruff", "check", "--no-fix", "shared", "services", "tests")
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.timeout(600)
def test_that_mypy_finds_nothing() -> None:
    res = _run("mypy")  # files, strictness and the library exceptions: [tool.mypy] in pyproject.toml
    assert res.returncode == 0, res.stdout + res.stderr

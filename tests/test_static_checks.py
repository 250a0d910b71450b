"""The linter and the type checker are part of the test run: `ruff check` and `mypy` (settings in pyproject.toml).

mypy keeps its cache in `.mypy_cache/` at the repository root: the first run of a fresh clone checks everything
(numpy's and torch's stubs included), later runs only what changed. In a session that holds the mypy test, mypy
starts at nice 19 as soon as collection ends (`conftest.py`) and the test waits for its result.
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
    from conftest import BACKGROUND

    # files, strictness and the library exceptions: [tool.mypy] in pyproject.toml
    if "mypy" in BACKGROUND:
        rc, out = BACKGROUND["mypy"].result(580)
    else:
        res = _run("mypy")
        rc, out = res.returncode, res.stdout + res.stderr
    assert rc == 0, out

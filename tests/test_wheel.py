"""The package as users install it: a wheel built from the repository, installed (not editable) into a fresh venv
outside it, runs the planner with the shipped weights and a whole mission with the dashboard's page on board.

The fresh venv takes its third-party dependencies from the test venv's site-packages (a `.pth` line: no second
download of torch); everything of marvel-swarm's comes from the wheel alone, and the commands run from a folder
outside the repository, so nothing can be found there by accident.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.system

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DATA = ("policy_weights/marvel/policy.pt", "policy_weights/marvel/MODEL_CARD.md",
                "policy_weights/learnt-greedy/policy.pt", "policy_weights/predictor/predictor.pt",
                "services/dashboard/static/index.html", "services/dashboard/static/dashboard.js", "shared/py.typed")


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """(the wheel, the fresh venv's python, a working folder outside the repository)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # the tracked files only: a build leaves nothing in the checkout, and takes nothing stale
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in files.decode().split("\0"):
        if name and (ROOT / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, src / name)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                            "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=300,
                           check=False)
    assert built.returncode == 0, built.stdout + built.stderr
    (wheel,) = (tmp / "dist").glob("marvel_swarm-*.whl")
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "test-venv-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run([str(python), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert inst.returncode == 0, inst.stdout + inst.stderr
    work = tmp / "elsewhere"
    work.mkdir()
    return wheel, python, work


def _marvel(python: Path, work: Path, *args: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{python.parent}{os.pathsep}{env.get('PATH', '')}"
    return subprocess.run([str(python.parent / "marvel"), *args], cwd=work, env=env, capture_output=True,
                          text=True, timeout=timeout_s, check=False)


def test_that_the_wheel_carries_the_weights_and_the_dashboard_page(installed: tuple[Path, Path, Path]) -> None:
    wheel, python, work = installed
    names = set(zipfile.ZipFile(wheel).namelist())
    assert not [p for p in PACKAGE_DATA if p not in names], sorted(names)
    code = "import services, policy_weights; print(services.__file__); print(policy_weights.__file__)"
    where = subprocess.run([str(python), "-c", code], cwd=work, capture_output=True, text=True, check=True)
    assert all(str(python.parents[1]) in line for line in where.stdout.split()), where.stdout  # not the repo's
    version = _marvel(python, work, "--version", timeout_s=60)
    assert version.returncode == 0 and version.stdout.strip().startswith("marvel (marvel-swarm) "), version


@pytest.mark.timeout(300)
def test_that_the_installed_marvel_planner_flies_an_episode_with_the_shipped_weights(
        installed: tuple[Path, Path, Path]) -> None:
    _, python, work = installed
    r = _marvel(python, work, "sim", "--planner", "marvel", "--agents", "2", "--out", "sim", timeout_s=280)
    assert r.returncode == 0, r.stdout + r.stderr
    episode = json.loads((work / "sim" / "episode.json").read_text())
    assert episode["planner"] == "marvel" and episode["explored_rate"] > 0.5, episode


@pytest.mark.timeout(360)
def test_that_the_installed_launcher_runs_a_whole_mission(installed: tuple[Path, Path, Path]) -> None:
    _, python, work = installed
    r = _marvel(python, work, "up", "--speed", "10", "--no-monitor", "--out", "up", "--mission", "wheel",
                timeout_s=340)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads((work / "up" / "latest" / "report.json").read_text())
    assert report["end_reason"] == "coverage" and report["coverage"] >= 0.99, report["end_reason"]

"""Subprocess smoke tests of the `marvel` entry point (each in its own process group, with a deadline)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image


def marvel(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    """Run `python -m services.cli ...`; kill the whole group on a timeout."""
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(f"marvel {' '.join(args)} timed out\n{err}") from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def test_that_sim_prints_a_summary_and_writes_a_picture(tmp_path: Path) -> None:
    r = marvel("sim", "--map", "generated:1-1", "--agents", "3", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "explored" in r.stdout and "longest path" in r.stdout
    ep = json.loads((tmp_path / "episode.json").read_text())
    assert ep["n_agents"] == 3 and ep["success"]
    with Image.open(tmp_path / "run.png") as im:
        assert im.size[0] > 300


def test_that_bench_writes_episodes_summary_table_and_plot_deterministically(tmp_path: Path) -> None:
    args = ["bench", "--planner", "nearest", "--maps", "generated:2", "--agents", "2,3", "--seeds", "1",
            "--workers", "2", "--quiet"]
    a = marvel(*args, "--out", str(tmp_path / "a"))
    assert a.returncode == 0, a.stderr
    b = marvel(*args, "--workers", "1", "--out", str(tmp_path / "b"))
    assert b.returncode == 0, b.stderr
    for d in ("a", "b"):
        out = tmp_path / d
        assert (out / "coverage.png").is_file() and (out / "report.md").is_file()
        assert len(list((out / "episodes").glob("*.json"))) == 4
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert {r["n_agents"] for r in summary["rows"]} == {2, 3}
    assert "trajectory length (m)" in (tmp_path / "a" / "report.md").read_text()
    for f in (tmp_path / "a" / "episodes").glob("*.json"):
        ea, eb = json.loads(f.read_text()), json.loads((tmp_path / "b" / "episodes" / f.name).read_text())
        assert ea["max_length_history"] == eb["max_length_history"]  # same seed, same episode in any process
    # a run stopped part-way (one episode missing, one cut short) goes on with --resume and runs only those two
    files = sorted((tmp_path / "b" / "episodes").glob("*.json"))
    files[0].unlink()
    files[1].write_text('{"key": ')
    kept = {f.name: f.stat().st_mtime_ns for f in files[2:]}
    r = marvel(*args, "--workers", "1", "--out", str(tmp_path / "b"), "--resume")
    assert r.returncode == 0 and "resuming: 2 of 4 episodes kept" in r.stderr, r.stderr
    assert {f.name: f.stat().st_mtime_ns for f in files[2:]} == kept
    rows = json.loads((tmp_path / "b" / "summary.json").read_text())["rows"]
    assert [(r["n_agents"], r["episodes"], r["trajectory_length_m"]) for r in rows] == \
        [(r["n_agents"], r["episodes"], r["trajectory_length_m"]) for r in summary["rows"]]


def test_that_maps_generate_and_check_report_bad_files(tmp_path: Path) -> None:
    assert marvel("maps", "generate", "--count", "2", "--out", str(tmp_path)).returncode == 0
    assert marvel("maps", "check", str(tmp_path)).returncode == 0
    Image.fromarray(np.full((500, 500), 195, dtype=np.uint8)).save(tmp_path / "9.png")
    r = marvel("maps", "check", str(tmp_path))
    assert r.returncode == 1 and "9.png" in r.stdout and "no start marker" in r.stdout


def test_that_errors_are_reported_without_a_traceback(tmp_path: Path) -> None:
    r = marvel("bench", "--planner", "nope", "--maps", "generated:1", "--out", str(tmp_path))
    assert r.returncode == 2 and "unknown planner" in r.stderr and "Traceback" not in r.stderr


def test_that_the_paper_suite_writes_all_three_tables_and_plots(tmp_path: Path) -> None:
    r = marvel("bench", "--planner", "nearest,oracle", "--maps", "generated:1", "--suite", "paper",
               "--workers", "2", "--quiet", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    report = (tmp_path / "report.md").read_text()
    for title in ("Table 1: team size", "Table 2: field of view", "Table 3: sensor range"):
        assert title in report
    assert "637.84 ± 103.85" in report  # the paper's 2-agent Nearest next to ours
    for plot in ("coverage.png", "box.png", "oracle_ratio.png", "decision_time.png"):
        assert (tmp_path / plot).is_file()
    rows = json.loads((tmp_path / "summary.json").read_text())["rows"]
    assert len(rows) == 14  # 2 planners x 7 settings
    oracle_rows = [r for r in rows if r["planner"] == "oracle"]
    assert all(r["ratio_to_oracle"]["mean"] == 1.0 for r in oracle_rows)
    assert all(r["lower_bound_m"]["mean"] > 0 for r in rows)
    (tmp_path / "report.md").unlink()
    rebuilt = marvel("report", str(tmp_path))
    assert rebuilt.returncode == 0 and "Table 3: sensor range" in (tmp_path / "report.md").read_text()


def test_that_bench_runs_the_same_episodes_on_a_ray_cluster(tmp_path: Path) -> None:
    import secrets
    import shutil
    import socket

    import pytest

    pytest.importorskip("ray")
    ray_cli = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, RAY_AUTH_TOKEN=secrets.token_hex(16))
    # the head in the foreground (--block) in a session of its own: its processes are this test's to end, by the
    # session's id (not `ray stop`, which ends every Ray process on the machine)
    head = subprocess.Popen([ray_cli, "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
                             "--include-dashboard=false", "--disable-usage-stats"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and head.poll() is None:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.5)
        assert head.poll() is None, head.communicate()[1]
        args = ["bench", "--planner", "nearest", "--maps", "generated:2", "--agents", "2", "--quiet"]
        proc = subprocess.run([sys.executable, "-m", "services.cli", *args, "--ray", f"127.0.0.1:{port}",
                               "--out", str(tmp_path / "ray")], env=env, capture_output=True, text=True, timeout=240,
                              check=False)
        assert proc.returncode == 0, proc.stderr
        local = marvel(*args, "--workers", "1", "--out", str(tmp_path / "local"))
        assert local.returncode == 0, local.stderr
        for f in (tmp_path / "local" / "episodes").glob("*.json"):
            a = json.loads(f.read_text())
            b = json.loads((tmp_path / "ray" / "episodes" / f.name).read_text())
            assert a["max_length_history"] == b["max_length_history"]
    finally:
        os.killpg(head.pid, signal.SIGTERM)  # --block ends the head's processes
        try:
            head.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait(10)


def test_that_marvel_help_lists_every_subcommand() -> None:
    from services import cli

    doc = cli.__doc__ or ""
    assert [c for c in cli.COMMANDS if f"    marvel {c} " not in doc] == []

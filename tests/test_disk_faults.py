"""Disk faults lose nothing already flown: a recorder whose disk fills stops (and says so) and leaves a readable
MCAP, a map server whose snapshot write fails keeps its belief and keeps serving, the launcher writes its report
whatever failed before it, an unusable `--out` is one error line, and a refused start leaves `latest` alone.

The mission test mounts a 2 MB tmpfs (root, as on CI) and keeps it full for a while, so the recording, the map
server's snapshots and the logs all meet ENOSPC during a real `marvel up`.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Self

import numpy as np
import pytest

from services.launcher.run_folder import LATEST, RESERVE, make_run_folder
from services.monitor.recording import Recorder, RecordingReader

ENOSPC = os.strerror(errno.ENOSPC)
STATE_KEY = "marvel/t/agent/cf{}/state"


class _FullDisk:
    """A file on a disk with `room` bytes: a write past it is short, the next one raises OSError(ENOSPC)."""

    def __init__(self, room: int) -> None:
        self.room, self.buf, self.pos, self.closed = room, bytearray(), 0, False

    def write(self, data: Any) -> int:
        data = bytes(data)
        free = self.room - self.pos
        if free <= 0:
            raise OSError(errno.ENOSPC, ENOSPC)
        n = min(len(data), free)
        self.buf[self.pos:self.pos + n] = data[:n]
        self.pos += n
        return n

    def flush(self) -> None:
        pass

    def truncate(self, n: int) -> int:
        del self.buf[n:]
        return n

    def seek(self, n: int) -> int:
        self.pos = n
        return n

    def close(self) -> None:
        self.closed = True


def _record(rec: Recorder, n: int) -> None:
    rng = np.random.default_rng(1)
    for i in range(n):
        rec.write(time.monotonic_ns(), time.time_ns(), STATE_KEY.format(i % 3), rng.bytes(80))


def _read(tmp: Path, data: bytes) -> tuple[int, list[Any], int]:
    """Messages by the repo's reader, its problems, and messages by the mcap library, of a file holding `data`."""
    from mcap.reader import make_reader

    path = tmp / "out.mcap"
    path.write_bytes(data)
    reader = RecordingReader(path)
    n = sum(1 for _ in reader.samples())
    with path.open("rb") as f:
        n_lib = sum(1 for _ in make_reader(f).iter_messages())
    return n, reader.problems, n_lib


@pytest.mark.parametrize("room", [0, 30_000, 200_000])
def test_that_a_recorder_whose_disk_fills_stops_without_raising_keeps_a_readable_mcap_and_counts_the_rest(
        tmp_path: Path, room: int, caplog: pytest.LogCaptureFixture) -> None:
    disk = _FullDisk(room)
    rec = Recorder(tmp_path / "mission.mcap", file=disk)  # type: ignore[arg-type]
    with caplog.at_level(logging.ERROR, logger="marvel.recording"):
        _record(rec, 5000)
        rec.close()
        rec.close()
    assert rec.failed == ENOSPC and rec.failed_at_s is not None and disk.closed
    assert rec.count + rec.dropped == 5000 and rec.dropped > 0
    assert len([r for r in caplog.records if "stopped" in r.getMessage()]) == 1  # one line, not one per message
    problem = rec.problem()
    assert problem is not None and f"{ENOSPC}; {rec.dropped} messages not recorded" in problem
    if room == 0:
        assert rec.count == 0 and not disk.buf
        return
    n, problems, n_lib = _read(tmp_path, bytes(disk.buf))
    assert (n, problems, n_lib) == (rec.count, [], rec.count)  # every message it counts is in the file, whole
    assert len(disk.buf) <= room


def test_that_a_chunk_ended_by_a_new_streams_schema_counts_only_the_messages_before_it(tmp_path: Path) -> None:
    # A new stream's schema and channel records can end the chunk in progress before that stream's first message
    # is in it; if the next chunk cannot be written, that message is not in the file and must not be counted.
    goal_key = "marvel/t/agent/cf0/goal"
    chunk_ended_there = 0
    for first in range(110, 135):
        whole = _FullDisk(10**9)
        probe = Recorder(tmp_path / "probe.mcap", file=whole)  # type: ignore[arg-type]
        for _ in range(first):
            probe.write(1, 1, STATE_KEY.format(0), bytes(500))
        before = len(whole.buf)
        probe.write(2, 2, goal_key, bytes(10))
        chunk_ended_there += len(whole.buf) != before
        disk = _FullDisk(len(whole.buf) + 100)  # room for what is written so far, not for the next chunk
        rec = Recorder(tmp_path / "a.mcap", file=disk)  # type: ignore[arg-type]
        for _ in range(first):
            rec.write(1, 1, STATE_KEY.format(0), bytes(500))
        rec.write(2, 2, goal_key, bytes(10))
        for _ in range(200):
            rec.write(3, 3, STATE_KEY.format(0), bytes(500))
        rec.close()
        assert rec.failed == ENOSPC
        assert _read(tmp_path, bytes(disk.buf)) == (rec.count, [], rec.count), first
        assert rec.count + rec.dropped == first + 201
    assert chunk_ended_there > 0  # the sweep did put a chunk's end on the new stream's records


@pytest.mark.parametrize("short", [40, 200])
def test_that_a_recorder_whose_summary_does_not_fit_keeps_every_message(tmp_path: Path, short: int) -> None:
    whole = _FullDisk(10**9)
    rec = Recorder(tmp_path / "a.mcap", file=whole)  # type: ignore[arg-type]
    _record(rec, 3000)
    rec.close()
    assert rec.failed is None and rec.count == 3000
    disk = _FullDisk(len(whole.buf) - short)  # the messages fit; the summary (or the chunk's index) does not
    rec = Recorder(tmp_path / "b.mcap", file=disk)  # type: ignore[arg-type]
    _record(rec, 3000)
    rec.close()  # the summary is written here: it fails, and close does not raise
    assert rec.failed == ENOSPC and (rec.count, rec.dropped) == (3000, 0)
    assert _read(tmp_path, bytes(disk.buf)) == (3000, [], 3000)


def test_that_a_conversion_to_a_full_disk_is_an_error_that_says_what_is_missing(tmp_path: Path) -> None:
    import msgpack

    from services.monitor.recording import convert_legacy
    from shared.errors import SwarmError

    rng = np.random.default_rng(2)
    src = tmp_path / "mission.rec"
    src.write_bytes(b"".join(msgpack.packb([i, i, STATE_KEY.format(1), rng.bytes(200)]) for i in range(2000)))
    with _tmpfs(tmp_path / "disk", "size=64k") as disk, pytest.raises(SwarmError, match="messages not recorded"):
        convert_legacy(src, disk / "mission.mcap")


def _map_server(tmp: Path) -> Any:
    from services.map_server.service import MapServer, MapServerSettings
    from shared.msgs.codec import HeaderStamper, Rejections

    class _Keys:
        mission = "test"

    class _Bus:
        stamp = HeaderStamper("map-server-main")
        keys = _Keys()
        rejections = Rejections()

    return MapServer(MapServerSettings(map="generated:0", snapshot_path=str(tmp / "map.snapshot")), _Bus())


def _observe(srv: Any, cell: int) -> None:
    from shared.msgs.cells import pack_cells, pack_values
    from shared.msgs.models import Observation

    obs = Observation(hdr=srv.bus.stamp(), agent="cf1", cells=pack_cells(np.array([cell])),
                      values=pack_values(np.array([255], dtype=np.uint8)))
    assert srv.on_observation(obs) is not None


class _HalfThenFull:
    """A real file that takes half of a write, then reports the disk full."""

    def __init__(self, path: Path) -> None:
        self.f = path.open("wb")

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.f.close()

    def write(self, data: bytes) -> int:
        self.f.write(data[: len(data) // 2])
        self.f.flush()
        raise OSError(errno.ENOSPC, ENOSPC)


def test_that_a_failed_snapshot_write_keeps_the_previous_file_and_the_belief_and_is_retried(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from services.map_server.service import write_atomically
    from shared.msgs.codec import decode
    from shared.msgs.models import MapSnapshot

    srv = _map_server(tmp_path)
    path = tmp_path / "map.snapshot"
    _observe(srv, srv.replica.n_cells // 2)
    assert srv.write_snapshot() is True
    before = path.read_bytes()
    srv.open_snapshot = _HalfThenFull
    with caplog.at_level(logging.INFO, logger="marvel.map-server"):
        for i in range(3):
            _observe(srv, srv.replica.n_cells // 2 + 1 + i)  # the belief goes on changing
            assert srv.write_snapshot() is False  # counted, not raised
        assert path.read_bytes() == before and not (tmp_path / "map.snapshot.tmp").exists()
        assert (srv.snapshot_failures, srv.snapshots_written) == (3, 1)
        assert srv.snapshot_errors == {f"{ENOSPC} (ENOSPC)": 3}
        assert len([r for r in caplog.records if r.levelno == logging.ERROR]) == 1  # once per distinct error
        served = srv.snapshot()  # the belief in memory is what a query gets
        assert served.rev == srv.replica.rev == 4
        srv.open_snapshot = lambda p: p.open("wb")  # the disk has room again: the next period's write goes through
        assert srv.write_snapshot() is True
    snap = decode(path.read_bytes(), MapSnapshot)
    assert snap is not None and snap.rev == 4
    assert any("again, after 3 failed writes" in r.getMessage() for r in caplog.records)
    with pytest.raises(OSError, match="No space"):  # the helper raises, leaving the file whole and no partial .tmp
        write_atomically(path, b"x" * 1000, _HalfThenFull)  # type: ignore[arg-type]
    assert decode(path.read_bytes(), MapSnapshot) is not None and not (tmp_path / "map.snapshot.tmp").exists()


def test_that_end_steps_that_fail_are_report_faults_and_a_map_servers_errors_fail_no_planner() -> None:
    from services.launcher.faults import RunFaults
    from services.launcher.up import failing_planners
    from services.monitor.view import MissionView
    from shared.msgs.codec import HeaderStamper
    from shared.msgs.models import Heartbeat

    def closing() -> None:
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    faults = RunFaults(t0_s=time.monotonic() - 10.0)
    assert faults.attempt("closing the bus", closing, "default") == "default"
    assert faults.attempt("stopping the services", lambda: {"arbiter": 0}, {}) == {"arbiter": 0}
    view = MissionView()
    beats = (("map-server-main", "map-server", 5, 12), ("planner-cf1", "planner", 0, 40))
    for sender, role, errors, decisions in beats:
        hb = Heartbeat(hdr=HeaderStamper(sender)(), role=role, errors=errors, decisions=decisions)
        view.heartbeats[sender] = (hb, time.monotonic_ns())
    faults.services(view)
    assert [f["what"] for f in faults.items] == [
        "closing the bus failed: OSError: [Errno 5] Input/output error",
        "map-server-main: 5 of 17 snapshot writes failed, by its last heartbeat"]
    assert all(f["t_s"] >= 10.0 for f in faults.items)
    assert failing_planners(view.summary()["planner_errors"], 0.1) == ()  # the map server's are not a planner's


@contextmanager
def _tmpfs(where: Path, options: str) -> Iterator[Path]:
    """A tmpfs mounted at `where` for the block (skips the test where mounting is not permitted)."""
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True,
                          text=True, check=False)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _marvel(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, check=False)


UP = ("up", "--agents", "2", "--map", "generated:0", "--no-monitor", "--max-time", "20")


@pytest.mark.parametrize("case", ["a file", "under a file", "read-only", "read-only, to be made"])
def test_that_an_unusable_out_is_one_error_line_and_exit_2_before_anything_starts(tmp_path: Path, case: str) -> None:
    (tmp_path / "file").write_text("not a folder")
    with _tmpfs(tmp_path / "ro", "ro,size=1m") if case.startswith("read-only") else _nothing():
        out = {"a file": tmp_path / "file", "under a file": tmp_path / "file" / "runs", "read-only": tmp_path / "ro",
               "read-only, to be made": tmp_path / "ro" / "runs"}[case]
        done = _marvel(*UP, "--out", str(out))
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr  # nothing else: no process started, no traceback
    assert lines[0].startswith(f"marvel: error: --out {out}: "), lines[0]
    print(f"{case}: {lines[0]}")


@contextmanager
def _nothing() -> Iterator[None]:
    yield None


def test_that_a_start_refused_on_a_busy_port_leaves_latest_where_it_was_and_no_folder(tmp_path: Path) -> None:
    before = make_run_folder(tmp_path, "up", wall_s=1_800_000_000.0)  # an earlier run, `latest` points at it
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        done = _marvel(*UP, "--listen", f"tcp/127.0.0.1:{busy.getsockname()[1]}", "--out", str(tmp_path))
    assert done.returncode == 2 and "Address already in use" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr
    assert (tmp_path / LATEST).resolve() == before.resolve()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([before.name, LATEST])  # no empty run folder


def _keep_full(root: Path, hold_s: float, free_after: int, done: threading.Event, log: list[str],
               take_reserve: bool = False) -> None:
    """Once the mission started (`latest` appears), fill the disk at `root` and keep it full for `hold_s` (or until
    `done`); then free `free_after` bytes. `take_reserve`: first remove the run's report reserve, so that the
    filler takes that room too."""
    while not (root / LATEST).is_symlink():
        if done.wait(0.05):
            return
    if take_reserve:
        (root / LATEST / RESERVE).unlink()
    t0 = time.monotonic()
    fd = os.open(root / "filler", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        while time.monotonic() - t0 < hold_s and not done.is_set():
            for block in (65536, 4096, 1):
                while True:
                    try:
                        os.write(fd, b"x" * block)
                    except OSError as e:
                        if e.errno != errno.ENOSPC:
                            raise
                        break
            time.sleep(0.1)
        os.ftruncate(fd, max(0, os.fstat(fd).st_size - free_after))
        log.append(f"disk kept full for {time.monotonic() - t0:.1f} s, then {free_after // 1024} KiB freed")
    finally:
        os.close(fd)


@pytest.mark.timeout(300)
def test_that_a_mission_on_a_2_mb_disk_kept_full_flies_to_coverage_and_reports_what_it_could_not_write(
        tmp_path: Path) -> None:
    from helpers import spawn, stop

    from shared.bus.zenoh_bus import free_tcp_endpoint
    from shared.msgs.codec import decode
    from shared.msgs.models import MapSnapshot

    with _tmpfs(tmp_path / "disk", "size=2m") as disk:
        done, said = threading.Event(), []
        filler = threading.Thread(target=_keep_full, args=(disk, 10.0, 256 * 1024, done, said), daemon=True)
        filler.start()
        proc = spawn("up", "--agents", "2", "--map", "generated:0", "--speed", "20", "--max-time", "150",
                     "--listen", free_tcp_endpoint(), "--mission", "diskfull", "--no-monitor", "--out", str(disk),
                     log=tmp_path / "up.log")
        try:
            rc = proc.wait(240)
        finally:
            done.set()
            stop([proc])
            filler.join(5)
        out = (tmp_path / "up.log").read_text()
        run = (disk / LATEST).resolve()
        report = json.loads((run / "report.json").read_text())
        md = (run / "report.md").read_text()
        check = _marvel("recording", "check", str(run / "mission.mcap"))
        snap = decode((run / "map.snapshot").read_bytes(), MapSnapshot)
        map_log = (run / "logs" / "map-server.log").read_text(errors="replace")
    faults = [f["what"] for f in report["faults"]]
    print(said, f"coverage {100 * report['coverage']:.2f} % in {report['duration_s']:.1f} s", *faults, sep="\n")
    assert "Traceback" not in out, out[-3000:]
    # the mission flew as on a normal disk (> 99 %, the coverage end), and the map server was never restarted
    assert rc == 0 and report["end_reason"] == "coverage" and report["coverage"] > 0.99, out[-3000:]
    assert report["restarts"] == {} and all(c == 0 for c in report["exit_codes"].values()), report["exit_codes"]
    # the recording says it stopped, and what it holds is readable to its end
    rec = report["recording"]
    assert rec["failed"] == ENOSPC and rec["dropped"] > 0 and rec["messages"] > 0, rec
    assert check.returncode == 0 and f"({rec['messages']} of the mission, " in check.stdout \
        and check.stdout.rstrip().endswith(", 0 problems"), check.stdout
    assert any(f.startswith("recording stopped at ") and ENOSPC in f for f in faults), faults
    # the map server counted its failed snapshot writes and wrote again once there was room
    assert any(f.startswith("map-server-main: ") and "snapshot writes failed" in f for f in faults), faults
    assert "again, after" in map_log and snap is not None and snap.rev > 0
    assert "* fault: recording stopped at" in md and "snapshot writes failed" in md


@pytest.mark.timeout(120)
def test_that_a_report_that_cannot_be_written_is_one_error_line_and_a_non_zero_exit(tmp_path: Path) -> None:
    # a mission that would exit 0 (interrupted by the user) on a disk with no room even for the report
    from helpers import await_for, spawn, stop

    from shared.bus.zenoh_bus import free_tcp_endpoint

    with _tmpfs(tmp_path / "disk", "size=2m") as disk:
        done, said = threading.Event(), []
        filler = threading.Thread(target=_keep_full, args=(disk, 600.0, 0, done, said, True), daemon=True)
        filler.start()
        proc = spawn("up", "--agents", "2", "--map", "generated:0", "--speed", "20", "--max-time", "60",
                     "--listen", free_tcp_endpoint(), "--mission", "noroom", "--no-monitor", "--out", str(disk),
                     log=tmp_path / "up.log")
        try:
            await_for((disk / "filler").exists, 60, "the mission's start")
            time.sleep(3.0)
            os.kill(proc.pid, signal.SIGINT)  # the launcher only: it ends the mission as after Ctrl-C
            rc = proc.wait(60)
        finally:
            done.set()
            stop([proc])
            filler.join(5)
        run = (disk / LATEST).resolve()
        wrote = sorted(p.name for p in run.iterdir())
    out = (tmp_path / "up.log").read_text()
    print(out[-1500:], wrote)
    assert "Traceback" not in out, out[-3000:]
    errors = [ln for ln in out.splitlines() if ln.startswith("marvel: error:")]
    assert errors == [f"marvel: error: cannot write the report to {run}: {ENOSPC}"], out[-3000:]
    assert "mission noroom: interrupted, coverage" in out  # the summary line still comes
    assert rc == 1  # an interrupted mission exits 0 when its report was written
    assert "report.json" not in wrote  # no part of a report is left for a reader to take for one

"""One folder per mission run: `<parent>/<YYYYmmdd-HHMMSS>-<mission>/`, with `<parent>/latest` pointing at the
newest mission that started, so a second `marvel up` never reads or overwrites the first one's snapshot, logs,
recording or report.

`latest` moves only once a mission has started (`point_latest`, after every service came up): a run refused at
its start (a busy port, a service already live, a child that never came up) leaves it where it was, and
`discard_run_folder` removes such a run's folder if nothing was written into it.

A run folder holds a report reserve (`RESERVE`, `REPORT_RESERVE_BYTES` allocated on the disk when it is made):
the launcher releases it just before it writes the report, so a disk that the recording or the logs filled still
has room for the report.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
import time
from pathlib import Path

from shared.errors import SwarmError

LATEST = "latest"
"""Name of the link to the newest run folder."""
RESERVE = ".report-reserve"
"""Name of the file in a run folder that keeps the room for its report until the report is written."""
REPORT_RESERVE_BYTES = 512 * 1024
"""Room kept for the report (report.json, report.md and two pictures: about 70 KB after a one-minute two-drone
mission, a few hundred KB after a long one with many drones) [bytes]."""
_NO_ROOM = (errno.ENOSPC, errno.EDQUOT)


def make_run_folder(parent: Path, mission: str, wall_s: float | None = None, latest: bool = True,
                    reserve_bytes: int = 0) -> Path:
    """Create a new, empty run folder under `parent` (a `-2`, `-3`... suffix if one of that second exists) and
    return its path; `latest`: point `parent/latest` at it now (`marvel up` passes False and calls `point_latest`
    once its mission started). `reserve_bytes` > 0 allocates the report reserve in it (`RESERVE`); a disk with no
    room for it is a warning on stderr, not an error (the mission can still fly; its report may not fit).

    Raises:
        SwarmError: `parent` cannot hold run folders (it is a file, lies under a file, is on a read-only file
            system, or cannot be made or written): one line, `--out PARENT: why`.
    """
    _make_parent(parent)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if wall_s is None else wall_s))
    base = f"{stamp}-{mission}"
    for n in range(1, 1000):
        run = parent / (base if n == 1 else f"{base}-{n}")
        try:
            run.mkdir()
        except FileExistsError:
            continue
        except OSError as e:
            raise SwarmError(f"--out {parent}: cannot make a run folder in it: {e.strerror or e}") from None
        _probe(parent, run, reserve_bytes)
        if latest:
            point_latest(run)
        return run
    raise SwarmError(f"--out {parent}: no free run folder name for {base}")


def check_out_folder(parent: Path) -> None:
    """Check, before anything starts, that run folders can be made in `parent`: make it (and the folders above) and
    create, write and remove a probe file in it. A disk with no room left is a warning on stderr, not an error.

    Raises:
        SwarmError: one line, `--out PARENT: why` (a file, under a file, read-only, cannot be made or written).
    """
    _make_parent(parent)
    probe = parent / f".marvel-probe-{os.getpid()}"
    try:
        with probe.open("wb") as f:
            f.write(b"\0")
    except OSError as e:
        with contextlib.suppress(OSError):
            probe.unlink()
        if e.errno in _NO_ROOM:
            print(f"marvel up: warning: --out {parent}: {e.strerror}: the mission's recording and report may not "
                  "fit", file=sys.stderr, flush=True)
            return
        raise SwarmError(f"--out {parent}: cannot write files in it: {e.strerror or e}") from None
    with contextlib.suppress(OSError):
        probe.unlink()


def _make_parent(parent: Path) -> None:
    """Make `parent` (and the folders above it).

    Raises:
        SwarmError: it is a file, lies under a file, or cannot be made (read-only file system, permissions).
    """
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise SwarmError(f"--out {parent}: exists and is not a folder") from None
    except NotADirectoryError:
        raise SwarmError(f"--out {parent}: a part of the path is a file, not a folder") from None
    except OSError as e:
        raise SwarmError(f"--out {parent}: cannot make the folder: {e.strerror or e}") from None


def _probe(parent: Path, run: Path, reserve_bytes: int) -> None:
    """Write the report reserve (or, without one, a one-byte probe that is removed) into `run`: proves files can be
    written there.

    Raises:
        SwarmError: a file cannot be created or written in `run` (not for lack of room); `run` is removed.
    """
    path = run / RESERVE
    try:
        with path.open("wb") as f:
            if reserve_bytes > 0:
                _allocate(f.fileno(), reserve_bytes)
            else:
                f.write(b"\0")
        if reserve_bytes <= 0:
            path.unlink()
    except OSError as e:
        if e.errno in _NO_ROOM:
            release_reserve(run)
            print(f"marvel up: warning: --out {parent}: no room for the report's {reserve_bytes // 1024} KiB "
                  f"reserve ({e.strerror}): the mission's recording and report may not fit", file=sys.stderr,
                  flush=True)
            return
        release_reserve(run)
        with contextlib.suppress(OSError):
            run.rmdir()
        raise SwarmError(f"--out {parent}: cannot write files in it: {e.strerror or e}") from None


def _allocate(fd: int, nbytes: int) -> None:
    """Give the open file `fd` `nbytes` of disk blocks (fallocate; zeros where the file system cannot)."""
    try:
        os.posix_fallocate(fd, 0, nbytes)
        return
    except OSError as e:
        if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise
    block = b"\0" * 65536
    for _ in range(0, nbytes, len(block)):
        os.write(fd, block)
    os.fsync(fd)


def release_reserve(run: Path) -> bool:
    """Remove the report reserve of `run` (before the report is written); True if there was one. Never raises."""
    try:
        (run / RESERVE).unlink()
    except OSError:
        return False
    return True


def point_latest(run: Path) -> bool:
    """Point `run.parent/latest` at the run folder `run` (once its mission started); True if it did. Never raises:
    a `latest` that cannot be replaced is a warning on stderr (the run folder itself is complete)."""
    try:
        _point_latest(run.parent, run.name)
    except OSError as e:
        print(f"marvel up: warning: cannot point {run.parent / LATEST} at {run.name}: {e.strerror or e}",
              file=sys.stderr, flush=True)
        return False
    return True


def discard_run_folder(run: Path) -> bool:
    """After a start that failed: release the reserve and remove `run` if nothing else was written into it (an empty
    `logs` folder aside); True if it was removed. Never raises."""
    release_reserve(run)
    with contextlib.suppress(OSError):
        (run / "logs").rmdir()
    try:
        run.rmdir()
    except OSError:
        return False
    return True


def _point_latest(parent: Path, name: str) -> None:
    """Replace `parent/latest` atomically with a relative link to `name` (a plain `latest` folder is left alone)."""
    link = parent / LATEST
    if link.exists() and not link.is_symlink():
        return
    tmp = parent / f".{LATEST}.{os.getpid()}"
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(name, target_is_directory=True)
    os.replace(tmp, link)


def resolve_run(parent: Path, spec: str) -> Path:
    """The run folder that `spec` names: `latest`, a folder name under `parent`, or a path."""
    for cand in (parent / spec, Path(spec)):
        if cand.is_dir():
            return cand.resolve()
    raise FileNotFoundError(spec)

"""One folder per mission run: `<parent>/<YYYYmmdd-HHMMSS>-<mission>/`, with `<parent>/latest` pointing at the
newest, so a second `marvel up` never reads or overwrites the first one's snapshot, logs, recording or report.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

LATEST = "latest"
"""Name of the link to the newest run folder."""


def make_run_folder(parent: Path, mission: str, wall_s: float | None = None) -> Path:
    """Create a new, empty run folder under `parent` (a `-2`, `-3`... suffix if one of that second exists) and
    point `parent/latest` at it; returns its path."""
    parent.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if wall_s is None else wall_s))
    base = f"{stamp}-{mission}"
    for n in range(1, 1000):
        run = parent / (base if n == 1 else f"{base}-{n}")
        try:
            run.mkdir()
        except FileExistsError:
            continue
        _point_latest(parent, run.name)
        return run
    raise FileExistsError(f"{parent}: no free run folder name for {base}")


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

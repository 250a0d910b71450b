"""Mission recordings: every sample of a mission as a msgpack stream of `[t_mono_ns, t_wall_ns, key, payload]`.

The payload is kept as received (valid or not), so a recording replays exactly what the services saw.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import msgpack


class Recorder:
    """Appends samples to a recording file (thread-safe)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO = self.path.open("wb")
        self._lock = threading.Lock()
        self.count = 0

    def write(self, t_mono_ns: int, t_wall_ns: int, key: str, payload: bytes) -> None:
        """Record one sample."""
        rec = msgpack.packb([t_mono_ns, t_wall_ns, key, payload], use_bin_type=True)
        with self._lock:
            if not self._f.closed:
                self._f.write(rec)
                self.count += 1

    def close(self) -> None:
        """Flush and close the file."""
        with self._lock:
            self._f.close()


def read_recording(path: str | Path) -> Iterator[tuple[int, int, str, bytes]]:
    """The samples of a recording in order (a truncated last record is ignored)."""
    with Path(path).open("rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=64 * 1024 * 1024)
        try:
            for rec in unpacker:
                if isinstance(rec, list) and len(rec) == 4:
                    yield int(rec[0]), int(rec[1]), str(rec[2]), bytes(rec[3])
        except (msgpack.UnpackException, ValueError):
            return

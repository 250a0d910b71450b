"""Map specifications: which maps a command means (`DIR`, `FILE.png`, `generated:N`, `generated:A-B`), as sources
that any process can load. Sits above both the reference-format reader (`maps`) and the generator (`mapgen`).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from shared.errors import MapError
from shared.world.mapgen import generate_map
from shared.world.maps import GridMap, list_map_files, load_map


@dataclass(frozen=True)
class MapSource:
    """A map that can be loaded in any process: a file, or a generator seed."""

    name: str
    path: str | None = None
    seed: int | None = None

    def load(self) -> GridMap:
        """Read or generate the map."""
        if self.path is not None:
            return load_map(self.path)
        assert self.seed is not None
        return generate_map(self.seed)


def resolve_maps(spec: str, limit: int | None = None) -> list[MapSource]:
    """Turn a map specification into map sources.

    Args:
        spec: `DIR` (every PNG in numeric order), `DIR[A:B]` (a slice of that order, Python's slice rules:
            `marvel_train[:3600]`, `marvel_train[3600:]`), `FILE.png`, `generated:N` (seeds 0..N-1) or
            `generated:A-B` (seeds A..B inclusive). Several specs may be joined with commas.
        limit: Keep only the first `limit` maps.

    Raises:
        MapError: unknown specification, missing folder or file.
    """
    out: list[MapSource] = []
    for part in (s.strip() for s in spec.split(",") if s.strip()):
        out.extend(_resolve_one(part))
    if not out:
        raise MapError(f"map specification {spec!r} names no maps")
    return out[:limit] if limit is not None else out


def _resolve_one(spec: str) -> Iterable[MapSource]:
    if spec.startswith("generated:"):
        arg = spec.split(":", 1)[1]
        m = re.fullmatch(r"(\d+)-(\d+)", arg)
        if m:
            seeds = range(int(m.group(1)), int(m.group(2)) + 1)
        elif arg.isdigit():
            seeds = range(int(arg))
        else:
            raise MapError(f"bad generated map specification {spec!r}: use generated:N or generated:A-B")
        return [MapSource(name=f"gen-{s}", seed=s) for s in seeds]
    folder, part = _folder_slice(spec)
    if part is not None:
        if not Path(folder).is_dir():
            raise MapError(f"{folder}: no such map folder (in {spec!r})")
        return [MapSource(name=f.stem, path=str(f)) for f in list_map_files(Path(folder))[part]]
    p = Path(spec)
    if p.is_dir():
        return [MapSource(name=f.stem, path=str(f)) for f in list_map_files(p)]
    if p.is_file():
        return [MapSource(name=p.stem, path=str(p))]
    raise MapError(f"{spec}: no such map folder or file (or use generated:N)")


_SLICE = re.compile(r"(.+)\[(-?\d*):(-?\d*)\]")


def _folder_slice(spec: str) -> tuple[str, slice | None]:
    """`DIR[A:B]` -> (DIR, slice(A, B)); anything else -> (spec, None)."""
    m = _SLICE.fullmatch(spec)
    if m is None:
        return spec, None
    lo, hi = (int(x) if x else None for x in (m.group(2), m.group(3)))
    return m.group(1), slice(lo, hi)


def maps_exist(spec: str) -> bool:
    """Whether every part of `spec` names generated maps or an existing folder or file (no map is read)."""
    parts = [s.strip() for s in spec.split(",") if s.strip()]
    return bool(parts) and all(p.startswith("generated:") or Path(_folder_slice(p)[0]).exists() for p in parts)


def load_one(spec: str) -> GridMap:
    """The one map of a mission: a file, a folder's first map, `generated:SEED` (that seed) or `generated:A-B`
    (seed A).

    Raises:
        MapError: the spec names no usable map.
    """
    m = re.fullmatch(r"generated:(\d+)", spec.strip())
    if m:
        spec = f"generated:{m.group(1)}-{m.group(1)}"
    return resolve_maps(spec, limit=1)[0].load()

"""The recording's views for Foxglove and Lichtblick (no plugins): the belief map as `foxglove.Grid`, the drones
(pose arrow, FoV wedge, trail, goal, label) as `foxglove.SceneUpdate`, and coverage as a plottable message.

JSON-encoded, recorded with Foxglove's own JSON schemas of `foxglove.Grid` and `foxglove.SceneUpdate` (a pinned
copy of `@foxglove/schemas`, `foxglove_schemas/`), every field those schemas require filled in, in the `map` frame
(metres, origin at the start cell; `shared.msgs.models`). Grid values are one byte per cell, the belief codes of
`shared.world.cells`: 255 free, 1 obstacle, 127 unknown, 0 outside the map.
"""

from __future__ import annotations

import base64
import json
import math
from importlib.resources import files
from typing import Any

from services.monitor.scene import MissionScene

MAP_TOPIC, SCENE_TOPIC, COVERAGE_TOPIC = "/foxglove/map", "/foxglove/scene", "/foxglove/coverage"
MAP_PERIOD_NS, SCENE_PERIOD_NS = 1_000_000_000, 500_000_000
"""Most one map view per second and one scene per 0.5 s [ns of the recorder's wall clock]."""
TRAIL_POINTS = 150
"""Latest trail points drawn per drone (the views are most of a recording's bytes otherwise)."""

_OFFICIAL = files("services.monitor") / "foxglove_schemas"
GRID_SCHEMA = ("foxglove.Grid", (_OFFICIAL / "Grid.json").read_bytes())
SCENE_SCHEMA = ("foxglove.SceneUpdate", (_OFFICIAL / "SceneUpdate.json").read_bytes())
"""Foxglove's own JSON schemas of the two views (`foxglove_schemas/`, from `@foxglove/schemas`), recorded with them."""

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
COVERAGE_SCHEMA = ("marvel.Coverage", json.dumps({
    "title": "marvel.Coverage", "type": "object",
    "properties": {"timestamp": _TIME, "t_s": {"type": "number"}, "coverage": {"type": "number"},
                   "max_path_m": {"type": "number"}},
    "required": ["timestamp", "t_s", "coverage", "max_path_m"]}).encode())

MODE_RGBA = {"flying": (0.1, 0.5, 1.0, 1.0), "hovering": (0.1, 0.7, 0.4, 1.0), "lost": (1.0, 0.55, 0.0, 1.0),
             "estop": (0.9, 0.0, 0.0, 1.0), "landed": (0.5, 0.5, 0.5, 1.0), "landing": (0.6, 0.4, 0.8, 1.0)}
_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _rgba(c: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("rgba", c, strict=True))


def _pt(x: float, y: float, z: float = 1.0) -> dict[str, float]:
    """A point [m], to the centimetre (the views' size is mostly digits)."""
    return {"x": round(x, 2), "y": round(y, 2), "z": round(z, 2)}


def _pose(x: float, y: float, z: float, yaw: float) -> dict[str, Any]:
    return {"position": _pt(x, y, z),
            "orientation": {"x": 0.0, "y": 0.0, "z": round(math.sin(yaw / 2), 4), "w": round(math.cos(yaw / 2), 4)}}


def wedge_m(x: float, y: float, yaw: float, fov_deg: float, range_m: float, n: int = 12) -> list[tuple[float, float]]:
    """Outline of a FoV wedge (apex, arc, apex) [m, map frame]."""
    half = math.radians(fov_deg) / 2
    angles = [yaw - half + 2 * half * i / n for i in range(n + 1)]
    arc = [(x + range_m * math.cos(a), y + range_m * math.sin(a)) for a in angles]
    return [(x, y), *arc, (x, y)]


def grid_message(scene: MissionScene, t_ns: int) -> dict[str, Any] | None:
    """The belief as a `foxglove.Grid` (None before the map is known)."""
    g, info = scene.grid, scene.info
    if g is None or info is None:
        return None
    c = info.cell_m
    w = g.shape[1]
    pose = {"position": {"x": (-info.start_col - 0.5) * c, "y": (-info.start_row - 0.5) * c, "z": 0.0},
            "orientation": _IDENTITY["orientation"]}
    return {"timestamp": _time(t_ns), "frame_id": "map", "pose": pose, "column_count": w,
            "cell_size": {"x": c, "y": c}, "row_stride": w, "cell_stride": 1,
            "fields": [{"name": "belief", "offset": 0, "type": 1}],
            "data": base64.b64encode(g.tobytes()).decode()}


def scene_message(scene: MissionScene, t_ns: int) -> dict[str, Any]:
    """The drones as a `foxglove.SceneUpdate`."""
    fov, rng = scene.sensor()
    ents = []
    for a, d in sorted(scene.drones.items()):
        color = _rgba(MODE_RGBA.get(d.mode, (0.2, 0.2, 0.2, 1.0)))
        lines = [{"type": 0, "pose": _IDENTITY, "thickness": 2.0, "scale_invariant": True,
                  "points": [_pt(px, py) for px, py in wedge_m(d.x_m, d.y_m, d.yaw_rad, fov, rng)],
                  "color": color, "colors": [], "indices": []},
                 {"type": 0, "pose": _IDENTITY, "thickness": 1.5, "scale_invariant": True,
                  "points": [_pt(px, py) for px, py in d.trail[-TRAIL_POINTS:]], "color": color, "colors": [],
                  "indices": []}]
        spheres = [] if d.goal is None else [{"pose": _pose(d.goal[0], d.goal[1], 1.0, d.goal[2]),
                                              "size": {"x": 0.6, "y": 0.6, "z": 0.6}, "color": color}]
        ents.append({"timestamp": _time(t_ns), "frame_id": "map", "id": a, "lifetime": {"sec": 0, "nsec": 0},
                     "frame_locked": False, "metadata": [{"key": "mode", "value": d.mode}],
                     "cubes": [], "cylinders": [], "triangles": [], "models": [],
                     "arrows": [{"pose": _pose(d.x_m, d.y_m, 1.0, d.yaw_rad), "shaft_length": 0.8,
                                 "shaft_diameter": 0.15, "head_length": 0.4, "head_diameter": 0.35, "color": color}],
                     "lines": lines, "spheres": spheres,
                     "texts": [{"pose": _pose(d.x_m, d.y_m, 1.6, 0.0), "billboard": True, "font_size": 14.0,
                                "scale_invariant": True, "color": color, "text": f"{a} {d.mode}"}]})
    return {"deletions": [], "entities": ents}


class FoxgloveViews:
    """Turns the mission's messages into view messages for the recorder, at most `MAP_PERIOD_NS` /
    `SCENE_PERIOD_NS` apart (a new coverage figure is written every time)."""

    def __init__(self) -> None:
        self.scene = MissionScene()
        self._next_map = self._next_scene = 0
        self._map_dirty = False

    def feed(self, key: str, payload: bytes, t_ns: int) -> list[tuple[str, tuple[str, bytes], bytes]]:
        """The view messages due after this sample: (topic, (schema name, schema), JSON bytes)."""
        what = self.scene.feed(key, payload, t_ns)
        if what is None:
            return []
        out = []
        if what == "map":
            self._map_dirty = True
        if self._map_dirty and t_ns >= self._next_map:
            grid = grid_message(self.scene, t_ns)
            if grid is not None:
                out.append((MAP_TOPIC, GRID_SCHEMA, json.dumps(grid).encode()))
                self._next_map, self._map_dirty = t_ns + MAP_PERIOD_NS, False
        if what in ("state", "goal") and t_ns >= self._next_scene:
            out.append((SCENE_TOPIC, SCENE_SCHEMA, json.dumps(scene_message(self.scene, t_ns)).encode()))
            self._next_scene = t_ns + SCENE_PERIOD_NS
        if what == "mission" and self.scene.coverage:
            t_s, cov, path = self.scene.coverage[-1]
            out.append((COVERAGE_TOPIC, COVERAGE_SCHEMA, json.dumps(
                {"timestamp": _time(t_ns), "t_s": t_s, "coverage": cov, "max_path_m": path}).encode()))
        return out

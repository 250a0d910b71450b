"""`marvel render`: pictures of every run, a mission recording or the episodes of a `marvel sim` / `marvel bench`
folder.

* A recording (`mission.mcap`, or a first-format `mission.rec`) is fed through `MissionScene`; a frame is taken
  every `speed / fps` seconds of recorded time and the frames become `mission.gif` (and `mission.mp4` where
  `ffmpeg` is on PATH), with `final_map.png` (the last frame, larger, with every trajectory) and `coverage.png`.
* An episode file keeps no belief history, so each episode is played again in the lockstep world with the same
  map, planner, team, sensor and seed (deterministic), a frame after every step: `<episode>.gif` and
  `<episode>_final.png`; a re-run that does not reach the file's explored rate is reported.

Frames: cells are (x=col, y=row) of the map grid, fractional; a frame is drawn at an integer scale, cropped to
the known cells plus a margin (the crop of the last frame, the same for every frame).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from services.monitor.recording import RecordingReader
from services.monitor.scene import MissionScene
from shared.errors import ConfigError, MapError, SwarmError
from shared.options import option
from shared.planning.registry import make_planner
from shared.sim.loop import PlannerDecider, run_loop
from shared.world.cells import FREE, OCCUPIED
from shared.world.config import WorldConfig
from shared.world.maps import GridMap
from shared.world.mapspec import load_one
from shared.world.world import ExplorationWorld

RGB = tuple[int, int, int]
Warn = Callable[[str], None]

FREE_RGB: RGB = (246, 246, 240)
OBSTACLE_RGB: RGB = (30, 30, 34)
UNKNOWN_RGB: RGB = (150, 150, 156)
CAPTION_BG_RGB: RGB = (40, 44, 52)
LOST_RGB: RGB = (255, 140, 0)
ESTOP_RGB: RGB = (220, 20, 20)
DRONE_RGB: tuple[RGB, ...] = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
                              (23, 190, 207), (227, 119, 194), (140, 86, 75), (188, 189, 34), (127, 127, 127))
"""Drone colours, in the order drones are first seen (tab10)."""
WEDGE_ALPHA = 70
CAPTION_PX = 20
MARGIN_CELLS = 5
LAST_FRAME_HOLD_MS = 1500


@dataclass(frozen=True)
class RenderSettings:
    """What `marvel render` draws and how."""

    fps: float = option(10.0, flag="--fps", help="frames per second of the animation", unit="Hz")
    speed: float = option(20.0, flag="--speed", help="recorded seconds per animation second (a frame each "
                          "speed/fps s of a recording)")
    max_frames: int = option(150, flag="--max-frames", help="most frames of one animation (more are subsampled "
                             "evenly; the first and last are kept)")
    limit: int = option(4, flag="--limit", help="episodes of a results folder to re-run (the first ones, by file name)")
    maps: Path | None = option(None, flag="--maps", parse=Path, show=str, metavar="DIR",
                               help="folder of the episodes' map files (<map_name>.png); generated maps need none")
    target_px: int = option(600, flag="--size", help="longest side of an animation frame's map, roughly", unit="px")
    colours: int = option(64, flag="--colours", help="palette size of the GIF")

    def __post_init__(self) -> None:
        """Check the settings.

        Raises:
            ConfigError: a non-positive rate, speed, frame count, limit, size or palette.
        """
        if not (self.fps > 0 and self.speed > 0):
            raise ConfigError(f"--fps and --speed must be positive, got {self.fps:g} and {self.speed:g}")
        if self.max_frames < 2 or self.limit < 1:
            raise ConfigError(f"--max-frames must be >= 2 and --limit >= 1, got {self.max_frames}, {self.limit}")
        if self.target_px < 50 or not 2 <= self.colours <= 256:
            raise ConfigError(f"frame size {self.target_px} px or palette {self.colours} colours out of range")


@dataclass(frozen=True)
class DroneMark:
    """One drone in one frame, in fractional cells."""

    label: str
    colour: RGB
    x_cell: float
    y_cell: float
    yaw_rad: float
    trail_cells: np.ndarray
    """(K, 2) trail points (x, y), oldest first."""
    mode: str = "flying"
    path_m: float = 0.0
    goal_cells: tuple[float, float] | None = None


@dataclass(frozen=True)
class Frame:
    """Everything one picture shows: the belief grid, the drones, the sensor and a caption."""

    grid: np.ndarray
    """(H, W) uint8 belief (`shared.world.cells`: FREE, OCCUPIED, anything else unknown)."""
    drones: tuple[DroneMark, ...]
    caption: str
    fov_deg: float
    range_cells: float


@dataclass(frozen=True)
class Viewport:
    """The cells a picture shows, [x0, x1) x [y0, y1), and its pixels per cell."""

    x0: int
    y0: int
    x1: int
    y1: int
    scale: int

    def size_px(self) -> tuple[int, int]:
        """(width, height) of a picture, caption included [px]."""
        return (self.x1 - self.x0) * self.scale, (self.y1 - self.y0) * self.scale + CAPTION_PX

    def px(self, x_cell: float, y_cell: float) -> tuple[float, float]:
        """Pixel of a cell position (integer cells are cell centres)."""
        return (x_cell - self.x0 + 0.5) * self.scale, (y_cell - self.y0 + 0.5) * self.scale + CAPTION_PX


@dataclass
class RenderResult:
    """What a render wrote and what it found."""

    files: list[Path] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=dict)
    """Animation frames per written GIF (by file name)."""
    problems: list[str] = field(default_factory=list)
    """Damage found in the recording."""
    warnings: list[str] = field(default_factory=list)


def _stderr(text: str) -> None:
    print(text, file=sys.stderr)


# ---------------------------------------------------------------------------------------------------- drawing
def _lut() -> np.ndarray:
    """RGB of every belief value: free and obstacle, anything else unknown."""
    lut = np.empty((256, 3), dtype=np.uint8)
    lut[:] = UNKNOWN_RGB
    lut[FREE], lut[OCCUPIED] = FREE_RGB, OBSTACLE_RGB
    return lut


_LUT = _lut()


def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """Pillow's built-in font at about `size_px` (its bitmap font where FreeType is missing)."""
    return ImageFont.load_default(size_px)


def viewport_for(frame: Frame, target_px: int, margin_cells: int = MARGIN_CELLS) -> Viewport:
    """The crop of a frame's known cells and drone trails plus a margin, at the integer scale that brings its
    longest side nearest `target_px` (at least 1)."""
    h, w = frame.grid.shape
    ys, xs = np.nonzero((frame.grid == FREE) | (frame.grid == OCCUPIED))
    pts = [np.stack((xs, ys), axis=1).astype(np.float64)]
    pts += [d.trail_cells.reshape(-1, 2) for d in frame.drones]
    pts += [np.array([[d.x_cell, d.y_cell]]) for d in frame.drones]
    allp = np.concatenate(pts) if pts else np.zeros((0, 2))
    if allp.shape[0] == 0:
        x0, y0, x1, y1 = 0, 0, w, h
    else:
        x0 = max(int(np.floor(allp[:, 0].min())) - margin_cells, 0)
        y0 = max(int(np.floor(allp[:, 1].min())) - margin_cells, 0)
        x1 = min(int(np.ceil(allp[:, 0].max())) + 1 + margin_cells, w)
        y1 = min(int(np.ceil(allp[:, 1].max())) + 1 + margin_cells, h)
    return Viewport(x0, y0, x1, y1, max(1, round(target_px / max(x1 - x0, y1 - y0))))


def _draw_wedges(canvas: Image.Image, frame: Frame, vp: Viewport) -> Image.Image:
    """The canvas with every drone's FoV wedge blended in, translucent in its colour."""
    overlay = Image.new("RGBA", canvas.size, (0, 0, 0, 0))
    od = ImageDraw.Draw(overlay)
    r = frame.range_cells * vp.scale
    for d in frame.drones:
        cx, cy = vp.px(d.x_cell, d.y_cell)
        box = (cx - r, cy - r, cx + r, cy + r)
        fill = (*d.colour, WEDGE_ALPHA)
        if frame.fov_deg >= 360.0:
            od.ellipse(box, fill=fill)
        else:
            yaw_deg = float(np.degrees(d.yaw_rad))  # PIL angles run clockwise on screen: toward +y, as yaw does
            od.pieslice(box, yaw_deg - frame.fov_deg / 2, yaw_deg + frame.fov_deg / 2, fill=fill)
    return Image.alpha_composite(canvas.convert("RGBA"), overlay).convert("RGB")


def _draw_drone(draw: ImageDraw.ImageDraw, d: DroneMark, vp: Viewport, font: Any, with_path: bool) -> None:
    """Trail, goal, body, heading tick, mode ring and label of one drone."""
    s = vp.scale
    trail = [vp.px(float(x), float(y)) for x, y in d.trail_cells.reshape(-1, 2)]
    if len(trail) >= 2:
        draw.line(trail, fill=d.colour, width=max(1, s // 2 + 1), joint="curve")
    cx, cy = vp.px(d.x_cell, d.y_cell)
    if d.goal_cells is not None:
        gx, gy = vp.px(*d.goal_cells)
        k = s + 3
        draw.line([(cx, cy), (gx, gy)], fill=d.colour, width=1)
        draw.line([(gx - k, gy - k), (gx + k, gy + k)], fill=d.colour, width=2)
        draw.line([(gx - k, gy + k), (gx + k, gy - k)], fill=d.colour, width=2)
    r = max(4.0, 1.5 * s)
    tick = r + 2 * s + 4
    draw.line([(cx, cy), (cx + tick * np.cos(d.yaw_rad), cy + tick * np.sin(d.yaw_rad))], fill=d.colour,
              width=max(2, s // 2 + 1))
    draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=d.colour, outline=(255, 255, 255))
    ring = {"lost": LOST_RGB, "estop": ESTOP_RGB}.get(d.mode)
    if ring is not None:
        q = r + 4
        draw.ellipse((cx - q, cy - q, cx + q, cy + q), outline=ring, width=3)
    label = f"{d.label} {d.path_m:.0f} m" if with_path else d.label
    if d.mode in ("lost", "estop"):
        label += f" ({d.mode})"
    draw.text((cx + r + 3, cy - r - 12), label, fill=d.colour, font=font, stroke_width=1, stroke_fill=FREE_RGB)


def draw_frame(frame: Frame, vp: Viewport, with_paths: bool = False) -> Image.Image:
    """An RGB picture of one frame: caption bar, belief map, FoV wedges, trails, goals, drones and labels.

    Args:
        frame: What to draw.
        vp: The crop and scale.
        with_paths: Label each drone with its path length too (the final map).
    """
    sub = frame.grid[vp.y0 : vp.y1, vp.x0 : vp.x1]
    h, w = sub.shape
    base = Image.fromarray(_LUT[sub], "RGB").resize((w * vp.scale, h * vp.scale), Image.Resampling.NEAREST)
    canvas = Image.new("RGB", vp.size_px(), CAPTION_BG_RGB)
    canvas.paste(base, (0, CAPTION_PX))
    canvas = _draw_wedges(canvas, frame, vp)
    draw = ImageDraw.Draw(canvas)
    font = _font(11 + vp.scale)
    for d in frame.drones:
        _draw_drone(draw, d, vp, font, with_paths)
    draw.rectangle((0, 0, canvas.width, CAPTION_PX - 1), fill=CAPTION_BG_RGB)
    draw.text((6, 3), frame.caption, fill=(255, 255, 255), font=_font(13))
    return canvas


# ---------------------------------------------------------------------------------------------------- writing
def pick_evenly(n: int, k: int) -> list[int]:
    """At most `k` indices of `range(n)`, evenly spread, the first and the last included."""
    if n <= k:
        return list(range(n))
    return sorted({int(v) for v in np.linspace(0, n - 1, k).round()})


def write_gif(images: Sequence[Image.Image], path: Path, fps: float, colours: int) -> Path:
    """An animated GIF of RGB frames on one adaptive palette (taken from a few frames), unrepeated, looping;
    the last frame is held a little longer."""
    sample = [images[i] for i in pick_evenly(len(images), 4)]
    w, h = images[0].size
    montage = Image.new("RGB", (w, h * len(sample)))
    for i, im in enumerate(sample):
        montage.paste(im, (0, i * h))
    palette = montage.quantize(colors=colours, method=Image.Quantize.MEDIANCUT)
    frames = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    frame_ms = max(20, round(1000 / fps))
    durations = [frame_ms] * (len(frames) - 1) + [max(frame_ms, LAST_FRAME_HOLD_MS)]
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0, optimize=True)
    return path


def write_mp4(images: Sequence[Image.Image], path: Path, fps: float) -> Path | None:
    """An H.264 MP4 of the frames through `ffmpeg` (raw RGB frames on its stdin); None where ffmpeg is not on PATH.

    Raises:
        SwarmError: ffmpeg failed.
    """
    exe = shutil.which("ffmpeg")
    if exe is None:
        return None
    w, h = images[0].size
    cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
           "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264",
           "-pix_fmt", "yuv420p", "-movflags", "+faststart", str(path)]
    with subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) as proc:
        assert proc.stdin is not None and proc.stderr is not None
        try:
            for im in images:
                proc.stdin.write(im.convert("RGB").tobytes())
            proc.stdin.close()
        except BrokenPipeError:
            pass
        err = proc.stderr.read().decode(errors="replace")
        rc = proc.wait(timeout=300)
    if rc != 0:
        path.unlink(missing_ok=True)
        raise SwarmError(f"ffmpeg failed (exit {rc}): {err.strip()[-300:]}")
    return path


def write_coverage_png(coverage: Sequence[tuple[float, float, float]], path: Path, title: str) -> Path:
    """Coverage against the longest path and against time, side by side (from (t_s, coverage, max_path_m))."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arr = np.asarray(coverage, dtype=np.float64).reshape(-1, 3)
    fig, (by_path, by_time) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    by_path.plot(arr[:, 2], 100 * arr[:, 1], color="#1f77b4")
    by_path.set_xlabel("longest path [m]")
    by_path.set_ylabel("coverage [%]")
    by_time.plot(arr[:, 0], 100 * arr[:, 1], color="#d62728")
    by_time.set_xlabel("time since the first message [s]")
    for ax in (by_path, by_time):
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    if arr.shape[0] == 0:
        by_path.text(0.5, 0.5, "no coverage messages recorded", ha="center", transform=by_path.transAxes)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_animation(frames: Sequence[Frame], out: Path, stem: str, s: RenderSettings, result: RenderResult,
                    final_name: str, mp4: bool = False, warn: Warn = _stderr) -> None:
    """`<stem>.gif` (at most `s.max_frames` frames), optionally `<stem>.mp4`, and the last frame at twice the
    scale as `final_name`; the written files go into `result`."""
    vp = viewport_for(frames[-1], s.target_px)
    images = [draw_frame(frames[i], vp) for i in pick_evenly(len(frames), s.max_frames)]
    gif = write_gif(images, out / f"{stem}.gif", s.fps, s.colours)
    result.files.append(gif)
    result.frames[gif.name] = len(images)
    if mp4:
        try:
            written = write_mp4(images, out / f"{stem}.mp4", s.fps)
        except SwarmError as exc:
            result.warnings.append(str(exc))
            warn(f"warning: no {stem}.mp4: {exc}")
        else:
            if written is not None:
                result.files.append(written)
    final = draw_frame(frames[-1], replace(vp, scale=2 * vp.scale), with_paths=True)
    final.save(out / final_name, optimize=True)
    result.files.append(out / final_name)


# ---------------------------------------------------------------------------------------------------- recordings
def scene_frame(scene: MissionScene, colours: dict[str, RGB], t_s: float) -> Frame | None:
    """The frame of a scene now (None before its map is known); `colours` keeps each drone's colour."""
    grid, info = scene.grid, scene.info
    if grid is None or info is None:
        return None
    origin = np.array([info.start_col, info.start_row], dtype=np.float64)
    marks = []
    for agent, d in scene.drones.items():
        colour = colours.setdefault(agent, DRONE_RGB[len(colours) % len(DRONE_RGB)])
        x, y = scene.to_cell(d.x_m, d.y_m)
        trail = np.asarray(d.trail, dtype=np.float64).reshape(-1, 2) / info.cell_m + origin
        goal = None if d.goal is None else scene.to_cell(d.goal[0], d.goal[1])
        marks.append(DroneMark(agent, colour, x, y, d.yaw_rad, trail, d.mode, d.path_m, goal))
    fov_deg, range_m = scene.sensor()
    caption = (f"t {t_s:6.1f} s   coverage {100 * scene.coverage_now():5.1f} %   "
               f"longest path {scene.max_path_m():5.1f} m")
    return Frame(grid.copy(), tuple(sorted(marks, key=lambda m: m.label)), caption, fov_deg,
                 range_m / info.cell_m)


def recording_frames(path: Path, s: RenderSettings, warn: Warn = _stderr) -> tuple[list[Frame], MissionScene,
                                                                                    list[str]]:
    """Frames of a recording, one each `s.speed / s.fps` s of recorded (monotonic) time plus the final state.

    More than `2 * s.max_frames` frames are thinned to every other one as they come (the interval doubles), so
    memory stays bounded on a long mission.

    Returns:
        (frames, the scene at the end, the reader's problems as text, each also given to `warn`).

    Raises:
        SwarmError: the recording holds no map info (nothing to draw on).
    """
    reader = RecordingReader(path)
    scene = MissionScene()
    colours: dict[str, RGB] = {}
    frames: list[Frame] = []
    step_ns = max(1, round(1e9 * s.speed / s.fps))
    next_ns: int | None = None
    last_ns: int | None = None
    for smp in reader.samples():
        if next_ns is None:
            next_ns = smp.t_mono_ns
        while smp.t_mono_ns >= next_ns:
            frame = scene_frame(scene, colours, (next_ns - (scene.t0_ns or next_ns)) / 1e9)
            if frame is not None:
                frames.append(frame)
            next_ns += step_ns
            if len(frames) > 2 * s.max_frames:
                frames = frames[::2]
                next_ns += step_ns
                step_ns *= 2
        scene.feed(smp.key, smp.payload, smp.t_mono_ns)
        last_ns = smp.t_mono_ns
    problems = [str(p) for p in reader.problems]
    for p in problems:
        warn(f"damaged recording: {p}")
    final = scene_frame(scene, colours, ((last_ns or 0) - (scene.t0_ns or last_ns or 0)) / 1e9)
    if final is None:
        raise SwarmError(f"{path}: the recording holds no map info (no MapInfo message on <mission>/map/info), "
                         "so there is no map to draw")
    frames.append(final)
    return frames, scene, problems


def render_recording(path: Path, out: Path, s: RenderSettings, warn: Warn = _stderr) -> RenderResult:
    """`mission.gif` (+ `mission.mp4` with ffmpeg), `final_map.png` and `coverage.png` of a recording in `out`."""
    frames, scene, problems = recording_frames(path, s, warn)
    result = RenderResult(problems=problems)
    write_animation(frames, out, "mission", s, result, "final_map.png", mp4=True, warn=warn)
    name = scene.info.name if scene.info is not None else path.stem
    result.files.append(write_coverage_png(scene.coverage, out / "coverage.png",
                                           f"{name}: {len(scene.drones)} drones"))
    return result


# ---------------------------------------------------------------------------------------------------- episodes
def world_frame(world: ExplorationWorld, trails: list[list[tuple[float, float]]]) -> Frame:
    """The frame of a lockstep world now; each agent's current cell is appended to its trail in `trails`."""
    xy = world.graph.xy[world.nodes].astype(np.float64)
    marks = []
    for i in range(world.n_agents):
        trails[i].append((float(xy[i, 0]), float(xy[i, 1])))
        marks.append(DroneMark(f"agent {i}", DRONE_RGB[i % len(DRONE_RGB)], float(xy[i, 0]), float(xy[i, 1]),
                               float(np.radians(world.headings[i])), np.array(trails[i]),
                               path_m=float(world.lengths_m[i])))
    m = world.metrics
    caption = (f"step {world.step_count:3d}   explored {100 * m.explored_rate:5.1f} %   "
               f"longest path {float(world.lengths_m.max()):5.1f} m")
    return Frame(world.belief.belief.copy(), tuple(marks), caption, world.cfg.fov_deg, world.cfg.range_cells)


def episode_frames(grid: GridMap, planner_spec: str, n_agents: int, cfg: WorldConfig,
                   seed: int) -> tuple[list[Frame], ExplorationWorld]:
    """Play an episode again as `shared.eval.episode.run_episode` does, with a frame after init and each step."""
    world = ExplorationWorld(grid, n_agents, cfg, seed)
    planner = make_planner(planner_spec)
    planner.reset(n_agents, cfg, seed)
    world.metrics.planner = planner.name
    oracle = grid if getattr(planner, "needs_ground_truth", False) else None
    trails: list[list[tuple[float, float]]] = [[] for _ in range(n_agents)]
    frames = [world_frame(world, trails)]
    run_loop(world, PlannerDecider(planner, oracle), lambda w, _outcome: frames.append(world_frame(w, trails)))
    return frames, world


def episode_files(target: Path) -> list[Path]:
    """The episode files of a `marvel sim` folder (`episode.json`), a `marvel bench` folder (`episodes/*.json`,
    by name) or one episode file.

    Raises:
        SwarmError: none found.
    """
    if target.is_file():
        return [target]
    if (target / "episode.json").is_file():
        return [target / "episode.json"]
    files = sorted((target / "episodes").glob("*.json"))
    if not files:
        raise SwarmError(f"{target}: neither episode.json nor episodes/*.json (a `marvel sim` or `marvel bench` "
                         "output folder)")
    return files


def episode_map(name: str, maps: Path | None) -> GridMap:
    """The map of an episode: `gen-K` is generated map K, any other name `<maps>/<name>.png`.

    Raises:
        MapError: a file map without a folder, or not in it.
    """
    m = re.fullmatch(r"gen-(\d+)", name)
    if m:
        return load_one(f"generated:{m.group(1)}")
    if maps is None:
        raise MapError(f"map {name!r} is a map file: give its folder with --maps FOLDER")
    f = maps / f"{name}.png"
    if not f.is_file():
        raise MapError(f"map {name!r}: {f} not found (--maps)")
    return load_one(str(f))


def _bench_settings(folder: Path) -> dict[str, Any]:
    """The `settings` of a benchmark folder's summary.json ({} if there is none)."""
    f = folder / "summary.json"
    if not f.is_file():
        return {}
    try:
        settings = json.loads(f.read_text()).get("settings", {})
    except (ValueError, AttributeError):
        return {}
    return settings if isinstance(settings, dict) else {}


def render_episodes(target: Path, out: Path, s: RenderSettings, warn: Warn = _stderr) -> RenderResult:
    """Re-run the first `s.limit` episodes of a results folder: `<episode>.gif` and `<episode>_final.png` each.

    The map folder is `s.maps`, else the benchmark's own `maps` setting where that is a folder. A re-run whose
    explored rate or step count differs from the file's is reported (a changed planner or world since).
    """
    folder = target if target.is_dir() else target.parent
    settings = _bench_settings(folder)
    maps = s.maps
    if maps is None and isinstance(settings.get("maps"), str) and Path(settings["maps"]).is_dir():
        maps = Path(settings["maps"])
    sticky = int(settings.get("sticky_frontier_passes", WorldConfig.sticky_frontier_passes))
    result = RenderResult()
    for f in episode_files(target)[: s.limit]:
        try:
            ep = json.loads(f.read_text())
            name, n, seed, spec = str(ep["map_name"]), int(ep["n_agents"]), int(ep["seed"]), str(ep["planner"])
            cfg = WorldConfig(fov_deg=float(ep["fov_deg"]), range_m=float(ep["range_m"]),
                              sticky_frontier_passes=sticky)
        except (ValueError, KeyError, TypeError) as exc:
            raise SwarmError(f"{f}: not an episode file ({exc})") from exc
        frames, world = episode_frames(episode_map(name, maps), spec, n, cfg, seed)
        m = world.metrics
        want = float(ep.get("explored_rate", m.explored_rate))
        if abs(m.explored_rate - want) > 1e-9 or int(ep.get("steps", m.steps)) != m.steps:
            note = (f"{f.name}: the re-run explored {100 * m.explored_rate:.2f} % in {m.steps} steps, the file "
                    f"says {100 * want:.2f} % in {ep.get('steps')} (planner or world changed since?)")
            result.warnings.append(note)
            warn(f"warning: {note}")
        write_animation(frames, out, f.stem, s, result, f"{f.stem}_final.png", warn=warn)
    return result


def render(target: Path, out: Path | None, s: RenderSettings, warn: Warn = _stderr) -> RenderResult:
    """Pictures of a recording (a file) or of a results folder's episodes (a folder or an episode `.json`).

    Args:
        target: `mission.mcap` / `mission.rec`, a `marvel sim` / `marvel bench` folder, or one episode file.
        out: Folder to write into (default: `render/` beside the recording, or inside the results folder).
        s: Settings.
        warn: Where damage and mismatches are told as they are found (stderr).

    Raises:
        SwarmError: no such file, nothing to draw, a map or planner that cannot be had.
    """
    if not target.exists():
        raise SwarmError(f"{target}: no such file or folder")
    episodes = target.is_dir() or target.suffix == ".json"
    if out is None:
        out = (target if target.is_dir() else target.parent) / "render"
    out.mkdir(parents=True, exist_ok=True)
    if episodes:
        return render_episodes(target, out, s, warn)
    return render_recording(target, out, s, warn)

"""`marvel render`: a mission recording built here from real messages becomes a GIF whose frames show the drone
moving and the map filling in, a final map and a coverage plot; a damaged recording still renders and its damage
is reported; a recording without map info is refused; an MP4 goes through ffmpeg where one is on PATH; a `marvel
sim` folder is re-run into a multi-frame GIF that matches its episode file."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.cli import main
from services.monitor.recording import Recorder
from services.monitor.render import (
    DRONE_RGB,
    LOST_RGB,
    RenderSettings,
    recording_frames,
    render,
    viewport_for,
)
from shared.errors import MapError, SwarmError
from shared.msgs.cells import pack_cells, pack_values
from shared.msgs.codec import encode
from shared.msgs.models import AgentState, Goal, Header, MapDelta, MapInfo, Mission

H, W, CELL_M, START = 40, 60, 0.4, (10, 20)
ROOM_ROWS = (15, 26)
"""Free rows [15, 25] of the corridor; rows 14 and 26 are its walls."""
STEPS = 100
STEP_NS = 100_000_000
T0_NS = 5_000_000_000
FAST = RenderSettings(speed=5.0, fps=10.0)
"""A frame each 0.5 s of the 10 s test mission."""


def _hdr(seq: int, t_ns: int) -> Header:
    return Header(sender="test", seq=seq, t_mono_ns=t_ns, t_wall_ns=t_ns)


def _corridor_cells(col0: int, col1: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat cells and values of columns [col0, col1) of the corridor: free inside, walls above and below."""
    rows = np.arange(ROOM_ROWS[0] - 1, ROOM_ROWS[1] + 1)
    cols = np.arange(col0, min(col1, W))
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    values = np.where((rr == rows[0]) | (rr == rows[-1]), 1, 255).astype(np.uint8)
    return (rr * W + cc).ravel(), values.ravel()


def write_mission(path: Path, with_info: bool = True) -> Path:
    """A 10 s two-drone mission: cf1 flies 16 m along the corridor (goals ahead), the map server reveals the
    corridor as it goes and reports coverage; cf2 hovers near the start and is lost for the last 2 s."""
    rec = Recorder(path)
    if with_info:
        info = MapInfo(hdr=_hdr(0, T0_NS), name="corridor", height=H, width=W, cell_m=CELL_M, start_col=START[0],
                       start_row=START[1], n_free=11 * W)
        rec.write(T0_NS, T0_NS, "marvel/t/map/info", encode(info))
    revealed = 0
    for k in range(STEPS + 1):
        t = T0_NS + k * STEP_NS
        seq = k + 1
        x_m = 16.0 * k / STEPS
        col = START[0] + round(x_m / CELL_M)
        if col + 10 > revealed:
            cells, values = _corridor_cells(revealed, col + 10)
            delta = MapDelta(hdr=_hdr(seq, t), rev=k + 1, base_rev=k, cells=pack_cells(cells),
                             values=pack_values(values), source="cf1")
            rec.write(t, t, "marvel/t/map/delta", encode(delta))
            revealed = col + 10
        st = AgentState(hdr=_hdr(seq, t), agent="cf1", x_m=x_m, y_m=0.0, z_m=1.0, yaw_rad=0.0, path_m=x_m)
        rec.write(t, t, "marvel/t/agent/cf1/state", encode(st))
        mode = "lost" if k >= 80 else "hovering"
        st2 = AgentState(hdr=_hdr(seq, t), agent="cf2", x_m=0.0, y_m=1.2, z_m=1.0, yaw_rad=np.pi / 2, mode=mode)
        rec.write(t, t, "marvel/t/agent/cf2/state", encode(st2))
        if k % 10 == 0:
            goal = Goal(hdr=_hdr(seq, t), agent="cf1", goal_id=k // 10, x_m=x_m + 2.0, y_m=0.0, z_m=1.0,
                        yaw_rad=0.0, intent_seq=k // 10)
            rec.write(t, t, "marvel/t/agent/cf1/goal", encode(goal))
        if k % 5 == 0:
            mission = Mission(hdr=_hdr(seq, t), rev=k, coverage=min(1.0, revealed / W), state="running")
            rec.write(t, t, "marvel/t/mission", encode(mission))
    rec.close()
    return path


def _frame_rgb(gif: Path, index: int) -> np.ndarray:
    with Image.open(gif) as im:
        im.seek(index)
        return np.asarray(im.convert("RGB")).astype(np.int32)


def _near(img: np.ndarray, rgb: tuple[int, int, int], tol: int) -> np.ndarray:
    return np.all(np.abs(img - np.asarray(rgb)) <= tol, axis=-1)


def test_that_a_recording_renders_to_a_small_gif_whose_frames_show_the_drone_moving_and_the_map_filling_in(
        tmp_path: Path) -> None:
    # Fixture
    rec = write_mission(tmp_path / "mission.mcap")
    # Test
    result = render(rec, None, FAST)
    # Assert: the files, in render/ beside the recording
    out = tmp_path / "render"
    gif, final, coverage = out / "mission.gif", out / "final_map.png", out / "coverage.png"
    assert {gif, final, coverage} <= set(result.files) and all(f.stat().st_size > 0 for f in result.files)
    assert not result.problems and not result.warnings
    assert (out / "mission.mp4").exists() == (shutil.which("ffmpeg") is not None)
    with Image.open(gif) as im:
        n, size = im.n_frames, im.size
    assert 15 <= n <= 22 and result.frames["mission.gif"] == n  # a frame each 0.5 s of 10 s, plus the end
    assert gif.stat().st_size < 2_000_000
    # the map fills in: many more known-free pixels at the end
    first, last = _frame_rgb(gif, 0), _frame_rgb(gif, n - 1)
    assert first.shape[:2] == (size[1], size[0])
    free_first, free_last = _near(first, (246, 246, 240), 12).sum(), _near(last, (246, 246, 240), 12).sum()
    assert free_last > 2 * free_first > 0
    # cf1 is drawn where it is: at its last position in the last frame, not there in the first
    frames, _scene, _ = recording_frames(rec, FAST)
    vp = viewport_for(frames[-1], FAST.target_px)
    cf1 = next(d for d in frames[-1].drones if d.label == "cf1")
    px, py = (round(v) for v in vp.px(cf1.x_cell, cf1.y_cell))
    assert _near(last[py - 1 : py + 2, px - 1 : px + 2], DRONE_RGB[0], 30).all()
    assert not _near(first[py - 1 : py + 2, px - 1 : px + 2], DRONE_RGB[0], 30).any()
    # the lost drone has its orange ring on the final map (and in no early frame)
    final_rgb = np.asarray(Image.open(final).convert("RGB")).astype(np.int32)
    assert _near(final_rgb, LOST_RGB, 0).sum() > 20
    assert _near(first, LOST_RGB, 20).sum() == 0
    with Image.open(final) as im:
        assert im.width > size[0]  # larger than a frame


def test_that_a_long_recording_is_thinned_to_evenly_spaced_frames_and_at_most_max_frames(tmp_path: Path) -> None:
    # Fixture: a frame each 0.1 s of 10 s asked for, but at most 4 in the GIF
    rec = write_mission(tmp_path / "mission.mcap")
    s = RenderSettings(speed=1.0, fps=10.0, max_frames=4)
    # Test
    frames, _scene, _ = recording_frames(rec, s)
    result = render(rec, tmp_path / "out", s)
    # Assert: thinned as they came (at most 2 * max + 1 kept), evenly spaced, the end last
    t_s = [float(f.caption.split()[1]) for f in frames]
    assert 4 <= len(frames) <= 9 and t_s[-1] == pytest.approx(10.0)
    gaps = np.diff(t_s[:-1])
    assert gaps.min() == pytest.approx(gaps.max()) and gaps.min() > 0.1
    with Image.open(tmp_path / "out" / "mission.gif") as im:
        assert im.n_frames == result.frames["mission.gif"] == 4


def test_that_a_damaged_recording_still_renders_and_its_damage_is_reported(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Fixture: 200 bytes overwritten at 60 % of the file, and the end (summary, footer) cut off
    data = bytearray(write_mission(tmp_path / "good.mcap").read_bytes())
    at = int(0.6 * len(data))
    data[at : at + 200] = b"\xc1" * 200
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data[: int(0.9 * len(data))]))
    # Test
    code = main(["render", str(bad), "--out", str(tmp_path / "pics"), "--speed", "5"])
    # Assert
    err = capsys.readouterr()
    assert code == 0, err.err
    assert "damaged recording: offset" in err.err
    with Image.open(tmp_path / "pics" / "mission.gif") as im:
        assert im.n_frames > 5
    assert (tmp_path / "pics" / "final_map.png").is_file() and (tmp_path / "pics" / "coverage.png").is_file()
    assert "mission.gif" in err.out and "frames" in err.out


def test_that_a_recording_without_map_info_is_refused_with_a_clear_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = write_mission(tmp_path / "nomap.mcap", with_info=False)
    with pytest.raises(SwarmError, match="no map info"):
        render(rec, tmp_path / "out", FAST)
    assert main(["render", str(rec)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("marvel: error:") and "no map info" in err
    assert not (tmp_path / "render" / "mission.gif").exists()


def test_that_the_mp4_goes_through_ffmpeg_when_it_is_on_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Fixture: an `ffmpeg` that stores its stdin (the raw RGB frames) in its last argument
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "ffmpeg"
    fake.write_text('#!/bin/sh\nfor a; do last=$a; done\ncat > "$last"\n')
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    rec = write_mission(tmp_path / "mission.mcap")
    # Test
    result = render(rec, tmp_path / "out", FAST)
    # Assert: every GIF frame went to ffmpeg as raw rgb24
    mp4 = tmp_path / "out" / "mission.mp4"
    assert mp4 in result.files and not result.warnings
    with Image.open(tmp_path / "out" / "mission.gif") as im:
        w, h = im.size
    assert mp4.stat().st_size == result.frames["mission.gif"] * w * h * 3


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The output of `marvel sim --agents 2 --planner nearest`."""
    out = tmp_path_factory.mktemp("sim")
    assert main(["sim", "--agents", "2", "--planner", "nearest", "--out", str(out)]) == 0
    return out


def test_that_a_sim_folder_is_re_run_into_a_multi_frame_gif_that_matches_its_episode(
        sim_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    episode = json.loads((sim_dir / "episode.json").read_text())
    # Test
    assert main(["render", str(sim_dir)]) == 0
    # Assert: a frame after init and after every step, the same episode as the file (no mismatch warning)
    err = capsys.readouterr().err
    assert "warning" not in err, err
    gif = sim_dir / "render" / "episode.gif"
    with Image.open(gif) as im:
        assert im.n_frames == min(episode["steps"] + 1, RenderSettings().max_frames) > 10
    assert gif.stat().st_size < 2_000_000 and (sim_dir / "render" / "episode_final.png").is_file()
    first, last = _frame_rgb(gif, 0), _frame_rgb(gif, episode["steps"])
    assert _near(last, (246, 246, 240), 12).sum() > 2 * _near(first, (246, 246, 240), 12).sum()


def test_that_a_bench_folder_renders_its_first_episodes_and_a_file_map_needs_its_folder(
        sim_dir: Path, tmp_path: Path) -> None:
    # Fixture: a bench-like folder with two episodes of generated maps and one of a map file
    episode = json.loads((sim_dir / "episode.json").read_text())
    (tmp_path / "episodes").mkdir()
    for name in ("a", "b"):
        (tmp_path / "episodes" / f"{name}.json").write_text(json.dumps(episode))
    # Test: only the first --limit episodes
    result = render(tmp_path, None, RenderSettings(limit=1, max_frames=20))
    # Assert
    assert sorted(f.name for f in result.files) == ["a.gif", "a_final.png"] and result.frames == {"a.gif": 20}
    # a map file is looked up in --maps
    (tmp_path / "episodes" / "a.json").write_text(json.dumps({**episode, "map_name": "3801"}))
    with pytest.raises(MapError, match="--maps"):
        render(tmp_path, None, RenderSettings(limit=1))
    with pytest.raises(MapError, match="not found"):
        render(tmp_path, None, RenderSettings(limit=1, maps=tmp_path))

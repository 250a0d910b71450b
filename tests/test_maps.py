"""The reference map loader on good and bad files, numeric order, map specifications."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from shared.errors import MapError
from shared.world.cells import FREE, OCCUPIED
from shared.world.maps import list_map_files, load_map
from shared.world.mapspec import maps_exist, resolve_maps


def _pixels() -> np.ndarray:
    """500x500: obstacle everywhere, a free block rows/cols 250..399, a 25x25 marker at rows 300..324,
    cols 326..350 (the reference's test map 1 marker reduces to rows 150..161, cols 163..174)."""
    img = np.full((500, 500), 127, dtype=np.uint8)
    img[250:400, 250:400] = 195
    img[300:325, 326:351] = 208
    return img


def _save(img: np.ndarray, path: Path, mode: str = "L") -> Path:
    Image.fromarray(img).convert(mode).save(path)
    return path


def test_that_a_good_map_pools_binarises_and_finds_the_reference_start(tmp_path: Path) -> None:
    m = load_map(_save(_pixels(), tmp_path / "1.png"))
    assert m.name == "1" and m.shape == (250, 250)
    assert m.start_cell == (173, 150)  # the 11th marker cell of the top row, as in the reference
    assert set(np.unique(m.gt).tolist()) == {FREE, OCCUPIED}
    assert m.n_free == 75 * 75


def test_that_a_min_pool_makes_a_cell_with_any_obstacle_pixel_an_obstacle(tmp_path: Path) -> None:
    img = _pixels()
    img[260, 261] = 127  # one obstacle pixel in cell (130, 130)
    m = load_map(_save(img, tmp_path / "x.png"))
    assert m.gt[130, 130] == OCCUPIED and m.gt[130, 131] == FREE


def _marker_in_wall(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[300:325, 326:351] = 195
    a[50:75, 50:75] = 208
    return a


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda a: a[:400, :400], "expected 500x500"),
        (lambda a: np.where(a == 195, 100, a).astype(np.uint8), "unexpected pixel values"),
        (lambda a: np.where(a == 208, 195, a).astype(np.uint8), "no start marker"),
        (_marker_in_wall, "not inside free space"),
    ],
)
def test_that_bad_maps_get_a_clear_error_naming_the_file(tmp_path: Path, edit, message: str) -> None:
    path = _save(edit(_pixels()), tmp_path / "bad.png")
    with pytest.raises(MapError, match=message) as err:
        load_map(path)
    assert "bad.png" in str(err.value)


def test_that_non_greyscale_or_broken_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(MapError, match="greyscale"):
        load_map(_save(_pixels(), tmp_path / "rgb.png", "RGB"))
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    with pytest.raises(MapError, match=r"junk\.png"):
        load_map(junk)
    with pytest.raises(MapError):
        load_map(tmp_path / "missing.png")


def test_that_map_files_sort_numerically(tmp_path: Path) -> None:
    for name in ("10", "2", "1", "b", "a"):
        _save(_pixels(), tmp_path / f"{name}.png")
    assert [p.stem for p in list_map_files(tmp_path)] == ["1", "2", "10", "a", "b"]
    assert [s.name for s in resolve_maps(str(tmp_path), limit=3)] == ["1", "2", "10"]
    # a slice of that order, as the trainer splits training and validation maps
    assert [s.name for s in resolve_maps(f"{tmp_path}[:3]")] == ["1", "2", "10"]
    assert [s.name for s in resolve_maps(f"{tmp_path}[3:]")] == ["a", "b"]
    assert [s.name for s in resolve_maps(f"{tmp_path}[-2:],generated:1")] == ["a", "b", "gen-0"]
    assert maps_exist(f"{tmp_path}[3:]") and not maps_exist(f"{tmp_path / 'nothing'}[3:]")
    with pytest.raises(MapError, match="no such map folder"):
        resolve_maps(f"{tmp_path / 'nothing'}[:3]")


def test_that_map_specifications_resolve_and_bad_ones_fail(tmp_path: Path) -> None:
    assert [s.name for s in resolve_maps("generated:3")] == ["gen-0", "gen-1", "gen-2"]
    assert [s.seed for s in resolve_maps("generated:5-6")] == [5, 6]
    for bad in ("generated:x", str(tmp_path / "nothing"), ""):
        with pytest.raises(MapError):
            resolve_maps(bad)


def test_that_the_validation_maps_load_with_the_reference_start_rule(val_dir: Path) -> None:
    files = list_map_files(val_dir)
    assert len(files) == 200 and files[0].stem == "3801"
    m = load_map(files[0])
    sx, sy = m.start_cell
    assert m.gt[sy, sx] == FREE and 0.33 < m.n_free / m.gt.size < 0.5

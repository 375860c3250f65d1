"""Map files: 8- and 16-bit grey PNGs read to the same map; values that fit no 8 bits are refused."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from dare_jax.core.config import EnvConfig
from dare_jax.maps.io import FREE_PX, START_PX, WALL_PX, MapError, load_map, preprocess_image

CFG = EnvConfig(map_h=20, map_w=20)


def _image() -> np.ndarray:
    """A 40 x 40 px DARE-format map: a walled room with a start patch and a wall inside."""
    img = np.full((40, 40), WALL_PX, np.uint8)
    img[2:38, 2:38] = FREE_PX
    img[10:20, 10:20] = START_PX
    img[2:30, 25:27] = WALL_PX
    return img


def _write16(path, values: np.ndarray) -> None:
    Image.fromarray(values.astype(np.uint16)).save(path)  # mode I;16
    with Image.open(path) as im:
        assert im.mode.startswith("I")


@pytest.mark.parametrize("scale", ["times257", "shift8"])
def test_a_16_bit_png_reads_as_its_8_bit_map(tmp_path, scale):
    img = _image()
    Image.fromarray(img).save(tmp_path / "m8.png")
    wide = img.astype(np.uint32) * 257 if scale == "times257" else img.astype(np.uint32) << 8
    _write16(tmp_path / "m16.png", wide)
    free8, start8 = load_map(tmp_path / "m8.png", CFG)
    free16, start16 = load_map(tmp_path / "m16.png", CFG)
    np.testing.assert_array_equal(free16, free8)
    np.testing.assert_array_equal(start16, start8)
    assert not free16[:, 13].all()  # the inner wall is a wall, not wrapped into free space


def test_grey_values_that_do_not_fit_8_bits_are_refused_by_name():
    img = _image().astype(np.int32)
    img[0, 0] = 300
    with pytest.raises(MapError, match=r"mine\.png: grey values 127\.\.300 do not fit 8 bits"):
        preprocess_image(img, CFG, name="mine.png")
    with pytest.raises(MapError, match="integer grey values"):
        preprocess_image(_image().astype(np.float32), CFG, name="mine.png")


def test_skip_maps_leaves_out_the_first_files_in_name_order(tmp_path):
    """``resolve_maps(..., skip=N)`` (``evaluate`` and ``demos --skip-maps``): the maps after
    the first N file names, then at most ``limit``; a skip that leaves none is one clear error."""
    from dare_jax.maps.sources import resolve_maps

    for i in range(5):  # the inner wall moves with i, so each map is told apart by its free cells
        img = _image()
        img[2:30, 25:27] = FREE_PX
        img[2:30, 4 + 6 * i:6 + 6 * i] = WALL_PX
        Image.fromarray(img).save(tmp_path / f"{i}.png")
    names, free, start = resolve_maps(str(tmp_path), CFG)
    assert names == [f"{i}.png" for i in range(5)]
    for skip, limit, want in ((0, 2, [0, 1]), (2, None, [2, 3, 4]), (1, 3, [1, 2, 3]), (3, 9, [3, 4])):
        got = resolve_maps(str(tmp_path), CFG, limit, skip=skip)
        assert got[0] == [f"{i}.png" for i in want]
        np.testing.assert_array_equal(got[1], free[want])
        np.testing.assert_array_equal(got[2], start[want])
    with pytest.raises(MapError, match="--skip-maps 5 leaves none of the 5 maps"):
        resolve_maps(str(tmp_path), CFG, skip=5)

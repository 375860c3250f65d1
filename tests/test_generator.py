"""Tests of the JAX map generator (dare_jax.maps.generator)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from scipy import ndimage

from dare_jax.core.config import EnvConfig, small_config
from dare_jax.maps import generator as gen
from dare_jax.maps.io import load_maps, preprocess_image, render_image

CFG = EnvConfig()
N_MAPS = 256
EIGHT = np.ones((3, 3), bool)  # 8-connectivity


@pytest.fixture(scope="module")
def batch():
    """256 maps from one vmapped call."""
    free, start = gen.generate_maps(jax.random.PRNGKey(0), N_MAPS, CFG)
    return np.asarray(free), np.asarray(start)


def test_shapes_and_dtypes(batch):
    free, start = batch
    assert free.shape == (N_MAPS, CFG.map_h, CFG.map_w) and free.dtype == bool
    assert start.shape == (N_MAPS, 2) and start.dtype == np.int32


def test_one_connected_free_component(batch):
    free, _ = batch
    counts = [ndimage.label(f, structure=EIGHT)[1] for f in free]
    assert set(counts) == {1}
    # also 4-connected: blocks only ever join the free set next to it
    assert {ndimage.label(f)[1] for f in free} == {1}


def test_start_free_central_and_encodable(batch):
    free, start = batch
    x, y = start[:, 0], start[:, 1]
    assert free[np.arange(N_MAPS), y, x].all()
    # the 10 cells left of the start are free too (render_image needs them)
    for i in range(N_MAPS):
        assert free[i, y[i], x[i] - 10:x[i] + 1].all()
    # start blocks sit around the map centre (DARE: block rows / columns 6..13 of 20)
    bx, by = (2 * (x - 10)) // 25, (2 * y) // 25
    assert ((bx >= 6) & (bx <= 13) & (by >= 6) & (by <= 13)).all()
    assert len({(a, b) for a, b in zip(bx, by)}) >= 20  # many start positions


def test_free_fraction_bounds_and_mean(batch):
    free, _ = batch
    frac = free.mean(axis=(1, 2))
    assert frac.min() >= 0.35 and frac.max() <= 0.50
    assert abs(frac.mean() - 0.412) < 0.02  # DARE train maps: 0.412 +- 0.028
    assert 0.015 < frac.std() < 0.04


def test_walled_border(batch):
    free, _ = batch
    edge = 12  # the outer ring of 5 m blocks covers at least 12 cells of 0.4 m
    assert not free[:, :edge].any() and not free[:, -edge:].any()
    assert not free[:, :, :edge].any() and not free[:, :, -edge:].any()


def test_one_wall_island(batch):
    """Like every DARE map, the free space has one loop: wall = border piece + 1 island."""
    free, _ = batch
    pieces = np.array([ndimage.label(~f)[1] for f in free])
    assert (pieces == 2).mean() >= 0.95


def test_rooms_and_corridors(batch):
    """Not noise: free cells come in block-sized pieces, walls are whole blocks."""
    free, _ = batch
    # every free cell lies in a free 12 x 12 window (free areas are >= 1 block wide)
    f = free[:32]
    win = np.zeros_like(f)
    for i in range(len(f)):
        core = ndimage.binary_erosion(f[i], structure=np.ones((12, 12)), border_value=0)
        win[i] = ndimage.binary_dilation(core, structure=np.ones((12, 12)))
    assert (win | ~f).all()


def test_vmap_equals_loop_and_same_seed_same_maps(batch):
    """The batch's maps one by one (another compiled program, run twice): the same maps, so
    a seed makes one set of maps however it is run."""
    free, start = batch
    keys = jax.random.split(jax.random.PRNGKey(0), N_MAPS)
    for i in (0, 1, 7, 200):
        for _ in range(2 if i == 0 else 1):
            f, s = gen.generate_map(keys[i], CFG)
            np.testing.assert_array_equal(np.asarray(f), free[i])
            np.testing.assert_array_equal(np.asarray(s), start[i])


def test_different_seeds_differ(batch):
    free, _ = batch
    assert len({f.tobytes() for f in free}) == N_MAPS  # keys of one batch
    other = jax.random.split(jax.random.PRNGKey(1), N_MAPS)  # generate_maps(PRNGKey(1), ...)'s keys
    for i in (0, 1, 7):
        assert not (np.asarray(gen.generate_map(other[i], CFG)[0]) == free[i]).all()


def test_generate_blocks(batch):
    free, start = batch
    key = jax.random.split(jax.random.PRNGKey(0), N_MAPS)[5]
    blocks = np.asarray(gen.generate_blocks(key, CFG))
    assert blocks.shape == (20, 20) and blocks.dtype == bool
    assert not blocks[0].any() and not blocks[-1].any()
    assert not blocks[:, 0].any() and not blocks[:, -1].any()
    assert ndimage.label(blocks)[1] == 1
    np.testing.assert_array_equal(np.asarray(gen.blocks_to_cells(blocks, CFG)), free[5])
    _, start_block = gen.generate_layout(key, CFG)
    assert blocks[int(start_block[1]), int(start_block[0])]
    np.testing.assert_array_equal(np.asarray(gen.start_cell_of_block(start_block, CFG)), start[5])


def test_render_round_trip(batch):
    free, start = batch
    for i in range(0, N_MAPS, 16):
        img = render_image(free[i], start[i])
        f2, s2 = preprocess_image(img, CFG)
        np.testing.assert_array_equal(f2, free[i])
        np.testing.assert_array_equal(s2, start[i])


def test_generated_image_loads_like_the_map(batch):
    """A DARE-format image of the layout (start block 208) loads to the same map."""
    free, start = batch
    keys = jax.random.split(jax.random.PRNGKey(0), N_MAPS)
    img = np.asarray(gen.generate_image(keys[3], CFG))
    assert img.shape == (2 * CFG.map_h, 2 * CFG.map_w) and img.dtype == np.uint8
    assert set(np.unique(img)) <= {127, 195, 208} and (img == 208).sum() == 25 * 25
    f2, s2 = preprocess_image(img, CFG)
    np.testing.assert_array_equal(f2, free[3])
    np.testing.assert_array_equal(s2, start[3])


def test_block_geometry():
    geo = gen.block_geometry(CFG)
    assert (geo.blocks_h, geo.blocks_w) == (20, 20)
    assert (geo.row_block == np.arange(500) // 25).all()
    assert geo.rows_whole.tolist() == [12] * 20
    assert geo.rows_split.sum() == 10  # odd block edges: a cell straddles two blocks
    assert gen.n_blocks(60, 0.4) == 5


def test_small_config():
    cfg = small_config()
    n = 8
    free, start = gen.generate_maps(jax.random.PRNGKey(3), n, cfg)
    free, start = np.asarray(free), np.asarray(start)
    assert free.shape == (n, cfg.map_h, cfg.map_w) and start.shape == (n, 2)
    for i in range(n):
        assert ndimage.label(free[i], structure=EIGHT)[1] == 1
        assert free[i, start[i, 1], start[i, 0]]
        assert not free[i, 0].any() and not free[i, :, -1].any()
        f2, s2 = preprocess_image(render_image(free[i], start[i]), cfg)
        np.testing.assert_array_equal(f2, free[i])
        np.testing.assert_array_equal(s2, start[i])


def test_too_small_map_refused():
    with pytest.raises(ValueError):
        gen.generate_map(jax.random.PRNGKey(0), small_config(map_h=20, map_w=20))


def test_matches_dare_free_fraction(batch, dare_maps_dir):
    _, real, _ = load_maps(dare_maps_dir, CFG, limit=100)
    real_frac = real.mean(axis=(1, 2))
    gen_frac = batch[0].mean(axis=(1, 2))
    assert abs(real_frac.mean() - gen_frac.mean()) < 0.02
    assert abs(real_frac.std() - gen_frac.std()) < 0.015

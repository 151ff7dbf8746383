"""Tiling: the grid, and joining a person cut by a tile edge back into one box."""

from __future__ import annotations

import numpy as np
import pytest

from dynfilter_detectors.tiling import TiledBoxes, TileGrid, merge_tiled, parse_tiles, tile_rects

WIDTH, HEIGHT = 1000, 400
FULL = (0, 0, WIDTH, HEIGHT)


def test_parse_tiles_and_grid():
    assert parse_tiles("none") is None and parse_tiles("1x1") is None
    assert parse_tiles("3x2") == TileGrid(3, 2)
    with pytest.raises(ValueError, match="COLSxROWS"):
        parse_tiles("3by2")
    rects = tile_rects(WIDTH, HEIGHT, TileGrid(2, 1, overlap=0.2))
    assert rects == [(0, 0, 556, 400), (444, 0, 1000, 400)]  # 556 px tiles, 112 px overlap
    rects = tile_rects(WIDTH, HEIGHT, TileGrid(3, 2))
    assert len(rects) == 6 and rects[-1][2:] == (WIDTH, HEIGHT)


def merged(rows, tiles):
    """rows: (box, score, rect) -> merged boxes, sorted by x1."""
    boxes = np.array([r[0] for r in rows], float)
    tiled = TiledBoxes(boxes, np.array([r[1] for r in rows]), np.zeros(len(rows), int), np.array([r[2] for r in rows]))
    result = merge_tiled(tiled, WIDTH, HEIGHT, 0.45, tiles=np.array(tiles))
    return result.boxes[np.argsort(result.boxes[:, 0])]


def test_two_fragments_across_a_tile_edge_become_one_box():
    left, right = (0, 0, 556, 400), (444, 0, 1000, 400)
    # A person from x 420 to 640: the left tile sees x 420-556, the right tile 444-640.
    rows = [
        ((420, 100, 556, 380), 0.7, left),  # cut by the left tile's right edge
        ((444, 105, 640, 378), 0.6, right),
    ]  # cut by the right tile's left edge
    boxes = merged(rows, [left, right])
    assert len(boxes) == 1
    np.testing.assert_allclose(boxes[0], (420, 100, 640, 380))


def test_fragment_inside_a_whole_box_is_dropped_and_neighbours_stay_apart():
    left, right = (0, 0, 556, 400), (444, 0, 1000, 400)
    rows = [
        ((400, 90, 700, 390), 0.8, FULL),  # the whole person, seen in the full image
        ((444, 95, 690, 385), 0.9, right),  # the right tile's fragment (cut at x 444)
        ((560, 120, 600, 250), 0.5, right),  # a small person beside, inside the right tile
        ((100, 100, 140, 200), 0.6, left),  # a small person far from any edge
        ((520, 200, 556, 260), 0.4, left),
    ]  # cut by the left tile's edge, wholly inside
    # the right tile, which saw that area whole and found nothing there: dropped.
    boxes = merged(rows, [left, right])
    assert len(boxes) == 3
    np.testing.assert_allclose(boxes[0], (100, 100, 140, 200))
    np.testing.assert_allclose(boxes[1], (400, 90, 700, 390))
    np.testing.assert_allclose(boxes[2], (560, 120, 600, 250))


def test_side_by_side_people_cut_by_an_edge_are_not_joined():
    left, right = (0, 0, 556, 400), (444, 0, 1000, 400)
    rows = [
        ((400, 100, 556, 300), 0.7, left),  # person A (x 400-600) cut at the left tile's edge
        ((444, 102, 600, 300), 0.7, right),  # A again, cut by the right tile's edge
        ((606, 100, 680, 300), 0.7, right),
    ]  # person B right beside A, not cut
    boxes = merged(rows, [left, right])
    assert len(boxes) == 2
    np.testing.assert_allclose(boxes[0], (400, 100, 600, 300))
    np.testing.assert_allclose(boxes[1], (606, 100, 680, 300))


def test_an_object_filling_the_overlap_stays_one_box():
    left, right = (0, 0, 556, 400), (444, 0, 1000, 400)
    rows = [
        ((446, 100, 556, 300), 0.7, left),  # touches the left tile's edge
        ((444, 100, 554, 300), 0.6, right),
    ]  # touches the right tile's edge
    boxes = merged(rows, [left, right])
    assert len(boxes) == 1
    np.testing.assert_allclose(boxes[0], (446, 100, 556, 300))


def test_band_tiles_cover_the_horizon_band_within_the_budget():
    from dynfilter_detectors.tiling import band_tiles

    tiles = band_tiles(1242, 375, 416)
    top, bottom = round(0.25 * 375), round(0.85 * 375)
    side = bottom - top
    assert all(r[1] == top and r[3] == bottom and r[2] - r[0] == side for r in tiles.rects)
    assert tiles.rects[0][0] == 0 and tiles.rects[-1][2] == 1242
    gaps = [b[0] - a[2] for a, b in zip(tiles.rects, tiles.rects[1:])]
    assert max(gaps) <= -0.19 * side  # neighbours overlap by about 20 %
    assert len(tiles.rects) == 7 and tiles.input_size % 32 == 0
    assert len(tiles.rects) * (tiles.input_size / 416) ** 2 <= 1.5
    # A portrait image whose band is taller than it is wide: one tile as wide as the image.
    portrait = band_tiles(300, 600, 416)
    assert portrait.rects == [(0, 150, 300, 450)] and portrait.input_size == 416  # never above the model's

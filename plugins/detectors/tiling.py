"""Tiled detection for small, distant people: overlapping tiles plus the whole image, merged.

A fixed-size model (YOLOX-Nano: 416 x 416) shrinks a 1242-pixel-wide street image
by 3x, and a distant pedestrian 20 pixels tall becomes 7 -- below what the model
finds. Running it on overlapping tiles as well as on the whole image magnifies the
small ones; the price is one more inference per tile.

Merging: a person cut by a tile's inner edge is seen as a partial box in that tile,
another partial in the neighbouring tile (the tiles overlap) and often a whole box
in the full image. :func:`merge_tiled` joins a box that touches an inner tile edge
with the fragment (same class) that continues it across that edge -- cut by its own
tile's opposite edge, reaching past the line and overlapping it strongly along the
edge -- into their union. Then it drops fragments that lie wholly inside another
tile (which saw the whole object) or mostly inside a kept whole box, and runs NMS.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .yolo_decoding import nms

__all__ = [
    "TileGrid",
    "parse_tiles",
    "tiles_problem",
    "tile_rects",
    "BandTiles",
    "band_tiles",
    "TiledBoxes",
    "merge_tiled",
]

#: A box side within this many pixels of a tile's inner edge counts as cut by it...
EDGE_TOLERANCE_PX = 4.0
#: ...or within this share of the tile's size (a large object's box stops short of the edge).
EDGE_TOLERANCE_SHARE = 0.03


@dataclass(frozen=True)
class TileGrid:
    """``cols`` x ``rows`` tiles overlapping by ``overlap`` (a fraction of a tile's size)."""

    cols: int
    rows: int
    overlap: float = 0.2

    @property
    def count(self) -> int:
        return self.cols * self.rows


def parse_tiles(spec: str) -> TileGrid | str | None:
    """``"none"`` -> None; ``"band"`` -> "band" (:func:`band_tiles`); ``"COLSxROWS"`` (e.g. ``"2x2"``,
    ``"3x2"``: 3 across, 2 down) -> a grid."""
    text = str(spec).strip().lower()
    if text in ("", "none", "off", "1x1"):
        return None
    if text == "band":
        return "band"
    match = re.fullmatch(r"(\d+)\s*x\s*(\d+)", text)
    if not match or int(match.group(1)) < 1 or int(match.group(2)) < 1:
        raise ValueError(f"tiles must be 'none', 'band' or COLSxROWS such as '2x2' or '3x2', got {spec!r}")
    return TileGrid(int(match.group(1)), int(match.group(2)))


def tiles_problem(spec: str) -> str | None:
    """What is wrong with a tiles option's value, or None (the options' ``check``: a config error names
    the table and the key)."""
    try:
        parse_tiles(spec)
    except ValueError:
        return "expected 'none', 'band' or COLSxROWS such as '2x2' or '3x2'"
    return None


def tile_rects(width: int, height: int, grid: TileGrid) -> list[tuple[int, int, int, int]]:
    """Integer ``(x0, y0, x1, y1)`` tiles covering the image, evenly spaced, overlapping."""

    def spans(length: int, count: int) -> list[tuple[int, int]]:
        if count == 1:
            return [(0, length)]
        size = length / (count - (count - 1) * grid.overlap)
        step = size * (1.0 - grid.overlap)
        return [(int(round(i * step)), min(length, int(round(i * step + size)))) for i in range(count)]

    return [(x0, y0, x1, y1) for y0, y1 in spans(height, grid.rows) for x0, x1 in spans(width, grid.cols)]


@dataclass(frozen=True)
class BandTiles:
    """Square tiles along the image's horizon band and the model input size they run at."""

    rects: list[tuple[int, int, int, int]]
    input_size: int


def band_tiles(
    width: int,
    height: int,
    model_input: int,
    *,
    band: tuple[float, float] = (0.25, 0.85),
    overlap: float = 0.2,
    budget: float = 1.5,
    stride: int = 32,
) -> BandTiles:
    """Tiles only where people can be: the band of rows ``band`` (shares of the height) around the horizon.

    A street camera sees standing people between the horizon and the road in front
    (KITTI tracking 0016: rows 153-297 of 375), never in the sky or on the bonnet. The
    rule: square tiles as tall as the band (no letterbox padding is wasted), as many as
    cover the width with ``overlap``; they all run in one call at the largest input
    size (a multiple of ``stride``, at most ``model_input``) whose pixel count over all
    tiles stays within ``budget`` full-image inferences (CPU time grows with pixels).
    """
    top, bottom = int(round(band[0] * height)), int(round(band[1] * height))
    side = max(1, min(bottom - top, width))
    count = 1 if side >= width else int(np.ceil((width - overlap * side) / (side * (1.0 - overlap))))
    step = (width - side) / (count - 1) if count > 1 else 0.0
    rects = [(int(round(i * step)), top, int(round(i * step)) + side, top + side) for i in range(count)]
    size = int(model_input * np.sqrt(budget / count) // stride * stride)
    return BandTiles(rects, int(np.clip(size, stride, model_input)))


@dataclass
class TiledBoxes:
    """Detections of every view (whole image and tiles) in full-image pixels.

    ``boxes`` K x 4, ``scores`` K, ``class_ids`` K, ``rects`` K x 4: the view
    (tile, or the whole image) each box was found in.
    """

    boxes: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray
    rects: np.ndarray


def _cut_lines(boxes: np.ndarray, rects: np.ndarray, width: int, height: int) -> np.ndarray:
    """K x 4 (left, top, right, bottom): the inner tile edge cutting each side, NaN if none."""
    cuts = np.full(boxes.shape, np.nan)
    inner = np.stack([rects[:, 0] > 0, rects[:, 1] > 0, rects[:, 2] < width, rects[:, 3] < height], axis=1)
    tol_x = np.maximum(EDGE_TOLERANCE_PX, EDGE_TOLERANCE_SHARE * (rects[:, 2] - rects[:, 0]))
    tol_y = np.maximum(EDGE_TOLERANCE_PX, EDGE_TOLERANCE_SHARE * (rects[:, 3] - rects[:, 1]))
    near = np.stack(
        [
            boxes[:, 0] <= rects[:, 0] + tol_x,
            boxes[:, 1] <= rects[:, 1] + tol_y,
            boxes[:, 2] >= rects[:, 2] - tol_x,
            boxes[:, 3] >= rects[:, 3] - tol_y,
        ],
        axis=1,
    )
    cut = inner & near
    cuts[cut] = rects[cut]
    return cuts


def _interval_overlap(a0, a1, b0, b1) -> np.ndarray:
    """Overlap of intervals [a0, a1] and [b0, b1] as a share of the shorter one.

    The shorter one, because a fragment is often narrower than the whole object
    (head and shoulders above a tile edge, legs spread below it).
    """
    inter = np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0, None)
    return inter / np.maximum(np.minimum(a1 - a0, b1 - b0), 1e-9)


def _continuation(i: int, side: int, boxes, cuts, class_ids, alive, min_overlap: float) -> int | None:
    """The box continuing box ``i`` across its cut ``side`` (0 left, 1 top, 2 right, 3 bottom)."""
    line = cuts[i, side]
    axis = side % 2  # 0: the cut is a vertical line (x), 1: horizontal (y)
    lo, hi = boxes[:, axis], boxes[:, axis + 2]
    # Across the edge: the partner reaches past the line, away from the box's own side.
    beyond = (hi > line + EDGE_TOLERANCE_PX) if side >= 2 else (lo < line - EDGE_TOLERANCE_PX)
    # ...and it overlaps the box on this side of the line (it is the same object).
    touching = (lo < boxes[i, axis + 2]) & (hi > boxes[i, axis])
    other = 1 - axis
    along = _interval_overlap(boxes[i, other], boxes[i, other + 2], boxes[:, other], boxes[:, other + 2])
    # ...and it is itself a fragment, cut on the opposite side by its own tile's edge: only two
    # fragments are joined. A whole box beyond the line (full image, or a tile that saw
    # all of the object) absorbs the fragment by containment instead (_drop_fragments), so a
    # fragment of one person in a crowd never stretches another person's box.
    opposite = ~np.isnan(cuts[:, (side + 2) % 4])
    candidates = alive & beyond & touching & opposite & (class_ids == class_ids[i]) & (along >= min_overlap)
    candidates[i] = False
    if not candidates.any():
        return None
    scored = np.where(candidates, along, -1.0)
    return int(np.argmax(scored))


def merge_tiled(
    tiled: TiledBoxes,
    width: int,
    height: int,
    iou_threshold: float,
    min_overlap: float = 0.7,
    containment: float = 0.7,
    tiles: np.ndarray | None = None,
) -> TiledBoxes:
    """Join boxes cut by inner tile edges, then NMS; returns the merged detections.

    ``min_overlap`` is the least overlap of two fragments' extents along the cut
    edge (a share of the shorter extent) for them to be one object; ``containment``
    the share of a still-cut box's area inside a kept box of the same class above
    which it is dropped as a fragment. ``tiles`` (T x 4, the tile rects without the
    whole image): a box still cut after joining that lies wholly inside another tile
    is dropped (see :func:`_drop_fragments_seen_whole`). In NMS, for objects at
    least half a tile in size, a box one view saw whole wins over a joined one.
    """
    boxes = tiled.boxes.astype(np.float64).copy()
    scores = tiled.scores.astype(np.float64).copy()
    class_ids = tiled.class_ids.copy()
    cuts = _cut_lines(boxes, tiled.rects.astype(np.float64), width, height)
    alive = np.ones(len(boxes), dtype=bool)
    joined = np.zeros(len(boxes), dtype=bool)
    for _ in range(8):  # each pass joins across one more edge; a box has at most 4
        merged_any = False
        for i in np.argsort(-scores, kind="stable"):
            for side in range(4):
                if not alive[i] or np.isnan(cuts[i, side]):
                    continue
                j = _continuation(i, side, boxes, cuts, class_ids, alive, min_overlap)
                if j is None:
                    continue
                union = np.concatenate([np.minimum(boxes[i, :2], boxes[j, :2]), np.maximum(boxes[i, 2:], boxes[j, 2:])])
                # A side of the union is cut where a contributor reaching it was cut there.
                new_cuts = np.full(4, np.nan)
                for s in range(4):
                    for k in (i, j):
                        if abs(boxes[k, s] - union[s]) <= EDGE_TOLERANCE_PX and not np.isnan(cuts[k, s]):
                            new_cuts[s] = cuts[k, s]
                boxes[i], cuts[i], scores[i] = union, new_cuts, max(scores[i], scores[j])
                alive[j], joined[i] = False, True
                merged_any = True
        if not merged_any:
            break
    if tiles is not None and len(tiles):
        _drop_fragments_seen_whole(boxes, scores, cuts, tiled.rects, np.asarray(tiles, np.float64), alive, joined)
    index = np.flatnonzero(alive)
    boxes, scores, class_ids, cuts = boxes[index], scores[index], class_ids[index], cuts[index]
    rects, joined = tiled.rects[index], joined[index]
    # For objects as large as half a tile, NMS prefers a box one view saw whole over one
    # joined from fragments, whatever their scores: the whole image resolves them well, and
    # joining is a reconstruction that may have joined two people. Small objects (what tiles
    # are for) are left to the scores: their whole-image boxes are the unreliable ones.
    whole = ~joined & np.isnan(cuts).all(axis=1)
    if tiles is not None and len(tiles):
        tile_w = float(np.median(tiles[:, 2] - tiles[:, 0]))
        tile_h = float(np.median(tiles[:, 3] - tiles[:, 1]))
        large = ((boxes[:, 2] - boxes[:, 0]) >= 0.5 * tile_w) | ((boxes[:, 3] - boxes[:, 1]) >= 0.5 * tile_h)
        whole &= large
    else:
        whole[:] = False
    keep = nms(boxes, scores + 2.0 * whole, iou_threshold, class_ids)
    keep = _drop_fragments(keep, boxes, class_ids, cuts, containment)
    return TiledBoxes(boxes[keep].astype(np.float32), scores[keep].astype(np.float32), class_ids[keep], rects[keep])


def _drop_fragments_seen_whole(boxes, scores, cuts, rects, tiles, alive, joined) -> None:
    """Drop (in ``alive``) fragments that lie wholly inside another tile.

    That tile saw the whole object at the same magnification: either it found it
    (its box stands for the object) or it did not (the fragment is a guess from a
    part -- chair backs cut at a tile edge look like shoulders). One exception: two
    fragments that each lie inside the other's tile (an object filling the overlap)
    stand for each other; the higher-scoring one stays.
    """
    rects = np.asarray(rects, dtype=np.float64)
    fragment = alive & ~joined & ~np.isnan(cuts).all(axis=1)  # joined boxes came from two views

    def inside(k, rect) -> bool:
        return bool(
            rect[0] <= boxes[k, 0] and rect[1] <= boxes[k, 1] and rect[2] >= boxes[k, 2] and rect[3] >= boxes[k, 3]
        )

    for i in np.argsort(-scores, kind="stable"):
        if not fragment[i] or not alive[i]:
            continue
        for tile in tiles:
            if (tile == rects[i]).all() or not inside(i, tile):
                continue
            from_tile = np.flatnonzero(alive & (rects == tile).all(axis=1))
            overlapping = [k for k in from_tile if _overlaps(boxes[i], boxes[k])]
            mutual = all(fragment[k] and inside(k, rects[i]) and scores[k] <= scores[i] for k in overlapping)
            if not overlapping or not mutual:
                alive[i] = False
                break


def _overlaps(a, b) -> bool:
    return bool(min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1]))


def _drop_fragments(keep: np.ndarray, boxes, class_ids, cuts, containment: float) -> np.ndarray:
    """Drop kept boxes that are still cut and lie mostly inside another kept box of their class."""
    result = []
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    for k in keep:
        if np.isnan(cuts[k]).all():
            result.append(k)
            continue
        others = keep[(keep != k) & (class_ids[keep] == class_ids[k]) & (areas[keep] > areas[k])]
        if len(others):
            ix = np.clip(np.minimum(boxes[k, 2], boxes[others, 2]) - np.maximum(boxes[k, 0], boxes[others, 0]), 0, None)
            iy = np.clip(np.minimum(boxes[k, 3], boxes[others, 3]) - np.maximum(boxes[k, 1], boxes[others, 1]), 0, None)
            if (ix * iy / max(areas[k], 1e-9)).max() >= containment:
                continue
        result.append(k)
    return np.asarray(result, dtype=np.int64)

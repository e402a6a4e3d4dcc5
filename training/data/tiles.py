"""Batches of whole tiles for ensemble sample mining.

A left tile (T_h x T_w) comes with a right tile widened by ``margin`` px on both sides, so
that left tile pixel x finds its match at right tile column x - d + margin. Right columns
that fall outside the real image are flagged, and samples there are masked out.

With ``left_context`` the left crop is as wide as the right one (``margin`` more columns on each
side) and both crops take ``rows`` more rows above and below, so that the mined centre sees the
image around it as the whole-image features do; only the centre (T_h x T_w) is mined. Columns
and rows beyond the image repeat its edge.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from training.data.augment import augment
from training.data.sample import StereoSample

# The network input: x / 255 then (x - MEAN) / STD, as the original code (8-bit); the service
# applies the same constants to its normalised 0..1 images.
INPUT_MEAN = 0.4346
INPUT_STD = 0.1949


@dataclass
class TileBatch:
    left: np.ndarray  # (B, 1, Th, Tw) float32, network-normalised
    right: np.ndarray  # (B, 1, Th, Tw + 2 * margin)
    match_x: np.ndarray  # (B, Th, Tw) float32: right tile column of the match (NaN unknown)
    occluded: np.ndarray  # (B, Th, Tw) bool
    right_real: np.ndarray  # (B, Th, Tw + 2 * margin) bool: column inside the real right image
    margin: int
    #: the mined centre's place in the crops: rows [rows, rows + Th) of both, columns
    #: [left_margin, left_margin + Tw) of the left one (0 and 0 without context)
    rows: int = 0
    left_margin: int = 0


def crop_tile(
    s: StereoSample,
    rng: np.random.Generator,
    th: int,
    tw: int,
    margin: int,
    rows: int = 0,
    left_context: bool = False,
):
    """(left, right, match_x, occluded, right_real) of one tile; see the module docstring."""
    h, w = s.shape
    if h < th or w < tw:
        raise ValueError(f"sample {s.source} ({w}x{h}) smaller than the tile {tw}x{th}")
    # keep the context inside the image where it fits (fewer repeated edge rows and columns)
    my = rows if h >= th + 2 * rows else 0
    mx = margin if w >= tw + 2 * margin else 0
    for _ in range(20):
        y0 = int(rng.integers(my, h - th - my + 1))
        x0 = int(rng.integers(mx, w - tw - mx + 1))
        d = s.disparity[y0 : y0 + th, x0 : x0 + tw]
        if np.isfinite(d).mean() > 0.5:
            break
    cols = np.arange(x0 - margin, x0 + tw + margin)
    real = (cols >= 0) & (cols < w)
    ys = np.clip(np.arange(y0 - rows, y0 + th + rows), 0, h - 1)
    right = s.right[ys][:, np.clip(cols, 0, w - 1)]
    if left_context:
        left = s.left[ys][:, np.clip(cols, 0, w - 1)]
    else:
        left = s.left[ys][:, x0 : x0 + tw]
    x = np.arange(tw, dtype=np.float32)[None, :]
    match = x - d + margin
    return (
        left,
        right,
        match.astype(np.float32),
        s.occluded[y0 : y0 + th, x0 : x0 + tw],
        np.broadcast_to(real, (th, right.shape[1])),
    )


def make_batch(
    sources: list[tuple[float, Callable[[np.random.Generator], StereoSample]]],
    rng: np.random.Generator,
    batch: int,
    tile: tuple[int, int],
    margin: int,
    augment_strength: float = 1.0,
    rows: int = 0,
    left_context: bool = False,
) -> TileBatch:
    """Draw ``batch`` tiles, each from a source picked by weight, augmented."""
    weights = np.array([w for w, _ in sources], float)
    weights /= weights.sum()
    parts = []
    for _ in range(batch):
        _, draw = sources[rng.choice(len(sources), p=weights)]
        s = augment(draw(rng), rng, augment_strength)
        parts.append(crop_tile(s, rng, tile[0], tile[1], margin, rows, left_context))
    norm = lambda a: ((a - INPUT_MEAN) / INPUT_STD).astype(np.float32)  # noqa: E731
    return TileBatch(
        left=norm(np.stack([p[0] for p in parts]))[:, None],
        right=norm(np.stack([p[1] for p in parts]))[:, None],
        match_x=np.stack([p[2] for p in parts]),
        occluded=np.stack([p[3] for p in parts]),
        right_real=np.stack([p[4] for p in parts]),
        margin=margin,
        rows=rows,
        left_margin=margin if left_context else 0,
    )

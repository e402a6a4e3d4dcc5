"""Image pyramid (scale 1/2^k) and the per-level plan of the multi-resolution matcher."""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import distance_transform_edt

from service.core.refusals import Refused

#: The smallest level an NCC window (7 x 7) and SGM can work on, in pixels per side.
MIN_LEVEL_SIZE = 8


@dataclass(frozen=True)
class Level:
    """One pyramid level: scale 1/2^index, its shape, matcher and disparity range (level pixels)."""

    index: int
    shape: tuple[int, int]
    matcher: str
    disp_min: int
    disp_max: int
    #: the SGM penalties the matcher used at this level (set when the level is matched)
    penalties: dict | None = None
    #: the widest search interval of a valid pixel (candidates), after the cap
    widest_band: int | None = None
    #: valid pixels (both views) whose interval was narrowed to ``MatchConfig.max_band``
    capped_pixels: int | None = None
    #: row strips the level was matched in (``MatchConfig.memory_budget_mb``; results do not
    #: depend on them)
    strips: int | None = None
    #: the fused cost's factor on its aggregated inputs' SGM penalties for this pair (its card's
    #: ``fusion.noise_adaptive``: above 1 where sensor noise drowns the texture); None for
    #: other costs
    aggregation_scale: float | None = None

    def as_dict(self) -> dict:
        d = asdict(self)
        d["scale"] = 1.0 / 2**self.index
        return d


def level_shape(shape: tuple[int, int], k: int) -> tuple[int, int]:
    """Shape of level k: ceil(H / 2^k) x ceil(W / 2^k)."""
    return (math.ceil(shape[0] / 2**k), math.ceil(shape[1] / 2**k))


def coarsest_level(
    shape: tuple[int, int], disp_min: int, disp_max: int, max_coarse_range: int = 32, min_coarse_size: int = 64
) -> int:
    """The coarsest level index K.

    The smallest k whose range (disp_max - disp_min) / 2^k is at most ``max_coarse_range``,
    but never so coarse that the smaller image side drops under ``min_coarse_size``.
    """
    span = disp_max - disp_min
    k_range = 0
    while span / 2**k_range > max_coarse_range:
        k_range += 1
    k_size = 0
    while min(shape) / 2 ** (k_size + 1) >= min_coarse_size:
        k_size += 1
    return min(k_range, k_size)


def plan_levels(
    shape: tuple[int, int],
    disp_min: int,
    disp_max: int,
    matchers: dict[int, str] | str = "ncc",
    levels: int | None = None,
    max_coarse_range: int = 32,
    min_coarse_size: int = 64,
    learned: Collection[int] | None = None,
) -> list[Level]:
    """Levels from coarsest to finest (index K .. 0).

    ``matchers`` maps a level index to a matcher name, or names one matcher for all.
    ``levels`` forces the number of levels (K + 1); by default it follows ``coarsest_level``.
    ``learned``: the levels a request asks the learned model for; one that the plan does not
    have is refused (learned-level-outside) rather than run as NCC unsaid; a pyramid whose
    coarsest level would be under ``MIN_LEVEL_SIZE`` too (too-many-levels).
    """
    if min(shape) < MIN_LEVEL_SIZE:
        raise Refused(
            "image-too-small", "left", f"image {shape[1]}x{shape[0]} is too small: each side needs {MIN_LEVEL_SIZE} px"
        )
    if levels is None:
        top = coarsest_level(shape, disp_min, disp_max, max_coarse_range, min_coarse_size)
    else:
        assert levels >= 1, levels  # the request schema's range
        top = levels - 1
    coarse = level_shape(shape, top)
    if min(coarse) < MIN_LEVEL_SIZE:
        raise Refused(
            "too-many-levels",
            "levels",
            f"image {shape[1]}x{shape[0]} is too small for {top + 1} pyramid level(s): "
            f"the coarsest would be {coarse[1]}x{coarse[0]}, under {MIN_LEVEL_SIZE} px",
        )
    beyond = sorted(k for k in (learned or ()) if k > top)
    if beyond:
        raise Refused(
            "learned-level-outside",
            "learned_levels",
            f"learned level {beyond[0]} is not a level of this pair's pyramid, which has "
            + ("one level, 0 (full resolution)" if top == 0 else f"levels 0 (full resolution) to {top}")
            + "; give learned levels within them",
        )
    plan = []
    for k in range(top, -1, -1):
        name = matchers if isinstance(matchers, str) else matchers.get(k, "ncc")
        plan.append(Level(k, level_shape(shape, k), name, math.floor(disp_min / 2**k), math.ceil(disp_max / 2**k)))
    return plan


def downsample(image: np.ndarray) -> np.ndarray:
    """Half-resolution image by 2 x 2 averaging (odd sizes: the last row/column repeated)."""
    h, w = image.shape
    if h % 2 or w % 2:
        image = np.pad(image, ((0, h % 2), (0, w % 2)), mode="edge")
    img = image.astype(np.float32, copy=False)
    return 0.25 * (img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2])


def fill_nodata(image: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``image`` with each nodata pixel set to the value of the nearest valid one, so that no
    fill value makes a false edge for the matching windows or the adaptive P2 (a copy when
    anything changes; an image without valid pixels is returned as it is)."""
    if valid.all() or not valid.any():
        return image
    iy, ix = distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return image[iy, ix]


def masked_downsample(image: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Half-resolution (image, valid): a coarse pixel is valid when at least 2 of its 4 children
    are, and its value is the mean of its valid children only (nodata never leaks in). A fully
    valid image is plain ``downsample``d."""
    if valid.all():
        half = downsample(image)
        return half, np.ones(half.shape, bool)
    h, w = image.shape
    img = np.where(valid, image, 0).astype(np.float32)
    ok = valid.astype(np.float32)
    if h % 2 or w % 2:
        pad = ((0, h % 2), (0, w % 2))
        img, ok = np.pad(img, pad, mode="edge"), np.pad(ok, pad, mode="edge")
    total = img[0::2, 0::2] + img[1::2, 0::2] + img[0::2, 1::2] + img[1::2, 1::2]
    count = ok[0::2, 0::2] + ok[1::2, 0::2] + ok[0::2, 1::2] + ok[1::2, 1::2]
    mean = np.divide(total, count, out=np.zeros_like(total), where=count > 0)
    return mean.astype(np.float32), count >= 2


def build(image: np.ndarray, valid: np.ndarray, top: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(image, valid)] for levels 0 .. top: masked 2 x 2 means (``masked_downsample``), and at
    every level nodata filled from the nearest valid pixel (``fill_nodata``)."""
    valid = valid.astype(bool, copy=False)
    image = image.astype(np.float32, copy=False)
    out = [(fill_nodata(image, valid), valid)]
    raw, ok = image, valid
    for _ in range(top):
        raw, ok = masked_downsample(raw, ok)
        out.append((fill_nodata(raw, ok), ok))
    return out

"""Sensor noise of a stereo pair and how far it drowns the texture (grey units of the images).

``image_noise`` / ``pair_noise`` estimate the noise's standard deviation (Immerkaer 1996, over
the flattest blocks); ``noise_ratio`` divides it by the weaker texture of the left view;
``noise_scale`` maps that ratio to a factor on SGM penalties: 1 on clean pairs, more where noise
drowns the texture (the fused cost's aggregated inputs, the NCC levels).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import correlate, minimum_filter, uniform_filter

#: Immerkaer's mask: the difference of two Laplacians, blind to grey planes and ramps
IMMERKAER_MASK = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
#: side (px) of the blocks ``pair_noise`` ranks, and the share of the flattest it averages
NOISE_BLOCK = 8
NOISE_FLAT_SHARE = 0.1


def image_noise(image: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Sensor noise of a grey image (its standard deviation, in the image's grey units), after
    Immerkaer (1996): the mean absolute response to the Laplacian-difference mask, times
    sqrt(pi / 2) / 6, over the flattest ``NOISE_FLAT_SHARE`` of the ``NOISE_BLOCK`` px blocks
    whose pixels are all valid (texture leaks into the others); 0 when no block is."""
    img = image.astype(np.float32, copy=False)
    h, w = img.shape
    if h < 3 or w < 3:
        return 0.0
    r = np.abs(correlate(img, IMMERKAER_MASK)[1:-1, 1:-1])
    ok = np.ones(r.shape, bool) if valid is None else minimum_filter(valid, 3, mode="constant", cval=False)[1:-1, 1:-1]
    b = NOISE_BLOCK
    nh, nw = r.shape[0] // b, r.shape[1] // b
    if nh == 0 or nw == 0:
        return 0.0
    blocks = r[: nh * b, : nw * b].reshape(nh, b, nw, b).mean(axis=(1, 3))
    full = ok[: nh * b, : nw * b].reshape(nh, b, nw, b).all(axis=(1, 3))
    values = np.sort(blocks[full])
    if values.size == 0:
        return 0.0
    flat = values[: max(1, int(NOISE_FLAT_SHARE * values.size))]
    return float(np.sqrt(np.pi / 2) / 6 * flat.mean())


def pair_noise(left: np.ndarray, right: np.ndarray, left_valid=None, right_valid=None) -> float:
    """``image_noise`` of a pair: the mean of its views' (the same for the pair and its mirror)."""
    return 0.5 * (image_noise(left, left_valid) + image_noise(right, right_valid))


#: the percentile of the left view's 5 x 5 grey deviation that ``noise_ratio`` divides by
NOISE_TEXTURE_PERCENTILE = 25.0


def grey_deviation(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 standard deviation of the grey over 5 x 5 (reflected at the borders)."""
    img = image.astype(np.float32, copy=False)
    mean = uniform_filter(img, 5, mode="reflect")
    return np.sqrt(np.maximum(uniform_filter(img * img, 5, mode="reflect") - mean * mean, 0.0))


def noise_ratio(
    left: np.ndarray,
    right: np.ndarray,
    left_valid=None,
    right_valid=None,
    noise: float | None = None,
    deviation: np.ndarray | None = None,
) -> float:
    """How far sensor noise drowns a pair's texture: ``pair_noise`` over the
    ``NOISE_TEXTURE_PERCENTILE``-th percentile of the left view's ``grey_deviation`` at its valid
    pixels (0 when the pair has no noise or no valid pixel; inf on a noisy flat image). A caller
    that holds the pair's ``noise`` or the left view's ``deviation`` already passes them."""
    if noise is None:
        noise = pair_noise(left, right, left_valid, right_valid)
    dev = grey_deviation(left) if deviation is None else deviation
    if left_valid is not None:
        dev = dev[left_valid]
    if noise <= 0 or dev.size == 0:
        return 0.0
    texture = float(np.percentile(dev, NOISE_TEXTURE_PERCENTILE))
    return noise / texture if texture > 0 else float("inf")


def ramp(start: float, end: float, top: float) -> dict:
    """A ramp of ``noise_scale`` (as cards and configurations hold it): factor 1 up to the ratio
    ``start``, ``top`` from ``end`` on; ValueError unless ``check_ramp`` accepts it."""
    out = {"from": float(start), "to": float(end), "max": float(top)}
    check_ramp(out)
    return out


def check_ramp(adaptive: dict) -> None:
    """ValueError unless ``adaptive`` is a ramp of ``noise_scale``: {"from", "to", "max"} with
    0 <= from < to and max >= 1."""
    ok = isinstance(adaptive, dict) and set(adaptive) == {"from", "to", "max"}
    if ok:
        try:
            ok = 0 <= float(adaptive["from"]) < float(adaptive["to"]) and float(adaptive["max"]) >= 1
        except (TypeError, ValueError):
            ok = False
    if not ok:
        raise ValueError(f"a noise ramp is {{from, to, max}} with 0 <= from < to and max >= 1, not {adaptive!r}")


def noise_scale(ratio: float, adaptive: dict | None) -> float:
    """The factor on SGM penalties for a pair of ``noise_ratio`` ``ratio``:
    1 up to ``adaptive["from"]``, rising linearly to ``adaptive["max"]`` at ``adaptive["to"]``
    and kept there (``check_ramp``; the card's ``fusion.noise_adaptive``,
    ``MatchConfig.ncc_noise_adaptive``; None: always 1)."""
    if not adaptive:
        return 1.0
    lo, hi, top = float(adaptive["from"]), float(adaptive["to"]), float(adaptive["max"])
    share = min(max((ratio - lo) / (hi - lo), 0.0), 1.0)
    return 1.0 + (top - 1.0) * share

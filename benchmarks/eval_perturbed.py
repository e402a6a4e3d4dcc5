"""How our methods hold up when the two views differ as real cameras make them differ: the
Middlebury pairs with the right view changed (exposure and tone curve, a sub-pixel vertical
misalignment, sensor noise in both views, defocus in one), D1 as in ``benchmarks.eval_middlebury``.

A robustness check, not a tuning set: it reports how far each method falls from its own score
on the unchanged pair. Cones is left out by default (it is the held-out pair; ``--scenes`` can
name it, for looking only).

Run: ``python -m benchmarks.eval_perturbed [--models ncc fusion:0] [--scenes tsukuba venus teddy]``.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import numpy as np
from scipy import ndimage

from benchmarks.eval_middlebury import errors, parse_spec
from service.io import middlebury
from service.io.images import normalise, to_grey
from service.pipeline.matcher import match

Change = Callable[[np.ndarray, np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray]]


def _exposure(left: np.ndarray, right: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Right view 15% brighter through a gamma of 0.8 (another exposure and tone curve)."""
    return left, 1.15 * 255.0 * (right / 255.0) ** 0.8


def _vertical(left: np.ndarray, right: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Right view moved 0.5 px down (bilinear): an epipolar error of half a pixel."""
    return left, ndimage.shift(right, (0.5, 0.0), order=1, mode="nearest")


def _noise(left: np.ndarray, right: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian noise of 3 grey levels (of 255) in both views, drawn independently."""
    return left + rng.normal(0.0, 3.0, left.shape), right + rng.normal(0.0, 3.0, right.shape)


def _defocus(left: np.ndarray, right: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Right view blurred by a Gaussian of 1 px (one lens out of focus)."""
    return left, ndimage.gaussian_filter(right, 1.0)


CHANGES: dict[str, Change | None] = {
    "none": None,
    "exposure": _exposure,
    "vertical": _vertical,
    "noise": _noise,
    "defocus": _defocus,
}


def changed(left: np.ndarray, right: np.ndarray, name: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The 8-bit grey pair after change ``name`` (``CHANGES``), rounded and clipped to 0..255."""
    fn = CHANGES[name]
    if fn is None:
        return left, right
    a, b = fn(left.astype(np.float32), right.astype(np.float32), np.random.default_rng(seed))
    to8 = lambda x: np.clip(np.rint(x), 0, 255).astype(np.uint8)  # noqa: E731
    return to8(a), to8(b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="../shared/data/middlebury-v2", help="folder of the Middlebury scenes")
    ap.add_argument("--scenes", nargs="*", default=["tsukuba", "venus", "teddy"])
    ap.add_argument("--models", nargs="*", default=["ncc", "fusion:0"], help="method specs (make eval's)")
    ap.add_argument("--changes", nargs="*", default=list(CHANGES), choices=list(CHANGES))
    args = ap.parse_args()
    width = max(len(m) for m in args.models) + 2
    print("D1 % (non-occluded, holes count as errors) per scene and change of the right view")
    print(f"{'scene':<9} {'change':<9} " + " ".join(f"{m:>{width}}" for m in args.models))
    for name in args.scenes:
        p = middlebury.load(args.data, name)
        gl, gr = to_grey(p.left, name), to_grey(p.right, name)
        if gl.dtype != np.uint8:
            raise SystemExit(f"{name}: expected 8-bit images, got {gl.dtype}")
        for change in args.changes:
            a, b = changed(gl, gr, change)
            cells = []
            for spec in args.models:
                d = match(normalise(a, None), normalise(b, None), p.disp_min, p.disp_max, config=parse_spec(spec))
                cells.append(errors(d.disparity, p.disparity, p.nonocc)["D1"])
            print(f"{name:<9} {change:<9} " + " ".join(f"{c:>{width}.2f}" for c in cells), flush=True)


if __name__ == "__main__":
    main()

"""Middlebury pairs as training samples (grey, occlusion = evaluated but not visible in both)."""

from __future__ import annotations

import numpy as np

from service.io import middlebury
from service.io.images import normalise, to_grey
from training.data.sample import StereoSample


def load(root: str, name: str) -> StereoSample:
    p = middlebury.load(root, name)
    occluded = p.all & ~p.nonocc
    disp = np.where(p.all, p.disparity, np.nan).astype(np.float32)
    left, right = (normalise(to_grey(im, name), None) for im in (p.left, p.right))
    return StereoSample(left, right, disp, occluded, source=f"middlebury/{name}")

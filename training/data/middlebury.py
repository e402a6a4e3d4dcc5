"""Middlebury pairs as training samples (grey, occlusion = evaluated but not visible in both)."""

from __future__ import annotations

import numpy as np

from service.io import middlebury
from training.data.sample import StereoSample


def load(root: str, name: str) -> StereoSample:
    p = middlebury.load(root, name)
    grey = lambda rgb: (rgb[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)) / 255.0  # noqa: E731
    occluded = p.all & ~p.nonocc
    disp = np.where(p.all, p.disparity, np.nan).astype(np.float32)
    return StereoSample(grey(p.left), grey(p.right), disp, occluded, source=f"middlebury/{name}")

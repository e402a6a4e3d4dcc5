"""The unit of training data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class StereoSample:
    left: np.ndarray  # float32 (H, W), about 0..1
    right: np.ndarray  # float32 (H, W)
    disparity: np.ndarray  # float32 (H, W), left view, NaN = unknown
    occluded: np.ndarray  # bool (H, W), left pixels hidden in the right view
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.left.shape

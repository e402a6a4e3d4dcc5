"""The peers we measure against, run in the same process: OpenCV StereoSGBM and CNES libsgm."""

from __future__ import annotations

import numpy as np


def sgbm(left: np.ndarray, right: np.ndarray, disp_min: int, disp_max: int, block: int = 5) -> np.ndarray:
    """OpenCV StereoSGBM, HH mode (8 paths), dense (no uniqueness, speckle or LR invalidation).

    numDisparities must be a multiple of 16: the range is rounded up, never narrowed.
    SGBM leaves its leftmost minDisparity + numDisparities columns empty; both images are
    padded on the left (edge values) by that width and the result cropped, so those columns
    get values as ours do (the fairer comparison: holes count as errors).
    Returns float32 disparity, NaN where SGBM gives none. Same sign convention as ours.
    """
    import cv2

    n = ((disp_max - disp_min + 1 + 15) // 16) * 16
    pad = max(0, disp_min + n)
    left = np.pad(left, ((0, 0), (pad, 0)), mode="edge")
    right = np.pad(right, ((0, 0), (pad, 0)), mode="edge")
    matcher = cv2.StereoSGBM.create(
        minDisparity=disp_min,
        numDisparities=n,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        disp12MaxDiff=-1,
        uniquenessRatio=0,
        speckleWindowSize=0,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    d = matcher.compute(left, right).astype(np.float32)[:, pad:] / 16.0
    d[d < disp_min] = np.nan
    return d


def libsgm_aggregate(cost: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """CNES libsgm's 8-path aggregation of a dense (rows, cols, disparities) float32 volume."""
    import c_libsgm

    h, w, _ = cost.shape
    p1a = np.full((h, w, 8), p1, np.float32)
    p2a = np.full((h, w, 8), p2, np.float32)
    dirs = np.array([[0, 1], [1, 0], [1, 1], [1, -1], [0, -1], [-1, 0], [-1, -1], [-1, 1]], np.int32)
    out = c_libsgm.sgm_api(cost, p1a, p2a, dirs, np.float32(np.nan), np.ones((h, w), np.float32), False, False, False)
    return out["cv"]

"""Training data: generated aerial-like scenes, warped photographs, Middlebury and user folders.

Every source yields ``StereoSample``: left/right float32 grey images in about 0..1, the left
disparity (float32, NaN = unknown) and the left occlusion mask (True = not visible in the
right view). Disparity sign: left (x, y) matches right (x - d, y).
"""

from training.data.sample import StereoSample

__all__ = ["StereoSample"]

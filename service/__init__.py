"""DeepSim inference service: multi-resolution stereo matching without torch.

Disparity convention everywhere: left pixel (x, y) matches right pixel (x - d, y)
(Middlebury and OpenCV). Pandora's and MicMac's disparities are -d.
Masks: non-zero = valid pixel.
"""

__version__ = "0.1.0"

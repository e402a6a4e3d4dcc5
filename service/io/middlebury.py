"""Reader for the Middlebury 2001/2003 layout of ``shared/data/middlebury-v2``.

Each scene folder holds imL.png, imR.png, groundtruth.png (disparity x scale, 0 = unknown),
info.txt (scale, number of levels n: disparities in [0, n-1]), nonocc.png, all.png, disc.png
(255 = inside the region; disc.png marks other non-occluded pixels 128).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import imagecodecs
import numpy as np

SCENES = ("tsukuba", "venus", "teddy", "cones")


@dataclass
class MiddleburyPair:
    name: str
    left: np.ndarray  # uint8 RGB
    right: np.ndarray
    disparity: np.ndarray  # float32, NaN = unknown
    nonocc: np.ndarray  # bool
    all: np.ndarray
    disc: np.ndarray
    disp_min: int
    disp_max: int


def _grey0(path: Path) -> np.ndarray:
    a = imagecodecs.imread(str(path))
    return a[:, :, 0] if a.ndim == 3 else a


def load(root: str | Path, name: str) -> MiddleburyPair:
    folder = Path(root) / name
    scale, levels = (float(v) for v in (folder / "info.txt").read_text().split()[:2])
    gt = _grey0(folder / "groundtruth.png").astype(np.float32)
    disp = np.where(gt > 0, gt / scale, np.nan).astype(np.float32)
    return MiddleburyPair(
        name=name,
        left=imagecodecs.imread(str(folder / "imL.png")),
        right=imagecodecs.imread(str(folder / "imR.png")),
        disparity=disp,
        nonocc=_grey0(folder / "nonocc.png") == 255,
        all=_grey0(folder / "all.png") == 255,
        disc=_grey0(folder / "disc.png") == 255,
        disp_min=0,
        disp_max=int(levels) - 1,
    )

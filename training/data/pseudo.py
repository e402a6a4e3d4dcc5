"""Pseudo-labelled pairs (``training.adaptation``): the pair as the matcher saw it (grey, 0..1,
normalised together) and the kept disparities (NaN elsewhere), one ``.npz`` per pair. There are
no occlusion labels: an unlabelled pixel is unknown, never a negative."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from training.data.sample import StereoSample


def save(path: Path, sample: StereoSample) -> None:
    """Write atomically (a crash leaves the previous file or none)."""
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, left=sample.left, right=sample.right, disparity=sample.disparity)
    tmp.replace(path)


def load(path: str | Path) -> StereoSample:
    with np.load(path) as z:
        d = z["disparity"].astype(np.float32)
        return StereoSample(
            z["left"].astype(np.float32),
            z["right"].astype(np.float32),
            d,
            np.zeros(d.shape, bool),
            source=f"pseudo/{Path(path).stem}",
        )

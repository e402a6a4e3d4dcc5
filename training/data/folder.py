"""A folder of the user's own pairs (for example Dublin or Vaihingen epipolar tiles).

Layout, one sub-folder per pair::

    ROOT/<pair>/left.{tif,png,jpg}      8- or 16-bit, grey or RGB
    ROOT/<pair>/right.{tif,png,jpg}
    ROOT/<pair>/disparity.{tif,png,pfm} left-view disparity, left (x, y) <-> right (x - d, y)
    ROOT/<pair>/nonocc.{tif,png}        optional: non-zero = visible in both views (without it the
                                        occlusions are derived from the disparity by z-buffering)
    ROOT/<pair>/meta.json               optional: {"disparity_scale": 256, "invalid": 0, "sign": 1}

The stored disparity is divided by ``disparity_scale`` (default 1; KITTI-style 16-bit PNGs use
256); pixels equal to ``invalid`` (before scaling) or non-finite are unknown. ``sign`` -1 reads
Pandora/MicMac-style disparities (x_R - x_L).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from service.io.images import normalise, read_image, read_mask
from training.data.sample import StereoSample

_EXT = (".tif", ".tiff", ".png", ".jpg", ".jpeg", ".pfm")


def read_pfm(path: Path) -> np.ndarray:
    """Portable float map (grey 'Pf' or colour 'PF'; first channel), top row first."""
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file")
        dims = re.findall(rb"\d+", f.readline())
        w, h = int(dims[0]), int(dims[1])
        scale = float(f.readline().strip())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    chans = 3 if kind == b"PF" else 1
    arr = data[: w * h * chans].reshape(h, w, chans)[..., 0]
    return np.flipud(arr).astype(np.float32)


def occlusion_from_disparity(disparity: np.ndarray, tolerance: float = 1.0) -> np.ndarray:
    """Left pixels hidden in the right view, by z-buffering the left disparity: pixel (y, x)
    lands on right column round(x - d); it is occluded when another left pixel landing there has
    a disparity more than ``tolerance`` px larger (closer). Unknown disparities hide nothing and
    are never occluded."""
    h, w = disparity.shape
    known = np.isfinite(disparity)
    cols = np.rint(np.arange(w)[None, :] - np.where(known, disparity, 0)).astype(np.int64)
    lands = known & (cols >= 0) & (cols < w)
    flat = (np.arange(h)[:, None] * w + np.clip(cols, 0, w - 1)).ravel()
    nearest = np.full(h * w, -np.inf)
    np.maximum.at(nearest, flat[lands.ravel()], disparity.ravel()[lands.ravel()])
    return lands & (disparity < nearest[flat].reshape(h, w) - tolerance)


def _find(folder: Path, stem: str) -> Path | None:
    for ext in _EXT:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return None


def pairs(root: str | Path) -> list[Path]:
    return [p for p in sorted(Path(root).iterdir()) if p.is_dir() and _find(p, "left") and _find(p, "disparity")]


def load(folder: str | Path) -> StereoSample:
    folder = Path(folder)
    meta = json.loads((folder / "meta.json").read_text()) if (folder / "meta.json").is_file() else {}
    found = {stem: _find(folder, stem) for stem in ("left", "right", "disparity")}
    missing = [stem for stem, p in found.items() if p is None]
    if missing:
        raise FileNotFoundError(f"{folder}: no {', '.join(missing)} image")
    lpath, rpath, dpath = (p for p in found.values() if p is not None)
    left = read_image(lpath)
    right = read_image(rpath)
    if dpath.suffix == ".pfm":
        raw = read_pfm(dpath)
    else:
        import imagecodecs
        import tifffile

        raw = (tifffile.imread(dpath) if dpath.suffix in (".tif", ".tiff") else imagecodecs.imread(str(dpath))).astype(
            np.float32
        )
        if raw.ndim == 3:
            raw = raw[..., 0]
    invalid = meta.get("invalid")
    unknown = ~np.isfinite(raw) | ((raw == invalid) if invalid is not None else False)
    disp = np.where(unknown, np.nan, raw / float(meta.get("disparity_scale", 1.0)) * float(meta.get("sign", 1)))
    nonocc_path = _find(folder, "nonocc")
    if nonocc_path:
        occluded = ~read_mask(nonocc_path, left.shape) & ~unknown
    else:
        occluded = occlusion_from_disparity(disp.astype(np.float32))
    valid = np.ones(left.shape, bool)
    return StereoSample(
        normalise(left.data, valid),
        normalise(right.data, valid),
        disp.astype(np.float32),
        occluded,
        source=f"folder/{folder.name}",
    )

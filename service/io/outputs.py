"""Writing a match's outputs: disparity.tif, similarity.tif, occlusion.tif, metadata.json.

Float rasters are float32 TIFF (deflate) declaring NaN as GDAL nodata (tag 42113); the
left image's GeoTIFF tags are copied so the outputs stay georeferenced. Every file is
written under a temporary name and renamed, so a crash never leaves a half-written output.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import tifffile

GDAL_NODATA = 42113


def _atomic_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.part")


def write_tiff(
    path: str | Path, data: np.ndarray, geo_tags: list[tuple] | None = None, nodata: str | None = None
) -> None:
    """Write a single-band TIFF atomically, with ``geo_tags`` (tifffile extratags) and nodata."""
    path = Path(path)
    extratags = list(geo_tags or [])
    if nodata is not None:
        extratags.append((GDAL_NODATA, 2, 0, nodata, True))
    tmp = _atomic_path(path)
    tifffile.imwrite(tmp, data, compression="zlib", metadata=None, extratags=extratags, photometric="minisblack")
    os.replace(tmp, path)


def write_json(path: str | Path, obj: dict) -> None:
    path = Path(path)
    tmp = _atomic_path(path)
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_outputs(
    out_dir: str | Path,
    disparity: np.ndarray,
    similarity: np.ndarray,
    occlusion: np.ndarray,
    metadata: dict,
    geo_tags: list[tuple] | None = None,
) -> dict[str, Path]:
    """Write the four output files into ``out_dir`` (created if needed); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "disparity": out / "disparity.tif",
        "similarity": out / "similarity.tif",
        "occlusion": out / "occlusion.tif",
        "metadata": out / "metadata.json",
    }
    write_tiff(paths["disparity"], disparity.astype(np.float32, copy=False), geo_tags, nodata="nan")
    write_tiff(paths["similarity"], similarity.astype(np.float32, copy=False), geo_tags, nodata="nan")
    write_tiff(paths["occlusion"], occlusion.astype(np.uint8, copy=False), geo_tags)
    write_json(paths["metadata"], metadata)
    return paths

"""Writing a match's outputs: disparity.tif, similarity.tif, occlusion.tif, metadata.json.

The rasters are Cloud Optimized GeoTIFFs (``service.io.cog``: 256 px deflated tiles, internal
overviews); the float32 ones use the floating-point predictor and declare NaN as GDAL nodata
(tag 42113). The left image's georeferencing tags (CRS, transform or tie points, RPCs) are
copied so the outputs stay georeferenced; its GDAL metadata (statistics, scale and offset of
the image's own band) is not, being wrong for a disparity. Every file is written under a
temporary name and renamed, so a crash never leaves a half-written output.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from service.core import strict_json
from service.io.cog import tags_from_tifffile, write_cog


def _atomic_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.part")


def write_tiff(
    path: str | Path, data: np.ndarray, geo_tags: list[tuple] | None = None, nodata: str | None = None
) -> None:
    """Write a one-band COG atomically, with ``geo_tags`` (tifffile extratags) and GDAL nodata."""
    path = Path(path)
    tmp = _atomic_path(path)
    with open(tmp, "wb") as f:
        write_cog(f, data, tags_from_tifffile(geo_tags or []), nodata)
    os.replace(tmp, path)


def write_json(path: str | Path, obj: dict) -> None:
    """Write ``obj`` atomically as strict JSON (RFC 8259): a float that is not finite is written
    as null, never as the ``NaN`` or ``Infinity`` that strict parsers refuse."""
    path = Path(path)
    tmp = _atomic_path(path)
    tmp.write_text(strict_json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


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

"""Inputs in any raster format GDAL opens (JPEG 2000, VRT, NITF, ERDAS IMG, ...), through
rasterio when the ``geo`` extra is installed. Without it the native path (TIFF, PNG, JPEG)
is all there is, and other formats are refused with a hint.

The georeferencing of a GDAL input (CRS, geotransform, RPCs) reaches the outputs as GeoTIFF
tags: GDAL itself encodes them into a one-pixel GeoTIFF in memory, whose tags tifffile reads.
"""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path

import numpy as np
import tifffile

from service.errors import InputError
from service.io.cog import extratags_of

HINT = "install the geo extra (pip install 'deepsim[geo]') to read any raster format GDAL opens"


def available() -> bool:
    """Whether rasterio (and the GDAL in its wheel) is installed."""
    return importlib.util.find_spec("rasterio") is not None


def _open(path: Path):
    import rasterio
    from rasterio.errors import RasterioIOError

    try:
        return rasterio.open(path)
    except RasterioIOError as exc:
        raise InputError(f"{path}: GDAL cannot open it ({str(exc).splitlines()[0]})") from None


def probe(path: Path) -> tuple[int, int]:
    """(height, width) from the dataset's header; nothing decoded."""
    with _open(path) as ds:
        return int(ds.height), int(ds.width)


def _geo_tags(ds, tag_codes: tuple[int, ...]) -> list[tuple]:
    """The dataset's CRS, transform and RPCs as GeoTIFF tags (tifffile extratags)."""
    import rasterio
    from rasterio.io import MemoryFile

    identity = ds.transform == rasterio.Affine.identity()
    if ds.crs is None and identity and ds.rpcs is None:
        return []
    profile = dict(driver="GTiff", width=1, height=1, count=1, dtype="uint8", transform=ds.transform)
    if ds.crs is not None:
        profile["crs"] = ds.crs
    with MemoryFile() as mem:
        with mem.open(**profile) as out:
            if ds.rpcs is not None:
                out.rpcs = ds.rpcs
            out.write(np.zeros((1, 1, 1), np.uint8))
        raw = mem.read()
    with tifffile.TiffFile(io.BytesIO(raw)) as tif:
        return extratags_of(tif.pages.first, tag_codes)


def read(path: Path, tag_codes: tuple[int, ...]) -> tuple[np.ndarray, list[tuple], float | None]:
    """(data H x W or H x W x 3, GeoTIFF tags, nodata) of band 1, or of bands 1-3 when the
    dataset is RGB(A)."""
    with _open(path) as ds:
        rgb = ds.count >= 3 and all(c.name in ("red", "green", "blue") for c in ds.colorinterp[:3])
        try:
            data = np.moveaxis(ds.read([1, 2, 3]), 0, -1) if rgb else ds.read(1)
        except Exception as exc:
            raise InputError(
                f"{path}: GDAL cannot read its pixels ({type(exc).__name__}: {exc})".splitlines()[0]
            ) from None
        nodata = ds.nodata
        return data, _geo_tags(ds, tag_codes), None if nodata is None else float(nodata)

"""Image and mask reading: PNG, JPEG, TIFF (8/16-bit, one band or RGB, LZW/predictor GeoTIFF),
and with the ``geo`` extra any raster GDAL opens (``service.io.gdal``: JPEG 2000, VRT, NITF...).

TIFF goes through tifffile (with imagecodecs for LZW, deflate and predictors); PNG and
JPEG through imagecodecs; other formats, and TIFFs tifffile cannot decode, through GDAL when
rasterio is installed. RGB is converted to grey (Rec. 601 luma). Supported sample types:
uint8, uint16, int16; anything else is refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import imagecodecs
import numpy as np
import tifffile
from PIL import Image as _PILImage

from service.errors import InputError
from service.io import gdal
from service.io.cog import extratags_of

_PILImage.MAX_IMAGE_PIXELS = None  # probe() applies our own limit; PIL's would refuse large aerial frames

#: Georeferencing tags copied from the left image to the outputs: ModelPixelScale, ModelTiepoint,
#: ModelTransformation, the three GeoKey tags and RPCs. GDAL_METADATA (42112) is left out: its
#: statistics, scale and offset describe the image's band, not a disparity.
GEO_TAGS = (33550, 33922, 34264, 34735, 34736, 34737, 50844)
SUPPORTED_DTYPES = (np.uint8, np.uint16, np.int16)
TIFF_SUFFIXES = {".tif", ".tiff"}
#: read without GDAL; other suffixes go through GDAL when the geo extra is installed
NATIVE_SUFFIXES = TIFF_SUFFIXES | {".png", ".jpg", ".jpeg"}


def _through_gdal(p: Path) -> bool:
    return p.suffix.lower() not in NATIVE_SUFFIXES and gdal.available()


def _hint(p: Path) -> str:
    """What to install for a file whose format only GDAL may read."""
    return f"; {gdal.HINT}" if p.suffix.lower() not in NATIVE_SUFFIXES else ""


@dataclass
class Image:
    """A grey image in its native sample type, with the GeoTIFF tags it carried."""

    data: np.ndarray
    path: str
    geo_tags: list[tuple] = field(default_factory=list)
    nodata: float | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.data.shape

    @property
    def header(self) -> Header:
        return Header(self.path, self.data.shape, self.data.dtype, self.geo_tags, self.nodata)


@dataclass(frozen=True)
class Header:
    """What an image says of itself, without its samples (kept once they are normalised)."""

    path: str
    shape: tuple[int, int]
    dtype: np.dtype
    geo_tags: list[tuple]
    nodata: float | None


def _read_tiff(path: Path) -> tuple[np.ndarray, list[tuple], float | None]:
    with tifffile.TiffFile(path) as tif:
        if not tif.pages:
            raise InputError(f"{path}: TIFF without images")
        page = tif.pages.first
        data = page.asarray()
        tags = extratags_of(page, GEO_TAGS)
        nodata = None
        nd = page.tags.get(42113)
        if nd is not None:
            try:
                nodata = float(str(nd.value).strip("\x00 "))
            except ValueError:
                nodata = None
        if page.planarconfig == 1 or data.ndim == 2:
            pass
        elif data.ndim == 3 and data.shape[0] in (3, 4) and data.shape[0] < data.shape[-1]:
            data = np.moveaxis(data, 0, -1)  # planar RGB(A) -> interleaved
    return data, tags, nodata


def to_grey(data: np.ndarray, path: str = "image") -> np.ndarray:
    """One band as it is; RGB(A) to grey by Rec. 601 luma, rounded back to the input type."""
    if data.ndim == 2:
        return data
    if data.ndim == 3 and data.shape[2] == 1:
        return data[:, :, 0]
    if data.ndim == 3 and data.shape[2] in (3, 4):
        rgb = data[:, :, :3].astype(np.float32)
        grey = 0.299 * rgb[:, :, 0] + 0.587 * rgb[:, :, 1] + 0.114 * rgb[:, :, 2]
        info = np.iinfo(data.dtype)
        return np.clip(np.rint(grey), info.min, info.max).astype(data.dtype)
    if data.ndim == 3 and data.shape[2] == 2:  # grey + alpha
        return data[:, :, 0]
    raise InputError(f"{path}: unsupported image layout {data.shape}; expected one band or RGB")


def _check_file(p: Path) -> None:
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise InputError(f"{p}: empty file")


def probe(path: str | Path) -> tuple[int, int]:
    """(height, width) read from the file's header only, nothing decoded: what the plan step
    checks against its pixel limit before anything is decoded (decompression bombs). Refuses
    files that are not images."""
    p = Path(path)
    _check_file(p)
    try:
        with open(p, "rb") as fh:
            magic = fh.read(4)
        if _through_gdal(p):
            h, w = gdal.probe(p)
        elif magic[:2] in (b"II", b"MM"):
            with tifffile.TiffFile(p) as tif:
                if not tif.pages:
                    raise InputError(f"{p}: TIFF without images")
                page = tif.pages.first
                h, w = int(page.imagelength), int(page.imagewidth)
        else:
            with _PILImage.open(p) as im:  # PNG, JPEG...: header only
                w, h = im.size
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{p}: cannot be read as an image ({type(exc).__name__}){_hint(p)}") from None
    if h <= 0 or w <= 0:
        raise InputError(f"{p}: image has no pixels")
    return h, w


def read_image(path: str | Path) -> Image:
    """Read an image as grey in its native type; raises InputError with a one-line reason. Its
    pixel limit is checked on the header first, by the plan step (``service.plan.pair_shape``)."""
    p = Path(path)
    _check_file(p)
    tags: list[tuple] = []
    nodata = None
    try:
        if _through_gdal(p):
            data, tags, nodata = gdal.read(p, GEO_TAGS)
        elif p.suffix.lower() in TIFF_SUFFIXES:
            try:
                data, tags, nodata = _read_tiff(p)
            except Exception:
                if not gdal.available():
                    raise
                data, tags, nodata = gdal.read(p, GEO_TAGS)  # a TIFF layout tifffile cannot decode
        else:
            data = imagecodecs.imread(str(p))
    except InputError:
        raise
    except Exception as exc:  # codecs raise many types for corrupt or foreign files
        message = f"{p}: cannot be read as an image ({type(exc).__name__}: {exc})".splitlines()[0]
        raise InputError(message + _hint(p)) from None
    data = np.asarray(data)
    if data.dtype == np.bool_ or data.dtype not in SUPPORTED_DTYPES:
        raise InputError(f"{p}: unsupported sample type {data.dtype}; use 8-bit or 16-bit integer images")
    data = to_grey(data, str(p))
    if data.size == 0 or min(data.shape) == 0:
        raise InputError(f"{p}: image has no pixels")
    return Image(np.ascontiguousarray(data), str(p), tags, nodata)


def read_mask(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """A validity mask (non-zero = valid), boolean, checked against ``shape`` (H, W)."""
    p = Path(path)
    _check_file(p)
    mh, mw = probe(p)
    if (mh, mw) != tuple(shape):
        raise InputError(f"{p}: mask is {mw}x{mh} but the image is {shape[1]}x{shape[0]}")
    try:
        if _through_gdal(p):
            data = gdal.read(p, ())[0]
        else:
            data = tifffile.imread(p) if p.suffix.lower() in TIFF_SUFFIXES else imagecodecs.imread(str(p))
    except InputError:
        raise
    except Exception as exc:
        raise InputError(f"{p}: cannot be read as a mask ({type(exc).__name__})") from None
    data = np.asarray(data)
    if data.ndim == 3:
        data = data[:, :, 0]
    if data.shape != tuple(shape):
        raise InputError(f"{p}: mask is {data.shape[1]}x{data.shape[0]} but the image is {shape[1]}x{shape[0]}")
    return data != 0


def valid_pixels(image: Image) -> np.ndarray:
    """Pixels that are not the image's declared nodata value."""
    if image.nodata is None or not np.isfinite(image.nodata):
        return np.ones(image.shape, bool)
    return image.data != image.nodata


def normalise(data: np.ndarray, valid: np.ndarray | None, low_pct: float = 0.1, high_pct: float = 99.9) -> np.ndarray:
    """float32 grey in about 0..1, computed once per scene.

    8-bit: x / 255. 16-bit (often 11-12 bits effective) and int16: robust percentiles of the
    valid pixels (None: all pixels) mapped to 0 and 1 (values beyond them are kept, not clipped).
    """
    return _normalise([data], [valid], low_pct, high_pct)[0]


def normalise_pair(
    left: np.ndarray,
    right: np.ndarray,
    left_valid: np.ndarray | None,
    right_valid: np.ndarray | None,
    low_pct: float = 0.1,
    high_pct: float = 99.9,
) -> tuple[np.ndarray, np.ndarray]:
    """Both views of a scene in float32 grey, about 0..1, with one mapping for the pair: 8-bit
    x / 255; 16-bit and int16 the 0.1 and 99.9 percentiles of the valid pixels of both views
    together mapped to 0 and 1 (so equal radiometry stays equal, whatever each view covers)."""
    a, b = _normalise([left, right], [left_valid, right_valid], low_pct, high_pct)
    return a, b


def _normalise(
    images: list[np.ndarray], masks: list[np.ndarray | None], low_pct: float, high_pct: float
) -> list[np.ndarray]:
    """``images`` of one sample type mapped to float32 grey with one mapping (see ``normalise``)."""
    if images[0].dtype == np.uint8:
        lo, scale = 0.0, np.float32(255.0)
    else:
        vals = np.concatenate([im[m] if m is not None else im.ravel() for im, m in zip(images, masks)])
        if vals.size == 0:
            return [np.zeros(im.shape, np.float32) for im in images]
        lo, hi = np.percentile(vals, [low_pct, high_pct])
        scale = np.float32(float(hi - lo) if hi > lo else 1.0)
        del vals
    out = []
    for im in images:  # in place: one float32 image at a time beside the native ones
        grey = im.astype(np.float32)
        grey -= np.float32(lo)
        grey /= scale
        out.append(grey)
    return out

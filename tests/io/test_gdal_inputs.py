"""With the geo extra, rasters in formats GDAL opens (JPEG 2000, VRT, NITF) are matched as
their TIFF twins are, and their georeferencing reaches the outputs; without it they are refused
with a hint."""

import io

import numpy as np
import pytest
import tifffile

from service.cli import main
from service.io import gdal, images
from service.synthetic import random_dot_scene

rasterio = pytest.importorskip("rasterio", reason="rasterio (GDAL) is in the dev and geo extras")
from rasterio.transform import from_origin  # noqa: E402

TRANSFORM = from_origin(300000.0, 5000000.0, 0.3, 0.3)
RANGE = ["--disp-min", "-12", "--disp-max", "16", "--quiet", "--no-preview"]


def _nitf(path, data, **extra):
    """NITF by GDAL's copy of a plain TIFF (its writer refuses a geotransform without ICORDS)."""
    from rasterio.shutil import copy

    plain = path.with_suffix(".plain.tif")
    tifffile.imwrite(plain, data, photometric="rgb" if data.ndim == 3 else "minisblack")
    copy(plain, path, driver="NITF", **extra)


def _write(path, data, driver, georeferenced=True, **extra):
    bands = data[None] if data.ndim == 2 else np.moveaxis(data, -1, 0)
    with rasterio.open(
        path,
        "w",
        driver=driver,
        width=data.shape[1],
        height=data.shape[0],
        count=bands.shape[0],
        dtype=data.dtype.name,
        crs="EPSG:32632",
        transform=TRANSFORM,
        **extra,
    ) as ds:
        ds.write(bands)


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("gdal-pair")
    left, right = random_dot_scene(96, seed=2).as_uint(16)
    tifffile.imwrite(d / "left.tif", left)
    tifffile.imwrite(d / "right.tif", right)
    _write(d / "left.jp2", left, "JP2OpenJPEG", QUALITY="100", REVERSIBLE="YES")
    _nitf(d / "right.ntf", right)
    (d / "right.vrt").write_text(
        '<VRTDataset rasterXSize="96" rasterYSize="96"><VRTRasterBand dataType="UInt16" band="1">'
        '<SimpleSource><SourceFilename relativeToVRT="1">right.tif</SourceFilename><SourceBand>1</SourceBand>'
        "</SimpleSource></VRTRasterBand></VRTDataset>"
    )
    return d, left, right


def test_formats_read_as_their_tiff_twins(pair):
    d, left, right = pair
    assert np.array_equal(images.read_image(d / "left.jp2").data, left), "lossless JPEG 2000"
    assert np.array_equal(images.read_image(d / "right.ntf").data, right)
    assert np.array_equal(images.read_image(d / "right.vrt").data, right)
    assert images.probe(d / "left.jp2") == (96, 96)


def test_match_from_gdal_formats_equals_tiff_and_keeps_the_crs(pair, tmp_path):
    d, _, _ = pair
    assert main(["match", str(d / "left.tif"), str(d / "right.tif"), "--out", str(tmp_path / "tif"), *RANGE]) == 0
    assert main(["match", str(d / "left.jp2"), str(d / "right.vrt"), "--out", str(tmp_path / "jp2"), *RANGE]) == 0
    a = tifffile.imread(tmp_path / "tif" / "disparity.tif")
    b = tifffile.imread(tmp_path / "jp2" / "disparity.tif")
    assert np.array_equal(a, b, equal_nan=True)
    with rasterio.open(tmp_path / "jp2" / "disparity.tif") as r:
        assert r.crs.to_epsg() == 32632 and r.transform == TRANSFORM


def test_rgb_raster_becomes_grey(tmp_path):
    rgb = (np.random.default_rng(1).random((40, 50, 3)) * 255).astype(np.uint8)
    _nitf(tmp_path / "c.ntf", rgb, IREP="RGB")
    grey = images.read_image(tmp_path / "c.ntf").data
    assert grey.shape == (40, 50) and np.array_equal(grey, images.to_grey(rgb))


def test_without_the_geo_extra_other_formats_are_refused_with_a_hint(pair, monkeypatch, capsys, tmp_path):
    d, _, _ = pair
    monkeypatch.setattr(gdal, "available", lambda: False)
    rc = main(["match", str(d / "left.tif"), str(d / "right.vrt"), "--out", str(tmp_path / "o"), *RANGE])
    assert rc == 2
    err = capsys.readouterr().err
    assert "right.vrt" in err and "deepsim[geo]" in err, err


def test_service_takes_jpeg2000_and_nitf_uploads(pair, server):
    d, _, _ = pair
    form = {"disp_min": "-12", "disp_max": "16", "model": "ncc", "format": "npz"}
    with server.client() as c:

        def post(left: str, right: str):
            files = {"left": (left, (d / left).read_bytes()), "right": (right, (d / right).read_bytes())}
            return c.post("/v1/match", data=form, files=files)

        twin = post("left.tif", "right.tif")
        other = post("left.jp2", "right.ntf")
    assert twin.status_code == other.status_code == 200, other.text
    a = np.load(io.BytesIO(twin.content))["disparity"]
    b = np.load(io.BytesIO(other.content))["disparity"]
    assert np.array_equal(a, b, equal_nan=True)

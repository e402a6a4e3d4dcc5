"""TIFF inputs as satellite and aerial chains write them: GDAL nodata, int16, planar and 4 bands."""

import numpy as np
import pytest
import tifffile

from service.errors import InputError
from service.io import images

GDAL_NODATA = 42113


def _ramp(h=20, w=30, dtype=np.uint16, lo=100, hi=4000):
    return np.linspace(lo, hi, h * w).reshape(h, w).astype(dtype)


def test_gdal_nodata_tag_marks_invalid_pixels(tmp_path):
    data = _ramp()
    data[:, :5] = 0
    path = tmp_path / "nd.tif"
    tifffile.imwrite(path, data, extratags=[(GDAL_NODATA, "s", 0, "0", True)])
    img = images.read_image(path)
    assert img.nodata == 0.0
    valid = images.valid_pixels(img)
    assert not valid[:, :5].any() and valid[:, 5:].all()
    # the percentiles ignore nodata: the darkest valid pixel maps near 0, not the fill value
    grey = images.normalise(img.data, valid)
    assert grey[valid].min() == pytest.approx(0.0, abs=0.01) and grey[valid].max() == pytest.approx(1.0, abs=0.01)


def test_gdal_nodata_that_is_not_a_number_is_ignored(tmp_path):
    path = tmp_path / "nd.tif"
    tifffile.imwrite(path, _ramp(), extratags=[(GDAL_NODATA, "s", 0, "none", True)])
    img = images.read_image(path)
    assert img.nodata is None and images.valid_pixels(img).all()


def test_int16_is_read_and_normalised_by_percentiles(tmp_path):
    data = _ramp(dtype=np.int16, lo=-2000, hi=3000)
    path = tmp_path / "i16.tif"
    tifffile.imwrite(path, data)
    img = images.read_image(path)
    assert img.data.dtype == np.int16 and img.data.min() < 0
    grey = images.normalise(img.data, np.ones(img.shape, bool))
    assert grey.dtype == np.float32
    assert np.percentile(grey, 0.1) == pytest.approx(0.0, abs=1e-3)
    assert np.percentile(grey, 99.9) == pytest.approx(1.0, abs=1e-3)


def test_planar_rgb_reads_as_the_interleaved_image(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "contig.tif", rgb, photometric="rgb", planarconfig="contig")
    tifffile.imwrite(tmp_path / "planar.tif", np.moveaxis(rgb, -1, 0), photometric="rgb", planarconfig="separate")
    a = images.read_image(tmp_path / "contig.tif").data
    b = images.read_image(tmp_path / "planar.tif").data
    assert a.shape == (24, 32) and np.array_equal(a, b)
    expected = np.rint(0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]).astype(np.uint8)
    assert np.abs(a.astype(int) - expected).max() <= 1


def test_four_bands_are_read_as_rgb_plus_an_extra_band(tmp_path):
    rng = np.random.default_rng(1)
    rgba = rng.integers(0, 65535, (16, 16, 4), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "rgba.tif", rgba, photometric="rgb", extrasamples=["unassalpha"])
    rgb = rgba.copy()
    rgb[..., 3] = 0  # the fourth band does not take part in the grey value
    tifffile.imwrite(tmp_path / "rgb0.tif", rgb, photometric="rgb", extrasamples=["unassalpha"])
    assert np.array_equal(images.read_image(tmp_path / "rgba.tif").data, images.read_image(tmp_path / "rgb0.tif").data)


def test_five_bands_are_refused_with_the_layout(tmp_path):
    tifffile.imwrite(
        tmp_path / "ms.tif", np.zeros((5, 12, 12), np.uint16), photometric="minisblack", planarconfig="separate"
    )
    with pytest.raises(InputError, match="unsupported image layout"):
        images.read_image(tmp_path / "ms.tif")

"""Image reading and output writing: 8/16-bit, RGB, GeoTIFF with LZW and predictor."""

import json

import imagecodecs
import numpy as np
import pytest
import tifffile

from service.cli import main
from service.errors import InputError
from service.io.images import normalise, read_image, read_mask
from service.synthetic import random_dot_scene

GEO = [
    (33550, 12, 3, (0.5, 0.5, 0.0), True),  # ModelPixelScale
    (33922, 12, 6, (0.0, 0.0, 0.0, 652000.0, 6862000.0, 0.0), True),  # ModelTiepoint
    (34735, 3, 16, (1, 1, 0, 3, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 2154), True),  # GeoKeys
    (34737, 2, 0, "RGF93 / Lambert-93|", True),
]


@pytest.fixture(scope="module")
def pair16(tmp_path_factory):
    d = tmp_path_factory.mktemp("geo16")
    s = random_dot_scene(128, seed=4)
    left, right = s.as_uint(12)  # 12 bits effective in uint16
    for name, img in (("left.tif", left), ("right.tif", right)):
        tifffile.imwrite(d / name, img, compression="lzw", predictor=True, extratags=GEO, metadata=None)
    return d, s


def test_16bit_geotiff_round_trip(pair16, tmp_path):
    d, s = pair16
    img = read_image(d / "left.tif")
    assert img.data.dtype == np.uint16 and img.shape == (128, 128)
    out = tmp_path / "res"
    assert (
        main(
            [
                "match",
                str(d / "left.tif"),
                str(d / "right.tif"),
                "--out",
                str(out),
                "--disp-min",
                "-16",
                "--disp-max",
                "20",
                "--quiet",
            ]
        )
        == 0
    )
    with tifffile.TiffFile(out / "disparity.tif") as tif:
        page = tif.pages.first
        disp = page.asarray()
        assert disp.dtype == np.float32 and disp.shape == (128, 128)
        assert page.tags[42113].value.strip("\x00") == "nan"
        for code, _, _, value, _ in GEO:
            got = page.tags[code].value
            if isinstance(value, str):
                assert got.strip("\x00") == value
            else:
                np.testing.assert_allclose(np.asarray(got, float), np.asarray(value, float))
        assert 270 not in page.tags or "shape" not in str(page.tags[270].value)  # no tifffile description
    occ = tifffile.imread(out / "occlusion.tif")
    sim = tifffile.imread(out / "similarity.tif")
    assert occ.dtype == np.uint8 and sim.dtype == np.float32
    ok = ~s.occluded
    assert (np.abs(disp - s.disparity)[ok] > 1).mean() < 0.02
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["disparity_range"] == {"min": -16, "max": 20}
    assert "x - d" in meta["sign_convention"]
    assert meta["levels"] and all("matcher" in lv for lv in meta["levels"])
    assert meta["timings_s"]["total"] > 0
    assert not list(out.glob(".*part"))


def test_nodata_gives_nan(pair16, tmp_path):
    d, s = pair16
    mask = np.ones((128, 128), np.uint8)
    mask[40:60, 30:70] = 0
    imagecodecs.imwrite(str(tmp_path / "mask.png"), mask * 255)
    out = tmp_path / "res"
    rc = main(
        [
            "match",
            str(d / "left.tif"),
            str(d / "right.tif"),
            "--out",
            str(out),
            "--disp-min",
            "-16",
            "--disp-max",
            "20",
            "--left-mask",
            str(tmp_path / "mask.png"),
            "--quiet",
        ]
    )
    assert rc == 0
    disp = tifffile.imread(out / "disparity.tif")
    assert np.isnan(disp[mask == 0]).all() and np.isfinite(disp[mask != 0]).all()


def test_rgb_png_and_jpeg_read_as_grey(tmp_path):
    rgb = (np.random.default_rng(0).random((20, 30, 3)) * 255).astype(np.uint8)
    imagecodecs.imwrite(str(tmp_path / "a.png"), rgb)
    imagecodecs.imwrite(str(tmp_path / "a.jpg"), rgb, level=95)
    for name in ("a.png", "a.jpg"):
        img = read_image(tmp_path / name)
        assert img.data.shape == (20, 30) and img.data.dtype == np.uint8
    grey = read_image(tmp_path / "a.png").data.astype(float)
    expect = rgb @ np.array([0.299, 0.587, 0.114])
    assert np.abs(grey - expect).max() <= 0.51
    rgb16 = rgb.astype(np.uint16) * 257
    tifffile.imwrite(tmp_path / "rgb16.tif", rgb16, photometric="rgb")
    assert read_image(tmp_path / "rgb16.tif").data.dtype == np.uint16


def test_16bit_normalisation_uses_robust_percentiles():
    rng = np.random.default_rng(1)
    img = rng.integers(200, 3800, (100, 100)).astype(np.uint16)
    img[0, 0] = 65535  # a hot pixel must not squash the range
    valid = np.ones(img.shape, bool)
    n = normalise(img, valid)
    assert n.dtype == np.float32
    assert -0.05 < np.percentile(n, 1) and np.percentile(n, 99) < 1.05
    assert np.percentile(n, 99) - np.percentile(n, 1) > 0.9


def test_unsupported_dtypes_refused(tmp_path):
    tifffile.imwrite(tmp_path / "f.tif", np.zeros((16, 16), np.float32))
    tifffile.imwrite(tmp_path / "i.tif", np.zeros((16, 16), np.int32))
    for name in ("f.tif", "i.tif"):
        with pytest.raises(InputError, match="unsupported sample type"):
            read_image(tmp_path / name)


def test_mask_size_checked(tmp_path):
    imagecodecs.imwrite(str(tmp_path / "m.png"), np.ones((10, 12), np.uint8))
    with pytest.raises(InputError, match="mask is 12x10"):
        read_mask(tmp_path / "m.png", (10, 11))

"""Outputs that GIS tools open as they are: GDAL (through rasterio) validates every raster as a
Cloud Optimized GeoTIFF, reads NaN as nodata, and finds the left image's CRS and transform."""

import io

import numpy as np
import pytest
import tifffile

from service.cli import main
from service.io.cog import TILE, write_cog
from service.synthetic import random_dot_scene

rasterio = pytest.importorskip("rasterio", reason="rasterio (GDAL) is in the dev extra")
from rasterio.transform import Affine, from_origin  # noqa: E402
from rio_cogeo.cogeo import cog_validate  # noqa: E402

TRANSFORM = from_origin(512000.0, 4820000.0, 0.5, 0.5)


def _check_cog(path) -> None:
    valid, errors, warnings = cog_validate(str(path), quiet=True)
    assert valid and not errors, errors
    assert not warnings, warnings


def _geotiff(path, data, crs="EPSG:32631", transform=TRANSFORM):
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=data.shape[1],
        height=data.shape[0],
        count=1,
        dtype=data.dtype.name,
        crs=crs,
        transform=transform,
    ) as ds:
        ds.write(data, 1)
        ds.update_tags(1, STATISTICS_MEAN="117.0", STATISTICS_MAXIMUM="255")
        ds.scales, ds.offsets = (0.01,), (5.0,)


def _match(tmp_path):
    """deepsim match left.tif right.tif in ``tmp_path``; returns the output folder."""
    out = tmp_path / "out"
    args = ["match", str(tmp_path / "left.tif"), str(tmp_path / "right.tif"), "--out", str(out), "--quiet"]
    assert main([*args, "--disp-min", "-12", "--disp-max", "16"]) == 0
    return out


def test_match_outputs_are_georeferenced_cogs(tmp_path):
    left, right = random_dot_scene(300, seed=4).as_uint(16)
    _geotiff(tmp_path / "left.tif", left)
    tifffile.imwrite(tmp_path / "right.tif", right)
    out = _match(tmp_path)
    for name, nodata in (("disparity", True), ("similarity", True), ("occlusion", False)):
        path = out / f"{name}.tif"
        _check_cog(path)
        with rasterio.open(path) as r:
            assert r.crs.to_epsg() == 32631
            assert r.transform == TRANSFORM
            assert r.overviews(1) == [2], "300 px: one overview of 150 px"
            assert r.block_shapes == [(TILE, TILE)]
            assert r.compression.name == "deflate"
            assert r.scales == (1.0,) and r.offsets == (0.0,), "the left band's scale and offset are not ours"
            assert "STATISTICS_MEAN" not in r.tags(1)
            if nodata:
                assert np.isnan(r.nodata)
                assert r.tags(ns="IMAGE_STRUCTURE").get("PREDICTOR") == "3"
                data = r.read(1)
                assert np.array_equal(r.read_masks(1) == 0, np.isnan(data)), "GDAL masks exactly the NaN pixels"
            else:
                assert r.nodata is None
            assert np.array_equal(r.read(1), tifffile.imread(path), equal_nan=True)


@pytest.mark.parametrize("bigtiff", [False, True])
def test_cog_pyramid_and_nodata(tmp_path, bigtiff):
    rng = np.random.default_rng(0)
    data = rng.random((1100, 700), dtype=np.float32) * 50
    data[:, :13] = np.nan
    data[400:403, 300] = np.nan
    path = tmp_path / "d.tif"
    with open(path, "wb") as f:
        write_cog(f, data, nodata="nan", bigtiff=bigtiff)
    _check_cog(path)
    with rasterio.open(path) as r:
        assert r.overviews(1) == [2, 4, 8]
        assert np.array_equal(r.read(1), data, equal_nan=True)
        half = r.read(1, out_shape=(550, 350))
    expected = np.nanmean(data.reshape(550, 2, 350, 2), axis=(1, 3))
    np.testing.assert_allclose(half, expected, rtol=1e-6)
    assert np.isnan(half[:, :6]).all() and not np.isnan(half[:, 7:]).any(), (
        "an overview pixel is NaN only when all four are"
    )


def test_mask_overviews_and_small_rasters(tmp_path):
    occ = (np.indices((40, 530)).sum(0) % 3 == 0).astype(np.uint8)
    buf = io.BytesIO()
    write_cog(buf, occ)
    path = tmp_path / "o.tif"
    path.write_bytes(buf.getvalue())
    _check_cog(path)
    with rasterio.open(path) as r:
        assert r.dtypes == ("uint8",) and r.overviews(1) == [2, 4]
        assert np.array_equal(r.read(1), occ)
        assert set(np.unique(r.read(1, out_shape=(20, 265)))) <= {0, 1}, "masks are decimated, never averaged"
    with pytest.raises(ValueError, match="float32 or uint8"):
        write_cog(io.BytesIO(), occ.astype(np.int16))


def test_rotated_transform_and_rpcs_survive(tmp_path):
    """A ModelTransformation (rotated grid) and RPCs are copied as they are."""
    left, right = random_dot_scene(96, seed=2).as_uint(8)
    rotated = Affine(0.5, 0.1, 512000.0, 0.1, -0.5, 4820000.0)
    _geotiff(tmp_path / "left.tif", left, transform=rotated)
    from rasterio.rpc import RPC

    rpc = RPC(
        height_off=100.0,
        height_scale=500.0,
        lat_off=43.6,
        lat_scale=0.1,
        line_den_coeff=[1.0] + [0.0] * 19,
        line_num_coeff=[0.0, 1.0] + [0.0] * 18,
        line_off=48.0,
        line_scale=48.0,
        long_off=1.44,
        long_scale=0.1,
        samp_den_coeff=[1.0] + [0.0] * 19,
        samp_num_coeff=[0.0, 0.0, 1.0] + [0.0] * 17,
        samp_off=48.0,
        samp_scale=48.0,
    )
    with rasterio.open(tmp_path / "left.tif", "r+") as ds:
        ds.rpcs = rpc
    tifffile.imwrite(tmp_path / "right.tif", right)
    out = _match(tmp_path)
    with rasterio.open(out / "disparity.tif") as r, rasterio.open(tmp_path / "left.tif") as src:
        assert r.transform.almost_equals(rotated) and r.crs == src.crs
        assert r.rpcs is not None and r.rpcs.to_dict() == src.rpcs.to_dict()


def test_odd_sides_keep_their_last_row_and_column(tmp_path):
    """1031 x 517: the halved level is 516 x 259, its last row and column from the lone pixels."""
    data = np.arange(1031 * 517, dtype=np.float32).reshape(1031, 517)
    path = tmp_path / "odd.tif"
    with open(path, "wb") as f:
        write_cog(f, data, nodata="nan")
    _check_cog(path)
    with rasterio.open(path) as r:
        assert r.overviews(1) == [2, 4, 8]
        half = r.read(1, out_shape=(516, 259))
    pad = np.full((1032, 518), np.nan, np.float32)
    pad[:1031, :517] = data
    np.testing.assert_allclose(half, np.nanmean(pad.reshape(516, 2, 259, 2), axis=(1, 3)), rtol=1e-6)

"""Cloud Optimized GeoTIFF writer for one-band rasters (float32 or uint8), without GDAL.

tifffile writes each page's data right after its IFD, so its pyramids put the full-resolution
tiles before the overviews' and GDAL's COG check refuses them. This module lays the file out as
the COG specification asks: the header, every IFD (full resolution first, then the overviews,
each halving the previous), then the tiles from the smallest overview to the full resolution.

Tiles are square (``TILE`` px) and deflated; float32 uses the floating-point predictor (3).
Overviews average the valid (non-NaN) pixels of each 2x2 block for floats and take the top-left
pixel for masks. The georeferencing tags of the source are written on the full-resolution IFD
only, as GDAL does. Files above 4 GiB of tiles are written as BigTIFF.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import BinaryIO

import imagecodecs
import numpy as np

TILE = 256
GDAL_NODATA = 42113

# TIFF field types: struct code and size
_TYPES = {1: "B", 2: "s", 3: "H", 4: "I", 5: "II", 6: "b", 7: "B", 8: "h", 9: "i", 10: "ii", 11: "f", 12: "d", 16: "Q"}

# baseline tags
_NEW_SUBFILE_TYPE, _WIDTH, _LENGTH, _BITS, _COMPRESSION, _PHOTOMETRIC = 254, 256, 257, 258, 259, 262
_SAMPLES, _PLANAR, _PREDICTOR = 277, 284, 317
_TILE_WIDTH, _TILE_LENGTH, _TILE_OFFSETS, _TILE_COUNTS, _SAMPLE_FORMAT = 322, 323, 324, 325, 339
_DEFLATE = 8


@dataclass(frozen=True)
class Tag:
    """One TIFF field: code, TIFF type, and its values (a bytes/str for ASCII, else a sequence)."""

    code: int
    type: int
    values: Sequence | bytes | str

    def count(self) -> int:
        if self.type == 2:
            return len(self._ascii())
        return len(self.values)

    def _ascii(self) -> bytes:
        v = self.values if isinstance(self.values, bytes) else str(self.values).encode("ascii", "replace")
        return v if v.endswith(b"\x00") else v + b"\x00"

    def encode(self, order: str) -> bytes:
        if self.type == 2:
            return self._ascii()
        fmt = _TYPES[self.type]
        if self.type in (5, 10):
            flat = [int(x) for pair in self.values for x in pair]  # type: ignore[union-attr]
            return struct.pack(f"{order}{len(flat)}{fmt[0]}", *flat)
        return struct.pack(f"{order}{len(self.values)}{fmt}", *self.values)


def extratags_of(page, codes: Sequence[int]) -> list[tuple]:
    """The tags ``codes`` of a tifffile page that it has, as tifffile extratags (code, dtype,
    count, value, writeonce): how an image's georeferencing travels to our outputs."""
    out = []
    for code in codes:
        tag = page.tags.get(code)
        if tag is not None:
            count = 0 if isinstance(tag.value, str) else tag.count
            out.append((code, int(tag.dtype), count, tag.value, True))
    return out


def tags_from_tifffile(extratags: Sequence[tuple]) -> list[Tag]:
    """Our images' ``geo_tags`` (tifffile extratags: code, dtype, count, value, writeonce) as Tags."""
    out = []
    for code, dtype, _count, value, *_ in extratags:
        dtype = int(dtype)
        if dtype == 2:
            out.append(Tag(code, 2, value))
        elif np.isscalar(value):
            out.append(Tag(code, dtype, [value]))
        else:
            out.append(Tag(code, dtype, list(np.asarray(value).ravel().tolist())))
    return out


_CHUNK_ROWS = 512  # rows of the finer level halved at once: bounds the temporaries of a large raster


def _halve(cur: np.ndarray, mask: bool) -> np.ndarray:
    """One overview level: 2x2 blocks (the last row or column alone when the side is odd) to
    the mean of their valid (non-NaN) pixels, NaN where none is; masks take the top-left pixel."""
    if mask:
        return cur[::2, ::2].copy()
    h, w = cur.shape
    out = np.empty(((h + 1) // 2, (w + 1) // 2), np.float32)
    for y in range(0, h, _CHUNK_ROWS):
        part = cur[y : y + _CHUNK_ROWS]
        ph, pw = part.shape
        pad = np.full((ph + ph % 2, pw + pw % 2), np.nan, np.float32)
        pad[:ph, :pw] = part
        blocks = pad.reshape(pad.shape[0] // 2, 2, pad.shape[1] // 2, 2)
        valid = ~np.isnan(blocks)
        count = valid.sum(axis=(1, 3), dtype=np.float32)
        total = np.where(valid, blocks, np.float32(0)).sum(axis=(1, 3), dtype=np.float32)
        with np.errstate(invalid="ignore", divide="ignore"):
            np.divide(total, count, out=out[y // 2 : y // 2 + blocks.shape[0]])
    return out


def overviews(data: np.ndarray, mask: bool) -> list[np.ndarray]:
    """The pyramid above ``data``: halve (ceil) until both sides fit in one tile."""
    levels: list[np.ndarray] = []
    cur = data
    while max(cur.shape) > TILE:
        cur = _halve(cur, mask)
        levels.append(cur)
    return levels


def _tiles(data: np.ndarray, floating: bool) -> Iterator[bytes]:
    """The image's tiles in row-major order, padded to whole tiles, predicted and deflated (libdeflate, zlib format)."""
    h, w = data.shape
    fill = np.nan if floating else 0
    for y in range(0, h, TILE):
        for x in range(0, w, TILE):
            tile = np.full((TILE, TILE), fill, data.dtype)
            part = data[y : y + TILE, x : x + TILE]
            tile[: part.shape[0], : part.shape[1]] = part
            raw = imagecodecs.floatpred_encode(tile[..., None], axis=-2) if floating else tile
            yield bytes(imagecodecs.deflate_encode(np.ascontiguousarray(raw).tobytes(), level=6))


class _Layout:
    """Byte sizes of the IFDs of a classic TIFF or BigTIFF, and how their fields are packed."""

    def __init__(self, big: bool):
        self.big = big
        self.head = 16 if big else 8
        self.entry = 20 if big else 12
        # number of entries, an entry's value count, an offset; bytes a value holds inline
        self.entries_fmt, self.count_fmt, self.offset_fmt, self.inline = (
            ("Q", "Q", "Q", 8) if big else ("H", "I", "I", 4)
        )
        self.offset_type = 16 if big else 4

    def ifd_size(self, tags: list[Tag]) -> int:
        count = 8 if self.big else 2
        size = count + len(tags) * self.entry + (8 if self.big else 4)
        for t in tags:
            n = len(t.encode("<"))
            if n > self.inline:
                size += n + (n & 1)
        return size


def _level_tags(
    shape: tuple[int, int], floating: bool, reduced: bool, n_tiles: int, layout: _Layout, extra: list[Tag]
) -> list[Tag]:
    h, w = shape
    tags = [
        Tag(_NEW_SUBFILE_TYPE, 4, [1 if reduced else 0]),
        Tag(_WIDTH, 4, [w]),
        Tag(_LENGTH, 4, [h]),
        Tag(_BITS, 3, [32 if floating else 8]),
        Tag(_COMPRESSION, 3, [_DEFLATE]),
        Tag(_PHOTOMETRIC, 3, [1]),
        Tag(_SAMPLES, 3, [1]),
        Tag(_PLANAR, 3, [1]),
        Tag(_PREDICTOR, 3, [3 if floating else 1]),
        Tag(_TILE_WIDTH, 3, [TILE]),
        Tag(_TILE_LENGTH, 3, [TILE]),
        Tag(_TILE_OFFSETS, layout.offset_type, [0] * n_tiles),
        Tag(_TILE_COUNTS, 4, [0] * n_tiles),
        Tag(_SAMPLE_FORMAT, 3, [3 if floating else 1]),
        *extra,
    ]
    return sorted(tags, key=lambda t: t.code)


def _write_ifd(f: BinaryIO, at: int, tags: list[Tag], next_ifd: int, layout: _Layout) -> None:
    f.seek(at)
    entries = bytearray(struct.pack("<" + layout.entries_fmt, len(tags)))
    values = bytearray()
    values_at = at + len(entries) + len(tags) * layout.entry + (8 if layout.big else 4)
    for t in tags:
        data = t.encode("<")
        head = struct.pack("<HH" + layout.count_fmt, t.code, t.type, t.count())
        if len(data) <= layout.inline:
            entries += head + data.ljust(layout.inline, b"\x00")
        else:
            entries += head + struct.pack("<" + layout.offset_fmt, values_at + len(values))
            values += data + (b"\x00" if len(data) & 1 else b"")
    entries += struct.pack("<" + layout.offset_fmt, next_ifd)
    f.write(bytes(entries) + bytes(values))


def write_cog(
    f: BinaryIO, data: np.ndarray, geo: Sequence[Tag] = (), nodata: str | None = None, bigtiff: bool | None = None
) -> None:
    """Write ``data`` (H x W, float32 or uint8) to the open binary file ``f`` as a COG.

    ``bigtiff``: None chooses BigTIFF only when the tiles might pass 4 GiB.
    """
    if data.ndim != 2 or data.dtype not in (np.float32, np.uint8):
        raise ValueError(f"write_cog takes a 2-D float32 or uint8 array, not {data.dtype} {data.shape}")
    floating = data.dtype == np.float32
    levels = [np.ascontiguousarray(data, dtype=data.dtype.newbyteorder("<")), *overviews(data, mask=not floating)]
    counts = [-(-lv.shape[0] // TILE) * -(-lv.shape[1] // TILE) for lv in levels]
    nodata_tags = [Tag(GDAL_NODATA, 2, nodata)] if nodata is not None else []
    # a float tile deflates to about half its size at worst; BigTIFF when 32-bit offsets might not hold
    big = sum(lv.nbytes for lv in levels) * 1.1 > 2**32 - 2**24 if bigtiff is None else bigtiff
    layout = _Layout(big)
    ifds = [
        _level_tags(lv.shape, floating, i > 0, n, layout, (list(geo) if i == 0 else []) + nodata_tags)
        for i, (lv, n) in enumerate(zip(levels, counts))
    ]
    at = [layout.head]
    for tags in ifds[:-1]:
        at.append(at[-1] + layout.ifd_size(tags))
    pos = at[-1] + layout.ifd_size(ifds[-1])

    f.seek(0)
    f.write(b"II" + (struct.pack("<HHHQ", 43, 8, 0, layout.head) if big else struct.pack("<HI", 42, layout.head)))
    offsets: list[list[int]] = [[] for _ in levels]
    sizes: list[list[int]] = [[] for _ in levels]
    f.seek(pos)
    for i in reversed(range(len(levels))):  # smallest overview first, full resolution last
        for chunk in _tiles(levels[i], floating):
            offsets[i].append(f.tell())
            sizes[i].append(len(chunk))
            f.write(chunk)
    end = f.tell()
    if not big and end >= 2**32:
        raise OSError("COG tiles overflowed a classic TIFF; this is a bug in the size estimate")
    for i, tags in enumerate(ifds):
        filled = [
            Tag(
                t.code,
                t.type,
                offsets[i] if t.code == _TILE_OFFSETS else sizes[i] if t.code == _TILE_COUNTS else t.values,
            )
            for t in tags
        ]
        _write_ifd(f, at[i], filled, at[i + 1] if i + 1 < len(ifds) else 0, layout)
    f.seek(end)

"""Feature extraction on fixed-size tiles with margins, stitched without seams.

Every tile has the same shape (``core + 2 * margin`` per side, a multiple of the network's
multiple), so onnxruntime's arena stays flat. Tile origins sit on multiples of 8, so the
network's internal 1/2, 1/4, 1/8 resampling is aligned exactly as for the whole image, and the
margins exceed the receptive field: away from the image border the stitched features equal
whole-image inference. The image is extended by reflection to cover whole tiles.
"""

from __future__ import annotations

import collections

import numpy as np

from service.inference import sessions

INPUT_NAME = "image"


class TiledFeatures:
    """Compute (rows, W, F) channels-last features of a band of image rows."""

    def __init__(
        self,
        model_path,
        mean: float,
        std: float,
        core: int = 256,
        margin: int = 96,
        multiple: int = 8,
        threads: int | None = None,
        whole_limit: int = 1024,
        cache_rows: int = 4,
    ) -> None:
        if margin % 8 or core % 8:
            raise ValueError("core and margin must be multiples of 8")
        self.sess = sessions.get_session(model_path, threads)
        self.mean, self.std = np.float32(mean), np.float32(std)
        self.core, self.margin = core, margin
        self.tile = core + 2 * margin
        self.multiple = multiple
        self.whole_limit = whole_limit
        self._whole_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._rows: collections.OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = collections.OrderedDict()
        self.cache_rows = cache_rows
        if self.tile % multiple:
            raise ValueError(f"tile {self.tile} is not a multiple of {multiple}")

    def __call__(self, image: np.ndarray, rows: slice) -> np.ndarray:
        """Features of ``image[rows]`` (image: float32 0..1, whole level), float32 (n, W, F).

        A level whose sides are both within ``whole_limit`` runs whole (padded by reflection to
        the network's multiple): that is whole-image inference, and cheaper than tiles. Larger
        levels run by rows of tiles on a fixed lattice; the last ``cache_rows`` tile rows are
        kept (in float16), so the row strips of a level (which move down the image) compute
        each once.
        """
        h, w = image.shape
        if max(h, w) <= self.whole_limit:
            return self._whole(image)[rows]
        r0, r1 = rows.start, rows.stop
        c = self.core
        out: np.ndarray | None = None
        for k in range(r0 // c, (r1 - 1) // c + 1):
            band = self._tile_row(image, k)
            if out is None:
                out = np.empty((r1 - r0, w, band.shape[2]), np.float32)
            ya, yb = max(k * c, r0), min((k + 1) * c, r1)
            out[ya - r0 : yb - r0] = band[ya - k * c : yb - k * c]
        assert out is not None  # rows is not empty
        return out

    def _tile_row(self, image: np.ndarray, k: int) -> np.ndarray:
        """Features of image rows [k * core, (k + 1) * core), float16 (rows, W, F), cached.

        Stored in float16 (unit feature vectors: absolute error under 3e-4), returned to float32
        by ``__call__``."""
        key = (id(image), image.shape, k)
        if key in self._rows:
            self._rows.move_to_end(key)
            return self._rows[key][1]
        h, w = image.shape
        c, m, t = self.core, self.margin, self.tile
        y = k * c
        xs = range(0, w, c)
        row_idx = _reflect_index(np.arange(y - m, y - m + t), h)
        col_idx = _reflect_index(np.arange(-m, xs[-1] + c + m), w)
        ext = (image[np.ix_(row_idx, col_idx)] - self.mean) / self.std
        n = min(c, h - y)
        band: np.ndarray | None = None
        for x in xs:
            tile = np.ascontiguousarray(ext[None, None, :, x : x + t], dtype=np.float32)
            feats = sessions.run(self.sess, {INPUT_NAME: tile})[0][0]
            if band is None:  # float16: the cache holds 4 tile rows of a level up to 4096+ px wide
                band = np.empty((n, w, feats.shape[0]), np.float16)
            xb = min(x + c, w)
            band[:, x:xb] = np.moveaxis(feats[:, m : m + n, m : m + xb - x], 0, -1)
        assert band is not None
        self._rows[key] = (image, band)  # the image is held so that its id stays unique
        while len(self._rows) > self.cache_rows:
            self._rows.popitem(last=False)
        return band

    def _whole(self, image: np.ndarray) -> np.ndarray:
        """Whole-level features, kept for the last two images (a level's left and right), so
        that every row strip of the level reuses them."""
        key = (id(image), image.shape)
        if key not in self._whole_cache:
            h, w = image.shape
            ext = _reflect(image, 0, (-h) % self.multiple, 0, (-w) % self.multiple)
            x = ((ext - self.mean) / self.std).astype(np.float32)[None, None]
            feats = sessions.run(self.sess, {INPUT_NAME: x})[0][0]
            if len(self._whole_cache) >= 2:
                self._whole_cache.pop(next(iter(self._whole_cache)))
            self._whole_cache[key] = (image, np.ascontiguousarray(np.moveaxis(feats[:, :h, :w], 0, -1)))
        return self._whole_cache[key][1]


def _reflect_index(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices folded into [0, n) by reflection without repeating the edge (as np.pad "reflect",
    repeated when the pad exceeds the image)."""
    if n == 1:
        return np.zeros_like(idx)
    period = 2 * (n - 1)
    i = np.mod(idx, period)
    return np.where(i >= n, period - i, i)


def _reflect(img: np.ndarray, top: int, bottom: int, left: int, right: int) -> np.ndarray:
    """Pad by reflection, repeating the reflection when the pad exceeds the image."""
    out = img
    while top or bottom or left or right:
        h, w = out.shape
        t, b = min(top, h - 1), min(bottom, h - 1)
        l, r = min(left, w - 1), min(right, w - 1)
        out = np.pad(out, ((t, b), (l, r)), mode="reflect")
        top, bottom, left, right = top - t, bottom - b, left - l, right - r
    return out

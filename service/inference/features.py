"""Feature extraction on fixed-size tiles with margins, stitched without seams.

Every tile has the same shape (``core + 2 * margin`` per side, a multiple of the network's
multiple), so onnxruntime's arena stays flat. Tile origins sit on multiples of 8, so the
network's internal 1/2, 1/4, 1/8 resampling is aligned exactly as for the whole image, and the
margins exceed the receptive field: away from the image border the stitched features equal
whole-image inference. The image is extended by reflection to cover whole tiles.
"""

from __future__ import annotations

import numpy as np

from service.inference import sessions

INPUT_NAME = "image"


class TiledFeatures:
    """Compute (rows, W, F) channels-last features of a band of image rows."""

    def __init__(self, model_path, mean: float, std: float, core: int = 256, margin: int = 96,
                 multiple: int = 8, threads: int | None = None, whole_limit: int = 1024) -> None:
        if margin % 8 or core % 8:
            raise ValueError("core and margin must be multiples of 8")
        self.sess = sessions.get_session(model_path, threads)
        self.mean, self.std = np.float32(mean), np.float32(std)
        self.core, self.margin = core, margin
        self.tile = core + 2 * margin
        self.multiple = multiple
        self.whole_limit = whole_limit
        self._whole_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        if self.tile % multiple:
            raise ValueError(f"tile {self.tile} is not a multiple of {multiple}")

    def __call__(self, image: np.ndarray, rows: slice) -> np.ndarray:
        """Features of ``image[rows]`` (image: float32 0..1, whole level), float32 (n, W, F).

        A level whose sides are both within ``whole_limit`` runs whole (padded by reflection to
        the network's multiple): that is whole-image inference, and cheaper than tiles.
        """
        h, w = image.shape
        if max(h, w) <= self.whole_limit:
            return self._whole(image)[rows]
        r0, r1 = rows.start, rows.stop
        c, m, t = self.core, self.margin, self.tile
        # tile grid: cores on a lattice of multiples of 8 starting at the first needed row
        y_start = (r0 // 8) * 8
        ys = range(y_start, r1, c)
        xs = range(0, w, c)
        # reflect-extend the image so that every tile (core plus margins) lies inside
        top = m
        bottom = max(0, (ys[-1] + c + m) - h)
        left_pad = m
        right_pad = max(0, (xs[-1] + c + m) - w)
        ext = _reflect(image, top, bottom, left_pad, right_pad)
        ext = (ext - self.mean) / self.std
        out = None
        for y in ys:
            for x in xs:
                tile = ext[y - m + top : y - m + top + t, x - m + left_pad : x - m + left_pad + t]
                feats = sessions.run(self.sess, {INPUT_NAME: np.ascontiguousarray(tile[None, None], dtype=np.float32)})[0][0]
                if out is None:
                    out = np.empty((r1 - r0, w, feats.shape[0]), np.float32)
                ya, yb = max(y, r0), min(y + c, r1)
                xa, xb = x, min(x + c, w)
                if ya >= yb:
                    continue
                out[ya - r0 : yb - r0, xa:xb] = np.moveaxis(feats[:, m + ya - y : m + yb - y, m : m + xb - xa], 0, -1)
        return out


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

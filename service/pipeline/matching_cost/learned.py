"""Learned similarity from a shipped ONNX feature extractor: cosine of L2-normalised features
(cost (1 - cos) / 2) or the MLP decision network (cost 1 - sigmoid(logit)), evaluated only
inside each pixel's interval.

Features are computed per row strip on fixed-size tiles (``service.inference.features``) and
shared by the two views: the right view's mirrored matcher reuses the same feature maps,
mirrored, instead of running the network on mirrored images.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from service.inference import sessions
from service.inference.features import TiledFeatures
from service.inference.registry import ModelCard
from service.pipeline.matching_cost.base import MatchingCost
from service.pipeline.volume import INVALID, BandedVolume

CHUNK = 64  # left columns per matrix product


def band_cells(lo: np.ndarray, hi: np.ndarray, offset: np.ndarray, k: int, c0: int, c1: int, w: int):
    """For left columns [c0, c1): disparities (n, B, K), right columns of the needed window
    [a, b), the cells' right column inside it and whether each cell is a candidate."""
    d = offset[:, c0:c1, None] + np.arange(k, dtype=np.int32)
    x = np.arange(c0, c1, dtype=np.int32)[None, :, None]
    have = hi[:, c0:c1] >= lo[:, c0:c1]
    dlo = int(lo[:, c0:c1][have].min())
    dhi = int(hi[:, c0:c1][have].max())
    a, b = max(0, c0 - dhi), min(w, c1 - dlo)
    rc = x - d
    ok = (rc >= a) & (rc < b) & (d >= lo[:, c0:c1, None]) & (d <= hi[:, c0:c1, None])
    return d, rc - a, ok, a, b


class _Features:
    """Per-strip features of a pair, cached for the strip being matched."""

    def __init__(self, extractor: TiledFeatures) -> None:
        self.extractor = extractor
        self.key: tuple[int, int, int, int] | None = None
        self.value: tuple[np.ndarray, np.ndarray] | None = None
        self.seconds = 0.0  # spent in the feature extractor
        # the two views of a strip may ask at once (the matcher runs them in threads)
        self.lock = threading.Lock()

    def get(self, left: np.ndarray, right: np.ndarray, rows: slice):
        key = (id(left), id(right), rows.start, rows.stop)
        with self.lock:
            if key != self.key:
                t = time.perf_counter()
                self.value = (self.extractor(left, rows), self.extractor(right, rows))
                self.seconds += time.perf_counter() - t
                self.key = key
            return self.value


class LearnedCost(MatchingCost):
    """Cosine or MLP similarity of a shipped model."""

    #: left and right float32 features (64 channels) of the strip
    bytes_per_pixel = 2 * 64 * 4

    def __init__(
        self,
        card: ModelCard,
        similarity: str = "cosine",
        threads: int | None = None,
        core: int = 256,
        margin: int = 96,
        mirrored_of: LearnedCost | None = None,
        precision: str = "fp32",
        mlp_split: bool = False,
    ) -> None:
        if similarity not in ("cosine", "mlp"):
            raise ValueError(f"unknown similarity {similarity!r}")
        if similarity == "mlp" and card.mlp is None:
            raise ValueError(f"model {card.name!r} ships no MLP")
        self.card, self.similarity_kind = card, similarity
        self.name = f"{card.name}/{similarity}" + ("/int8" if precision == "int8" else "")
        self.precision = precision
        self.threads = threads
        #: SGM penalties tuned for this model and similarity (from its card), None if untuned
        self.tuned_penalties = card.sgm_penalties(similarity)
        #: occlusion threshold calibrated for this model and similarity (its card), None if not
        self.occlusion_similarity = card.occlusion_similarity(similarity)
        meta = card.metadata
        self.source = mirrored_of  # the left view's cost, whose features this one mirrors
        if mirrored_of is None:
            extractor = TiledFeatures(
                card.features_for(precision),
                meta.get("input_mean", 0.4346),
                meta.get("input_std", 0.1949),
                core=core,
                margin=margin,
                multiple=card.multiple,
                threads=threads,
            )
            self.cache = _Features(extractor)
        else:
            self.cache = mirrored_of.cache
        self.mlp_sess = sessions.get_session(card.mlp, threads) if similarity == "mlp" else None
        #: the MLP's first layer applied once per pixel (left and right halves), then the rest per
        #: candidate: 128x384 multiply-adds per candidate fewer (about 14% of the MLP). Off by
        #: default: gathering the 384-wide sums per candidate costs as much as the layer it saves
        #: (``python -m benchmarks.learned_speed --methods msaff/mlp msaff/mlp+split``)
        self.split = mlp_split and similarity == "mlp" and card.mlp_embed is not None and card.mlp_head is not None
        if self.split:
            self.embed_sess = sessions.get_session(card.mlp_embed, threads)
            self.head_sess = sessions.get_session(card.mlp_head, threads)

    @property
    def feature_seconds(self) -> float:
        """Seconds of network inference so far; the mirrored view's cost reports none (its
        features are the left view's, counted there)."""
        return self.cache.seconds if self.source is None else 0.0

    def prepare(self, left, right, left_valid, right_valid) -> None:
        self.left, self.right = left, right
        self.left_valid, self.right_valid = left_valid, right_valid

    def mirror(self) -> LearnedCost:
        """The right view's cost: the same features, roles swapped and mirrored."""
        return LearnedCost(
            self.card,
            self.similarity_kind,
            self.threads,
            mirrored_of=self,
            precision=self.precision,
            mlp_split=self.split,
        )

    def _strip_features(self, rows: slice) -> tuple[np.ndarray, np.ndarray]:
        if self.source is None:
            return self.cache.get(self.left, self.right, rows)
        fl, fr = self.cache.get(self.source.left, self.source.right, rows)
        return fr[:, ::-1], fl[:, ::-1]

    def volume(self, rows: slice, lo: np.ndarray, hi: np.ndarray) -> BandedVolume:
        vol = BandedVolume.from_intervals(lo, hi)
        n, w, k = vol.shape
        if not (hi >= lo).any():
            return vol
        fl, fr = self._strip_features(rows)
        left_ok = self.left_valid[rows]
        right_ok = self.right_valid[rows]
        for c0 in range(0, w, CHUNK):
            c1 = min(w, c0 + CHUNK)
            if not (hi[:, c0:c1] >= lo[:, c0:c1]).any():
                continue
            d, rc, ok, a, b = band_cells(lo, hi, vol.offset, k, c0, c1, w)
            if a >= b:
                continue
            rcc = np.clip(rc, 0, b - a - 1)
            ok &= left_ok[:, c0:c1, None] & np.take_along_axis(right_ok[:, a:b], rcc.reshape(n, -1), axis=1).reshape(
                rcc.shape
            )
            if self.similarity_kind == "cosine":
                sims = np.matmul(fl[:, c0:c1], fr[:, a:b].transpose(0, 2, 1))  # (n, B, R) cosines
                vals = np.take_along_axis(sims, rcc, axis=2)
                cost = (1.0 - vals) * np.float32(0.5)
            elif self.split:
                cost = 1.0 - self._mlp_split(fl[:, c0:c1], fr[:, a:b], rcc, ok)
            else:
                cost = 1.0 - self._mlp(fl[:, c0:c1], fr[:, a:b], rcc, ok)
            vol.cost[:, c0:c1] = np.where(ok, cost, INVALID).astype(np.float32)
        return vol

    def right_winners(self, rows: slice, dmin: int, dmax: int) -> np.ndarray:
        """(n, W) float32: for each right-image pixel (x', y) of ``rows``, the disparity d in
        [``dmin``, ``dmax``] whose left pixel (x' + d, y) has the highest cosine with it (left
        (x, y) <-> right (x - d, y)); NaN where no valid left pixel is in reach. The right view's
        own winner-take-all over the whole range, on this strip's features (cosine only)."""
        fl, fr = self._strip_features(rows)
        n, w = fl.shape[:2]
        out = np.full((n, w), np.nan, np.float32)
        if dmax < dmin:
            return out
        left_ok, right_ok = self.left_valid[rows], self.right_valid[rows]
        span = np.arange(dmin, dmax + 1, dtype=np.int32)
        for c0 in range(0, w, CHUNK):
            c1 = min(w, c0 + CHUNK)
            a, b = max(0, c0 + dmin), min(w, c1 + dmax)  # the left columns x' + d in reach
            if a >= b:
                continue
            x = np.arange(c0, c1, dtype=np.int32)[:, None] + span  # (B, K) left columns
            inside = (x >= a) & (x < b)
            xc = np.clip(x, a, b - 1) - a
            cols = np.arange(c1 - c0)[:, None]
            for r0 in range(0, n, 16):  # bounded temporaries whatever the range
                r1 = min(n, r0 + 16)
                sims = np.matmul(fr[r0:r1, c0:c1], fl[r0:r1, a:b].transpose(0, 2, 1))  # (m, B, R)
                vals = sims[:, cols, xc]  # (m, B, K)
                ok = inside & left_ok[r0:r1, a:b][:, xc] & right_ok[r0:r1, c0:c1, None]
                vals[~ok] = -np.inf
                best = np.argmax(vals, axis=2)
                out[r0:r1, c0:c1] = np.where(ok.any(axis=2), span[best], np.nan)
        return out

    @staticmethod
    def _by_batches(rcc: np.ndarray, ok: np.ndarray, logits_of) -> np.ndarray:
        """sigmoid(logits_of(r, c, kk)) for the candidate cells where ``ok``, 65536 at a time."""
        out = np.zeros(rcc.shape, np.float32)
        rows, cols, ks = np.nonzero(ok)
        step = 65536
        for s in range(0, rows.size, step):
            r, c, kk = rows[s : s + step], cols[s : s + step], ks[s : s + step]
            out[r, c, kk] = 1.0 / (1.0 + np.exp(-logits_of(r, c, kk)))
        return out

    def _mlp(self, fl: np.ndarray, fr: np.ndarray, rcc: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """sigmoid(MLP([left image, right image])) for the candidate cells, by batches through
        onnxruntime. The MLP is not symmetric: the mirrored (right) view, whose own features are
        the right image's, still puts the left image's feature first."""
        mirrored = self.source is not None

        def logits(r, c, kk):
            own, other = fl[r, c], fr[r, rcc[r, c, kk]]
            halves = [other, own] if mirrored else [own, other]
            pairs = np.concatenate(halves, axis=1).astype(np.float32)
            return sessions.run(self.mlp_sess, {"pairs": pairs})[0]

        return self._by_batches(rcc, ok, logits)

    def _mlp_split(self, fl: np.ndarray, fr: np.ndarray, rcc: np.ndarray, ok: np.ndarray) -> np.ndarray:
        """The same as ``_mlp`` with the first layer computed once per pixel of each view."""
        n, bw, _ = rcc.shape
        f = fl.shape[2]
        # outputs 0 and 1 are the first layer's left-image and right-image halves; the mirrored
        # view's own features are the right image's
        own_half, other_half = (1, 0) if self.source is not None else (0, 1)
        el = sessions.run(self.embed_sess, {"features": np.ascontiguousarray(fl.reshape(-1, f))})[own_half]
        el = el.reshape(n, bw, -1)
        er = sessions.run(self.embed_sess, {"features": np.ascontiguousarray(fr.reshape(-1, f))})[other_half]
        er = er.reshape(n, fr.shape[1], -1)

        def logits(r, c, kk):
            return sessions.run(self.head_sess, {"hidden": el[r, c] + er[r, rcc[r, c, kk]]})[0]

        return self._by_batches(rcc, ok, logits)

    def similarity(self, cost: np.ndarray) -> np.ndarray:
        return 1.0 - cost

"""Where a learned model's errors lie on a Middlebury pair: raw cost quality and fattening.

Dense full-resolution volumes over 0 .. disp_max for the model's cosine and for zero-mean NCC
(3, 5, 7, 9 px windows): winner-take-all D1, then D1 after CNES libsgm's 8-path aggregation
(constant P1 0.1, P2 1.0 on cost (1 - similarity) / 2), split by distance to the nearest true
depth jump (> 2 px within 3 x 3) and by sign near discontinuities (too large = foreground
fattening). D1: % of non-occluded pixels off by more than 1 px.

Run: ``python -m benchmarks.diagnose_fattening [--scene cones] [--model msaff]``.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter, uniform_filter

from benchmarks.peers import libsgm_aggregate
from service.inference import registry, sessions
from service.io import middlebury
from service.io.images import normalise, to_grey


def features(card: registry.ModelCard, image: np.ndarray) -> np.ndarray:
    """(F, H, W) features of the whole image (reflect-padded to the model's multiple)."""
    meta = card.metadata
    sess = sessions.get_session(card.features)
    h, w = image.shape
    m = card.multiple
    x = np.pad(image, ((0, -h % m), (0, -w % m)), mode="reflect")
    x = ((x - meta["input_mean"]) / meta["input_std"]).astype(np.float32)[None, None]
    return sessions.run(sess, {sess.get_inputs()[0].name: x})[0][0, :, :h, :w]


def cosine_volume(fl: np.ndarray, fr: np.ndarray, disparities: int) -> np.ndarray:
    """(D, H, W) cosine of left (x, y) and right (x - d, y); -1 where x - d is outside."""
    _, h, w = fl.shape
    vol = np.full((disparities, h, w), -1.0, np.float32)
    for d in range(disparities):
        np.einsum("fhw,fhw->hw", fl[:, :, d:], fr[:, :, : w - d], out=vol[d, :, d:])
    return vol


def ncc_volume(left: np.ndarray, right: np.ndarray, disparities: int, window: int) -> np.ndarray:
    """(D, H, W) zero-mean NCC over a window x window box; -1 where x - d is outside."""
    h, w = left.shape
    vol = np.full((disparities, h, w), -1.0, np.float32)
    ml, mr = uniform_filter(left, window), uniform_filter(right, window)
    sl = np.sqrt(np.maximum(uniform_filter(left * left, window) - ml * ml, 1e-6))
    sr = np.sqrt(np.maximum(uniform_filter(right * right, window) - mr * mr, 1e-6))
    for d in range(disparities):
        r = np.roll(right, d, 1)
        v = (uniform_filter(left * r, window) - ml * np.roll(mr, d, 1)) / (sl * np.roll(sr, d, 1))
        vol[d, :, d:] = v[:, d:]
    return vol


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--scene", default="cones")
    ap.add_argument("--model", default="msaff")
    args = ap.parse_args()
    p = middlebury.load(args.data, args.scene)
    left = normalise(to_grey(p.left, args.scene), None)
    right = normalise(to_grey(p.right, args.scene), None)
    card = registry.get(args.model)
    disparities = p.disp_max + 1
    region = p.nonocc & np.isfinite(p.disparity)

    def d1(disp: np.ndarray, mask: np.ndarray) -> float:
        return round(100.0 * float((np.abs(disp - p.disparity)[mask] > 1).mean()), 2)

    vols = {f"{args.model} cosine": cosine_volume(features(card, left), features(card, right), disparities)}
    for win in (3, 5, 7, 9):
        vols[f"ncc {win}x{win}"] = ncc_volume(left, right, disparities, win)
    print(f"{args.scene}, model {card.name} ({card.sha256[card.features.name][:12]}), D1 % on non-occluded pixels")
    print(f"{'cost':<16} {'WTA':>6} {'SGM':>6} {'SGM disc':>9} {'SGM elsewhere':>14}")
    sgm_disp = {}
    for name, vol in vols.items():
        cost = np.ascontiguousarray(((1.0 - vol) * 0.5).transpose(1, 2, 0))
        disp = libsgm_aggregate(cost, 0.1, 1.0).argmin(2).astype(np.float32)
        sgm_disp[name] = disp
        print(f"{name:<16} {d1(vol.argmax(0), region):6.2f} {d1(disp, region):6.2f} "
              f"{d1(disp, region & p.disc):9.2f} {d1(disp, region & ~p.disc):14.2f}")
    disp = sgm_disp[f"{args.model} cosine"]
    err = disp - p.disparity
    near = region & p.disc
    print(f"{args.model} after SGM, near discontinuities: too large (fattening) "
          f"{100 * float((err[near] > 1).mean()):.2f}%, too small {100 * float((err[near] < -1).mean()):.2f}%")
    truth = np.nan_to_num(p.disparity)
    jump = (maximum_filter(truth, 3) - minimum_filter(truth, 3)) > 2
    dist = distance_transform_edt(~jump)
    for a, b in ((0, 2), (2, 4), (4, 8), (8, 16), (16, None)):
        mask = region & (dist >= a) & (dist < (b if b is not None else np.inf))
        print(f"  {a}-{b if b is not None else ''} px from a jump: {100 * mask.sum() / region.sum():5.1f}% of pixels, D1 {d1(disp, mask):5.1f}%")


if __name__ == "__main__":
    main()

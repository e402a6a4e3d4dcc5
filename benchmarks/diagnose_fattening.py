"""Where a learned model's errors lie on a Middlebury pair: raw cost quality and fattening.

Dense full-resolution volumes over 0 .. disp_max from the pipeline's own matching costs (the
model's cosine, tiled as in the pipeline, and zero-mean NCC on 3, 5, 7, 9 px windows):
winner-take-all D1, then D1 after CNES libsgm's 8-path aggregation
(constant P1 0.1, P2 1.0 on cost (1 - similarity) / 2), split by distance to the nearest true
depth jump (> 2 px within 3 x 3) and by sign near discontinuities (too large = foreground
fattening). D1: % of non-occluded pixels off by more than 1 px.

Run: ``python -m benchmarks.diagnose_fattening [--scene cones] [--model msaff]``.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.ndimage import distance_transform_edt, maximum_filter, minimum_filter

from benchmarks.peers import libsgm_aggregate
from service.inference import registry
from service.io import middlebury
from service.io.images import normalise, to_grey
from service.pipeline import matching_cost
from service.pipeline.volume import INVALID_THRESHOLD


def dense_cost(name: str, left: np.ndarray, right: np.ndarray, disparities: int, window: int = 7) -> np.ndarray:
    """(H, W, D) cost over 0 .. disparities - 1 from the pipeline's own matching cost ``name``
    (``ncc`` with ``window``, or a shipped model's cosine); cells outside the right image get
    the largest cost, 1."""
    h, w = left.shape
    cost = matching_cost.create(name, window=window)
    valid = np.ones((h, w), bool)
    cost.prepare(left, right, valid, valid)
    vol = cost.volume(slice(0, h), np.zeros((h, w), np.int32), np.full((h, w), disparities - 1, np.int32))
    return np.where(vol.cost < INVALID_THRESHOLD, vol.cost, np.float32(1.0))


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

    costs = {f"{args.model} cosine": dense_cost(card.name, left, right, disparities)}
    for win in (3, 5, 7, 9):
        costs[f"ncc {win}x{win}"] = dense_cost("ncc", left, right, disparities, win)
    print(f"{args.scene}, model {card.name} ({(card.features_sha256 or '')[:12]}), D1 % on non-occluded pixels")
    print(f"{'cost':<16} {'WTA':>6} {'SGM':>6} {'SGM disc':>9} {'SGM elsewhere':>14}")
    sgm_disp = {}
    for name, cost in costs.items():
        disp = libsgm_aggregate(cost, 0.1, 1.0).argmin(2).astype(np.float32)
        sgm_disp[name] = disp
        print(
            f"{name:<16} {d1(cost.argmin(2), region):6.2f} {d1(disp, region):6.2f} "
            f"{d1(disp, region & p.disc):9.2f} {d1(disp, region & ~p.disc):14.2f}"
        )
    disp = sgm_disp[f"{args.model} cosine"]
    err = disp - p.disparity
    near = region & p.disc
    print(
        f"{args.model} after SGM, near discontinuities: too large (fattening) "
        f"{100 * float((err[near] > 1).mean()):.2f}%, too small {100 * float((err[near] < -1).mean()):.2f}%"
    )
    truth = np.nan_to_num(p.disparity)
    jump = (maximum_filter(truth, 3) - minimum_filter(truth, 3)) > 2
    dist = distance_transform_edt(~jump)
    for a, b in ((0, 2), (2, 4), (4, 8), (8, 16), (16, None)):
        mask = region & (dist >= a) & (dist < (b if b is not None else np.inf))
        print(
            f"  {a}-{b if b is not None else ''} px from a jump: {100 * mask.sum() / region.sum():5.1f}% of pixels, "
            f"D1 {d1(disp, mask):5.1f}%"
        )


if __name__ == "__main__":
    main()

"""End-to-end seconds per megapixel on a 1024 x 1024 pair: our NCC pipeline and OpenCV SGBM,
same pair, same range, same process (SGBM's range rounded up to a multiple of 16).

Run: ``python -m benchmarks.end_to_end`` (part of ``make bench``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.peers import sgbm
from service.pipeline.matcher import match
from service.synthetic import random_dot_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--disp-min", type=int, default=-48)
    ap.add_argument("--disp-max", type=int, default=63)
    args = ap.parse_args()
    s = random_dot_scene(args.size, seed=3, depth=3.0)
    left8, right8 = s.as_uint(8)
    mp = args.size * args.size / 1e6
    t = time.perf_counter()
    ours = match(s.left, s.right, args.disp_min, args.disp_max)
    t_ours = time.perf_counter() - t
    t = time.perf_counter()
    peer = sgbm(left8, right8, args.disp_min, args.disp_max)
    t_peer = time.perf_counter() - t
    ok = ~s.occluded

    def d1(d):
        e = np.abs(d - s.disparity)
        return 100.0 * float((np.where(np.isfinite(e), e, np.inf)[ok] > 1).mean())

    print(
        f"{args.size}x{args.size} pair, range {args.disp_min}..{args.disp_max}, "
        f"levels {[lv.index for lv in ours.levels]}"
    )
    print(
        f"  deepsim NCC {t_ours / mp:7.2f} s/MP   D1 {d1(ours.disparity):5.2f}%   stages "
        + ", ".join(f"{k} {v:.2f}s" for k, v in ours.timings.items())
    )
    print(f"  OpenCV SGBM {t_peer / mp:7.2f} s/MP   D1 {d1(peer):5.2f}%")
    print(f"  ratio ours/SGBM {t_ours / t_peer:.1f}")


if __name__ == "__main__":
    main()

"""SGM throughput: ours against CNES libsgm on the same dense float32 volume, same process;
then a banded volume against the dense volume of the same range.

Run: ``python -m benchmarks.sgm_throughput`` (part of ``make bench``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.peers import libsgm_aggregate
from service.pipeline.sgm import Penalties, aggregate
from service.pipeline.volume import BandedVolume


def best_of(fn, repeat: int) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shape", type=int, nargs=3, default=(500, 741, 65), metavar=("ROWS", "COLS", "DISP"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    h, w, k = args.shape
    rng = np.random.default_rng(0)
    cost = rng.random((h, w, k), dtype=np.float32)
    pen = Penalties(p1=0.1, p2=0.5)
    cells = h * w * k
    t_lib, ref = best_of(lambda: libsgm_aggregate(cost, pen.p1, pen.p2), args.repeat)
    t_our, ours = best_of(lambda: aggregate(BandedVolume(cost, np.zeros((h, w), np.int32)), pen), args.repeat)
    diff = float(np.abs(np.asarray(ref) - ours).max())
    print(f"dense {h}x{w}x{k} float32, 8 paths, best of {args.repeat}:")
    print(f"  libsgm  {t_lib:7.3f} s  {cells / t_lib / 1e6:7.1f} Mcells/s")
    print(f"  deepsim {t_our:7.3f} s  {cells / t_our / 1e6:7.1f} Mcells/s   time ratio ours/libsgm {t_our / t_lib:.2f}")
    print(f"  max |ours - libsgm| = {diff:.2e}")
    # A banded volume: a smooth surface with a +-7 interval (band 15) inside the same range.
    yy, xx = np.mgrid[0:h, 0:w]
    centre = (k // 2 + (k // 3) * np.sin(xx / 60.0) * np.cos(yy / 45.0)).astype(np.int32)
    band = 15
    offset = np.clip(centre - band // 2, 0, k - band).astype(np.int32)
    banded = np.take_along_axis(cost, offset[:, :, None] + np.arange(band)[None, None, :], axis=2)
    t_band, _ = best_of(lambda: aggregate(BandedVolume(np.ascontiguousarray(banded), offset), pen), args.repeat)
    print(f"banded, per-pixel offsets, band {band} in the same {k}-disparity range:")
    print(
        f"  memory {banded.nbytes / 2**20:.0f} MiB vs dense {cost.nbytes / 2**20:.0f} MiB "
        f"({banded.nbytes / cost.nbytes:.2f}x); time {t_band:.3f} s vs dense {t_our:.3f} s ({t_band / t_our:.2f}x)"
    )


if __name__ == "__main__":
    main()

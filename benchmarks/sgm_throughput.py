"""SGM throughput: ours (the numba kernels and the NumPy reference) against CNES libsgm on the
same dense float32 volume, same process, runs alternating; then a banded volume against the
dense volume of the same range.

Ours is timed three ways: on the row blocks the pipeline aggregates (``aggregate_blocks``: what a
match's own SGM runs), as ``aggregate`` from and back to the (H, W, K) layout libsgm takes, and
on each pixel's interval of that layout (``aggregate_banded``: what the fused cost's aggregated
inputs run, ``kernels.banded``). "Bytes moved"
counts one read of the costs and one read and write of the float32 sums per path, the least an
8-path SGM touches.

Run: ``python -m benchmarks.sgm_throughput`` (part of ``make bench``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.peers import libsgm_aggregate
from service.pipeline.sgm import Penalties, aggregate, aggregate_banded, aggregate_blocks
from service.pipeline.volume import BandedVolume, to_blocks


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
    dense = BandedVolume(cost, np.zeros((h, w), np.int32))
    blocks = to_blocks(dense)
    moved = 8 * 3 * cells * 4
    top = np.full((h, w), k - 1, np.int32)
    aggregate_blocks(blocks[:1], pen, kernels="numba")  # compiled or loaded before timing
    aggregate_banded(BandedVolume(cost[:2], dense.offset[:2]), top[:2], pen, None, kernels="numba")
    times: dict[str, list[float]] = {}
    ref = ours = None
    for _ in range(args.repeat):  # alternating, so that a busy machine slows every method alike
        for name, fn in (
            ("libsgm", lambda: libsgm_aggregate(cost, pen.p1, pen.p2)),
            ("numba (blocks)", lambda: aggregate_blocks(blocks, pen, kernels="numba")),
            ("numpy (blocks)", lambda: aggregate_blocks(blocks, pen, kernels="numpy")),
            ("numba (H, W, K)", lambda: aggregate(dense, pen, kernels="numba")),
            ("numpy (H, W, K)", lambda: aggregate(dense, pen, kernels="numpy")),
            ("numba (intervals)", lambda: aggregate_banded(dense, top, pen, None, kernels="numba")),
        ):
            t = time.perf_counter()
            out = fn()
            times.setdefault(name, []).append(time.perf_counter() - t)
            if name == "libsgm":
                ref = out
            elif name == "numba (H, W, K)":
                ours = out
    diff = float(np.abs(np.asarray(ref) - ours).max())
    t_lib = min(times["libsgm"])
    print(f"dense {h}x{w}x{k} float32, 8 paths, best of {args.repeat}:")
    for name, ts in times.items():
        t = min(ts)
        print(
            f"  {name:17s} {t:7.3f} s  {cells / t / 1e6:7.1f} Mcells/s  {moved / t / 1e9:5.2f} GB/s moved"
            f"   libsgm's time / this: {t_lib / t:.2f}"
        )
    print(f"  max |numba - libsgm| = {diff:.2e}")
    t_our = min(times["numba (H, W, K)"])
    # A banded volume: a smooth surface with a +-7 interval (band 15) inside the same range.
    yy, xx = np.mgrid[0:h, 0:w]
    centre = (k // 2 + (k // 3) * np.sin(xx / 60.0) * np.cos(yy / 45.0)).astype(np.int32)
    band = 15
    offset = np.clip(centre - band // 2, 0, k - band).astype(np.int32)
    banded = np.take_along_axis(cost, offset[:, :, None] + np.arange(band)[None, None, :], axis=2)
    t_band, _ = best_of(
        lambda: aggregate(BandedVolume(np.ascontiguousarray(banded), offset), pen, kernels="numba"), args.repeat
    )
    vol = BandedVolume(np.ascontiguousarray(banded), offset)
    t_own, _ = best_of(lambda: aggregate_banded(vol, offset + band - 1, pen, None, kernels="numba"), args.repeat)
    print(f"banded (numba), per-pixel offsets, band {band} in the same {k}-disparity range:")
    print(
        f"  memory {banded.nbytes / 2**20:.0f} MiB vs dense {cost.nbytes / 2**20:.0f} MiB "
        f"({banded.nbytes / cost.nbytes:.2f}x); time {t_band:.3f} s vs dense {t_our:.3f} s ({t_band / t_our:.2f}x)"
    )
    cells_blocks = sum(b.cost.size for b in to_blocks(vol))
    print(
        f"  on each pixel's interval (aggregate_banded): {t_own:.3f} s ({t_own / t_band:.2f}x the row blocks'); "
        f"the row blocks hold {cells_blocks / (h * w):.1f} cells per pixel against its {band}"
    )


if __name__ == "__main__":
    main()

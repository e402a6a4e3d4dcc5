"""A level's two views in two threads or one after the other: whole matches of random-dot pairs
of several widths, runs alternating, medians, the ratio of the threaded time to the serial one
(under 1: the threads pay) and the default's (``MatchConfig.view_threads`` None: threads level
by level where the rule says they pay). The evidence behind ``level.THREADED_VIEWS_MIN_WIDTH``.

Run: ``python -m benchmarks.view_threads [--sizes 384 768 1024] [--methods ncc fusion:0]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

from benchmarks.eval_middlebury import parse_spec
from service.pipeline.matcher import match
from service.synthetic import random_dot_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", nargs="+", type=int, default=[384, 512, 768, 1024])
    ap.add_argument("--methods", nargs="+", default=["ncc"], help="as MODEL/SIMILARITY@PRECISION:LEVELS")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print("seconds, medians; ratio = two threads / one after the other")
    for spec in args.methods:
        for size in args.sizes:
            s = random_dot_scene(size, seed=3)
            cfgs = {on: dataclasses.replace(parse_spec(spec), view_threads=on) for on in (False, True, None)}
            match(s.left, s.right, -16, 40, config=cfgs[True])  # warm: sessions, caches
            times: dict[bool | None, list[float]] = {on: [] for on in cfgs}
            for _ in range(args.repeats):
                for on, cfg in cfgs.items():
                    t = time.perf_counter()
                    match(s.left, s.right, -16, 40, config=cfg)
                    times[on].append(time.perf_counter() - t)
            serial, threaded, default = (statistics.median(times[on]) for on in (False, True, None))
            print(
                f"  {spec:16s} {size:5d} x {size:<5d} one after the other {serial:6.2f} s   "
                f"two threads {threaded:6.2f} s (ratio {threaded / serial:.2f})   "
                f"default {default:6.2f} s (ratio {default / serial:.2f})"
            )


if __name__ == "__main__":
    main()

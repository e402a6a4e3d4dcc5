"""Where the default's time goes inside the fused cost: each step's seconds, summed over the
calls of both view threads (so a stage can take more than the match's wall time on two cores).

The steps are the shipped code's own functions, timed by wrapping them for this process only:
the raw costs (NCC, census, BT), their aggregation (``aggregate_banded`` on each pixel's
interval, or ``aggregate_blocks`` and its gather on row blocks), the move of row blocks onto the
banded layout (``from_blocks``), the per-pixel statistics and the classifier's inputs. A step
that calls another is counted with it (NCC's ``volume`` holds its ``blocks`` and their move). One
untimed match first (compilation, caches), then ``--repeats`` timed ones; the last one's split.

Run: ``python -m benchmarks.fused_stages [--pair aerial|teddy] [--repeats 1]``.
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

from benchmarks.peers import aerial_pair, middlebury_pair, ours_match
from service.pipeline.matching_cost.fusion import cost as fused

SECONDS: dict[str, float] = defaultdict(float)
CALLS: Counter[str] = Counter()


def _timed(fn, name: str):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            SECONDS[name] += time.perf_counter() - t
            CALLS[name] += 1

    return wrapper


def instrument() -> None:
    """Wrap the fused cost's steps (module functions it calls, and its raw costs' methods)."""
    for name in ("aggregate_banded", "aggregate_blocks", "blocks_cells", "pixel_stats", "cell_inputs"):
        setattr(fused, name, _timed(getattr(fused, name), name))
    fused.BandedVolume.from_blocks = _timed(fused.BandedVolume.from_blocks, "from_blocks")  # type: ignore[method-assign]
    for cls in (fused.ZeroMeanNCC, fused.Census, fused.BirchfieldTomasi):
        cls.blocks = _timed(cls.blocks, f"{cls.__name__}.blocks")  # type: ignore[method-assign]
        cls.volume = _timed(cls.volume, f"{cls.__name__}.volume")  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", choices=("aerial", "teddy"), default="aerial")
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    folder = Path(tempfile.mkdtemp())
    pair = aerial_pair(1024, folder) if args.pair == "aerial" else middlebury_pair(args.data, "teddy", folder)
    instrument()
    ours_match("fusion:0", pair, str(folder / "warm"))
    for r in range(args.repeats):
        SECONDS.clear()
        CALLS.clear()
        t = time.perf_counter()
        ours_match("fusion:0", pair, str(folder / f"run{r}"))
        wall = time.perf_counter() - t
    print(f"{pair.name}, default (fusion:0): {wall:.2f} s wall; steps in seconds summed over both views")
    for name, s in sorted(SECONDS.items(), key=lambda kv: -kv[1]):
        print(f"  {name:28s} {s:7.2f} s  ({CALLS[name]} calls)")


if __name__ == "__main__":
    main()

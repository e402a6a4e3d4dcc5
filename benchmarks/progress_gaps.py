"""How often a long match reports progress: the largest wait between two progress updates of
one whole match (``run_match``, as a worker runs it), and what the progress said around it.

Run: ``python -m benchmarks.progress_gaps [--size 1024] [--model fusion]`` (the generated aerial
pair of ``benchmarks.peers``). A job's progress, as ``GET /v1/jobs/{id}`` shows it, follows the
same updates (the worker sends one at least every 0.25 s while they change).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from benchmarks.peers import aerial_pair
from service.core.request import MatchRequest
from service.run import run_match


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--model", default=None, help="default: the model whose card says default")
    args = ap.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="deepsim-progress-"))
    pair = aerial_pair(args.size, folder)
    seen: list[tuple[float, float, str]] = []
    req = MatchRequest(
        left=pair.left,
        right=pair.right,
        out_dir=str(folder / "out"),
        disp_min=pair.disp_min,
        disp_max=pair.disp_max,
        model=args.model,
        preview=False,
    )
    t0 = time.perf_counter()
    run_match(req, progress=lambda f, stage: seen.append((time.perf_counter(), f, stage)))
    t1 = time.perf_counter()
    times = [t0] + [t for t, _, _ in seen] + [t1]
    gaps = [b - a for a, b in zip(times, times[1:])]
    worst = max(range(len(gaps)), key=gaps.__getitem__)
    before = seen[worst - 1][2] if worst > 0 else "start"
    after = seen[worst][2] if worst < len(seen) else "end"
    print(f"{pair.name}, range {pair.disp_min}..{pair.disp_max}: {t1 - t0:.1f} s, {len(seen)} progress updates")
    print(f"largest wait between updates: {gaps[worst]:.1f} s, from {before!r} to {after!r}")
    print("never backwards:", all(a[1] <= b[1] for a, b in zip(seen, seen[1:])))


if __name__ == "__main__":
    main()

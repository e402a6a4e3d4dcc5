"""Peak resident memory of ``deepsim match`` on a large pair (default 4096 x 4096, range -64..64).

The pair is written to TIFF first, then the command line runs in a child process whose
peak RSS (getrusage) is reported. Run: ``python -m benchmarks.memory_large``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tifffile


def make_pair(folder: Path, size: int) -> None:
    code = (
        "import sys, tifffile; from service.synthetic import random_dot_scene;"
        f"s = random_dot_scene({size}, seed=5, depth=4.0); l, r = s.as_uint(8);"
        f"tifffile.imwrite(sys.argv[1] + '/left.tif', l); tifffile.imwrite(sys.argv[1] + '/right.tif', r);"
        "tifffile.imwrite(sys.argv[1] + '/truth.tif', s.disparity);"
        "tifffile.imwrite(sys.argv[1] + '/occ.tif', s.occluded.astype('uint8'))"
    )
    subprocess.run([sys.executable, "-c", code, str(folder)], check=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--disp-min", type=int, default=-64)
    ap.add_argument("--disp-max", type=int, default=64)
    ap.add_argument("--model", default="ncc", help="ncc or a shipped model (learned levels)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_pair(folder, args.size)
        out = folder / "out"
        t = time.perf_counter()
        # The matcher runs alone in its child and reports its own peak RSS (KiB on Linux).
        wrapper = (
            "import resource, sys; from service.cli import main; rc = main(sys.argv[1:]);"
            "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(rc)"
        )
        res = subprocess.run(
            [
                sys.executable,
                "-c",
                wrapper,
                "match",
                str(folder / "left.tif"),
                str(folder / "right.tif"),
                "--out",
                str(out),
                "--disp-min",
                str(args.disp_min),
                "--disp-max",
                str(args.disp_max),
                "--quiet",
                "--model",
                args.model,
            ],
            check=True,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t
        peak = int(res.stdout.split()[-1]) / 2**20  # KiB -> GiB
        disp = tifffile.imread(out / "disparity.tif")
        truth = tifffile.imread(folder / "truth.tif")
        ok = tifffile.imread(folder / "occ.tif") == 0
        d1 = 100.0 * float((np.abs(disp - truth)[ok] > 1).mean())
        meta = json.loads((out / "metadata.json").read_text())
    print(
        f"{args.model}, {args.size}x{args.size}, range {args.disp_min}..{args.disp_max}: "
        f"peak RSS of deepsim match {peak:.2f} GiB, "
        f"{wall:.1f} s, {wall / (args.size**2 / 1e6):.2f} s/MP, D1 {d1:.2f}%"
    )
    print("  stages: " + ", ".join(f"{k} {v:.1f}s" for k, v in meta["timings_s"].items()))


if __name__ == "__main__":
    main()

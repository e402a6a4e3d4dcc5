"""Peak resident memory of ``deepsim match`` beside its pre-flight estimate, and time per megapixel.

Each pair is written to TIFF first (optionally with ragged nodata borders, isolated valid pixels
along them and a nodata band in the right image, as satellite epipolar pairs have), then
``deepsim match --estimate`` and ``deepsim match`` run in child processes; the second reports its
own peak RSS (getrusage). Run:

    python -m benchmarks.memory_large [--sizes 4096 10000] [--nodata] [--model ncc] [--memory-mb MB]
    python -m benchmarks.memory_large --sizes 1024 --model fusion --learned-levels 0
    python -m benchmarks.memory_large --calibrate   # the sizes behind service.pipeline.memory's constants
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import tifffile

CALIBRATION = [(256, 32, 384), (512, 32, 384), (1024, 64, 384), (1024, 64, 128), (1536, 64, 384), (2048, 64, 1024)]


def make_pair(folder: Path, size: int, nodata: bool) -> None:
    code = (
        "import sys, numpy as np, tifffile; from service.synthetic import random_dot_scene;"
        f"s = random_dot_scene({size}, seed=5, depth=4.0); l, r = s.as_uint(8);"
        "l = l.astype(np.uint16) * 12 + 300; r = r.astype(np.uint16) * 12 + 300;"
        "occ = s.occluded.copy(); truth = s.disparity.copy()\n"
        f"if {nodata}:\n"
        "    h, w = l.shape; rng = np.random.default_rng(0)\n"
        "    edge = (w // 40 + (w // 80) * np.sin(np.arange(h) / 37.0)).astype(int)\n"
        "    lv = np.arange(w)[None, :] >= edge[:, None]\n"
        "    lv[rng.integers(0, h, h // 4), rng.integers(0, max(1, w // 80), h // 4)] = True\n"
        "    rv = lv.copy(); rv[h // 3 : h // 3 + h // 50] = False\n"
        "    l[~lv] = 0; r[~rv] = 0\n"
        "tags = [(42113, 's', 0, '0', True)]\n"
        "tifffile.imwrite(sys.argv[1] + '/left.tif', l, extratags=tags);"
        "tifffile.imwrite(sys.argv[1] + '/right.tif', r, extratags=tags);"
        "tifffile.imwrite(sys.argv[1] + '/truth.tif', truth);"
        "tifffile.imwrite(sys.argv[1] + '/occ.tif', occ.astype('uint8'))"
    )
    subprocess.run([sys.executable, "-c", code, str(folder)], check=True)


def run(
    size: int,
    disp_min: int,
    disp_max: int,
    model: str,
    budget: float | None,
    nodata: bool,
    similarity: str | None = None,
    learned_levels: str | None = None,
) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        make_pair(folder, size, nodata)
        args = [
            "match",
            str(folder / "left.tif"),
            str(folder / "right.tif"),
            "--disp-min",
            str(disp_min),
            "--disp-max",
            str(disp_max),
            "--model",
            model,
        ]
        if budget is not None:
            args += ["--memory-mb", str(budget)]
        if similarity is not None:
            args += ["--similarity", similarity]
        if learned_levels is not None:
            args += ["--learned-levels", learned_levels]
        est = subprocess.run(
            [sys.executable, "-m", "service.cli", *args, "--estimate"], check=True, capture_output=True, text=True
        )
        estimate = json.loads(est.stdout)
        wrapper = (  # VmHWM: this process's own peak (ru_maxrss would keep the forking parent's)
            "from service.cli import main; import sys; rc = main(sys.argv[1:]);"
            "print(next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')));"
            "sys.exit(rc)"
        )
        t = time.perf_counter()
        res = subprocess.run(
            [sys.executable, "-c", wrapper, *args, "--out", str(folder / "out"), "--quiet"],
            check=True,
            capture_output=True,
            text=True,
        )
        wall = time.perf_counter() - t
        peak = int(res.stdout.split()[-1]) / 1024  # KiB -> MiB
        disp = tifffile.imread(folder / "out" / "disparity.tif")
        truth = tifffile.imread(folder / "truth.tif")
        ok = (tifffile.imread(folder / "occ.tif") == 0) & np.isfinite(disp)
        d1 = 100.0 * float((np.abs(disp - truth)[ok] > 1).mean())
        meta = json.loads((folder / "out" / "metadata.json").read_text())
        maps = hashlib.sha256()  # the three maps, bit for bit: what a refactoring must not change
        for name in ("disparity", "similarity", "occlusion"):
            maps.update(np.ascontiguousarray(tifffile.imread(folder / "out" / f"{name}.tif")).tobytes())
    return {
        "size": size,
        "model": model if similarity is None else f"{model}/{similarity}",
        "learned_levels": learned_levels,
        "nodata": nodata,
        "budget_mb": budget,
        "peak_mb": round(peak),
        "estimate_mb": round(estimate["peak_memory_mb"]),
        "ratio": round(estimate["peak_memory_mb"] / peak, 2),
        "seconds": round(wall, 1),
        "s_per_mp": round(wall / (size**2 / 1e6), 2),
        "estimated_seconds": estimate["seconds"],
        "d1": round(d1, 2),
        "levels": [(lv["index"], lv["widest_band"], lv["capped_pixels"], lv.get("strips")) for lv in meta["levels"]],
        "maps_sha256": maps.hexdigest()[:16],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[4096])
    ap.add_argument("--disp-min", type=int, default=-64)
    ap.add_argument("--disp-max", type=int, default=64)
    ap.add_argument("--model", default="ncc", help="ncc or a shipped model (learned levels)")
    ap.add_argument("--similarity", help="the learned similarity (default: the model card's)")
    ap.add_argument("--learned-levels", help="the learned levels, as deepsim match takes them (e.g. 0)")
    ap.add_argument("--memory-mb", type=float, help="strip budget (default: the matcher's)")
    ap.add_argument("--nodata", action="store_true", help="ragged nodata borders and a right-only nodata band")
    ap.add_argument("--calibrate", action="store_true", help="the calibration runs (NCC, several sizes and budgets)")
    args = ap.parse_args()
    cases = (
        [(s, -r, r, b) for s, r, b in CALIBRATION]
        if args.calibrate
        else [(s, args.disp_min, args.disp_max, args.memory_mb) for s in args.sizes]
    )
    for size, lo, hi, budget in cases:
        row = run(size, lo, hi, args.model, budget, args.nodata, args.similarity, args.learned_levels)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()

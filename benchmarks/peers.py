"""The peers we measure against, run in the same process: CNES Pandora (census + libsgm), OpenCV
StereoSGBM and CNES libsgm's aggregation alone.

``python -m benchmarks.peers`` times Pandora and our pipelines on the same pairs in one process:
a Middlebury pair from ``../shared/data`` and a generated 1024 x 1024 aerial pair, the same image
files and the same disparity range for every method, runs alternating method by method, medians
and ratios against Pandora, D1 (% of non-occluded pixels with known truth off by more than 1 px;
holes count) beside each time. Each timed run is a whole match from the files on disk to the
rasters written (Pandora's ``save_results``; our ``run_match`` without the preview sheet, which
Pandora has no counterpart of; its cost is ``timings_s.preview`` in our metadata). Pandora is
configured as CNES runs it in CARS: census 5 x 5, SGM P1 8 P2 32 through its libsgm plugin,
vfit sub-pixel, 3 x 3 median, left view only. Needs the ``peers`` extra (pandora and
pandora_plugin_libsgm) and the training extra's generator for the aerial pair.

Run: ``python -m benchmarks.peers [--repeats 3] [--methods ncc fusion:0]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np


def sgbm(left: np.ndarray, right: np.ndarray, disp_min: int, disp_max: int, block: int = 5) -> np.ndarray:
    """OpenCV StereoSGBM, HH mode (8 paths), dense (no uniqueness, speckle or LR invalidation).

    numDisparities must be a multiple of 16: the range is rounded up, never narrowed.
    SGBM leaves its leftmost minDisparity + numDisparities columns empty; both images are
    padded on the left (edge values) by that width and the result cropped, so those columns
    get values as ours do (the fairer comparison: holes count as errors).
    Returns float32 disparity, NaN where SGBM gives none. Same sign convention as ours.
    """
    import cv2

    n = ((disp_max - disp_min + 1 + 15) // 16) * 16
    pad = max(0, disp_min + n)
    left = np.pad(left, ((0, 0), (pad, 0)), mode="edge")
    right = np.pad(right, ((0, 0), (pad, 0)), mode="edge")
    matcher = cv2.StereoSGBM.create(
        minDisparity=disp_min,
        numDisparities=n,
        blockSize=block,
        P1=8 * block * block,
        P2=32 * block * block,
        disp12MaxDiff=-1,
        uniquenessRatio=0,
        speckleWindowSize=0,
        mode=cv2.STEREO_SGBM_MODE_HH,
    )
    d = matcher.compute(left, right).astype(np.float32)[:, pad:] / 16.0
    d[d < disp_min] = np.nan
    return d


def libsgm_aggregate(cost: np.ndarray, p1: float, p2: float) -> np.ndarray:
    """CNES libsgm's 8-path aggregation of a dense (rows, cols, disparities) float32 volume."""
    import c_libsgm

    h, w, _ = cost.shape
    p1a = np.full((h, w, 8), p1, np.float32)
    p2a = np.full((h, w, 8), p2, np.float32)
    dirs = np.array([[0, 1], [1, 0], [1, 1], [1, -1], [0, -1], [-1, 0], [-1, -1], [-1, 1]], np.int32)
    out = c_libsgm.sgm_api(cost, p1a, p2a, dirs, np.float32(np.nan), np.ones((h, w), np.float32), False, False, False)
    return out["cv"]


def pandora_config(left: str, right: str, disp_min: int, disp_max: int) -> dict:
    """Pandora's configuration for CNES's census + SGM chain on a pair of files.

    Pandora's disparity is x_R - x_L, ours x_L - x_R: our range [a, b] is its [-b, -a].
    """
    return {
        "input": {
            "left": {"img": left, "disp": [-disp_max, -disp_min], "nodata": "NaN"},
            "right": {"img": right, "nodata": "NaN"},
        },
        "pipeline": {
            "matching_cost": {"matching_cost_method": "census", "window_size": 5, "subpix": 1},
            "optimization": {
                "optimization_method": "sgm",
                "penalty": {"penalty_method": "sgm_penalty", "P1": 8, "P2": 32, "p2_method": "constant"},
            },
            "disparity": {"disparity_method": "wta", "invalid_disparity": "NaN"},
            "refinement": {"refinement_method": "vfit"},
            "filter": {"filter_method": "median", "filter_size": 3},
        },
    }


def pandora_match(left: str, right: str, disp_min: int, disp_max: int, out_dir: str) -> np.ndarray:
    """Run Pandora on two image files as its command line does (check the configuration, read,
    match, write the rasters); returns the left disparity in our sign convention, NaN where
    Pandora gives none."""
    import pandora
    from pandora import common
    from pandora.check_configuration import check_conf
    from pandora.img_tools import create_dataset_from_inputs
    from pandora.state_machine import PandoraMachine

    pandora.import_plugin()
    machine = PandoraMachine()
    cfg = check_conf(pandora_config(left, right, disp_min, disp_max), machine)
    img_left = create_dataset_from_inputs(input_config=cfg["input"]["left"])
    if cfg["input"]["right"]["disp"] is None:
        lo, hi = cfg["input"]["left"]["disp"]
        cfg["input"]["right"]["disp"] = [-hi, -lo]
    img_right = create_dataset_from_inputs(input_config=cfg["input"]["right"])
    left_ds, right_ds = pandora.run(machine, img_left, img_right, cfg)
    common.save_results(left_ds, right_ds, out_dir)
    return -left_ds["disparity_map"].data.astype(np.float32)


@dataclass
class BenchPair:
    """A pair on disk with its truth: grey integer TIFFs (8-bit or 16-bit), read by both tools."""

    name: str
    left: str
    right: str
    disparity: np.ndarray  # float32, NaN = unknown
    region: np.ndarray  # bool: the pixels D1 counts (non-occluded, known truth)
    disp_min: int
    disp_max: int


def _write_pair(folder: Path, name: str, left: np.ndarray, right: np.ndarray) -> tuple[str, str]:
    import tifffile

    folder.mkdir(parents=True, exist_ok=True)
    paths = str(folder / f"{name}_left.tif"), str(folder / f"{name}_right.tif")
    tifffile.imwrite(paths[0], left)
    tifffile.imwrite(paths[1], right)
    return paths


def middlebury_pair(root: str, scene: str, folder: Path) -> BenchPair:
    from service.io import middlebury
    from service.io.images import to_grey

    p = middlebury.load(root, scene)
    left, right = (np.round(to_grey(im, scene)).astype(np.uint8) for im in (p.left, p.right))
    paths = _write_pair(folder, scene, left, right)
    return BenchPair(scene, *paths, p.disparity, p.nonocc & np.isfinite(p.disparity), p.disp_min, p.disp_max)


def aerial_pair(size: int, folder: Path, seed: int = 2024) -> BenchPair:
    """A generated aerial scene (buildings, trees, roads, cast shadows), its true range widened
    by 2 px on each side as ``benchmarks.eval_aerial`` does."""
    from training.data.procedural import AerialSceneConfig, aerial_scene

    s = aerial_scene(np.random.default_rng(seed), AerialSceneConfig(size=(size, size), sixteen_bit=0.0))
    truth = s.disparity
    lo = int(np.floor(np.nanmin(truth))) - 2
    hi = int(np.ceil(np.nanmax(truth))) + 2
    left, right = (np.round(np.clip(im, 0, 1) * 4095).astype(np.uint16) for im in (s.left, s.right))  # 12-bit
    paths = _write_pair(folder, f"aerial{size}", left, right)
    return BenchPair(f"aerial {size}x{size}", *paths, truth, ~s.occluded & np.isfinite(truth), lo, hi)


def d1(disparity: np.ndarray, pair: BenchPair) -> float:
    err = np.abs(disparity - pair.disparity)
    return round(100.0 * float((np.where(np.isfinite(err), err, np.inf)[pair.region] > 1).mean()), 2)


def ours_match(spec: str, pair: BenchPair, out_dir: str) -> np.ndarray:
    """Our whole match from the files (``run_match``), preview off; ``spec`` as
    ``benchmarks.eval_middlebury.parse_spec`` reads it. Returns the disparity."""
    import tifffile

    from benchmarks.eval_middlebury import parse_spec
    from service.core.request import MatchRequest
    from service.run import run_match

    cfg = parse_spec(spec)
    req = MatchRequest(
        left=pair.left,
        right=pair.right,
        out_dir=out_dir,
        disp_min=pair.disp_min,
        disp_max=pair.disp_max,
        preview=False,
        model=cfg.model,
        similarity=None if cfg.model == "ncc" else cfg.similarity,
        precision=cfg.precision,
        learned_levels=cfg.learned_levels,
    )
    run_match(req, config=cfg)
    return tifffile.imread(str(Path(out_dir) / "disparity.tif"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="../shared/data/middlebury-v2", help="folder of the Middlebury scenes")
    ap.add_argument("--scene", default="teddy")
    ap.add_argument("--aerial-size", type=int, default=1024, help="0: no aerial pair")
    ap.add_argument(
        "--methods", nargs="+", default=["ncc", "fusion:0"], help="ours, as MODEL/SIMILARITY@PRECISION:LEVELS"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args()
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        pairs = [middlebury_pair(args.data, args.scene, folder)]
        if args.aerial_size:
            pairs.append(aerial_pair(args.aerial_size, folder))
        runners: dict[str, Callable[[BenchPair, str], np.ndarray]] = {
            "pandora": lambda p, o: pandora_match(p.left, p.right, p.disp_min, p.disp_max, o)
        }
        for spec in args.methods:
            runners[f"deepsim {spec}"] = partial(ours_match, spec)
        for pair in pairs:
            times: dict[str, list[float]] = {name: [] for name in runners}
            errors: dict[str, float] = {}
            for r in range(args.repeats):
                for name, run in runners.items():
                    out = folder / f"out-{len(rows)}-{r}-{name.replace(' ', '_').replace('/', '_')}"
                    t = time.perf_counter()
                    disparity = run(pair, str(out))
                    times[name].append(time.perf_counter() - t)
                    errors[name] = d1(disparity, pair)
            h, w = pair.disparity.shape
            base = statistics.median(times["pandora"])
            print(f"{pair.name}: {w} x {h}, range {pair.disp_min}..{pair.disp_max}, medians of {args.repeats}")
            for name, ts in times.items():
                med = statistics.median(ts)
                row = {
                    "pair": pair.name,
                    "method": name,
                    "seconds": round(med, 3),
                    "s_per_mp": round(med / (h * w / 1e6), 2),
                    "ratio_to_pandora": round(med / base, 2),
                    "d1": errors[name],
                }
                rows.append(row)
                print(
                    f"  {name:24s} {med:7.2f} s  {row['s_per_mp']:6.2f} s/MP  "
                    f"x{row['ratio_to_pandora']:.2f} Pandora   D1 {row['d1']:5.2f}%"
                )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()

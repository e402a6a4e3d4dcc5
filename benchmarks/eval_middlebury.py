"""D1/D2/D3 on the Middlebury pairs: our NCC pipeline next to OpenCV SGBM, same pair and range.

D_n: % of non-occluded pixels (nonocc.png, with known truth) whose disparity is off by more
than n px; pixels without a value count as errors. Run: ``make eval``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from benchmarks.peers import sgbm
from service.io import middlebury
from service.io.images import _to_grey, normalise
from service.pipeline.matcher import MatchConfig, match


def errors(disp: np.ndarray, truth: np.ndarray, region: np.ndarray) -> dict[str, float]:
    region = region & np.isfinite(truth)
    err = np.abs(disp - truth)
    err = np.where(np.isfinite(err), err, np.inf)[region]
    return {f"D{n}": round(100.0 * float((err > n).mean()), 2) for n in (1, 2, 3)}


def evaluate(root: str, scenes: list[str], config: MatchConfig | None = None) -> list[dict]:
    rows = []
    for name in scenes:
        p = middlebury.load(root, name)
        gl, gr = _to_grey(p.left, name), _to_grey(p.right, name)
        t = time.perf_counter()
        ours = match(normalise(gl, None), normalise(gr, None), p.disp_min, p.disp_max, config=config)
        t_ours = time.perf_counter() - t
        t = time.perf_counter()
        peer = sgbm(gl, gr, p.disp_min, p.disp_max)
        t_peer = time.perf_counter() - t
        rows.append({
            "scene": name,
            "range": [p.disp_min, p.disp_max],
            "deepsim_ncc": errors(ours.disparity, p.disparity, p.nonocc),
            "sgbm": errors(peer, p.disparity, p.nonocc),
            "deepsim_ncc_disc": errors(ours.disparity, p.disparity, p.disc),
            "sgbm_disc": errors(peer, p.disparity, p.disc),
            "seconds": {"deepsim_ncc": round(t_ours, 3), "sgbm": round(t_peer, 3)},
        })
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True, help="folder of the Middlebury scenes")
    ap.add_argument("--scenes", nargs="*", default=list(middlebury.SCENES))
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    rows = evaluate(args.data, args.scenes)
    print(f"{'scene':<9} {'range':<8} | {'DeepSim NCC D1/D2/D3':<22} | {'SGBM D1/D2/D3':<22} | seconds ours/SGBM")
    for r in rows:
        a, b = r["deepsim_ncc"], r["sgbm"]
        print(
            f"{r['scene']:<9} {r['range'][0]}..{r['range'][1]:<5} | {a['D1']:6.2f} {a['D2']:6.2f} {a['D3']:6.2f}   "
            f"| {b['D1']:6.2f} {b['D2']:6.2f} {b['D3']:6.2f}   | {r['seconds']['deepsim_ncc']:.2f} / {r['seconds']['sgbm']:.2f}"
        )
    print("non-occluded pixels; near discontinuities (disc.png) D1 ours/SGBM: "
          + ", ".join(f"{r['scene']} {r['deepsim_ncc_disc']['D1']:.1f}/{r['sgbm_disc']['D1']:.1f}" for r in rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()

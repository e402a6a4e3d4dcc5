"""D1/D2/D3 on the Middlebury pairs: our pipelines next to OpenCV SGBM, same pair and range.

D_n: % of non-occluded pixels (nonocc.png, with known truth) whose disparity is off by more
than n px; pixels without a value count as errors. Run: ``make eval``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from benchmarks.peers import sgbm
from service.io import middlebury
from service.io.images import normalise, to_grey
from service.pipeline.config import MatchConfig
from service.pipeline.matcher import match


def errors(disp: np.ndarray, truth: np.ndarray, region: np.ndarray) -> dict[str, float]:
    region = region & np.isfinite(truth)
    err = np.abs(disp - truth)
    err = np.where(np.isfinite(err), err, np.inf)[region]
    return {f"D{n}": round(100.0 * float((err > n).mean()), 2) for n in (1, 2, 3)}


def parse_spec(spec: str, base: MatchConfig | None = None) -> MatchConfig:
    """The configuration of a method spec ``MODEL[/SIMILARITY][@PRECISION][:LEVELS]``: for example
    ``ncc``, ``fusion`` (the default: the card's similarity and levels), ``fusion:0`` (learned at
    full resolution only; levels comma-separated, ``paper`` for the paper's split 0,1,2),
    ``msaff/cosine``, ``msaff/cosine@int8:paper``, ``msaff/mlp+split`` (the MLP through its split
    graphs). The model is resolved as a request's is (``service.plan.resolve``), so an old
    spelling (``msaff/fused:0``) runs the model it moved to."""
    from service.core.request import MatchParams
    from service.plan import resolve

    rest, _, levels = spec.partition(":")
    rest, _, precision = rest.partition("@")
    model, _, similarity = rest.partition("/")
    similarity, split, _ = similarity.partition("+split")
    params = MatchParams(model=model, similarity=similarity or None, precision=precision or "fp32")
    resolved = resolve(params)
    cfg = dataclasses.replace(
        base or MatchConfig(), model=resolved.model, precision=params.precision, mlp_split=bool(split)
    )
    if resolved.card is not None:
        cfg = dataclasses.replace(
            cfg, similarity=resolved.similarity, learned_levels=resolved.card.default_learned_levels
        )
    if levels:
        cfg = dataclasses.replace(
            cfg, learned_levels=None if levels == "paper" else tuple(int(v) for v in levels.split(",") if v != "")
        )
    return cfg


def evaluate(
    root: str, scenes: list[str], config: MatchConfig | None = None, models: tuple[str, ...] = ("ncc",)
) -> list[dict]:
    """One row per scene: D1/D2/D3 of each of our ``models`` (key deepsim_<model>) and of SGBM."""
    rows = []
    for name in scenes:
        p = middlebury.load(root, name)
        gl, gr = to_grey(p.left, name), to_grey(p.right, name)
        row: dict = {"scene": name, "range": [p.disp_min, p.disp_max], "seconds": {}}
        for model in models:
            cfg = parse_spec(model, config)
            t = time.perf_counter()
            ours = match(normalise(gl, None), normalise(gr, None), p.disp_min, p.disp_max, config=cfg)
            row["seconds"][f"deepsim_{model}"] = round(time.perf_counter() - t, 3)
            row[f"deepsim_{model}"] = errors(ours.disparity, p.disparity, p.nonocc)
            row[f"deepsim_{model}_disc"] = errors(ours.disparity, p.disparity, p.disc)
        t = time.perf_counter()
        peer = sgbm(gl, gr, p.disp_min, p.disp_max)
        row["seconds"]["sgbm"] = round(time.perf_counter() - t, 3)
        row["sgbm"] = errors(peer, p.disparity, p.nonocc)
        row["sgbm_disc"] = errors(peer, p.disparity, p.disc)
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True, help="folder of the Middlebury scenes")
    ap.add_argument("--scenes", nargs="*", default=list(middlebury.SCENES))
    ap.add_argument(
        "--models",
        nargs="*",
        default=["ncc"],
        help="our methods: MODEL[/SIMILARITY][@PRECISION][:LEVELS], "
        "e.g. ncc fusion fusion:paper msaff/cosine msaff/cosine@int8:paper",
    )
    ap.add_argument(
        "--validation",
        action="store_true",
        help="also the generated validation set (12 scenes of benchmarks.calibrate_occlusion): D1 per method",
    )
    ap.add_argument("--json", help="also write the rows to this file")
    args = ap.parse_args()
    rows = evaluate(args.data, args.scenes, models=tuple(args.models))
    methods = [f"deepsim_{m}" for m in args.models] + ["sgbm"]
    print("D1 / D2 / D3 (% of non-occluded pixels off by more than 1 / 2 / 3 px; holes count as errors)")
    print(f"{'scene':<9} {'range':<7} | " + " | ".join(f"{m:<20}" for m in methods) + " | seconds")
    for r in rows:
        cells = " | ".join(f"{r[m]['D1']:6.2f} {r[m]['D2']:6.2f} {r[m]['D3']:6.2f}" for m in methods)
        secs = " / ".join(f"{r['seconds'][m]:.2f}" for m in methods)
        print(f"{r['scene']:<9} {r['range'][0]}..{r['range'][1]:<4} | {cells} | {secs}")
    print(
        "near discontinuities (disc.png), D1: "
        + "; ".join(f"{r['scene']} " + "/".join(f"{r[m + '_disc']['D1']:.1f}" for m in methods) for r in rows)
    )
    if args.validation:
        from benchmarks.calibrate_occlusion import scores
        from training.data.validation import validation_set

        samples = validation_set()
        val = {m: round(scores(samples, parse_spec(m))["d1"], 2) for m in args.models}
        print(
            "generated validation set (6 aerial seed 777, 6 warped seed 778), D1 non-occluded: "
            + "; ".join(f"{m} {v:.2f}" for m, v in val.items())
        )
        rows.append({"scene": "validation", "D1": val})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()

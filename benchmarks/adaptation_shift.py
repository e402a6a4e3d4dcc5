"""Adaptation under a domain shift we can measure (``python -m training adapt``'s acceptance).

Generated aerial scenes rendered with a sensor and light no training run drew: low sun (8-15
degrees, long and dark cast shadows), gamma 0.5-0.6, a 1.2 px sensor blur, 2-4% noise, always a
12-bit sensor stored in 16-bit TIFFs. 20 pairs (seed 901) go to ``adapt`` without their ground
truth (the manifest gives the range a user would know for such a flight, -14..66 px); 6 others
(seed 902) keep theirs for scoring. D1 (% of non-occluded pixels more than 1 px off) of the base
and of the adapted model on the 6, each with its cosine and its default similarity, NCC beside
them, and the adapted model on cones (held out from everything, checked only).

The Middlebury training scenes (``--data``; never cones) take, unless ``--no-anchor``, a share
of the fine-tuning batches; ``--refit-fusion`` fits the fusion classifier again (with
``--fusion-pseudo-pixels`` of each labelled pair): the shipped one reads no feature, so it is
refitted as the fusion model ``NAME-fusion``, and without the refit the adapted rows have no
fusion of their own. A rerun on the same ``--out`` reuses the labels and the finished fine-tune.
Rows: NCC, each model's cosine at the paper's split and at level 0 only, and the fusion at level 0
only.

Run: ``python -m benchmarks.adaptation_shift [--steps 300] [--out runs/adapt-shift]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import tifffile

from benchmarks.calibrate_occlusion import scores
from benchmarks.eval_middlebury import evaluate, parse_spec
from service.inference import registry
from training.data.procedural import AerialSceneConfig, aerial_scene
from training.data.sample import StereoSample

SHIFTED = AerialSceneConfig(
    size=(256, 320),
    sun_elevation_deg=(8.0, 15.0),
    shadow_strength=(0.15, 0.3),
    gamma=(0.5, 0.6),
    blur_px=1.2,
    noise=(0.02, 0.04),
    sixteen_bit=1.0,
)
RANGE = (-14, 66)


def shifted_scenes(count: int, seed: int) -> list[StereoSample]:
    rng = np.random.default_rng(seed)
    return [aerial_scene(rng, SHIFTED) for _ in range(count)]


def write_manifest(samples: list[StereoSample], folder: Path) -> Path:
    """The pairs as 12-bit-in-16 TIFFs and a manifest without ground truth."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["id,left,right,disp_min,disp_max"]
    for i, s in enumerate(samples):
        for side in ("left", "right"):
            dn = np.clip(np.rint(getattr(s, side) * 4095), 0, 4095).astype(np.uint16)
            tifffile.imwrite(folder / f"shift{i:02d}_{side}.tif", dn)
        lines.append(f"shift{i:02d},shift{i:02d}_left.tif,shift{i:02d}_right.tif,{RANGE[0]},{RANGE[1]}")
    path = folder / "pairs.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def models_view(folder: Path, *dirs: Path) -> Path:
    """One models folder holding the cards and graphs of ``dirs`` (links), for the matcher."""
    folder.mkdir(parents=True, exist_ok=True)
    for d in dirs:
        for f in d.iterdir():
            if f.suffix == ".onnx" or f.name.endswith(".card.json"):
                link = folder / f.name
                if link.is_symlink() or link.exists():
                    link.unlink()
                link.symlink_to(f.resolve())
    return folder


def d1_table(samples: list[StereoSample], specs: list[str]) -> dict[str, float]:
    return {spec: round(scores(samples, parse_spec(spec))["d1"], 2) for spec in specs}


def main() -> None:
    from training.adaptation import FusionRecipe, adapt

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", default="runs/adapt-shift")
    ap.add_argument("--base", default="msaff")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--data", default="../shared/data/middlebury-v2")
    ap.add_argument("--no-anchor", action="store_true", help="Middlebury scenes in the fusion refit only")
    ap.add_argument(
        "--refit-fusion", action="store_true", help="fit the fusion classifier again (adapt --refit-fusion)"
    )
    ap.add_argument(
        "--fusion-pseudo-pixels",
        type=int,
        default=FusionRecipe.pseudo_pixels,
        help="pixels of each pseudo-labelled pair in the fusion refit (0: none)",
    )
    args = ap.parse_args()
    out = Path(args.out)
    t0 = time.perf_counter()
    manifest = write_manifest(shifted_scenes(20, 901), out / "pairs")
    test = shifted_scenes(6, 902)
    base = registry.get(args.base)
    name = f"{args.base}-shift"
    # the fused cost: the base's fusion model (its classifier reads no feature, so adapting the
    # features leaves it as it is), refitted as NAME-fusion with --refit-fusion
    fused = base.moved.get("fused", f"{args.base}/fused")
    specs = {
        args.base: ["ncc", f"{args.base}/cosine:paper", f"{args.base}/cosine:0", f"{fused}:0"],
        name: [f"{name}/cosine:paper", f"{name}/cosine:0"]
        + ([f"{name}-fusion:0" if "fused" in base.moved else f"{name}/fused:0"] if args.refit_fusion else []),
    }
    before = d1_table(test, specs[args.base])
    print(f"shifted test set, D1 before: {before}", flush=True)
    t = time.perf_counter()
    card = adapt(
        manifest,
        args.base,
        out / "adapted",
        name,
        steps=args.steps,
        int8=False,
        middlebury=args.data,
        anchor=not args.no_anchor,
        refit_fusion=args.refit_fusion,
        fusion=FusionRecipe(pseudo_pixels=args.fusion_pseudo_pixels),
    )
    adapt_seconds = time.perf_counter() - t
    view = models_view(out / "models", registry.models_dir(), out / "adapted")
    os.environ["DEEPSIM_MODELS_DIR"] = str(view)
    after = d1_table(test, specs[name])
    print(f"shifted test set, D1 after: {after}", flush=True)
    cones = {}
    for spec in specs[args.base][1:] + specs[name]:
        cones[spec] = evaluate(args.data, ["cones"], parse_spec(spec), models=(spec,))[0][f"deepsim_{spec}"]["D1"]
    print(f"cones D1: {cones}")
    report = {
        "shift": dataclasses.asdict(SHIFTED),
        "base": {"name": args.base, "sha256": base.features_sha256},
        "before": before,
        "after": after,
        "cones": cones,
        "steps": args.steps,
        "middlebury_in_batches": not args.no_anchor,
        "fusion": f"refitted, {args.fusion_pseudo_pixels} px a pseudo pair" if args.refit_fusion else "inherited",
        "fusion_wta_D1_check_scenes": json.loads(card.read_text()).get("fusion", {}).get("wta_D1_check_scenes"),
        "adapt_seconds": round(adapt_seconds, 1),
        "total_seconds": round(time.perf_counter() - t0, 1),
    }
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()

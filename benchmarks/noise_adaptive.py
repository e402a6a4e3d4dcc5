"""Measure (and record) the fused cost's noise-adaptive aggregation: the aggregated inputs' SGM
penalties times a factor that follows the pair's noise against its texture.

``noise.noise_ratio`` is the pair's sensor noise (``pair_noise``) over the 25th percentile of the
left view's 5 x 5 grey deviation; ``noise.noise_scale`` maps it to the factor: 1 up to ``--from``,
rising linearly to ``--max`` at ``--to``. The run prints, without reading cones:

1. the ratio and the factor of every clean pair at hand: tsukuba, venus, teddy, the generated
   validation set and the unlabeled real pairs (``--unlabeled``); where the factor is 1 the
   pipeline's output is unchanged;
2. D1 (non-occluded) of ``fusion:0`` without and with the entry, on tsukuba, venus and
   teddy with Gaussian noise of ``--levels`` grey levels (of 255) in both views, and on the
   validation set with ``--validation-level`` grey levels.

``--write-card`` records the entry (``fusion.noise_adaptive``) with this command and the date in
the model's card, where the matcher reads it.

Run: ``python -m benchmarks.noise_adaptive --data ../shared/data/middlebury-v2 --unlabeled
../shared/data/unlabeled`` (needs the training extra for the validation set).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import os
import shlex
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from benchmarks.eval_middlebury import errors, parse_spec
from service.inference import card as card_schema
from service.inference import registry
from service.io import middlebury
from service.io.images import normalise, read_image, to_grey
from service.pipeline.matcher import match
from service.pipeline.noise import noise_ratio, noise_scale, ramp

#: the Middlebury scenes it reads (cones stays out: our held-out real pair)
SCENES = ("tsukuba", "venus", "teddy")
SPEC = "fusion:0"


@contextlib.contextmanager
def models_with(model: str, entry: dict | None) -> Iterator[None]:
    """``DEEPSIM_MODELS_DIR`` at a temporary copy of the models folder whose card of ``model``
    has ``fusion.noise_adaptive`` = ``entry`` (None: removed)."""
    source = registry.models_dir()
    with tempfile.TemporaryDirectory(prefix="deepsim-noise-") as tmp:
        root = Path(tmp) / "models"
        shutil.copytree(source, root, ignore=shutil.ignore_patterns("__pycache__"))
        path = card_schema.card_path(root, model)
        doc = json.loads(path.read_text())
        doc["fusion"].pop("noise_adaptive", None)
        if entry is not None:
            doc["fusion"]["noise_adaptive"] = entry
        path.write_text(json.dumps(doc, indent=2) + "\n")
        before = os.environ.get("DEEPSIM_MODELS_DIR")
        os.environ["DEEPSIM_MODELS_DIR"] = str(root)
        try:
            yield
        finally:
            if before is None:
                os.environ.pop("DEEPSIM_MODELS_DIR", None)
            else:
                os.environ["DEEPSIM_MODELS_DIR"] = before


def clean_pairs(data: str, unlabeled: str | None) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """(name, left, right) normalised grey views of every clean pair at hand (no cones)."""
    from training.data.validation import validation_set

    for name in SCENES:
        p = middlebury.load(data, name)
        yield name, normalise(to_grey(p.left, name), None), normalise(to_grey(p.right, name), None)
    for i, s in enumerate(validation_set()):
        yield f"validation {i}", s.left, s.right
    if unlabeled:
        for folder in sorted(p for p in Path(unlabeled).glob("*/*") if (p / "left.png").is_file()):
            views = [to_grey(read_image(folder / f"{v}.png").data, str(folder)) for v in ("left", "right")]
            yield f"{folder.parent.name}/{folder.name}", normalise(views[0], None), normalise(views[1], None)


def noisy(image: np.ndarray, level: float, rng: np.random.Generator, peak: float) -> np.ndarray:
    """``image`` (0..``peak``) with Gaussian noise of ``level`` grey levels of 255, rounded to
    8 bits when ``peak`` is 255 and clipped."""
    out = image.astype(np.float32) + rng.normal(0.0, level * peak / 255.0, image.shape).astype(np.float32)
    if peak == 255:
        out = np.rint(out)
    return np.clip(out, 0, peak).astype(np.float32)


def middlebury_d1(data: str, level: float, seed: int) -> list[float]:
    """D1 % of ``SPEC`` on ``SCENES`` with noise of ``level`` grey levels in both views."""
    cfg = parse_spec(SPEC)
    out = []
    for name in SCENES:
        p = middlebury.load(data, name)
        rng = np.random.default_rng(seed)
        a = noisy(to_grey(p.left, name), level, rng, 255.0)
        b = noisy(to_grey(p.right, name), level, rng, 255.0)
        r = match(normalise(a, None), normalise(b, None), p.disp_min, p.disp_max, config=cfg)
        out.append(errors(r.disparity, p.disparity, p.nonocc)["D1"])
    return out


def validation_d1(level: float, seed: int) -> float:
    """D1 % of ``SPEC`` on the generated validation set with noise of ``level`` grey levels."""
    from training.data.validation import validation_set

    cfg = parse_spec(SPEC)
    rng = np.random.default_rng(seed)
    bad = total = 0
    for s in validation_set():
        lo, hi = int(np.floor(np.nanmin(s.disparity))) - 2, int(np.ceil(np.nanmax(s.disparity))) + 2
        r = match(noisy(s.left, level, rng, 1.0), noisy(s.right, level, rng, 1.0), lo, hi, config=cfg)
        ok = np.isfinite(s.disparity) & ~s.occluded
        bad += int((~(np.abs(r.disparity - s.disparity)[ok] <= 1)).sum())
        total += int(ok.sum())
    return round(100.0 * bad / max(1, total), 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="folder of the Middlebury scenes")
    ap.add_argument("--unlabeled", help="folder of unlabeled real pairs (GROUP/PAIR/left.png, right.png)")
    ap.add_argument("--model", default="fusion", help="the fusion model whose card holds the entry")
    ap.add_argument("--from", dest="lo", type=float, default=0.55, help="ratio up to which the factor is 1")
    ap.add_argument("--to", dest="hi", type=float, default=0.75, help="ratio from which the factor is --max")
    ap.add_argument("--max", dest="top", type=float, default=3.0, help="the largest factor")
    ap.add_argument("--levels", nargs="*", type=float, default=[2.0, 3.0, 4.0], help="noise, grey levels of 255")
    ap.add_argument("--validation-level", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--write-card", action="store_true", help="record the entry in the model's card")
    args = ap.parse_args()
    try:
        entry = ramp(args.lo, args.hi, args.top)
    except ValueError as exc:
        ap.error(str(exc))

    print(f"1. clean pairs: noise ratio and factor of {entry}")
    raised = []
    for name, left, right in clean_pairs(args.data, args.unlabeled):
        ratio = noise_ratio(left, right)
        factor = noise_scale(ratio, entry)
        raised += [name] if factor != 1.0 else []
        print(f"   {name:<28} ratio {ratio:6.3f}  factor {factor:5.2f}", flush=True)
    print(f"   factor above 1 on {len(raised)} clean pair(s){': ' + ', '.join(raised) if raised else ''}")

    print(f"2. D1 % of {SPEC}, without / with the entry ({', '.join(SCENES)}; mean)")
    rows: dict[tuple[str, object], list[float] | float] = {}
    for label, value in (("without", None), ("with", entry)):
        with models_with(args.model, value):
            for level in args.levels:
                d1 = middlebury_d1(args.data, level, args.seed)
                rows[(label, level)] = d1
                print(f"   {label:<7} noise {level:g}: {d1} mean {np.mean(d1):.2f}", flush=True)
            v = validation_d1(args.validation_level, args.seed + 1)
            rows[(label, "validation")] = v
            print(f"   {label:<7} validation + {args.validation_level:g} grey levels: {v:.2f}", flush=True)

    if args.write_card:
        path = card_schema.card_path(registry.models_dir(), args.model)
        doc = card_schema.load(path)
        if doc.fusion is None:
            raise SystemExit(f"model {args.model!r} ships no fusion classifier")
        measured = {
            "command": shlex.join(["python", "-m", "benchmarks.noise_adaptive", *sys.argv[1:]]),
            "clean_pairs_raised": raised,
            "D1_percent": {
                (
                    f"{label}, validation + {args.validation_level:g}"
                    if level == "validation"
                    else f"{label}, {', '.join(SCENES)} + {level:g} (mean)"
                ): (round(float(np.mean(v)), 2) if isinstance(v, list) else v)
                for (label, level), v in rows.items()
            },
            "date": _dt.date.today().isoformat(),
        }
        fields = {**doc.fusion.model_dump(), "noise_adaptive": entry, "noise_adaptive_measured": measured}
        doc.fusion = card_schema.FusionEntry.model_validate(fields)
        card_schema.save(doc, path)
        print(f"recorded in {path}")


if __name__ == "__main__":
    main()

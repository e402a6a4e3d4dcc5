"""Adaptation on the real pairs without ground truth of ``../shared/data/unlabeled`` (looking only:
there is nothing to score against). Writes a manifest of one group's pairs, runs
``python -m training adapt`` on it, and for each pair a preview sheet: the left image, the base
model's disparity and the adapted model's (same colour scale), and where the labels were.
Prints the pseudo-label statistics and the wall time.

Run: ``python -m benchmarks.adaptation_real [--group aerial] [--steps 200] [--out runs/adapt-real]``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from benchmarks.adaptation_shift import models_view
from service.core.request import MatchParams
from service.inference import registry
from service.pipeline.matcher import match
from service.plan import config_for
from service.run import read_pair

#: disparity ranges: the aerial ones from the data's README (estimated there), ETH3D's guessed
#: generously from the image widths (the README gives none)
RANGES = {"vaihingen": (0, 112), "toulouse_0032": (0, 48), "toulouse_0051": (0, 112)}
ETH3D_RANGE = {"l": (0, 96), "s": (0, 72)}


def manifest_for(root: Path, group: str, out: Path, limit: int | None) -> Path:
    pairs = sorted(p for p in (root / group).iterdir() if (p / "left.png").is_file())[:limit]
    lines = ["id,left,right,disp_min,disp_max"]
    for p in pairs:
        lo, hi = RANGES.get(p.name) or ETH3D_RANGE[p.name[-1]]
        lines.append(f"{p.name},{(p / 'left.png').resolve()},{(p / 'right.png').resolve()},{lo},{hi}")
    out.mkdir(parents=True, exist_ok=True)
    path = out / "pairs.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _disparity(model: str, similarity: str, left: Path, right: Path, lo: int, hi: int) -> np.ndarray:
    pair = read_pair(left, right)
    cfg = config_for(MatchParams(model=model, similarity=similarity, learned_levels="0"))
    return match(pair.left_grey, pair.right_grey, lo, hi, pair.left_valid, pair.right_valid, cfg).disparity


def preview(path: Path, grey: np.ndarray, before: np.ndarray, after: np.ndarray, labels: np.ndarray, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = np.nanpercentile(np.concatenate([before.ravel(), after.ravel()]), [1, 99])
    fig, axes = plt.subplots(1, 4, figsize=(18, 4.8), constrained_layout=True)
    axes[0].imshow(grey, cmap="gray")
    axes[0].set_title("left")
    for ax, d, name in ((axes[1], before, "base"), (axes[2], after, "adapted")):
        im = ax.imshow(d, cmap="turbo", vmin=lo, vmax=hi)
        ax.set_title(f"disparity, {name} (px)")
    fig.colorbar(im, ax=axes[1:3], shrink=0.8, label="disparity (px)")
    axes[3].imshow(np.isfinite(labels), cmap="gray")
    axes[3].set_title(f"pseudo-labels ({100 * np.isfinite(labels).mean():.1f}% of pixels)")
    for ax in axes:
        ax.set_axis_off()
    fig.suptitle(title)
    fig.savefig(path, dpi=70)
    plt.close(fig)


def main() -> None:
    from service.client import manifest as manifest_io
    from training.adaptation import adapt
    from training.data import pseudo

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--root", default="../shared/data/unlabeled")
    ap.add_argument("--group", default="aerial", choices=["aerial", "eth3d"])
    ap.add_argument("--limit", type=int, help="at most this many pairs of the group")
    ap.add_argument("--base", default="msaff")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument(
        "--similarity",
        default="cosine",
        help="the similarity the previews show (learned level 0; the default's fusion reads no feature, so "
        "adapting leaves it as it is)",
    )
    ap.add_argument("--out", default="runs/adapt-real")
    ap.add_argument(
        "--data",
        default="../shared/data/middlebury-v2",
        help="Middlebury root: its training scenes join the fine-tune and the fusion refit ('' for none)",
    )
    ap.add_argument(
        "--refit-fusion", action="store_true", help="fit the fusion classifier again (adapt --refit-fusion)"
    )
    args = ap.parse_args()
    out = Path(args.out) / args.group
    manifest = manifest_for(Path(args.root), args.group, out, args.limit)
    rows = manifest_io.load(manifest)
    name = f"{args.base}-{args.group}"
    t0 = time.perf_counter()
    adapt(
        manifest,
        args.base,
        out / "adapted",
        name,
        steps=args.steps,
        int8=False,
        middlebury=args.data or None,
        refit_fusion=args.refit_fusion,
    )
    seconds = time.perf_counter() - t0
    before = {r.id: _disparity(args.base, args.similarity, r.left, r.right, *_range(r)) for r in rows}
    os.environ["DEEPSIM_MODELS_DIR"] = str(models_view(out / "models", registry.models_dir(), out / "adapted"))
    (out / "previews").mkdir(exist_ok=True)
    moved = {}
    for r in rows:
        after = _disparity(name, args.similarity, r.left, r.right, *_range(r))
        labels = pseudo.load(out / "adapted" / "labels" / f"{r.id}.npz")
        changed = moved[r.id] = float(np.nanmean(np.abs(after - before[r.id]) > 1))
        preview(
            out / "previews" / f"{r.id}.png",
            labels.left,
            before[r.id],
            after,
            labels.disparity,
            f"{r.id}: {args.base} vs {name} ({args.similarity}, learned level 0); "
            f"{100 * changed:.1f}% of pixels moved by more than 1 px",
        )
    stats = json.loads((out / "adapted" / "labels" / "stats.json").read_text())
    report = {
        "group": args.group,
        "pairs": len(rows),
        "steps": args.steps,
        "middlebury": bool(args.data),
        "fusion": "refitted" if args.refit_fusion else "inherited",
        "adapt_seconds": round(seconds, 1),
        "pseudo_labels": [{k: s[k] for k in ("id", "pixels", "kept", "share", "seconds")} for s in stats],
        "moved_more_than_1px": {k: round(v, 4) for k, v in moved.items()},
    }
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


def _range(row) -> tuple[int, int]:
    return int(row.params.disp_min), int(row.params.disp_max)


if __name__ == "__main__":
    main()

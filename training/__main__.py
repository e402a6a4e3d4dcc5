"""``python -m training`` (also ``deepsim train``): train, export and evaluate similarity networks."""

from __future__ import annotations

import argparse
import sys


def _overrides(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items (VALUE in TOML syntax) as a dict."""
    import tomllib

    out = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = tomllib.loads(f"v = {value}")["v"]
    return out


def build_parser() -> argparse.ArgumentParser:
    """``python -m training`` and its subcommands, without running anything."""
    ap = argparse.ArgumentParser(prog="python -m training", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train (or resume) a run from a TOML config")
    t.add_argument("--config", required=True)
    t.add_argument("--out", required=True, help="run folder: checkpoints, metrics.jsonl")
    t.add_argument("--no-resume", action="store_true")
    t.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a top-level config value (TOML syntax)",
    )
    e = sub.add_parser("export", help="export a checkpoint to ONNX with a parity check")
    e.add_argument("checkpoint")
    e.add_argument("--out", required=True, help="folder for <name>.onnx, <name>-mlp.onnx and the model card")
    e.add_argument("--name", help="model name (default: the architecture)")
    e.add_argument("--report", help="similarity report JSON to copy into the model card")
    e.add_argument("--default", action="store_true", help="mark as the service's default model")
    e.add_argument("--hardware", help="what trained it (default: this machine)")
    v = sub.add_parser("evaluate", help="JP / InterA / AUC of a checkpoint against NCC")
    v.add_argument("checkpoint")
    v.add_argument("--middlebury", help="Middlebury root (evaluates cones)")
    v.add_argument("--out", help="folder for the JSON report and PNG plots")
    se = sub.add_parser("select", help="rank checkpoints by bad-1 near depth jumps, winner-take-all and after SGM")
    se.add_argument("paths", nargs="+", help="checkpoints, or run folders (their step*.pt and last.pt)")
    se.add_argument(
        "--middlebury",
        default="../shared/data/middlebury-v2",
        help="Middlebury root: tsukuba, venus, teddy join the generated validation set ('' for none; never cones)",
    )
    se.add_argument(
        "--reference", nargs="*", default=["ncc"], help="pipeline costs scored the same way (ncc, a shipped model)"
    )
    se.add_argument("--out", help="report JSON (default: selection.json in the first run folder)")
    ad = sub.add_parser("adapt", help="adapt a shipped model to your own pairs, without ground truth (self-training)")
    ad.add_argument("manifest", help="the batch client's manifest (CSV or JSON Lines: id, left, right, ...)")
    ad.add_argument("--base", default="msaff", help="the shipped model to start from (default msaff)")
    ad.add_argument("--out", required=True, help="folder for labels, the run and the adapted model")
    ad.add_argument("--name", help="the adapted model's name (default BASE-adapted)")
    ad.add_argument("--steps", type=int, default=300, help="fine-tuning steps (default 300)")
    ad.add_argument("--minutes", type=float, help="stop (resumably) after this long; rerun to go on")
    ad.add_argument("--similarity", default="cosine", help="the base's similarity that labels (default cosine)")
    ad.add_argument("--agree-px", type=float, default=1.0, help="learned and NCC disparities within this (px)")
    ad.add_argument("--min-similarity", type=float, default=0.75, help="least learned similarity of a label")
    ad.add_argument(
        "--generated-share", type=float, default=0.4, help="share of generated scenes in the batches (default 0.4)"
    )
    ad.add_argument("--no-int8", action="store_true", help="skip the int8 graph even when the base has one")
    ad.add_argument(
        "--middlebury",
        help="Middlebury root: tsukuba, venus, teddy join the fine-tune's batches and the fusion refit (never cones)",
    )
    ad.add_argument("--no-anchor", action="store_true", help="with --middlebury: its scenes join the fusion refit only")
    ad.add_argument(
        "--refit-fusion",
        action="store_true",
        help="fit the fusion classifier again on the adapted features and the labels instead of carrying "
        "the base's over (better on the new imagery, worse on other imagery: see docs/history/status.md)",
    )
    ad.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a training config value")
    q = sub.add_parser("quantize", help="static int8 (QDQ, per-channel) feature graph, calibrated on our data")
    q.add_argument("model", help="an exported feature graph, e.g. models/msaff.onnx (its card is updated)")
    q.add_argument("--middlebury", help="Middlebury root: adds tsukuba, venus, teddy to the calibration tiles")
    q.add_argument("--tiles", type=int, default=32, help="calibration tiles of 192 px (default 32)")
    sp = sub.add_parser("split-mlp", help="add the split MLP (first layer per pixel) of a checkpoint to a card")
    sp.add_argument("checkpoint")
    sp.add_argument("--card", required=True, help="the model card to extend, e.g. models/msaff.card.json")
    fu = sub.add_parser("fuse", help="train a model's cost-fusion classifier (similarity fused) into its card")
    fu.add_argument(
        "--model",
        default="msaff",
        help="the feature model of DEEPSIM_MODELS_DIR (default models/) whose cosine the classifier reads, "
        "and into whose card it is written; with --without-cosine only the source of the recipe's card",
    )
    fu.add_argument(
        "--name",
        default=None,
        help="with --without-cosine: the fusion model (card NAME.card.json, graph NAME.onnx) to write "
        "(default fusion); its SGM penalties and occlusion threshold are kept when it exists",
    )
    fu.add_argument(
        "--middlebury",
        default="../shared/data/middlebury-v2",
        help="Middlebury root: tsukuba, venus, teddy join the generated scenes ('' for none)",
    )
    fu.add_argument("--scenes", type=int, default=24, help="generated scenes (half aerial, half warped photographs)")
    fu.add_argument("--minutes", type=float, default=3.0, help="training time of the classifier")
    fu.add_argument("--hidden", type=int, default=16, help="width of its two hidden layers (per member)")
    fu.add_argument(
        "--members",
        type=int,
        default=1,
        help="MLPs trained on the same cells from seeds --seed, --seed + 1, ..., shipped as one graph "
        "whose logit is their mean (default 1)",
    )
    fu.add_argument("--pixels", type=int, default=20000, help="pixels sampled per scene and level")
    fu.add_argument(
        "--aggregated",
        type=int,
        nargs="*",
        default=[0],
        help="indices of the raw costs (NCC windows, then --census windows) whose SGM-aggregated volume is an input",
    )
    fu.add_argument(
        "--windows",
        type=int,
        nargs="*",
        default=None,
        help="NCC windows (odd px) whose raw costs are inputs (3 by default; none: census alone)",
    )
    fu.add_argument(
        "--census",
        type=int,
        nargs="*",
        default=[],
        help="census windows (odd, 3 to 7 px) whose raw Hamming costs are inputs too (none by default)",
    )
    fu.add_argument(
        "--bt",
        action="store_true",
        help="Birchfield and Tomasi's one-pixel dissimilarity among the raw costs too, after the census",
    )
    fu.add_argument("--directions", type=int, default=8, choices=[4, 8], help="SGM paths of the aggregated inputs")
    fu.add_argument(
        "--prune",
        type=float,
        default=0.2,
        help="cells whose aggregated and cosine costs exceed their pixel's best by more than this skip "
        "the classifier (largest cost)",
    )
    fu.add_argument("--aggregate-cosine", action="store_true", help="the SGM-aggregated cosine is an input too")
    fu.add_argument("--seed", type=int, default=0, help="seed of the sampling and of the classifier's training")
    fu.add_argument(
        "--middlebury-scenes",
        nargs="+",
        help="the Middlebury training scenes it learns from (default tsukuba, venus and teddy; leave one "
        "out to measure it on a real pair it never saw; cones is refused)",
    )
    fu.add_argument(
        "--range-window",
        type=int,
        help="window (px, odd) of the winner-range inputs (how far from a depth jump both surfaces show; default 9)",
    )
    fu.add_argument(
        "--saturated",
        type=int,
        default=0,
        help="more generated scenes with clipped shadows and highlights (flat regions)",
    )
    fu.add_argument(
        "--noisy",
        type=int,
        default=0,
        help="more warped scenes with Gaussian noise of 2-5 grey levels in both views",
    )
    fu.add_argument(
        "--noise-adaptive",
        nargs=3,
        type=float,
        metavar=("FROM", "TO", "MAX"),
        help="the aggregated inputs' penalties follow the pair's noise ratio: factor 1 up to FROM, MAX from TO "
        "(the card's fusion.noise_adaptive; in training as at inference)",
    )
    fu.add_argument(
        "--steep",
        type=int,
        default=0,
        help="more warped scenes with a floor (0.3-1 px of disparity a row) and layers slanted up to 0.5 px/px",
    )
    fu.add_argument(
        "--schedule",
        choices=["step", "cosine"],
        default="step",
        help="learning rate: step (3e-3, then 1e-3 after an epoch) or cosine (3e-3 to 0 over --minutes)",
    )
    fu.add_argument(
        "--steps",
        type=int,
        help="train the classifier for this many optimiser steps instead of --minutes (the same "
        "classifier on a faster or a busier machine)",
    )
    fu.add_argument(
        "--weak-features",
        nargs="+",
        default=[],
        metavar="DIR",
        help="model folders holding the same model with a less trained feature graph: the same pixels again "
        "with its cosine, so that the classifier sees a cosine fail and checks it against NCC",
    )
    fu.add_argument(
        "--without-cosine",
        action="store_true",
        help="fuse the NCC inputs alone (winner ranges from the aggregated NCC): the feature network never runs",
    )
    fu.add_argument(
        "--cross-check",
        action="store_true",
        help="one more input per cell: d minus the right view's cosine winner at x - d (left-right check)",
    )
    fu.add_argument(
        "--aggregation-scale",
        type=float,
        default=1.0,
        help="the aggregated inputs' SGM penalties (P1 and the adaptive P2) times this",
    )
    fu.add_argument(
        "--noise-input",
        action="store_true",
        help="one more context input per pixel: the share of its 5 x 5 grey deviation the pair's noise explains",
    )
    fu.add_argument(
        "--middlebury-pixels", type=int, help="pixels sampled per Middlebury scene and level (default --pixels)"
    )
    fu.add_argument(
        "--sgm-directions",
        type=int,
        default=4,
        choices=[4, 8],
        help="SGM paths of the matcher over the fused cost (recorded in the card)",
    )
    fu.add_argument("--check-scenes", type=int, default=4, help="generated scenes of the winner-take-all check")
    fu.add_argument(
        "--pseudo",
        nargs="+",
        default=[],
        metavar="PATH",
        help="pseudo-labelled real pairs (the .npz files of `training adapt`'s labels folder, or such folders): "
        "their labelled pixels join the scenes",
    )
    fu.add_argument(
        "--pseudo-pixels", type=int, help="pixels sampled per pseudo-labelled pair and level (default --pixels)"
    )
    fu.add_argument(
        "--cache",
        help="an .npz of collected samples: read when it exists, else written (a rerun that "
        "changes only the classifier or its seed skips the collection); a cache collected with other "
        "features, inputs, scenes or pixel counts is refused",
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.command == "train":
        from training.loop import load_config, train

        config = {**load_config(args.config), **_overrides(args.set)}
        train(config, args.out, resume=not args.no_resume)
    elif args.command == "export":
        from training.export import export_checkpoint

        export_checkpoint(
            args.checkpoint, args.out, args.name, report=args.report, default=args.default, hardware=args.hardware
        )
    elif args.command == "evaluate":
        from training.evaluation import evaluate_checkpoint

        evaluate_checkpoint(args.checkpoint, args.middlebury, args.out)
    elif args.command == "adapt":
        from training.adaptation import adapt

        adapt(
            args.manifest,
            args.base,
            args.out,
            args.name,
            args.steps,
            args.minutes,
            args.similarity,
            args.agree_px,
            args.min_similarity,
            args.generated_share,
            int8=not args.no_int8,
            overrides=_overrides(args.set),
            middlebury=args.middlebury,
            anchor=not args.no_anchor,
            refit_fusion=args.refit_fusion,
        )
    elif args.command == "select":
        from pathlib import Path

        from service.inference.registry import models_dir
        from training.selection import select

        checkpoints: list[Path] = []
        for p in map(Path, args.paths):
            if p.is_dir():
                steps = sorted(p.glob("step*.pt"), key=lambda q: int(q.stem[4:]))
                checkpoints += steps + ([p / "last.pt"] if (p / "last.pt").is_file() else [])
            elif p.is_file():
                checkpoints.append(p)
            else:
                ap.error(f"no checkpoint or run folder at {p}")
        first_dir = next((p for p in map(Path, args.paths) if p.is_dir()), None)
        out = Path(args.out) if args.out else (first_dir / "selection.json" if first_dir else None)
        select(checkpoints, args.middlebury or None, args.reference, models_dir(), out)
    elif args.command == "fuse":
        from pydantic import ValidationError

        from training.fusion import FuseRecipe, fuse

        try:
            recipe = FuseRecipe.from_args(args)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = "--" + "-".join(str(p) for p in err["loc"][:1]).replace("_", "-") if err["loc"] else "fuse"
            ap.error(f"{where}: {err['msg']}")
        fuse(recipe, cache=args.cache)
    elif args.command == "split-mlp":
        from training.export import add_mlp_split

        card = add_mlp_split(args.checkpoint, args.card)
        print(f"split MLP parity {card['parity_max_abs']['mlp_split']:.2e}")
    elif args.command == "quantize":
        from pathlib import Path

        from training.quantize import quantize

        print(quantize(Path(args.model), args.middlebury, args.tiles))
    return 0


if __name__ == "__main__":
    sys.exit(main())
